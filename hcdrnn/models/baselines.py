"""Baselines with the step/sequence API of :mod:`hcdrnn.models.drnn`: a NARX MLP and a GRU.

Both hold a stack of ``G`` independent single-output networks (weights with a leading group axis), fed
the same NARX inputs as the HCDRNN, so a :class:`~hcdrnn.models.array.PredictorArray` can host them
and compare them on equal terms. They are trained with autograd (Adam), not the dead-zone rules.

Shapes: ``x`` is ``(..., G, m)`` for one step and ``(..., T, G, m)`` for a sequence; outputs are
``(..., G)`` and ``(..., T, G)``; ``groups`` selects a contiguous slice of the stack.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch
from torch import Tensor, nn

from hcdrnn.errors import ConfigError
from hcdrnn.models.drnn import ALL, run_window, uniform_parameter
from hcdrnn.models.registry import ModelConfig, register_model

__all__ = ["GRU", "GRUConfig", "GRUState", "MLP", "MLPConfig"]


def _check_positive(config: ModelConfig, *names: str) -> None:
    for name in names:
        if getattr(config, name) < 1:
            raise ConfigError(f"{type(config).__name__}.{name} must be >= 1, got {getattr(config, name)}")


@dataclass(kw_only=True)
class MLPConfig(ModelConfig):
    """Config of a stack of NARX MLPs."""

    groups: int = 1  # number of independent networks (G)
    n_inputs: int = 20  # m, the NARX input size (docs/paper.md §4)
    hidden: int = 32  # width of each hidden layer
    layers: int = 2  # number of tanh hidden layers
    bias: bool = True  # biases in every layer

    def validate(self) -> None:
        _check_positive(self, "groups", "n_inputs", "hidden", "layers")


@register_model("mlp")
class MLP(nn.Module):
    """A stack of ``G`` feed-forward NARX networks ``ŷ = w_out · tanh(… tanh(W_1 X + b_1) …) + b_out``.

    Stateless: the state is the empty tuple, kept so the MLP drops into the recurrent API.
    """

    config_class: ClassVar[type[ModelConfig]] = MLPConfig
    kind: ClassVar[str] = "network"

    def __init__(self, config: MLPConfig) -> None:
        super().__init__()
        self.config = config
        g, h = config.groups, config.hidden
        fan_ins = [config.n_inputs] + [h] * (config.layers - 1)
        self.weights = nn.ParameterList([uniform_parameter((g, h, f), f) for f in fan_ins])  # each (G, h, fan_in)
        self.biases = nn.ParameterList([uniform_parameter((g, h), f) for f in fan_ins] if config.bias else [])
        self.w_out = uniform_parameter((g, h), h)
        self.b_out = uniform_parameter((g,), h) if config.bias else None

    def initial_state(self, batch_shape: tuple[int, ...] = (), groups: slice = ALL) -> tuple[()]:
        """The empty state."""
        return ()

    def step(self, x: Tensor, state: tuple[()] = (), groups: slice = ALL) -> tuple[Tensor, tuple[()]]:
        """``x (..., G, m) -> (y (..., G), ())``."""
        return self._net(x, groups), ()

    def forward(self, x: Tensor, state: tuple[()] | None = None, groups: slice = ALL) -> tuple[Tensor, tuple[()]]:
        """``x (..., T, G, m) -> (y (..., T, G), ())``; all time steps at once."""
        return self._net(x, groups), ()

    def _net(self, x: Tensor, groups: slice) -> Tensor:
        h = x
        for i, w in enumerate(self.weights):
            h = torch.einsum("gkf,...gf->...gk", w[groups], h)  # (..., G, hidden)
            if self.config.bias:
                h = h + self.biases[i][groups]
            h = torch.tanh(h)
        y = (self.w_out[groups] * h).sum(-1)  # (..., G)
        return y if self.b_out is None else y + self.b_out[groups]


class GRUState(NamedTuple):
    """Recurrent state of a GRU stack."""

    hidden: Tensor  # (..., G, h)


@dataclass(kw_only=True)
class GRUConfig(ModelConfig):
    """Config of a stack of GRUs on NARX inputs."""

    groups: int = 1  # number of independent networks (G)
    n_inputs: int = 20  # m, the NARX input size (docs/paper.md §4)
    hidden: int = 16  # GRU hidden size
    bias: bool = True  # gate and output biases

    def validate(self) -> None:
        _check_positive(self, "groups", "n_inputs", "hidden")


@register_model("gru")
class GRU(nn.Module):
    """A stack of ``G`` single-layer GRUs (torch.nn.GRU's gate equations) with a linear read-out.

    ``r = σ(W_r x + b_r + U_r h + c_r)``, ``u = σ(W_u x + b_u + U_u h + c_u)``,
    ``c = tanh(W_c x + b_c + r ∘ (U_c h + c_c))``, ``h' = (1 − u) ∘ c + u ∘ h``, ``ŷ = w_out · h' + b_out``.
    """

    config_class: ClassVar[type[ModelConfig]] = GRUConfig
    kind: ClassVar[str] = "network"

    def __init__(self, config: GRUConfig) -> None:
        super().__init__()
        self.config = config
        g, h, m = config.groups, config.hidden, config.n_inputs
        self.w_ih = uniform_parameter((g, 3 * h, m), h)  # gates r, u, c stacked, torch.nn.GRU's scale 1/√h
        self.w_hh = uniform_parameter((g, 3 * h, h), h)
        if config.bias:
            self.b_ih = uniform_parameter((g, 3 * h), h)
            self.b_hh = uniform_parameter((g, 3 * h), h)
            self.b_out = uniform_parameter((g,), h)
        else:
            for name in ("b_ih", "b_hh", "b_out"):
                self.register_parameter(name, None)
        self.w_out = uniform_parameter((g, h), h)

    def initial_state(self, batch_shape: tuple[int, ...] = (), groups: slice = ALL) -> GRUState:
        """Zero hidden state for ``batch_shape`` streams of the networks in ``groups``."""
        g = self.w_ih[groups].shape[0]
        return GRUState(self.w_ih.new_zeros(*batch_shape, g, self.config.hidden))

    def step(self, x: Tensor, state: GRUState, groups: slice = ALL) -> tuple[Tensor, GRUState]:
        """``x (..., G, m)`` and the state -> ``y (..., G)`` and the next state."""
        return self._advance(self._drive(x, groups), state, groups)

    def forward(self, x: Tensor, state: GRUState | None = None, groups: slice = ALL) -> tuple[Tensor, GRUState]:
        """Run ``x (..., T, G, m)``; returns ``y (..., T, G)`` and the final state."""
        return run_window(self, x, state, groups)

    def _drive(self, x: Tensor, groups: slice) -> Tensor:
        d = torch.einsum("gkm,...gm->...gk", self.w_ih[groups], x)  # (..., G, 3h)
        return d if self.b_ih is None else d + self.b_ih[groups]

    def _advance(self, drive: Tensor, state: GRUState, groups: slice) -> tuple[Tensor, GRUState]:
        rec = torch.einsum("gkh,...gh->...gk", self.w_hh[groups], state.hidden)  # (..., G, 3h)
        if self.b_hh is not None:
            rec = rec + self.b_hh[groups]
        d_r, d_u, d_c = drive.chunk(3, dim=-1)
        r_r, r_u, r_c = rec.chunk(3, dim=-1)
        reset, update = torch.sigmoid(d_r + r_r), torch.sigmoid(d_u + r_u)
        candidate = torch.tanh(d_c + reset * r_c)
        h = (1.0 - update) * candidate + update * state.hidden  # (..., G, h)
        y = (self.w_out[groups] * h).sum(-1)  # (..., G)
        if self.b_out is not None:
            y = y + self.b_out[groups]
        return y, GRUState(h)
