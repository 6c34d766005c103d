"""Training windows: one :class:`~hcdrnn.models.Windows` per trajectory, cut into chunks and batched
as independent streams (the ``streams > 1`` mode of :mod:`hcdrnn.train.loop`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from hcdrnn.data import TrajectoryRecord
from hcdrnn.errors import ConfigError
from hcdrnn.models import PredictorArray, Windows, make_windows

__all__ = ["chunk_length", "chunk_windows", "stack_streams", "trajectory_windows"]


def trajectory_windows(
    records: Sequence[TrajectoryRecord], array: PredictorArray, device: str | torch.device = "cpu"
) -> list[Windows]:
    """One :class:`Windows` per trajectory, fields ``(1, W, …)`` (a batch of one stream), float32."""
    cfg = array.config
    out = []
    for rec in records:
        pose = torch.as_tensor(rec.pose, dtype=torch.float32)
        forces = torch.as_tensor(rec.forces, dtype=torch.float32)
        w = make_windows(pose, forces, cfg.n_u, cfg.n_y, cfg.hp)
        out.append(Windows(*(x.unsqueeze(0).to(device) for x in w)))
    return out


def chunk_length(lengths: Sequence[int], streams: int) -> int:
    """The shortest chunk length ``L`` that cuts trajectories of ``lengths`` windows into at most
    ``streams`` chunks (``sum ceil(W_i / L) <= streams``; one chunk per trajectory if there are more
    trajectories than streams)."""
    lengths = [int(n) for n in lengths if n > 0]
    if not lengths:
        return 1
    lo, hi = 1, max(lengths)
    while lo < hi:
        mid = (lo + hi) // 2
        if sum(-(-n // mid) for n in lengths) <= streams:
            hi = mid
        else:
            lo = mid + 1
    return lo


def chunk_windows(windows: Sequence[Windows], length: int) -> list[Windows]:
    """Cut each trajectory's windows ``(1, W, …)`` into contiguous chunks ``(1, <= length, …)``, in
    order; the chunks cover every window exactly once."""
    if length < 1:
        raise ConfigError(f"chunk length must be >= 1, got {length}")
    out = []
    for w in windows:
        for start in range(0, w.forces.shape[1], length):
            out.append(Windows(*(x[:, start : start + length] for x in w)))
    return out


def stack_streams(chunks: Sequence[Windows]) -> tuple[Windows, list[int]]:
    """Batch windows ``(1, W_i, …)`` as streams ``(B, max W_i, …)``, longest first (stable), padded at
    the end with zeros; returns the batch and the valid lengths (non-increasing)."""
    order = sorted(range(len(chunks)), key=lambda i: -chunks[i].forces.shape[1])
    lengths = [chunks[i].forces.shape[1] for i in order]
    t_max = lengths[0]
    fields = []
    for f in range(4):
        parts = []
        for i in order:
            x = chunks[i][f]
            if x.shape[1] < t_max:
                x = torch.cat([x, x.new_zeros(1, t_max - x.shape[1], *x.shape[2:])], dim=1)
            parts.append(x)
        fields.append(torch.cat(parts))
    return Windows(*fields), lengths
