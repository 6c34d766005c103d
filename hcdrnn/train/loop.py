"""Training of a predictor array as library functions (train.py only parses arguments).

* Windows are cut per trajectory (:func:`~hcdrnn.models.make_windows`), so neither windows nor the
  recurrent state cross two trajectories; every trajectory starts from a fresh state.
* DRNN/HCDRNN members (without biases) learn by the dead-zone rules
  (:func:`~hcdrnn.optim.dead_zone_array_epoch`); HCDRNN members anneal ``a`` with
  :class:`~hcdrnn.optim.ChaosAnnealer`, stepped once per epoch with the epoch's per-network mean
  ``|e|``. Other members (MLP, GRU) learn by Adam on the MSE in network units.
* ``streams = 1``: one online pass per trajectory (dead zone), one Adam step per trajectory
  (backpropagation through the whole trajectory). ``streams = B > 1``: the trajectories' windows are
  cut into contiguous chunks (:func:`~hcdrnn.train.windows.chunk_windows`), each run from a fresh
  recurrent state (its first window still holds the real ``n_y``/``n_u`` history), and the chunks run
  as a batch of independent streams, time step by time step
  (:func:`~hcdrnn.train.windows.stack_streams`): every dead-zone step updates all ``G``
  networks from the mini-batch of the ``<= B`` chunks active at that step (the mean of the per-sample
  updates); Adam takes one step per mini-batch of ``<= B`` chunks.
* Evaluation never chunks: each trajectory runs whole from a fresh state (``streams > 1``: up to ``B``
  trajectories as one padded, masked batch), so the MSE does not depend on ``streams``.
* Splits, by whole trajectory: the dataset's ``train`` trajectories minus a validation set carved
  from them (``[train] validation``, :func:`~hcdrnn.data.split_validation`), the validation set, and
  the dataset's ``test`` trajectories. Only the first is fitted (normalisation, skip term, weights);
  the validation MSE selects ``best.pt`` and drives early stopping (``patience``); the test MSE is
  reported and never selects anything. Without validation trajectories the training MSE selects.
  With ``select_initial`` the array as prepared (before any epoch) is the first candidate: ``best.pt``
  holds it, as epoch 0, until an epoch beats it.
* Each epoch evaluates the train, validation and test MSE per step ``k`` and output ``j``, in
  normalised pose units (pose divided by its training spread), writes ``best.pt`` on a new best
  validation MSE, then ``last.pt`` (that order: a crash between the two leaves ``last.pt`` one epoch
  behind, and the resumed run redoes that epoch and rewrites ``best.pt`` identically).
* Before anything is logged or saved, :func:`check_divergence` stops the run with a
  :class:`~hcdrnn.errors.DivergenceError` on a non-finite loss, MSE, weight or dead zone, or a weight
  above ``max_abs_weight``: the checkpoints on disk stay those of the last good epoch.
* Resume is exact (docs/reliability.md): weights, optimizer and annealer state, RNG states, the
  epoch counter, the best score and the history come from the checkpoint; the data order is a pure
  function of ``(seed, epoch)``; TensorBoard purges the steps after the checkpoint's epoch, from an
  event file named to be read after every earlier one (:mod:`hcdrnn.train.events`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from hcdrnn.data import Dataset, TrajectoryRecord, split_validation
from hcdrnn.errors import ConfigError, DivergenceError
from hcdrnn.models import PredictorArray, Windows, build_model
from hcdrnn.optim import dead_zone_array_epoch
from hcdrnn.plant.trajectories import POSE_NAMES
from hcdrnn.train.checkpoint import FORMAT_VERSION, normalisation_of, remove_stale_temps, save_checkpoint
from hcdrnn.train.config import TrainConfig
from hcdrnn.train.events import open_summary_writer
from hcdrnn.train.fast import evaluate_splits, run_steps
from hcdrnn.train.trainer import Trainer, make_trainer, uses_dead_zone
from hcdrnn.train.windows import chunk_length, chunk_windows, stack_streams, trajectory_windows

__all__ = [
    "Trainer",
    "check_divergence",
    "chunk_length",
    "chunk_windows",
    "evaluate",
    "make_trainer",
    "prepare_array",
    "train_epoch",
    "trajectory_windows",
    "run_training",
    "stack_streams",
    "uses_dead_zone",
]


ADAM_CHUNK = 64  # windows per chunk of Adam members with streams > 1 and chunk = 0


def _valid_mask(lengths: Sequence[int], t_max: int, device: torch.device) -> Tensor:
    """``(B, T)`` float mask of the valid windows of padded streams."""
    return (torch.arange(t_max, device=device) < torch.tensor(lengths, device=device).unsqueeze(-1)).float()


def prepare_array(array: PredictorArray, records: Sequence[TrajectoryRecord], windows: Sequence[Windows], ridge: float) -> None:
    """Fit the normalisation from the training trajectories, then the skip term (if the array has one)."""
    array.fit_normalization(
        [(torch.as_tensor(r.pose, dtype=torch.float32), torch.as_tensor(r.forces, dtype=torch.float32)) for r in records]
    )
    if array.config.skip:
        cat = Windows(*(torch.cat([w[i][0] for w in windows]) for i in range(4)))  # (sum W, …)
        array.fit_skip(cat, ridge=ridge)


def _network_mse(array: PredictorArray, pred: Tensor, target: Tensor) -> Tensor:
    """MSE in network units (the residual divided by ``pose_scale·target_scale``), a scalar."""
    return (((target - pred) / (array.pose_scale * array.target_scale)) ** 2).mean()


def train_epoch(trainer: Trainer, windows: Sequence[Windows], order: Sequence[int]) -> dict[str, Any]:
    """One pass over the training trajectories in ``order`` (``streams > 1``: over their chunks, as
    batched streams; see the module docstring).

    Returns
    -------
    ``{"mean_abs_error": (G,) or None, "loss": float, "samples": int, "a": float or None}``
    """
    array, cfg = trainer.array, trainer.cfg
    array.train()
    if cfg.streams > 1:
        return _train_epoch_streams(trainer, [windows[i] for i in order])
    samples, loss_sum = 0, 0.0
    err_sum = None
    for i in order:
        w = windows[i]
        steps = w.forces.shape[1]
        if trainer.dead_zone:
            e = dead_zone_array_epoch(array, trainer.optimizer, w, teacher_forcing=cfg.teacher_forcing,
                                      **_dead_zone_backend(cfg)) * steps  # (G,)
            err_sum = e if err_sum is None else err_sum + e
            loss_sum += float((e / steps).pow(2).mean()) * steps  # (mean |e|)² proxy, network units
        else:
            trainer.optimizer.zero_grad(set_to_none=True)
            teacher = w.target if cfg.teacher_forcing else None
            pred = run_steps(array, w, teacher=teacher, compiled=cfg.compile)  # (1, T, H_p, n_out)
            loss = _network_mse(array, pred, w.target)
            loss.backward()
            trainer.optimizer.step()
            loss_sum += float(loss.detach()) * steps
        samples += steps
    return _finish_epoch(trainer, err_sum, loss_sum, samples)


def _dead_zone_backend(cfg: TrainConfig) -> dict[str, bool]:
    """The keyword of :func:`~hcdrnn.optim.dead_zone_array_epoch` that ``cfg`` selects (compile first)."""
    return {"compiled": True} if cfg.compile else {"numpy": cfg.numpy_dead_zone}


def _finish_epoch(trainer: Trainer, err_sum: Tensor | None, loss_sum: float, samples: int) -> dict[str, Any]:
    mean_abs = None if err_sum is None else err_sum / max(samples, 1)
    a = None
    if trainer.annealer is not None and mean_abs is not None:
        budget = trainer.cfg.anneal_epochs
        progress = (trainer.epoch + 1) / budget if budget else None
        a = float(trainer.annealer.step(mean_abs, progress).mean())
    return {"mean_abs_error": mean_abs, "loss": loss_sum / max(samples, 1), "samples": samples, "a": a}


def _train_epoch_streams(trainer: Trainer, windows: Sequence[Windows]) -> dict[str, Any]:
    """:func:`train_epoch` for ``streams > 1``; ``windows`` are the trajectories in visiting order."""
    array, cfg = trainer.array, trainer.cfg
    lengths = [w.forces.shape[1] for w in windows]
    samples = sum(lengths)
    if trainer.dead_zone:
        chunks = chunk_windows(windows, cfg.chunk or chunk_length(lengths, cfg.streams))
        err_sum, loss_sum = None, 0.0
        for start in range(0, len(chunks), cfg.streams):  # one batch unless cfg.chunk is set small
            batch, valid = stack_streams(chunks[start : start + cfg.streams])
            e = dead_zone_array_epoch(array, trainer.optimizer, batch, teacher_forcing=cfg.teacher_forcing, lengths=valid,
                                      **_dead_zone_backend(cfg))
            n = sum(valid)
            err_sum = e * n if err_sum is None else err_sum + e * n
            loss_sum += float(e.pow(2).mean()) * n  # (mean |e|)² proxy, network units
        return _finish_epoch(trainer, err_sum, loss_sum, samples)
    chunks = chunk_windows(windows, cfg.chunk or ADAM_CHUNK)
    loss_sum = 0.0
    for start in range(0, len(chunks), cfg.streams):
        batch, valid = stack_streams(chunks[start : start + cfg.streams])
        mask = _valid_mask(valid, batch.forces.shape[1], batch.forces.device)  # (B, T)
        trainer.optimizer.zero_grad(set_to_none=True)
        teacher = batch.target if cfg.teacher_forcing else None
        pred = run_steps(array, batch, teacher=teacher, compiled=cfg.compile)  # (B, T, H_p, n_out)
        se = (((batch.target - pred) / (array.pose_scale * array.target_scale)) ** 2).mean(dim=(-2, -1))  # (B, T)
        loss = (se * mask).sum() / mask.sum()
        loss.backward()
        trainer.optimizer.step()
        loss_sum += float(loss.detach()) * sum(valid)
    return _finish_epoch(trainer, None, loss_sum, samples)


@torch.no_grad()
def evaluate(array: PredictorArray, windows: Sequence[Windows], streams: int = 1) -> Tensor | None:
    """MSE per step and output ``(H_p, n_out)`` in normalised pose units, fresh state per trajectory
    (None for no trajectories). ``streams > 1`` runs up to ``streams`` whole trajectories at a time as
    one padded, masked batch (the same MSE up to rounding)."""
    array.eval()
    total, count = None, 0
    if streams <= 1:
        for w in windows:
            pred, _ = array(w.pose_hist, w.force_hist, w.forces)  # (1, T, H_p, n_out)
            se = (((pred - w.target) / array.pose_scale) ** 2).sum(dim=(0, 1))  # (H_p, n_out)
            total = se if total is None else total + se
            count += w.forces.shape[1]
        return None if total is None else (total / count).cpu()
    for start in range(0, len(windows), streams):
        batch, valid = stack_streams(windows[start : start + streams])
        mask = _valid_mask(valid, batch.forces.shape[1], batch.forces.device)[..., None, None]  # (B, T, 1, 1)
        pred, _ = array(batch.pose_hist, batch.force_hist, batch.forces)  # (B, T, H_p, n_out)
        se = ((((pred - batch.target) / array.pose_scale) ** 2) * mask).sum(dim=(0, 1))
        total = se if total is None else total + se
        count += sum(valid)
    return None if total is None else (total / count).cpu()


def check_divergence(
    trainer: Trainer, epoch: int, losses: dict[str, Any], max_abs_weight: float, last_good: str = "",
) -> None:
    """Raise :class:`~hcdrnn.errors.DivergenceError` (one line naming the epoch and the parameter) if
    a weight or dead zone of ``trainer`` is NaN/inf, a trainable weight exceeds ``max_abs_weight`` in
    magnitude, or one of ``losses`` (name -> float, tensor or None) is not finite.

    ``epoch`` is 1-based; ``last_good`` is appended to the message (where the last good checkpoint is).
    """
    array = trainer.array
    tail = f"; {last_good}" if last_good else ""
    params = dict(array.named_parameters())
    names = {id(p): n for n, p in params.items()}
    with torch.no_grad():
        for name, t in array.state_dict().items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                bad = int((~torch.isfinite(t)).sum())
                raise DivergenceError(
                    f"training diverged at epoch {epoch}: {bad} of {t.numel()} values of {name!r} are NaN/inf{tail}"
                )
        for p, st in trainer.optimizer.state.items():
            for key, v in st.items():
                if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
                    raise DivergenceError(
                        f"training diverged at epoch {epoch}: optimizer state {key!r} of "
                        f"{names.get(id(p), '?')!r} is NaN/inf{tail}"
                    )
        for name, p in params.items():
            if p.requires_grad and p.numel():
                big = float(p.detach().abs().max())
                if big > max_abs_weight:
                    raise DivergenceError(
                        f"training diverged at epoch {epoch}: max |w| of {name!r} is {big:.3g} > "
                        f"max_abs_weight = {max_abs_weight:g}{tail}"
                    )
    for what, value in losses.items():
        if value is None:
            continue
        v = torch.as_tensor(value, dtype=torch.float64)
        if not bool(torch.isfinite(v).all()):
            where = "the weights are finite"
            n_out = array.config.n_outputs
            if v.ndim in (1, 2) and v.numel() == array.config.hp * n_out:  # per network g, or (H_p, n_out)
                g = int((~torch.isfinite(v.reshape(-1))).nonzero()[0])
                where += f"; first bad network: step k={g // n_out + 1}, output j={g % n_out}"
            raise DivergenceError(f"training diverged at epoch {epoch}: {what} is not finite ({where}){tail}")


def _scalar_hparams(config: dict[str, Any]) -> dict[str, Any]:
    flat: dict[str, Any] = {"model_name": config["model_name"]}
    for sec in ("model", "train"):
        for k, v in config[sec].items():
            flat[f"{sec}.{k}"] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return flat


def _log_epoch(writer: Any, epoch: int, metrics: dict[str, Any], trainer: Trainer, a: float | None,
               example: tuple[Windows, Tensor] | None) -> None:
    """Scalars (MSE per split, step and output; loss; a; dead zones; weight norms), weight
    histograms, and a figure of prediction against truth on ``example`` (a test trajectory's windows
    and the predictions the epoch's evaluation made of it)."""
    array = trainer.array
    for split in ("train", "val", "test"):
        mse = metrics.get(f"{split}_mse_table")
        if mse is None:
            continue
        writer.add_scalar(f"{split}/mse", float(mse.mean()), epoch)
        for k in range(mse.shape[0]):
            writer.add_scalar(f"{split}/mse_step{k + 1}", float(mse[k].mean()), epoch)
            for j in range(mse.shape[1]):
                writer.add_scalar(f"{split}/mse_step{k + 1}/out{j}", float(mse[k, j]), epoch)
    writer.add_scalar("train/loss", metrics["train_loss"], epoch)
    if a is not None:
        writer.add_scalar("chaos/a", a, epoch)
    for name, p in array.named_parameters():
        writer.add_scalar(f"weight_norm/{name}", float(p.detach().norm()), epoch)
        writer.add_histogram(f"weights/{name}", p.detach().cpu(), epoch)
        delta = trainer.optimizer.state.get(p, {}).get("delta") if uses_dead_zone(array) else None
        if delta is not None:
            writer.add_scalar(f"dead_zone/{name}", float(delta.mean()), epoch)
    if example is not None:
        writer.add_figure("test/prediction", _prediction_figure(*example), epoch)


def _prediction_figure(w: Windows, pred: Tensor):
    """One- and H_p-step-ahead predictions ``pred (T, H_p, 6)`` against the truth on one trajectory
    (windows ``(1, T, …)``), per pose axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth, pred = w.target[0].cpu(), pred.cpu()
    fig, axes = plt.subplots(2, 3, figsize=(10, 5), sharex=True)
    for j, ax in enumerate(axes.flat):
        ax.plot(truth[:, 0, j], "k", lw=1.2, label="truth")
        ax.plot(pred[:, 0, j], "C0", lw=0.9, label="1 step")
        ax.plot(pred[:, -1, j], "C3", lw=0.9, ls="--", label=f"{pred.shape[1]} steps")
        ax.set_title(POSE_NAMES[j], fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def _rng_states() -> dict[str, Any]:
    states: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def _set_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def _selection_score(train_mse: Tensor, val_mse: Tensor | None) -> float:
    """The model-selection score: the validation MSE, the training MSE without a validation set; never test."""
    return float((val_mse if val_mse is not None else train_mse).mean())


def _mse_metrics(train_mse: Tensor, val_mse: Tensor | None, test_mse: Tensor | None) -> dict[str, Any]:
    """Mean and per-(step, output) MSE of each split, as plain data."""
    out: dict[str, Any] = {}
    for split, mse in (("train", train_mse), ("val", val_mse), ("test", test_mse)):
        out[f"{split}_mse"] = None if mse is None else float(mse.mean())
    for split, mse in (("train", train_mse), ("val", val_mse), ("test", test_mse)):
        out[f"{split}_mse_table"] = None if mse is None else mse.tolist()
    return out


def _checkpoint(config: dict[str, Any], trainer: Trainer, epoch: int, metrics: dict[str, Any],
                fingerprint: str) -> dict[str, Any]:
    """The checkpoint dict of ``trainer``'s array after ``epoch`` epochs."""
    array = trainer.array
    return {
        "format_version": FORMAT_VERSION,
        "model_name": config["model_name"],
        "config": config,
        "state_dict": {k: v.detach().cpu() for k, v in array.state_dict().items()},
        "optimizer": trainer.optimizer.state_dict(),
        "annealer": None if trainer.annealer is None else trainer.annealer.state_dict(),
        "epoch": epoch,
        "metrics": metrics,
        "normalisation": normalisation_of(array),
        "dataset_fingerprint": fingerprint,
        "rng": _rng_states(),
    }


@dataclass
class _Run:
    """What the epochs of one training run share: the set-up, and the selection state they update."""

    config: dict[str, Any]  # resolved, adjusted for the checkpoint resumed (:func:`_resumable_config`)
    cfg: TrainConfig
    trainer: Trainer
    windows: tuple[list[Windows], list[Windows], list[Windows]]  # train, validation, test trajectories
    fingerprint: str
    out_dir: Path
    resumed: bool
    start: int = 0  # epochs done before this run
    history: list[dict[str, Any]] = field(default_factory=list)
    best: float = math.inf  # the selection score of best.pt
    best_epoch: int = 0
    best_test: float | None = None  # the test MSE of best.pt, reported only


@dataclass
class _Epoch:
    """One epoch's outcome: its history entry, training stats and MSE tables, and what it selected."""

    metrics: dict[str, Any]
    stats: dict[str, Any]
    tables: tuple[Tensor, Tensor | None, Tensor | None]  # train, validation, test MSE (H_p, n_out)
    kept: list[Tensor]  # the predictions of the figure's test trajectory (when TensorBoard logs)
    score: float
    improved: bool


def _resumable_config(config: dict[str, Any], resume: dict[str, Any] | None) -> dict[str, Any]:
    """``config`` for continuing ``resume`` the way that checkpoint was trained."""
    if resume is not None and "streams" not in resume["config"].get("train", {}):
        # a checkpoint from before `streams` existed trained online: continue it the same way
        config = {**config, "train": {**config["train"], "streams": 1}}
    if resume is not None and "validation" not in resume["config"].get("train", {}):
        # a checkpoint from before the validation split fitted every training trajectory: keep doing so
        config = {**config, "train": {**config["train"], "validation": 0.0}}
    return config


def _set_up(config: dict[str, Any], dataset: Dataset, out_dir: str | Path, resume: dict[str, Any] | None) -> _Run:
    """Check the config, build and prepare the array (or load ``resume``'s weights), cut the splits'
    windows and make the trainer; from ``resume`` also its optimizer, annealer, RNG and selection state."""
    cfg = TrainConfig(**config["train"])
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda requested but CUDA is not available")
    fingerprint = dataset.fingerprint()
    torch.manual_seed(cfg.seed)
    array = build_model(config["model_name"], **config["model"])
    train_recs, val_recs = split_validation(dataset.split("train"), cfg.validation, cfg.validation_seed)
    test_recs = dataset.split("test")
    if not train_recs:
        raise ConfigError("the dataset has no training trajectories")
    train_w = trajectory_windows(train_recs, array)  # CPU for the fits, moved below
    if resume is None:
        prepare_array(array, train_recs, train_w, cfg.ridge)
    else:
        if resume["dataset_fingerprint"] != fingerprint:
            raise ConfigError("--resume: the checkpoint was trained on another dataset (fingerprints differ)")
        array.load_state_dict(resume["state_dict"])
    array.to(device)
    train_w = [Windows(*(x.to(device) for x in w)) for w in train_w]
    val_w = trajectory_windows(val_recs, array, device)
    test_w = trajectory_windows(test_recs, array, device)
    trainer = make_trainer(array, cfg)
    run = _Run(config, cfg, trainer, (train_w, val_w, test_w), fingerprint, Path(out_dir), resume is not None)
    if resume is not None:
        trainer.load_state_dict({"optimizer": resume["optimizer"], "annealer": resume["annealer"]})
        run.start = int(resume["epoch"])
        run.history = list(resume["metrics"].get("history", []))
        # a checkpoint from before the validation split selected on test: its best is not carried over
        run.best = float(resume["metrics"].get("best_val_mse", math.inf))
        run.best_epoch = int(resume["metrics"].get("best_epoch", 0))
        run.best_test = resume["metrics"].get("best_test_mse") if "best_val_mse" in resume["metrics"] else None
        _set_rng_states(resume["rng"])
    return run


def _save_initial_candidate(run: _Run) -> None:
    """``best.pt`` (epoch 0) of the array as prepared (normalisation and skip term fitted, networks
    untouched): training must beat it on validation to replace it. A non-finite MSE skips it (the
    divergence guard then speaks at epoch 1, naming the cause)."""
    cfg = run.cfg
    tables, _ = evaluate_splits(run.trainer.array, run.windows, cfg.streams, compiled=cfg.compile,
                                numpy=cfg.numpy_eval)
    if all(t is None or bool(torch.isfinite(t).all()) for t in tables):
        run.best, run.best_test = _selection_score(*tables[:2]), None if tables[2] is None else float(tables[2].mean())
        metrics = {"history": [], "best_val_mse": run.best, "best_epoch": 0, "best_test_mse": run.best_test,
                   "epoch": 0, **_mse_metrics(*tables)}
        save_checkpoint(run.out_dir / "best.pt", _checkpoint(run.config, run.trainer, 0, metrics, run.fingerprint))


def _last_good(run: _Run, epoch: int) -> str:
    """Which checkpoint a divergence in ``epoch`` (0-based) leaves as the last good one, for its message."""
    if epoch > run.start:
        return f"the last good checkpoint is {run.out_dir / 'last.pt'} (epoch {epoch}), left unchanged"
    if run.resumed:
        return "the resumed checkpoint is left unchanged"
    initial = run.best_epoch == 0 and math.isfinite(run.best)
    return "no checkpoint of a trained epoch was written" + (
        f"; {run.out_dir / 'best.pt'} holds the array before training (epoch 0)" if initial else "")


def _train_and_evaluate(run: _Run, epoch: int, keep_example: bool) -> _Epoch:
    """Epoch ``epoch`` (0-based): train, guard, evaluate every split, guard, update the selection; the
    epoch's metrics are appended to the history. ``keep_example``: keep the predictions of the first
    test trajectory (for TensorBoard's figure)."""
    cfg, trainer = run.cfg, run.trainer
    train_w, val_w, test_w = run.windows
    t0 = time.perf_counter()
    order = list(range(len(train_w)))
    if cfg.shuffle:
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)  # no global RNG: resume-exact
        order = torch.randperm(len(train_w), generator=gen).tolist()
    trainer.epoch = epoch
    stats = train_epoch(trainer, train_w, order)
    rate = stats["samples"] / max(time.perf_counter() - t0, 1e-9)
    good = _last_good(run, epoch)
    losses = {"the training loss": stats["loss"], "the mean |e| per network": stats["mean_abs_error"]}
    check_divergence(trainer, epoch + 1, losses, cfg.max_abs_weight, good)
    # one batched pass over every split; the figure's test trajectory comes back with it
    keep = [(2, 0)] if keep_example and test_w else []
    (train_mse, val_mse, test_mse), kept = evaluate_splits(
        trainer.array, (train_w, val_w, test_w), cfg.streams, keep=keep, compiled=cfg.compile, numpy=cfg.numpy_eval)
    check_divergence(trainer, epoch + 1, {"the train MSE": train_mse, "the validation MSE": val_mse,
                                          "the test MSE": test_mse}, cfg.max_abs_weight, good)
    score = _selection_score(train_mse, val_mse)
    improved = score < run.best
    if improved:
        run.best, run.best_epoch = score, epoch + 1
        run.best_test = None if test_mse is None else float(test_mse.mean())
    metrics = {
        "epoch": epoch + 1,
        "train_loss": stats["loss"],
        **_mse_metrics(train_mse, val_mse, test_mse),
        "a": stats["a"],
        "samples_per_s": rate,
        "epoch_seconds": time.perf_counter() - t0,  # training and evaluation of this epoch
    }
    run.history.append(metrics)
    return _Epoch(metrics, stats, (train_mse, val_mse, test_mse), kept, score, improved)


def _record_epoch(run: _Run, done: _Epoch, writer: Any) -> None:
    """Log the epoch to TensorBoard (``writer``, or None) and flush it, then write ``best.pt`` (on a new
    best) and ``last.pt``, in that order (the module docstring says why)."""
    last, epoch = done.metrics, done.metrics["epoch"]
    if writer is not None:
        train_mse, val_mse, test_mse = done.tables
        tables = {"train_mse_table": train_mse, "val_mse_table": val_mse, "test_mse_table": test_mse}
        example = (run.windows[2][0], done.kept[0]) if done.kept else None
        _log_epoch(writer, epoch, {**last, **tables}, run.trainer, done.stats["a"], example)
    # best_test_mse: the test MSE of the selected (best validation) epoch, reported only
    metrics = {"history": run.history, "best_val_mse": run.best, "best_epoch": run.best_epoch,
               "best_test_mse": run.best_test}
    ckpt = _checkpoint(run.config, run.trainer, epoch, {**metrics, **last}, run.fingerprint)
    if writer is not None:
        writer.flush()  # the events up to this epoch are on disk before the checkpoint says so
    if done.improved:
        save_checkpoint(run.out_dir / "best.pt", ckpt)
    save_checkpoint(run.out_dir / "last.pt", ckpt)


def _postfix(done: _Epoch) -> dict[str, str]:
    """The progress bar's summary of an epoch."""
    post = {"samples/s": f"{done.metrics['samples_per_s']:.0f}", "mse": f"{done.score:.3g}"}
    if done.stats["a"] is not None:
        post["a"] = f"{done.stats['a']:.3g}"
    return post


def _log_hparams(writer: Any, run: _Run, last: dict[str, Any]) -> None:
    """The run's hyperparameters and final scores, for TensorBoard's HParams view."""
    writer.add_hparams(
        _scalar_hparams(run.config),
        {"hparam/best_val_mse": run.best,
         "hparam/best_test_mse": math.nan if run.best_test is None else run.best_test,
         "hparam/train_mse": float(last.get("train_mse", math.nan))},
        run_name=".",
    )


def run_training(
    config: dict[str, Any], dataset: Dataset, out_dir: str | Path, logdir: str | Path | None = None,
    *, resume: dict[str, Any] | None = None, progress: bool = True,
) -> dict[str, Any]:
    """Train the array described by the resolved ``config`` on ``dataset``; returns the last metrics.

    Parameters
    ----------
    config
        :func:`~hcdrnn.train.resolve_config` output (plain data).
    out_dir
        Run directory for ``last.pt`` and ``best.pt``.
    logdir
        TensorBoard directory (None: no TensorBoard).
    resume
        A loaded checkpoint (:func:`~hcdrnn.train.load_checkpoint`) to continue from exactly.
    """
    run = _set_up(_resumable_config(config, resume), dataset, out_dir, resume)
    cfg = run.cfg
    if resume is None and cfg.select_initial:
        _save_initial_candidate(run)
    if run.out_dir.is_dir():
        remove_stale_temps(run.out_dir)  # left by a crash inside save_checkpoint
    writer = None
    if logdir is not None:
        # steps run from 1; the purge hides events a killed run logged after its last checkpoint
        # (and, for a fresh start, those of an earlier run in the same logdir)
        writer = open_summary_writer(logdir, purge_step=run.start + 1)
    last: dict[str, Any] = run.history[-1] if run.history else {}
    bar = tqdm(range(run.start, cfg.epochs), desc=run.config["model_name"], unit="epoch", disable=not progress,
               initial=run.start, total=cfg.epochs)
    try:
        for epoch in bar:
            if cfg.patience and epoch - run.best_epoch >= cfg.patience:
                break  # early stopping: no new best validation MSE for `patience` epochs
            done = _train_and_evaluate(run, epoch, keep_example=writer is not None)
            last = done.metrics
            _record_epoch(run, done, writer)
            bar.set_postfix(_postfix(done))
        if writer is not None:
            _log_hparams(writer, run, last)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    return {**last, "best_val_mse": run.best, "best_epoch": run.best_epoch, "best_test_mse": run.best_test}
