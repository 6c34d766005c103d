"""Layered run configuration: model defaults ← TOML file ← CLI flags (STYLE.md, timm's two-stage parse).

A TOML file may hold two sections, ``[model]`` (keyword arguments of
:func:`~hcdrnn.models.build_model`) and ``[train]`` (fields of :class:`TrainConfig`); any other
section or key is a :class:`~hcdrnn.errors.ConfigError`. The resolved config is plain data::

    {"model_name": "predictor_array", "model": {...full model config...}, "train": {...}}
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from hcdrnn.errors import ConfigError
from hcdrnn.fileio import read_toml, write_text
from hcdrnn.models import build_model, list_models
from hcdrnn.models.registry import ModelConfig

__all__ = ["TrainConfig", "check_epochs", "load_toml", "resolve_config", "write_config"]


@dataclass(kw_only=True)
class TrainConfig(ModelConfig):
    """Training hyperparameters (type-checked like the model configs)."""

    epochs: int = 10
    seed: int = 0
    device: Literal["cpu", "cuda"] = "cpu"
    # dead-zone rates (DRNN/HCDRNN members); the paper's μ = 0.01 and μ_Δ, Δ(0) of docs/paper.md §3
    lr_out: float = 0.01
    lr_in: float = 0.01
    lr_ctx: float = 0.01
    lr_delta: float = 1e-6
    delta_init: float = 1e-4
    teacher_forcing: bool = False  # feed level k the true poses instead of the cascade's predictions
    # chaos annealer, eq. (3) (HCDRNN members only)
    mu_max: float = 4.0
    mu_0: float = 0.0
    t_a: float = 0.07
    eps: float = 0.01
    # annealing budget: after epoch e, β >= e / anneal_epochs, so a reaches its end state (0) by this
    # epoch whatever the error does; 0 = eq. (3) on the error alone (a stays near mu_max when the
    # error has a floor)
    anneal_epochs: int = 0
    # Adam (MLP/GRU members): one step per trajectory, loss = MSE in network units
    lr: float = 1e-3
    # Tikhonov term of the skip fit (arrays with skip=True), on the normalised Gram matrix; the
    # lag-difference directions have eigenvalues down to ~2e-11 (four pose lags): 1e-6 suppressed them
    ridge: float = 1e-13
    shuffle: bool = True  # visit training trajectories (chunks) in a seeded random order each epoch
    # independent streams trained as one batch: trajectories are cut into contiguous chunks (each from a
    # fresh recurrent state, with the real n_y/n_u history) and every dead-zone step updates all networks
    # from the mini-batch of <= streams chunks (Adam: one step per mini-batch of <= streams chunks);
    # 1 = the online rule, one trajectory at a time (one Adam step per trajectory)
    streams: int = 32
    # windows per chunk (streams > 1); 0 = auto: dead-zone members the shortest chunks that fit the
    # training set into <= streams streams, Adam members 64
    chunk: int = 0
    # divergence guard: training stops (DivergenceError) when any trainable weight exceeds this in
    # magnitude, or any loss, weight or MSE is NaN/inf; trained zoo weights stay below ~20; inf disables
    max_abs_weight: float = 1e4
    # model selection: this fraction of the training trajectories (whole trajectories, chosen by
    # hcdrnn.data.split_validation with validation_seed) is held out; best.pt is the epoch with the
    # lowest validation MSE (the training MSE when there is no validation trajectory); the test split
    # is only reported
    validation: float = 0.2
    validation_seed: int = 0
    # early stopping: stop after this many epochs without a new best validation MSE (0 = never)
    patience: int = 0
    # the array as prepared (fitted normalisation and skip term, before any epoch) is the first
    # candidate for best.pt (epoch 0), so training must beat it on validation to replace it
    select_initial: bool = True
    # run each time step (dead-zone members: cascade, errors and update; autograd members and every
    # evaluation: the cascade) as one torch.compile-d function: the same rules, weights equal to
    # rounding; pays a compile of tens of seconds per process, so it helps long runs only
    # (docs/models.md "Training speed"; bench/bench_train.py measures both)
    compile: bool = False
    # dead-zone members: run each training epoch as explicit NumPy (hcdrnn.optim.array_numpy), the
    # same rules with the constants prepared once, weights equal to the eager ones to rounding; about
    # 10x the eager updates/s at streams = 1 and 3x at 32 on the control array, no compile
    # (bench/bench_train.py); compile = true takes precedence (its compiled dead-zone step)
    numpy_dead_zone: bool = True
    # DRNN/HCDRNN members: run every evaluation (of all splits, per epoch and before epoch 1) as
    # explicit NumPy (hcdrnn.optim.array_numpy.numpy_predict), predictions and MSE tables equal to the
    # torch cascade's to float32 rounding; compile = true takes precedence
    numpy_eval: bool = True

    def validate(self) -> None:
        if self.epochs < 0:
            raise ConfigError(f"TrainConfig.epochs must be >= 0, got {self.epochs}")
        if self.streams < 1:
            raise ConfigError(f"TrainConfig.streams must be >= 1, got {self.streams}")
        if self.chunk < 0:
            raise ConfigError(f"TrainConfig.chunk must be >= 0 (0 = auto), got {self.chunk}")
        if not 0.0 <= self.validation < 1.0:
            raise ConfigError(f"TrainConfig.validation must be a fraction in [0, 1), got {self.validation}")
        if self.anneal_epochs < 0:
            raise ConfigError(f"TrainConfig.anneal_epochs must be >= 0 (0 = eq. 3 alone), got {self.anneal_epochs}")
        if self.patience < 0:
            raise ConfigError(f"TrainConfig.patience must be >= 0 (0 = no early stopping), got {self.patience}")
        if not self.max_abs_weight > 0.0:
            raise ConfigError(f"TrainConfig.max_abs_weight must be > 0 (inf disables the check), got {self.max_abs_weight}")
        for name in ("lr_out", "lr_in", "lr_ctx", "lr_delta", "delta_init", "lr", "ridge", "t_a", "eps"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")


SECTIONS = ("model", "train")


def load_toml(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Read a run config file; returns ``{"model": {...}, "train": {...}}`` (missing sections empty),
    plus ``"model_name"`` when the file names its model at the top level."""
    data = read_toml(path, "config file", {"model_name": str, **dict.fromkeys(SECTIONS, dict)})
    out = {sec: dict(data.get(sec, {})) for sec in SECTIONS}
    return out if "model_name" not in data else {**out, "model_name": data["model_name"]}


def resolve_config(
    model_name: str, file_cfg: dict[str, dict[str, Any]] | None = None, cli_train: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Merge model defaults ← file ← CLI; validate by building the configs; return plain data.

    Parameters
    ----------
    model_name
        An array model of the registry (``list_models(kind="array")``).
    file_cfg
        ``load_toml`` output (or None).
    cli_train
        TrainConfig overrides from CLI flags; None values are ignored.
    """
    arrays = list_models(kind="array")
    if model_name not in arrays:
        raise ConfigError(f"unknown model {model_name!r}; train.py trains the array models: {arrays} "
                          f"(--model also takes a member network: {list_models(kind='network')})")
    file_cfg = file_cfg or {"model": {}, "train": {}}
    model = build_model(model_name, **file_cfg.get("model", {}))  # raises for unknown keys / bad values
    train_kw = {**file_cfg.get("train", {}), **{k: v for k, v in (cli_train or {}).items() if v is not None}}
    valid = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(train_kw) - valid)
    if unknown:
        raise ConfigError(f"unknown config keys {unknown} in [train]; valid keys: {sorted(valid)}")
    train = TrainConfig(**train_kw)
    return {"model_name": model_name, "model": model.config.to_dict(), "train": train.to_dict()}


def check_epochs(config: dict[str, Any], name: str = "--epochs (or [train] epochs)") -> None:
    """A run must train at least one epoch: :class:`ConfigError` naming ``name`` for the resolved
    ``config``'s ``epochs = 0`` (``TrainConfig`` itself refuses negative and non-integer ones)."""
    epochs = config["train"]["epochs"]
    if epochs < 1:
        raise ConfigError(f"{name} must be >= 1: {epochs} epochs train nothing")


def write_config(config: dict[str, Any], out_dir: str | os.PathLike) -> Path:
    """Write the resolved config as ``config.json`` into ``out_dir`` (created); returns the path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return write_text(out / "config.json", json.dumps(config, indent=2, sort_keys=True) + "\n")
