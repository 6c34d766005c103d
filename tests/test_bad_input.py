"""Every bad input of docs/errors.md, fed to its command line: exit status 2 and one line on stderr
naming what is wrong and where, never a traceback; the library raises the typed exception with the
same message.

Each CLI's ``main(argv)`` runs in-process (a bad command line raises ``SystemExit(2)`` from argparse);
a few real subprocesses prove that nothing else reaches the terminal. The fixtures are tiny: a
two-trajectory dataset of 0.5 s and a checkpoint trained on it for one epoch.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch

import evaluate
import train
from hcdrnn.control.registry import check_controllers
from hcdrnn.data import GeneratorConfig, generate_dataset, load_dataset, save_dataset
from hcdrnn.data import __main__ as data_cli
from hcdrnn.errors import (
    ConfigError,
    DatasetError,
    HcdrnnError,
    WorkspaceError,
    one_line,
)
from hcdrnn.plant.params import default_params
from hcdrnn.train import load_checkpoint, load_toml, resolve_config
from hcdrnn.train.checkpoint import CheckpointError, check_resumable
from hcdrnn.train.sweep import expand_trials, load_sweep

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "errors.md"


def _bench(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


CLIS: dict[str, Callable[[list[str]], int]] = {
    "data": data_cli.main,
    "train": train.main,
    "evaluate": evaluate.main,
    "bench_plant": _bench("bench_plant").main,
    "bench_train": _bench("bench_train").main,
    "bench_closed_loop": _bench("bench_closed_loop").main,
    "dataset_consistency": _bench("dataset_consistency").main,
}


# ---------------------------------------------------------------------------------------- fixtures
def _edit_h5(src: Path, dst: Path, edit) -> None:
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        edit(f, f["trajectories"][next(iter(f["trajectories"]))])


def _swap(g, key, data):
    del g[key]
    g[key] = data


def _edit_csv(src: Path, dst: Path, edit) -> None:
    lines = src.read_text().split("\n")
    dst.write_text("\n".join(edit(lines)))


def _csv_cell(row: int, column: str, value: str):
    def edit(lines):
        col = lines[1].split(",").index(column)
        cells = lines[row + 2].split(",")
        cells[col] = value
        lines[row + 2] = ",".join(cells)
        return lines

    return edit


def _csv_meta(**changes):
    def edit(lines):
        meta = json.loads(lines[0][len("# hcdrnn ") :])
        meta.update(changes)
        return [f"# hcdrnn {json.dumps(meta)}", *lines[1:]]

    return edit


def _variant(ckpt: dict, path: Path, **changes) -> None:
    out = dict(ckpt)
    for key, value in changes.items():
        if value is None:
            del out[key]
        else:
            out[key] = value
    torch.save(out, path)


def _zoo(root: Path, name: str, checkpoint: Path) -> None:
    (root / name / "hcdrnn").mkdir(parents=True)
    shutil.copy(checkpoint, root / name / "hcdrnn" / "best.pt")


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> Path:
    """A directory of tiny good and bad files, built once."""
    d = tmp_path_factory.mktemp("bad_input")
    ds = generate_dataset(None, GeneratorConfig(trajectories=2, duration=0.5, paper_paths=False), progress=False)
    save_dataset(ds, d / "tiny.h5")
    save_dataset(ds, d / "tiny.csv")
    assert train.main(["--data", str(d / "tiny.h5"), "--model", "predictor_array", "--epochs", "1",
                       "--out", str(d / "run"), "--logdir", str(d / "run" / "tb"), "--no-progress"]) == 0
    ckpt_file = d / "run" / "best.pt"
    ckpt = torch.load(ckpt_file, weights_only=True)
    rng = np.random.default_rng(0)

    # datasets
    (d / "a_directory").mkdir()
    (d / "junk.bin").write_bytes(rng.bytes(2048))
    (d / "junk.h5").write_bytes(rng.bytes(2048))
    h5 = (d / "tiny.h5").read_bytes()
    (d / "truncated.h5").write_bytes(h5[: len(h5) // 2])
    with h5py.File(d / "tiny.h5", "r") as f:
        offset = f["trajectories/excitation_000/pose"].id.get_chunk_info(0).byte_offset
    flipped = bytearray(h5)
    flipped[offset + 17] ^= 0x10
    (d / "flipped.h5").write_bytes(bytes(flipped))
    _edit_h5(d / "tiny.h5", d / "nan.h5", lambda f, g: g["pose"].__setitem__((3, 1), np.nan))
    _edit_h5(d / "tiny.h5", d / "inf.h5", lambda f, g: g["forces"].__setitem__((0, 0), np.inf))
    _edit_h5(d / "tiny.h5", d / "shape.h5", lambda f, g: _swap(g, "forces", np.zeros((51, 5))))
    _edit_h5(d / "tiny.h5", d / "rows.h5", lambda f, g: _swap(g, "pose_dot", np.zeros((50, 6))))
    _edit_h5(d / "tiny.h5", d / "strings.h5", lambda f, g: _swap(g, "pose_ddot", np.full((51, 6), b"a")))
    _edit_h5(d / "tiny.h5", d / "no_pose_ref.h5", lambda f, g: g.__delitem__("pose_ref"))
    _edit_h5(d / "tiny.h5", d / "v2.h5", lambda f, g: f.attrs.__setitem__("format_version", 2))
    _edit_h5(d / "tiny.h5", d / "dt0.h5", lambda f, g: f.attrs.__setitem__("dt", 0.0))
    _edit_h5(d / "tiny.h5", d / "bad_plant.h5", lambda f, g: f.attrs.__setitem__("plant", '{"mass": 1}'))
    csv = (d / "tiny.csv").read_text()
    (d / "truncated.csv").write_text(csv[: len(csv) // 2])
    _edit_csv(d / "tiny.csv", d / "cell.csv", _csv_cell(3, "t", "abc"))
    _edit_csv(d / "tiny.csv", d / "inf.csv", _csv_cell(4, "F2", "inf"))
    _edit_csv(d / "tiny.csv", d / "garbage.csv", lambda ls: ls[:5] + ["this is garbage"] + ls[5:])
    _edit_csv(d / "tiny.csv", d / "v2.csv", _csv_meta(format_version=2))
    _edit_csv(d / "tiny.csv", d / "dtneg.csv", _csv_meta(dt=-0.01))
    short = load_dataset(d / "tiny.h5")
    for rec in short.trajectories.values():
        for key in ("t", "pose", "pose_dot", "pose_ddot", "forces", "pose_ref"):
            setattr(rec, key, getattr(rec, key)[:4])
        rec.extras = {k: v[:4] for k, v in rec.extras.items()}
    save_dataset(short, d / "short.h5")

    # plant files
    plant = default_params().to_dict()
    (d / "plant_syntax.json").write_text("{oops")
    (d / "plant_key.json").write_text(json.dumps(plant | {"zzz": 1}))
    (d / "plant_value.json").write_text(json.dumps(plant | {"platform_mass": -1.0}))
    (d / "plant_type.json").write_text(json.dumps(plant | {"platform_mass": "heavy"}))
    (d / "plant_small.json").write_text(json.dumps(plant | {"leg_length_min": 1.0, "leg_length_max": 1.1}))

    # run configs
    for name, text in {
        "syntax": "[train\n", "section": "[other]\nx = 1\n", "train_key": "[train]\nbogus = 1\n",
        "model_key": "[model]\nno_such = 1\n", "type": '[train]\nepochs = "x"\n', "range": "[train]\nepochs = -1\n",
        "model_range": "[model]\nhp = 0\n", "model_name": "model_name = 3\n", "epochs_zero": "[train]\nepochs = 0\n",
    }.items():
        (d / f"{name}.toml").write_text(text)
    for name, values in {"zero": "[1, 0]", "not_an_int": '[1, "x"]'}.items():
        (d / f"sweep_epochs_{name}.toml").write_text(
            f'model_name = "predictor_array"\n[sweep]\n[sweep.parameters]\n"train.epochs" = {values}\n')

    # checkpoints
    pt = ckpt_file.read_bytes()
    (d / "junk.pt").write_bytes(rng.bytes(2048))
    (d / "truncated.pt").write_bytes(pt[: len(pt) // 2])
    torch.save([1, 2, 3], d / "list.pt")
    _variant(ckpt, d / "v2.pt", format_version=2)
    _variant(ckpt, d / "no_rng.pt", rng=None)
    _variant(ckpt, d / "config_type.pt", config=[1, 2])
    _variant(ckpt, d / "config_value.pt", config={**ckpt["config"], "model": {**ckpt["config"]["model"], "hp": "x"}})
    _variant(ckpt, d / "unknown_model.pt", model_name="no_such", config={**ckpt["config"], "model_name": "no_such"})
    sd = dict(ckpt["state_dict"])
    sd["member.w_in"] = sd["member.w_in"][..., :1]
    _variant(ckpt, d / "shape.pt", state_dict=sd)
    _variant(ckpt, d / "norm.pt", normalisation={**ckpt["normalisation"], "pose_scale": ckpt["normalisation"]["pose_scale"] * 2})
    sd = dict(ckpt["state_dict"])
    sd["member.w_out"] = torch.full_like(sd["member.w_out"], float("nan"))
    _variant(ckpt, d / "nan.pt", state_dict=sd)
    _variant(ckpt, d / "fingerprint.pt", dataset_fingerprint="0" * 64)
    _variant(ckpt, d / "optimizer.pt", optimizer={"state": {}, "param_groups": []})
    _variant(ckpt, d / "annealer.pt", annealer={"last_a": ckpt["annealer"]["last_a"]})
    _variant(ckpt, d / "rng.pt", rng={"torch": torch.zeros(3, dtype=torch.uint8)})
    _variant(ckpt, d / "epoch3.pt", epoch=3)  # ahead of its config's epochs = 1
    _variant(ckpt, d / "n_outputs.pt", config={**ckpt["config"], "model": {**ckpt["config"]["model"], "n_outputs": 3}})
    _zoo(d, "zoo_ok", ckpt_file)
    (d / "zoo_drnn" / "drnn").mkdir(parents=True)
    shutil.copy(ckpt_file, d / "zoo_drnn" / "drnn" / "best.pt")
    _zoo(d, "zoo_truncated", d / "truncated.pt")
    _zoo(d, "zoo_v2", d / "v2.pt")
    _zoo(d, "zoo_norm", d / "norm.pt")
    return d


# ---------------------------------------------------------------------------------------- the cases
@dataclass(frozen=True)
class Case:
    cli: str
    argv: list[str]  # "{d}" is the fixture directory
    expect: list[str]  # substrings of the stderr line (after "error: "), "{d}" likewise
    lib: Callable[[Path], Any] | None = None  # the library call behind it: raises `exc` with the same message
    exc: type[HcdrnnError] = HcdrnnError
    options: dict = field(default_factory=dict)


NO_EPOCHS = "--epochs (or [train] epochs) must be >= 1: 0 epochs train nothing"


def T(*argv: str) -> list[str]:
    """train.py arguments with the tiny dataset and a throw-away run directory."""
    return ["--data", "{d}/tiny.h5", "--out", "{d}/out", "--logdir", "{d}/out/tb", "--no-progress", *argv]


def E(*argv: str) -> list[str]:
    """evaluate.py arguments with the tiny dataset and a throw-away results directory."""
    return ["--data", "{d}/tiny.h5", "--out", "{d}/results", "--no-progress", *argv]


def _load(name: str):
    return lambda d: load_dataset(d / name)


def _ckpt(name: str):
    return lambda d: load_checkpoint(d / name)


def _resumable(name: str):
    return lambda d: check_resumable(load_checkpoint(d / name), f"checkpoint {str(d / name)!r}")


def S(name: str) -> list[str]:
    """train.py --sweep arguments for the sweep file ``name`` with the tiny dataset."""
    return ["--sweep", f"{{d}}/{name}", "--data", "{d}/tiny.h5", "--out", "{d}/sweep_out", "--no-progress"]


def _trials(name: str):
    return lambda d: expand_trials(load_sweep(d / name))


def _toml_then_resolve(name: str):
    def call(d):
        cfg = load_toml(d / f"{name}.toml")
        return resolve_config(cfg.pop("model_name", "predictor_array"), cfg)

    return call


# id: Case; the ids are the first column of the table in docs/errors.md.
CASES: dict[str, Case] = {
    # ------------------------------------------------------------ dataset files (every CLI that reads one)
    "dataset_missing": Case("data", ["info", "{d}/none.h5"], ["{d}/none.h5: no such file"], _load("none.h5"), DatasetError),
    "dataset_directory": Case("data", ["info", "{d}/a_directory"], ["a_directory: is a directory"],
                              _load("a_directory"), DatasetError),
    "dataset_not_a_dataset": Case("data", ["info", "{d}/junk.bin"], ["junk.bin: not a dataset file"],
                                  _load("junk.bin"), DatasetError),
    "hdf5_random_bytes": Case("data", ["info", "{d}/junk.h5"], ["junk.h5: cannot open as HDF5"], _load("junk.h5"), DatasetError),
    "hdf5_truncated": Case("data", ["info", "{d}/truncated.h5"], ["truncated.h5: cannot open as HDF5", "truncated"],
                           _load("truncated.h5"), DatasetError),
    "hdf5_corrupt_data": Case("data", ["info", "{d}/flipped.h5"], ["/trajectories/excitation_000/pose", "checksum"],
                              _load("flipped.h5"), DatasetError),
    "hdf5_nan": Case("data", ["info", "{d}/nan.h5"],
                     ["nan.h5: /trajectories/excitation_000/pose: contains NaN or inf at row 3 (column 'y')"],
                     _load("nan.h5"), DatasetError),
    "hdf5_inf": Case("train", T("--model", "predictor_array", "--data", "{d}/inf.h5"),
                     ["inf.h5: /trajectories/excitation_000/forces: contains NaN or inf at row 0 (column 'F1')"]),
    "hdf5_wrong_shape": Case("data", ["info", "{d}/shape.h5"],
                             ["/trajectories/excitation_000/forces: must have shape (N, 6), got (51, 5)"],
                             _load("shape.h5"), DatasetError),
    "hdf5_wrong_rows": Case("data", ["info", "{d}/rows.h5"], ["/trajectories/excitation_000/pose_dot: has 50 rows but t has 51"],
                            _load("rows.h5"), DatasetError),
    "hdf5_wrong_dtype": Case("data", ["info", "{d}/strings.h5"], ["/trajectories/excitation_000/pose_ddot: must hold real numbers"],
                             _load("strings.h5"), DatasetError),
    "hdf5_missing_key": Case("data", ["info", "{d}/no_pose_ref.h5"], ["/trajectories/excitation_000/pose_ref: missing dataset"],
                             _load("no_pose_ref.h5"), DatasetError),
    "hdf5_other_version": Case("data", ["info", "{d}/v2.h5"], ["v2.h5: format_version: unsupported version 2; supported: [1]"],
                               _load("v2.h5"), DatasetError),
    "hdf5_dt_zero": Case("evaluate", E("--checkpoints", "{d}/zoo_ok", "--data", "{d}/dt0.h5"),
                         ["dt0.h5: dt: must be positive and finite, got 0.0"]),
    "hdf5_bad_plant": Case("data", ["info", "{d}/bad_plant.h5"], ["bad_plant.h5: plant: invalid plant parameters", "mass"],
                           _load("bad_plant.h5"), DatasetError),
    "csv_truncated": Case("data", ["info", "{d}/truncated.csv"], ["truncated.csv: file: does not end with a newline: truncated?"],
                          _load("truncated.csv"), DatasetError),
    "csv_corrupt_cell": Case("data", ["info", "{d}/cell.csv"], ["cell.csv: line 6, column 't': not a finite number: 'abc'"],
                             _load("cell.csv"), DatasetError),
    "csv_inf": Case("dataset_consistency", ["{d}/inf.csv"], ["inf.csv: line 7, column 'F2': trajectory 'excitation_000', forces at row 4: empty, NaN or inf"]),
    "csv_garbage_line": Case("data", ["info", "{d}/garbage.csv"], ["garbage.csv: line 6: expected", "fields, found 1"],
                             _load("garbage.csv"), DatasetError),
    "csv_other_version": Case("train", T("--model", "predictor_array", "--data", "{d}/v2.csv"),
                              ["v2.csv: format_version: unsupported version 2; supported: [1]"]),
    "csv_dt_negative": Case("data", ["info", "{d}/dtneg.csv"], ["dtneg.csv: dt: must be positive and finite, got -0.01"],
                            _load("dtneg.csv"), DatasetError),
    "dataset_too_short": Case("train", T("--model", "predictor_array", "--data", "{d}/short.h5"),
                              ["a trajectory of 4 samples is too short for n_u=3, n_y=2, hp=3"]),
    # ------------------------------------------------------------ python -m hcdrnn.data generate
    "generate_dt_zero": Case("data", ["generate", "--out", "{d}/g.h5", "--dt", "0", "--quiet"],
                             ["dt must be a positive finite number of seconds, got 0.0"], lambda d: GeneratorConfig(dt=0.0), ConfigError),
    "generate_dt_negative": Case("data", ["generate", "--out", "{d}/g.h5", "--dt", "-0.01", "--quiet"],
                                 ["dt must be a positive finite number of seconds, got -0.01"],
                                 lambda d: GeneratorConfig(dt=-0.01), ConfigError),
    "generate_dt_not_a_number": Case("data", ["generate", "--out", "{d}/g.h5", "--dt", "abc"],
                                     ["argument --dt: invalid float value: 'abc'"]),
    "generate_trajectories_zero": Case("data", ["generate", "--out", "{d}/g.h5", "--trajectories", "0", "--quiet"],
                                       ["trajectories must be ≥ 1, got 0"], lambda d: GeneratorConfig(trajectories=0), ConfigError),
    "generate_duration_short": Case("data", ["generate", "--out", "{d}/g.h5", "--duration", "0.01", "--quiet"],
                                    ["duration must be at least 10 samples (≥ 0.1 s), got 0.01"],
                                    lambda d: GeneratorConfig(duration=0.01), ConfigError),
    "generate_config_type": Case("data", ["generate", "--out", "{d}/g.h5", "--seed", "1.5"],
                                 ["argument --seed: invalid int value: '1.5'"]),
    "generate_bad_extension": Case("data", ["generate", "--out", "{d}/g.txt", "--quiet"],
                                   ["g.txt: --out needs a file name ending in .h5 or .hdf5 or .csv"]),
    "generate_out_parent_is_a_file": Case("data", ["generate", "--out", "{d}/tiny.h5/g.h5", "--quiet"],
                                          ["--out '{d}/tiny.h5/g.h5': cannot create '{d}/tiny.h5': '{d}/tiny.h5' is not a directory"]),
    "generate_csv_parent_is_a_file": Case("data", ["generate", "--out", "{d}/g.h5", "--csv", "{d}/tiny.csv/g.csv", "--quiet"],
                                          ["--csv '{d}/tiny.csv/g.csv': cannot create '{d}/tiny.csv': '{d}/tiny.csv' is not a directory"]),
    "generate_plant_missing": Case("data", ["generate", "--out", "{d}/g.h5", "--plant", "{d}/none.json", "--quiet"],
                                   ["cannot read plant file '{d}/none.json': No such file or directory"]),
    "generate_plant_syntax": Case("data", ["generate", "--out", "{d}/g.h5", "--plant", "{d}/plant_syntax.json", "--quiet"],
                                  ["plant_syntax.json: plant JSON is invalid"]),
    "generate_plant_key": Case("data", ["generate", "--out", "{d}/g.h5", "--plant", "{d}/plant_key.json", "--quiet"],
                               ["plant_key.json: unknown plant parameter(s) ['zzz']; valid keys are"]),
    "generate_plant_range": Case("data", ["generate", "--out", "{d}/g.h5", "--plant", "{d}/plant_value.json", "--quiet"],
                                 ["plant_value.json: platform_mass must be positive, got -1.0"]),
    "generate_plant_type": Case("data", ["generate", "--out", "{d}/g.h5", "--plant", "{d}/plant_type.json", "--quiet"],
                                ["plant_type.json: plant parameter 'platform_mass' must be a finite number, got 'heavy'"]),
    "generate_paper_path_outside_workspace": Case(
        "data", ["generate", "--out", "{d}/g.h5", "--plant", "{d}/plant_small.json", "--quiet"],
        ["the paper's path 'sinusoid' leaves this plant's workspace: leg 1 at sample (0,)", "outside its limits [1.0, 1.1] m"]),
    "generate_home_outside_workspace": Case(
        "data", ["generate", "--out", "{d}/g.h5", "--plant", "{d}/plant_small.json", "--no-paper-paths", "--quiet"],
        ["the home pose [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], where every random path starts, is outside"]),
    # ------------------------------------------------------------ train.py: model and run config
    "train_unknown_model": Case("train", T("--model", "no_such"),
                                [("unknown model 'no_such'; train.py trains the array models: ['predictor_array', "
                                  "'predictor_array_paper'] (--model also takes a member network: ['drnn', ")], lambda d: resolve_config("no_such"), ConfigError),
    "train_no_model": Case("train", T(), ["--model (or model_name in --config) is required; one of ['predictor_array', 'predictor_array_paper', 'drnn'"]),
    "config_missing": Case("train", T("--model", "predictor_array", "--config", "{d}/none.toml"),
                           ["config file '{d}/none.toml' not found"], lambda d: load_toml(d / "none.toml"), ConfigError),
    "config_unreadable": Case("train", T("--model", "predictor_array", "--config", "{d}/a_directory"),
                              ["cannot read config file '{d}/a_directory'", "Is a directory"],
                              lambda d: load_toml(d / "a_directory"), ConfigError),
    "config_syntax": Case("train", T("--model", "predictor_array", "--config", "{d}/syntax.toml"),
                          ["cannot read config file '{d}/syntax.toml': Expected ']'"],
                          lambda d: load_toml(d / "syntax.toml"), ConfigError),
    "config_unknown_section": Case("train", T("--model", "predictor_array", "--config", "{d}/section.toml"),
                                   ["unknown config keys/sections ['other'] in '{d}/section.toml'; valid: ['model_name', 'model', 'train']"],
                                   lambda d: load_toml(d / "section.toml"), ConfigError),
    "config_unknown_train_key": Case("train", T("--model", "predictor_array", "--config", "{d}/train_key.toml"),
                                     ["unknown config keys ['bogus'] in [train]; valid keys: ['anneal_epochs', 'chunk'"],
                                     _toml_then_resolve("train_key"), ConfigError),
    "config_unknown_model_key": Case("train", T("--model", "predictor_array", "--config", "{d}/model_key.toml"),
                                     ["unknown config keys ['no_such'] for model 'predictor_array'; valid keys"],
                                     _toml_then_resolve("model_key"), ConfigError),
    "config_wrong_type": Case("train", T("--model", "predictor_array", "--config", "{d}/type.toml"),
                              ["TrainConfig.epochs must be int, got str 'x'"], _toml_then_resolve("type"), ConfigError),
    "config_out_of_range": Case("train", T("--model", "predictor_array", "--config", "{d}/range.toml"),
                                ["TrainConfig.epochs must be >= 0, got -1"], _toml_then_resolve("range"), ConfigError),
    "config_model_out_of_range": Case("train", T("--model", "predictor_array", "--config", "{d}/model_range.toml"),
                                      ["PredictorArrayConfig.hp must be >= 1, got 0"], _toml_then_resolve("model_range"),
                                      ConfigError),
    "config_model_name_type": Case("train", T("--config", "{d}/model_name.toml"),
                                   ["model_name in '{d}/model_name.toml' must be a string, got 3"],
                                   lambda d: load_toml(d / "model_name.toml"), ConfigError),
    "cli_epochs_negative": Case("train", T("--model", "predictor_array", "--epochs", "-3"),
                                ["TrainConfig.epochs must be >= 0, got -3"]),
    "cli_epochs_not_an_int": Case("train", T("--model", "predictor_array", "--epochs", "many"),
                                  ["argument --epochs: invalid int value: 'many'"]),
    "train_epochs_zero": Case("train", T("--model", "predictor_array", "--epochs", "0"), [NO_EPOCHS]),
    "config_epochs_zero": Case("train", T("--model", "predictor_array", "--config", "{d}/epochs_zero.toml"), [NO_EPOCHS]),
    "sweep_epochs_zero": Case("train", S("sweep_epochs_zero.toml"),
                              [("sweep '{d}/sweep_epochs_zero.toml', trial epochs=0_seed0: train.epochs must be >= 1: "
                                "0 epochs train nothing")], _trials("sweep_epochs_zero.toml"), ConfigError),
    "sweep_epochs_not_an_int": Case("train", S("sweep_epochs_not_an_int.toml"),
                                    [("sweep '{d}/sweep_epochs_not_an_int.toml', trial epochs=x_seed0: "
                                      "TrainConfig.epochs must be int, got str 'x'")], _trials("sweep_epochs_not_an_int.toml"),
                                    ConfigError),
    "train_out_is_a_file": Case("train", T("--model", "predictor_array", "--out", "{d}/tiny.h5"),
                                ["--out '{d}/tiny.h5': is a file, not a directory"]),
    "train_logdir_parent_is_a_file": Case("train", T("--model", "predictor_array", "--logdir", "{d}/tiny.h5/tb"),
                                          ["--logdir '{d}/tiny.h5/tb': cannot create '{d}/tiny.h5/tb': '{d}/tiny.h5' is not a directory"]),
    "train_data_missing": Case("train", T("--model", "predictor_array", "--data", "{d}/none.csv"), ["{d}/none.csv: no such file"]),
    # ------------------------------------------------------------ checkpoints (train.py --resume, evaluate.py)
    "checkpoint_missing": Case("train", T("--resume", "{d}/none.pt"), ["checkpoint '{d}/none.pt' not found"],
                               _ckpt("none.pt"), CheckpointError),
    "checkpoint_directory": Case("train", T("--resume", "{d}/a_directory"), ["checkpoint '{d}/a_directory' is not a file"],
                                 _ckpt("a_directory"), CheckpointError),
    "checkpoint_random_bytes": Case("train", T("--resume", "{d}/junk.pt"),
                                    ["checkpoint '{d}/junk.pt' is corrupt or not a checkpoint"], _ckpt("junk.pt"), CheckpointError),
    "checkpoint_truncated": Case("train", T("--resume", "{d}/truncated.pt"),
                                 ["checkpoint '{d}/truncated.pt' is corrupt or not a checkpoint"],
                                 _ckpt("truncated.pt"), CheckpointError),
    "checkpoint_not_a_dict": Case("train", T("--resume", "{d}/list.pt"),
                                  ["checkpoint '{d}/list.pt' is not a checkpoint dict (got list)"], _ckpt("list.pt"), CheckpointError),
    "checkpoint_other_version": Case("train", T("--resume", "{d}/v2.pt"),
                                     ["checkpoint '{d}/v2.pt' has format version 2; this code reads 1"], _ckpt("v2.pt"),
                                     CheckpointError),
    "checkpoint_missing_key": Case("train", T("--resume", "{d}/no_rng.pt"), ["checkpoint '{d}/no_rng.pt' lacks keys ['rng']"],
                                   _ckpt("no_rng.pt"), CheckpointError),
    "checkpoint_wrong_type": Case("train", T("--resume", "{d}/config_type.pt"),
                                  ["checkpoint '{d}/config_type.pt': config: must be a dict, got list"],
                                  _ckpt("config_type.pt"), CheckpointError),
    "checkpoint_bad_config": Case("train", T("--resume", "{d}/config_value.pt"),
                                  [("checkpoint '{d}/config_value.pt': config: does not describe a model: "
                                    "PredictorArrayConfig.hp must be int, got str 'x'")], _ckpt("config_value.pt"), CheckpointError),
    "checkpoint_unknown_model": Case("train", T("--resume", "{d}/unknown_model.pt"),
                                     [("checkpoint '{d}/unknown_model.pt': config: does not describe a model: unknown model "
                                       "'no_such'; registered models:")], _ckpt("unknown_model.pt"), CheckpointError),
    "checkpoint_weights_do_not_fit": Case("train", T("--resume", "{d}/shape.pt"),
                                          [("checkpoint '{d}/shape.pt': state_dict['member.w_in']: has shape (18, 7, 1), "
                                            "model 'predictor_array' needs (18, 7, ")], _ckpt("shape.pt"), CheckpointError),
    "checkpoint_normalisation_mismatch": Case("train", T("--resume", "{d}/norm.pt"),
                                              [("checkpoint '{d}/norm.pt': normalisation['pose_scale']: does not match the "
                                                "weights' buffer state_dict['pose_scale']")], _ckpt("norm.pt"), CheckpointError),
    "checkpoint_nan_weights": Case("train", T("--resume", "{d}/nan.pt"),
                                   ["checkpoint '{d}/nan.pt': state_dict['member.w_out']: contains NaN or inf"],
                                   _ckpt("nan.pt"), CheckpointError),
    "checkpoint_model_does_not_fit_dataset": Case("train", T("--resume", "{d}/n_outputs.pt"),
                                                  [("checkpoint '{d}/n_outputs.pt': config['model']['n_outputs']: is 3, but "
                                                    "every dataset has 6 pose coordinates")], _ckpt("n_outputs.pt"), CheckpointError),
    "resume_optimizer_does_not_fit": Case("train", T("--resume", "{d}/optimizer.pt"),
                                          [("checkpoint '{d}/optimizer.pt': optimizer/annealer: does not fit a trainer of its "
                                            "config: loaded state dict has a different number of parameter groups")],
                                          _resumable("optimizer.pt"), CheckpointError),
    "resume_annealer_incomplete": Case("train", T("--resume", "{d}/annealer.pt"),
                                       [("checkpoint '{d}/annealer.pt': optimizer/annealer: does not fit a trainer of its "
                                         "config: missing key 'mu_max'")], _resumable("annealer.pt"), CheckpointError),
    "resume_rng_state_wrong": Case("train", T("--resume", "{d}/rng.pt"),
                                   ["checkpoint '{d}/rng.pt': rng['torch']: has shape (3,), torch.get_rng_state() ("],
                                   _resumable("rng.pt"), CheckpointError),
    "resume_epochs_below_checkpoint": Case("train", T("--resume", "{d}/epoch3.pt", "--epochs", "2"),
                                           [("--epochs 2 is below the checkpoint's epoch 3: a resumed run cannot train "
                                             "fewer epochs than it has; pass --epochs > 3 to continue")]),
    "resume_config_epochs_below_checkpoint": Case("train", T("--resume", "{d}/epoch3.pt"),
                                                  [("the checkpoint's [train] epochs 1 is below the checkpoint's epoch 3: "
                                                    "a resumed run cannot train fewer epochs than it has; pass --epochs > 3 "
                                                    "to continue")]),
    "resume_other_dataset": Case("train", T("--resume", "{d}/fingerprint.pt", "--epochs", "2"),
                                 ["--resume: the checkpoint was trained on another dataset (fingerprints differ)"]),
    "evaluate_data_missing": Case("evaluate", E("--checkpoints", "{d}/zoo_ok", "--data", "{d}/none.h5"), ["{d}/none.h5: no such file"]),
    "evaluate_data_truncated": Case("evaluate", E("--checkpoints", "{d}/zoo_ok", "--data", "{d}/truncated.csv"),
                                    ["truncated.csv: file: does not end with a newline: truncated?"]),
    "evaluate_checkpoints_missing": Case("evaluate", E("--checkpoints", "{d}/no_zoo"), ["--checkpoints '{d}/no_zoo': no such directory"]),
    "evaluate_checkpoint_truncated": Case("evaluate", E("--checkpoints", "{d}/zoo_truncated"),
                                          ["checkpoint '{d}/zoo_truncated/hcdrnn/best.pt' is corrupt or not a checkpoint"]),
    "evaluate_checkpoint_other_version": Case("evaluate", E("--checkpoints", "{d}/zoo_v2"),
                                              ["checkpoint '{d}/zoo_v2/hcdrnn/best.pt' has format version 2; this code reads 1"]),
    "evaluate_checkpoint_normalisation_mismatch": Case(
        "evaluate", E("--checkpoints", "{d}/zoo_norm"),
        ["checkpoint '{d}/zoo_norm/hcdrnn/best.pt': normalisation['pose_scale']: does not match"]),
    "evaluate_dataset_lacks_paper_path": Case(
        "evaluate", E("--checkpoints", "{d}/zoo_ok"),
        ["tiny.h5: /trajectories/paper_sinusoid: no such trajectory; the dataset has ['excitation_000', 'excitation_001']"],
        lambda d: load_dataset(d / "tiny.h5").trajectories["paper_sinusoid"], DatasetError),
    "evaluate_unknown_stage": Case("evaluate", E("--checkpoints", "{d}/zoo_ok", "--only", "bogus"),
                                   ["unknown --only name(s) ['bogus']; choose from ['table1'"]),
    "evaluate_unknown_controller": Case(
        "evaluate", E("--checkpoints", "{d}/zoo_ok", "--only", "sinusoid", "--controllers", "pid", "pdi"),
        ["--controllers: unknown controller(s) ['pdi']; valid: ['hcdrnn_nmpc', 'drnn_nmpc'"],
        lambda d: check_controllers(["pid", "pdi"], "--controllers: "), ConfigError),
    "evaluate_no_usable_checkpoint": Case("evaluate", E("--checkpoints", "{d}/a_directory"),
                                          ["--checkpoints '{d}/a_directory': no checkpoint of the model zoo (looked for "
                                           "<name>/best.pt, name in ['hcdrnn',", "the stages ['table1',"]),
    "evaluate_stages_lack_their_checkpoint": Case("evaluate", E("--checkpoints", "{d}/zoo_drnn", "--only", "fig5"),
                                                  ["--checkpoints '{d}/zoo_drnn': nothing to evaluate: the stages ['fig5'] "
                                                   "need one of ['hcdrnn'], found only ['drnn']"]),
    "evaluate_controller_lacks_its_checkpoint": Case(
        "evaluate", E("--checkpoints", "{d}/zoo_ok", "--only", "sinusoid", "--controllers", "drnn_nmpc"),
        ["--controllers 'drnn_nmpc' needs the checkpoint '{d}/zoo_ok/drnn_hp10/best.pt', which is missing"]),
    "evaluate_out_is_a_file": Case("evaluate", E("--checkpoints", "{d}/zoo_ok", "--out", "{d}/tiny.h5"),
                                   ["--out '{d}/tiny.h5': is a file, not a directory"]),
    # ------------------------------------------------------------ bench scripts
    "bench_closed_loop_repeats_zero": Case("bench_closed_loop", ["--repeats", "0"],
                                           ["argument --repeats: must be a positive int, got '0'"]),
    "bench_closed_loop_checkpoint_missing": Case("bench_closed_loop", ["--checkpoint", "{d}/none.pt"],
                                                 ["checkpoint '{d}/none.pt' not found"]),
    "bench_closed_loop_controller_unknown": Case("bench_closed_loop", ["--checkpoint", "{d}/run", "--data", "{d}/tiny.h5",
                                                                       "--controller", "nope"],
                                                 ["--controller 'nope' is not built on {d}/run; choose from"]),
    "bench_plant_threads_zero": Case("bench_plant", ["--threads", "0"], ["argument --threads: must be a positive int, got '0'"]),
    "bench_plant_dt_zero": Case("bench_plant", ["--dt", "0"], ["argument --dt: must be a positive float, got '0'"]),
    "bench_plant_dt_negative": Case("bench_plant", ["--dt", "-0.01"], ["argument --dt: must be a positive float, got '-0.01'"]),
    "bench_plant_batch_negative": Case("bench_plant", ["--batch", "-4"], ["argument --batch: must be a positive int, got '-4'"]),
    "bench_plant_substeps_zero": Case("bench_plant", ["--substeps", "0"], ["argument --substeps: must be a positive int, got '0'"]),
    "bench_train_streams_zero": Case("bench_train", ["--streams", "1", "0"], ["argument --streams: must be a positive int, got '0'"]),
    "bench_train_steps_not_an_int": Case("bench_train", ["--steps", "abc"], ["argument --steps: must be a positive int, got 'abc'"]),
    "consistency_missing": Case("dataset_consistency", ["{d}/none.h5"], ["{d}/none.h5: no such file"]),
    "consistency_not_a_dataset": Case("dataset_consistency", ["{d}/junk.bin"], ["junk.bin: not a dataset file"]),
    "consistency_nan": Case("dataset_consistency", ["{d}/nan.h5"], ["nan.h5: /trajectories/excitation_000/pose: contains NaN"]),
    "consistency_other_version": Case("dataset_consistency", ["{d}/v2.h5"], ["v2.h5: format_version: unsupported version 2"]),
    "consistency_horizon_too_long": Case("dataset_consistency", ["{d}/tiny.h5", "--horizon", "500"],
                                         ["tiny.h5: trajectory 'excitation_000' has 51 samples; --horizon 500 needs at least 501"]),
    "consistency_windows_zero": Case("dataset_consistency", ["{d}/tiny.h5", "--windows", "0"],
                                     ["argument --windows: must be a positive int, got '0'"]),
}


def run_cli(cli: str, argv: list[str], capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    try:
        rc = CLIS[cli](argv)
    except SystemExit as exc:  # argparse's command-line errors
        rc = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err.strip().splitlines()


def _fill(items: list[str], d: Path) -> list[str]:
    return [s.replace("{d}", str(d)) for s in items]


@pytest.mark.parametrize("case_id", list(CASES))
def test_cli_exits_2_with_one_line(env, capsys, case_id):
    case = CASES[case_id]
    rc, lines = run_cli(case.cli, _fill(case.argv, env), capsys)
    assert rc == 2, (rc, lines)
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: "), lines
    for part in _fill(case.expect, env):
        assert part in lines[0], f"{part!r} not in {lines[0]!r}"
    if case.lib is not None:  # the library raises the typed exception with the very same message
        with pytest.raises(case.exc) as exc_info:
            case.lib(env)
        assert f"error: {one_line(exc_info.value)}" == lines[0]


def test_every_case_is_documented_and_every_documented_case_is_tested():
    rows = re.findall(r"^\| `([a-z0-9_]+)` \|", DOC.read_text(), flags=re.MULTILINE)
    documented = [r for r in rows if not r.startswith("test_")]  # the fuzz table names its properties
    assert len(documented) == len(set(documented)), "duplicate ids in docs/errors.md"
    assert sorted(documented) == sorted(CASES)


def _tree(root: Path) -> dict[str, tuple[bytes | None, int]]:
    """Every file (its bytes) and directory under ``root``, with its mtime."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("epochs", [[], ["--epochs", "1"]], ids=["checkpoint_epochs", "cli_epochs"])
def test_resume_of_a_finished_run_trains_nothing_and_writes_nothing(env, tmp_path, monkeypatch, capsys, epochs):
    """``--resume last.pt`` at its config's last epoch: one stdout line, exit 0, and the run directory
    (config, checkpoints, events) and the default ``--logdir`` place are left byte for byte as they were."""
    shutil.copytree(env / "run", tmp_path / "run")
    monkeypatch.chdir(tmp_path)  # the default --logdir, runs/run, would land here
    before = _tree(tmp_path)
    assert {"run/config.json", "run/last.pt", "run/best.pt"} <= set(before) and any("tfevents" in f for f in before)
    capsys.readouterr()
    rc = train.main(["--data", str(env / "tiny.h5"), "--resume", "run/last.pt", "--no-progress", *epochs])
    out, err = capsys.readouterr()
    assert (rc, out, err) == (0, "nothing to train: run/last.pt is already at epoch 1 of 1\n", "")
    assert _tree(tmp_path) == before


def test_missing_trajectory_is_also_a_key_error(env):
    with pytest.raises(KeyError):
        load_dataset(env / "tiny.h5").trajectories["nope"]


def test_generator_config_rejects_wrong_types():
    for kwargs, key in (({"trajectories": "3"}, "trajectories"), ({"duration": "1"}, "duration"),
                        ({"noise_amplitudes": ()}, "noise_amplitudes"), ({"excitation": {}}, "excitation"),
                        ({"feedback_bandwidth": -1.0}, "feedback_bandwidth")):
        with pytest.raises(ConfigError, match=key):
            GeneratorConfig(**kwargs)


def test_workspace_errors_are_typed(env):
    from hcdrnn.plant.params import StewartParams

    small = StewartParams.from_json(env / "plant_small.json")
    with pytest.raises(WorkspaceError, match="home pose"):
        generate_dataset(small, GeneratorConfig(trajectories=1, duration=0.2, paper_paths=False), progress=False)


# ---------------------------------------------------------------------------------------- real processes
SUBPROCESS_CASES = ["hdf5_truncated", "checkpoint_truncated", "evaluate_checkpoints_missing", "consistency_nan"]
SCRIPTS = {"data": ["-m", "hcdrnn.data"], "train": ["train.py"], "evaluate": ["evaluate.py"],
           "bench_plant": ["bench/bench_plant.py"], "bench_train": ["bench/bench_train.py"],
           "dataset_consistency": ["bench/dataset_consistency.py"]}


@pytest.mark.slow
def test_no_traceback_reaches_the_terminal(env):
    """Real processes, run side by side: exit status 2, one stderr line, no traceback."""
    procs = {}
    environ = {**os.environ, "PYTHONPATH": str(ROOT)}
    for case_id in SUBPROCESS_CASES:
        case = CASES[case_id]
        cmd = [sys.executable, *SCRIPTS[case.cli], *_fill(case.argv, env)]
        procs[case_id] = subprocess.Popen(cmd, cwd=ROOT, env=environ, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for case_id, proc in procs.items():
        _, err = proc.communicate(timeout=120)
        lines = err.strip().splitlines()
        assert proc.returncode == 2, (case_id, proc.returncode, err)
        assert len(lines) == 1 and lines[0].startswith("error: "), (case_id, err)
        assert "Traceback" not in err
        for part in _fill(CASES[case_id].expect, env):
            assert part in lines[0], (case_id, part, lines[0])
