"""Checkpoints: one atomic writer and one loader (STYLE.md: nothing else reads checkpoints).

A checkpoint is a plain dict (never a pickled module), loaded with ``torch.load(weights_only=True)``::

    {format_version, model_name, config, state_dict, optimizer, annealer, epoch, metrics,
     normalisation, dataset_fingerprint, rng}
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from hcdrnn.data.dataset import FORCE_NAMES, POSE_NAMES
from hcdrnn.errors import HcdrnnError, one_line
from hcdrnn.fileio import atomic_write
from hcdrnn.models import build_model

__all__ = [
    "FORMAT_VERSION", "REQUIRED_KEYS", "build_from_checkpoint", "check_resumable", "load_checkpoint", "save_checkpoint",
    "validate_checkpoint",
]

FORMAT_VERSION = 1
REQUIRED_KEYS = (
    "format_version", "model_name", "config", "state_dict", "optimizer", "annealer", "epoch", "metrics",
    "normalisation", "dataset_fingerprint", "rng",
)
NORMALISATION_BUFFERS = ("pose_mean", "pose_scale", "force_mean", "force_scale", "target_scale")


class CheckpointError(HcdrnnError, ValueError):
    """A checkpoint file is missing, unreadable, corrupt, of another format version, lacks keys, holds
    values of the wrong type, or weights that do not fit its model or its normalisation."""


def save_checkpoint(path: str | os.PathLike, ckpt: dict[str, Any]) -> None:
    """Write ``ckpt`` to ``path`` with :func:`hcdrnn.fileio.atomic_write`: a crash at any moment
    (SIGKILL, power loss) leaves either the old file or the new one, never a torn one; at worst a
    stale ``.NAME.*.tmp`` beside it (:func:`remove_stale_temps`)."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # torch.save on an open file, as the crash tests' hooks expect
            torch.save(ckpt, f)

    atomic_write(path, write)


def remove_stale_temps(directory: str | os.PathLike, names: tuple[str, ...] = ("last.pt", "best.pt")) -> list[Path]:
    """Delete the temp files a crash inside :func:`save_checkpoint` left for ``names`` in ``directory``;
    returns them. Call it only when no other process writes checkpoints there."""
    directory = Path(directory)
    stale = [p for name in names for p in directory.glob(f".{name}.*.tmp") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def normalisation_of(model: nn.Module) -> dict[str, torch.Tensor]:
    """The array's normalisation buffers (also in its state_dict; stored apart for readers)."""
    return {k: getattr(model, k).detach().cpu().clone() for k in NORMALISATION_BUFFERS if hasattr(model, k)}


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and validate a checkpoint written by :func:`save_checkpoint`.

    Checks the keys and their types, that the weights and normalisation are finite (scales > 0), that
    ``normalisation`` equals the weights' normalisation buffers, and that ``state_dict`` has exactly the
    tensors (names and shapes) of the model its ``model_name`` and ``config`` describe.

    Raises
    ------
    CheckpointError (an HcdrnnError)
        For a missing or unreadable file, a corrupt file, a file of another format version, one lacking
        keys or holding values of the wrong type, or weights that do not fit the model; the message
        names the file and the key.
    """
    path = Path(path)
    where = f"checkpoint {str(path)!r}"
    if not path.exists():
        raise CheckpointError(f"{where} not found")
    if not path.is_file():
        raise CheckpointError(f"{where} is not a file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # corrupt archives and pickles surface as almost any exception type
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if "Weights only load failed" in first or not zipfile.is_zipfile(path):
            first = "not a PyTorch zip archive of plain tensors and containers (truncated, corrupt or another file)"
        raise CheckpointError(f"{where} is corrupt or not a checkpoint: {first}") from exc
    validate_checkpoint(ckpt, where)
    return ckpt


def _fail(where: str, key: str, problem: str) -> CheckpointError:
    return CheckpointError(f"{where}: {key}: {problem}")


def _tensor_dict(ckpt: dict[str, Any], key: str, where: str) -> dict[str, torch.Tensor]:
    value = ckpt[key]
    if not isinstance(value, dict):
        raise _fail(where, key, f"must be a dict of tensors, got {type(value).__name__}")
    for name, t in value.items():
        if not isinstance(name, str) or not isinstance(t, torch.Tensor):
            raise _fail(where, f"{key}[{name!r}]", f"must be a tensor under a str key, got {type(t).__name__}")
        if t.is_floating_point() and t.device.type != "meta" and not bool(torch.isfinite(t).all()):
            raise _fail(where, f"{key}[{name!r}]", "contains NaN or inf")
    return value


def validate_checkpoint(ckpt: Any, where: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` (naming ``where`` and the key) unless ``ckpt`` is a valid checkpoint dict."""
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{where} is not a checkpoint dict (got {type(ckpt).__name__})")
    version = ckpt.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        raise CheckpointError(f"{where} has format version {version!r}; this code reads {FORMAT_VERSION}")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{where} lacks keys {missing}")
    name, config = ckpt["model_name"], ckpt["config"]
    if not isinstance(name, str):
        raise _fail(where, "model_name", f"must be a str, got {name!r}")
    if not isinstance(config, dict):
        raise _fail(where, "config", f"must be a dict, got {type(config).__name__}")
    for sec in ("model", "train"):
        if not isinstance(config.get(sec), dict) or not all(isinstance(k, str) for k in config[sec]):
            raise _fail(where, f"config[{sec!r}]", f"must be a dict with str keys, got {config.get(sec)!r:.80}")
    if not isinstance(config.get("model_name", name), str) or config.get("model_name", name) != name:
        raise _fail(where, "config['model_name']", f"{config['model_name']!r} differs from model_name {name!r}")
    epoch = ckpt["epoch"]
    if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
        raise _fail(where, "epoch", f"must be an int >= 0, got {epoch!r}")
    for key, kinds in (("optimizer", dict), ("metrics", dict), ("rng", dict), ("annealer", (dict, type(None)))):
        if not isinstance(ckpt[key], kinds):
            raise _fail(where, key, f"must be a dict{' or None' if key == 'annealer' else ''}, got {type(ckpt[key]).__name__}")
    opt = ckpt["optimizer"]
    if not isinstance(opt.get("state"), dict) or not isinstance(opt.get("param_groups"), list):
        raise _fail(where, "optimizer", "must be an optimizer state_dict with 'state' and 'param_groups'")
    rng = ckpt["rng"].get("torch")
    if not isinstance(rng, torch.Tensor) or rng.dtype != torch.uint8:
        raise _fail(where, "rng['torch']", f"must be a uint8 tensor (torch.get_rng_state()), got {type(rng).__name__}")
    if not isinstance(ckpt["dataset_fingerprint"], (str, type(None))):
        raise _fail(where, "dataset_fingerprint", f"must be a str, got {type(ckpt['dataset_fingerprint']).__name__}")
    if not isinstance(ckpt["metrics"].get("history", []), list):
        raise _fail(where, "metrics['history']", "must be a list")
    state, norm = _tensor_dict(ckpt, "state_dict", where), _tensor_dict(ckpt, "normalisation", where)
    for key, t in norm.items():
        if not t.is_floating_point():
            raise _fail(where, f"normalisation[{key!r}]", f"must be a floating-point tensor, got {t.dtype}")
        if key.endswith("_scale") and t.device.type != "meta" and not bool((t > 0).all()):
            raise _fail(where, f"normalisation[{key!r}]", "must be > 0")
        if key in state and (t.shape != state[key].shape or not torch.equal(t.to(state[key]), state[key])):
            raise _fail(where, f"normalisation[{key!r}]", f"does not match the weights' buffer state_dict[{key!r}]")
    _check_fits(name, config["model"], state, where)


def check_resumable(ckpt: dict[str, Any], where: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` unless ``train.py --resume`` can continue from ``ckpt``: beyond
    :func:`validate_checkpoint`, its train config, RNG state and metrics have their types, and its
    optimizer and annealer state load into a fresh trainer of its config (built on the meta device)."""
    from hcdrnn.train.config import TrainConfig
    from hcdrnn.train.trainer import make_trainer

    validate_checkpoint(ckpt, where)
    rng = ckpt["rng"]["torch"]
    if rng.shape != torch.get_rng_state().shape:
        raise _fail(where, "rng['torch']", f"has shape {tuple(rng.shape)}, torch.get_rng_state() {tuple(torch.get_rng_state().shape)}")
    metrics = ckpt["metrics"]
    for key in ("best_val_mse", "best_test_mse"):
        best = metrics.get(key)
        if best is not None and (isinstance(best, bool) or not isinstance(best, (int, float))):
            raise _fail(where, f"metrics[{key!r}]", f"must be a number, got {best!r:.40}")
    if not all(isinstance(h, dict) for h in metrics.get("history", [])):
        raise _fail(where, "metrics['history']", "must be a list of dicts")
    try:
        cfg = TrainConfig(**ckpt["config"]["train"])
    except Exception as exc:  # ConfigError, or a TypeError for unknown keys
        raise _fail(where, "config['train']", one_line(exc)) from exc
    try:
        with torch.random.fork_rng(devices=[]), torch.device("meta"):
            trainer = make_trainer(build_model(ckpt["model_name"], **ckpt["config"]["model"]), cfg)
            trainer.load_state_dict({"optimizer": ckpt["optimizer"], "annealer": ckpt["annealer"]})
    except Exception as exc:  # torch's ValueError for other parameter groups, a KeyError for a missing entry, …
        detail = f"missing key {exc}" if isinstance(exc, KeyError) else one_line(exc)
        raise _fail(where, "optimizer/annealer", f"does not fit a trainer of its config: {detail}") from exc


def _check_fits(name: str, model_cfg: dict[str, Any], state: dict[str, torch.Tensor], where: str) -> None:
    """The tensors' names and shapes against the model the config describes, built on the meta device
    (no memory, no random numbers drawn), so a corrupt config cannot make us allocate a huge model."""
    for key, n, what in (("n_outputs", len(POSE_NAMES), "pose coordinates"), ("n_forces", len(FORCE_NAMES), "leg forces")):
        if key in model_cfg and not (type(model_cfg[key]) is int and model_cfg[key] == n):
            raise _fail(where, f"config['model'][{key!r}]", f"is {model_cfg[key]!r}, but every dataset has {n} {what}")
    try:
        with torch.random.fork_rng(devices=[]), torch.device("meta"):
            expected = {k: tuple(v.shape) for k, v in build_model(name, **model_cfg).state_dict().items()}
    except Exception as exc:  # ConfigError for unknown names, keys and bad values; anything else is corrupt
        raise _fail(where, "config", f"does not describe a model: {one_line(exc)}") from exc
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise _fail(where, "state_dict", f"does not fit model {name!r}: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for k, shape in expected.items():
        if tuple(state[k].shape) != shape:
            raise _fail(where, f"state_dict[{k!r}]", f"has shape {tuple(state[k].shape)}, model {name!r} needs {shape}")


def build_from_checkpoint(ckpt: dict[str, Any], device: str | torch.device = "cpu") -> nn.Module:
    """Rebuild the model of a loaded checkpoint from its config and load its weights (eval mode).

    Validates ``ckpt`` first (:func:`validate_checkpoint`); raises :class:`CheckpointError`."""
    validate_checkpoint(ckpt)
    model = build_model(ckpt["model_name"], **ckpt["config"]["model"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except Exception as exc:  # e.g. a tensor of a dtype that cannot be copied into the parameter
        raise CheckpointError(f"checkpoint weights do not fit model {ckpt['model_name']!r}: {one_line(exc)}") from exc
    return model.to(device).eval()
