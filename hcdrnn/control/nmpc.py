"""NMPC through a differentiable predictor, eqs. (13)–(19) (docs/paper.md §5), shaped like python-control's
``OptimalControlProblem``: :class:`NMPCProblem` holds the predictor, horizons, weights and constraints;
:meth:`NMPCProblem.solve` returns an :class:`NMPCResult`; :class:`NMPCController` is the
:class:`~hcdrnn.control.base.Controller` that the closed-loop harness runs.

**Decision variables.** ``U = [u(t) … u(t+H_u−1)]`` ``(B, H_u, 6)``; the predictor gets ``H_p`` rows,
the last planned input held beyond ``H_u`` (:meth:`NMPCProblem.expand`).

**Cost** (per batch row), in scaled units (``y_scale`` m, ``u_scale`` N; both 1 gives eq. 13 as printed)::

    J(U) = ρ₁ Σ_{k=1..H_p} ‖(R(t+k) − ŷ(t+k)) / y_scale‖²
         + ρ₂ Σ_{j=0..H_u−1} ‖(u(t+j) − u(t+j−1)) / u_scale‖²          (u(t−1): the applied force)
         + ρ_y Σ_k ‖w(t+k) / y_scale‖²,   w = max(ŷ − y_max, 0) − max(y_min − ŷ, 0)

Beyond ``H_u`` the held input adds no Δu. The last term is the soft output bound (eq. 26): as docs/paper.md §5
says, the scheme cannot enforce it; predicted violations are also counted.

**Why scaled units [J].** In SI units a 1 mm error costs 1e−6 while a 1 N force step costs 1, so
``ρ₂`` would swamp the tracking term; errors are weighed in 0.1 mm (the default ``y_scale = 1e−4``) and
forces in N.

**Jacobian** ``∂Ŷ/∂U`` ``(B, H_p·6, H_u·6)``. The solvers take ``Ŷ`` and ``∂Ŷ/∂U`` (and the line
search's predictions) from :meth:`NMPCProblem.linearise`: by default (``fast=True``) the predictor's
fast path, an explicit forward-sensitivity recursion in NumPy (:mod:`hcdrnn.control.sensitivity`;
the arrays with DRNN, HCDRNN, MLP or GRU members in either state mode, the ARX model, the TS fuzzy
model through :class:`~hcdrnn.control.predictors.HistoryModelPredictor`, and the oracle's plant through
its RK4 rollout), equal to autograd to rounding (``tests/test_sensitivity.py``,
``tests/test_fuzzy_sensitivity.py``, ``tests/test_oracle_sensitivity.py``: 1e−10). Predictors without
one (other member types, a history model without ``linearisation``) and ``fast=False`` use the
reference, reverse-mode autograd through the predictor: one forward
and one backward pass on ``U`` replicated once per output (:meth:`NMPCProblem.jacobian`). It relies
on batch rows being independent and on predictors broadcasting extra leading axes.

**NumPy solvers.** On the fast path (``fast`` and ``fast_solver``, the defaults) the whole solve runs in
NumPy (:class:`_NumpySolver`): the same algorithms step for step but for the active-set solve, which
reaches the same minimiser by an interior-point solve and a check of its active set where limits bind
(class doc); equal to the torch methods below (``fast_solver=False``, the reference) to rounding
(``tests/test_fast_solver.py``: 1e−10, the same active limits); predictors without a fast path use the
torch solvers. :class:`NMPCController` does its bookkeeping around the solve (``u(t−1)``, targets,
finite checks, hold, projection) in NumPy for every predictor.

**Solvers.**

* ``"paper"`` (eq. 19, docs/paper.md §5): ``ΔU = η/(1 + ηρ₂) · (ρ₁ Jᵀ(R − Ŷ) − ρ_y Jᵀ w)`` in the scaled
  units (with no output-bound violation this is ``ηρ₁/(1 + ηρ₂) Jᵀ(R − Ŷ)``), ``K`` iterations (default 1,
  Algorithm 1), each projected. Its fixed point is a stationary point of the tracking (and bound)
  term alone: ``ρ₂`` only damps the step, it does not penalise Δu.
* ``"gauss_newton"``: constrained Gauss–Newton (SQP on the residual vector of ``J``, with
  Levenberg–Marquardt damping ``damping``): each iteration minimises the Gauss–Newton model exactly
  over the force box and the rate limits (a small primal active-set solve, 12 variables for
  ``H_u = 2``; :meth:`NMPCProblem._active_set_step`), then a backtracking line search on the true
  cost (Armijo against the model decrease). Default 10 iterations; the experiments run 1 per
  sample (the real-time iteration). ``bench/bench_nmpc.py`` compares it with IPOPT on the same
  problems.

Both warm-start from the previous solution shifted by one sample (last row repeated).

**Projection.** Row by row along the horizon, ``u(t+j)`` is clipped to
``[max(u_min, u(t+j−1) − Δu_max), min(u_max, u(t+j−1) + Δu_max)]``; since ``u(t−1)`` is first put inside
the box, each interval is non-empty and the result lies in both the box and the rate set. (It is a
feasibility map, not the Euclidean projection onto their intersection.) Legs in ``fixed_forces`` are
held at ``u(t−1)`` (the paper's "link 1 only" variant is ``fixed_forces=(2, 3, 4, 5, 6)``).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

from hcdrnn.control import qp_kernel
from hcdrnn.control.base import Measurement, ReferenceWindow, StepInfo
from hcdrnn.control.predictors import Predictor
from hcdrnn.errors import ConfigError, SimulationError, WorkspaceError
from hcdrnn.shapes import to_numpy

__all__ = ["NUMERICAL_FAILURES", "NMPCController", "NMPCProblem", "NMPCResult"]

INF = math.inf
Bound = float | Sequence[float]

# What a predictor or solver raises when the numbers fail rather than the code: a singular or
# non-converging linear algebra routine, a floating-point trap, a model of the plant that diverged or
# left its workspace. NMPCController.step holds u(t−1) on these; every other exception propagates.
NUMERICAL_FAILURES: tuple[type[Exception], ...] = (
    torch.linalg.LinAlgError,
    np.linalg.LinAlgError,
    FloatingPointError,
    SimulationError,
    WorkspaceError,
)


@dataclass
class NMPCResult:
    """One solve at time ``t``."""

    U: Tensor  # (B, H_u, 6) planned forces u(t) … u(t+H_u−1)
    Y: Tensor  # (B, H_p, 6) predictions ŷ(t+1) … ŷ(t+H_p) under U
    cost: Tensor  # (B,) J(U)
    iterations: int  # iterations run (the most any row needed)
    converged: Tensor  # (B,) bool
    solve_time: float  # s
    output_violations: int = 0  # predicted (row, k, axis) samples outside [y_min, y_max]


@dataclass
class NMPCProblem:
    """Predictor, horizons, weights and constraints of the NMPC (defaults: the paper, docs/paper.md §5–6)."""

    predictor: Predictor
    hp: int = 3
    hu: int = 2
    rho1: float = 0.8
    rho2: float = 0.2
    u_min: Bound = 0.0  # N, per leg (eq. 26)
    u_max: Bound = 16.0
    du_max: Bound = 2.0  # N per sample, |u(t+j) − u(t+j−1)|; not given in the paper [J]
    y_min: Sequence[float] = (-1.7, -INF, -INF, -INF, -INF, -INF)  # eq. (26): −1.7 ≤ P_x ≤ 1.2
    y_max: Sequence[float] = (1.2, INF, INF, INF, INF, INF)
    rho_y: float = 1e3  # soft output-bound weight, strong next to ρ₁ [J]
    y_scale: float = 1e-4  # m: errors weighed in 0.1 mm; decides closed-loop stability (module doc) [J]
    u_scale: float = 1.0  # N
    solver: Literal["paper", "gauss_newton"] = "paper"
    eta: float = 0.01
    iterations: int | None = None  # K; None: 1 for "paper" (Algorithm 1), 10 for "gauss_newton" [J]
    tol: float = 1e-6  # convergence: model-vs-true cost mismatch relative to 1 + J, or step (N) [J]
    damping: float = 1e-9  # Levenberg–Marquardt λ (scaled units), tiny: ρ₂DᵀD already regularises [J]
    max_backtracks: int = 12
    # legs (1-based) whose force is not optimised but held at u(t−1): the paper's "link 1 only" ablation
    # is fixed_forces=(2, 3, 4, 5, 6) (docs/paper.md §6); empty: all six forces are decision variables
    fixed_forces: Sequence[int] = ()
    fast: bool = True  # Ŷ and ∂Ŷ/∂U through the predictor's fast path where it has one (else autograd)
    # on the fast path, the whole solve in NumPy (:class:`_NumpySolver`); False: the torch solvers (the reference)
    fast_solver: bool = True
    _bounds: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.hp != getattr(self.predictor, "hp", self.hp):
            raise ConfigError(f"NMPCProblem.hp={self.hp} differs from the predictor's hp={self.predictor.hp}")
        if not 1 <= self.hu <= self.hp:
            raise ConfigError(f"need 1 <= hu <= hp, got hu={self.hu}, hp={self.hp}")
        if self.solver not in ("paper", "gauss_newton"):
            raise ConfigError(f"solver must be 'paper' or 'gauss_newton', got {self.solver!r}")
        if min(self.rho1, self.rho2, self.rho_y) < 0 or not self.eta > 0 or not (self.y_scale > 0 and self.u_scale > 0):
            raise ConfigError("weights must be >= 0 and eta, y_scale, u_scale > 0")
        if self.iterations is None:
            self.iterations = 1 if self.solver == "paper" else 10
        if self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1, got {self.iterations}")
        dtype = getattr(self.predictor, "dtype", torch.float64)
        vec = lambda v: torch.as_tensor(v, dtype=dtype).expand(6).clone()  # noqa: E731
        b = {"u_min": vec(self.u_min), "u_max": vec(self.u_max), "du_max": vec(self.du_max),
             "y_min": vec(self.y_min), "y_max": vec(self.y_max)}
        bad = (b["u_min"] > b["u_max"]).any() | (b["du_max"] <= 0).any() | (b["y_min"] > b["y_max"]).any()
        if bool(bad):
            raise ConfigError("need u_min <= u_max, du_max > 0 and y_min <= y_max")
        fixed = sorted(set(int(leg) for leg in self.fixed_forces))
        if any(not 1 <= leg <= 6 for leg in fixed) or len(fixed) == 6:
            raise ConfigError(f"fixed_forces must be distinct legs 1..6 leaving at least one free, got {self.fixed_forces}")
        self.fixed_forces = tuple(fixed)
        b["free"] = torch.ones(6, dtype=torch.bool)
        b["free"][[leg - 1 for leg in fixed]] = False
        b["seed"] = self.expand(torch.eye(self.hu * 6, dtype=dtype).reshape(-1, self.hu, 6)).flatten(1).T.numpy()  # ∂F/∂U
        self._bounds = b

    # ------------------------------------------------------------------------------ pieces
    @property
    def dtype(self) -> torch.dtype:
        return self._bounds["u_min"].dtype

    def expand(self, U: Tensor) -> Tensor:
        """``(..., B, H_u, 6) → (..., B, H_p, 6)``, the last planned input held beyond ``H_u``."""
        idx = torch.clamp(torch.arange(self.hp), max=self.hu - 1)
        return U[..., idx, :]

    def clip_previous(self, u_prev: Tensor) -> Tensor:
        """``u(t−1)`` put inside the box (non-finite entries to the box clamp of 0)."""
        u = torch.nan_to_num(u_prev.to(self.dtype), nan=0.0)
        return torch.minimum(torch.maximum(u, self._bounds["u_min"]), self._bounds["u_max"])

    def project(self, U: Tensor, u_prev: Tensor) -> Tensor:
        """Sequential rate-then-box clipping along the horizon (``u_prev`` inside the box), (B, H_u, 6)."""
        b, prev, rows = self._bounds, u_prev, []
        for j in range(U.shape[1]):
            lo = torch.maximum(b["u_min"], prev - b["du_max"])
            hi = torch.minimum(b["u_max"], prev + b["du_max"])
            u = torch.where(torch.isnan(U[:, j]) | ~b["free"], prev, U[:, j])  # fixed legs hold u(t−1)
            prev = torch.minimum(torch.maximum(u, lo), hi)
            rows.append(prev)
        return torch.stack(rows, dim=1)

    def predict(self, U: Tensor) -> Tensor:
        """Ŷ (..., B, H_p, 6) of the ``H_u`` decision rows ``U (..., B, H_u, 6)``."""
        return self.predictor.predict(self.expand(U))

    def jacobian(self, U: Tensor) -> tuple[Tensor, Tensor]:
        """``Ŷ (B, H_p, 6)`` and ``∂Ŷ/∂U (B, H_p·6, H_u·6)`` by reverse-mode autograd at ``U (B, H_u, 6)``.

        One forward pass on ``U`` replicated ``H_p·6`` times along a new leading axis (replica ``i``
        carries output ``i``'s adjoint) and one backward pass: the same numbers as a vmapped
        ``jacrev``, without per-op vmap overhead (the plant model is many small ops, so a batch of
        ``18·B`` rows costs about as much as one row).
        """
        batch, n_out = U.shape[0], self.hp * 6
        with torch.enable_grad():
            reps = U.detach().unsqueeze(0).repeat(n_out, 1, 1, 1).requires_grad_(True)  # (n_out, B, H_u, 6)
            Y = self.predict(reps).reshape(n_out, batch, n_out)  # (n_out, B, H_p·6)
            select = torch.eye(n_out, dtype=Y.dtype).unsqueeze(1)  # (n_out, 1, n_out)
            (g,) = torch.autograd.grad((Y * select).sum(), reps, allow_unused=True)
        g = torch.zeros_like(reps) if g is None else g
        return Y[0].detach().reshape(batch, self.hp, 6), g.reshape(n_out, batch, -1).permute(1, 0, 2)

    def linearise(self, U: Tensor, jacobian: bool = True) -> tuple[Tensor, Tensor | None]:
        """``Ŷ (..., B, H_p, 6)`` and ``∂Ŷ/∂U (B, H_p·6, H_u·6)`` (``jacobian=False``: None), through the
        predictor's fast path (``linearise``, :mod:`hcdrnn.control.sensitivity`) where it has one and
        ``fast`` is set, else by autograd (:meth:`jacobian`, the reference) and :meth:`predict`."""
        out = None
        if self.fast and callable(getattr(self.predictor, "linearise", None)):
            seed = self._bounds["seed"] if jacobian else None
            out = self.predictor.linearise(self.expand(U).detach().numpy(), seed)
        if out is not None:
            return torch.from_numpy(out[0]), None if out[1] is None else torch.from_numpy(out[1])
        if jacobian:
            return self.jacobian(U)
        with torch.no_grad():
            return self.predict(U), None

    def residuals(self, U: Tensor, Y: Tensor, R: Tensor, u_prev: Tensor) -> tuple[Tensor, Tensor]:
        """Residual vector ``r`` (B, m) with ``J = ‖r‖²``, and the active output-bound mask (B, H_p·6)."""
        b = self._bounds
        e = (R - Y) / self.y_scale * math.sqrt(self.rho1)  # (B, H_p, 6)
        du = torch.diff(torch.cat([u_prev.unsqueeze(1), U], dim=1), dim=1) / self.u_scale * math.sqrt(self.rho2)
        above, below = torch.relu(Y - b["y_max"]), torch.relu(b["y_min"] - Y)
        w = (above - below) / self.y_scale * math.sqrt(self.rho_y)  # (B, H_p, 6)
        active = ((above > 0) | (below > 0)).reshape(Y.shape[0], -1)
        return torch.cat([e.flatten(1), du.flatten(1), w.flatten(1)], dim=1), active

    def cost(self, U: Tensor, R: Tensor, u_prev: Tensor, Y: Tensor | None = None) -> Tensor:
        """``J(U)`` (B,) at decision rows ``U`` for targets ``R (B, H_p, 6)``."""
        Y = self.predict(U) if Y is None else Y
        return self.residuals(U, Y, R, u_prev)[0].square().sum(1)

    def _structure(self, n: int, dtype: torch.dtype) -> dict[str, Tensor]:
        """Constant matrices of ``n = H_u·6`` decision variables (built once per size and dtype): the
        increment map ``D`` (Δu = D U − [u(t−1); 0]), the constraint rows ``C = [D; I]`` and ``C Cᵀ``, the
        repeated bounds, the rows of free legs and the LM block ``√λ I``."""
        cache = self._bounds.setdefault("structure", {})
        if (n, dtype) not in cache:
            b, hu = self._bounds, n // 6
            eye = torch.eye(n, dtype=dtype)
            D = eye - torch.diag(torch.ones(n - 6, dtype=dtype), -6)
            C = torch.cat([D, eye])  # constraint rows (2n, n): rates, then box
            cache[n, dtype] = {"eye": eye, "D": D, "C": C, "CCt": C @ C.T, "rows": torch.arange(2 * n),
                               "du": b["du_max"].to(dtype).repeat(hu), "u_min": b["u_min"].to(dtype).repeat(hu),
                               "u_max": b["u_max"].to(dtype).repeat(hu), "use": b["free"].repeat(2 * hu),
                               "lm": math.sqrt(self.damping) * eye}
        return cache[n, dtype]

    def _residual_jacobian(self, jac: Tensor, active: Tensor) -> Tensor:
        """``∂r/∂U`` (B, m, H_u·6) from ``∂Ŷ/∂U`` and the active bound mask."""
        n = jac.shape[-1]
        a_e = -math.sqrt(self.rho1) / self.y_scale * jac
        a_d = (math.sqrt(self.rho2) / self.u_scale * self._structure(n, jac.dtype)["D"]).expand(jac.shape[0], n, n)
        a_w = math.sqrt(self.rho_y) / self.y_scale * active.unsqueeze(-1).to(jac.dtype) * jac
        a = torch.cat([a_e, a_d, a_w], dim=1)
        if self.fixed_forces:  # held legs are no decision variables: no columns, so no step along them
            a = a * self._bounds["free"].repeat(n // 6).to(a.dtype)
        return a

    # ------------------------------------------------------------------------------ solve
    def solve(self, reference: Tensor, u_prev: Tensor, initial_guess: Tensor | None = None) -> NMPCResult:
        """Minimise ``J`` from the predictor's current context.

        Parameters
        ----------
        reference
            ``(B, H_p, 6)`` targets ``R(t+1) … R(t+H_p)``.
        u_prev
            ``(B, 6)`` the force applied over the last interval, ``u(t−1)`` (put inside the box).
        initial_guess
            ``(B, H_u, 6)`` warm start (default: ``u(t−1)`` held); projected first.
        """
        start = time.perf_counter()
        if self.fast and self.fast_solver and callable(getattr(self.predictor, "linearise", None)):
            out = _NumpySolver.of(self).solve(reference, u_prev, initial_guess)
            if out is not None:  # None: the predictor has no fast path in its set-up, or a singular system
                U, Y, cost, iterations, converged, outside = out
                return NMPCResult(U, Y, cost, iterations, converged, time.perf_counter() - start, outside)
        R = reference.to(self.dtype)
        u_prev = self.clip_previous(u_prev)
        U = u_prev.unsqueeze(1).repeat(1, self.hu, 1) if initial_guess is None else initial_guess.to(self.dtype)
        U = self.project(U, u_prev)
        run = self._paper if self.solver == "paper" else self._gauss_newton
        U, Y, iterations, converged = run(U, R, u_prev)
        cost = self.cost(U, R, u_prev, Y)
        b = self._bounds
        outside = int(((Y > b["y_max"]) | (Y < b["y_min"])).sum())
        return NMPCResult(U, Y, cost, iterations, converged, time.perf_counter() - start, outside)

    def _paper(self, U: Tensor, R: Tensor, u_prev: Tensor) -> tuple[Tensor, Tensor, int, Tensor]:
        gain = self.eta / (1.0 + self.eta * self.rho2)
        b = self._bounds
        converged = torch.zeros(U.shape[0], dtype=torch.bool)
        for it in range(1, self.iterations + 1):
            Y, jac = self.linearise(U)
            e = ((R - Y) / self.y_scale).flatten(1)  # (B, n_out), scaled
            w = ((torch.relu(Y - b["y_max"]) - torch.relu(b["y_min"] - Y)) / self.y_scale).flatten(1)
            js = jac * (self.u_scale / self.y_scale)  # ∂(Ŷ/y_scale)/∂(U/u_scale)
            step = gain * (js.transpose(1, 2) @ (self.rho1 * e - self.rho_y * w).unsqueeze(-1)).squeeze(-1)
            new = self.project(U + self.u_scale * step.reshape(U.shape), u_prev)
            converged = (new - U).abs().flatten(1).amax(1) <= self.tol
            U = new
            if bool(converged.all()):
                break
        Y = self.linearise(U, jacobian=False)[0]
        return U, Y, it, converged

    def _least_squares(self, A: Tensor, r: Tensor) -> Tensor:
        """``argmin_δ ‖r + A δ‖² + λ‖δ‖²`` (B, n), by least squares on the stacked system."""
        batch, n = A.shape[0], A.shape[-1]
        lm = self._structure(n, A.dtype)["lm"].expand(batch, n, n)
        rhs = torch.cat([-r, torch.zeros(batch, n, dtype=r.dtype)], dim=1).unsqueeze(-1)
        return torch.linalg.lstsq(torch.cat([A, lm], dim=1), rhs).solution.squeeze(-1)

    def _active_set_step(self, U: Tensor, r: Tensor, A: Tensor, u_prev: Tensor, rounds: int = 10) -> Tensor:
        """A feasible Gauss–Newton step ``δ`` (B, H_u, 6): the minimiser of the model
        ``‖r + A δ‖² + λ‖δ‖²`` over the force box *and* the rate limits.

        Both are linear constraints ``l ≤ C δ ≤ h`` on the step, ``C = [D; I]``: the increments
        ``D (U + δ) − u(t−1) e₀`` within ``±Δu_max`` and ``U + δ`` within ``[u_min, u_max]``. The model
        is solved on them by a primal active-set method from ``δ = 0`` (``U`` is feasible), batched
        over rows: each round solves the equality-constrained model on the working set (null-space
        form: ``δ = δ_p + P y``, ``P`` the projector onto the working rows' null space, ``y`` by
        :meth:`_least_squares` on ``A P``), then moves towards that minimiser up to the first
        constraint it would cross (added to the working set) or, unblocked, drops the working
        constraint with the most wrongly signed multiplier; a row stops when every multiplier has
        the right sign (the exact constrained minimiser). Every round keeps ``δ`` feasible and the
        model non-increasing, so a row stopped by ``rounds`` still gets a feasible descent step.

        The working set starts from the constraints active at ``δ = 0`` that the steepest descent
        pushes against, kept linearly independent (on a leg, working rows form a graph on
        ``ground, 0 … H_u−1``; a box row is skipped where rate rows already tie its sample to the
        ground); constraints added later are independent of the working set by construction (they
        block a direction in its null space). Held legs (``fixed_forces``) have no columns in ``A``
        and no constraint rows: their step is 0. The feasible set is convex, so ``U + α δ`` stays
        feasible for ``α ≤ 1`` (the line search).
        """
        batch, n = A.shape[0], A.shape[-1]
        dt = A.dtype
        hu, m = n // 6, 2 * n
        k = self._structure(n, dt)
        eye, D, C, CCt, use, rows = k["eye"], k["D"], k["C"], k["CCt"], k["use"], k["rows"]
        Uf = U.flatten(1)
        v = Uf @ D.T - torch.cat([u_prev, torch.zeros(batch, n - 6, dtype=dt)], 1)
        lo = torch.cat([-k["du"] - v, k["u_min"] - Uf], 1).clamp(max=0)  # (B, 2n) bounds of C δ; δ = 0 feasible
        hi = torch.cat([k["du"] - v, k["u_max"] - Uf], 1).clamp(min=0)
        rel = max(1e-12, 64 * torch.finfo(dt).eps)  # activity and blocking tolerance (relative)
        scale = 1.0 + torch.maximum(Uf.abs().amax(1), u_prev.abs().amax(1)).unsqueeze(-1)  # N (bounds may be ±inf)
        g0 = (A.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1)  # ½∇ of the model at δ = 0
        H = A.transpose(1, 2) @ A + self.damping * eye
        slope = g0 @ C.T
        # the working set at δ = 0 (state −1: at the lower bound, +1: at the upper one, 0: off)
        state = torch.where(use & (lo >= -rel * scale) & (slope > 0), -1, 0)
        state = torch.where(use & (hi <= rel * scale) & (lo < -rel * scale) & (slope < 0), 1, state)
        grounded = torch.zeros(batch, 6, dtype=torch.bool)  # independence: scan each leg's chain
        for j in range(hu):
            rate, box = slice(6 * j, 6 * j + 6), slice(n + 6 * j, n + 6 * j + 6)
            grounded = (grounded if j else torch.ones_like(grounded)) & (state[:, rate] != 0)
            state[:, box] = torch.where(grounded, 0, state[:, box])
            grounded = grounded | (state[:, box] != 0)
        delta = torch.zeros(batch, n, dtype=dt)
        c = torch.zeros(batch, m, dtype=dt)  # C δ
        done = torch.zeros(batch, dtype=torch.bool)
        for _ in range(rounds):
            work = (state != 0).to(dt)
            Cm = C * work.unsqueeze(-1)  # working rows; the others 0
            G = CCt * (work.unsqueeze(-1) * work.unsqueeze(1)) + torch.diag_embed(1.0 - work)  # C_W C_Wᵀ, 1 off it
            target = torch.where(state < 0, lo, torch.where(state > 0, hi, 0.0))
            X = torch.linalg.solve_ex(G, torch.cat([Cm, target.unsqueeze(-1)], -1), check_errors=False)[0]
            GC = X[..., :n]  # (B, 2n, n)
            P = eye - Cm.transpose(1, 2) @ GC  # projector onto the null space of C_W
            dp = (Cm.transpose(1, 2) @ X[..., n:]).squeeze(-1)  # C_W δ_p = the bounds
            y = self._least_squares(A @ P, r + (A @ dp.unsqueeze(-1)).squeeze(-1))
            p = dp + (P @ y.unsqueeze(-1)).squeeze(-1) - delta  # towards the working set's minimiser
            q = p @ C.T  # (B, 2n)
            eps = rel * (1.0 + p.abs().amax(1, keepdim=True))
            room = torch.where(q < 0, c - lo, hi - c).clamp(min=0)
            ratio = torch.where(use & (state == 0) & (q.abs() > eps), room / q.abs().clamp(min=eps), math.inf)
            alpha, block = ratio.min(1)
            blocked = (alpha < 1) & ~done
            alpha = torch.where(done, 0.0, alpha.clamp(max=1.0)).unsqueeze(-1)
            delta, c = delta + alpha * p, c + alpha * q
            hit = (rows == block.unsqueeze(-1)) & blocked.unsqueeze(-1)
            state = torch.where(hit, torch.where(q < 0, -1, 1), state)
            # unblocked rows sit at the working set's minimiser: the multipliers of ½∇ = C_Wᵀ ν must
            # be ≥ 0 on lower bounds and ≤ 0 on upper ones; drop the worst offender
            grad = g0 + (H @ delta.unsqueeze(-1)).squeeze(-1)
            wrong = state * (GC @ grad.unsqueeze(-1)).squeeze(-1)  # > 0: wrongly signed
            worst, drop = wrong.max(1)
            check = ~blocked & ~done
            release = check & (worst > max(1e-9, 1e3 * torch.finfo(dt).eps) * (1.0 + grad.abs().amax(1)))
            state = torch.where((rows == drop.unsqueeze(-1)) & release.unsqueeze(-1), 0, state)
            done = done | (check & ~release)
            if bool(done.all()):
                break
        return self.project(U + delta.reshape(U.shape), u_prev) - U

    def _gauss_newton(self, U: Tensor, R: Tensor, u_prev: Tensor) -> tuple[Tensor, Tensor, int, Tensor]:
        batch, n = U.shape[0], U.shape[1] * 6
        converged = torch.zeros(batch, dtype=torch.bool)
        Y = None
        for it in range(1, self.iterations + 1):
            Y, jac = self.linearise(U)
            r, active = self.residuals(U, Y, R, u_prev)
            cost0 = r.square().sum(1)  # (B,)
            A = self._residual_jacobian(jac, active)  # (B, m, n)
            ok = torch.isfinite(A).flatten(1).all(1) & torch.isfinite(r).all(1)
            A, r = torch.where(ok[:, None, None], A, 0.0), torch.where(ok[:, None], r, 0.0)
            delta = self._active_set_step(U, r, A, u_prev, rounds=4 * n)  # ≤ n adds, and the drops
            full = U + delta
            done = converged | ~ok
            U_new, Y_new, step_converged = U.clone(), Y.clone(), torch.zeros(batch, dtype=torch.bool)
            accepted = torch.zeros(batch, dtype=torch.bool)
            # Candidates U + α·δ, α = 1, 1/2, …: the full step is evaluated alone (usually accepted), the
            # backtracks, if needed, all in one batched predictor call (rows are independent, and a batch of
            # candidates costs about as much as one); the acceptance logic is the sequential one.
            alphas = [0.5**i for i in range(self.max_backtracks + 1)]
            cands = [self.project(U + delta, u_prev)]
            preds = [self.linearise(cands[0], jacobian=False)[0]]
            for i, alpha in enumerate(alphas):
                if i == 1:  # the full step did not settle every row: evaluate all the backtracks at once
                    rest = torch.stack([U + a * delta for a in alphas[1:]])  # (K, B, H_u, 6)
                    rest = self.project(rest.reshape(-1, *U.shape[1:]), u_prev.repeat(len(alphas) - 1, 1))
                    rest = rest.reshape(len(alphas) - 1, *U.shape)
                    Yr = self.linearise(rest, jacobian=False)[0]
                    cands += list(rest.unbind(0))
                    preds += list(Yr.unbind(0))
                cand, Yc = cands[i], preds[i]
                step = (cand - U).flatten(1)
                model = (r + (A @ step.unsqueeze(-1)).squeeze(-1)).square().sum(1)
                pred = cost0 - model  # Gauss–Newton model decrease of the projected step
                cc = self.residuals(cand, Yc, R, u_prev)[0].square().sum(1)
                good = torch.isfinite(cc) & (pred > 0) & (cost0 - cc >= 1e-4 * pred) & ~done & ~accepted
                take = good[:, None, None]
                U_new, Y_new = torch.where(take, cand, U_new), torch.where(take, Yc, Y_new)
                exact = (alpha == 1.0) & torch.isclose(cand, full, rtol=0, atol=1e-12).flatten(1).all(1)
                exact &= ((cost0 - cc) - pred).abs() <= self.tol * (1 + cost0)
                small = step.abs().amax(1) <= self.tol
                step_converged |= good & (exact | small)
                accepted |= good
                if bool((accepted | done).all()):
                    break
            # a row with no acceptable step and a tiny model decrease is at a constrained stationary point
            # (the step minimises the model over the feasible set, so the decrease is ≥ 0 up to rounding;
            # a clearly negative one is a failed step, not convergence)
            stalled = ~accepted & ~done & ok
            full_model = (r + (A @ delta.flatten(1).unsqueeze(-1)).squeeze(-1)).square().sum(1)
            tiny = (cost0 - full_model).abs() <= self.tol * (1 + cost0)
            converged = converged | step_converged | (stalled & tiny)
            finished = converged | ~ok | stalled
            U, Y = U_new, Y_new
            if bool(finished.all()):
                break
        return U, Y, it, converged


class NMPCController:
    """The NMPC as a :class:`~hcdrnn.control.base.Controller` (``horizon = H_p``).

    Each ``step``: (1) ``u(t−1)`` = the measurement's ``last_forces`` (non-finite entries: the force
    this controller returned last; at the first step after ``reset``, ``initial_force`` if given),
    put inside the box; (2) ``predictor.observe(measurement, u(t−1))``; (3) solve with targets
    ``reference.pose[:, 1:H_p+1]`` warm-started from the shifted previous plan; (4) return ``u(t)``.

    The forces returned are always finite, inside ``[u_min, u_max]`` and within ``Δu_max`` of
    ``u(t−1)``: rows whose measurement, reference, predictions or solution are non-finite, and all
    rows when the predictor or solver raises one of :data:`NUMERICAL_FAILURES`, hold ``u(t−1)``
    (``StepInfo.fallback``, ``info.extra["fallback_rows"]``; the reason in ``info.extra["error"]``);
    ``fallbacks`` counts such rows over the run, and the controller carries on planning at the next
    step. Any other exception (a bug, a predictor of the wrong shape) propagates.

    Parameters
    ----------
    problem
        The :class:`NMPCProblem`.
    initial_force
        ``u(−1)``, (6,) or (B, 6), assumed at the first step (the harness reports zeros before its
        first step, which would rate-limit a hovering platform into a fall); e.g. the
        inverse-dynamics forces at the initial state.
    reference_smoothing
        ``α ∈ [0, 1)``, one number or one per batch row: the cost tracks the *reference trajectory* of predictive control (Richalet's
        PFC, Clarke's GPC) ``r(t+k) = w(t+k) − α^k (w(t) − y(t))``, which leaves the path ``w`` where
        it is and lets the current error decay geometrically over the horizon instead of asking for
        it to vanish at once. ``α = 0`` (the default, the paper) tracks ``w`` itself. The closed-loop
        error is always measured against ``w``.
    prehistory
        ``(poses, forces)``, each ``(B or 1, L, 6)``: ``y(−L) … y(−1)`` and ``u(−L) … u(−1)``, handed to
        the predictor's ``prime`` by every ``reset`` (at the first step instead where its rows do not fit
        the batch of that ``reset``, e.g. the construction's ``B = 1``), so that its history (and
        recurrent state) starts consistent with a plant already moving, and the first step costs what the
        others do; ``forces[:, -1]`` should be ``initial_force``. None (default): the predictor assumes the
        plant at rest before the first step.
    disturbance_gain
        ``κ ∈ [0, 1]``, offset-free tracking (0, the default: off). The one-step prediction error
        ``e(t) = y(t) − ŷ(t|t−1)`` (the previous solve's first prediction) is filtered,
        ``d(t) = d(t−1) + κ (e(t) − d(t−1))``, and carried over the horizon as ``ŷ(t+k) + c_k d(t)``: the
        cost's targets become ``R(t+k) − c_k d(t)``, so the Jacobian and the solver are unchanged.
    disturbance_profile
        ``c_k``: ``"integrating"`` (default) ``k(k+1)/2``, how a constant force bias on a double
        integrator grows in a model that reads the measured poses; ``"constant"`` 1, an output offset.
    """

    def __init__(self, problem: NMPCProblem, *, initial_force: Tensor | None = None,
                 reference_smoothing: float | Sequence[float] | Tensor = 0.0,
                 prehistory: tuple[Tensor, Tensor] | None = None, disturbance_gain: float = 0.0,
                 disturbance_profile: str = "integrating") -> None:
        if prehistory is not None and not callable(getattr(problem.predictor, "prime", None)):
            raise ConfigError(f"{type(problem.predictor).__name__} has no prime(): it cannot take a prehistory")
        if not 0.0 <= disturbance_gain <= 1.0:
            raise ConfigError(f"disturbance_gain must lie in [0, 1], got {disturbance_gain}")
        k = torch.arange(1, problem.hp + 1, dtype=problem.dtype)
        profiles = {"integrating": k * (k + 1) / 2, "constant": torch.ones_like(k)}
        if disturbance_profile not in profiles:
            raise ConfigError(f"disturbance_profile must be one of {sorted(profiles)}, got {disturbance_profile!r}")
        self.prehistory = prehistory
        self.disturbance_gain = float(disturbance_gain)
        self._profile = profiles[disturbance_profile].numpy()  # c_k, (H_p,)
        alpha = torch.as_tensor(reference_smoothing, dtype=problem.dtype).reshape(-1)  # (1,) or (B,)
        if alpha.numel() == 0 or not bool(((alpha >= 0) & (alpha < 1)).all()):
            raise ConfigError(f"reference_smoothing must lie in [0, 1) (a number or one per row), got {reference_smoothing}")
        self.problem = problem
        self.horizon = problem.hp
        self.initial_force = initial_force
        self.reference_smoothing = alpha
        self.reset()

    def reset(self, batch: int = 1) -> None:
        self.problem.predictor.reset(batch)
        _NumpySolver.of(self.problem).warm_start = None  # each run starts the interior point cold
        self._prime_pending = self.prehistory is not None
        if self._prime_pending and self.prehistory[0].shape[0] in (1, batch):  # (else at the first step)
            self._prime()
        self._plan: np.ndarray | None = None  # (B, H_u, 6) last plan (or the hold)
        self._last: np.ndarray | None = None  # (B, 6) forces returned last
        self.output_violations = 0  # predicted output-bound violations, summed over steps
        self.fallbacks = 0  # batch rows that held u(t−1) instead of the solution, summed over steps
        self.disturbance: Tensor | None = None  # (B, 6) the estimate d(t) (disturbance_gain > 0)
        self._predicted: np.ndarray | None = None  # (B, 6) ŷ(t+1|t) of the last solve (NaN: none)

    def _prime(self) -> None:
        self.problem.predictor.prime(*self.prehistory)
        self._prime_pending = False

    def _previous_force(self, measurement: Measurement) -> np.ndarray:
        """``u(t−1)`` (B, 6) put inside the box: the measurement's ``last_forces``, its non-finite entries the forces
        returned last (at the first step after ``reset``, ``initial_force`` if given); the box clamp is
        :meth:`_NumpySolver.clip_previous`, the NumPy twin of :meth:`NMPCProblem.clip_previous`."""
        p = self.problem
        if self._last is None and self.initial_force is not None:
            u = torch.as_tensor(self.initial_force, dtype=p.dtype).expand_as(measurement.last_forces)
        else:
            u = measurement.last_forces
        u = to_numpy(u, p.dtype).reshape(-1, 6)
        if self._last is not None:
            finite = np.isfinite(u)
            if not _every(finite):
                u = np.where(finite, u, self._last)
        return _NumpySolver.of(p).clip_previous(u)

    def _targets(self, measurement: Measurement, reference: ReferenceWindow) -> np.ndarray:
        """``R(t+1) … R(t+H_p)`` (B, H_p, 6): the path, or its reference trajectory (``reference_smoothing``)."""
        p = self.problem
        w = to_numpy(reference.pose, p.dtype)[:, : p.hp + 1]  # (B, H_p + 1, 6), row 0 at t
        alpha = self.reference_smoothing
        if not _some(to_numpy(alpha)):
            return w[:, 1:]
        error = w[:, 0] - to_numpy(measurement.pose, p.dtype).reshape(-1, 6)  # w(t) − y(t), (B, 6)
        error = np.where(np.isfinite(error), error, 0.0)
        decay = to_numpy(alpha[:, None] ** torch.arange(1, p.hp + 1, dtype=p.dtype))  # α^k, (1 or B, H_p)
        return w[:, 1:] - decay[..., None] * error[:, None, :]

    def _estimate(self, measurement: Measurement) -> np.ndarray:
        """``d(t)`` (B, 6) from the filtered one-step prediction error; rows without a valid error keep theirs."""
        y = to_numpy(measurement.pose, self.problem.dtype).reshape(-1, 6)
        if self.disturbance is None:
            self.disturbance = torch.zeros(y.shape, dtype=self.problem.dtype)
        d = to_numpy(self.disturbance)
        if self._predicted is not None:
            new = d + self.disturbance_gain * ((y - self._predicted) - d)
            d = np.where(np.isfinite(new), new, d)
            self.disturbance = torch.from_numpy(d)
        return d

    def step(self, measurement: Measurement, reference: ReferenceWindow) -> tuple[Tensor, StepInfo]:
        start = time.perf_counter()
        p = self.problem
        u_prev = self._previous_force(measurement)  # (B, 6), inside the box
        batch = u_prev.shape[0]
        result, error = None, ""
        ok = np.zeros(batch, dtype=bool)
        if self._prime_pending:  # outside the fallback: a pre-history that does not fit is a configuration error
            self._prime()
        try:
            previous = torch.from_numpy(u_prev)
            p.predictor.observe(measurement, previous)
            R = self._targets(measurement, reference)  # (B, H_p, 6) targets R(t+1) … R(t+H_p)
            if self.disturbance_gain > 0:
                R = R - self._profile[:, None] * self._estimate(measurement)[:, None, :]
            warm = None if self._plan is None else np.concatenate([self._plan[:, 1:], self._plan[:, -1:]], 1)
            result = p.solve(torch.from_numpy(R), previous, None if warm is None else torch.from_numpy(warm))
            ok = _finite_rows(batch, measurement.pose, measurement.pose_dot, R, result.U, result.Y, result.cost)
        except NUMERICAL_FAILURES as exc:  # the numbers failed: hold the last feasible input
            error = f"{type(exc).__name__}: {exc}"
        # the rest in NumPy (the same operations as NMPCProblem.project and expand, a few µs each)
        npy = _NumpySolver.of(p)
        if result is not None and _every(ok):
            plan = to_numpy(result.U)
        else:
            hold = np.repeat(u_prev[:, None], p.hu, 1)
            plan = hold if result is None else np.where(ok[:, None, None], to_numpy(result.U), hold)
        plan = npy.project(plan, u_prev)  # belt and braces: inside the box and rate set whatever happened
        try:
            p.predictor.commit(torch.from_numpy(plan[:, npy.idx]))
        except NUMERICAL_FAILURES as exc:  # pragma: no cover - a predictor whose state update failed numerically
            error = error or f"{type(exc).__name__}: {exc}"
        self._plan, self._last = plan, plan[:, 0]
        if self.disturbance_gain > 0:  # ŷ(t+1|t) of the plan applied, for the next step's error
            self._predicted = (np.full((batch, 6), math.nan, dtype=u_prev.dtype) if result is None
                               else np.where(ok[:, None], to_numpy(result.Y)[:, 0], math.nan))
        if result is not None:
            self.output_violations += result.output_violations
        bad = batch - np.count_nonzero(ok)
        self.fallbacks += bad
        info = StepInfo(
            solve_time=time.perf_counter() - start,
            iterations=0 if result is None else result.iterations,
            converged=bad == 0 and result is not None and _every(to_numpy(result.converged)),
            fallback=bad > 0,
            extra={"fallback_rows": bad, "error": error,
                   "cost": None if result is None else result.cost.detach(),
                   "output_violations": 0 if result is None else result.output_violations},
        )
        return torch.from_numpy(plan[:, 0]), info


def _finite_rows(batch: int, *arrays: Tensor | np.ndarray) -> np.ndarray:
    """(B,) bool: the rows in which every entry of every one of ``arrays`` (leading axis B) is finite."""
    rows = [(to_numpy(x) if isinstance(x, Tensor) else x).reshape(batch, -1) for x in arrays]
    finite = np.isfinite(np.concatenate(rows, 1))
    return np.ones(batch, dtype=bool) if _every(finite) else finite.all(1)


@functools.cache
def _residual_scales(hp6: int, n: int, dtype: np.dtype, y_scale: float, u_scale: float, rho1: float, rho2: float,
                     rho_y: float) -> tuple[np.ndarray, np.ndarray]:
    """Per entry of the residual vector ``[e; Δu; w]`` (``hp6``, ``n``, ``hp6`` entries): its part's unit
    (``y_scale``, ``u_scale``, ``y_scale``) and weight (``√ρ₁``, ``√ρ₂``, ``√ρ_y``), (m,) each in ``dtype``."""
    parts = ((hp6, y_scale, rho1), (n, u_scale, rho2), (hp6, y_scale, rho_y))
    unit = np.concatenate([np.full(size, scale, dtype=dtype) for size, scale, _ in parts])
    weight = np.concatenate([np.full(size, math.sqrt(rho), dtype=dtype) for size, _, rho in parts])
    return unit, weight


def _every(x: np.ndarray) -> bool:
    """``x.all()``, by a count of the nonzero entries (cheaper than a reduction on small arrays)."""
    return np.count_nonzero(x) == x.size


def _some(x: np.ndarray) -> bool:
    """``x.any()``, by a count of the nonzero entries."""
    return np.count_nonzero(x) > 0


@functools.cache
def _backtracks(count: int) -> tuple[float, ...]:
    """The line search's step lengths ``1, 1/2, …, 2^−count``."""
    return tuple(0.5**i for i in range(count + 1))


@functools.cache
def _tolerances(dtype: np.dtype) -> tuple[float, float]:
    """The active-set solve's relative tolerances in ``dtype``: activity and blocking, and multiplier release."""
    eps = float(np.finfo(dtype).eps)
    return max(1e-12, 64 * eps), max(1e-9, 1e3 * eps)


WARM_FLOOR = 0.03  # a warm start's slacks and multipliers at least this share of their scale
IPM_ITERATIONS = 40  # the interior point's Newton steps at most
IPM_CORRECTIONS = 2  # primal–dual updates of a named set that fails its check, at most


class _QP(NamedTuple):
    """One Gauss–Newton model ``‖r + A δ‖² + λ‖δ‖²`` over ``lo ≤ C δ ≤ hi``, as the active-set rounds use it."""

    lo: np.ndarray  # (B, 2n) bounds of C δ, lo ≤ 0 ≤ hi
    hi: np.ndarray
    g0: np.ndarray  # (B, n) ½∇ at δ = 0, Aᵀr
    H: np.ndarray  # (B, n, n) AᵀA + λI
    R0: np.ndarray  # (B, n, n) A = Q₀R₀
    b0: np.ndarray  # (B, n) Q₀ᵀr
    sqrt_damping: float
    rel: float  # activity and blocking tolerance (relative)
    release_tol: float  # multiplier release tolerance (relative)


class _NumpySolver:
    """The solvers of :class:`NMPCProblem` in NumPy, for predictors with a fast path (``linearise``).

    The same algorithms as the torch methods (the reference, ``fast_solver=False``): :meth:`project`,
    :meth:`residuals`, the residual Jacobian, the Gauss–Newton iteration with its line search (the
    backtracks as one batch) and the paper's update, step for step; a few dozen NumPy calls per iteration
    instead of hundreds of torch ops. The active-set solve reaches the same minimiser of the model (unique:
    ``H = AᵀA + λI`` is positive definite and the feasible set convex) by another route:

    * where no limit blocks the free step ``−H⁻¹g₀`` (the usual case on smooth paths), that step is the
      answer, taken without any round;
    * else an interior-point solve of the same model names the limits active at its minimiser (Mehrotra's
      method: 6–20 Newton steps on the step path, started from the previous solve's slacks and multipliers
      where there was one), and a range-space check confirms that set (the set's minimiser, with one step of
      iterative refinement, meets every other limit and every multiplier is rightly signed: the KKT
      conditions). These three, with the step's bounds, are one compiled call per Gauss–Newton iteration
      (:func:`qp_kernel.box_rate_step`, numba: no NumPy dispatch, no allocation). Where the check fails
      (degenerate limits; none of the 103 such steps of the step path), the primal active-set rounds of the
      reference start from the named set (:meth:`_crash`) instead of ``δ = 0``, where the reference adds one
      limit per round (up to 2·H_u·6 of them at a raw step of the reference), and end, as the reference's, at
      the exact constrained minimiser;
    * each round's least squares is on ``R₀`` (``A = Q₀R₀`` once per iteration; ``H_u·6`` rows instead of
      ``A``'s), by QR (the reference: ``torch.linalg.lstsq``), and a working set's system on its rows only.

    The projection returns the box clip when it already meets the rate limits (then the sequential clip's
    result). Both agree to rounding (``tests/test_fast_solver.py``: 1e−10 in U, Ŷ and J, the same active
    limits, iterations and convergence flags, on random problems with binding box, rate and output limits,
    B = 1 and B > 1, fixed legs, both solvers, arrays and ARX; and the interior-point method's active set
    equal to the reference minimiser's on steps where most limits bind, with a warm start and without).
    """

    def __init__(self, problem: NMPCProblem) -> None:
        b = problem._bounds
        self.problem = problem
        to = lambda t: t.numpy().copy()  # noqa: E731
        self.u_min, self.u_max, self.du_max = to(b["u_min"]), to(b["u_max"]), to(b["du_max"])
        self.y_min, self.y_max = to(b["y_min"]), to(b["y_max"])
        self.held = ~b["free"].numpy()  # (6,) legs held at u(t−1)
        self.any_held = bool(self.held.any())
        self.seed = b["seed"]  # ∂F/∂U (H_p·6, H_u·6)
        self.idx = np.minimum(np.arange(problem.hp), problem.hu - 1)  # expand: rows of U per predictor row
        self.dtype = self.u_min.dtype
        n = problem.hu * 6
        k = problem._structure(n, problem.dtype)
        self.C = k["C"].numpy()  # (2n, n): rates, then box
        self.D = k["D"].numpy()
        self._rate_rows = (math.nan, None)  # (√ρ₂ / u_scale, the Δu residuals' rows of A), built on first use
        self.du, self.lo_u, self.hi_u = (k[key].numpy() for key in ("du", "u_min", "u_max"))
        self.lower = np.concatenate([-self.du, self.lo_u])  # bounds of C U − [u(t−1); 0; 0], (2n,)
        self.upper = np.concatenate([self.du, self.hi_u])
        self.use = k["use"].numpy()
        self.cols = np.tile(b["free"].numpy(), problem.hu).astype(self.dtype)  # free columns of A
        self.eye = np.eye(n, dtype=self.dtype)
        self.CCt = k["CCt"].numpy()
        live = np.tile(self.use, 2) & np.isfinite(np.concatenate([self.lower, self.upper]))  # limits that can bind
        self._rows, self._sign = qp_kernel.inequalities(live, self.dtype)
        self._use2 = np.ascontiguousarray(np.tile(self.use, 2))  # (2n,) the rows of optimised legs
        self._work = None  # the kernel's buffers: (key, outputs, scratch)
        self.warm_start: np.ndarray | None = None  # the rows whose last solve left a warm start (B,), or None
        self.newton_steps: np.ndarray | None = None  # the interior point's Newton steps per row, last solve
        qp_kernel.warm_up(self.dtype)  # the kernel loaded (or compiled) now, so that the first solve runs at speed

    @staticmethod
    def of(problem: NMPCProblem) -> "_NumpySolver":
        solver = problem._bounds.get("numpy")
        if solver is None:
            solver = problem._bounds["numpy"] = _NumpySolver(problem)
        return solver

    # ------------------------------------------------------------------ pieces (NumPy twins of the torch ones)
    def linearise(self, U: np.ndarray, jacobian: bool = True):
        return self._evaluate(U[..., self.idx, :], self.seed if jacobian else None)

    def _bind(self) -> bool:
        """Bind the predictor's fast path to its current context for one solve (its ``linearisation`` where it
        has one, else ``linearise``); False where there is none."""
        predictor = self.problem.predictor
        bind = getattr(predictor, "linearisation", None)
        self._evaluate = predictor.linearise if bind is None else bind()
        return self._evaluate is not None

    def clip_previous(self, u_prev: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(np.where(np.isnan(u_prev), 0.0, u_prev), self.u_min), self.u_max)

    def project(self, U: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """:meth:`NMPCProblem.project` of ``U (..., B, H_u, 6)``."""
        # the box clip is the answer when it meets the rate limits (then each row's interval holds it)
        if not self.any_held:
            boxed = np.minimum(np.maximum(U, self.u_min), self.u_max)
            if self._within_rates(boxed, u_prev):  # (a NaN fails the test)
                if U.shape[:-2] == u_prev.shape[:-1]:
                    return boxed
                return np.broadcast_to(boxed, np.broadcast_shapes(U.shape, u_prev.shape[:-1] + (1, 6))).copy()
        hold = self.any_held or _some(np.isnan(U))  # else the where below is the identity
        out, prev = np.empty(np.broadcast_shapes(U.shape, u_prev.shape[:-1] + (1, 6)), dtype=U.dtype), u_prev
        for j in range(U.shape[-2]):
            u = U[..., j, :]
            if hold:
                u = np.where(np.isnan(u) | self.held, prev, u)
            row = out[..., j, :]
            np.maximum(u, np.maximum(self.u_min, prev - self.du_max), out=row)
            np.minimum(row, np.minimum(self.u_max, prev + self.du_max), out=row)
            prev = row
        return out

    def _within_rates(self, U: np.ndarray, u_prev: np.ndarray) -> bool:
        """Whether every step of ``U (..., B, H_u, 6)`` from ``u_prev`` is within ``±Δu_max`` (False on a NaN)."""
        steps = np.empty(U.shape, dtype=np.result_type(U, u_prev))
        np.subtract(U[..., :1, :], u_prev[..., None, :], out=steps[..., :1, :])
        np.subtract(U[..., 1:, :], U[..., :-1, :], out=steps[..., 1:, :])
        return _every(np.abs(steps, out=steps) <= self.du_max)

    def residuals(self, U: np.ndarray, Y: np.ndarray, R: np.ndarray, u_prev: np.ndarray):
        """:meth:`NMPCProblem.residuals` with leading axes: ``r (..., B, m)`` and the active mask (..., B, H_p·6)."""
        r, above, below = self._residual_vector(U, Y, R, u_prev)
        return r, ((above > 0) | (below > 0)).reshape(*Y.shape[:-2], -1)

    def _residual_vector(self, U, Y, R, u_prev):
        """``r``, filled part by part in place and then scaled, each entry as the reference scales it (its part's
        ``/ y_scale · √ρ₁``, ``/ u_scale · √ρ₂``, ``/ y_scale · √ρ_y``), and the output bounds' excesses
        ``max(Ŷ − y_max, 0)``, ``max(y_min − Ŷ, 0)``."""
        p = self.problem
        lead, hp6, n = Y.shape[:-2], Y.shape[-2] * 6, U.shape[-2] * 6
        r = np.empty((*lead, 2 * hp6 + n), dtype=np.result_type(U, Y, R, u_prev))
        e, du = r[..., :hp6].reshape(Y.shape), r[..., hp6 : hp6 + n].reshape(U.shape)
        w = r[..., hp6 + n :].reshape(Y.shape)
        np.subtract(R, Y, out=e)
        np.subtract(U[..., :1, :], u_prev[..., None, :], out=du[..., :1, :])
        np.subtract(U[..., 1:, :], U[..., :-1, :], out=du[..., 1:, :])
        above, below = np.maximum(Y - self.y_max, 0.0), np.maximum(self.y_min - Y, 0.0)
        np.subtract(above, below, out=w)
        scale, weight = _residual_scales(hp6, n, r.dtype, p.y_scale, p.u_scale, p.rho1, p.rho2, p.rho_y)
        r /= scale
        r *= weight
        return r, above, below

    def cost(self, U, Y, R, u_prev) -> np.ndarray:
        r = self._residual_vector(U, Y, R, u_prev)[0]
        return np.einsum("...i,...i->...", r, r)

    def residual_jacobian(self, jac: np.ndarray, active: np.ndarray) -> np.ndarray:
        """``∂r/∂U (B, m, n)`` from ``∂Ŷ/∂U`` and the active bound mask, filled block by block."""
        p = self.problem
        batch, hp6, n = jac.shape
        scale = math.sqrt(p.rho2) / p.u_scale
        if self._rate_rows[0] != scale:
            self._rate_rows = (scale, scale * self.D[None])
        a = np.empty((batch, 2 * hp6 + n, n), dtype=jac.dtype)
        np.multiply(jac, -math.sqrt(p.rho1) / p.y_scale, out=a[:, :hp6])
        a[:, hp6 : hp6 + n] = self._rate_rows[1]
        np.multiply(jac, math.sqrt(p.rho_y) / p.y_scale * active[..., None].astype(jac.dtype), out=a[:, hp6 + n :])
        if p.fixed_forces:
            a *= self.cols
        return a

    # ------------------------------------------------------------------ solve
    def solve(self, reference: Tensor, u_prev: Tensor, initial_guess: Tensor | None):
        """``(U, Y, cost, iterations, converged, outside)`` as torch, or None where the fast path does not apply."""
        p = self.problem
        if not self._bind():
            return None
        dtype = p.dtype
        R = to_numpy(reference, dtype)
        u = self.clip_previous(to_numpy(u_prev, dtype))
        U = np.repeat(u[:, None], p.hu, 1) if initial_guess is None else to_numpy(initial_guess, dtype)
        U = self.project(U, u)
        try:
            run = self.paper if p.solver == "paper" else self.gauss_newton
            out = run(U, R, u)
        except np.linalg.LinAlgError:  # a singular working set: the torch reference copes with it
            return None
        if out is None:
            return None
        U, Y, iterations, converged = out[:4]
        cost = out[4] if len(out) > 4 else self.cost(U, Y, R, u)  # Gauss–Newton: J of the accepted plans
        outside = np.count_nonzero((Y > self.y_max) | (Y < self.y_min))
        t = torch.from_numpy
        return t(U), t(Y), t(cost), iterations, t(converged), outside

    def paper(self, U, R, u_prev):
        p = self.problem
        gain = p.eta / (1.0 + p.eta * p.rho2)
        converged = np.zeros(U.shape[0], dtype=bool)
        for it in range(1, p.iterations + 1):
            out = self.linearise(U)
            if out is None:
                return None
            Y, jac = out
            e = ((R - Y) / p.y_scale).reshape(U.shape[0], -1)
            w = ((np.maximum(Y - self.y_max, 0.0) - np.maximum(self.y_min - Y, 0.0)) / p.y_scale).reshape(U.shape[0], -1)
            js = jac * (p.u_scale / p.y_scale)
            step = gain * (js.transpose(0, 2, 1) @ (p.rho1 * e - p.rho_y * w)[..., None])[..., 0]
            new = self.project(U + p.u_scale * step.reshape(U.shape), u_prev)
            converged = np.abs(new - U).reshape(U.shape[0], -1).max(1) <= p.tol
            U = new
            if _every(converged):
                break
        return U, self.linearise(U, jacobian=False)[0], it, converged

    def active_set_step(self, U, r, A, u_prev, rounds):
        """:meth:`NMPCProblem._active_set_step`'s minimiser: the free step where no limit blocks it, else the
        working set that the interior-point method names, verified (both in :mod:`qp_kernel`), or the rounds
        from there (class doc)."""
        p = self.problem
        batch, n = A.shape[0], A.shape[-1]
        At = A.transpose(0, 2, 1)
        g0 = (At @ r[..., None])[..., 0]
        H = At @ A + p.damping * self.eye
        Uf = U.reshape(batch, n)
        delta, lo, hi, found, status = self._kernel_step(H, g0, Uf, u_prev)
        if _some(status == qp_kernel.SINGULAR):
            raise np.linalg.LinAlgError("the Gauss-Newton model is not positive definite")
        if _some(status == qp_kernel.UNVERIFIED):  # no set verified (degenerate limits): the reference's rounds
            # ‖r + A δ‖² = ‖Q₀ᵀr + R₀ δ‖² + const (A = Q₀R₀): each round's least squares on R₀ (n rows), not A
            rel, release_tol = _tolerances(A.dtype)
            Q0, R0 = np.linalg.qr(A)
            qp = _QP(lo, hi, g0, H, R0, (Q0.transpose(0, 2, 1) @ r[..., None])[..., 0], math.sqrt(p.damping), rel,
                     release_tol)
            tol = rel * (1.0 + np.maximum(np.abs(Uf).max(1), np.abs(u_prev).max(1))[:, None])  # activity, N
            state, delta, c = self._crash(qp, found, tol)
            delta = self._rounds(qp, state, delta, c, rounds)
        return self.project(U + delta.reshape(U.shape), u_prev) - U

    def _kernel_step(self, H, g0, Uf, u_prev):
        """:func:`qp_kernel.box_rate_step` on this solver's limits, its scratch and warm start kept per batch
        size and dtype: ``(δ, lo, hi, the named set, status)`` (the kernel's buffers, valid until the next call;
        so one solver serves one thread, as the predictors' sensitivity workspaces do)."""
        batch, n = g0.shape
        key = (batch, n, H.dtype)
        if self._work is None or self._work[0] != key:
            k = self._rows.size
            self._work = (key, qp_kernel.outputs(batch, n, k, H.dtype), qp_kernel.workspace(batch, n, k, H.dtype))
        _, out, scratch = self._work
        if self.warm_start is None:
            out["warm_ok"][:] = False
        rel, release_tol = _tolerances(H.dtype)
        c = np.ascontiguousarray
        qp_kernel.box_rate_step(c(H), c(g0), c(Uf, dtype=H.dtype), c(u_prev, dtype=H.dtype), self.lower, self.upper,
                                self._use2, self._rows, self._sign, rel, release_tol, WARM_FLOOR, IPM_ITERATIONS,
                                IPM_CORRECTIONS, **out, **scratch)
        self.warm_start = out["warm_ok"] if _some(out["warm_ok"]) else None
        self.newton_steps = out["steps"]
        return out["delta"], out["lo"], out["hi"], out["found"], out["status"]

    def _rounds(self, qp: "_QP", state, delta, c, rounds):
        """The primal active-set method (:meth:`NMPCProblem._active_set_step`, at most ``rounds`` rounds) from the
        feasible step ``delta`` (B, n), ``c = C δ``, on the working set ``state`` (limits at their bound there,
        linearly independent); returns the final step."""
        batch, n = delta.shape
        done = np.zeros(batch, dtype=bool)
        diag, rows = np.arange(2 * n), np.arange(batch)
        for _ in range(rounds):
            target, multipliers = self._minimiser(qp, state)
            p_ = target - delta  # towards the working set's minimiser
            q, block, alpha = self._first_block(qp, state, p_, c)
            blocked = (alpha < 1) & ~done
            alpha = np.where(done, 0.0, np.minimum(alpha, 1.0))[:, None]
            delta, c = delta + alpha * p_, c + alpha * q
            hit = (diag == block[:, None]) & blocked[:, None]
            state = np.where(hit, np.where(q < 0, -1, 1), state)
            grad = qp.g0 + (qp.H @ delta[..., None])[..., 0]
            wrong = np.zeros((batch, 2 * n), dtype=delta.dtype) if multipliers is None else state * multipliers(grad)
            drop = wrong.argmax(1)  # (wrong > 0: a wrongly signed multiplier)
            worst = wrong[rows, drop]
            check = ~blocked & ~done
            release = check & (worst > qp.release_tol * (1.0 + np.abs(grad).max(1)))
            state = np.where((diag == drop[:, None]) & release[:, None], 0, state)
            done = done | (check & ~release)
            if _every(done):
                break
        return delta

    def _minimiser(self, qp: "_QP", state):
        """The model's minimiser on the working set ``state`` (its limits at their bounds), (B, n), and the map of
        ``½∇`` to the working rows' multipliers (None where no row works in any batch row)."""
        work = state != 0
        if _some(work):
            multipliers, P, dp = self._working_set(work, np.where(state < 0, qp.lo, np.where(state > 0, qp.hi, 0.0)))
            y = self._least_squares(qp, qp.R0 @ P, qp.b0 + (qp.R0 @ dp[..., None])[..., 0])
            return dp + (P @ y[..., None])[..., 0], multipliers
        return self._least_squares(qp, qp.R0, qp.b0), None  # P = I, δ_p = 0

    def _first_block(self, qp: "_QP", state, p_, c):
        """The ratio test of the step ``p_`` (B, n) from ``c = C δ``: ``q = C p``, the first limit off the working
        set that it reaches (B,) and the step length to it (B,; inf where none)."""
        q = p_ @ self.C.T
        eps = qp.rel * (1.0 + np.abs(p_).max(1, keepdims=True))
        room = np.maximum(np.where(q < 0, c - qp.lo, qp.hi - c), 0.0)
        cand = self.use & (state == 0) & (np.abs(q) > eps)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(cand, room / np.maximum(np.abs(q), eps), np.inf)
        block = ratio.argmin(1)
        return q, block, ratio[np.arange(q.shape[0]), block]

    def _crash(self, qp: "_QP", found: np.ndarray, tol: np.ndarray):
        """A feasible start near the solution for :meth:`_rounds`: the limits ``found`` active (B, 2n), kept
        independent; from ``δ = 0`` the step moves towards that set's minimiser as far as it stays feasible, and
        works on the limits of the set at their bound there (all of them where it got there), and on the one
        that stopped it. Returns ``(state, delta, c)``, ``c = C δ``."""
        found = self._independent(found)
        target = self._minimiser(qp, found)[0]
        q, block, alpha = self._first_block(qp, found, target, np.zeros_like(qp.lo))
        alpha = np.minimum(alpha, 1.0)[:, None]
        delta, c = alpha * target, alpha * q
        state = np.where((found < 0) & (c <= qp.lo + tol) | (found > 0) & (c >= qp.hi - tol), found, 0)
        blocked = np.flatnonzero(alpha[:, 0] < 1)
        state[blocked, block[blocked]] = np.where(q[blocked, block[blocked]] < 0, -1, 1)
        return self._independent(state), delta, c

    def _least_squares(self, qp: "_QP", RP: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``y = argmin ‖R₀ P y + b‖² + λ‖y‖²`` (B, n) for ``RP = R₀ P``, by QR of the stacked system."""
        batch, n = b.shape
        Q1, R1 = np.linalg.qr(np.concatenate([RP, np.broadcast_to(qp.sqrt_damping * self.eye, (batch, n, n))], 1))
        rhs = -(Q1[:, :n].transpose(0, 2, 1) @ b[..., None])
        return np.linalg.solve(R1, rhs)[..., 0]

    @staticmethod
    def _independent(state: np.ndarray) -> np.ndarray:
        """``state`` (B, 2n) without the working rows that would make it linearly dependent
        (:func:`qp_kernel.independent`, row by row)."""
        state = np.array(state, dtype=np.int64)
        qp_kernel.independent_rows(state)
        return state

    def _working_set(self, work: np.ndarray, target: np.ndarray):
        """The working rows' system ``C_W C_Wᵀ X = [C_W, bounds]``, on the working rows only (gathered first,
        padded to the largest working set of the batch with decoupled unit rows): the multipliers' map
        ``grad ↦ (C_W C_Wᵀ)⁻¹ C_W grad`` scattered to all ``2n`` rows, the null-space projector ``P`` of
        ``C_W`` and the particular step ``δ_p`` with ``C_W δ_p`` = the bounds."""
        batch, n = work.shape[0], self.C.shape[1]
        size = int(work.sum(1).max())
        order = np.argsort(~work, axis=1, kind="stable")[:, :size]  # (B, w): the working rows first
        valid = np.take_along_axis(work, order, 1).astype(self.dtype)
        Cw = self.C[order] * valid[..., None]  # (B, w, n); padding rows 0
        G = self.CCt[order[:, :, None], order[:, None, :]] * (valid[:, :, None] * valid[:, None, :])
        pad = np.arange(size)
        G[:, pad, pad] += 1.0 - valid
        t = np.take_along_axis(target, order, 1) * valid
        X = np.linalg.solve(G, np.concatenate([Cw, t[..., None]], -1))  # (B, w, n + 1)
        CwT = Cw.transpose(0, 2, 1)
        P = self.eye - CwT @ X[..., :n]
        dp = (CwT @ X[..., n:])[..., 0]
        rows = np.arange(batch)[:, None]

        def multipliers(grad: np.ndarray) -> np.ndarray:
            out = np.zeros((batch, 2 * n), dtype=grad.dtype)
            out[rows, order] = (X[..., :n] @ grad[..., None])[..., 0] * valid
            return out

        return multipliers, P, dp

    def gauss_newton(self, U, R, u_prev):
        p = self.problem
        batch, n = U.shape[0], U.shape[1] * 6
        converged = np.zeros(batch, dtype=bool)
        Y = None
        for it in range(1, p.iterations + 1):
            out = self.linearise(U)
            if out is None:
                return None
            Y, jac = out
            r, active = self.residuals(U, Y, R, u_prev)
            cost0 = np.einsum("bi,bi->b", r, r)
            A = self.residual_jacobian(jac, active)
            ok = np.isfinite(A).all((1, 2)) & np.isfinite(r).all(1)
            if not _every(ok):
                A, r = np.where(ok[:, None, None], A, 0.0), np.where(ok[:, None], r, 0.0)
            delta = self.active_set_step(U, r, A, u_prev, rounds=4 * n)
            U_new, Y_new, J, stalled, step_converged = self._line_search(U, Y, delta, r, A, cost0, converged | ~ok,
                                                                         R, u_prev)
            converged = converged | step_converged
            if _some(stalled):  # no decrease: converged where the model predicts none either
                res = r + (A @ delta.reshape(batch, n)[..., None])[..., 0]
                converged |= stalled & (np.abs(cost0 - np.einsum("bi,bi->b", res, res)) <= p.tol * (1 + cost0))
            U, Y = U_new, Y_new
            if it == p.iterations or _every(converged | ~ok | stalled):  # (the last iteration, or every row finished)
                break
        return U, Y, it, converged, J

    def _line_search(self, U, Y, delta, r, A, cost0, done, R, u_prev):
        """Backtracking along ``U + α δ``, ``α = 1, 1/2, …`` (each projected): a row takes the first candidate whose
        true decrease is at least 1e−4 of the model's (Armijo), rows in ``done`` none. The full step is evaluated
        alone, the backtracks, if a row needs them, in one batch. Returns the plans, predictions and costs with
        the accepted rows replaced, the rows that found no step (stalled) and the rows that converged."""
        p = self.problem
        batch, n = U.shape[0], U.shape[1] * 6
        full = U + delta
        cand = self.project(full, u_prev)
        Yc = self.linearise(cand, jacobian=False)[0]
        U_new, Y_new, J_new = U, Y, cost0  # (replaced, never written in place)
        pending, step_converged = ~done, np.zeros(batch, dtype=bool)
        alphas = _backtracks(p.max_backtracks)
        for i, alpha in enumerate(alphas):
            if i == 1:  # the backtracks, all at once
                rest = self.project(U + np.asarray(alphas[1:], dtype=U.dtype)[:, None, None, None] * delta, u_prev)
                Yr = self.linearise(rest, jacobian=False)[0]
            if i:
                cand, Yc = rest[i - 1], Yr[i - 1]
            step = (cand - U).reshape(batch, n)
            res = r + (A @ step[..., None])[..., 0]
            pred = cost0 - np.einsum("bi,bi->b", res, res)  # the model's decrease
            cc = self.cost(cand, Yc, R, u_prev)
            decrease = cost0 - cc  # the true decrease
            good = np.isfinite(cc) & (pred > 0) & (decrease >= 1e-4 * pred) & pending
            if _every(good):
                U_new, Y_new, J_new = cand, Yc, cc
            elif _some(good):
                U_new, Y_new = np.where(good[:, None, None], cand, U_new), np.where(good[:, None, None], Yc, Y_new)
                J_new = np.where(good, cc, J_new)
            small = np.abs(step).max(1) <= p.tol
            if alpha == 1.0:  # or the model's own step, its decrease as predicted
                exact = (np.abs(cand - full) <= 1e-12).all((1, 2))
                small |= exact & (np.abs(decrease - pred) <= p.tol * (1 + cost0))
            step_converged |= good & small
            pending = pending & ~good
            if not _some(pending):
                break
        return U_new, Y_new, J_new, pending, step_converged
