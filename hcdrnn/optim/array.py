"""Dead-zone training of a whole :class:`~hcdrnn.models.PredictorArray` as batched tensor ops.

One time step runs the cascade once (``H_p`` levels, each a batched call of ``n_outputs`` networks),
forms the error of every one of the ``G = H_p·n_outputs`` networks and applies one
:func:`~hcdrnn.optim.dead_zone_update` to all of them. Network ``k`` is fed the predictions of
networks ``1..k-1`` (docs/paper.md §4 [J]) unless ``teacher_forcing`` is set. The skip weights are not
touched (fit them first with :meth:`~hcdrnn.models.PredictorArray.fit_skip`); the member networks
learn what the skip term leaves.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from hcdrnn.models.array import PredictorArray, Windows
from hcdrnn.optim.dead_zone import DeadZone, DeadZoneTrace

__all__ = ["dead_zone_array_epoch", "dead_zone_array_step"]


@torch.no_grad()
def dead_zone_array_step(
    array: PredictorArray, optimizer: DeadZone, window: Windows, state: tuple[Any, ...],
    *, teacher_forcing: bool = False,
) -> tuple[Tensor, tuple[Any, ...]]:
    """One online dead-zone step of every network of ``array`` at one time ``t``.

    Parameters
    ----------
    array
        A predictor array whose member is a DRNN/HCDRNN stack without biases.
    optimizer
        ``DeadZone(dead_zone_params(array.member), ...)``.
    window
        The windows of ``B`` streams at time ``t``: fields ``(B, …)`` without a time axis.
    state
        Array state at time ``t``.
    teacher_forcing
        Feed level ``k`` the true poses instead of the predictions of levels ``1..k-1``.

    Returns
    -------
    error : (B, G) errors e_p of the networks before the update (group ``g = (k-1)·n_out + j``)
    state : array state at time ``t+1``
    """
    teacher = window.target if teacher_forcing else None
    c = array.cascade(window.pose_hist, window.force_hist, window.forces, state, teacher=teacher)
    error = array.network_error(c, window.target)  # (B, G)
    gamma = torch.cat([s.context[..., 0] for s in c.states_after], dim=-2)  # (B, G, n)
    context = torch.cat([s.context for s in c.states_before], dim=-3)  # (B, G, n, v)
    optimizer.step(trace=DeadZoneTrace(error, c.inputs, gamma, context))
    return error, c.states_after


def dead_zone_array_epoch(
    array: PredictorArray, optimizer: DeadZone, windows: Windows, *, teacher_forcing: bool = False,
    lengths: Sequence[int] | None = None,
) -> Tensor:
    """One pass over ``windows`` with fields ``(B, T, …)``: ``B`` streams (trajectories, or chunks
    of them) of ``T`` consecutive windows, the state carried along ``T`` from a fresh start.

    Each time step is one dead-zone step of all ``G`` networks from the mini-batch of the streams
    active at that step (the mean of their per-sample updates, :func:`~hcdrnn.optim.dead_zone_update`).

    Parameters
    ----------
    lengths
        Valid windows per stream, in non-increasing order (streams padded at the end to ``T``); at
        step ``t`` only the streams with ``lengths > t`` (a prefix of the batch) take part. None: all
        ``B`` streams are ``T`` long.

    Returns
    -------
    (G,) mean |e_p| of each network over the epoch (the ``ē`` of :class:`~hcdrnn.optim.ChaosAnnealer`):
    over the time steps of the per-step batch mean (``lengths=None``), or over all valid samples.
    """
    state = array.initial_state(windows.forces.shape[:1])
    total = windows.forces.new_zeros(array.member.w_in.shape[0])
    steps = windows.forces.shape[1]
    if lengths is None:
        for t in range(steps):
            window = Windows(*(w[:, t] for w in windows))
            error, state = dead_zone_array_step(array, optimizer, window, state, teacher_forcing=teacher_forcing)
            total += error.abs().mean(0)
        return total / max(steps, 1)  # T = 0: zeros, not 0/0
    lengths = [int(n) for n in lengths]
    if len(lengths) != windows.forces.shape[0] or any(a < b for a, b in zip(lengths, lengths[1:])):
        raise ValueError(f"lengths must give one non-increasing count per stream, got {lengths}")
    if lengths and (lengths[0] > steps or lengths[-1] < 0):
        raise ValueError(f"lengths must lie in [0, {steps}], got {lengths}")
    active = len(lengths)
    for t in range(lengths[0] if lengths else 0):
        while lengths[active - 1] <= t:  # streams that ended drop out of the batch (and the state)
            active -= 1
        if active < windows.forces.shape[0] and active < _batch_of(state):
            state = tuple(_head(s, active) for s in state)
        window = Windows(*(w[:active, t] for w in windows))
        error, state = dead_zone_array_step(array, optimizer, window, state, teacher_forcing=teacher_forcing)
        total += error.abs().sum(0)
    return total / max(sum(lengths), 1)


def _batch_of(state: tuple[Any, ...]) -> int:
    return state[0][0].shape[0]


def _head(level_state: Any, n: int) -> Any:
    """The first ``n`` streams of one level's member state (a NamedTuple of ``(B, …)`` tensors)."""
    return type(level_state)(*(x[:n] for x in level_state))
