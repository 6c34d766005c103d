"""Hyperparameter sweeps: many training runs from one file, locally or on a Ray cluster.

    python train.py --sweep configs/sweeps/table1.toml [--backend local|ray] [--ray-address ADDR]
                    [--max-concurrent N] [--data data/stewart.h5] [--out sweeps/NAME]

A sweep file is a run config (``model_name``, ``[model]``, ``[train]`` as in ``configs/*.toml``, or
``base = "configs/hcdrnn.toml"`` with optional ``[model]``/``[train]`` overrides on top) plus::

    [sweep]
    method = "grid"          # or "random" (then samples = N, and optionally seed = K for the draw)
    seeds = [0, 1, 2]        # every parameter set is trained once per seed (train.seed)
    [sweep.parameters]
    "model.member_options.hidden" = [7, 27, 43]      # grid: every combination; random: a uniform choice
    "train.lr_out" = { low = 1e-3, high = 1e-1, log = true }   # random only: uniform (log-uniform)
                                                               # in [low, high]; integers if both are ints

Keys are dotted config paths: ``model.<PredictorArrayConfig field>``,
``model.member_options.<member config field>`` or ``train.<TrainConfig field>`` (``train.seed`` is
set by ``seeds``). Everything is validated before any training starts: the sweep table, the keys,
and the resolved config of every trial (:func:`~hcdrnn.train.resolve_config`, and ``train.epochs
>= 1`` as for a single run).

**Outputs** (``OUT``, default ``sweeps/<file stem>``): ``trials/<id>/`` per trial (``config.json``,
``last.pt``, ``best.pt`` from :func:`~hcdrnn.train.run_training`, and ``metrics.json``, the trial's
done marker, written last), ``runs/<id>`` its TensorBoard run, ``sweep.json`` (the expanded trials)
and ``summary.csv`` + ``summary.md``, ranked by the final test MSE (atomic writes). A trial's id is
its parameter values and seed, e.g. ``hidden=27_seed1``, so it is stable across runs of the file.

**Resume.** Running the same command again skips every finished trial (``metrics.json`` of the same
config and dataset, and a ``best.pt`` that loads); a trial killed half-way continues from its
``last.pt`` (exactly, as ``train.py --resume``), or starts again if that does not load or belongs to
another config. A trial that fails is retried once and then reported in the summary with status
``failed: <error>``; it never stops the others (:func:`hcdrnn.parallel.run_tasks`).

**Why the local backend does not stack trials into one batched model.** Trials of the same shape
that differ only in seed could in principle run as one computation (the member stack is already
``G = H_p·6`` networks in one einsum; ``S`` trials would be ``S·G`` groups). It is not done because
equality with one-at-a-time training would need, besides the stacked member: (1) a cascade whose
levels run ``S`` trials' own predictions side by side (``PredictorArray.cascade`` slices one
contiguous block of ``n_outputs`` groups per level and feeds one set of predicted poses forward, so
it needs a re-layout ``g = k·S·n_out + s·n_out + j`` and per-trial ``ỹ`` histories — a second
cascade outside ``hcdrnn.models``); (2) per-trial data order: with ``shuffle`` each seed visits the
chunks in its own order, and when an epoch has more chunks than ``streams`` the order changes the
online updates, so inputs become ``(S, B, T, …)`` with per-trial valid lengths; (3) per-trial
:class:`~hcdrnn.optim.ChaosAnnealer` state (``ē(0)`` and ``a``) and dead zones, split back into each
trial's optimizer ``state_dict`` for its checkpoints; (4) a second training loop that writes S
checkpoint sets, S TensorBoard runs, divergence checks and exact resume — i.e. a re-implementation
of :func:`~hcdrnn.train.run_training` that would have to be kept in step with it. With the chaotic
logistic map (ζ = 4) even a summation-order difference in the batch mean grows, so "equal to float
tolerance" must be checked over whole runs, not one step. Trials therefore run as separate
:func:`~hcdrnn.train.run_training` calls in a spawn process pool (one torch thread each).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import random
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hcdrnn.errors import ConfigError, HcdrnnError
from hcdrnn.fileio import read_toml
from hcdrnn.models import list_models
from hcdrnn.models.registry import get_model_config_class, get_model_defaults
from hcdrnn.parallel import limit_threads
from hcdrnn.train.config import TrainConfig, check_epochs, load_toml, resolve_config

__all__ = ["SWEEP_KEYS", "SweepSpec", "Trial", "expand_trials", "finished_row", "load_sweep", "run_sweep", "run_trial"]

SWEEP_KEYS = ("method", "samples", "seed", "seeds", "parameters")
TOP_KEYS = {"model_name": str, "base": str, "model": dict, "train": dict, "sweep": dict}
METHODS = ("grid", "random")
DONE_FILE = "metrics.json"
STATUS_DONE = "done"


@dataclass
class SweepSpec:
    """A parsed, checked sweep file."""

    path: Path
    model_name: str
    base: dict[str, dict[str, Any]]  # {"model": {...}, "train": {...}} before the swept values
    method: str = "grid"
    samples: int | None = None
    seed: int = 0  # of the random draw
    seeds: list[int] = field(default_factory=lambda: [0])
    parameters: dict[str, Any] = field(default_factory=dict)  # dotted key -> list, or {low, high, log}


@dataclass
class Trial:
    """One training run of a sweep."""

    id: str
    params: dict[str, Any]  # dotted key -> value (without the seed)
    seed: int
    config: dict[str, Any]  # resolve_config output


# ------------------------------------------------------------------------------------------ parsing
def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, dict values (e.g. member_options) merged one level down."""
    out = dict(base)
    for k, v in over.items():
        out[k] = {**out[k], **v} if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _base_path(value: str, sweep_path: Path) -> Path:
    p = Path(value)
    if not p.is_absolute() and not p.exists() and (sweep_path.parent / p).exists():
        p = sweep_path.parent / p  # relative to the current directory first, then to the sweep file
    return p


def load_sweep(path: str | os.PathLike) -> SweepSpec:
    """Read and check a sweep file (see the module docstring); raises :class:`ConfigError`."""
    path = Path(path)
    data = read_toml(path, "sweep file", TOP_KEYS)
    where = f"in {str(path)!r}"
    base: dict[str, Any] = {"model": {}, "train": {}}
    model_name = None
    if "base" in data:
        base_cfg = load_toml(_base_path(data["base"], path))
        model_name = base_cfg.pop("model_name", None)
        base = base_cfg
    for sec in ("model", "train"):
        base[sec] = _merge(base[sec], data.get(sec, {}))
    model_name = data.get("model_name", model_name)
    if not isinstance(model_name, str):
        raise ConfigError(f"model_name (or a base config naming it) is required {where}; one of {list_models(kind='array')}")
    if model_name not in list_models(kind="array"):
        raise ConfigError(f"unknown model {model_name!r} {where}; sweeps train the array models: {list_models(kind='array')}")
    sweep = data.get("sweep")
    if not isinstance(sweep, dict):
        raise ConfigError(f"a [sweep] table is required {where}")
    unknown = sorted(set(sweep) - set(SWEEP_KEYS))
    if unknown:
        raise ConfigError(f"unknown keys {unknown} in [sweep] {where}; valid keys: {list(SWEEP_KEYS)}")
    method = sweep.get("method", "grid")
    if method not in METHODS:
        raise ConfigError(f"[sweep] method must be one of {list(METHODS)} {where}, got {method!r}")
    samples = sweep.get("samples")
    if method == "random":
        if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
            raise ConfigError(f"[sweep] method = 'random' needs samples = a positive integer {where}, got {samples!r}")
    elif samples is not None:
        raise ConfigError(f"[sweep] samples is only for method = 'random' {where}")
    draw_seed = sweep.get("seed", 0)
    if not isinstance(draw_seed, int) or isinstance(draw_seed, bool):
        raise ConfigError(f"[sweep] seed must be an integer {where}, got {draw_seed!r}")
    seeds = sweep.get("seeds", [base["train"].get("seed", 0)])
    if (not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds)
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)):
        raise ConfigError(f"[sweep] seeds must be a non-empty list of distinct integers {where}, got {seeds!r}")
    params = sweep.get("parameters", {})
    if not isinstance(params, dict):
        raise ConfigError(f"[sweep.parameters] {where} must be a table of dotted keys")
    spec = SweepSpec(path, model_name, base, method, samples, draw_seed, list(seeds), dict(params))
    for key, values in params.items():
        _check_key(spec, key)
        _check_values(spec, key, values)
    return spec


def _member_name(spec: SweepSpec) -> str | None:
    if "model.member" in spec.parameters:
        return None  # swept: each trial's resolve_config checks its member options
    default = get_model_defaults(spec.model_name).get("member") or getattr(get_model_config_class(spec.model_name)(), "member", None)
    return spec.base["model"].get("member", default)


def _check_key(spec: SweepSpec, key: str) -> None:
    """A dotted key must name a config field (unknown keys are refused by name)."""
    parts = key.split(".")
    where = f"[sweep.parameters] key {key!r} in {str(spec.path)!r}"
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    model_fields = {f.name for f in dataclasses.fields(get_model_config_class(spec.model_name))}
    if parts[0] == "train" and len(parts) == 2:
        if parts[1] == "seed":
            raise ConfigError(f"{where}: the seed is swept by [sweep] seeds = [...]")
        if parts[1] not in train_fields:
            raise ConfigError(f"unknown {where}; [train] keys: {sorted(train_fields)}")
        return
    if parts[0] == "model" and len(parts) == 2:
        if parts[1] not in model_fields:
            raise ConfigError(f"unknown {where}; [model] keys of {spec.model_name!r}: {sorted(model_fields)}")
        return
    if parts[0] == "model" and len(parts) == 3 and parts[1] == "member_options":
        member = _member_name(spec)
        if member not in list_models(kind="network"):  # swept or invalid: resolve_config judges each trial
            return
        valid = {f.name for f in dataclasses.fields(get_model_config_class(member))} - {"groups", "n_inputs"}
        if parts[2] not in valid:
            raise ConfigError(f"unknown {where}; member {member!r} options: {sorted(valid)}")
        return
    raise ConfigError(
        f"unknown {where}; keys are 'model.<field>', 'model.member_options.<field>' or 'train.<field>'"
    )


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_values(spec: SweepSpec, key: str, values: Any) -> None:
    where = f"[sweep.parameters] {key!r} in {str(spec.path)!r}"
    if isinstance(values, list):
        if not values:
            raise ConfigError(f"{where}: the list of values is empty")
        return
    if isinstance(values, dict):
        if spec.method != "random":
            raise ConfigError(f"{where}: a {{low, high}} range needs method = 'random'; a grid takes a list")
        unknown = sorted(set(values) - {"low", "high", "log"})
        if unknown or "low" not in values or "high" not in values:
            raise ConfigError(f"{where}: a range is {{low = .., high = .., log = true|false}}, got {values!r}")
        lo, hi, log = values["low"], values["high"], values.get("log", False)
        if not (_is_number(lo) and _is_number(hi) and lo <= hi) or not isinstance(log, bool):
            raise ConfigError(f"{where}: needs numbers low <= high and a boolean log, got {values!r}")
        if log and lo <= 0:
            raise ConfigError(f"{where}: log = true needs low > 0, got {lo!r}")
        return
    raise ConfigError(f"{where}: give a list of values (or {{low, high, log}} for method = 'random'), got {values!r}")


# ---------------------------------------------------------------------------------------- trials
def _draw(values: Any, rng: random.Random) -> Any:
    if isinstance(values, list):
        return values[rng.randrange(len(values))]
    lo, hi, log = values["low"], values["high"], values.get("log", False)
    integer = isinstance(lo, int) and isinstance(hi, int)
    if log:
        x = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        return min(max(round(x), lo), hi) if integer else x
    return rng.randint(lo, hi) if integer else rng.uniform(lo, hi)


def _param_sets(spec: SweepSpec) -> list[dict[str, Any]]:
    keys = list(spec.parameters)
    if spec.method == "grid":
        return [dict(zip(keys, combo)) for combo in itertools.product(*(spec.parameters[k] for k in keys))]
    rng = random.Random(spec.seed)
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    for _ in range(100 * spec.samples):  # distinct draws; a small discrete space may have fewer
        if len(out) == spec.samples:
            break
        p = {k: _draw(spec.parameters[k], rng) for k in keys}
        tag = json.dumps(p, sort_keys=True)
        if tag not in seen:
            seen.add(tag)
            out.append(p)
    return out


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        s = f"{v:.4g}"
    elif isinstance(v, (dict, list)):
        s = json.dumps(v, sort_keys=True, separators=(",", ":"))
    else:
        s = str(v)
    out = re.sub(r"[^A-Za-z0-9.+-]+", "-", s)
    # strip the separators the substitution left at the ends, not a value's own sign (-1 is not 1)
    out = out if s.startswith("-") else out.lstrip("-")
    return (out if s.endswith("-") else out.rstrip("-")) or "x"


def _short_names(keys: list[str]) -> dict[str, str]:
    """The last dotted part of each key, or the whole key where two keys share it."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (s if last.count(s) == 1 else k) for k, s in zip(keys, last)}


def trial_id(params: dict[str, Any], seed: int, names: dict[str, str]) -> str:
    """A stable, file-name-safe id: ``hidden=27_epochs=8_seed1`` (long ids end in a hash)."""
    parts = [f"{names[k]}={_fmt_value(v)}" for k, v in params.items()]
    tid = "_".join([*parts, f"seed{seed}"])
    if len(tid) > 120:
        digest = hashlib.sha1(json.dumps([params, seed], sort_keys=True, default=str).encode()).hexdigest()[:10]
        tid = f"{tid[:100]}_{digest}"
    return tid


def _apply(base: dict[str, dict[str, Any]], params: dict[str, Any], seed: int) -> dict[str, dict[str, Any]]:
    cfg = {"model": json.loads(json.dumps(base["model"])), "train": dict(base["train"])}
    for key, value in params.items():
        parts = key.split(".")
        node = cfg
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    cfg["train"]["seed"] = seed
    return cfg


def expand_trials(spec: SweepSpec) -> list[Trial]:
    """Every trial of the sweep, parameter sets in file order times seeds; each config resolved and
    validated, at least one epoch included (:class:`ConfigError` naming the trial on the first invalid one)."""
    names = _short_names(list(spec.parameters))
    trials, ids = [], set()
    for params in _param_sets(spec):
        for seed in spec.seeds:
            tid = trial_id(params, seed, names)
            if tid in ids:  # e.g. two floats equal to 4 digits
                tid = f"{tid}_{hashlib.sha1(json.dumps([params, seed], sort_keys=True).encode()).hexdigest()[:8]}"
            ids.add(tid)
            try:
                config = resolve_config(spec.model_name, _apply(spec.base, params, seed))
                check_epochs(config, "train.epochs")
            except ConfigError as exc:
                raise ConfigError(f"sweep {str(spec.path)!r}, trial {tid}: {exc}") from None
            trials.append(Trial(tid, params, seed, config))
    return trials


# ------------------------------------------------------------------------------- one trial (worker)
_DATASETS: dict[tuple[str, float], Any] = {}  # per worker process: path, mtime -> Dataset


def _dataset(path: str):
    from hcdrnn.data import load_dataset

    key = (path, os.path.getmtime(path))
    if key not in _DATASETS:
        _DATASETS.clear()
        _DATASETS[key] = load_dataset(path)
    return _DATASETS[key]


def _json_safe(x: Any) -> Any:
    return x if isinstance(x, (int, float, str, bool)) or x is None else str(x)


def _same_but_epochs(a: dict[str, Any], b: dict[str, Any]) -> bool:
    strip = lambda c: {**c, "train": {k: v for k, v in c["train"].items() if k != "epochs"}}
    return strip(a) == strip(b)


def _resume_point(trial_dir: Path, config: dict[str, Any], fingerprint: str) -> dict[str, Any] | None:
    """``last.pt`` if it loads, belongs to this config (epochs may have grown) and dataset; else None."""
    from hcdrnn.train.checkpoint import load_checkpoint

    last = trial_dir / "last.pt"
    if not last.is_file():
        return None
    try:
        ckpt = load_checkpoint(last)
    except HcdrnnError:
        return None
    if (ckpt["dataset_fingerprint"] != fingerprint or not _same_but_epochs(ckpt["config"], config)
            or int(ckpt["epoch"]) > config["train"]["epochs"]):
        return None
    return ckpt


def run_trial(payload: dict[str, Any]) -> dict[str, Any]:
    """Train one trial (a :func:`hcdrnn.parallel.run_tasks` task); returns its summary row and
    writes ``metrics.json`` (the done marker) into its run directory last."""
    from hcdrnn.models import build_model
    from hcdrnn.output import write_text
    from hcdrnn.train.checkpoint import load_checkpoint
    from hcdrnn.train.config import write_config
    from hcdrnn.train.loop import run_training

    limit_threads(1)  # torch and NumPy's BLAS: many small ops, one thread is faster
    t0 = time.perf_counter()
    config, trial_dir, logdir = payload["config"], Path(payload["trial_dir"]), Path(payload["logdir"])
    dataset = _dataset(payload["data"])
    fingerprint = dataset.fingerprint()
    (trial_dir / DONE_FILE).unlink(missing_ok=True)
    resume = _resume_point(trial_dir, config, fingerprint)
    if resume is None:  # a fresh start: nothing of an earlier attempt may mix in
        for name in ("last.pt", "best.pt"):
            (trial_dir / name).unlink(missing_ok=True)
        shutil.rmtree(logdir, ignore_errors=True)
    write_config(config, trial_dir)
    metrics = run_training(config, dataset, trial_dir, logdir, resume=resume, progress=False)
    history = load_checkpoint(trial_dir / "last.pt")["metrics"].get("history", [])  # all epochs, resumed ones too
    train_seconds = sum(h.get("epoch_seconds") or 0.0 for h in history)
    n_params = sum(p.numel() for p in build_model(config["model_name"], **config["model"]).parameters())
    row = {
        "id": payload["id"],
        "status": STATUS_DONE,
        **{k: _json_safe(v) for k, v in payload["params"].items()},
        "seed": config["train"]["seed"],
        "epochs": metrics.get("epoch"),
        "train_mse": metrics.get("train_mse"),
        "val_mse": metrics.get("val_mse"),
        "test_mse": metrics.get("test_mse"),
        "best_val_mse": metrics.get("best_val_mse"),
        "best_test_mse": metrics.get("best_test_mse"),
        "train_seconds": train_seconds,
        "wall_seconds": time.perf_counter() - t0,
        "resumed_from_epoch": None if resume is None else int(resume["epoch"]),
        "n_params": n_params,
    }
    marker = {"row": row, "config": config, "dataset_fingerprint": fingerprint}
    write_text(trial_dir / DONE_FILE, json.dumps(marker, indent=2, sort_keys=True) + "\n")
    return row


def finished_row(trial: Trial, trial_dir: Path, fingerprint: str) -> dict[str, Any] | None:
    """The stored summary row of a finished trial (same config and dataset, ``best.pt`` loads), else None."""
    from hcdrnn.train.checkpoint import load_checkpoint

    try:
        marker = json.loads((trial_dir / DONE_FILE).read_text())
        if marker["config"] != trial.config or marker["dataset_fingerprint"] != fingerprint:
            return None
        if load_checkpoint(trial_dir / "best.pt")["config"] != trial.config:
            return None
        row = marker["row"]
    except (OSError, ValueError, KeyError, TypeError, HcdrnnError):
        return None
    return row if row.get("status") == STATUS_DONE else None


# ---------------------------------------------------------------------------------------- driver
def _summary(trials: list[Trial], rows: dict[str, dict[str, Any]]):
    import pandas as pd

    frame = pd.DataFrame([rows[t.id] for t in trials])
    done = frame["status"] == STATUS_DONE
    # ranked on validation (the training MSE where a trial has none), never on test
    score = frame["val_mse"].where(frame["val_mse"].notna(), frame["train_mse"]) if "val_mse" in frame else None
    frame["_failed"] = ~done
    frame["_score"] = score if score is not None else math.nan
    frame = frame.sort_values(["_failed", "_score"], kind="stable", na_position="last")
    frame = frame.drop(columns=["_failed", "_score"]).reset_index(drop=True)
    frame.index = pd.RangeIndex(1, len(frame) + 1, name="rank")
    return frame


def run_sweep(
    sweep_file: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike | None = None, *,
    backend: str = "local", max_concurrent: int | None = None, ray_address: str | None = None,
    retries: int = 1, progress: bool = True,
):
    """Run (or resume) the sweep of ``sweep_file`` on the dataset ``data``; returns the summary
    DataFrame (ranked by test MSE, failed trials last) also written to ``OUT/summary.{csv,md}``.

    Raises
    ------
    ConfigError, DatasetError
        For a bad sweep file or any invalid trial config (before anything trains), or a bad dataset.
        Failed trials are not raised: their rows say ``failed: <error>``.
    """
    from hcdrnn.data import load_dataset
    from hcdrnn.output import write_table, write_text
    from hcdrnn.parallel import run_tasks

    spec = load_sweep(sweep_file)
    trials = expand_trials(spec)
    if not trials:
        raise ConfigError(f"sweep {str(spec.path)!r} has no trials")
    out = Path(out) if out is not None else Path("sweeps") / spec.path.stem
    out = out.resolve()
    data_path = str(Path(data).resolve())
    fingerprint = load_dataset(data_path).fingerprint()  # a bad dataset fails here, before any trial
    write_text(out / "sweep.json", json.dumps({
        "sweep_file": str(spec.path), "model_name": spec.model_name, "method": spec.method, "data": data_path,
        "dataset_fingerprint": fingerprint,
        "trials": [{"id": t.id, "params": t.params, "seed": t.seed, "config": t.config} for t in trials],
    }, indent=2, sort_keys=True, default=str) + "\n")

    rows: dict[str, dict[str, Any]] = {}
    pending: dict[str, dict[str, Any]] = {}
    for t in trials:
        trial_dir = out / "trials" / t.id
        row = finished_row(t, trial_dir, fingerprint)
        if row is not None:
            rows[t.id] = row
        else:
            pending[t.id] = {"id": t.id, "params": t.params, "config": t.config, "data": data_path,
                             "trial_dir": str(trial_dir), "logdir": str(out / "runs" / t.id)}
    if progress and rows:
        print(f"sweep: {len(rows)} of {len(trials)} trials already finished, {len(pending)} to run")
    outcomes = run_tasks(run_trial, pending, backend=backend, max_concurrent=max_concurrent,
                         ray_address=ray_address, retries=retries, progress=progress, desc="sweep")
    for t in trials:
        o = outcomes.get(t.id)
        if o is None:
            continue
        if o.ok:
            rows[t.id] = o.value
        else:
            rows[t.id] = {"id": t.id, "status": f"failed: {o.error}", **{k: _json_safe(v) for k, v in t.params.items()},
                          "seed": t.seed, "attempts": o.attempts}
            if o.traceback:
                write_text(out / "trials" / t.id / "error.txt", o.traceback)
    summary = _summary(trials, rows)
    failed = int((summary["status"] != STATUS_DONE).sum())
    notes = [f"{len(trials)} trials of {spec.path} ({spec.method}), {failed} failed; data {data_path}",
             "MSE in normalised pose units, final epoch (best_*: the epoch best.pt holds, chosen on validation)",
             "run directories: trials/<id>/, TensorBoard: runs/<id>"]
    write_table(out, "summary", summary, f"Sweep {spec.path.stem}: ranked by validation MSE", notes)
    return summary
