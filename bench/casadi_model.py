"""A :class:`~hcdrnn.models.PredictorArray` and the NMPC cost rebuilt in CasADi, for an IPOPT reference.

:func:`array_expr` writes the array's cascade (``PredictorArray.cascade``: normalisation, NARX
inputs ``"own"``/``"all"``, ``"absolute"``/``"increment"`` targets with any extrapolation, the
affine skip term) as CasADi matrix expressions (SX or MX) of the planned forces, from the torch
weights cast to float64, for the members ``hcdrnn`` (and ``hcdrnn_paper``), ``drnn`` (``drnn_paper``),
``mlp`` and ``gru``. The context of one solve (pose history, force history, the member state of every
level) enters as symbols, so one NLP serves every control step with the context in its parameter
vector ``p`` (:class:`ParamLayout` says where each piece sits and packs torch values into ``p``).

Within one solve the recurrent state is a constant: level ``k`` of the cascade runs its six networks
from *its own* state (HCDRNN: context ``Γ`` and logistic map ``Z``, so the context weight
``W^D − a·Z`` is fixed; the next state is not needed).

:class:`IpoptNMPC` is :class:`~hcdrnn.control.NMPCProblem`'s optimisation problem for IPOPT: the
cost of ``NMPCProblem.residuals`` (scaled tracking, Δu from ``u(t−1)`` and soft output-bound
residuals, ``J = ‖r‖²``), the box ``u_min ≤ u ≤ u_max`` as variable bounds and ``|Δu| ≤ Δu_max`` as
linear constraints: the same constrained problem the project's Gauss–Newton solver works on.

Only public attributes of the model (its parameters and buffers) and of the ``NMPCProblem``
(horizons, weights, bounds) are read.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import torch

from hcdrnn.models.baselines import GRU, MLP
from hcdrnn.models.drnn import DRNN, HCDRNN

__all__ = ["IpoptNMPC", "IpoptSolution", "ParamLayout", "add_context", "array_expr", "context_values", "member_kind"]


def _np(t: torch.Tensor | None) -> np.ndarray | None:
    return None if t is None else t.detach().to(torch.float64).cpu().numpy()


def _dm(a: np.ndarray) -> ca.DM:
    """A float64 numpy array as a DM (1-D: a column)."""
    a = np.asarray(a, dtype=np.float64)
    return ca.DM(a.reshape(-1, 1) if a.ndim <= 1 else a)


def _col(a: np.ndarray) -> ca.DM:
    """Any array flattened in C order as a DM column."""
    return _dm(np.asarray(a).reshape(-1))


def member_kind(array: Any) -> str:
    """``"hcdrnn"``, ``"drnn"``, ``"mlp"`` or ``"gru"``: the member type this module can rebuild."""
    m = array.member
    if isinstance(m, HCDRNN):  # before DRNN: HCDRNN is a subclass
        return "hcdrnn"
    if isinstance(m, DRNN):
        return "drnn"
    if isinstance(m, MLP):
        return "mlp"
    if isinstance(m, GRU):
        return "gru"
    raise TypeError(f"no CasADi rebuild of member type {type(m).__name__}")


# ------------------------------------------------------------------------------ parameters
class ParamLayout:
    """Where each piece of one solve's context sits in the flat parameter vector ``p``.

    Every piece is flattened in C order (numpy's ``reshape(-1)``).
    """

    def __init__(self) -> None:
        self.pieces: dict[str, tuple[int, tuple[int, ...]]] = {}
        self.size = 0

    def add(self, name: str, shape: tuple[int, ...]) -> None:
        self.pieces[name] = (self.size, shape)
        self.size += int(np.prod(shape))

    def symbols(self, p: Any) -> dict[str, Any]:
        """Each piece as a column slice of the symbol ``p`` (C-order flattening of its shape)."""
        return {name: p[off : off + int(np.prod(shape))] for name, (off, shape) in self.pieces.items()}

    def pack(self, values: dict[str, Any]) -> np.ndarray:
        """The vector ``p`` from numpy/torch values of every piece (float64)."""
        p = np.empty(self.size)
        for name, (off, shape) in self.pieces.items():
            v = values[name]
            v = _np(v) if isinstance(v, torch.Tensor) else np.asarray(v, dtype=np.float64)
            n = int(np.prod(shape))
            if v.size != n:
                raise ValueError(f"parameter {name!r}: expected shape {shape}, got {v.shape}")
            p[off : off + n] = v.reshape(-1)
        return p


def add_context(layout: ParamLayout, array: Any) -> None:
    """Add the array context to ``layout``: ``pose_hist (n_y, 6)`` (oldest first, ending at ``y(t)``),
    ``force_hist (n_u−1, 6)`` (ending at ``u(t−1)``) and per level ``k`` its member state: HCDRNN
    ``context{k} (n_out, n, v)`` and ``z{k} (n_out, n)``; DRNN ``context{k}``; GRU ``hidden{k} (n_out, h)``;
    MLP nothing."""
    cfg, kind, mc = array.config, member_kind(array), array.member.config
    layout.add("pose_hist", (cfg.n_y, cfg.n_outputs))
    if cfg.n_u > 1:
        layout.add("force_hist", (cfg.n_u - 1, cfg.n_forces))
    for k in range(cfg.hp):
        if kind in ("hcdrnn", "drnn"):
            layout.add(f"context{k}", (cfg.n_outputs, mc.hidden, mc.context))
        if kind == "hcdrnn":
            layout.add(f"z{k}", (cfg.n_outputs, mc.hidden))
        if kind == "gru":
            layout.add(f"hidden{k}", (cfg.n_outputs, mc.hidden))


def context_values(array: Any, pose_hist: torch.Tensor, force_hist: torch.Tensor, state: Any) -> dict[str, Any]:
    """The pieces of :func:`add_context` from an ``ArrayPredictor``'s ``pose_hist (1, L_y, 6)``,
    ``force_hist (1, L_u, 6)`` and ``state`` (a tuple of ``H_p`` member states, batch 1; ``None``:
    the initial state)."""
    cfg, kind = array.config, member_kind(array)
    if state is None:
        state = array.initial_state((1,))
    ph = pose_hist.reshape(-1, *pose_hist.shape[-2:])[0]
    vals: dict[str, Any] = {"pose_hist": ph[ph.shape[0] - cfg.n_y :]}
    if cfg.n_u > 1:
        fh = force_hist.reshape(-1, *force_hist.shape[-2:])[0]
        vals["force_hist"] = fh[fh.shape[0] - (cfg.n_u - 1) :]
    for k in range(cfg.hp):
        s = state[k]
        if kind in ("hcdrnn", "drnn"):
            vals[f"context{k}"] = s.context.reshape(-1, *s.context.shape[-3:])[0]
        if kind == "hcdrnn":
            vals[f"z{k}"] = s.z.reshape(-1, *s.z.shape[-2:])[0]
        if kind == "gru":
            vals[f"hidden{k}"] = s.hidden.reshape(-1, *s.hidden.shape[-2:])[0]
    return vals


# ------------------------------------------------------------------------------ the cascade
def _sigmoid(x: Any) -> Any:
    return 1.0 / (1.0 + ca.exp(-x))


def _level_matmul(weights: list[np.ndarray], xs: list[Any]) -> Any:
    """``[W_j x_j]_j`` stacked: one dense product when every network sees the same input (``"all"``),
    else a block-diagonal one."""
    if all(x is xs[0] for x in xs):
        return ca.mtimes(_dm(np.concatenate(weights, axis=0)), xs[0])
    return ca.mtimes(ca.diagcat(*[_dm(w) for w in weights]), ca.vertcat(*xs))


def _readout(w_out: np.ndarray, b_out: np.ndarray | None, h: Any) -> Any:
    """``y_j = w_j · h_j (+ b_j)`` of the level's networks, ``w_out (n_out, h)``, ``h`` stacked (n_out·h)."""
    y = ca.mtimes(ca.diagcat(*[_dm(w[None, :]) for w in w_out]), h)
    return y if b_out is None else y + _dm(b_out)


class _Member:
    """The member stack's float64 weights and one level's outputs as CasADi expressions."""

    def __init__(self, array: Any) -> None:
        m = array.member
        self.kind = member_kind(array)
        self.cfg = m.config
        if self.kind in ("hcdrnn", "drnn"):
            self.w_in, self.w_ctx, self.w_out = _np(m.w_in), _np(m.w_ctx), _np(m.w_out)
            self.b_hidden, self.b_out = _np(m.b_hidden), _np(m.b_out)
            self.chaos = _np(m.chaos) if self.kind == "hcdrnn" else None
        elif self.kind == "mlp":
            self.weights = [_np(w) for w in m.weights]
            self.biases = [_np(b) for b in m.biases] if m.config.bias else None
            self.w_out, self.b_out = _np(m.w_out), _np(m.b_out)
        else:  # gru
            self.w_ih, self.w_hh, self.w_out = _np(m.w_ih), _np(m.w_hh), _np(m.w_out)
            self.b_ih, self.b_hh, self.b_out = _np(m.b_ih), _np(m.b_hh), _np(m.b_out)

    def level(self, groups: range, xs: list[Any], ctx: dict[str, Any], k: int) -> Any:
        """Outputs ``(n_out, 1)`` of networks ``groups`` (level ``k``) on inputs ``xs`` (one per network)."""
        g = slice(groups.start, groups.stop)
        n_out = len(groups)
        if self.kind in ("hcdrnn", "drnn"):
            n, v = self.cfg.hidden, self.cfg.context
            s = _level_matmul(list(self.w_in[g]), xs)  # (n_out·n, 1), row j·n + i
            if self.b_hidden is not None:
                s = s + _col(self.b_hidden[g])
            context = ctx[f"context{k}"]  # (n_out·n·v, 1), row (j·n + i)·v + lag
            for lag in range(v):  # Σ_lag (W^D_i,lag − a Z_i) γ_i(t−1−lag)
                weight = _col(self.w_ctx[g, :, lag])
                if self.kind == "hcdrnn":
                    weight = weight - _col(np.repeat(self.chaos[g], n)) * ctx[f"z{k}"]
                s = s + weight * context[lag :: v]
            return _readout(self.w_out[g], None if self.b_out is None else self.b_out[g], ca.tanh(s))
        if self.kind == "mlp":
            h = None
            for layer, w in enumerate(self.weights):
                h = _level_matmul(list(w[g]), xs) if layer == 0 else ca.mtimes(ca.diagcat(*[_dm(x) for x in w[g]]), h)
                if self.biases is not None:
                    h = h + _col(self.biases[layer][g])
                h = ca.tanh(h)
            return _readout(self.w_out[g], None if self.b_out is None else self.b_out[g], h)
        # GRU, torch.nn.GRU's gates: rows [r (h), u (h), c (h)] per network
        hs = self.cfg.hidden
        d = _level_matmul(list(self.w_ih[g]), xs)  # (n_out·3h, 1)
        if self.b_ih is not None:
            d = d + _col(self.b_ih[g])
        hprev = ctx[f"hidden{k}"]  # (n_out·h, 1)
        rec = ca.mtimes(ca.diagcat(*[_dm(w) for w in self.w_hh[g]]), hprev)
        if self.b_hh is not None:
            rec = rec + _col(self.b_hh[g])
        gate = lambda which: [j * 3 * hs + which * hs + i for j in range(n_out) for i in range(hs)]  # noqa: E731
        reset = _sigmoid(d[gate(0)] + rec[gate(0)])
        update = _sigmoid(d[gate(1)] + rec[gate(1)])
        cand = ca.tanh(d[gate(2)] + reset * rec[gate(2)])
        h = (1.0 - update) * cand + update * hprev
        return _readout(self.w_out[g], None if self.b_out is None else self.b_out[g], h)


def array_expr(array: Any, forces: list[Any], ctx: dict[str, Any]) -> list[Any]:
    """``[ŷ(t+1) … ŷ(t+H_p)]`` (columns ``(n_out, 1)``, physical units) of ``PredictorArray.step``.

    ``forces``: ``H_p`` columns ``u(t) … u(t+H_p−1)`` ``(n_f, 1)``; ``ctx``: the context pieces of
    :func:`add_context` as flat columns (:meth:`ParamLayout.symbols`).
    """
    cfg = array.config
    n_out, n_f, n_u, n_y = cfg.n_outputs, cfg.n_forces, cfg.n_u, cfg.n_y
    member = _Member(array)
    pm, ps = _dm(_np(array.pose_mean)), _dm(_np(array.pose_scale))
    fm, fs = _dm(_np(array.force_mean)), _dm(_np(array.force_scale))
    ts = _dm(_np(array.target_scale))
    coeffs = _np(array.extrapolation) if cfg.target == "increment" else np.zeros(0)
    sw, sb = _np(array.skip_weight), _np(array.skip_bias)

    ph = ctx["pose_hist"]
    ypast = [(ph[r * n_out : (r + 1) * n_out] - pm) / ps for r in range(n_y)]  # normalised, oldest first
    past = [ctx["force_hist"][r * n_f : (r + 1) * n_f] for r in range(n_u - 1)]
    useq = [(u - fm) / fs for u in past + list(forces)]  # u(t−n_u+1) … u(t+H_p−1), normalised
    preds = []
    for k in range(cfg.hp):
        window = useq[k : k + n_u][::-1]  # u(t+k) … u(t+k−n_u+1)
        u_part = ca.vec(ca.horzcat(*window).T)  # row f·n_u + lag: force-major (eq. 23)
        lags = ca.horzcat(*ypast[-n_y:][::-1])  # (n_out, n_y), newest first
        if cfg.inputs == "all":
            x = ca.vertcat(u_part, ca.vec(lags.T))  # row 6·n_u + j·n_y + lag
            xs = [x] * n_out
        else:
            xs = [ca.vertcat(u_part, lags[j, :].T) for j in range(n_out)]
        groups = range(k * n_out, (k + 1) * n_out)
        out = member.level(groups, xs, ctx, k)
        if sw is not None:
            out = out + _level_matmul([w[None, :] for w in sw[k * n_out : (k + 1) * n_out]], xs) \
                + _dm(sb[k * n_out : (k + 1) * n_out])
        pred = ts * out
        for d, c in enumerate(coeffs):  # the extrapolation of ỹ(t+k+1) from its newest lags
            pred = pred + float(c) * ypast[-1 - d]
        ypast.append(pred)
        preds.append(pred)
    return [pm + ps * y for y in preds]


# ------------------------------------------------------------------------------ the NLP
def _vec6(v: Any) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, dtype=np.float64), (6,)).copy()


@dataclass
class IpoptSolution:
    U: np.ndarray  # (H_u, 6)
    cost: float  # J at U (CasADi, float64)
    status: str  # IPOPT's return status
    success: bool
    iterations: int
    wall: float  # s, perf_counter around the nlpsol call
    cpu: float  # s, thread CPU time of the call


class IpoptNMPC:
    """``NMPCProblem``'s optimisation problem for one array, built once, solved per control step.

    Parameters
    ----------
    array
        The :class:`~hcdrnn.models.PredictorArray` the problem's :class:`ArrayPredictor` wraps.
    problem
        The :class:`~hcdrnn.control.NMPCProblem` (horizons, weights and bounds are read from it).
    sym
        ``"SX"`` (scalar expression graph) or ``"MX"`` (matrix graph).
    tol, max_iter, options
        IPOPT's ``tol`` and ``max_iter``; extra nlpsol options (``{"ipopt.mu_init": …}``).
    """

    def __init__(self, array: Any, problem: Any, *, sym: str = "SX", tol: float = 1e-10, max_iter: int = 500,
                 options: dict[str, Any] | None = None) -> None:
        start = time.perf_counter()
        cfg = array.config
        hp, hu = problem.hp, problem.hu
        if hp != cfg.hp or cfg.n_outputs != 6 or cfg.n_forces != 6:
            raise ValueError("IpoptNMPC needs the problem's H_p equal to the array's, and 6 outputs and forces")
        S = {"SX": ca.SX, "MX": ca.MX}[sym]
        self.array, self.hp, self.hu = array, hp, hu
        self.layout = ParamLayout()
        add_context(self.layout, array)
        self.layout.add("reference", (hp, 6))
        self.layout.add("u_prev", (6,))
        x = S.sym("U", hu * 6)  # u(t) … u(t+H_u−1), row-major
        p = S.sym("p", self.layout.size)
        ctx = self.layout.symbols(p)
        U = [x[6 * j : 6 * j + 6] for j in range(hu)]
        Y = array_expr(array, [U[min(k, hu - 1)] for k in range(hp)], ctx)  # NMPCProblem.expand: last row held

        # NMPCProblem.residuals, term by term (J = Σ r²)
        sy, su = problem.y_scale, problem.u_scale
        y_min, y_max = _vec6(problem.y_min), _vec6(problem.y_max)
        ref = ctx["reference"]
        res = [(ref[6 * k : 6 * k + 6] - Y[k]) * (math.sqrt(problem.rho1) / sy) for k in range(hp)]
        prev = ctx["u_prev"]
        for j in range(hu):
            res.append((U[j] - prev) * (math.sqrt(problem.rho2) / su))
            prev = U[j]
        hi, lo = np.flatnonzero(np.isfinite(y_max)), np.flatnonzero(np.isfinite(y_min))
        if problem.rho_y > 0 and (hi.size or lo.size):
            for k in range(hp):  # w = max(ŷ − y_max, 0) − max(y_min − ŷ, 0) on the finite bounds
                w = S.zeros(6, 1)
                if hi.size:
                    w[hi.tolist()] = ca.fmax(Y[k][hi.tolist()] - _dm(y_max[hi]), 0)
                if lo.size:
                    w[lo.tolist()] = w[lo.tolist()] - ca.fmax(_dm(y_min[lo]) - Y[k][lo.tolist()], 0)
                res.append(w * (math.sqrt(problem.rho_y) / sy))
        J = ca.sumsqr(ca.vertcat(*res))
        # |Δu| ≤ Δu_max: g_j = u(t+j) − u(t+j−1), linear in x (u(t−1) a parameter)
        g = ca.vertcat(U[0] - ctx["u_prev"], *[U[j] - U[j - 1] for j in range(1, hu)])

        self.lbx = np.tile(_vec6(problem.u_min), hu)
        self.ubx = np.tile(_vec6(problem.u_max), hu)
        # legs NMPCProblem holds at u(t−1) (its fixed_forces, 1-based): no decision variables, bounds lbx = ubx
        self.fixed = [int(leg) - 1 for leg in getattr(problem, "fixed_forces", ())]
        du = np.tile(_vec6(problem.du_max), hu)
        self.lbg, self.ubg = -du, du
        self.predict_fn = ca.Function("predict", [x, p], [ca.vertcat(*Y)])
        self.cost_fn = ca.Function("cost", [x, p], [J])
        opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": tol,
                "ipopt.max_iter": max_iter}
        opts.update(options or {})
        self.solver = ca.nlpsol("nmpc", "ipopt", {"x": x, "p": p, "f": J, "g": g}, opts)
        self.build_time = time.perf_counter() - start

    def params(self, pose_hist: torch.Tensor, force_hist: torch.Tensor, state: Any, reference: torch.Tensor,
               u_prev: torch.Tensor) -> np.ndarray:
        """``p`` for one step: the predictor context, targets ``R (1, H_p, 6)`` and ``u(t−1) (1, 6)``
        (already put inside the box, as ``NMPCProblem.solve`` does)."""
        vals = context_values(self.array, pose_hist, force_hist, state)
        vals["reference"] = reference.reshape(self.hp, 6)
        vals["u_prev"] = u_prev.reshape(6)
        return self.layout.pack(vals)

    def predict(self, U: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Ŷ ``(H_p, 6)`` at decision rows ``U (H_u, 6)``."""
        return np.asarray(self.predict_fn(np.asarray(U, dtype=np.float64).reshape(-1), p)).reshape(self.hp, 6)

    def cost(self, U: np.ndarray, p: np.ndarray) -> float:
        return float(self.cost_fn(np.asarray(U, dtype=np.float64).reshape(-1), p))

    def solve(self, p: np.ndarray, x0: np.ndarray) -> IpoptSolution:
        """Minimise from the initial guess ``x0 (H_u, 6)``; ``wall``/``cpu`` time the IPOPT call alone."""
        x0 = np.array(x0, dtype=np.float64).reshape(-1)
        lbx, ubx = self.lbx, self.ubx
        if self.fixed:
            off = self.layout.pieces["u_prev"][0]
            lbx, ubx = lbx.copy(), ubx.copy()
            for j in range(self.hu):
                for leg in self.fixed:
                    lbx[6 * j + leg] = ubx[6 * j + leg] = x0[6 * j + leg] = p[off + leg]
        start, cpu = time.perf_counter(), time.thread_time()
        sol = self.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        wall, cpu = time.perf_counter() - start, time.thread_time() - cpu
        stats = self.solver.stats()
        U = np.asarray(sol["x"]).reshape(self.hu, 6)
        return IpoptSolution(U, float(sol["f"]), str(stats.get("return_status")), bool(stats.get("success")),
                             int(stats.get("iter_count", -1)), wall, cpu)
