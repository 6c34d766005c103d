"""Annealing of the chaos parameter ``a`` (eq. 3 as read in docs/paper.md §2).

Once per epoch, from the mean absolute training error ``ē`` of the epoch:

    β = clip(1 − ē/ē(0), 0, 1),
    a = μ₀ + (μ_max − μ₀)·exp(−β/T_a)   while ē > ε,      a = 0   once ē ≤ ε,

where ``ē(0)`` is the error passed to the first :meth:`ChaosAnnealer.step`. The printed
``β = −ē/ē + 1`` is identically 0 (a typo); the clip keeps ``a`` bounded when the error rises above
``ē(0)``. The rule is applied as printed at every epoch, so ``a`` returns if ``ē`` climbs back above
``ε``. ``ē`` may be a scalar or one value per network (shape of the models' ``chaos`` buffers, e.g.
``(G,)``), so each of the array's networks anneals on its own error.

On its own the rule reaches its end state only if the error falls to ``ε`` or towards zero. A
predictor whose error has a floor (noise, or a fitted linear skip term that leaves the networks only a
small remainder) keeps ``β`` near 0 and ``a`` near ``μ_max``. ``step(ē, progress=p)`` therefore takes
``β = max(clip(1 − ē/ē(0), 0, 1), p)`` with ``p`` the fraction of an annealing budget done (e.g.
epoch / anneal_epochs), and sets ``a = 0`` once ``β ≥ 1``: the end state is reached after the budget
whatever the error does, and earlier where the error falls fast.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from hcdrnn.errors import ConfigError

__all__ = ["ChaosAnnealer"]


class ChaosAnnealer:
    """Scheduler-like owner of every ``chaos`` buffer (``a``) in a model.

    Parameters
    ----------
    model
        Module whose buffers named ``chaos`` (those of :class:`~hcdrnn.models.HCDRNN` stacks) are
        written; they are set to ``mu_max`` at construction.
    mu_max, mu_0
        Upper and lower value of ``a`` (the paper's 4 and 0); ``mu_0`` is not the learning rate μ_o.
    t_a
        Annealing temperature T_a (0.07).
    eps
        Error threshold ε below which ``a = 0`` (0.01, on normalised data).
    """

    def __init__(
        self, model: nn.Module, *, mu_max: float = 4.0, mu_0: float = 0.0, t_a: float = 0.07, eps: float = 0.01
    ) -> None:
        for name, value in (("mu_max", mu_max), ("mu_0", mu_0), ("t_a", t_a), ("eps", eps)):
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"invalid {name}: {value!r}")
        if not 0.0 <= mu_0 <= mu_max:
            raise ValueError(f"need 0 <= mu_0 <= mu_max, got mu_0={mu_0}, mu_max={mu_max}")
        if t_a <= 0.0 or eps < 0.0:
            raise ValueError(f"need t_a > 0 and eps >= 0, got t_a={t_a}, eps={eps}")
        self.buffers = [b for name, b in model.named_buffers() if name.rsplit(".", 1)[-1] == "chaos"]
        if not self.buffers:
            raise ConfigError(f"{type(model).__name__} has no chaos buffer to anneal (a DRNN has a ≡ 0)")
        if len({b.shape for b in self.buffers}) > 1:
            shapes = [tuple(b.shape) for b in self.buffers]
            raise ConfigError(f"chaos buffers of different shapes {shapes}; anneal them separately")
        self.mu_max, self.mu_0, self.t_a, self.eps = float(mu_max), float(mu_0), float(t_a), float(eps)
        self.initial_error: Tensor | None = None  # ē(0), set by the first step
        self.last_a = torch.full_like(self.buffers[0], self.mu_max)
        self._write(self.last_a)

    def _anneal(self, e: Tensor, progress: float | None) -> Tensor:
        """Eq. (3): ``a`` for the error ``ē``, given ``ē(0)`` (and ``β ≥ progress``, ``a = 0`` at ``β ≥ 1``)."""
        e0 = self.initial_error
        beta = (1.0 - e / e0.clamp_min(torch.finfo(e.dtype).tiny)).clamp(0.0, 1.0)
        if progress is not None:
            beta = beta.clamp_min(min(float(progress), 1.0))
        a = self.mu_0 + (self.mu_max - self.mu_0) * torch.exp(-beta / self.t_a)
        done = (e <= self.eps) | ((beta >= 1.0) if progress is not None else torch.zeros_like(e, dtype=torch.bool))
        return torch.where(done, torch.zeros_like(a), a)

    def step(self, mean_abs_error: Tensor | float, progress: float | None = None) -> Tensor:
        """Update ``a`` from the epoch's mean absolute error and write it into the model; returns ``a``.

        ``progress``: the fraction of the annealing budget done after this step (None: eq. 3 alone).
        """
        if progress is not None and not (isinstance(progress, (int, float)) and progress >= 0.0):
            raise ValueError(f"progress must be a number >= 0, got {progress!r}")
        e = torch.as_tensor(mean_abs_error, dtype=self.buffers[0].dtype, device=self.buffers[0].device)
        if self.initial_error is None:
            self.initial_error = e.detach().clone()
        self.last_a = torch.broadcast_to(self._anneal(e, progress), self.buffers[0].shape).clone()
        self._write(self.last_a)
        return self.last_a

    def _write(self, a: Tensor) -> None:
        for buf in self.buffers:
            buf.copy_(a.expand_as(buf))

    def state_dict(self) -> dict[str, Any]:
        """Hyperparameters, ``ē(0)`` and the current ``a``."""
        return {
            "mu_max": self.mu_max, "mu_0": self.mu_0, "t_a": self.t_a, "eps": self.eps,
            "initial_error": None if self.initial_error is None else self.initial_error.clone(),
            "last_a": self.last_a.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` and write its ``a`` into the model."""
        self.mu_max, self.mu_0, self.t_a, self.eps = (float(state[k]) for k in ("mu_max", "mu_0", "t_a", "eps"))
        self.initial_error = None if state["initial_error"] is None else state["initial_error"].clone()
        self.last_a = state["last_a"].clone()
        self._write(self.last_a)
