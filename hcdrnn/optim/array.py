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
from hcdrnn.optim.array_numpy import check_lengths as _check_lengths, numpy_epoch
from hcdrnn.optim.dead_zone import DeadZone, DeadZoneDeltas, DeadZoneTrace, DeadZoneWeights, dead_zone_update

__all__ = ["compiled", "compiled_epoch", "compiled_step", "dead_zone_array_epoch", "dead_zone_array_step"]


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
    lengths: Sequence[int] | None = None, compiled: bool = False, numpy: bool = False,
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
    compiled
        Run each time step (cascade, errors and the update of all ``G`` networks) as one
        ``torch.compile``-d function (:func:`compiled_epoch`); eager (the reference) otherwise.
    numpy
        Run the epoch as explicit NumPy with the constants prepared once
        (:func:`~hcdrnn.optim.array_numpy.numpy_epoch`; DRNN/HCDRNN members): the same rules, results
        equal to the eager path's to rounding; the weights and dead zones are written back at the end.

    Returns
    -------
    (G,) mean |e_p| of each network over the epoch (the ``ē`` of :class:`~hcdrnn.optim.ChaosAnnealer`):
    over the time steps of the per-step batch mean (``lengths=None``), or over all valid samples.
    """
    if compiled and numpy:
        raise ValueError("dead_zone_array_epoch takes compiled or numpy, not both")
    if numpy:
        return numpy_epoch(array, optimizer, windows, teacher_forcing=teacher_forcing, lengths=lengths)
    if compiled:
        return compiled_epoch(array, optimizer, windows, teacher_forcing=teacher_forcing, lengths=lengths)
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
    _check_lengths(lengths, windows.forces.shape[0], steps)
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


def _fused_step(
    array: PredictorArray, pose_hist: Tensor, force_hist: Tensor, forces: Tensor, target: Tensor,
    state: tuple[Any, ...], weight: Tensor, total: Tensor, deltas: DeadZoneDeltas, rates: dict[str, float],
    teacher_forcing: bool,
) -> tuple[Tensor, tuple[Any, ...]]:
    """One time step of :func:`dead_zone_array_step` for a fixed-size batch, as one traceable function:
    the member weights and ``deltas`` are updated in place, ``weight (B,)`` is the per-sample weight
    of the update (``1/A`` for the ``A`` active streams, 0 for those that ended); returns
    ``total + Σ_b [weight_b > 0]·|e_b|`` and the next state."""
    teacher = target if teacher_forcing else None
    c = array.cascade(pose_hist, force_hist, forces, state, teacher=teacher)
    error = array.network_error(c, target)  # (B, G)
    gamma = torch.cat([s.context[..., 0] for s in c.states_after], dim=-2)  # (B, G, n)
    context = torch.cat([s.context for s in c.states_before], dim=-3)  # (B, G, n, v)
    member = array.member
    weights, new = dead_zone_update(
        DeadZoneWeights(member.w_in, member.w_ctx, member.w_out), deltas, DeadZoneTrace(error, c.inputs, gamma, context),
        sample_weight=weight, **rates,
    )
    for p, w in zip((member.w_in, member.w_ctx, member.w_out), weights):
        p.copy_(w)
    for d, w in zip(deltas, new):
        d.copy_(w)
    active = (weight > 0).to(error.dtype)  # (B,)
    return total + (active.unsqueeze(-1) * error.abs()).sum(0), c.states_after


# torch.compile backend of the compiled steps; tests of the plumbing set "aot_eager" (the same traced,
# functionalised graph without generated C++, so no compiler run)
COMPILE_BACKEND = "inductor"
_COMPILED: dict[tuple[Any, str], Any] = {}


def compiled(fn: Any) -> Any:
    """``fn`` under ``torch.compile(fullgraph=True, dynamic=False)`` with :data:`COMPILE_BACKEND`, built
    once per process. Each array, batch shape and grad mode is one more graph (torch's dynamo caches
    up to ``torch._dynamo.config.recompile_limit`` per function, then runs eager); inductor's cache
    on disk makes the same graphs compile faster in a later process."""
    key = (fn, COMPILE_BACKEND)
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(fn, fullgraph=True, dynamic=False, backend=COMPILE_BACKEND)
    return _COMPILED[key]


def compiled_step() -> Any:
    """:func:`_fused_step` under ``torch.compile`` (:func:`compiled`)."""
    return compiled(_fused_step)


@torch.no_grad()
def compiled_epoch(
    array: PredictorArray, optimizer: DeadZone, windows: Windows, *, teacher_forcing: bool = False,
    lengths: Sequence[int] | None = None,
) -> Tensor:
    """:func:`dead_zone_array_epoch` with each time step one compiled function (:func:`compiled_step`).

    The same rules in the same order; streams that ended stay in the batch with weight 0 (so the
    batch shape, and the compiled graph, is fixed over the epoch) instead of being dropped, and the
    mean over the active streams is a weighted sum. The weights agree with the eager path to
    rounding (float64: ~1e-15 per step).
    """
    if len(optimizer.param_groups) != 1:
        raise ValueError("the compiled dead-zone step trains one parameter group (one array)")
    group = optimizer.param_groups[0]
    member = array.member
    if [id(p) for p in group["params"]] != [id(member.w_in), id(member.w_ctx), id(member.w_out)]:
        raise ValueError("the optimizer does not hold this array's member weights")
    batch, steps = windows.forces.shape[:2]
    n_groups = member.w_in.shape[0]
    lengths = [steps] * batch if lengths is None else [int(n) for n in lengths]
    _check_lengths(lengths, batch, steps)
    steps = lengths[0] if lengths else 0
    total = windows.forces.new_zeros(n_groups)
    if steps == 0:
        return total
    t_axis = torch.arange(steps, device=windows.forces.device)
    valid = (t_axis.unsqueeze(-1) < torch.tensor(lengths, device=t_axis.device)).to(windows.forces.dtype)  # (T, B)
    weights = (valid / valid.sum(-1, keepdim=True)).unbind(0)  # (B,) per step: 1/A on the active streams
    fields = [x[:, :steps].unbind(1) for x in windows]
    deltas = optimizer.group_deltas(group)
    rates = {k: float(group[k]) for k in ("lr_out", "lr_in", "lr_ctx", "lr_delta")}
    step = compiled_step()
    state = array.initial_state((batch,))
    for t in range(steps):
        total, state = step(array, *(f[t] for f in fields), state, weights[t], total, deltas, rates, teacher_forcing)
    return total / max(sum(lengths), 1)


def _batch_of(state: tuple[Any, ...]) -> int:
    return state[0][0].shape[0]


def _head(level_state: Any, n: int) -> Any:
    """The first ``n`` streams of one level's member state (a NamedTuple of ``(B, …)`` tensors)."""
    return type(level_state)(*(x[:n] for x in level_state))
