"""Robust adaptive dead-zone learning of DRNN/HCDRNN stacks (eqs. 6–11 as read in docs/paper.md §3).

Per network, with error ``e = e_p = y − ŷ``, hidden output ``γ``, ``F' = 1 − γ²``,
``φ = W^o ∘ F'``, ``F'_min = max(min_j F'_j, 1e-6)``, input ``X`` and context ``Γ_i = Γ_i(t-1)``:

* output   (if ``|e| > Δ^o``):   ``W^o += 2μ_o e γ / (1 + ‖γ‖²)``;
  ``Δ^o += 2μ_Δ |e| / (1 + ‖γ‖²)``
* hidden   (if ``|e| > Δ^I``):   ``W^I += 2μ_I F'_min e φ Xᵀ / (1 + ‖φ‖²‖X‖²)``;
  ``Δ^I += 2μ_Δ F'_min |e| / (same)``
* context, neuron ``i`` (if ``|e| > Δ^D_i``):
  ``W^D_i += 2μ_D F'_min e φ_i Γ_iᵀ / (1 + φ_i²‖Γ_i‖²)``;  ``Δ^D_i += 2μ_Δ F'_min |e| / (same)``

Every denominator is ``1 + (a square) ≥ 1`` (the paper's ``1 − …`` can vanish, docs/paper.md §3), so the
rules never divide by zero; an empty batch (``B = 0``) leaves everything unchanged instead of taking
the mean of nothing. All three layers use the weights from before the step. Gradients are
one-step: Γ is treated as a constant.

**Mini-batches.** The rules are online (one sample at a time). A batch of ``B`` samples (in practice,
``B`` independent streams at the same time step) gives the *mean* of the ``B`` per-sample updates,
each gated by its own ``|e_p|``; for ``B = 1`` this is the paper's rule exactly.

**Interface.** The rules need ``e_p, X, γ, Γ``, not gradients, so :meth:`DeadZone.step` takes them
as a :class:`DeadZoneTrace` (built by the caller from the model's step, e.g. with
:meth:`DeadZoneTrace.from_step`), or a closure that returns one. The maths is the pure, batched
function :func:`dead_zone_update`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from hcdrnn.errors import ConfigError
from hcdrnn.models.drnn import DRNN, DRNNState

__all__ = ["DeadZone", "DeadZoneDeltas", "DeadZoneTrace", "DeadZoneWeights", "dead_zone_params", "dead_zone_update"]

F_PRIME_FLOOR = 1e-6  # lower bound of F'_min (docs/paper.md §3); the paper requires F'_min ≠ 0


class DeadZoneWeights(NamedTuple):
    """Weights of ``G`` stacked networks."""

    w_in: Tensor  # (G, n, m) W^I
    w_ctx: Tensor  # (G, n, v) W^D
    w_out: Tensor  # (G, n) W^o


class DeadZoneDeltas(NamedTuple):
    """Dead zones of ``G`` stacked networks."""

    out: Tensor  # (G,) Δ^o
    inp: Tensor  # (G,) Δ^I
    ctx: Tensor  # (G, n) Δ^D, one per neuron [J, docs/paper.md §3]


class DeadZoneTrace(NamedTuple):
    """The per-sample quantities of one time step of ``G`` networks, for ``B`` samples."""

    error: Tensor  # (B, G) e_p = y − ŷ
    x: Tensor  # (B, G, m) inputs X(t)
    gamma: Tensor  # (B, G, n) hidden outputs γ(t)
    context: Tensor  # (B, G, n, v) Γ(t-1), the context the step used

    @classmethod
    def from_step(cls, error: Tensor, x: Tensor, before: DRNNState, after: DRNNState) -> DeadZoneTrace:
        """Build a trace from a DRNN/HCDRNN step: γ(t) is the newest column of the context after the
        step, Γ(t-1) the context before it."""
        return cls(error, x, after.context[..., 0], before.context)


def dead_zone_update(
    weights: DeadZoneWeights, deltas: DeadZoneDeltas, trace: DeadZoneTrace,
    *, lr_out: float, lr_in: float, lr_ctx: float, lr_delta: float, sample_weight: Tensor | None = None,
) -> tuple[DeadZoneWeights, DeadZoneDeltas]:
    """One dead-zone step of ``G`` networks from ``B`` samples (mean of the per-sample updates).

    Parameters
    ----------
    weights, deltas
        Current weights and dead zones.
    trace
        Errors, inputs, hidden outputs and contexts of the ``B`` samples.
    lr_out, lr_in, lr_ctx, lr_delta
        μ_o, μ_I, μ_D and μ_Δ.
    sample_weight
        ``(B,)`` weights that replace the batch mean ``1/B`` (None: the mean). A fixed-size batch
        whose padded samples weigh 0 and whose ``A`` valid ones weigh ``1/A`` gives the mean over
        the valid samples up to rounding; the compiled training step uses it so that streams that
        ended keep the batch shape (:func:`~hcdrnn.optim.dead_zone_array_epoch`).

    Returns
    -------
    The new weights and dead zones (new tensors; the inputs are not modified).
    """
    e, x, gamma, ctx = trace
    if e.shape[0] == 0:  # no samples: no update (the batch mean over nothing would be 0/0 = NaN)
        return DeadZoneWeights(*(w.clone() for w in weights)), DeadZoneDeltas(*(d.clone() for d in deltas))
    ae = e.abs()  # (B, G)
    f_prime = 1.0 - gamma.square()  # (B, G, n)
    f_min = f_prime.amin(-1).clamp_min(F_PRIME_FLOOR)  # (B, G)
    phi = weights.w_out * f_prime  # (B, G, n), W^o ∘ F'

    den_o = 1.0 + gamma.square().sum(-1)  # (B, G)
    gate_o = (ae > deltas.out).to(e.dtype)  # (B, G)
    d_w_out = 2.0 * lr_out * (gate_o * e / den_o).unsqueeze(-1) * gamma  # (B, G, n)
    d_out = 2.0 * lr_delta * gate_o * ae / den_o  # (B, G)

    den_i = 1.0 + phi.square().sum(-1) * x.square().sum(-1)  # (B, G)
    gate_i = (ae > deltas.inp).to(e.dtype)
    coef_i = 2.0 * lr_in * gate_i * f_min * e / den_i  # (B, G)
    if sample_weight is None:
        d_w_in = torch.einsum("bg,bgn,bgm->gnm", coef_i, phi, x) / e.shape[0]  # (G, n, m), batch mean
    else:
        d_w_in = torch.einsum("bg,bgn,bgm->gnm", coef_i * sample_weight.unsqueeze(-1), phi, x)
    d_inp = 2.0 * lr_delta * gate_i * f_min * ae / den_i

    den_d = 1.0 + phi.square() * ctx.square().sum(-1)  # (B, G, n)
    gate_d = (ae.unsqueeze(-1) > deltas.ctx).to(e.dtype)  # (B, G, n)
    coef_d = 2.0 * lr_ctx * gate_d * (f_min * e).unsqueeze(-1) * phi / den_d  # (B, G, n)
    d_w_ctx = coef_d.unsqueeze(-1) * ctx  # (B, G, n, v)
    d_ctx = 2.0 * lr_delta * gate_d * (f_min * ae).unsqueeze(-1) / den_d  # (B, G, n)

    if sample_weight is None:
        mean = lambda d: d.mean(0)  # noqa: E731
    else:
        mean = lambda d: torch.tensordot(sample_weight, d, dims=1)  # noqa: E731
    new_weights = DeadZoneWeights(weights.w_in + d_w_in, weights.w_ctx + mean(d_w_ctx), weights.w_out + mean(d_w_out))
    new_deltas = DeadZoneDeltas(deltas.out + mean(d_out), deltas.inp + mean(d_inp), deltas.ctx + mean(d_ctx))
    return new_weights, new_deltas


def dead_zone_params(model: nn.Module) -> list[nn.Parameter]:
    """``[W^I, W^D, W^o]`` of a DRNN/HCDRNN stack, the parameter order :class:`DeadZone` expects."""
    if not isinstance(model, DRNN):
        raise ConfigError(f"dead-zone learning needs a DRNN or HCDRNN stack, got {type(model).__name__}")
    if model.config.bias:
        raise ConfigError("dead-zone learning has no rule for biases (eq. 2 has none); build the model with bias=False")
    return [model.w_in, model.w_ctx, model.w_out]


def _check_rate(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
        raise ValueError(f"invalid {name}: {value!r} (must be a finite number >= 0)")


class DeadZone(torch.optim.Optimizer):
    """Robust adaptive dead-zone learning (docs/paper.md §3) as a ``torch.optim.Optimizer``.

    Parameters
    ----------
    params
        Per parameter group exactly ``[W^I (G, n, m), W^D (G, n, v), W^o (G, n)]`` of one DRNN/HCDRNN
        stack, in that order (see :func:`dead_zone_params`), or dicts ``{"params": [...], ...}`` that
        may override the hyperparameters.
    lr_out, lr_in, lr_ctx
        μ_o, μ_I, μ_D, the paper's 0.01.
    lr_delta
        μ_Δ, growth rate of the dead zones; far below μ, or the zones grow to O(1) within an epoch and
        learning stops (docs/paper.md §3) [J].
    delta_init
        Initial Δ^o, Δ^I and every Δ^D_i: small and positive, not random [J].

    Notes
    -----
    The state of ``W^o`` holds ``Δ^o (G,)``, that of ``W^I`` holds ``Δ^I (G,)`` and that of ``W^D``
    holds ``Δ^D (G, n)``, created at the first :meth:`step`.
    """

    def __init__(
        self, params: Iterable[Any], lr_out: float = 0.01, lr_in: float = 0.01, lr_ctx: float = 0.01,
        lr_delta: float = 1e-6, delta_init: float = 1e-4,
    ) -> None:
        defaults = dict(lr_out=lr_out, lr_in=lr_in, lr_ctx=lr_ctx, lr_delta=lr_delta, delta_init=delta_init)
        for name, value in defaults.items():
            _check_rate(name, value)
        super().__init__(params, defaults)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a group ``[W^I, W^D, W^o]`` (torch's method, plus shape and hyperparameter checks)."""
        super().add_param_group(param_group)
        try:
            _check_group(self.param_groups[-1])
        except ValueError:
            self.param_groups.pop()
            raise

    @torch.no_grad()
    def step(
        self, closure: Callable[[], DeadZoneTrace | Sequence[DeadZoneTrace]] | None = None,
        *, trace: DeadZoneTrace | Sequence[DeadZoneTrace] | None = None,
    ) -> Tensor:
        """Apply the dead-zone rules.

        Parameters
        ----------
        closure
            Re-evaluates the model and returns its trace(s); used when ``trace`` is not given.
        trace
            One :class:`DeadZoneTrace` per parameter group (a single trace for a single group).

        Returns
        -------
        The loss ``mean(e_p²)/2`` (eq. 5) of the traces, before the update.
        """
        if (closure is None) == (trace is None):
            raise ValueError("DeadZone.step needs exactly one of closure or trace")
        traces = closure() if trace is None else trace
        traces = [traces] if isinstance(traces, DeadZoneTrace) else list(traces)
        if len(traces) != len(self.param_groups):
            raise ValueError(f"DeadZone.step got {len(traces)} traces for {len(self.param_groups)} parameter groups")
        for group, tr in zip(self.param_groups, traces):
            self._update_group(group, tr)
        return torch.stack([0.5 * tr.error.square().mean() for tr in traces]).mean()

    def group_deltas(self, group: dict[str, Any]) -> DeadZoneDeltas:
        """The dead zones of ``group`` (its state tensors, created at ``delta_init`` on first use)."""
        w_in, w_ctx, w_out = group["params"]
        for p, shape in ((w_out, w_out.shape[:1]), (w_in, w_in.shape[:1]), (w_ctx, w_ctx.shape[:2])):
            if "delta" not in self.state[p]:
                self.state[p]["delta"] = torch.full(shape, group["delta_init"], dtype=p.dtype, device=p.device)
        return DeadZoneDeltas(self.state[w_out]["delta"], self.state[w_in]["delta"], self.state[w_ctx]["delta"])

    def _update_group(self, group: dict[str, Any], trace: DeadZoneTrace) -> None:
        w_in, w_ctx, w_out = group["params"]
        deltas = self.group_deltas(group)
        weights, deltas = dead_zone_update(
            DeadZoneWeights(w_in, w_ctx, w_out), deltas, trace,
            lr_out=group["lr_out"], lr_in=group["lr_in"], lr_ctx=group["lr_ctx"], lr_delta=group["lr_delta"],
        )
        for p, new in zip((w_in, w_ctx, w_out), weights):
            p.copy_(new)
        for p, new in zip((w_out, w_in, w_ctx), deltas):
            self.state[p]["delta"].copy_(new)


def _check_group(group: dict[str, Any]) -> None:
    """Validate one parameter group: hyperparameters and the ``[W^I, W^D, W^o]`` shapes."""
    for name in ("lr_out", "lr_in", "lr_ctx", "lr_delta", "delta_init"):
        _check_rate(name, group[name])
    params = group["params"]
    if len(params) != 3:
        raise ValueError(f"a DeadZone parameter group holds [W^I, W^D, W^o], got {len(params)} tensors")
    w_in, w_ctx, w_out = params
    ok = w_in.ndim == 3 and w_ctx.ndim == 3 and w_out.ndim == 2
    if not ok or w_in.shape[:2] != w_ctx.shape[:2] or w_in.shape[:2] != w_out.shape:
        raise ValueError(
            f"DeadZone expects W^I (G, n, m), W^D (G, n, v), W^o (G, n); got {[tuple(p.shape) for p in params]}"
        )
