"""Dead-zone training and prediction of a DRNN/HCDRNN :class:`~hcdrnn.models.PredictorArray` as explicit NumPy.

The same rules as the eager :func:`~hcdrnn.optim.dead_zone_array_epoch` (cascade, errors e_p,
:func:`~hcdrnn.optim.dead_zone_update` of all ``G`` networks per time step), with everything that
does not change within an epoch prepared once, so one time step is a few NumPy calls per level:

* Per stream, a workspace row ``w = [1, U, Y, Γ]``: the normalised forces ``u(t-n_u+1) … u(t+H_p-1)``,
  the normalised poses (``n_y`` measured rows, then one row per level: its prediction, or the true
  pose under teacher forcing) and the hidden outputs ``γ`` of every network.
* Level ``k``'s inputs ``X_k`` are a gather of ``w`` (positions probed once from
  :meth:`~hcdrnn.models.PredictorArray._level_inputs` with index-valued inputs); its prediction
  ``ỹ(t+k+1) = extrapolation + σ_r·(skip term + W^o γ)`` is ``w[:, :end_k] @ Q_k``, where the constant
  part of ``Q_k`` (extrapolation, skip term and bias, probed with a basis) is built once and its
  ``σ_r W^o`` block is written at every step.
* The context part of every network's ``S`` depends only on the state before the step, so it is one
  batched product for all ``G`` networks; the HCDRNN's logistic map ``Z`` does not depend on the data,
  so it is one ``(G, n)`` array shared by all streams, advanced with torch's operation order (the map
  is chaotic: its bits must match).

Weights and dead zones live in NumPy copies during the epoch and are written back into the member's
parameters and the optimizer state at its end. The results equal the eager path's to rounding (the
sums run in another order): float64 ~1e-13 relative after dozens of steps (tests/test_numpy_train.py).

:func:`numpy_predict` runs the same cascade loop (:func:`_run`) without errors and updates: the
predictions of ``array(...)`` from a fresh state, for the evaluation of every split
(:func:`hcdrnn.train.fast.evaluate_splits`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from hcdrnn.errors import ConfigError
from hcdrnn.models.array import PredictorArray, Windows
from hcdrnn.models.drnn import DRNN, HCDRNN, Z_FLOOR
from hcdrnn.optim.dead_zone import F_PRIME_FLOOR, DeadZone
from hcdrnn.shapes import to_numpy

__all__ = ["check_lengths", "numpy_epoch", "numpy_predict", "numpy_supported"]


def numpy_supported(array: PredictorArray) -> bool:
    """Whether the NumPy cascade runs ``array``: a DRNN/HCDRNN member without biases."""
    member = array.member
    return type(member) in (DRNN, HCDRNN) and not member.config.bias


def check_lengths(lengths: list[int], batch: int, steps: int) -> None:
    """Raise ValueError unless ``lengths`` gives one non-increasing count in ``[0, steps]`` per stream."""
    if len(lengths) != batch or any(a < b for a, b in zip(lengths, lengths[1:])):
        raise ValueError(f"lengths must give one non-increasing count per stream, got {lengths}")
    if lengths and (lengths[0] > steps or lengths[-1] < 0):
        raise ValueError(f"lengths must lie in [0, {steps}], got {lengths}")


class _Layout:
    """Fixed index maps and constants of one array's cascade in the workspace ``w = [1, U, Y, Γ]``."""

    def __init__(self, array: PredictorArray) -> None:
        cfg = array.config
        n_out, hp, n_f = cfg.n_outputs, cfg.hp, cfg.n_forces
        n = array.member.config.hidden
        self.hp, self.n_out, self.n = hp, n_out, n
        self.n_u_rows = cfg.n_u - 1 + hp
        self.u0 = 1
        self.y0 = self.u0 + self.n_u_rows * n_f  # Y rows: n_y measured, then hp fed
        self.fed0 = self.y0 + cfg.n_y * n_out
        self.g0 = self.y0 + (cfg.n_y + hp) * n_out
        self.size = self.g0 + hp * n_out * n
        self.fixed = self.fed0  # [1, U, measured Y] are written from the windows at every step
        positions = torch.arange(self.size, dtype=torch.float64)
        u_pos = positions[self.u0 : self.y0].reshape(self.n_u_rows, n_f)
        y_pos = positions[self.y0 : self.g0].reshape(cfg.n_y + hp, n_out)
        self.shared = cfg.inputs == "all"  # the n_out networks of a level see the same X
        idx = [array._level_inputs(y_pos[: cfg.n_y + k], u_pos, k).long().numpy() for k in range(hp)]  # (n_out, m)
        self.idx = np.stack([i[:1] if self.shared else i for i in idx])  # (hp, J, m), J = 1 or n_out
        self.q_const = self._affine_rows(array)  # (hp, size, n_out)
        # positions of σ_r W^o in Q: level k, network j, neuron i -> row g0 + (k·n_out + j)·n + i, column j
        g = np.arange(hp * n_out)
        rows = self.g0 + g[:, None] * n + np.arange(n)
        self.q_out_index = (g[:, None] // n_out, rows, g[:, None] % n_out)  # each (G, n)
        self.ends = [self.g0 + (k + 1) * n_out * n for k in range(hp)]

    def _affine_rows(self, array: PredictorArray) -> np.ndarray:
        """``Q_k`` without the networks: extrapolation + σ_r·(w_skip·X + b_skip) as a linear map of ``w``
        (probed with the basis of ``w``, row 0 the constant 1)."""
        cfg = array.config
        dtype = torch.float64
        basis = torch.eye(self.size, dtype=dtype)
        ub = basis[:, self.u0 : self.y0].reshape(self.size, self.n_u_rows, cfg.n_forces)
        yb = basis[:, self.y0 : self.g0].reshape(self.size, cfg.n_y + self.hp, self.n_out)
        ts = array.target_scale.to(dtype)
        q = np.zeros((self.hp, self.size, self.n_out))
        with torch.no_grad():
            coeffs = array.extrapolation.to(dtype)
            for k in range(self.hp):
                y = yb[:, : cfg.n_y + k]
                lin = torch.zeros(self.size, self.n_out, dtype=dtype)
                if coeffs.numel():
                    newest = y[:, y.shape[1] - coeffs.numel() :].flip(1)  # (size, d, n_out)
                    lin = torch.einsum("d,sdj->sj", coeffs, newest)
                if array.skip_weight is not None:
                    x = array._level_inputs(y, ub, k)  # (size, n_out, m)
                    lv = array.level(k)
                    lin = lin + ts * (array.skip_weight[lv].to(dtype) * x).sum(-1)
                    lin[0] += ts * array.skip_bias[lv].to(dtype)
                q[k] = lin.numpy()
        return q


def _check(array: PredictorArray, optimizer: DeadZone) -> dict[str, float]:
    member = array.member
    if not numpy_supported(array):
        raise ConfigError(f"the NumPy dead-zone epoch trains DRNN/HCDRNN members without biases, got {type(member).__name__}")
    if len(optimizer.param_groups) != 1:
        raise ValueError("the NumPy dead-zone epoch trains one parameter group (one array)")
    group = optimizer.param_groups[0]
    if [id(p) for p in group["params"]] != [id(member.w_in), id(member.w_ctx), id(member.w_out)]:
        raise ValueError("the optimizer does not hold this array's member weights")
    return {k: float(group[k]) for k in ("lr_out", "lr_in", "lr_ctx", "lr_delta")}


def _inputs(array: PredictorArray, windows: Windows, lay: _Layout, teacher_forcing: bool) -> tuple[np.ndarray, np.ndarray]:
    """The per-step fixed part of ``w`` ``(T, B, fixed | fed0+hp·n_out)`` and the normalised targets
    ``(T, B, G)``, with the eager cascade's expressions (same bits)."""
    with torch.no_grad():
        ypast, useq = array._normalised_history(windows.pose_hist, windows.force_hist, windows.forces)
        target = (windows.target - array.pose_mean) / array.pose_scale  # (B, T, H_p, n_out)
        lead = ypast.shape[:2]
        parts = [ypast.new_ones(*lead, 1), useq.flatten(-2), ypast.flatten(-2)]
        if teacher_forcing:
            parts.append(target.flatten(-2))
        fixed = torch.cat(parts, -1).transpose(0, 1)
    return np.ascontiguousarray(to_numpy(fixed)), np.ascontiguousarray(to_numpy(target.flatten(-2).transpose(0, 1)))


class _Net:
    """Weights, dead zones (with ``optimizer``) and recurrent state of the ``G`` networks during a
    NumPy epoch or forward pass."""

    def __init__(self, array: PredictorArray, lay: _Layout, batch: int, optimizer: DeadZone | None = None) -> None:
        member = array.member
        self.w_in, self.w_ctx, self.w_out = (to_numpy(p).copy() for p in (member.w_in, member.w_ctx, member.w_out))
        if optimizer is not None:
            self.deltas = [to_numpy(d).copy() for d in optimizer.group_deltas(optimizer.param_groups[0])]  # out, inp, ctx
        dtype = self.w_in.dtype
        g, n, v = self.w_ctx.shape
        self.context = np.zeros((batch, g, n, v), dtype)  # Γ(t-1), newest first
        self.hcdrnn = isinstance(member, HCDRNN)
        if self.hcdrnn:
            self.zeta = member.config.zeta
            self.z = to_numpy(member.z0).copy()  # (G, n): Z(t), the same in every stream
            self.chaos = to_numpy(member.chaos)[:, None]  # (G, 1)
        self.ts_g = np.tile(to_numpy(array.target_scale), lay.hp)[:, None]  # (G, 1): σ_r of network g
        self.q = lay.q_const.astype(dtype)

    def context_term(self, out: np.ndarray) -> None:
        """Σ_k (W^D_ik − a Z_i) γ_i(t-k) of every network into ``out (A, G, n)``."""
        cw = self.w_ctx if not self.hcdrnn else self.w_ctx - (self.chaos * self.z)[..., None]
        np.sum(cw * self.context[: len(out)], axis=-1, out=out)

    def advance(self, gamma: np.ndarray, active: int) -> None:
        """Γ(t) from γ(t) (streams that ended dropped), and Z(t+1)."""
        ctx = self.context[:active]
        ctx[..., 1:] = ctx[..., :-1]
        ctx[..., 0] = gamma
        if self.hcdrnn:
            z = self.zeta * self.z * (1.0 - self.z)
            self.z = np.clip(z, Z_FLOOR, 1.0 - Z_FLOOR)


class _Views:
    """Per-level views of the epoch's buffers for the first ``A`` streams (built when ``A`` changes):
    the workspace ``w``, the inputs ``x (H_p, A, J, m)``, the context terms and the predictions."""

    def __init__(self, net: _Net, lay: _Layout, w: np.ndarray, x: np.ndarray, pred: np.ndarray, active: int,
                 teacher_forcing: bool) -> None:
        hp, n_out, n = lay.hp, lay.n_out, lay.n
        g = hp * n_out
        self.w, self.x = w[:active], x[:, :active]
        self.cterm = np.zeros((active, g, n), w.dtype)
        w_in = net.w_in.reshape(hp, n_out, n, -1)
        self.levels = []
        for k in range(hp):
            gam = self.w[:, lay.g0 + k * n_out * n : lay.ends[k]]
            fed = self.w[:, lay.fed0 + k * n_out : lay.fed0 + (k + 1) * n_out]
            weight = w_in[k].reshape(n_out * n, -1).T if lay.shared else w_in[k]
            self.levels.append((lay.idx[k], self.x[k], gam, self.cterm.reshape(active, hp, -1)[:, k], weight,
                                self.w[:, : lay.ends[k]], net.q[k, : lay.ends[k]], pred[:active, k] if teacher_forcing else fed))
        self.pred = (pred[:active] if teacher_forcing else self.w[:, lay.fed0 : lay.g0]).reshape(active, g)
        self.gamma = self.w[:, lay.g0 :].reshape(active, g, n)


def _cascade(net: _Net, lay: _Layout, v: _Views) -> None:
    """Levels ``1..H_p`` of one time step for the ``A`` rows of ``v.w``: fills Γ in ``w``, the inputs
    ``v.x`` and the predictions ``v.pred``."""
    net.q[lay.q_out_index] = net.ts_g * net.w_out  # σ_r W^o of every network
    net.context_term(v.cterm)
    w = v.w
    for idx, x, gam, cterm, weight, head, q, out in v.levels:
        np.take(w, idx, axis=1, out=x, mode="clip")  # (A, J, m); every index is valid
        if lay.shared:
            np.matmul(x[:, 0], weight, out=gam)
        else:
            gam[...] = np.matmul(weight, x[..., None])[..., 0].reshape(len(w), -1)
        gam += cterm
        np.tanh(gam, out=gam)
        np.matmul(head, q, out=out)


def _update(net: _Net, lay: _Layout, e: np.ndarray, x: np.ndarray, gamma: np.ndarray, rates: dict[str, float]) -> None:
    """:func:`~hcdrnn.optim.dead_zone_update` of all ``G`` networks from the ``A`` samples (their mean):
    ``e (A, G)``, ``x (H_p, A, J, m)``, ``gamma (A, G, n)``; the context is Γ(t-1)."""
    a = e.shape[0]
    g, n, v = net.w_ctx.shape
    ctx = net.context[:a]
    d_out, d_inp, d_ctx = net.deltas
    total = (lambda d: d[0]) if a == 1 else (lambda d: d.sum(0))  # noqa: E731  (over the samples)
    ae = np.abs(e)
    g2 = gamma * gamma
    f_prime = 1.0 - g2
    f_min = np.maximum(f_prime.min(-1), F_PRIME_FLOOR)  # (A, G)
    phi = net.w_out * f_prime  # (A, G, n)
    phi2 = phi * phi
    den_o = 1.0 + g2.sum(-1)
    gate_o = ae > d_out
    x2 = (x * x).sum(-1).transpose(1, 0, 2)  # (A, H_p, J)
    x2 = np.broadcast_to(x2, (a, lay.hp, lay.n_out)).reshape(a, g)
    den_i = 1.0 + phi2.sum(-1) * x2
    gate_i = ae > d_inp
    den_d = 1.0 + phi2 * (ctx * ctx).sum(-1)  # (A, G, n)
    gate_d = ae[..., None] > d_ctx
    inv = 1.0 / a
    fe, fa = f_min * e, f_min * ae
    c_o = np.where(gate_o, e / den_o, 0.0)  # (A, G)
    c_i = np.where(gate_i, fe / den_i, 0.0)
    c_d = np.where(gate_d, phi / den_d, 0.0) * fe[..., None]  # (A, G, n)
    # W^I: Σ_b coef_i φ Xᵀ, one product per level (A is the contraction)
    cp = (c_i[..., None] * phi).reshape(a, lay.hp, -1).transpose(1, 2, 0)  # (H_p, [J·]n, A)
    if lay.shared:
        d_w_in = np.matmul(cp, x[:, :, 0])  # (H_p, n_out·n, m)
    else:
        d_w_in = np.matmul(cp.reshape(lay.hp, lay.n_out, n, a), x.transpose(0, 2, 1, 3))  # (H_p, n_out, n, m)
    net.w_in += (2.0 * rates["lr_in"] * inv) * d_w_in.reshape(net.w_in.shape)
    net.w_ctx += (2.0 * rates["lr_ctx"] * inv) * total(c_d[..., None] * ctx)
    net.w_out += (2.0 * rates["lr_out"] * inv) * total(c_o[..., None] * gamma)
    k = 2.0 * rates["lr_delta"] * inv
    d_out += k * total(np.where(gate_o, ae / den_o, 0.0))
    d_inp += k * total(np.where(gate_i, fa / den_i, 0.0))
    d_ctx += k * total(np.where(gate_d, 1.0 / den_d, 0.0) * fa[..., None])


def _write_back(array: PredictorArray, optimizer: DeadZone, net: _Net) -> None:
    member = array.member
    with torch.no_grad():
        for p, w in zip((member.w_in, member.w_ctx, member.w_out), (net.w_in, net.w_ctx, net.w_out)):
            p.copy_(torch.from_numpy(w))
        for d, w in zip(optimizer.group_deltas(optimizer.param_groups[0]), net.deltas):
            d.copy_(torch.from_numpy(w))


def _lengths(windows: Windows, lengths: Sequence[int] | None) -> list[int]:
    batch, steps = windows.forces.shape[:2]
    out = [steps] * batch if lengths is None else [int(n) for n in lengths]
    check_lengths(out, batch, steps)
    return out


def _run(net: _Net, lay: _Layout, fixed: np.ndarray, lengths: list[int], teacher_forcing: bool) -> Iterator[_Views]:
    """The cascade over time steps ``0 … lengths[0]-1`` of the streams still running (``lengths``
    non-increasing): yields each step's views after :func:`_cascade`; on resumption advances the
    state (so an update between the two sees Γ(t-1))."""
    dtype = net.w_in.dtype
    batch = len(lengths)
    w = np.zeros((batch, lay.size), dtype)
    x_buf = np.zeros((lay.hp, batch, *lay.idx.shape[1:]), dtype)
    pred = np.zeros((batch, lay.hp, lay.n_out), dtype)
    active, views = batch, None
    for t in range(lengths[0] if lengths else 0):
        while lengths[active - 1] <= t:
            active -= 1
        if views is None or len(views.w) != active:
            views = _Views(net, lay, w, x_buf, pred, active, teacher_forcing)
        views.w[:, : fixed.shape[-1]] = fixed[t, :active]
        _cascade(net, lay, views)
        yield views
        net.advance(views.gamma, active)


def _prepared(array: PredictorArray, windows: Windows, lay: _Layout, run: int, teacher_forcing: bool,
              dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_inputs` of the first ``run`` steps in ``dtype``."""
    fixed, target = _inputs(array, Windows(*(x[:, :run] for x in windows)), lay, teacher_forcing)
    return fixed.astype(dtype, copy=False), target.astype(dtype, copy=False)


def numpy_epoch(
    array: PredictorArray, optimizer: DeadZone, windows: Windows, *, teacher_forcing: bool = False,
    lengths: Sequence[int] | None = None,
) -> Tensor:
    """:func:`~hcdrnn.optim.dead_zone_array_epoch` in NumPy (the module docstring): the same arguments,
    rules and result ``(G,)`` mean |e_p|; the member weights and the optimizer's dead zones are
    updated at the end of the epoch."""
    rates = _check(array, optimizer)
    steps = windows.forces.shape[1]
    ragged = lengths is not None
    lengths = _lengths(windows, lengths)
    lay = _Layout(array)
    net = _Net(array, lay, len(lengths), optimizer)
    total = np.zeros(net.w_in.shape[0], net.w_in.dtype)
    if lengths and lengths[0]:
        fixed, target = _prepared(array, windows, lay, lengths[0], teacher_forcing, net.w_in.dtype)
        ts = net.ts_g[:, 0]
        for t, views in enumerate(_run(net, lay, fixed, lengths, teacher_forcing)):
            active = len(views.w)
            e = (target[t, :active] - views.pred) / ts  # (A, G)
            _update(net, lay, e, views.x, views.gamma, rates)
            total += np.abs(e).sum(0) if ragged else np.abs(e).mean(0)
    _write_back(array, optimizer, net)
    count = sum(lengths) if ragged else steps
    return torch.from_numpy(total / max(count, 1)).to(windows.forces.device)


@torch.no_grad()
def numpy_predict(array: PredictorArray, windows: Windows, *, lengths: Sequence[int] | None = None) -> Tensor:
    """``array(pose_hist, force_hist, forces)[0]`` over windows ``(B, T, …)`` from a fresh state, in
    NumPy (the cascade of :func:`numpy_epoch` without updates), equal to it to rounding; returns
    ``(B, T, H_p, n_out)`` in physical units. With ``lengths`` (non-increasing, one per stream), the
    steps past a stream's length are not run: they hold the pose mean."""
    if not numpy_supported(array):
        raise ConfigError(f"the NumPy forward pass runs DRNN/HCDRNN members without biases, got {type(array.member).__name__}")
    batch, steps = windows.forces.shape[:2]
    lengths = _lengths(windows, lengths)
    lay = _Layout(array)
    net = _Net(array, lay, batch)
    out = np.zeros((steps, batch, lay.hp * lay.n_out), net.w_in.dtype)
    if lengths and lengths[0]:
        fixed, _ = _prepared(array, windows, lay, lengths[0], False, net.w_in.dtype)
        for t, views in enumerate(_run(net, lay, fixed, lengths, False)):
            out[t, : len(views.w)] = views.pred
    norm = torch.from_numpy(out).transpose(0, 1).reshape(batch, steps, lay.hp, lay.n_out).to(windows.forces.device)
    return array.pose_mean + array.pose_scale * norm
