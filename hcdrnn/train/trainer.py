"""The optimizer and annealer of one predictor array: dead-zone rules and chaos annealing, or Adam.

Shared by the training loop (:mod:`hcdrnn.train.loop`) and the resume check of a checkpoint
(:func:`hcdrnn.train.checkpoint.check_resumable`), which loads a checkpoint's optimizer and annealer
state into a fresh trainer of its config.
"""

from __future__ import annotations

from typing import Any

import torch

from hcdrnn.errors import ConfigError
from hcdrnn.models import DRNN, HCDRNN, PredictorArray
from hcdrnn.optim import ChaosAnnealer, DeadZone, dead_zone_params
from hcdrnn.train.config import TrainConfig

__all__ = ["Trainer", "make_trainer", "uses_dead_zone"]


def uses_dead_zone(array: PredictorArray) -> bool:
    """Whether the array's members learn by the dead-zone rules (a DRNN/HCDRNN stack without biases)."""
    return isinstance(array.member, DRNN) and not array.member.config.bias


class Trainer:
    """The optimizer and (HCDRNN members) the annealer of one array."""

    def __init__(self, array: PredictorArray, cfg: TrainConfig) -> None:
        self.array, self.cfg = array, cfg
        self.epoch = 0  # epochs done before the current one (run_training sets it)
        self.dead_zone = uses_dead_zone(array)
        if self.dead_zone:
            self.optimizer: torch.optim.Optimizer = DeadZone(
                dead_zone_params(array.member), lr_out=cfg.lr_out, lr_in=cfg.lr_in, lr_ctx=cfg.lr_ctx,
                lr_delta=cfg.lr_delta, delta_init=cfg.delta_init,
            )
        else:
            params = [p for p in array.member.parameters() if p.requires_grad]
            if not params:
                raise ConfigError(f"member {array.config.member!r} has no trainable parameters")
            self.optimizer = torch.optim.Adam(params, lr=cfg.lr)
        self.annealer = (
            ChaosAnnealer(array, mu_max=cfg.mu_max, mu_0=cfg.mu_0, t_a=cfg.t_a, eps=cfg.eps)
            if isinstance(array.member, HCDRNN) else None
        )

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "annealer": None if self.annealer is None else self.annealer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.annealer is not None:
            if state["annealer"] is None:
                raise ConfigError("checkpoint has no annealer state for an HCDRNN array")
            self.annealer.load_state_dict(state["annealer"])


def make_trainer(array: PredictorArray, cfg: TrainConfig) -> Trainer:
    """The :class:`Trainer` (dead-zone + annealer, or Adam) that fits ``array``'s member type."""
    return Trainer(array, cfg)
