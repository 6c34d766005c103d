"""The entry points: console scripts, thin wrappers, --model by member name, and runs that could
produce nothing failing before any work (exit status 2, one line on stderr)."""

import importlib
import json
import tomllib
from pathlib import Path

import pytest

import evaluate
import train
from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.data import __main__ as data_cli
from hcdrnn.experiments import cli as evaluate_cli
from hcdrnn.train import cli as train_cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("entry") / "tiny.h5"
    ds = generate_dataset(None, GeneratorConfig(trajectories=2, duration=0.5, paper_paths=False), progress=False)
    save_dataset(ds, path)
    return path


def _one_error_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_console_scripts_name_the_cli_mains():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"hcdrnn-data": "hcdrnn.data.__main__:main", "hcdrnn-train": "hcdrnn.train.cli:main",
                       "hcdrnn-evaluate": "hcdrnn.experiments.cli:main"}
    for target in scripts.values():
        module, attr = target.split(":")
        assert callable(getattr(importlib.import_module(module), attr))
    # the repository-root scripts are the same command lines
    assert train.main is train_cli.main and evaluate.main is evaluate_cli.main


@pytest.mark.parametrize("main", [train_cli.main, evaluate_cli.main, data_cli.main])
def test_console_script_mains_answer_help(main, capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0 and "usage:" in capsys.readouterr().out


def test_unwritable_generate_output_fails_before_simulating(tmp_path, monkeypatch, capsys):
    import hcdrnn.data.generate as gen

    monkeypatch.setattr(gen, "generate_dataset", lambda *a, **k: pytest.fail("simulated"))
    (tmp_path / "file").write_text("")
    for argv in (["--out", str(tmp_path / "file" / "x.h5")], ["--out", str(tmp_path / "x.h5"), "--csv", str(tmp_path / "file" / "x.csv")]):
        assert data_cli.main(["generate", *argv, "--quiet"]) == 2
        assert "is not a directory" in _one_error_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.parametrize("argv, message", [
    (["--epochs", "0"], "--epochs (or [train] epochs) must be >= 1: 0 epochs train nothing"),
    (["--epochs", "-2"], "TrainConfig.epochs must be >= 0, got -2"),
    (["--out", "{d}/file"], "--out '{d}/file': is a file, not a directory"),
    (["--logdir", "{d}/file/tb"], "'{d}/file' is not a directory"),
])
def test_train_that_would_train_nothing_fails_before_reading_data(tmp_path, monkeypatch, capsys, argv, message):
    import hcdrnn.data
    import hcdrnn.train

    monkeypatch.setattr(hcdrnn.train, "run_training", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(hcdrnn.data, "load_dataset", lambda *a, **k: pytest.fail("read the dataset"))
    (tmp_path / "file").write_text("")
    argv = [a.replace("{d}", str(tmp_path)) for a in argv]
    args = ["--data", "unused.h5", "--model", "hcdrnn", "--out", str(tmp_path / "run"), "--no-progress", *argv]
    assert train_cli.main(args) == 2
    assert message.replace("{d}", str(tmp_path)) in _one_error_line(capsys)
    assert not (tmp_path / "run").exists()


def test_evaluate_without_usable_checkpoints_fails_before_any_work(tmp_path, monkeypatch, capsys):
    from hcdrnn.experiments import run

    monkeypatch.setattr(run, "load_dataset", lambda *a, **k: pytest.fail("read the dataset"))
    (tmp_path / "zoo").mkdir()
    out = tmp_path / "results"
    assert evaluate_cli.main(["--checkpoints", str(tmp_path / "zoo"), "--out", str(out), "--no-progress"]) == 2
    assert f"--checkpoints '{tmp_path / 'zoo'}': no checkpoint of the model zoo" in _one_error_line(capsys)
    assert evaluate_cli.main(["--checkpoints", str(tmp_path / "zoo"), "--out", str(tmp_path / "zoo"), "--only",
                              "table1", "--no-progress"]) == 2
    _one_error_line(capsys)
    assert not out.exists() and list((tmp_path / "zoo").iterdir()) == []


def test_closed_loop_stages_of_model_free_controllers_need_no_checkpoint(tmp_path):
    from hcdrnn.experiments.run import EvalOptions, check_checkpoints

    (tmp_path / "zoo").mkdir()
    check_checkpoints(EvalOptions(tmp_path / "zoo", only=("sinusoid",), controllers=("pid", "sliding_mode")))


def test_check_checkpoints_takes_registry_identifiers_and_names_a_missing_control_checkpoint(tmp_path):
    from hcdrnn.errors import ConfigError
    from hcdrnn.experiments.run import EvalOptions, check_checkpoints

    (tmp_path / "zoo").mkdir()
    with pytest.raises(ConfigError, match=r"--controllers: unknown controller\(s\) \['PID'\]; valid: \['hcdrnn_nmpc'"):
        check_checkpoints(EvalOptions(tmp_path / "zoo", only=("sinusoid",), controllers=("PID",)))
    for name, checkpoint in (("drnn_nmpc", "drnn_hp10"), ("hcdrnn_paper_nmpc", "hcdrnn_paper_hp10")):
        path = tmp_path / "zoo" / checkpoint / "best.pt"
        with pytest.raises(ConfigError) as info:
            check_checkpoints(EvalOptions(tmp_path / "zoo", only=("sinusoid",), controllers=("pid", name)))
        assert str(info.value) == f"--controllers {name!r} needs the checkpoint {str(path)!r}, which is missing"


@pytest.mark.slow
def test_scripts_exit_2_in_real_processes(tmp_path, tmp_path_factory, fork_python):
    """From the repository root, side by side, each script run as ``__main__`` in its own process
    (``fork_python``; tests/test_bad_input.py starts fresh interpreters): exit status 2, one stderr
    line, nothing written."""
    (tmp_path / "file").write_text("")
    (tmp_path / "zoo").mkdir()
    commands = {
        "generate": ["-m", "hcdrnn.data", "generate", "--out", str(tmp_path / "file" / "x.h5"), "--quiet"],
        "train": ["train.py", "--data", str(tmp_path / "none.h5"), "--model", "mlp", "--epochs", "0",
                  "--out", str(tmp_path / "run")],
        "evaluate": ["evaluate.py", "--checkpoints", str(tmp_path / "zoo"), "--out", str(tmp_path / "results")],
    }
    logs = tmp_path_factory.mktemp("logs")
    procs = {k: fork_python.start(_as_main(c), logs / f"{k}.err", stdout=logs / f"{k}.out")
             for k, c in commands.items()}
    for name, proc in procs.items():
        status = fork_python.wait(proc, timeout=120)
        err = (logs / f"{name}.err").read_text()
        lines = err.strip().splitlines()
        assert status == 2, (name, status, err)
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "zoo"]


def _as_main(args: list[str]) -> str:
    """Python code that runs ``python ARGS`` (``SCRIPT …`` or ``-m MODULE …``) as ``__main__`` does."""
    if args[0] == "-m":
        run = f"runpy.run_module({args[1]!r}, run_name='__main__', alter_sys=True)"
        argv = [args[1], *args[2:]]
    else:
        run, argv = f"runpy.run_path({args[0]!r}, run_name='__main__')", args
    return f"import runpy, sys\nsys.argv = {argv!r}\n{run}\n"


# ------------------------------------------------------------------------------- --model MEMBER
def _config(run: Path) -> dict:
    return json.loads((run / "config.json").read_text())


@pytest.mark.slow
def test_model_by_member_name_is_the_predictor_array_of_that_member(tiny, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default --out and --logdir are relative
    assert train_cli.main(["--data", str(tiny), "--model", "drnn", "--epochs", "1", "--no-progress"]) == 0
    run = tmp_path / "checkpoints" / "predictor_array_drnn"
    assert (run / "best.pt").is_file() and (tmp_path / "runs" / "predictor_array_drnn").is_dir()
    by_member = _config(run)
    assert by_member["model_name"] == "predictor_array" and by_member["model"]["member"] == "drnn"
    # the same run as the array model with the member set in a config file
    (tmp_path / "drnn.toml").write_text('model_name = "predictor_array"\n[model]\nmember = "drnn"\n')
    assert train_cli.main(["--data", str(tiny), "--config", "drnn.toml", "--epochs", "1", "--out", "by_array",
                           "--logdir", "runs/by_array", "--no-progress"]) == 0
    assert _config(tmp_path / "by_array") == by_member


@pytest.mark.parametrize("member", ["hcdrnn", "mlp", "gru"])
def test_every_listed_member_is_accepted(member):
    file_cfg: dict = {}
    assert train_cli.model_choice(member, file_cfg) == "predictor_array" and file_cfg == {"model": {"member": member}}
    from hcdrnn.train import resolve_config

    assert resolve_config("predictor_array", file_cfg)["model"]["member"] == member


def test_model_choice_keeps_array_names_and_refuses_a_clash():
    cfg = {"model_name": "predictor_array_paper", "model": {}}
    assert train_cli.model_choice(None, cfg) == "predictor_array_paper"
    assert train_cli.model_choice("predictor_array", {"model": {"member": "gru"}}) == "predictor_array"
    assert train_cli.model_choice("hcdrnn", {"model_name": "predictor_array_paper"}) == "predictor_array_paper"
    from hcdrnn.errors import ConfigError

    with pytest.raises(ConfigError, match=r"--model 'hcdrnn' clashes with member = 'mlp' in --config"):
        train_cli.model_choice("hcdrnn", {"model": {"member": "mlp"}})
