"""Training: layered run configs, checkpoints and the training loop behind ``train.py``."""

from hcdrnn.train.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    build_from_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from hcdrnn.train.config import TrainConfig, load_toml, resolve_config, write_config
from hcdrnn.train.loop import evaluate, prepare_array, run_training, train_epoch
from hcdrnn.train.sweep import expand_trials, load_sweep, run_sweep
from hcdrnn.train.trainer import Trainer, make_trainer, uses_dead_zone
from hcdrnn.train.windows import trajectory_windows

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "TrainConfig",
    "Trainer",
    "build_from_checkpoint",
    "evaluate",
    "expand_trials",
    "load_checkpoint",
    "load_sweep",
    "load_toml",
    "make_trainer",
    "prepare_array",
    "resolve_config",
    "run_sweep",
    "run_training",
    "save_checkpoint",
    "train_epoch",
    "trajectory_windows",
    "uses_dead_zone",
    "write_config",
]
