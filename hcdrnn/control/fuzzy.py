"""A Takagi–Sugeno fuzzy ARX model of the platform, the predictor of the "fuzzy NMPC" baseline (ref. [19]).

Rules ``r = 1 … R`` sit on a grid of Gaussian membership functions over a few *scheduling* axes of
the current pose (default x and z). Each rule holds a local affine ARX model; the prediction is
their membership-weighted blend:

    ŷ(t+1) = Σ_r w_r(y(t)) · (A_r [y(t) … y(t−n_y+1)] + B_r [u(t) … u(t−n_u+1)] + c_r),

    w_r(x) = exp(−½ Σ_d ((x_d − c_rd)/σ_d)²) / Σ_r' (same),   x = scheduling axes of y(t).

Forces ``u(t)`` act over ``[t, t+1)``, so ``y(t+1)`` depends on ``u(t), u(t−1), …``. Each rule's
``[A_r B_r c_r]`` is fitted by *local* weighted least squares (Babuška's local-learning scheme: one
least-squares problem per rule, rows weighted by ``w_r``), which keeps every rule a valid local
model; on data from a linear system every rule then recovers that system and the blend is exact.

:meth:`TSFuzzyModel.predict` runs the model recursively over a horizon on planned forces, in pure
torch, so an NMPC can differentiate the predictions with respect to the plan. Its call follows the
predictor convention of :class:`~hcdrnn.models.array.PredictorArray` (``pose_hist`` ends at ``y(t)``,
``force_hist`` at ``u(t−1)``, ``U = [u(t) … u(t+H_p−1)]``). :meth:`TSFuzzyModel.linearisation` gives
the same predictions and their Jacobian in NumPy by forward sensitivities
(:class:`~hcdrnn.control.sensitivity.FuzzyLinearisation`), the fuzzy NMPC's fast path.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from hcdrnn.control.sensitivity import FuzzyLinearisation, cached, context_key
from hcdrnn.errors import ConfigError
from hcdrnn.shapes import broadcast_shapes

__all__ = ["TSFuzzyConfig", "TSFuzzyModel", "fit_ts_fuzzy", "regressors"]


@dataclass(frozen=True)
class TSFuzzyConfig:
    """Structure of a TS fuzzy ARX model."""

    n_y: int = 2  # pose lags y(t) … y(t−n_y+1)
    n_u: int = 3  # force lags u(t) … u(t−n_u+1)
    scheduling: tuple[int, ...] = (0, 2)  # pose axes of y(t) the rules are scheduled on (x, z: the paths' big motions)
    rules: tuple[int, ...] = (3, 3)  # membership functions per scheduling axis; R = their product
    width: float = 1.0  # σ of each Gaussian as a multiple of the spacing of its centres
    n_out: int = 6
    n_f: int = 6

    def __post_init__(self) -> None:
        if self.n_y < 1 or self.n_u < 1:
            raise ConfigError(f"n_y and n_u must be >= 1, got n_y={self.n_y}, n_u={self.n_u}")
        if len(self.scheduling) != len(self.rules) or not self.rules or min(self.rules) < 1:
            raise ConfigError(f"need one rule count >= 1 per scheduling axis, got {self.scheduling}, {self.rules}")
        if not all(0 <= a < self.n_out for a in self.scheduling):
            raise ConfigError(f"scheduling axes must be in 0..{self.n_out - 1}, got {self.scheduling}")
        if not self.width > 0:
            raise ConfigError(f"width must be positive, got {self.width}")

    @property
    def n_rules(self) -> int:
        return int(np.prod(self.rules))

    @property
    def n_regressors(self) -> int:
        """Length of ``[y lags, u lags]`` (without the constant)."""
        return self.n_y * self.n_out + self.n_u * self.n_f


class TSFuzzyModel(nn.Module):
    """A fitted TS fuzzy ARX model; buffers only (no trainable parameters), float64.

    Buffers: ``centres`` (R, S) and ``sigma`` (S,) of the memberships on the ``S`` scheduling axes,
    ``theta`` (R, P, n_out) with ``P = n_y·n_out + n_u·n_f`` regressor weights (``[A_r B_r]ᵀ``,
    regressors ordered newest lag first), and ``bias`` (R, n_out) (``c_r``).
    """

    def __init__(self, config: TSFuzzyConfig, centres: Tensor, sigma: Tensor, theta: Tensor, bias: Tensor) -> None:
        super().__init__()
        self.config = config
        r, p = config.n_rules, config.n_regressors
        s = len(config.scheduling)
        if centres.shape != (r, s) or sigma.shape != (s,) or theta.shape != (r, p, config.n_out) or bias.shape != (
            r,
            config.n_out,
        ):
            raise ConfigError("TS fuzzy buffers do not match the config")
        self.register_buffer("centres", centres.to(torch.float64))
        self.register_buffer("sigma", sigma.to(torch.float64))
        self.register_buffer("theta", theta.to(torch.float64))
        self.register_buffer("bias", bias.to(torch.float64))
        self.register_buffer("axes", torch.tensor(config.scheduling, dtype=torch.long))

    # ------------------------------------------------------------------------------ pieces
    def memberships(self, pose: Tensor) -> Tensor:
        """Normalised rule weights (..., R) at poses (..., n_out); a softmax, so never 0/0."""
        x = pose.index_select(-1, self.axes)  # (..., S)
        z = (x.unsqueeze(-2) - self.centres) / self.sigma  # (..., R, S)
        return torch.softmax(-0.5 * z.square().sum(-1), dim=-1)

    def local(self, phi: Tensor) -> Tensor:
        """Every rule's affine prediction (..., R, n_out) from regressors ``phi`` (..., P)."""
        return torch.einsum("...p,rpo->...ro", phi, self.theta) + self.bias

    def one_step(self, phi: Tensor, pose: Tensor) -> Tensor:
        """``ŷ(t+1)`` (..., n_out) from regressors (..., P) and the scheduling pose ``y(t)`` (..., n_out)."""
        return (self.memberships(pose).unsqueeze(-1) * self.local(phi)).sum(-2)

    # ------------------------------------------------------------------------------ prediction
    def predict(self, pose_hist: Tensor, force_hist: Tensor, U: Tensor) -> Tensor:
        """Recursive multi-step prediction ``Ŷ = [ŷ(t+1) … ŷ(t+H_p)]`` (..., H_p, n_out).

        Parameters
        ----------
        pose_hist : (..., L_y, n_out) measured poses ending at ``y(t)`` (last row), ``L_y ≥ n_y``.
        force_hist : (..., L_u, n_f) applied forces ending at ``u(t−1)``, ``L_u ≥ n_u − 1``.
        U : (..., H_p, n_f) planned forces ``u(t) … u(t+H_p−1)``; the result is differentiable in U.
        """
        cfg = self.config
        self._check_histories(pose_hist, force_hist)
        if U.ndim < 2 or U.shape[-1] != cfg.n_f:
            raise ConfigError(f"U must be (..., H_p, {cfg.n_f}), got {tuple(U.shape)}")
        dtype = self.theta.dtype
        ys = pose_hist[..., pose_hist.shape[-2] - cfg.n_y :, :].to(dtype)  # (..., n_y, n_out) oldest first
        up = force_hist[..., force_hist.shape[-2] - (cfg.n_u - 1) :, :].to(dtype)  # (..., n_u−1, n_f)
        U = U.to(dtype)
        batch = broadcast_shapes(ys.shape[:-2], up.shape[:-2], U.shape[:-2])
        ys = ys.expand(*batch, *ys.shape[-2:])
        useq = torch.cat([up.expand(*batch, *up.shape[-2:]), U.expand(*batch, *U.shape[-2:])], dim=-2)
        ylist = list(ys.unbind(-2))  # newest last
        out = []
        for k in range(U.shape[-2]):
            ulags = useq[..., k : k + cfg.n_u, :].flip(-2)  # (..., n_u, n_f): u(t+k) … u(t+k−n_u+1)
            ylags = torch.stack(ylist[-cfg.n_y :][::-1], dim=-2)  # (..., n_y, n_out): y(t+k) … newest first
            phi = torch.cat([ylags.flatten(-2), ulags.flatten(-2)], dim=-1)  # (..., P)
            y_next = self.one_step(phi, ylist[-1])  # (..., n_out)
            ylist.append(y_next)
            out.append(y_next)
        return torch.stack(out, dim=-2)

    forward = predict

    def linearisation(self, pose_hist: Tensor, force_hist: Tensor) -> Callable[..., tuple[np.ndarray, Any]]:
        """:meth:`predict` and its Jacobian in NumPy, bound to the histories (as for :meth:`predict`):
        ``evaluate(U, seed=None)`` with NumPy ``U (..., H_p, n_f)`` gives ``Ŷ (..., H_p, n_out)`` and, given
        ``seed`` (H_p·n_f, n), ``n`` directions of ``U`` (the NMPC's ``∂U/∂`` decision variables),
        ``∂Ŷ/∂U · seed (..., H_p·n_out, n)`` (else None), by forward sensitivities
        (:class:`~hcdrnn.control.sensitivity.FuzzyLinearisation`; the NMPC's fast path). The NumPy copies
        of the buffers are rebuilt when a buffer is modified in place."""
        self._check_histories(pose_hist, force_hist)
        lin = cached(self, context_key(list(self.buffers())), lambda: FuzzyLinearisation(self), slot="_linearisation")
        return functools.partial(lin, lin.context(pose_hist, force_hist))

    def linearise(self, pose_hist: Tensor, force_hist: Tensor, U: np.ndarray,
                  seed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """``(Ŷ, ∂Ŷ/∂U · seed)`` of :meth:`linearisation` at one plan ``U``."""
        return self.linearisation(pose_hist, force_hist)(U, seed)

    def _check_histories(self, pose_hist: Tensor, force_hist: Tensor) -> None:
        cfg = self.config
        if pose_hist.shape[-2] < cfg.n_y or pose_hist.shape[-1] != cfg.n_out:
            raise ConfigError(f"pose_hist must be (..., >= {cfg.n_y}, {cfg.n_out}), got {tuple(pose_hist.shape)}")
        if force_hist.shape[-2] < cfg.n_u - 1 or force_hist.shape[-1] != cfg.n_f:
            raise ConfigError(f"force_hist must be (..., >= {cfg.n_u - 1}, {cfg.n_f}), got {tuple(force_hist.shape)}")

    def one_step_trajectory(self, pose: Tensor, forces: Tensor) -> tuple[Tensor, Tensor]:
        """One-step predictions along a recorded trajectory: ``(ŷ(t+1), y(t+1))``, each (W, n_out)."""
        phi, sched, target = regressors(pose, forces, self.config.n_y, self.config.n_u)
        return self.one_step(phi.to(self.theta.dtype), sched.to(self.theta.dtype)), target


def regressors(pose: Tensor, forces: Tensor, n_y: int, n_u: int) -> tuple[Tensor, Tensor, Tensor]:
    """ARX regressors of one trajectory (N samples): ``φ(t)`` (W, P), ``y(t)`` (W, 6), ``y(t+1)`` (W, 6).

    ``φ(t) = [y(t), …, y(t−n_y+1), u(t), …, u(t−n_u+1)]`` (newest first) for every ``t`` with a
    full history and a successor, ``t = max(n_y, n_u) − 1 … N − 2``.
    """
    pose, forces = torch.as_tensor(pose, dtype=torch.float64), torch.as_tensor(forces, dtype=torch.float64)
    n = pose.shape[0]
    t0 = max(n_y, n_u) - 1
    if forces.shape[0] != n or n - 1 - t0 < 1:
        raise ConfigError(f"trajectory too short for n_y={n_y}, n_u={n_u} (N={n}) or pose/forces lengths differ")
    ts = torch.arange(t0, n - 1)
    cols = [pose[ts - i] for i in range(n_y)] + [forces[ts - i] for i in range(n_u)]
    return torch.cat(cols, dim=-1), pose[ts], pose[ts + 1]


def _centres(values: Tensor, count: int, width: float) -> tuple[Tensor, float]:
    """``count`` equally spaced centres over the 5–95% quantiles of ``values`` and the Gaussian σ."""
    lo, hi = torch.quantile(values, 0.05).item(), torch.quantile(values, 0.95).item()
    if count == 1 or hi - lo < 1e-12:
        return torch.full((count,), (lo + hi) / 2, dtype=torch.float64), max(hi - lo, 1.0)
    return torch.linspace(lo, hi, count, dtype=torch.float64), width * (hi - lo) / (count - 1)


def fit_ts_fuzzy(
    trajectories: Sequence[tuple[Tensor | np.ndarray, Tensor | np.ndarray]],
    n_y: int = 2,
    n_u: int = 3,
    rules: Sequence[int] = (3, 3),
    *,
    scheduling: Sequence[int] = (0, 2),
    width: float = 1.0,
    ridge: float = 0.0,
) -> TSFuzzyModel:
    """Identify a TS fuzzy ARX model from ``[(pose (N, 6), forces (N, 6)), …]`` (``forces[k]`` over [t_k, t_k+1)).

    Memberships: per scheduling axis, ``rules[d]`` Gaussian centres equally spaced over the data's
    5–95% quantiles, σ = ``width`` × spacing, on a product grid. Consequents: per rule, weighted
    least squares on standardised regressors (for conditioning; mapped back exactly), solved by a
    rank-revealing ``lstsq``. ``ridge`` (default 0) adds ``ridge · I`` on the standardised scale.
    """
    cfg = TSFuzzyConfig(n_y=n_y, n_u=n_u, scheduling=tuple(scheduling), rules=tuple(rules), width=width)
    if not trajectories:
        raise ConfigError("fit_ts_fuzzy needs at least one trajectory")
    if ridge < 0:
        raise ConfigError(f"ridge must be >= 0, got {ridge}")
    parts = [regressors(pose, forces, n_y, n_u) for pose, forces in trajectories]
    phi, sched, target = (torch.cat(x) for x in zip(*parts))  # (W, P), (W, 6), (W, 6)
    axes = list(cfg.scheduling)
    grids, sigmas = zip(*(_centres(sched[:, a], c, width) for a, c in zip(axes, cfg.rules)))
    centres = torch.tensor(list(itertools.product(*(g.tolist() for g in grids))), dtype=torch.float64)  # (R, S)
    sigma = torch.tensor(sigmas, dtype=torch.float64)
    model = TSFuzzyModel(cfg, centres, sigma, torch.zeros(cfg.n_rules, cfg.n_regressors, cfg.n_out),
                         torch.zeros(cfg.n_rules, cfg.n_out))
    weights = model.memberships(sched)  # (W, R)
    mean, scale = phi.mean(0), phi.std(0)
    scale = torch.where(scale > 1e-12, scale, torch.ones_like(scale))
    x = torch.cat([(phi - mean) / scale, torch.ones_like(phi[:, :1])], dim=-1)  # (W, P+1)
    theta, bias = [], []
    for r in range(cfg.n_rules):
        sw = weights[:, r].sqrt().unsqueeze(-1)  # (W, 1)
        a, b = sw * x, sw * target
        if ridge > 0:
            a = torch.cat([a, ridge**0.5 * torch.eye(x.shape[1], dtype=x.dtype)[:-1]])
            b = torch.cat([b, torch.zeros(x.shape[1] - 1, b.shape[1], dtype=b.dtype)])
        sol = torch.linalg.lstsq(a, b, driver="gelsd").solution  # (P+1, n_out) on the standardised scale
        w_raw = sol[:-1] / scale.unsqueeze(-1)  # back to raw regressors
        theta.append(w_raw)
        bias.append(sol[-1] - mean @ w_raw)
    with torch.no_grad():
        model.theta.copy_(torch.stack(theta))
        model.bias.copy_(torch.stack(bias))
    return model
