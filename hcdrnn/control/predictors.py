"""Predictors the NMPC optimises through: ``Ŷ = predict(U)``, differentiable in the planned forces.

A predictor holds the *context* of one control step (measured pose history, applied-force history,
recurrent state), set once per step by :meth:`Predictor.observe` from the :class:`Measurement` and
the force the controller knows was applied over the last interval. :meth:`Predictor.predict` then
maps planned forces ``U = [u(t) … u(t+H_p−1)]`` ``(..., B, H_p, 6)`` to ``Ŷ = [ŷ(t+1) … ŷ(t+H_p)]``
``(..., B, H_p, 6)`` any number of times (the solver's iterations and line search), and
:meth:`Predictor.commit` tells it which plan was applied (recurrent predictors need it to advance
their state at the next :meth:`observe`).

Index convention (as :mod:`hcdrnn.models.array`): ``u(t)`` is held over ``[t, t+1)``, so ``y(t+1)``
depends on ``u(t), u(t−1), …``; hence ``∂ŷ(t+i)/∂u(t+j) = 0`` for ``j ≥ i``.

Adapters:

* :class:`ArrayPredictor`: a trained :class:`~hcdrnn.models.PredictorArray` (the HCDRNN NMPC);
* :class:`PlantPredictor`: the true plant (RK4 of the virtual-work dynamics) — the **oracle best
  case**, a controller that knows the plant exactly;
* :class:`LinearPredictor`: an ARX model linear in past poses and forces, fitted by :func:`fit_arx`
  (so "linear MPC on an ARX model" is the same NMPC on this predictor);
* :class:`HistoryModelPredictor`: any stateless model ``f(pose_hist, force_hist, U) -> Ŷ`` with the
  array's index convention, e.g. the TS fuzzy model of :mod:`hcdrnn.control.fuzzy` (fuzzy NMPC), with
  the model's own fast path where it has one.

Every predictor assumes batch rows are independent (row ``b`` of ``Ŷ`` depends only on row ``b`` of
``U``); the NMPC's batched Jacobian relies on it.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor
from torch.utils._pytree import tree_flatten, tree_map, tree_unflatten

from hcdrnn.control.base import Measurement
from hcdrnn.control.sensitivity import (AffineMap, ArrayLinearisation, Versions, cached, context_key, supported_member,
                                        tensor_leaves, versions)
from hcdrnn.errors import ConfigError
from hcdrnn.plant.dynamics import forward_dynamics
from hcdrnn.plant.params import StewartParams
from hcdrnn.plant.simulate import check_dt, rk4_step
from hcdrnn.shapes import to_numpy

__all__ = ["ArrayPredictor", "HistoryModelPredictor", "LinearPredictor", "PlantPredictor", "Predictor", "fit_arx"]


@runtime_checkable
class Predictor(Protocol):
    """What the NMPC needs from a model of the plant."""

    hp: int  # prediction horizon H_p (rows of U and Ŷ)
    dtype: torch.dtype  # dtype the predictor computes in (the NMPC works in it)

    def reset(self, batch: int = 1) -> None:
        """Forget all context (a new run of ``batch`` independent streams)."""

    def observe(self, measurement: Measurement, last_force: Tensor) -> None:
        """Set the context at time ``t``: measured pose ``y(t)`` and the applied ``u(t−1)`` (B, 6)."""

    def predict(self, forces: Tensor) -> Tensor:
        """``U (..., B, H_p, 6) → Ŷ (..., B, H_p, 6)`` from the current context; differentiable in ``U``.

        Extra leading axes broadcast against the context's batch ``B`` (the NMPC's Jacobian
        evaluates many copies of ``U`` in one call); row ``b`` depends on row ``b`` of ``U`` only.
        """

    def commit(self, forces: Tensor) -> None:
        """The plan ``U (B, H_p, 6)`` whose first row is applied at ``t`` (row 0 may be saturated later)."""

    # Optional, the NMPC's fast path (hcdrnn.control.sensitivity): ``linearise(forces, seed=None)`` with
    # NumPy ``forces (..., B, H_p, 6)`` returns ``(Ŷ, ∂Ŷ/∂F · seed)`` as NumPy arrays (the Jacobian None
    # without a seed), the same numbers as ``predict`` and its autograd Jacobian to rounding, or None
    # where the predictor has no fast path in its current set-up; the NMPC then uses autograd. A predictor
    # may also offer ``linearisation()``: ``linearise`` bound to its current context (one NMPC solve calls it
    # several times on one context).


# --------------------------------------------------------------------------------- helpers
def _finite_or(x: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """``x`` with its non-finite entries replaced by ``fallback`` (broadcast)."""
    return np.where(np.isfinite(x), x, fallback)


def _shifted(hist: Tensor, x: np.ndarray) -> Tensor:
    """``hist (B, L, 6)`` without its oldest row, ``x (B, 6)`` appended (its non-finite entries: the newest row's)."""
    h = to_numpy(hist)
    return torch.from_numpy(np.concatenate([h[:, 1:], _finite_or(x, h[:, -1])[:, None]], 1))


class _HistoryPredictor:
    """Shared bookkeeping of the measured pose history and the applied-force history.

    After :meth:`observe` at time ``t``: ``pose_hist (B, n_y, 6)`` holds ``y(t−n_y+1) … y(t)`` and
    ``force_hist (B, n_u−1, 6)`` holds ``u(t−n_u+1) … u(t−1)``, oldest first. At the first step after
    :meth:`reset` both are filled by repeating ``y(t)`` and ``u(t−1)`` (the plant assumed at rest),
    unless :meth:`prime` gave the samples before it.
    Non-finite measured entries are replaced by the newest valid history value (zero at the first
    step), so a bad sensor sample cannot poison the history.
    """

    def __init__(self, hp: int, n_u: int, n_y: int, dtype: torch.dtype) -> None:
        if min(hp, n_u, n_y) < 1:
            raise ConfigError(f"predictor needs hp, n_u, n_y >= 1, got {hp}, {n_u}, {n_y}")
        self.hp, self.n_u, self.n_y, self.dtype = hp, n_u, n_y, dtype
        self.reset()

    def reset(self, batch: int = 1) -> None:
        self.batch = batch
        self.pose_hist: Tensor | None = None  # (B, n_y, 6)
        self.force_hist: Tensor | None = None  # (B, n_u-1, 6)
        self.plan: Tensor | None = None  # (B, H_p, 6) the plan committed at the previous step

    def prime(self, poses: Tensor, forces: Tensor) -> None:
        """Start from a pre-history instead of the plant at rest (call after :meth:`reset`).

        ``poses`` ``y(−L) … y(−1)`` and ``forces`` ``u(−L) … u(−1)``, each ``(B or 1, L, 6)`` oldest
        first, ``L ≥ max(n_y, n_u)``: the samples before the first :meth:`observe` (at ``t = 0``, whose
        ``u(t−1)`` should be ``forces[:, -1]``). Afterwards the predictor stands as if it had observed
        ``t = −1`` and committed ``u(−1)`` held over the horizon.
        """
        poses, forces = self._check_prehistory(poses, forces)
        self.pose_hist = poses[:, -self.n_y:].clone()
        self.force_hist = forces[:, forces.shape[1] - self.n_u : -1].clone()  # u(−n_u) … u(−2)
        self.plan = forces[:, -1:].repeat(1, self.hp, 1)

    def _check_prehistory(self, poses: Tensor, forces: Tensor) -> tuple[Tensor, Tensor]:
        poses, forces = (torch.as_tensor(x).detach().to(self.dtype) for x in (poses, forces))
        need = max(self.n_y, self.n_u)
        if poses.ndim != 3 or poses.shape != forces.shape or poses.shape[-1] != 6 or poses.shape[1] < need:
            raise ConfigError(f"prime needs poses and forces of one shape (B, L >= {need}, 6), "
                              f"got {tuple(poses.shape)} and {tuple(forces.shape)}")
        if poses.shape[0] not in (1, self.batch):
            raise ConfigError(f"prime: pre-history of {poses.shape[0]} rows for a batch of {self.batch}")
        if not (bool(torch.isfinite(poses).all()) and bool(torch.isfinite(forces).all())):
            raise ConfigError("prime: the pre-history must be finite")
        shape = (self.batch, *poses.shape[1:])
        return poses.expand(shape), forces.expand(shape)

    def _push(self, measurement: Measurement, last_force: Tensor) -> None:
        """Append ``y(t)`` and ``u(t−1)`` to the histories (built in NumPy: a handful of small copies)."""
        y = to_numpy(measurement.pose, self.dtype).reshape(-1, 6)  # (B, 6)
        u = to_numpy(last_force, self.dtype).reshape(-1, 6)  # (B, 6)
        if self.pose_hist is None:
            y, u = _finite_or(y, np.zeros_like(y)), _finite_or(u, np.zeros_like(u))
            self.pose_hist = torch.from_numpy(np.repeat(y[:, None], self.n_y, 1))
            self.force_hist = torch.from_numpy(np.repeat(u[:, None], self.n_u - 1, 1))
            return
        self.pose_hist = _shifted(self.pose_hist, y)
        if self.n_u > 1:
            self.force_hist = _shifted(self.force_hist, u)

    def commit(self, forces: Tensor) -> None:
        self.plan = torch.from_numpy(np.array(to_numpy(forces, self.dtype)))  # a copy

    def _applied_plan(self, last_force: Tensor) -> Tensor:
        """The previous step's plan with row 0 replaced by the force actually applied, (B, H_p, 6)."""
        u = to_numpy(last_force, self.dtype).reshape(-1, 6)
        u = _finite_or(u, to_numpy(self.force_hist)[:, -1] if self.force_hist is not None and self.n_u > 1
                       else np.zeros_like(u))
        plan = np.repeat(u[:, None], self.hp, 1) if self.plan is None else np.array(to_numpy(self.plan))
        plan[:, 0] = u
        return torch.from_numpy(plan)


# --------------------------------------------------------------------------------- adapters
class ArrayPredictor(_HistoryPredictor):
    """A :class:`~hcdrnn.models.PredictorArray` as an NMPC predictor.

    ``predict(U)`` is ``array.step(pose_hist, force_hist, U, state)[0]``, where ``state`` is the array
    state at time ``t``. **Keeping the recurrent state in step with the measurements** (HCDRNN context
    Γ, logistic map Z of every one of the ``H_p × 6`` networks): at :meth:`observe` for time ``t`` the
    predictor re-runs the array *once* at time ``t−1`` — on the measured history ending at ``y(t−1)``,
    from the state at ``t−1``, with the plan committed at ``t−1`` whose first row is replaced by the
    force actually applied, ``u(t−1)`` (the measurement's ``last_forces`` as sanitised by the
    controller; the rows beyond are the planned ``u(t) … u(t+H_p−2)``, which is what the deeper levels
    saw when that plan was chosen) — and keeps the returned ``state_after`` as the state at ``t``.
    Only then is ``y(t)`` appended to the pose history and ``u(t−1)`` to the force history. The
    solver's many trial evaluations of ``predict`` never change the state (the last plain one is
    remembered: when it was the plan applied, as it usually is, its state is reused instead of
    re-running the array, bit for bit the same). At the first step after
    :meth:`reset` the state is ``array.initial_state((B,))``, or the state :meth:`prime` warmed along a
    pre-history. ``hp`` below the array's own horizon uses its first ``hp`` levels (the last planned
    force held for the deeper ones, whose outputs are dropped). ``state="initial"`` predicts from the
    initial state at every step instead (the array as a stateless model of its input window): the
    recurrent state then cannot feed the applied forces back into the next prediction. A batch row
    whose state turns non-finite (e.g. after an absurd measurement) is reset to the initial state.

    **Precision.** The array is evaluated in ``dtype`` (default float64) on a copy when its own dtype
    differs; the caller's array is never changed. In float32 a pose near 2.5 m resolves only 0.24 µm,
    which the NMPC's scaled cost (errors weighed in 0.1 mm) sees as noise of up to a few per cent of
    the tracking term, enough to defeat the Gauss–Newton convergence tests. Pass ``dtype=None`` to
    keep the array's own dtype. Gradients flow to ``U`` only in effect.
    """

    def __init__(self, array: Any, dtype: torch.dtype | None = torch.float64, hp: int | None = None,
                 state: str = "carry") -> None:
        cfg = array.config
        if cfg.n_outputs != 6 or cfg.n_forces != 6:
            raise ConfigError(f"ArrayPredictor needs 6 outputs and 6 forces, got {cfg.n_outputs}, {cfg.n_forces}")
        if state not in ("carry", "initial"):
            raise ConfigError(f"ArrayPredictor state must be 'carry' or 'initial', got {state!r}")
        self.state_mode = state
        hp = cfg.hp if hp is None else hp
        if not 1 <= hp <= cfg.hp:
            raise ConfigError(f"ArrayPredictor hp must lie in 1..{cfg.hp} (the array's levels), got {hp}")
        own = next(iter(array.parameters())).dtype
        dtype = own if dtype is None else dtype
        self.array = array if dtype == own else copy.deepcopy(array).to(dtype)
        super().__init__(hp, cfg.n_u, cfg.n_y, dtype)
        self._tensors = (*self.array.parameters(), *self.array.buffers())  # module_version's order
        # the fast path, built here so that the first control step does not pay for it
        self._sensitivity = ArrayLinearisation(self.array, hp) if supported_member(self.array.member) else None

    def linearise(self, forces: np.ndarray, seed: np.ndarray | None = None) -> tuple[np.ndarray, Any] | None:
        """``Ŷ`` and ``∂Ŷ/∂F · seed`` by forward sensitivities (:class:`~hcdrnn.control.sensitivity.ArrayLinearisation`),
        from the current context (either ``state`` mode); None for a member type without a fast path."""
        evaluate = self.linearisation()
        return None if evaluate is None else evaluate(forces, seed)

    def linearisation(self) -> Callable[..., tuple[np.ndarray, Any]] | None:
        """:meth:`linearise` bound to the current context, for several calls on one context (one NMPC solve);
        None for a member type without a fast path."""
        lin = self._sensitivity
        if lin is None:
            return None
        if lin.version != self._array_version():  # the array was modified in place since: rebuild
            lin = self._sensitivity = ArrayLinearisation(self.array, self.hp)
        terms = cached(self, (lin, *self._state_key()), lambda: lin.state_terms(self.state), slot="_state_terms")
        ctx = cached(self, (lin, terms, *context_key(self.pose_hist, self.force_hist)),
                     lambda: lin.context(self.pose_hist, self.force_hist, terms))
        return functools.partial(lin, ctx)

    def _state_key(self) -> tuple[Any, Versions]:
        """``(state, its tensors' version counters)``, a cache key of the recurrent state. Its tensors are listed
        once per state object: a state is a tuple of member states (tuples of tensors), so it keeps its tensors,
        and their in-place changes show in the counters."""
        state = self.state
        if self._state_leaves[0] is not state:
            self._state_leaves = (state, tensor_leaves(state))
        return state, versions(self._state_leaves[1])

    def _array_version(self) -> tuple[int, ...]:
        """:func:`~hcdrnn.control.sensitivity.module_version` of the array (its in-place modification
        counters), from the tensors listed once at construction."""
        return tuple(t._version for t in self._tensors)

    def _levels(self, forces: Tensor) -> Tensor:
        """``(..., H_p, 6)`` forces padded to the array's own horizon (the last one held)."""
        extra = self.array.config.hp - forces.shape[-2]
        if extra == 0:
            return forces
        return torch.cat([forces, forces[..., -1:, :].expand(*forces.shape[:-2], extra, 6)], -2)

    def prime(self, poses: Tensor, forces: Tensor) -> None:
        """As :meth:`_HistoryPredictor.prime`; with ``state="carry"`` the recurrent state is warmed along
        the pre-history: the array is run at every time ``τ`` of it that has full lags
        (``τ ≥ −L + max(n_y, n_u) − 1``) up to ``τ = −2``, each with the pre-history's forces ``u(τ) …``
        as the plan (``u(−1)`` held beyond). With ``state="initial"`` only the histories are filled."""
        poses, forces = self._check_prehistory(poses, forces)
        length, hp = poses.shape[1], self.array.config.hp
        state = self._initial_state(self.batch)
        if self.state_mode == "carry":  # with state="initial" the warmed state would never be used
            ahead = torch.cat([forces, forces[:, -1:].expand(-1, hp, -1)], 1)
            with torch.no_grad():
                for i in range(max(self.n_y, self.n_u) - 1, length - 1):
                    _, state = self.array.step(poses[:, i + 1 - self.n_y : i + 1], forces[:, i + 1 - self.n_u : i],
                                               ahead[:, i : i + hp], state)
            state = _repair_state(state, self._initial_state(self.batch))
        super().prime(poses, forces)
        self.state = state
        self._last_eval = None

    def _initial_state(self, batch: int) -> Any:
        """``array.initial_state((batch,))``, built once per batch size and array version (states are
        never written in place; a load_state_dict or training step on the array rebuilds it)."""
        key = (batch, self._array_version())
        if self._initial is None or self._initial[0] != key:
            self._initial = (key, self.array.initial_state((batch,)))
        return self._initial[1]

    def reset(self, batch: int = 1) -> None:
        super().reset(batch)
        self.state: Any = None
        self._initial: tuple[tuple, Any] | None = None
        self._last_eval: tuple[Tensor, Any] | None = None  # (forces, state after) of the last plain predict
        self._state_leaves: tuple[Any, list[Tensor]] = (None, [])  # (state, its tensors): _state_key

    def observe(self, measurement: Measurement, last_force: Tensor) -> None:
        if self.pose_hist is None or self.state_mode == "initial":
            self._push(measurement, last_force)
            self.state = self._initial_state(self.pose_hist.shape[0])
            return
        plan = self._applied_plan(last_force)
        seen = self._last_eval
        if seen is not None and seen[0].shape == plan.shape and torch.equal(seen[0], plan):
            after = seen[1]  # the solver already evaluated this plan from this state: same numbers
        else:
            with torch.no_grad():
                _, after = self.array.step(self.pose_hist, self.force_hist, self._levels(plan), self.state)
        self.state = _repair_state(after, self._initial_state(self.pose_hist.shape[0]))
        self._last_eval = None
        self._push(measurement, last_force)

    def predict(self, forces: Tensor) -> Tensor:
        lead = forces.shape[:-3]  # extra leading axes (the NMPC's Jacobian replicas)
        grow = lambda x: x.expand(*lead, *x.shape)  # noqa: E731 - member states need explicit batch axes
        state = tree_map(grow, self.state) if lead else self.state
        forces = forces.to(self.dtype)
        pose, after = self.array.step(grow(self.pose_hist), grow(self.force_hist), self._levels(forces), state)
        if not lead:  # kept: the plan applied is usually the last one evaluated, so observe can skip a pass
            self._last_eval = (forces.detach().clone(), tree_map(lambda x: x.detach(), after))
        return pose[..., : self.hp, :]


def _repair_state(state: Any, initial: Any) -> Any:
    """Rows (leading axis) of ``state`` with any non-finite leaf replaced by the same rows of ``initial``."""
    leaves, spec = tree_flatten(state)
    if not leaves:
        return state
    bad = torch.zeros(leaves[0].shape[0], dtype=torch.bool)
    for leaf in leaves:
        bad |= ~torch.isfinite(leaf.reshape(leaf.shape[0], -1)).all(-1)
    if not bool(bad.any()):
        return state
    init_leaves, _ = tree_flatten(initial)
    fixed = [torch.where(bad.reshape(-1, *([1] * (s.ndim - 1))), i, s) for s, i in zip(leaves, init_leaves)]
    return tree_unflatten(fixed, spec)


class PlantPredictor:
    """**Oracle best case**: the true plant model as the predictor.

    From the measured pose and pose rate at ``t``, ``predict(U)`` integrates the plant's
    :func:`~hcdrnn.plant.forward_dynamics` with RK4 (``substeps`` per sample, forces held as in the
    harness) and returns the poses at ``t+1 … t+H_p``. With the harness's plant, ``dt`` and
    ``substeps`` it predicts exactly what will happen (without noise or disturbances), so the NMPC on
    it bounds what any learned model can achieve. Non-finite measured entries are replaced by the
    last valid measurement (zero at the first step).
    """

    def __init__(self, params: StewartParams, dt: float = 0.01, substeps: int = 2, hp: int = 3,
                 dtype: torch.dtype = torch.float64) -> None:
        if substeps < 1 or hp < 1:
            raise ConfigError(f"PlantPredictor needs substeps, hp >= 1, got {substeps}, {hp}")
        self.params, self.dt, self.substeps, self.hp, self.dtype = params, check_dt(dt), substeps, hp, dtype
        self.reset()

    def reset(self, batch: int = 1) -> None:
        self.q: Tensor | None = None  # (B, 6)
        self.qd: Tensor | None = None  # (B, 6)

    def observe(self, measurement: Measurement, last_force: Tensor) -> None:
        q = to_numpy(measurement.pose, self.dtype).reshape(-1, 6)
        qd = to_numpy(measurement.pose_dot, self.dtype).reshape(-1, 6)
        self.q = torch.from_numpy(_finite_or(q, np.zeros_like(q) if self.q is None else to_numpy(self.q)))
        self.qd = torch.from_numpy(_finite_or(qd, np.zeros_like(qd) if self.qd is None else to_numpy(self.qd)))

    def predict(self, forces: Tensor, stages: list | None = None) -> Tensor:
        q, qd, out = self.q, self.qd, []
        for k in range(self.hp):
            q, qd = rk4_step(q, qd, forces[..., k, :].to(self.dtype), self.dt, self.params, substeps=self.substeps,
                             stages=stages)
            out.append(q)
        return torch.stack(out, dim=-2)  # (..., B, H_p, 6)

    def linearise(self, forces: np.ndarray,
                  seed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None] | None:
        """``Ŷ (..., B, H_p, 6)`` and, given ``seed = ∂F/∂U`` (H_p·6, n), ``∂Ŷ/∂U (..., B, H_p·6, n)``.

        ``Ŷ`` is :meth:`predict` (the same rollout). The sensitivities follow the RK4 rollout forward:
        the rollout records its ``4·substeps·H_p`` stage points, one batched reverse pass with six
        adjoint replicas gives the acceleration's Jacobian ``∂a/∂(q, q̇, F)`` (6 × 18) at all of them,
        and the stages are chained in NumPy (:func:`_rk4_sensitivities`). Exact, as autograd through
        :meth:`predict` is, but the plant runs forward once plus one batched pass instead of forward
        and backward over ``H_p·6`` replicas. None (no fast path) for a per-row plant (``PlantBatch``).
        """
        if not isinstance(self.params, StewartParams):
            return None
        F = torch.from_numpy(np.asarray(forces)).to(self.dtype)
        stages: list | None = None if seed is None else []
        with torch.no_grad():  # not inference_mode: the plant caches its parameter tensors for later autograd
            Y = self.predict(F, stages)
        if seed is None:
            return Y.numpy(), None
        jac = self._stage_jacobians(stages, F)
        return Y.numpy(), _rk4_sensitivities(jac, seed, self.hp, self.substeps, self.dt / self.substeps)

    def _stage_jacobians(self, stages: list, forces: Tensor) -> np.ndarray:
        """``∂a/∂(q, q̇, F)`` (S, ..., B, 6, 18) of the plant's acceleration at the S recorded stage points."""
        shape = (*forces.shape[:-2], 6)
        per = len(stages) // self.hp
        q = torch.stack([x.expand(shape) for x, _ in stages])  # (S, ..., B, 6)
        qd = torch.stack([x.expand(shape) for _, x in stages])
        F = forces.movedim(-2, 0).repeat_interleave(per, 0)  # the force held over each stage's step
        x = torch.cat([q, qd, F], -1)
        select = torch.eye(6, dtype=x.dtype).reshape(6, *([1] * (x.ndim - 1)), 6)  # replica i: output i's adjoint
        with torch.enable_grad():
            reps = x.unsqueeze(0).repeat(6, *([1] * x.ndim)).requires_grad_(True)  # (6, S, ..., B, 18)
            accel = forward_dynamics(reps[..., :6], reps[..., 6:12], reps[..., 12:], self.params)
            (grad,) = torch.autograd.grad((accel * select).sum(), reps)
        return grad.movedim(0, -2).numpy()

    def commit(self, forces: Tensor) -> None:
        pass

    def prime(self, poses: Tensor, forces: Tensor) -> None:
        """Nothing to do: the oracle starts from the measured pose and rate."""


def _rk4_sensitivities(jac: np.ndarray, seed: np.ndarray, hp: int, substeps: int, h: float) -> np.ndarray:
    """``∂Ŷ/∂U (..., hp·6, n)`` of an RK4 rollout from a fixed initial state, by forward sensitivities.

    ``jac`` (S, ..., 6, 18): ``∂a/∂(q, q̇, F)`` at the ``S = 4·substeps·hp`` stage points in rollout
    order; ``seed`` (hp·6, n): ``∂F/∂U``, force ``k`` held over step ``k``; ``h``: the RK4 step. With
    ``x = (q, q̇)`` and ``f(x, F) = (q̇, a)``, each stage's tangent is ``dk = ∂f/∂x dx_i + ∂f/∂F dF_k``
    at ``dx_i = dx + c_i h dk_{i−1}``, and ``dx ← dx + h/6 (dk₁ + 2dk₂ + 2dk₃ + dk₄)``.
    """
    lead, n = jac.shape[1:-2], seed.shape[-1]
    G = seed.reshape(hp, 6, n)
    dx = np.zeros((*lead, 12, n), dtype=np.result_type(jac, seed))
    out = np.empty((*lead, hp * 6, n), dtype=dx.dtype)
    s = 0
    for k in range(hp):
        for _ in range(substeps):
            dks, di = [], dx
            for c in (0.5, 0.5, 1.0, None):
                J = jac[s]
                s += 1
                dk = np.concatenate([di[..., 6:, :], J[..., :12] @ di + J[..., 12:] @ G[k]], -2)
                dks.append(dk)
                if c is not None:
                    di = dx + (c * h) * dk
            dx = dx + (h / 6.0) * (dks[0] + 2 * dks[1] + 2 * dks[2] + dks[3])
        out[..., 6 * k : 6 * k + 6, :] = dx[..., :6, :]
    return out


class LinearPredictor(_HistoryPredictor):
    """ARX predictor ``ŷ(τ+1) = Σ_i A_i ỹ(τ+1−i) + Σ_j B_j u(τ+1−j) + c`` (i = 1..n_y, j = 1..n_u).

    ``ỹ`` is the measurement up to ``t`` and the predictor's own prediction beyond, so ``Ŷ`` is affine
    in ``U``. ``A_list[i−1]`` multiplies the pose ``i−1`` samples back (newest first), ``B_list[j−1]``
    the force ``j−1`` samples back (``B_1`` multiplies ``u(τ)``). With ``n_y = n_u = 1`` it is the
    state-space model ``x(t+1) = A x(t) + B u(t) + c`` with ``y = x``.
    """

    def __init__(self, A_list: Sequence[Tensor], B_list: Sequence[Tensor], c: Tensor | None = None,
                 hp: int = 3, dtype: torch.dtype = torch.float64) -> None:
        self.A = torch.stack([torch.as_tensor(a, dtype=dtype) for a in A_list])  # (n_y, 6, 6)
        self.B = torch.stack([torch.as_tensor(b, dtype=dtype) for b in B_list])  # (n_u, 6, 6)
        if self.A.shape[1:] != (6, 6) or self.B.shape[1:] != (6, 6):
            raise ConfigError(f"ARX matrices must be 6×6, got {tuple(self.A.shape)}, {tuple(self.B.shape)}")
        self.c = torch.zeros(6, dtype=dtype) if c is None else torch.as_tensor(c, dtype=dtype).reshape(6)
        super().__init__(hp, self.B.shape[0], self.A.shape[0], dtype)
        self._affine_map()  # built here so that the first control step does not pay for it

    def _affine_map(self) -> AffineMap:
        return cached(self, context_key(self.A, self.B, self.c), lambda: AffineMap(self), slot="_affine")

    def linearise(self, forces: np.ndarray, seed: np.ndarray | None = None) -> tuple[np.ndarray, Any]:
        """``Ŷ`` and the constant ``∂Ŷ/∂F · seed`` from the affine maps (:class:`~hcdrnn.control.sensitivity.AffineMap`)."""
        return self._affine_map()(self.pose_hist, self.force_hist, forces, seed)

    def observe(self, measurement: Measurement, last_force: Tensor) -> None:
        self._push(measurement, last_force)

    def predict(self, forces: Tensor) -> Tensor:
        ys = list(self.pose_hist.unbind(1))  # oldest first, each (B, 6)
        us = list(self.force_hist.unbind(1)) + list(forces.to(self.dtype).unbind(-2))
        out = []
        for k in range(self.hp):
            now = self.n_u - 1 + k  # index of u(t+k) in us
            y = self.c + sum(ys[-1 - i] @ self.A[i].T for i in range(self.n_y))
            y = y + sum(us[now - j] @ self.B[j].T for j in range(self.n_u))
            ys.append(y)
            out.append(y)
        return torch.stack(out, dim=-2)  # (..., B, H_p, 6)


class HistoryModelPredictor(_HistoryPredictor):
    """A stateless multi-step model ``model(pose_hist, force_hist, U) -> Ŷ`` as an NMPC predictor.

    ``pose_hist (B, n_y, 6)`` ends at ``y(t)``, ``force_hist (B, n_u−1, 6)`` at ``u(t−1)``, as for
    :meth:`~hcdrnn.models.PredictorArray.step`; the model must broadcast extra leading axes of ``U``.
    A model with ``linearisation(pose_hist, force_hist)`` (the NumPy ``evaluate(forces, seed)`` of the
    predictor protocol, bound to the histories), as :class:`~hcdrnn.control.fuzzy.TSFuzzyModel`, gives
    the predictor the NMPC's fast path; any other model has none (autograd through ``model``).
    """

    def __init__(self, model: Any, hp: int = 3, n_u: int = 3, n_y: int = 2, dtype: torch.dtype = torch.float64) -> None:
        self.model = model
        super().__init__(hp, n_u, n_y, dtype)

    def linearise(self, forces: np.ndarray, seed: np.ndarray | None = None) -> tuple[np.ndarray, Any] | None:
        """``Ŷ`` and ``∂Ŷ/∂F · seed`` from the model's ``linearisation`` at the current context; None without one."""
        evaluate = self.linearisation()
        return None if evaluate is None else evaluate(forces, seed)

    def linearisation(self) -> Callable[..., tuple[np.ndarray, Any]] | None:
        """:meth:`linearise` bound to the current context (one NMPC solve); None for a model without a fast path."""
        bind = getattr(self.model, "linearisation", None)
        return None if bind is None else bind(self.pose_hist, self.force_hist)

    def observe(self, measurement: Measurement, last_force: Tensor) -> None:
        self._push(measurement, last_force)

    def predict(self, forces: Tensor) -> Tensor:
        lead = forces.shape[:-3]
        grow = lambda x: x.expand(*lead, *x.shape)  # noqa: E731
        return self.model(grow(self.pose_hist), grow(self.force_hist), forces.to(self.dtype))


def fit_arx(trajectories: Sequence[tuple[Tensor, Tensor]], n_y: int = 2, n_u: int = 3, *, hp: int = 3,
            ridge: float = 0.0) -> LinearPredictor:
    """Least-squares ARX fit of ``y(t+1)`` on ``[y(t) … y(t−n_y+1), u(t) … u(t−n_u+1), 1]``.

    Parameters
    ----------
    trajectories
        ``[(pose (N, 6), forces (N, 6)), …]`` with ``forces[t]`` held over ``[t, t+1)``; no regressor
        window crosses two trajectories.
    n_y, n_u
        Pose and force lags (the array's defaults, eq. 12).
    ridge
        Tikhonov weight on the normal equations (0: plain least squares by ``lstsq``).
    """
    rows, targets = [], []
    for pose, forces in trajectories:
        y, u = torch.as_tensor(pose, dtype=torch.float64), torch.as_tensor(forces, dtype=torch.float64)
        t0 = max(n_y, n_u) - 1
        if y.shape[0] - 1 <= t0:
            continue
        t = torch.arange(t0, y.shape[0] - 1)
        lags = [y[t - i] for i in range(n_y)] + [u[t - j] for j in range(n_u)]
        rows.append(torch.cat(lags + [torch.ones(len(t), 1, dtype=torch.float64)], dim=1))
        targets.append(y[t + 1])
    if not rows:
        raise ConfigError("fit_arx: no trajectory is long enough for the lags")
    x, r = torch.cat(rows), torch.cat(targets)  # (W, 6(n_y+n_u)+1), (W, 6)
    if ridge > 0:
        coef = torch.linalg.solve(x.T @ x + ridge * torch.eye(x.shape[1], dtype=x.dtype), x.T @ r)
    else:
        coef = torch.linalg.lstsq(x, r, driver="gelsd").solution  # (p, 6)
    blocks = coef[:-1].T.reshape(6, n_y + n_u, 6).transpose(0, 1)  # (n_y+n_u, 6 out, 6 in)
    return LinearPredictor(list(blocks[:n_y]), list(blocks[n_y:]), coef[-1], hp=hp)
