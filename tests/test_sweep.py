"""Sweeps (train.py --sweep, hcdrnn.train.sweep): local and Ray agree, resume skips finished trials,
a failing trial is reported while the others finish, and bad sweep files fail before any training."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pandas as pd
import pytest

import train
from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.errors import ConfigError
from hcdrnn.train import load_checkpoint
from hcdrnn.train.config import load_toml
from hcdrnn.train.sweep import expand_trials, load_sweep, run_sweep

TINY = """
model_name = "predictor_array"
[model]
hp = 2
member_options = {{ hidden = 2, context = 1 }}
[train]
epochs = {epochs}
[sweep]
method = "grid"
seeds = [0, 1]
[sweep.parameters]
"model.member_options.hidden" = [2, 3]
"""
METRICS = ["id", "status", "seed", "epochs", "train_mse", "val_mse", "test_mse", "best_val_mse", "best_test_mse", "n_params"]


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    ds = generate_dataset(None, GeneratorConfig(trajectories=3, duration=0.6, paper_paths=False), progress=False)
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    save_dataset(ds, path)
    return path


def sweep_file(tmp_path: Path, text: str, name: str = "tiny.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def local_sweep(data_file, tmp_path_factory):
    """The tiny 2 x 2 sweep through the CLI, local backend, one trial at a time (in-process)."""
    tmp = tmp_path_factory.mktemp("local")
    path = sweep_file(tmp, TINY.format(epochs=1))
    out = tmp / "out"
    rc = train.main(["--sweep", str(path), "--data", str(data_file), "--out", str(out), "--max-concurrent", "1",
                     "--no-progress"])
    assert rc == 0
    return path, out


@pytest.mark.slow
def test_local_sweep_writes_trials_and_ranked_summary(local_sweep):
    _, out = local_sweep
    summary = pd.read_csv(out / "summary.csv", index_col="rank")
    assert sorted(summary["id"]) == ["hidden=2_seed0", "hidden=2_seed1", "hidden=3_seed0", "hidden=3_seed1"]
    assert (summary["status"] == "done").all()
    assert summary["val_mse"].is_monotonic_increasing  # ranked by validation MSE, never test
    assert "| rank | id | status |" in (out / "summary.md").read_text()
    for tid in summary["id"]:
        trial = out / "trials" / tid
        assert {"config.json", "last.pt", "best.pt", "metrics.json"} <= {p.name for p in trial.iterdir()}
        assert list((out / "runs" / tid).glob("events.out.tfevents.*"))
        ckpt = load_checkpoint(trial / "best.pt")
        row = summary.set_index("id").loc[tid]
        assert ckpt["config"]["train"]["seed"] == row["seed"]
        assert ckpt["config"]["model"]["member_options"]["hidden"] == row["model.member_options.hidden"]
        assert load_checkpoint(trial / "last.pt")["metrics"]["test_mse"] == pytest.approx(row["test_mse"], rel=1e-12)
        assert ckpt["metrics"]["best_test_mse"] == pytest.approx(row["best_test_mse"], rel=1e-12)  # the selected epoch


@pytest.mark.slow
def test_ray_backend_gives_identical_metrics(local_sweep, data_file, tmp_path, ray_session):
    path, out = local_sweep
    ray_summary = run_sweep(path, data_file, tmp_path / "ray", backend="ray", max_concurrent=2, progress=False)
    local = pd.read_csv(out / "summary.csv", index_col="rank")[METRICS].set_index("id").sort_index()
    remote = ray_summary[METRICS].set_index("id").sort_index()
    pd.testing.assert_frame_equal(local, remote, check_exact=True, check_dtype=False)


@pytest.mark.slow
def test_resume_skips_finished_and_continues_half_done(local_sweep, data_file, tmp_path):
    path, out = local_sweep
    mtimes = {p: p.stat().st_mtime_ns for p in out.glob("trials/*/best.pt")}
    summary = run_sweep(path, data_file, out, max_concurrent=1, progress=False)
    assert (summary["status"] == "done").all()
    assert {p: p.stat().st_mtime_ns for p in out.glob("trials/*/best.pt")} == mtimes  # nothing retrained
    # one trial "killed" after its epoch (no done marker), another with a corrupt last.pt: the first
    # continues from last.pt, the second starts again
    (out / "trials" / "hidden=2_seed0" / "metrics.json").unlink()
    (out / "trials" / "hidden=3_seed1" / "metrics.json").unlink()
    (out / "trials" / "hidden=3_seed1" / "last.pt").write_bytes(b"not a checkpoint")
    summary = run_sweep(path, data_file, out, max_concurrent=1, progress=False).set_index("id")
    assert (summary["status"] == "done").all()
    assert summary.loc["hidden=2_seed0", "resumed_from_epoch"] == 1
    assert pd.isna(summary.loc["hidden=3_seed1", "resumed_from_epoch"])
    changed = {p for p, t in mtimes.items() if p.stat().st_mtime_ns != t}
    assert changed == {out / "trials" / "hidden=3_seed1" / "best.pt"}


@pytest.mark.slow
def test_failing_trial_reported_others_finish(data_file, tmp_path):
    # hp = 500 passes config validation but no 0.6 s trajectory is long enough for its windows
    text = TINY.format(epochs=1).replace('"model.member_options.hidden" = [2, 3]', '"model.hp" = [2, 500]')
    text = text.replace("seeds = [0, 1]", "seeds = [0]")
    summary = run_sweep(sweep_file(tmp_path, text), data_file, tmp_path / "out", max_concurrent=1, progress=False)
    assert list(summary["id"]) == ["hp=2_seed0", "hp=500_seed0"]  # failed trials rank last
    assert summary.iloc[0]["status"] == "done"
    status = summary.iloc[1]["status"]
    assert status.startswith("failed: ConfigError:") and "too short" in status
    assert summary.iloc[1]["attempts"] == 2  # retried once
    assert (tmp_path / "out" / "trials" / "hp=500_seed0" / "error.txt").is_file()
    assert "failed: ConfigError" in (tmp_path / "out" / "summary.md").read_text()


def test_bad_sweeps_fail_before_training(data_file, tmp_path, capsys):
    bad_key = TINY.format(epochs=1).replace("model.member_options.hidden", "model.member_options.hiden")
    with pytest.raises(ConfigError, match="hiden"):
        load_sweep(sweep_file(tmp_path, bad_key))
    bad_section = TINY.format(epochs=1).replace('"model.member_options.hidden"', '"optim.lr"')
    with pytest.raises(ConfigError, match="optim.lr"):
        load_sweep(sweep_file(tmp_path, bad_section))
    bad_value = TINY.format(epochs=1).replace("[2, 3]", "[2, 0]")  # hidden = 0 is invalid
    out = tmp_path / "out"
    rc = train.main(["--sweep", str(sweep_file(tmp_path, bad_value)), "--data", str(data_file), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "trial hidden=0_seed0" in err[0] and "hidden" in err[0]
    assert not out.exists()  # nothing ran
    with pytest.raises(ConfigError, match="samples"):
        load_sweep(sweep_file(tmp_path, TINY.format(epochs=1).replace('"grid"', '"random"')))


@pytest.mark.parametrize(("epochs", "swept", "message"), [
    ("0", True, "trial hidden=2_epochs=0_seed0: train.epochs must be >= 1: 0 epochs train nothing"),
    ("-1", True, "TrainConfig.epochs must be >= 0, got -1"),
    ('"x"', True, "trial hidden=2_epochs=x_seed0: TrainConfig.epochs must be int, got str 'x'"),
    ("1.5", True, "trial hidden=2_epochs=1.5_seed0: TrainConfig.epochs must be int, got float 1.5"),
    ("0", False, "trial hidden=2_seed0: train.epochs must be >= 1: 0 epochs train nothing"),
])
def test_sweep_of_a_trial_without_epochs_fails_before_training(data_file, tmp_path, capsys, epochs, swept, message):
    """Every trial must train a positive integer number of epochs (as a single run must), swept or from
    the base [train]; the first that does not stops the sweep, with exit 2, before any trial runs."""
    text = (TINY.format(epochs=1) + f'"train.epochs" = [1, {epochs}]\n') if swept else TINY.format(epochs=epochs)
    path, out = sweep_file(tmp_path, text), tmp_path / "out"
    with pytest.raises(ConfigError, match=re.escape(message)):
        expand_trials(load_sweep(path))
    rc = train.main(["--sweep", str(path), "--data", str(data_file), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not out.exists()  # nothing ran


def test_random_sweep_is_reproducible_and_table1_expands(tmp_path):
    text = TINY.format(epochs=1).replace('method = "grid"', 'method = "random"\nsamples = 3\nseed = 5')
    text = text.replace("[2, 3]", "{ low = 2, high = 9 }") + '"train.lr_out" = { low = 1e-3, high = 1e-1, log = true }\n'
    a, b = (expand_trials(load_sweep(sweep_file(tmp_path, text))) for _ in range(2))
    assert [t.id for t in a] == [t.id for t in b] and len(a) == 6
    assert all(2 <= t.params["model.member_options.hidden"] <= 9 and 1e-3 <= t.params["train.lr_out"] <= 0.1 for t in a)
    configs = Path(__file__).parents[1] / "configs"
    table1 = expand_trials(load_sweep(configs / "sweeps" / "table1.toml"))
    assert [t.id for t in table1[::3]] == ["hidden=7_seed0", "hidden=27_seed0", "hidden=43_seed0"]
    base = load_toml(configs / "hcdrnn.toml")
    for key in ("epochs", "patience", "anneal_epochs"):  # every trial inherits the base run's training
        assert {t.config["train"][key] for t in table1} == {base["train"][key]}, key
    assert {t.config["model"]["n_y"] for t in table1} == {base["model"]["n_y"]} and len(table1) == 9
    assert json.loads(json.dumps(table1[0].config))["model"]["member"] == "hcdrnn"


def test_trial_ids_keep_a_value_s_sign_and_drop_only_separators():
    from hcdrnn.train.sweep import trial_id

    names = {"train.x": "x"}
    ids = [trial_id({"train.x": v}, 0, names) for v in (-1, 1, -0.5, "a b", " c ", [1, -2], [1, 2])]
    assert ids == ["x=-1_seed0", "x=1_seed0", "x=-0.5_seed0", "x=a-b_seed0", "x=c_seed0", "x=1--2_seed0", "x=1-2_seed0"]
