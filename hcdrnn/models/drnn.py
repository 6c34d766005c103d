"""Diagonal recurrent networks: the DRNN and the hyper-chaotic HCDRNN of the paper (eq. 2, docs/paper.md §1).

Each module holds a *stack* of ``G`` independent single-output networks (weights with a leading group
axis), so the ``H_p × 6`` networks of a :class:`~hcdrnn.models.array.PredictorArray` run as one
batched einsum. Network ``g`` with input ``X ∈ R^m``, ``n`` hidden neurons and context depth ``v``:

.. math::

    S_i(t) = \\sum_j W^I_{ij} X_j(t) + \\sum_{k=1}^{v} (W^D_{ik} - a Z_i(t))\\, γ_i(t-k) [+ b_i],
    \\quad γ(t) = \\tanh S(t), \\quad ŷ(t) = W^o γ(t) [+ b^o],
    \\quad Z(t+1) = ζ Z(t) (1 - Z(t)).

The context of neuron ``i`` is only its own past outputs (diagonal recurrence). ``a`` is the buffer
``chaos`` of shape ``(G,)`` (one value per network, written by
:class:`~hcdrnn.optim.ChaosAnnealer`); ``a = 0`` gives the DRNN, which has no chaos buffer and no
logistic map. ``Z(0) ~ U(z_low, z_high)`` is drawn once at construction as the buffer ``z0``, so a
model and its ``state_dict`` reproduce the same outputs; Z is clamped to ``[1e-6, 1 - 1e-6]`` so that
rounding cannot trap it in the fixed point 0.

Shapes: inputs ``x`` are ``(..., G, m)`` for one time step and ``(..., T, G, m)`` for a sequence;
outputs ``(..., G)`` and ``(..., T, G)``. Every method takes ``groups``, a slice of the stack (default
all), so a caller can run a contiguous subset of the networks with their own state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch
from torch import Tensor, nn

from hcdrnn.errors import ConfigError
from hcdrnn.models.registry import ModelConfig, register_model

__all__ = ["DRNN", "DRNNConfig", "DRNNState", "HCDRNN", "HCDRNNConfig", "HCDRNNState"]

ALL = slice(None)
# Z is kept in [Z_FLOOR, 1 - Z_FLOOR]: at ζ = 4, float32 rounds ζ·Z(1-Z) for Z ≈ 0.5 to exactly 1,
# whose image 0 is a fixed point that would switch the chaos of that neuron off for good.
Z_FLOOR = 1e-6


def run_window(net: nn.Module, x: Tensor, state, groups: slice):
    """The sequence API of a stack with ``_drive`` (input part, all steps at once) and ``_advance``
    (one recurrent step): ``x (..., T, G, m) -> (y (..., T, G), final state)``; the loop is over T only."""
    if state is None:
        state = net.initial_state(x.shape[:-3], groups)
    drive = net._drive(x, groups)  # (..., T, G, k)
    ys = []
    for t in range(x.shape[-3]):
        y, state = net._advance(drive[..., t, :, :], state, groups)
        ys.append(y)
    return torch.stack(ys, dim=-2), state


class DRNNState(NamedTuple):
    """Recurrent state of a DRNN stack."""

    context: Tensor  # (..., G, n, v): Γ_i(t-1) = [γ_i(t-1) … γ_i(t-v)], newest first


class HCDRNNState(NamedTuple):
    """Recurrent state of an HCDRNN stack."""

    context: Tensor  # (..., G, n, v): Γ_i(t-1), newest first
    z: Tensor  # (..., G, n): logistic-map state Z(t)


@dataclass(kw_only=True)
class DRNNConfig(ModelConfig):
    """Config of a stack of DRNNs (docs/paper.md §1)."""

    groups: int = 1  # number of independent networks in the stack (G)
    n_inputs: int = 20  # m; 6·n_u + n_y = 20 for the paper's NARX inputs (docs/paper.md §4)
    hidden: int = 7  # n, hidden neurons; the paper's choice (Table 1)
    context: int = 2  # v, context depth; not given in the paper [J, docs/paper.md §1]
    bias: bool = False  # hidden and output biases; none are printed in eq. (2) [J]

    def validate(self) -> None:
        for name in ("groups", "n_inputs", "hidden", "context"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{type(self).__name__}.{name} must be >= 1, got {getattr(self, name)}")


@dataclass(kw_only=True)
class HCDRNNConfig(DRNNConfig):
    """Config of a stack of HCDRNNs: a DRNN plus a per-neuron logistic map (docs/paper.md §1, §2)."""

    zeta: float = 4.0  # ζ, logistic-map gain; chaotic only for ζ > 3.57 [J]
    chaos: float = 4.0  # initial a; the annealer starts at μ_max = 4 and drives it to 0 (eq. 3)
    z_low: float = 0.01  # Z(0) ~ U(z_low, z_high), away from the fixed points 0 and 1 [J]
    z_high: float = 0.99

    def validate(self) -> None:
        super().validate()
        if not 0.0 < self.zeta <= 4.0:
            raise ConfigError(f"HCDRNNConfig.zeta must lie in (0, 4] to keep Z in [0, 1], got {self.zeta}")
        if not (math.isfinite(self.chaos) and self.chaos >= 0.0):
            raise ConfigError(f"HCDRNNConfig.chaos must be finite and >= 0, got {self.chaos}")
        if not 0.0 < self.z_low < self.z_high < 1.0:
            raise ConfigError(f"HCDRNNConfig needs 0 < z_low < z_high < 1, got {self.z_low}, {self.z_high}")


def uniform_parameter(shape: tuple[int, ...], fan_in: int) -> nn.Parameter:
    """A parameter drawn from U(-1/√fan_in, 1/√fan_in), torch.nn.Linear's default scale."""
    bound = 1.0 / math.sqrt(fan_in)
    return nn.Parameter(torch.empty(shape).uniform_(-bound, bound))


@register_model("drnn")
@register_model("drnn_paper", hidden=7, context=2, bias=False)
class DRNN(nn.Module):
    """A stack of ``G`` diagonal recurrent networks (the HCDRNN with ``a ≡ 0``).

    Parameters
    ----------
    config
        A :class:`DRNNConfig`.

    Attributes
    ----------
    w_in : (G, n, m) input weights W^I
    w_ctx : (G, n, v) context weights W^D (row i = W^D_i)
    w_out : (G, n) output weights W^o
    b_hidden, b_out : (G, n), (G,) biases, only with ``config.bias``
    """

    config_class: ClassVar[type[ModelConfig]] = DRNNConfig
    kind: ClassVar[str] = "network"

    def __init__(self, config: DRNNConfig) -> None:
        super().__init__()
        self.config = config
        g, n, m, v = config.groups, config.hidden, config.n_inputs, config.context
        self.w_in = uniform_parameter((g, n, m), m)
        self.w_ctx = uniform_parameter((g, n, v), v)
        self.w_out = uniform_parameter((g, n), n)
        if config.bias:
            self.b_hidden = uniform_parameter((g, n), m)
            self.b_out = uniform_parameter((g,), n)
        else:
            self.register_parameter("b_hidden", None)
            self.register_parameter("b_out", None)

    def initial_state(self, batch_shape: tuple[int, ...] = (), groups: slice = ALL) -> DRNNState:
        """Zero context for ``batch_shape`` independent streams of the networks in ``groups``."""
        g = self.w_in[groups].shape[0]
        return DRNNState(self.w_in.new_zeros(*batch_shape, g, self.config.hidden, self.config.context))

    def step(self, x: Tensor, state: DRNNState, groups: slice = ALL) -> tuple[Tensor, DRNNState]:
        """Advance one time step.

        Parameters
        ----------
        x
            ``(..., G, m)`` inputs X(t), one row per network in ``groups``.
        state
            The state before the step (from :meth:`initial_state` or a previous step).
        groups
            The networks to run.

        Returns
        -------
        y : (..., G) outputs ŷ(t)
        state : the state after the step (context Γ(t), and Z(t+1) for the HCDRNN)
        """
        return self._advance(self._drive(x, groups), state, groups)

    def forward(
        self, x: Tensor, state: DRNNState | None = None, groups: slice = ALL
    ) -> tuple[Tensor, DRNNState]:
        """Run a window ``x`` of shape ``(..., T, G, m)``; returns ``y (..., T, G)`` and the final state."""
        return run_window(self, x, state, groups)

    def _drive(self, x: Tensor, groups: slice) -> Tensor:
        """Input part of S: W^I X (+ b); ``(..., G, m) -> (..., G, n)``."""
        s = torch.einsum("gnm,...gm->...gn", self.w_in[groups], x)
        return s if self.b_hidden is None else s + self.b_hidden[groups]

    def _context_weight(self, state: DRNNState, groups: slice) -> Tensor:
        """Effective context weights multiplying Γ(t-1): W^D, ``(G, n, v)``."""
        return self.w_ctx[groups]

    def _advance(self, drive: Tensor, state: DRNNState, groups: slice) -> tuple[Tensor, DRNNState]:
        s = drive + (self._context_weight(state, groups) * state.context).sum(-1)  # (..., G, n)
        gamma = torch.tanh(s)  # (..., G, n)
        y = (self.w_out[groups] * gamma).sum(-1)  # (..., G)
        if self.b_out is not None:
            y = y + self.b_out[groups]
        return y, self._next_state(state, gamma)

    def _next_state(self, state: DRNNState, gamma: Tensor) -> DRNNState:
        return DRNNState(_push(state.context, gamma))


def _push(context: Tensor, gamma: Tensor) -> Tensor:
    """Γ(t) from Γ(t-1) and γ(t): newest first, oldest dropped; ``(..., G, n, v)``."""
    return torch.cat([gamma.unsqueeze(-1), context[..., :-1]], dim=-1)


@register_model("hcdrnn")
@register_model("hcdrnn_paper", hidden=7, context=2, bias=False, zeta=4.0, chaos=4.0)
class HCDRNN(DRNN):
    """A stack of ``G`` hyper-chaotic diagonal recurrent networks (eq. 2).

    Adds to :class:`DRNN` the buffers ``chaos`` ``(G,)`` (the chaos parameter ``a``) and ``z0``
    ``(G, n)`` (the logistic-map start Z(0)), and carries Z in the state.
    """

    config_class: ClassVar[type[ModelConfig]] = HCDRNNConfig

    def __init__(self, config: HCDRNNConfig) -> None:
        super().__init__(config)
        g, n = config.groups, config.hidden
        self.register_buffer("chaos", torch.full((g,), config.chaos))
        self.register_buffer("z0", torch.empty(g, n).uniform_(config.z_low, config.z_high))

    def initial_state(self, batch_shape: tuple[int, ...] = (), groups: slice = ALL) -> HCDRNNState:
        """Zero context and Z = Z(0) for ``batch_shape`` streams of the networks in ``groups``."""
        context = super().initial_state(batch_shape, groups).context
        z = self.z0[groups].expand(*batch_shape, *self.z0[groups].shape).clone()
        return HCDRNNState(context, z)

    def _context_weight(self, state: HCDRNNState, groups: slice) -> Tensor:
        """W^D_ik − a·Z_i(t), broadcast over the context lags; ``(..., G, n, v)``."""
        a = self.chaos[groups]  # (G,)
        return self.w_ctx[groups] - (a.unsqueeze(-1) * state.z).unsqueeze(-1)

    def _next_state(self, state: HCDRNNState, gamma: Tensor) -> HCDRNNState:
        z = self.config.zeta * state.z * (1.0 - state.z)  # Z(t+1), logistic map
        return HCDRNNState(_push(state.context, gamma), z.clamp(Z_FLOOR, 1.0 - Z_FLOOR))
