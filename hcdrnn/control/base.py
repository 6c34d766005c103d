"""The step interface shared by every controller and the closed-loop harness.

A controller sees the plant only through :class:`Measurement` (what a sensor reports at the sample
time) and :class:`ReferenceWindow` (the desired path from now to ``horizon`` samples ahead), and
returns the six leg forces to hold over the next sample interval. The harness
(:func:`hcdrnn.control.harness.run_closed_loop`) runs the plant at ``dt`` with zero-order-hold forces,
so any controller that follows :class:`Controller` drops in, as in do-mpc's ``make_step``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import torch


@dataclass
class Measurement:
    """What the controller knows at sample ``k``: the measured state (possibly noisy)."""

    t: float  # s
    pose: torch.Tensor  # (B, 6) measured pose
    pose_dot: torch.Tensor  # (B, 6) measured pose rate
    last_forces: torch.Tensor  # (B, 6) forces applied over the previous interval (after saturation)
    active: torch.Tensor | None = None  # (B,) bool: rows still simulated (None: all); a hint, may be ignored


@dataclass
class ReferenceWindow:
    """The desired path from the current sample ``t_k`` to ``t_k + horizon·dt`` (inclusive)."""

    pose: torch.Tensor  # (B, H + 1, 6); row 0 is the reference at t_k
    pose_dot: torch.Tensor  # (B, H + 1, 6)
    pose_ddot: torch.Tensor  # (B, H + 1, 6)


@dataclass
class StepInfo:
    """Optional diagnostics of one controller step (the harness records them)."""

    solve_time: float = 0.0  # s spent computing the forces
    iterations: int = 0
    converged: bool = True
    fallback: bool = False  # True when the controller fell back to a safe input
    extra: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """Anything with ``reset``, ``step`` and a reference ``horizon`` is a controller.

    ``step`` returns forces ``(B, 6)``, and optionally a :class:`StepInfo` as ``(forces, info)``.
    Forces must lie within the plant's bounds; the harness counts (and saturates) any that do not.
    """

    horizon: int  # future reference samples the controller needs (0: only the current one)

    def reset(self, batch: int = 1) -> None: ...

    def step(self, measurement: Measurement, reference: ReferenceWindow) -> Any: ...
