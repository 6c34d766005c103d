"""Shape and conversion helpers shared by the plant, the models, the optimizers and the controllers."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["broadcast_shapes", "to_numpy"]


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """The broadcast of ``shapes`` (NumPy rules), as :func:`torch.broadcast_shapes` computes it.

    Pure Python on concrete sizes: :func:`torch.broadcast_shapes` imports sympy on its first call
    (about 0.7 s), which would land on a controller's first real-time step.
    """
    ndim = max([len(s) for s in shapes] + [0])  # a list, not max(default=): torch.compile traces it
    out = []
    for dims in zip(*((1,) * (ndim - len(s)) + tuple(s) for s in shapes)):
        sizes = {int(d) for d in dims if d != 1}
        if len(sizes) > 1:
            raise RuntimeError(f"shapes {[tuple(s) for s in shapes]} cannot be broadcast together")
        out.append(sizes.pop() if sizes else 1)
    return torch.Size(out)


def to_numpy(x: torch.Tensor, dtype: torch.dtype | None = None) -> np.ndarray:
    """``x.detach().cpu().to(dtype).numpy()``, skipping the steps that change nothing (each one a torch
    dispatch, which small hot-path conversions would mostly consist of)."""
    if x.requires_grad:
        x = x.detach()
    if not x.is_cpu:
        x = x.cpu()
    if dtype is not None and x.dtype != dtype:
        x = x.to(dtype)
    return x.numpy()
