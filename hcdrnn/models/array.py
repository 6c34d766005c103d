"""The hierarchical array of ``H_p × n_outputs`` predictors (Remark 3, Fig. 4, docs/paper.md §4).

Network ``(k, j)`` (step ``k = 1..H_p``, pose coordinate ``j``) predicts ``y_j(t+k)`` from

    X_k = [u(t+k-1) … u(t+k-n_u);  ỹ(t+k-1) … ỹ(t+k-n_y)],

where ``ỹ(τ)`` is the measurement for ``τ ≤ t`` and the array's own prediction (of network ``τ-t``)
otherwise, so the array is a causal cascade: ``∂ŷ(t+i)/∂u(t+j) = 0`` for ``j ≥ i`` (eq. 12). The force
part holds all ``n_forces`` forces, force-major as in eq. (23); the pose part is, per ``inputs``:

* ``"own"`` (paper literal): only coordinate ``j``'s own lags, ``m = n_forces·n_u + n_y`` (20);
* ``"all"``: the lags of all pose coordinates, ``m = n_forces·n_u + n_outputs·n_y`` (30), which lets
  the x network see pitch and the y network see roll (docs/prediction-study.md §3 measures the gain).

All ``H_p × n_outputs`` networks live in one member stack (any registry model of kind ``"network"``,
``G = H_p·n_outputs``, group ``g = (k-1)·n_outputs + j``). The cascade runs the ``H_p`` levels in
order, each level's ``n_outputs`` networks as one batched call; the dead-zone update of all ``G``
networks is a single kernel call (:func:`hcdrnn.optim.dead_zone_array_step`).

**Prediction target** (``target``, ``extrapolation``, ``skip``). The plant is force-driven, close to
a double integrator: at ``dt = 0.01`` s consecutive poses differ by little, so a network that outputs
the normalised pose itself through a tanh layer (``target="absolute"``, the paper literal) spends its
precision on reproducing ``y(t)``. The default, ``target="increment"`` with
``extrapolation="velocity"``, predicts the residual of constant-velocity extrapolation,

    ỹ(τ) = 2ỹ(τ-1) - ỹ(τ-2) + σ_r · (net(X) + w_skip · X + b_skip),

i.e. the second difference of the pose, which for a double integrator is a static function of the
current forces and pose (the leg-force → acceleration map), scaled by its own spread ``σ_r``
(``target_scale``, fitted from data) so that the network works on unit-size numbers. ``"hold"``
(persistence, first difference) and ``"acceleration"`` (constant-acceleration parabola through three
samples, third difference; needs ``n_y ≥ 3``) are the alternatives. ``skip`` adds an affine term
``w_skip · X + b_skip`` per network, fitted by ridge least squares (:meth:`PredictorArray.fit_skip`),
so the array is at least the ARX model on the same inputs and the network learns the nonlinear rest.

**Units.** The array maps physical pose and forces to physical predictions: ``fit_normalization``
stores the pose and force means and spreads and ``target_scale`` as buffers (identity until fitted).

**State.** The array state is a tuple of ``H_p`` member states, one per level; each holds, per
network, its recurrent state over *its own* past evaluations (for the DRNN family the context
``Γ_i`` of its own past hidden outputs and the logistic-map state ``Z``). One call to :meth:`step`
advances every network by one sample time; a controller that tries several plans ``U`` at time ``t``
evaluates them all from the same state and keeps the state returned for the plan it applies.
:meth:`initial_state` is the reset.

**Data convention.** A trajectory gives pose ``y (N, 6)`` and forces ``u (N, 6)`` at ``dt = 0.01`` s,
``u[t]`` held over ``[t, t+1)``, so ``y[t+1]`` depends on ``u[t], u[t-1], …``. :func:`make_windows`
cuts one trajectory into the (history, planned forces, target) windows, so no window and no recurrent
state crosses two trajectories.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, NamedTuple

import torch
from torch import Tensor, nn

from hcdrnn.errors import ConfigError
from hcdrnn.shapes import broadcast_shapes
from hcdrnn.models.registry import ModelConfig, build_model, list_models, register_model

__all__ = ["Cascade", "PredictorArray", "PredictorArrayConfig", "Windows", "make_windows"]

# Extrapolation of ỹ(τ) from its lags ỹ(τ-1), ỹ(τ-2), … (newest first): the polynomial through the
# last 1, 2 or 3 samples.
EXTRAPOLATION = {"hold": (1.0,), "velocity": (2.0, -1.0), "acceleration": (3.0, -3.0, 1.0)}


class Windows(NamedTuple):
    """Training or evaluation windows; leading axes ``(...)`` index windows (and batch)."""

    pose_hist: Tensor  # (..., n_y, n_out): y(t-n_y+1) … y(t), oldest first
    force_hist: Tensor  # (..., n_u-1, n_f): u(t-n_u+1) … u(t-1), oldest first
    forces: Tensor  # (..., H_p, n_f): u(t) … u(t+H_p-1), the (planned or recorded) forces
    target: Tensor  # (..., H_p, n_out): y(t+1) … y(t+H_p)


def make_windows(pose: Tensor, forces: Tensor, n_u: int, n_y: int, hp: int) -> Windows:
    """Cut one trajectory into consecutive windows, one per time ``t`` with a full history.

    Parameters
    ----------
    pose, forces
        ``(N, n_out)`` poses and ``(N, n_f)`` forces of one trajectory; ``forces[t]`` acts over
        ``[t, t+1)``.
    n_u, n_y, hp
        Force lags, pose lags and prediction horizon.

    Returns
    -------
    Windows with leading axis ``W = N - hp - max(n_u, n_y) + 1``, in time order (window ``i`` is
    ``t = max(n_u, n_y) - 1 + i``), so recurrent state can be carried from one window to the next.
    """
    pose, forces = torch.as_tensor(pose), torch.as_tensor(forces)
    if pose.ndim != 2 or forces.ndim != 2 or pose.shape[0] != forces.shape[0]:
        raise ConfigError(
            f"make_windows needs pose (N, n_out) and forces (N, n_f), got {tuple(pose.shape)}, {tuple(forces.shape)}"
        )
    if min(n_u, n_y, hp) < 1:
        raise ConfigError(f"make_windows needs n_u, n_y, hp >= 1, got {n_u}, {n_y}, {hp}")
    t0 = max(n_u, n_y) - 1
    n_windows = pose.shape[0] - hp - t0
    if n_windows < 1:
        raise ConfigError(f"a trajectory of {pose.shape[0]} samples is too short for n_u={n_u}, n_y={n_y}, hp={hp}")
    t = torch.arange(t0, t0 + n_windows).unsqueeze(-1)  # (W, 1)

    def take(x: Tensor, start: int, length: int) -> Tensor:
        return x[t + torch.arange(start, start + length)]  # (W, length, channels)

    return Windows(take(pose, 1 - n_y, n_y), take(forces, 1 - n_u, n_u - 1), take(forces, 0, hp), take(pose, 1, hp))


@dataclass(kw_only=True)
class PredictorArrayConfig(ModelConfig):
    """Config of a :class:`PredictorArray` (docs/paper.md §4)."""

    member: str = "hcdrnn"  # registry name (kind "network") of the member networks
    # member config overrides, e.g. {"hidden": 7, "context": 2}; the array sets groups and n_inputs
    member_options: dict[str, Any] = field(default_factory=dict)
    n_outputs: int = 6  # pose coordinates x, y, z, roll, pitch, yaw; one MISO network each per step
    n_forces: int = 6  # leg forces
    n_u: int = 3  # force lags (eq. 12), paper value
    n_y: int = 2  # pose lags (eq. 12), paper value
    hp: int = 3  # prediction horizon H_p, paper value
    # pose lags each network sees: its own (paper) or those of all outputs (docs/paper.md §4)
    inputs: Literal["own", "all"] = "own"
    # predict the pose (paper) or the residual of an extrapolation [J]
    target: Literal["absolute", "increment"] = "increment"
    # the extrapolation an increment is relative to: persistence, constant velocity, constant acceleration
    extrapolation: Literal["hold", "velocity", "acceleration"] = "velocity"
    skip: bool = True  # add an affine (ARX) term w_skip · X + b_skip per network [J]
    # how poses and forces are scaled before the networks see them: per-column mean and standard
    # deviation ("zscore"), or min-max onto [-1, 1] over the training data ("minmax") [J]
    normalisation: Literal["zscore", "minmax"] = "zscore"
    # the member networks' output weights (and output bias) at construction: "zero" starts the array
    # exactly at its skip term (the ARX; without skip, at the extrapolation), so the networks only add
    # what they learn (docs/prediction-study.md); "random" (the paper's init) adds the untrained
    # networks' output on top [J]
    output_init: Literal["random", "zero"] = "random"

    def validate(self) -> None:
        for name in ("n_outputs", "n_forces", "n_u", "n_y", "hp"):
            if getattr(self, name) < 1:
                raise ConfigError(f"PredictorArrayConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.member not in list_models(kind="network"):
            valid = list_models(kind="network")
            raise ConfigError(f"PredictorArrayConfig.member must be one of {valid}, got {self.member!r}")
        reserved = sorted({"groups", "n_inputs"} & set(self.member_options))
        if reserved:
            raise ConfigError(f"PredictorArrayConfig.member_options may not set {reserved}: the array sets them")
        lags = len(EXTRAPOLATION[self.extrapolation])
        if self.target == "increment" and lags > self.n_y:
            raise ConfigError(f"extrapolation={self.extrapolation!r} needs n_y >= {lags}, got n_y={self.n_y}")

    @property
    def n_inputs(self) -> int:
        """m, the input size of each member network."""
        pose_lags = self.n_y if self.inputs == "own" else self.n_outputs * self.n_y
        return self.n_forces * self.n_u + pose_lags


class Cascade(NamedTuple):
    """Everything one cascade evaluation produced (for training rules that need more than ŷ)."""

    pose: Tensor  # (..., H_p, n_out) predictions ŷ(t+1) … ŷ(t+H_p), physical units
    pose_norm: Tensor  # (..., H_p, n_out) the same, normalised
    inputs: Tensor  # (..., G, m) member inputs X, group g = (k-1)·n_out + j
    states_before: tuple[Any, ...]  # H_p member states the levels started from
    states_after: tuple[Any, ...]  # H_p member states after the step


@register_model("predictor_array")
@register_model(
    "predictor_array_paper", member="hcdrnn_paper", inputs="own", target="absolute", skip=False, n_u=3, n_y=2, hp=3
)
class PredictorArray(nn.Module):
    """``H_p`` levels of ``n_outputs`` single-output networks predicting ``y(t+1) … y(t+H_p)``.

    Parameters
    ----------
    config
        A :class:`PredictorArrayConfig`.

    Attributes
    ----------
    member : the stack of ``G = H_p·n_outputs`` networks
    skip_weight, skip_bias : (G, m), (G,) affine skip term, only with ``config.skip``
    pose_mean, pose_scale, force_mean, force_scale, target_scale : normalisation buffers
    """

    config_class: ClassVar[type[ModelConfig]] = PredictorArrayConfig
    kind: ClassVar[str] = "array"

    def __init__(self, config: PredictorArrayConfig) -> None:
        super().__init__()
        self.config = config
        n_out, groups, m = config.n_outputs, config.hp * config.n_outputs, config.n_inputs
        self.member = build_model(config.member, **config.member_options, groups=groups, n_inputs=m)
        if config.output_init == "zero":
            with torch.no_grad():
                for name in ("w_out", "b_out"):
                    if getattr(self.member, name, None) is not None:
                        getattr(self.member, name).zero_()
        self.skip_weight = nn.Parameter(torch.zeros(groups, m)) if config.skip else None
        self.skip_bias = nn.Parameter(torch.zeros(groups)) if config.skip else None
        self.register_buffer("pose_mean", torch.zeros(n_out))
        self.register_buffer("pose_scale", torch.ones(n_out))
        self.register_buffer("force_mean", torch.zeros(config.n_forces))
        self.register_buffer("force_scale", torch.ones(config.n_forces))
        self.register_buffer("target_scale", torch.ones(n_out))
        coeffs = EXTRAPOLATION[config.extrapolation] if config.target == "increment" else ()
        self.register_buffer("extrapolation", torch.tensor(coeffs), persistent=False)

    # ----------------------------------------------------------------------------------- state
    def level(self, k: int) -> slice:
        """The member groups of level ``k`` (0-based: level ``k`` predicts ``y(t+k+1)``)."""
        n = self.config.n_outputs
        return slice(k * n, (k + 1) * n)

    def initial_state(self, batch_shape: tuple[int, ...] = ()) -> tuple[Any, ...]:
        """Fresh state (the reset) for ``batch_shape`` independent streams: one member state per level."""
        return tuple(self.member.initial_state(batch_shape, self.level(k)) for k in range(self.config.hp))

    # ------------------------------------------------------------------------------ prediction
    def step(
        self, pose_hist: Tensor, force_hist: Tensor, forces: Tensor, state: tuple[Any, ...] | None = None,
        *, teacher: Tensor | None = None,
    ) -> tuple[Tensor, tuple[Any, ...]]:
        """Predict ``Ŷ = [ŷ(t+1) … ŷ(t+H_p)]`` at one sample time ``t``.

        Parameters
        ----------
        pose_hist
            ``(..., L_y, n_out)`` measured poses up to ``y(t)`` (last row), ``L_y ≥ n_y``.
        force_hist
            ``(..., L_u, n_f)`` applied forces up to ``u(t-1)`` (last row), ``L_u ≥ n_u - 1``.
        forces
            ``(..., H_p, n_f)`` planned forces ``U = [u(t) … u(t+H_p-1)]`` (the caller holds the last
            planned force beyond ``H_u``). Differentiable.
        state
            Array state at time ``t`` (default: :meth:`initial_state`).
        teacher
            ``(..., H_p, n_out)`` true future poses; when given, level ``k`` is fed the true
            ``y(t+1) … y(t+k-1)`` instead of the predictions (teacher forcing, for training).

        Returns
        -------
        pose : (..., H_p, n_out) predictions, physical units
        state : the array state at time ``t+1``
        """
        c = self.cascade(pose_hist, force_hist, forces, state, teacher=teacher)
        return c.pose, c.states_after

    def forward(
        self, pose_hist: Tensor, force_hist: Tensor, forces: Tensor, state: tuple[Any, ...] | None = None,
        *, teacher: Tensor | None = None,
    ) -> tuple[Tensor, tuple[Any, ...]]:
        """:meth:`step` over consecutive times: inputs with a time axis ``(..., T, …)`` as from
        :func:`make_windows`; returns predictions ``(..., T, H_p, n_out)`` and the final state."""
        preds = []
        for t in range(forces.shape[-3]):
            tf = None if teacher is None else teacher[..., t, :, :]
            at_t = (pose_hist[..., t, :, :], force_hist[..., t, :, :], forces[..., t, :, :])
            pred, state = self.step(*at_t, state, teacher=tf)
            preds.append(pred)
        return torch.stack(preds, dim=-3), state

    def cascade(
        self, pose_hist: Tensor, force_hist: Tensor, forces: Tensor, state: tuple[Any, ...] | None = None,
        *, teacher: Tensor | None = None,
    ) -> Cascade:
        """:meth:`step` with everything the dead-zone rules need (member inputs and states)."""
        cfg = self.config
        # (..., n_y, n_out) poses up to t and (..., n_u-1+H_p, n_f) forces u(t-n_u+1) … u(t+H_p-1), normalised
        ypast, useq = self._normalised_history(pose_hist, force_hist, forces)
        if state is None:
            state = self.initial_state(useq.shape[:-2])
        teach = None if teacher is None else (teacher - self.pose_mean) / self.pose_scale
        preds, inputs, after = [], [], []
        for k in range(cfg.hp):
            x = self._level_inputs(ypast, useq, k)  # (..., n_out, m)
            out, new = self.member.step(x, state[k], self.level(k))  # (..., n_out)
            if self.skip_weight is not None:
                out = out + (self.skip_weight[self.level(k)] * x).sum(-1) + self.skip_bias[self.level(k)]
            pred = self._extrapolate(ypast) + self.target_scale * out  # ỹ(t+k+1), (..., n_out)
            fed = pred if teach is None else teach[..., k, :]
            ypast = torch.cat([ypast, fed.unsqueeze(-2)], dim=-2)
            preds.append(pred)
            inputs.append(x)
            after.append(new)
        pose_norm = torch.stack(preds, dim=-2)  # (..., H_p, n_out)
        pose = self.pose_mean + self.pose_scale * pose_norm
        return Cascade(pose, pose_norm, torch.cat(inputs, -2), tuple(state), tuple(after))

    def network_error(self, cascade: Cascade, target: Tensor) -> Tensor:
        """e_p of every member network in its own output units: ``(ỹ(t+k) − ŷ(t+k)) / σ_r``, ``(..., G)``."""
        target_norm = (target - self.pose_mean) / self.pose_scale  # (..., H_p, n_out)
        return ((target_norm - cascade.pose_norm) / self.target_scale).flatten(-2)

    # ------------------------------------------------------------------------------ internals
    def _normalised_history(self, pose_hist: Tensor, force_hist: Tensor, forces: Tensor) -> tuple[Tensor, Tensor]:
        cfg = self.config
        if pose_hist.shape[-2] < cfg.n_y or pose_hist.shape[-1] != cfg.n_outputs:
            raise ConfigError(f"pose_hist must be (..., >= {cfg.n_y}, {cfg.n_outputs}), got {tuple(pose_hist.shape)}")
        if force_hist.shape[-2] < cfg.n_u - 1 or force_hist.shape[-1] != cfg.n_forces:
            want = f"(..., >= {cfg.n_u - 1}, {cfg.n_forces})"
            raise ConfigError(f"force_hist must be {want}, got {tuple(force_hist.shape)}")
        if forces.shape[-2:] != (cfg.hp, cfg.n_forces):
            raise ConfigError(f"forces must be (..., {cfg.hp}, {cfg.n_forces}), got {tuple(forces.shape)}")
        ypast = (pose_hist[..., pose_hist.shape[-2] - cfg.n_y :, :] - self.pose_mean) / self.pose_scale
        upast = force_hist[..., force_hist.shape[-2] - (cfg.n_u - 1) :, :]
        # torch's own broadcast under torch.compile (the pure-Python one's generator does not trace)
        shapes = torch.broadcast_shapes if torch.compiler.is_compiling() else broadcast_shapes
        batch = shapes(ypast.shape[:-2], upast.shape[:-2], forces.shape[:-2])
        useq = torch.cat([upast.expand(*batch, *upast.shape[-2:]), forces.expand(*batch, *forces.shape[-2:])], dim=-2)
        return ypast.expand(*batch, *ypast.shape[-2:]), (useq - self.force_mean) / self.force_scale

    def _level_inputs(self, ypast: Tensor, useq: Tensor, k: int) -> Tensor:
        """X of level ``k`` from normalised poses ``ypast`` (newest last, ending at t+k) and forces
        ``useq`` (``u(t-n_u+1) … u(t+H_p-1)``); returns ``(..., n_out, m)``."""
        cfg = self.config
        u = useq[..., k : k + cfg.n_u, :].flip(-2)  # (..., n_u, n_f): u(t+k) … u(t+k-n_u+1)
        u = u.transpose(-1, -2).flatten(-2)  # (..., n_f·n_u), force-major as eq. (23)
        lags = ypast[..., ypast.shape[-2] - cfg.n_y :, :].flip(-2).transpose(-1, -2)  # (..., n_out, n_y), newest first
        if cfg.inputs == "all":
            lags = lags.flatten(-2).unsqueeze(-2).expand(*lags.shape[:-2], cfg.n_outputs, cfg.n_outputs * cfg.n_y)
        u = u.unsqueeze(-2).expand(*lags.shape[:-1], u.shape[-1])  # (..., n_out, n_f·n_u)
        return torch.cat([u, lags], dim=-1)

    def _extrapolate(self, ypast: Tensor) -> Tensor:
        """Extrapolated ỹ(τ) from the newest lags of ``ypast``; zero for ``target="absolute"``."""
        c = self.extrapolation  # (d,)
        if c.numel() == 0:
            return torch.zeros_like(ypast[..., -1, :])
        newest = ypast[..., ypast.shape[-2] - c.numel() :, :].flip(-2)  # (..., d, n_out)
        return torch.einsum("d,...dj->...j", c, newest)

    # ------------------------------------------------------------------------------- fitting
    @torch.no_grad()
    def fit_normalization(self, trajectories: Sequence[tuple[Tensor, Tensor]]) -> None:
        """Set the normalisation buffers from training trajectories ``[(pose (N, n_out), forces (N, n_f)), …]``.

        Centres and scales (``config.normalisation``) pool all samples; ``target_scale`` is the standard deviation of
        the network target (the extrapolation residual of the normalised pose, or the normalised pose
        for ``target="absolute"``), computed within each trajectory.
        """
        poses = [torch.as_tensor(p, dtype=self.pose_mean.dtype) for p, _ in trajectories]
        forces = torch.cat([torch.as_tensor(f, dtype=self.force_mean.dtype) for _, f in trajectories])
        centre_scale = _min_max if self.config.normalisation == "minmax" else _mean_spread
        for (mean, scale), data in (((self.pose_mean, self.pose_scale), torch.cat(poses)),
                                    ((self.force_mean, self.force_scale), forces)):
            c, k = centre_scale(data)
            mean.copy_(c)
            scale.copy_(k)
        width = max(self.extrapolation.numel(), 1)
        residuals = []
        for p in poses:
            y = (p - self.pose_mean) / self.pose_scale  # (N, n_out)
            past = y.unfold(0, width, 1).transpose(-1, -2)[:-1]  # (N-width, width, n_out), window i ends at i+width-1
            residuals.append(y[width:] - self._extrapolate(past))
        self.target_scale.copy_(_spread(torch.cat(residuals)))

    @torch.no_grad()
    def fit_skip(self, windows: Windows, ridge: float = 1e-13) -> None:
        """Fit the skip term by ridge least squares to the network targets, with teacher-forced inputs.

        The member networks are left out of the fit (they learn the remainder afterwards). The fit runs
        in float64 whatever the array's dtype: consecutive pose lags are nearly collinear, and the
        directions that carry the acceleration (their differences) have normalised Gram eigenvalues
        down to ~1e-9 (three pose lags) and ~2e-11 (four), which float32 or a larger ridge wipes out.

        Parameters
        ----------
        windows
            Training windows, any leading axes (e.g. ``(B, T, …)`` or trajectories' windows concatenated).
        ridge
            Tikhonov term added to the diagonal of the normalised Gram matrix ``[X 1]ᵀ[X 1]/N``.
        """
        if self.skip_weight is None:
            raise ConfigError("fit_skip needs a PredictorArray built with skip=True")
        wide = copy.deepcopy(self).to(torch.float64)  # the normalisation buffers in float64
        n = windows.forces.shape[:-2].numel()  # (not -1: force_hist is empty for n_u = 1)
        windows = Windows(*(w.reshape(n, *w.shape[-2:]).to(torch.float64) for w in windows))  # one leading axis
        ypast, useq = wide._normalised_history(windows.pose_hist, windows.force_hist, windows.forces)
        target = (windows.target - wide.pose_mean) / wide.pose_scale  # (W, H_p, n_out)
        xs, rs = [], []
        for k in range(self.config.hp):
            xs.append(wide._level_inputs(ypast, useq, k))  # (W, n_out, m)
            rs.append((target[:, k] - wide._extrapolate(ypast)) / wide.target_scale)  # (W, n_out)
            ypast = torch.cat([ypast, target[:, k : k + 1]], dim=-2)
        x, r = torch.cat(xs, -2).transpose(0, 1), torch.cat(rs, -1).T  # (G, W, m), (G, W)
        x = torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)  # (G, W, m+1), intercept column
        gram = x.transpose(-1, -2) @ x / x.shape[1] + ridge * torch.eye(x.shape[-1], dtype=x.dtype)  # (G, m+1, m+1)
        rhs = (x.transpose(-1, -2) @ r.unsqueeze(-1)) / x.shape[1]  # (G, m+1, 1)
        coef = torch.linalg.solve(gram, rhs).squeeze(-1)  # (G, m+1)
        self.skip_weight.copy_(coef[:, :-1].to(self.skip_weight.dtype))
        self.skip_bias.copy_(coef[:, -1].to(self.skip_bias.dtype))


def _mean_spread(x: Tensor) -> tuple[Tensor, Tensor]:
    """Per-column mean and standard deviation of ``x (N, c)``."""
    return x.mean(0), _spread(x)


def _min_max(x: Tensor) -> tuple[Tensor, Tensor]:
    """Per-column centre and half-range of ``x (N, c)``, so the data map onto [-1, 1] (1 for constant columns)."""
    lo, hi = x.min(0).values, x.max(0).values
    half = (hi - lo) / 2
    return (hi + lo) / 2, torch.where(half > 1e-12, half, torch.ones_like(half))


def _spread(x: Tensor) -> Tensor:
    """Per-column standard deviation of ``x (N, c)``, with 1 for constant columns."""
    std = x.std(0) if x.shape[0] > 1 else torch.zeros_like(x[0])
    return torch.where(std > 1e-12, std, torch.ones_like(std))
