"""The NMPC's fast path: predictions ``Ŷ`` and sensitivities ``∂Ŷ/∂U`` by explicit forward recursions, in NumPy.

The reference is reverse-mode autograd through the torch predictor (:meth:`NMPCProblem.jacobian
<hcdrnn.control.nmpc.NMPCProblem.jacobian>`); at one row a step of it is some 2,700 small torch ops,
each a few µs of dispatch. Here the same numbers come from a few NumPy ops per cascade level
(``tests/test_sensitivity.py`` checks them against autograd to 1e−10 in float64).

**Arrays** (:class:`ArrayLinearisation`). Within one solve the predictor's context is fixed: the
measured pose and force histories and the recurrent state of every level (the initial state for
``ArrayPredictor(state="initial")``, the carried one otherwise). Each level ``k`` of
:meth:`PredictorArray.cascade <hcdrnn.models.PredictorArray.cascade>` is then a feed-forward
function of its input window ``X_k``, and ``X_k`` is a *linear* selection of the normalised
sequence ``Z = [ỹ(t−n_y+1) … ỹ(t+H_p−1); u(t−n_u+1) … u(t+H_p−1)]`` (measured poses, earlier
levels' predictions, past and planned forces). The selection, the members' input weights, the skip
term, the extrapolation and the target scale are folded once into one matrix per level,
``R_k = [W_k M_k; ext_k + σ_r ∘ w_skip,k M_k]``, so a level is ``R_k Z`` (the members' drive and the
affine part), the member's own nonlinearity on the drive. ``R_k`` is split once by the parts of ``Z``:
the measured history and the bias give one vector per solve (with the recurrent state's context term,
cached apart, :meth:`ArrayLinearisation.state_terms`), the planned forces one product per call, the
earlier levels' predictions the only part the recursion fills. The tangents of all levels then solve
one strictly lower block-triangular system (level k's drive gradient ``coef`` times its rows on the
earlier predictions), by block forward substitution. The
matrices come from probing the array's own (linear) ``_level_inputs`` and ``_extrapolate`` with a
basis, so the layout is the array's, whatever ``n_y``, ``n_u`` and ``inputs``. Members: DRNN,
HCDRNN, MLP, GRU; any other member has no fast path (the predictor falls back to autograd).

**ARX** (:class:`AffineMap`): ``Ŷ`` is affine in the history and the planned forces; the maps are
probed once from the predictor's own ``predict``, so ``∂Ŷ/∂U`` is a constant matrix.

**TS fuzzy** (:class:`FuzzyLinearisation`): the rollout of the rule-weighted local ARX models, its
tangents carried step by step, the normalised Gaussian memberships differentiated with the poses they
are scheduled on (``tests/test_fuzzy_sensitivity.py``).

Cached NumPy copies of weights are rebuilt when any parameter or buffer of the source module is
modified in place (torch's version counters), so a predictor whose array is trained further stays
correct. Leading axes of ``forces`` broadcast against the context's batch, as for ``predict``.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from hcdrnn.errors import ConfigError
from hcdrnn.models.baselines import GRU, MLP
from hcdrnn.models.drnn import DRNN, HCDRNN
from hcdrnn.shapes import to_numpy

__all__ = ["AffineMap", "ArrayLinearisation", "FuzzyLinearisation", "Versions", "module_version", "supported_member",
           "tensor_leaves", "versions"]


def module_version(module: nn.Module) -> tuple[int, ...]:
    """In-place modification counters of a module's parameters and buffers (a cache key)."""
    return tuple(t._version for t in (*module.parameters(), *module.buffers()))


def supported_member(member: nn.Module) -> bool:
    """Whether :class:`ArrayLinearisation` has a head for this member stack."""
    return type(member) in (DRNN, HCDRNN, MLP, GRU)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


class ArrayLinearisation:
    """Forward-sensitivity evaluation of the first ``hp`` levels of a :class:`~hcdrnn.models.PredictorArray`.

    Built once per array (``rebuild`` when its weights changed); :meth:`context` turns a predictor
    context into NumPy constants, :meth:`__call__` evaluates ``Ŷ`` and optionally ``∂Ŷ/∂U``. The
    evaluation works in buffers kept per shape (:meth:`_workspace`, :meth:`_tangent_workspace`), so one
    instance serves one thread; copies and pickles leave them behind.
    """

    def __init__(self, array: nn.Module, hp: int) -> None:
        self.array, self.hp = array, hp
        self.version = module_version(array)
        cfg, member = array.config, array.member
        self.n_y, self.n_u = cfg.n_y, cfg.n_u
        dtype = array.pose_mean.dtype
        self.ly, self.lu = (cfg.n_y + hp) * 6, (cfg.n_u - 1 + hp) * 6  # Z = [poses; forces], flattened
        size = self.ly + self.lu
        with torch.no_grad():
            basis = torch.eye(size, dtype=dtype)
            yb, ub = basis[:, : self.ly].reshape(size, -1, 6), basis[:, self.ly :].reshape(size, -1, 6)
            W, b = self._input_weights(member)  # (G, K, m), (G, K) or None
            ts = array.target_scale
            self.rows, self.bias = [], []  # per level: R_k (6K + 6, size), bias (6K + 6,)
            for k in range(hp):
                lv = array.level(k)
                M = array._level_inputs(yb[:, : cfg.n_y + k], ub, k).permute(1, 2, 0)  # (6, m, size): X_k = M Z
                drive = (W[lv] @ M).flatten(0, 1)  # (6K, size)
                lin = array._extrapolate(yb[:, : cfg.n_y + k]).T  # (6, size)
                lin_b = torch.zeros(6, dtype=dtype)
                if array.skip_weight is not None:
                    lin = lin + ts[:, None] * (array.skip_weight[lv].unsqueeze(1) @ M).squeeze(1)
                    lin_b = ts * array.skip_bias[lv]
                drive_b = torch.zeros(drive.shape[0], dtype=dtype) if b is None else b[lv].flatten()
                self.rows.append(to_numpy(torch.cat([drive, lin])))
                self.bias.append(to_numpy(torch.cat([drive_b, lin_b]))[:, None])
        self.K = W.shape[1]
        self.kind = "gru" if isinstance(member, GRU) else "mlp" if isinstance(member, MLP) else "drnn"
        p = {n: to_numpy(t) for n, t in member.named_parameters()}
        ts_g = np.tile(to_numpy(ts), cfg.hp)  # σ_r of every group g = 6k + j
        self.w_out = p["w_out"] * ts_g[:, None]  # (G, K'), σ_r folded into the read-out
        self.b_out = None if member.b_out is None else p["b_out"] * ts_g
        self.w_levels = self.w_out[: 6 * hp].reshape(hp, 6, -1)  # (hp, 6, K'): the read-out of each level
        if self.kind == "mlp":
            self.layers = [(to_numpy(w), None if not member.biases else to_numpy(member.biases[i])) for i, w in
                           enumerate(member.weights)][1:]
        if self.kind == "drnn":
            self.w_ctx = p["w_ctx"][: 6 * hp]
            self.chaos = to_numpy(member.chaos)[: 6 * hp] if isinstance(member, HCDRNN) else None
        if self.kind == "gru":
            self.w_hh = p["w_hh"]
            self.b_hh = None if member.b_hh is None else p["b_hh"]
        self.pose_mean, self.pose_scale = to_numpy(array.pose_mean), to_numpy(array.pose_scale)
        self.force_mean, self.force_scale = to_numpy(array.force_mean), to_numpy(array.force_scale)
        stack = lambda pose, force: np.concatenate([np.tile(pose, cfg.n_y), np.tile(force, cfg.n_u - 1)])  # noqa: E731
        self.hist_mean = stack(self.pose_mean, self.force_mean)  # of the history [y(t−n_y+1) … y(t); u(…) … u(t−1)]
        self.hist_scale = stack(self.pose_scale, self.force_scale)
        self._split_rows(cfg.n_y * 6)
        if self.kind == "drnn":  # level k's predictions from [γ_k, affine_k]: [block-diagonal w_k; I]
            K, eye = self.K, np.eye(6, dtype=self.w_levels.dtype)
            self.readout = np.concatenate([(self.w_levels[:, :, :, None] * eye[:, None, :]).reshape(hp, 6 * K, 6),
                                           np.broadcast_to(eye, (hp, 6, 6))], 1)
        self._seeded: dict[int, tuple[np.ndarray, tuple]] = {}  # id(seed): (seed, its constant tangent drive)
        self._workspaces: dict[tuple, SimpleNamespace] = {}  # buffers of __call__ and _tangents, per shape
        self.tangent_scale = np.tile(self.pose_scale, hp)[:, None]  # ∂Ŷ/∂P, (hp·6, 1)

    def __getstate__(self) -> dict[str, Any]:
        """The state for copies and pickles, without the evaluation buffers (their views of one another would
        not survive) and the seed cache (keyed by ``id``)."""
        return {**self.__dict__, "_workspaces": {}, "_seeded": {}}

    def _split_rows(self, ny6: int) -> None:
        """Split every ``R_k`` by the parts of ``Z``: measured history (fixed within a solve), planned
        forces (fixed within a call) and earlier levels' predictions (the only part the recursion fills)."""
        fut = slice(self.ly + self.lu - 6 * self.hp, self.ly + self.lu)
        hist = np.r_[0:ny6, self.ly : fut.start]
        stacked = np.concatenate(self.rows)  # (hp·(6K + 6), size)
        self.hist_rows, self.fut_rows = stacked[:, hist].T.copy(), stacked[:, fut].T.copy()
        self.hist_bias = np.concatenate(self.bias)[:, 0]
        if self.b_out is not None:  # the read-out bias joins the affine part of each level
            self.hist_bias.reshape(self.hp, -1)[:, 6 * self.K :] += self.b_out[: 6 * self.hp].reshape(self.hp, 6)
        # level k reads the predictions of levels 0..k−1 only (its later columns meet zeros in Z)
        self.pred_rows = [r[:, ny6 : ny6 + 6 * k].T.copy() for k, r in enumerate(self.rows)]
        width, hp6 = 6 * self.K + 6, 6 * self.hp
        earlier = np.zeros((self.hp, width, hp6), dtype=stacked.dtype)  # R_k on the predictions: a strictly lower block triangle
        for k, r in enumerate(self.rows):
            earlier[k, :, : 6 * k] = r[:, ny6 : ny6 + 6 * k]
        self.earlier_drive = earlier[:, : 6 * self.K].reshape(self.hp, 6, self.K, hp6)
        self.earlier_affine = earlier[:, 6 * self.K :]

    @staticmethod
    def _input_weights(member: nn.Module) -> tuple[Tensor, Tensor | None]:
        """The member's input-side affine map (its "drive"): W (G, K, m) and bias (G, K)."""
        if isinstance(member, GRU):
            return member.w_ih, member.b_ih
        if isinstance(member, MLP):
            return member.weights[0], member.biases[0] if member.config.bias else None
        return member.w_in, member.b_hidden

    # ------------------------------------------------------------------ context
    def state_terms(self, state: Any) -> dict[str, np.ndarray]:
        """NumPy constants of the members' recurrent state (for DRNN/HCDRNN the context term
        ``Σ_k (W^D − aZ) γ(t−k)``, a constant offset of the drive; for the GRU its hidden state); they change
        only with the state, so a predictor that plans from a fixed state builds them once."""
        levels = state[: self.hp]
        if self.kind == "drnn":
            weight = self.w_ctx  # (G, n, v)
            if self.chaos is not None:  # HCDRNN: W^D − a·Z(t)
                z = to_numpy(torch.cat([level.z for level in levels], -2))  # (B, G, n)
                weight = weight - (self.chaos[:, None] * z)[..., None]
            context = to_numpy(torch.cat([level.context for level in levels], -3))  # (B, G, n, v)
            drive = (weight * context).sum(-1).reshape(*context.shape[:-3], self.hp, 6 * self.K)
            offset = np.zeros((*drive.shape[:-1], 6 * self.K + 6), dtype=drive.dtype)
            offset[..., : 6 * self.K] = drive
            return {"offset": offset.reshape(*drive.shape[:-2], -1)}  # (B, hp·(6K + 6)), 0 on the affine rows
        if self.kind == "gru":
            return {"h": to_numpy(torch.cat([level.hidden for level in levels], -2))}  # (B, G, h)
        return {}

    def context(self, pose_hist: Tensor, force_hist: Tensor, terms: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """NumPy constants of one solve: the history and bias part of every level's ``R_k Z`` (with the
        state's drive offset of :meth:`state_terms` ``terms``) and the other state terms."""
        ph, fh = to_numpy(pose_hist), to_numpy(force_hist)
        y = ph[..., ph.shape[-2] - self.n_y :, :].reshape(*ph.shape[:-2], -1)  # (B, n_y·6)
        u = fh[..., fh.shape[-2] - (self.n_u - 1) :, :].reshape(*fh.shape[:-2], -1)
        hist = (np.concatenate([y, u], -1) - self.hist_mean) / self.hist_scale  # normalised
        base = hist @ self.hist_rows + self.hist_bias  # (B, hp·(6K + 6))
        out = {key: value for key, value in terms.items() if key != "offset"}
        out["base"] = base + terms["offset"] if "offset" in terms else base
        return out

    # ------------------------------------------------------------------ evaluation
    def __call__(self, ctx: dict[str, np.ndarray], forces: np.ndarray,
                 seed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """``Ŷ (..., B, hp, 6)`` and, given ``seed = ∂F/∂U`` (hp·6, n), ``∂Ŷ/∂U (..., B, hp·6, n)``.

        ``forces`` ``F = [u(t) … u(t+hp−1)]`` ``(..., B, hp, 6)``; the context's batch is ``B``. The levels
        are evaluated in place in :meth:`_workspace` buffers (the returned arrays are new).
        """
        lead = forces.shape[:-2]
        fut = ((forces - self.force_mean) / self.force_scale).reshape(*lead, -1)
        ws = self._workspace(lead, np.result_type(ctx["base"], fut))
        np.matmul(fut, self.fut_rows, out=ws.base)
        ws.base += ctx["base"]  # R_k Z of every level without the predictions
        grad = seed is not None
        for k, (s, drive, affine, earlier, out, head) in enumerate(ws.levels):
            if k:
                s += earlier @ self.pred_rows[k]
            if self.kind == "drnn":  # tanh of the drive (the context term is in it, :meth:`state_terms`)
                np.tanh(drive, out=drive)  # in place: R_k Z becomes [γ_k, affine_k]
                np.matmul(s, self.readout[k], out=out)  # affine_k + w_k γ_k
                continue
            y, coef = self._head(drive, ctx, slice(6 * k, 6 * k + 6), grad)
            np.add(affine, y, out=out)
            if grad:
                head[...] = coef
        Y = self.pose_mean + self.pose_scale * ws.P.reshape(*lead, self.hp, 6)
        if not grad:
            return Y, None
        coefs = self.w_levels * (1.0 - ws.gamma * ws.gamma) if self.kind == "drnn" else ws.heads
        return Y, self.tangent_scale * self._tangents(coefs, seed)

    def _workspace(self, lead: tuple[int, ...], dtype: np.dtype) -> SimpleNamespace:
        """Buffers of one evaluation for forces of leading shape ``lead`` (built once per shape and dtype):
        ``base`` every level's ``R_k Z`` (..., hp·(6K + 6)), ``P`` the normalised predictions (..., hp·6),
        ``heads`` the MLP's or GRU's drive gradients (..., hp, 6, K), ``gamma`` the drives' part of ``base``
        (..., hp, 6, K), a DRNN's tanh once evaluated, and per level the views (``R_k Z``, its drive
        (..., 6, K), its affine part, the earlier predictions, this level's predictions, its ``heads``).
        Evaluations write into them, so one instance serves one thread."""
        key = (lead, dtype)
        ws = self._workspaces.get(key)
        if ws is None:
            if len(self._workspaces) >= 8:
                self._workspaces.clear()
            hp, K, K6 = self.hp, self.K, 6 * self.K
            base = np.empty((*lead, hp * (K6 + 6)), dtype=dtype)
            rows = base.reshape(*lead, hp, K6 + 6)
            P = np.empty((*lead, 6 * hp), dtype=dtype)
            heads = np.empty((*lead, hp, 6, K), dtype=dtype)
            levels = [(rows[..., k, :], rows[..., k, :K6].reshape(*lead, 6, K), rows[..., k, K6:], P[..., : 6 * k],
                       P[..., 6 * k : 6 * k + 6], heads[..., k, :, :]) for k in range(hp)]
            ws = self._workspaces[key] = SimpleNamespace(base=base, P=P, heads=heads, levels=levels,
                                                         gamma=rows[..., :K6].reshape(*lead, hp, 6, K))
        return ws

    def _tangents(self, coefs: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """``∂P/∂U (..., hp·6, n)`` of the normalised predictions from the levels' drive gradients ``coefs``.

        Level k's tangent is ``direct_k + T_k ∂P/∂U``: ``direct_k`` through the planned forces,
        ``T_k = [coef_k ⊙ drive rows; affine rows]`` of ``R_k`` on the earlier levels' predictions. ``T`` is
        strictly lower block triangular, so ``(I − T) ∂P/∂U = direct`` is solved by block forward substitution.
        The result is a :meth:`_tangent_workspace` buffer (overwritten by the next call).
        """
        affine, drive = self._seed_drive(seed)
        ws = self._tangent_workspace(coefs.shape[:-3], coefs.dtype, seed.shape[-1])
        c = coefs[..., None, :]  # (..., hp, 6, 1, K)
        np.add(affine, np.matmul(c, drive, out=ws.direct)[..., 0, :], out=ws.dP)  # the direct terms
        np.add(self.earlier_affine, np.matmul(c, self.earlier_drive, out=ws.earlier)[..., 0, :], out=ws.T)
        for rows, T_rows, before in ws.steps:
            rows += T_rows @ before
        return ws.dP.reshape(ws.dP.shape[:-3] + (6 * self.hp, -1))

    def _tangent_workspace(self, lead: tuple[int, ...], dtype: np.dtype, n: int) -> SimpleNamespace:
        """Buffers of :meth:`_tangents` for ``lead`` leading axes and ``n`` decision variables (built once per
        shape and dtype): the products of the drive gradients with the drive rows on the planned forces
        (``direct``) and on the earlier predictions (``earlier``), ``dP`` (..., hp, 6, n), ``T``
        (..., hp, 6, hp·6), and per forward-substitution step the views (level k's rows of ``dP``, their
        ``T`` on the earlier levels, the earlier levels' rows of ``dP``)."""
        key = ("tangents", lead, dtype, n)
        ws = self._workspaces.get(key)
        if ws is None:
            if len(self._workspaces) >= 8:
                self._workspaces.clear()
            hp, hp6 = self.hp, 6 * self.hp
            dP, T = np.empty((*lead, hp, 6, n), dtype=dtype), np.empty((*lead, hp, 6, hp6), dtype=dtype)
            flat_dP, flat_T = dP.reshape(*lead, hp6, n), T.reshape(*lead, hp6, hp6)
            steps = [(flat_dP[..., 6 * k : 6 * k + 6, :], flat_T[..., 6 * k : 6 * k + 6, : 6 * k],
                      flat_dP[..., : 6 * k, :]) for k in range(1, hp)]
            ws = self._workspaces[key] = SimpleNamespace(
                direct=np.empty((*lead, hp, 6, 1, n), dtype=dtype), dP=dP,
                earlier=np.empty((*lead, hp, 6, 1, hp6), dtype=dtype), T=T, steps=steps)
        return ws

    def _seed_drive(self, seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``R_k`` applied to the planned forces' tangents ``seed / σ_u``: its affine rows ``(hp, 6, n)`` and
        drive rows ``(hp, 6, K, n)`` (constant for one seed; cached for the last few seeds seen)."""
        hit = self._seeded.get(id(seed))
        if hit is None or hit[0] is not seed:
            rows = (self.fut_rows.T @ (seed / np.tile(self.force_scale, self.hp)[:, None])).reshape(self.hp, -1, seed.shape[-1])
            K6 = 6 * self.K
            if len(self._seeded) >= 8:
                self._seeded.clear()
            hit = self._seeded[id(seed)] = (seed, (rows[:, K6:], rows[:, :K6].reshape(self.hp, 6, self.K, -1)))
        return hit[1]

    def _head(self, drive: np.ndarray, ctx: dict[str, np.ndarray], g: slice,
              grad: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """The MLP's or GRU's output ``σ_r·(net)`` (..., 6) from its drive (..., 6, K), and ``coef`` (..., 6, K),
        its gradient with respect to the drive (the members of one level are independent; the DRNN's
        head, a tanh, is inline in :meth:`__call__`)."""
        w_out = self.w_out[g]
        if self.kind == "mlp":
            hs = [np.tanh(drive)]
            for w, b in self.layers:
                pre = (w[g] @ hs[-1][..., None])[..., 0]
                hs.append(np.tanh(pre if b is None else pre + b[g]))
            y = (w_out * hs[-1]).sum(-1)
            coef = None
            if grad:
                coef = w_out * (1.0 - hs[-1] * hs[-1])
                for (w, _), h in zip(reversed(self.layers), reversed(hs[:-1])):
                    coef = (coef[..., None, :] @ w[g])[..., 0, :] * (1.0 - h * h)
        else:  # GRU with the hidden state of the context
            h = ctx["h"][..., g, :]
            rec = (self.w_hh[g] @ h[..., None])[..., 0]
            rec = rec if self.b_hh is None else rec + self.b_hh[g]
            (d_r, d_u, d_c), (r_r, r_u, r_c) = np.split(drive, 3, -1), np.split(rec, 3, -1)
            reset, update = _sigmoid(d_r + r_r), _sigmoid(d_u + r_u)
            cand = np.tanh(d_c + reset * r_c)
            y = (w_out * ((1.0 - update) * cand + update * h)).sum(-1)
            coef = None
            if grad:
                a_c = w_out * (1.0 - update) * (1.0 - cand * cand)
                a_u = w_out * (h - cand) * update * (1.0 - update)
                coef = np.concatenate([a_c * r_c * reset * (1.0 - reset), a_u, a_c], -1)
        return y, coef  # the read-out bias b_out is part of the level's affine rows (:meth:`_split_rows`)


class AffineMap:
    """``Ŷ = c + M_h h + M_F F`` of a predictor that is affine in its history ``h`` and planned forces ``F``.

    Probed once from ``predict`` (basis vectors as batch rows), so the maps are the predictor's own.
    """

    def __init__(self, predictor: Any) -> None:
        hp, n_y, n_u = predictor.hp, predictor.n_y, predictor.n_u
        dt = predictor.dtype
        ny, nu, nf = n_y * 6, (n_u - 1) * 6, hp * 6
        size = ny + nu + nf
        basis = torch.cat([torch.eye(size, dtype=dt), torch.zeros(1, size, dtype=dt)])  # last row: the constant
        saved = predictor.pose_hist, predictor.force_hist
        try:
            predictor.pose_hist = basis[:, :ny].reshape(size + 1, n_y, 6)
            predictor.force_hist = basis[:, ny : ny + nu].reshape(size + 1, n_u - 1, 6)
            with torch.no_grad():
                Y = predictor.predict(basis[:, ny + nu :].reshape(size + 1, hp, 6)).flatten(1)  # (size + 1, hp·6)
        finally:
            predictor.pose_hist, predictor.force_hist = saved
        c = Y[-1]
        M = (Y[:-1] - c).T  # (hp·6, size)
        self.c, self.M_h, self.M_F = to_numpy(c), to_numpy(M[:, : ny + nu]), to_numpy(M[:, ny + nu :])
        self.n_y, self.n_u = n_y, n_u

    def __call__(self, pose_hist: Tensor, force_hist: Tensor, forces: np.ndarray,
                 seed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """``Ŷ (..., B, hp, 6)`` and, given ``seed = ∂F/∂U``, the constant ``∂Ŷ/∂U`` broadcast to the batch."""
        h = torch.cat([pose_hist[:, pose_hist.shape[1] - self.n_y :].flatten(1),
                       force_hist[:, force_hist.shape[1] - (self.n_u - 1) :].flatten(1)], 1)
        base = to_numpy(h) @ self.M_h.T + self.c  # (B, hp·6)
        lead = forces.shape[:-2]
        Y = (base + forces.reshape(*lead, -1) @ self.M_F.T).reshape(forces.shape)
        if seed is None:
            return Y, None
        return Y, np.broadcast_to(self.M_F @ seed, (*lead, self.M_F.shape[0], seed.shape[-1])).copy()


class FuzzyLinearisation:
    """Forward-sensitivity rollout of a :class:`~hcdrnn.control.fuzzy.TSFuzzyModel` over planned forces.

    Step ``k`` of :meth:`TSFuzzyModel.predict <hcdrnn.control.fuzzy.TSFuzzyModel.predict>` is
    ``ŷ(t+k+1) = Σ_r w_r L_r``, ``L_r = A_r φ_y + B_r φ_u + c_r`` on the pose window ``φ_y`` (measured
    poses, then the rollout's own) and the force window ``φ_u``, with ``w = softmax(ℓ)`` of the rules'
    Gaussian log-memberships at ``x = y(t+k)`` on the scheduling axes. Up to a term common to all rules
    (which the softmax drops), ``ℓ_r = (x − o)·(c_r − o)/σ² − ½‖(c_r − o)/σ‖²`` with ``o`` the centres'
    mean, an affine map of the pose (:attr:`gain`); hence ``∂w_r/∂x = w_r (g_r − Σ_r' w_r' g_r')`` with
    ``g_r = (c_r − o)/σ²`` (the same as with ``g_r = −(x − c_r)/σ²``). The tangent of a step is then

        dŷ(t+k+1) = Āᵀ dφ_y + B̄ᵀ dφ_u + Σ_r L_r (w_r (g_r − ḡ))ᵀ dx,   Ā = Σ_r w_r A_r, B̄ = Σ_r w_r B_r,

    the membership term folded into ``Ā``'s block of ``y(t+k)``. The force part of every step comes in
    one product with the constant seed windows, so only the pose part recurs, step by step (one matrix
    product each). Windows are stored oldest lag first: the model's regressor rows are reordered once.
    """

    def __init__(self, model: nn.Module) -> None:
        cfg = model.config
        self.n_y, self.n_u, self.n_f = cfg.n_y, cfg.n_u, cfg.n_f
        R, ny6, nu6, n_out = cfg.n_rules, cfg.n_y * cfg.n_out, cfg.n_u * cfg.n_f, cfg.n_out
        self.R, self.n_out = R, n_out
        theta = to_numpy(model.theta)  # (R, P, n_out), lags newest first
        ty = theta[:, :ny6].reshape(R, cfg.n_y, n_out, n_out)[:, ::-1].reshape(R, ny6, n_out)  # oldest first
        tu = theta[:, ny6:].reshape(R, cfg.n_u, cfg.n_f, n_out)[:, ::-1].reshape(R, nu6, n_out)
        self.local_y = np.ascontiguousarray(ty.transpose(1, 0, 2).reshape(ny6, R * n_out))  # φ_y ↦ every L_r
        self.local_u = np.ascontiguousarray(tu.transpose(1, 0, 2).reshape(cfg.n_u, cfg.n_f, R * n_out))  # per lag
        self.bias = to_numpy(model.bias).reshape(R * n_out).copy()
        self.blend_y = np.ascontiguousarray(ty.transpose(0, 2, 1).reshape(R, n_out * ny6))  # w ↦ Āᵀ
        self.blend_u = np.ascontiguousarray(tu.transpose(0, 2, 1).reshape(R, n_out * nu6))  # w ↦ B̄ᵀ
        centres, sigma, axes = to_numpy(model.centres), to_numpy(model.sigma), list(cfg.scheduling)
        self.origin = np.zeros(n_out, dtype=centres.dtype)
        self.origin[axes] = centres.mean(0)  # o per pose axis (an axis scheduled twice: either mean, as exact)
        origin = self.origin[axes]
        self.gain = np.zeros((n_out, R), dtype=centres.dtype)  # ℓ = (y − o) @ gain + offset; gainᵀ: the g_r
        np.add.at(self.gain, axes, ((centres - origin) / sigma**2).T)
        self.offset = -0.5 * np.square((centres - origin) / sigma).sum(-1)
        self.g = np.ascontiguousarray(self.gain.T)  # (R, n_out)
        self._seed: tuple[Any, np.ndarray] = (None, np.empty(0))  # (seed, its force windows)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_seed": (None, np.empty(0))}

    def context(self, pose_hist: Tensor, force_hist: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """The poses ``y(t−n_y+1) … y(t)`` and forces ``u(t−n_u+1) … u(t−1)`` of the histories, NumPy."""
        ph, fh = to_numpy(pose_hist), to_numpy(force_hist)
        return ph[..., ph.shape[-2] - self.n_y :, :], fh[..., fh.shape[-2] - (self.n_u - 1) :, :]

    def __call__(self, ctx: tuple[np.ndarray, np.ndarray], forces: np.ndarray,
                 seed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """``Ŷ (..., B, hp, 6)`` and, given ``seed = ∂F/∂U`` (hp·6, n), ``∂Ŷ/∂U (..., B, hp·6, n)``, for
        ``forces`` ``F = [u(t) … u(t+hp−1)]`` ``(..., B, hp, 6)`` from the :meth:`context` ``ctx``."""
        if forces.ndim < 2 or forces.shape[-1] != self.n_f:
            raise ConfigError(f"forces must be (..., hp, {self.n_f}), got {forces.shape}")
        ph, fh = ctx
        hp, n_y, n_u, o = forces.shape[-2], self.n_y, self.n_u, self.n_out
        if seed is not None and seed.shape[0] != hp * self.n_f:
            raise ConfigError(f"seed must have hp·{self.n_f} = {hp * self.n_f} rows, got {seed.shape}")
        lead = np.broadcast_shapes(forces.shape[:-2], ph.shape[:-2], fh.shape[:-2])
        dtype = np.result_type(ph, fh, forces, self.bias)
        ys = np.empty((*lead, n_y + hp, o), dtype=dtype)  # y(t−n_y+1) … y(t), then ŷ(t+1) … ŷ(t+hp)
        ys[..., :n_y, :] = ph
        us = np.empty((*lead, n_u - 1 + hp, self.n_f), dtype=dtype)  # u(t−n_u+1) … u(t+hp−1)
        us[..., : n_u - 1, :] = fh
        us[..., n_u - 1 :, :] = forces
        L = np.broadcast_to(self.bias, (*lead, hp, self.R * o)).copy()  # every step's L_r, the forces' part first
        for j in range(n_u):
            L += us[..., j : j + hp, :] @ self.local_u[j]
        w = np.empty((*lead, hp, self.R), dtype=dtype)
        flat = ys.reshape(*lead, -1)
        for k in range(hp):
            L[..., k, :] += flat[..., o * k : o * (k + n_y)] @ self.local_y
            logits = (ys[..., n_y - 1 + k, :] - self.origin) @ self.gain + self.offset
            e = np.exp(logits - logits.max(-1, keepdims=True))
            wk = w[..., k, :]
            np.divide(e, e.sum(-1, keepdims=True), out=wk)
            ys[..., n_y + k, :] = (wk[..., None, :] @ L[..., k, :].reshape(*lead, self.R, o))[..., 0, :]
        Y = ys[..., n_y:, :].copy()
        if seed is None:
            return Y, None
        return Y, self._tangents(L.reshape(*lead, hp, self.R, o), w, seed)

    def _tangents(self, L: np.ndarray, w: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """``∂Ŷ/∂U (..., hp·6, n)`` from the rules' local predictions ``L`` (..., hp, R, 6) and memberships
        ``w`` (..., hp, R) of every step (class doc)."""
        lead, hp, o, n_y = w.shape[:-2], w.shape[-2], self.n_out, self.n_y
        n = seed.shape[-1]
        pose = (w @ self.blend_y).reshape(*lead, hp, o, n_y * o)  # Āᵀ of every step
        dw = w[..., None] * (self.g - (w @ self.g)[..., None, :])  # ∂w/∂y(t+k), (..., hp, R, 6)
        pose[..., (n_y - 1) * o :] += L.swapaxes(-1, -2) @ dw  # the memberships' term, on y(t+k)
        forces = (w @ self.blend_u).reshape(*lead, hp, o, -1)  # B̄ᵀ of every step
        dys = np.zeros((*lead, (n_y + hp) * o, n), dtype=np.result_type(w, seed))  # d[y(t−n_y+1) … ŷ(t+hp)]
        out = dys[..., n_y * o :, :].reshape(*lead, hp, o, n)
        np.matmul(forces, self._force_windows(seed), out=out)
        for k in range(1, hp):  # step 0 reads measured poses only
            out[..., k, :, :] += pose[..., k, :, :] @ dys[..., o * k : o * (k + n_y), :]
        return dys[..., n_y * o :, :]

    def _force_windows(self, seed: np.ndarray) -> np.ndarray:
        """``dφ_u`` of every step, ``(hp, n_u·6, n)``: the rows of ``seed`` for ``u(t+k−n_u+1) … u(t+k)`` (zero
        for the applied forces before ``t``); kept for the last seed."""
        if self._seed[0] is not seed:
            nf, hp = self.n_f, seed.shape[0] // self.n_f
            padded = np.concatenate([np.zeros(((self.n_u - 1) * nf, seed.shape[1]), dtype=seed.dtype), seed])
            self._seed = (seed, np.stack([padded[nf * k : nf * (k + self.n_u)] for k in range(hp)]))
        return self._seed[1]


def cached(owner: Any, key: tuple, build: Callable[[], Any], slot: str = "_fast_cache") -> Any:
    """``build()`` memoised on ``owner`` under ``key``: entries match when they are the same object, or equal
    :func:`versions`. The key's objects are held, so ids stay unique."""
    hit = getattr(owner, slot, None)
    if hit is not None and len(hit[0]) == len(key) and all(map(_same_entry, hit[0], key)):
        return hit[1]
    value = build()
    setattr(owner, slot, (key, value))
    return value


def _same_entry(a: Any, b: Any) -> bool:
    return a is b or (type(a) is Versions and type(b) is Versions and a == b)


class Versions(tuple):
    """Version counters of tensors (:func:`versions`), a :func:`cached` key entry compared by value."""


def versions(tensors: Any) -> Versions:
    """The in-place modification counters of ``tensors``."""
    return Versions(t._version for t in tensors)


def tensor_leaves(*trees: Any) -> list[Tensor]:
    """The tensors of ``trees`` (tensors and nested tuples of them)."""
    leaves, todo = [], list(trees)
    while todo:
        x = todo.pop()
        if isinstance(x, Tensor):
            leaves.append(x)
        else:
            todo.extend(x)
    return leaves


def context_key(*trees: Any) -> tuple:
    """The tensors of ``trees`` (:func:`tensor_leaves`) and their :func:`versions`: equal keys (:func:`cached`)
    mean the same, unmodified context."""
    leaves = tensor_leaves(*trees)
    return (*leaves, versions(leaves))
