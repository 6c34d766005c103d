"""The training fast path: every split evaluated in one batched pass, and an opt-in compiled time step.

* :func:`evaluate_splits` runs the trajectories of all splits (train, validation, test) as one
  padded batch from a fresh state each, then sums each split's squared errors in the grouping
  :func:`~hcdrnn.train.loop.evaluate` uses (its batches of ``streams`` trajectories, longest first),
  so the MSE tables are those of one :func:`~hcdrnn.train.loop.evaluate` call per split: bit for bit
  for ``streams > 1`` (a row of a batched cascade does not depend on the other rows), to float32
  rounding for ``streams = 1`` (where ``evaluate`` runs each trajectory as a batch of one). It also
  returns the predictions of any trajectory asked for (the per-epoch figure reuses them). With
  ``numpy=True`` (DRNN/HCDRNN members without biases, not ``compiled``) the pass is
  :func:`~hcdrnn.optim.array_numpy.numpy_predict`, each trajectory run for its own length only: the
  same predictions and tables to float32 rounding (tests/test_numpy_train.py).
* ``compiled=True`` runs each time step of the cascade as one ``torch.compile``-d function
  (:func:`compiled_predict_step`), for evaluation and for the autograd members' training (the
  backward pass runs through the compiled graphs); the dead-zone members' whole step (cascade,
  errors and update) is :func:`hcdrnn.optim.compiled_epoch`. Eager is the reference: the compiled
  step agrees with it to rounding (tests/test_fast_train.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from hcdrnn.models import PredictorArray, Windows
from hcdrnn.optim.array import compiled
from hcdrnn.optim.array_numpy import numpy_predict, numpy_supported
from hcdrnn.train.windows import stack_streams

__all__ = ["compiled_predict_step", "evaluate_splits", "run_steps"]


def _predict_step(array: PredictorArray, pose_hist: Tensor, force_hist: Tensor, forces: Tensor,
                  state: tuple[Any, ...], teacher: Tensor | None) -> tuple[Tensor, tuple[Any, ...]]:
    return array.step(pose_hist, force_hist, forces, state, teacher=teacher)


def compiled_predict_step() -> Any:
    """:meth:`PredictorArray.step` under ``torch.compile`` (:func:`hcdrnn.optim.array.compiled`)."""
    return compiled(_predict_step)


def run_steps(array: PredictorArray, windows: Windows, *, teacher: Tensor | None = None,
              compiled: bool = False) -> Tensor:
    """``array(pose_hist, force_hist, forces, teacher=teacher)[0]`` over windows ``(B, T, …)`` from a
    fresh state; with ``compiled`` each time step is :func:`compiled_predict_step`. Returns
    ``(B, T, H_p, n_out)``."""
    if not compiled:
        return array(windows.pose_hist, windows.force_hist, windows.forces, teacher=teacher)[0]
    step = compiled_predict_step()
    fields = [x.unbind(1) for x in windows[:3]]
    teach = None if teacher is None else teacher.unbind(1)
    state = array.initial_state(windows.forces.shape[:1])
    preds = []
    for t in range(windows.forces.shape[1]):
        pred, state = step(array, *(f[t] for f in fields), state, None if teach is None else teach[t])
        preds.append(pred)
    return torch.stack(preds, dim=1)


@torch.no_grad()
def evaluate_splits(
    array: PredictorArray, splits: Sequence[Sequence[Windows]], streams: int = 1, *,
    keep: Sequence[tuple[int, int]] = (), compiled: bool = False, numpy: bool = False,
) -> tuple[list[Tensor | None], list[Tensor]]:
    """The MSE tables of :func:`~hcdrnn.train.loop.evaluate` for each of ``splits`` (lists of
    per-trajectory windows ``(1, W, …)``), from one batched pass over all their trajectories.

    Parameters
    ----------
    keep
        ``(split, trajectory)`` pairs whose predictions to return.
    numpy
        Run the pass as :func:`~hcdrnn.optim.array_numpy.numpy_predict` where the member allows it
        (:func:`~hcdrnn.optim.array_numpy.numpy_supported`) and ``compiled`` is off; torch otherwise.

    Returns
    -------
    tables : per split, ``(H_p, n_out)`` MSE in normalised pose units (None for an empty split)
    kept : per ``keep`` pair, its predictions ``(W, H_p, n_out)``
    """
    array.eval()
    flat = [w for split in splits for w in split]
    if not flat:
        return [None] * len(splits), []
    batch, valid = stack_streams(flat)
    # stack_streams orders longest first (stable): row of each flat index
    order = sorted(range(len(flat)), key=lambda i: -flat[i].forces.shape[1])
    row = {i: r for r, i in enumerate(order)}
    if numpy and not compiled and numpy_supported(array):
        pred = numpy_predict(array, batch, lengths=valid)  # (N, T, H_p, n_out), padding: the pose mean
    else:
        pred = run_steps(array, batch, compiled=compiled)  # (N, T, H_p, n_out)
    se_all = ((pred - batch.target) / array.pose_scale) ** 2
    tables: list[Tensor | None] = []
    offset = 0
    for split in splits:
        idx = list(range(offset, offset + len(split)))
        offset += len(split)
        total, count = None, 0
        step = max(int(streams), 1)
        for start in range(0, len(idx), step):
            part = idx[start : start + step]
            part = sorted(part, key=lambda i: -flat[i].forces.shape[1])  # evaluate's batch order
            lengths = [flat[i].forces.shape[1] for i in part]
            rows = torch.tensor([row[i] for i in part], device=se_all.device)
            se = se_all.index_select(0, rows)[:, : lengths[0]]  # (b, T_b, H_p, n_out)
            if len(part) == 1:
                s = se.sum(dim=(0, 1))
            else:
                t = torch.arange(lengths[0], device=se.device)
                mask = (t < torch.tensor(lengths, device=se.device).unsqueeze(-1)).float()[..., None, None]
                s = (se * mask).sum(dim=(0, 1))
            total = s if total is None else total + s
            count += sum(lengths)
        tables.append(None if total is None else (total / count).cpu())
    starts = [sum(len(s) for s in splits[:k]) for k in range(len(splits))]
    kept = [pred[row[starts[k] + i], : flat[starts[k] + i].forces.shape[1]].cpu() for k, i in keep]
    return tables, kept
