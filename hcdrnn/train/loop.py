"""Training of a predictor array as library functions (train.py only parses arguments).

* Windows are cut per trajectory (:func:`~hcdrnn.models.make_windows`), so neither windows nor the
  recurrent state cross two trajectories; every trajectory starts from a fresh state.
* DRNN/HCDRNN members (without biases) learn by the dead-zone rules
  (:func:`~hcdrnn.optim.dead_zone_array_epoch`); HCDRNN members anneal ``a`` with
  :class:`~hcdrnn.optim.ChaosAnnealer`, stepped once per epoch with the epoch's per-network mean
  ``|e|``. Other members (MLP, GRU) learn by Adam on the MSE in network units.
* ``streams = 1``: one online pass per trajectory (dead zone), one Adam step per trajectory
  (backpropagation through the whole trajectory). ``streams = B > 1``: the trajectories' windows are
  cut into contiguous chunks (:func:`chunk_windows`), each run from a fresh recurrent state (its first
  window still holds the real ``n_y``/``n_u`` history), and the chunks run as a batch of independent
  streams, time step by time step (:func:`stack_streams`): every dead-zone step updates all ``G``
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
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from hcdrnn.data import Dataset, TrajectoryRecord, split_validation
from hcdrnn.errors import ConfigError, DivergenceError
from hcdrnn.models import DRNN, HCDRNN, PredictorArray, Windows, build_model, make_windows
from hcdrnn.optim import ChaosAnnealer, DeadZone, dead_zone_array_epoch, dead_zone_params
from hcdrnn.plant.trajectories import POSE_NAMES
from hcdrnn.train.checkpoint import FORMAT_VERSION, normalisation_of, remove_stale_temps, save_checkpoint
from hcdrnn.train.config import TrainConfig
from hcdrnn.train.events import open_summary_writer
from hcdrnn.train.fast import evaluate_splits, run_steps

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


ADAM_CHUNK = 64  # windows per chunk of Adam members with streams > 1 and chunk = 0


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
                                      compiled=cfg.compile) * steps  # (G,)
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
                                      compiled=cfg.compile)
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
    if resume is not None and "streams" not in resume["config"].get("train", {}):
        # a checkpoint from before `streams` existed trained online: continue it the same way
        config = {**config, "train": {**config["train"], "streams": 1}}
    if resume is not None and "validation" not in resume["config"].get("train", {}):
        # a checkpoint from before the validation split fitted every training trajectory: keep doing so
        config = {**config, "train": {**config["train"], "validation": 0.0}}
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
    start, history, best, best_epoch, best_test = 0, [], math.inf, 0, None
    if resume is not None:
        trainer.load_state_dict({"optimizer": resume["optimizer"], "annealer": resume["annealer"]})
        start = int(resume["epoch"])
        history = list(resume["metrics"].get("history", []))
        # a checkpoint from before the validation split selected on test: its best is not carried over
        best = float(resume["metrics"].get("best_val_mse", math.inf))
        best_epoch = int(resume["metrics"].get("best_epoch", 0))
        best_test = resume["metrics"].get("best_test_mse") if "best_val_mse" in resume["metrics"] else None
        _set_rng_states(resume["rng"])

    if resume is None and cfg.select_initial:
        # the array as prepared (normalisation and skip term fitted, networks untouched) is the first
        # candidate for best.pt: training must beat it on validation to replace it
        # (a non-finite MSE skips it; the divergence guard then speaks at epoch 1, naming the cause)
        tables, _ = evaluate_splits(array, (train_w, val_w, test_w), cfg.streams, compiled=cfg.compile)
        if all(t is None or bool(torch.isfinite(t).all()) for t in tables):
            best, best_test = _selection_score(*tables[:2]), None if tables[2] is None else float(tables[2].mean())
            metrics = {"history": [], "best_val_mse": best, "best_epoch": 0, "best_test_mse": best_test,
                       "epoch": 0, **_mse_metrics(*tables)}
            save_checkpoint(Path(out_dir) / "best.pt", _checkpoint(config, trainer, 0, metrics, fingerprint))
    out_dir = Path(out_dir)
    if out_dir.is_dir():
        remove_stale_temps(out_dir)  # left by a crash inside save_checkpoint
    writer = None
    if logdir is not None:
        # steps run from 1; the purge hides events a killed run logged after its last checkpoint
        # (and, for a fresh start, those of an earlier run in the same logdir)
        writer = open_summary_writer(logdir, purge_step=start + 1)
    last: dict[str, Any] = history[-1] if history else {}
    bar = tqdm(range(start, cfg.epochs), desc=config["model_name"], unit="epoch", disable=not progress,
               initial=start, total=cfg.epochs)
    try:
        for epoch in bar:
            if cfg.patience and epoch - best_epoch >= cfg.patience:
                break  # early stopping: no new best validation MSE for `patience` epochs
            t0 = time.perf_counter()
            order = list(range(len(train_w)))
            if cfg.shuffle:
                gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)  # no global RNG: resume-exact
                order = torch.randperm(len(train_w), generator=gen).tolist()
            trainer.epoch = epoch
            stats = train_epoch(trainer, train_w, order)
            rate = stats["samples"] / max(time.perf_counter() - t0, 1e-9)
            if epoch > start:
                good = f"the last good checkpoint is {out_dir / 'last.pt'} (epoch {epoch}), left unchanged"
            else:
                good = "the resumed checkpoint is left unchanged" if resume is not None else (
                    "no checkpoint of a trained epoch was written"
                    + (f"; {out_dir / 'best.pt'} holds the array before training (epoch 0)" if best_epoch == 0
                       and math.isfinite(best) else ""))
            losses = {"the training loss": stats["loss"], "the mean |e| per network": stats["mean_abs_error"]}
            check_divergence(trainer, epoch + 1, losses, cfg.max_abs_weight, good)
            # one batched pass over every split; the figure's test trajectory comes back with it
            keep = [(2, 0)] if writer is not None and test_w else []
            (train_mse, val_mse, test_mse), kept = evaluate_splits(
                array, (train_w, val_w, test_w), cfg.streams, keep=keep, compiled=cfg.compile)
            check_divergence(trainer, epoch + 1, {"the train MSE": train_mse, "the validation MSE": val_mse,
                                                  "the test MSE": test_mse}, cfg.max_abs_weight, good)
            score = _selection_score(train_mse, val_mse)
            improved = score < best
            if improved:
                best, best_epoch = score, epoch + 1
                best_test = None if test_mse is None else float(test_mse.mean())
            last = {
                "epoch": epoch + 1,
                "train_loss": stats["loss"],
                **_mse_metrics(train_mse, val_mse, test_mse),
                "a": stats["a"],
                "samples_per_s": rate,
                "epoch_seconds": time.perf_counter() - t0,  # training and evaluation of this epoch
            }
            history.append(last)
            if writer is not None:
                tables = {"train_mse_table": train_mse, "val_mse_table": val_mse, "test_mse_table": test_mse}
                example = (test_w[0], kept[0]) if kept else None
                _log_epoch(writer, epoch + 1, {**last, **tables}, trainer, stats["a"], example)
            # best_test_mse: the test MSE of the selected (best validation) epoch, reported only
            metrics = {"history": history, "best_val_mse": best, "best_epoch": best_epoch, "best_test_mse": best_test}
            ckpt = _checkpoint(config, trainer, epoch + 1, {**metrics, **last}, fingerprint)
            if writer is not None:
                writer.flush()  # the events up to this epoch are on disk before the checkpoint says so
            if improved:  # best first: see the module docstring
                save_checkpoint(out_dir / "best.pt", ckpt)
            save_checkpoint(out_dir / "last.pt", ckpt)
            post = {"samples/s": f"{rate:.0f}", "mse": f"{score:.3g}"}
            if stats["a"] is not None:
                post["a"] = f"{stats['a']:.3g}"
            bar.set_postfix(post)
        if writer is not None:
            writer.add_hparams(
                _scalar_hparams(config),
                {"hparam/best_val_mse": best,
                 "hparam/best_test_mse": math.nan if best_test is None else best_test,
                 "hparam/train_mse": float(last.get("train_mse", math.nan))},
                run_name=".",
            )
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    return {**last, "best_val_mse": best, "best_epoch": best_epoch, "best_test_mse": best_test}
