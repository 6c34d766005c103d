"""Crash safety: SIGKILL a training run (at a random moment, or inside a checkpoint write), check that
every checkpoint still loads, resume it and get bit for bit the weights of an uninterrupted run.

The killed runs are real processes that run ``train.main`` as ``train.py`` does, each forked from a
server that has imported torch once for all of them (conftest's ``fork_python``); the uninterrupted
reference and the resumes run in this process through ``train.main`` (same code path, one thread, CPU).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import pytest
import torch

import train
from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.train import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
EPOCHS = 4
SEED = 5
TOML = f'[model]\nhp = 2\n[train]\nstreams = 8\nepochs = {EPOCHS}\n'


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A tiny dataset file, a tiny run config and the uninterrupted reference run."""
    base = tmp_path_factory.mktemp("resume")
    ds = generate_dataset(None, GeneratorConfig(trajectories=3, duration=0.6, paper_paths=False, seed=1), progress=False)
    data = base / "tiny.h5"
    save_dataset(ds, data)
    toml = base / "tiny.toml"
    toml.write_text(TOML)
    ref = base / "ref"
    assert train.main(cli(data, toml, ref)) == 0
    return data, toml, ref


def cli(data: Path, toml: Path, out: Path) -> list[str]:
    return ["--data", str(data), "--config", str(toml), "--model", "predictor_array", "--seed", str(SEED),
            "--out", str(out), "--logdir", str(out / "tb"), "--no-progress"]


def resume_cli(data: Path, out: Path) -> list[str]:
    """Resume from ``out/last.pt``; no --out: a resumed run writes into the checkpoint's directory."""
    return ["--data", str(data), "--resume", str(out / "last.pt"), "--logdir", str(out / "tb"), "--no-progress"]


def spawn(fork_python, argv: list[str], log: Path, prelude: str = "") -> mp.Process:
    """``train.main(argv)`` in a new process (``fork_python``), after ``prelude`` (a hook) has run."""
    return fork_python.start(f"import sys\n{prelude}\nimport train\nsys.exit(train.main({argv!r}))\n", log)


def all_checkpoints_load(out: Path) -> dict[str, dict]:
    """Every ``*.pt`` of the run directory loads and validates (none is torn)."""
    found = {p.name: load_checkpoint(p) for p in sorted(out.glob("*.pt"))}
    assert "last.pt" in found
    return found


def tb_scalars(logdir: Path, tag: str = "train/mse") -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0}).Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []


def assert_same_run(ref: Path, out: Path) -> None:
    """The resumed run's checkpoints and TensorBoard scalars equal the uninterrupted run's exactly."""
    for name in ("last.pt", "best.pt"):
        a, b = load_checkpoint(ref / name), load_checkpoint(out / name)
        assert a["epoch"] == b["epoch"], name
        assert a["state_dict"].keys() == b["state_dict"].keys()
        for k in a["state_dict"]:
            assert torch.equal(a["state_dict"][k], b["state_dict"][k]), (name, k)
        for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True):
            for k in sa:
                assert torch.equal(torch.as_tensor(sa[k]), torch.as_tensor(sb[k])), (name, k)
        assert torch.equal(a["annealer"]["last_a"], b["annealer"]["last_a"])
        assert torch.equal(a["annealer"]["initial_error"], b["annealer"]["initial_error"])
        assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
        clock = {"samples_per_s", "epoch_seconds"}  # wall-clock time; everything else agrees exactly
        timeless = [[{k: v for k, v in h.items() if k not in clock} for h in c["metrics"]["history"]] for c in (a, b)]
        assert timeless[0] == timeless[1], name
        assert a["metrics"]["best_test_mse"] == b["metrics"]["best_test_mse"]
    assert load_checkpoint(out / "last.pt")["epoch"] == EPOCHS
    assert not list(out.glob(".*.tmp")), "stale temp files were not cleaned up"
    # TensorBoard: every epoch once, in order, with the uninterrupted run's values
    assert tb_scalars(out / "tb") == tb_scalars(ref / "tb")
    assert [s for s, _ in tb_scalars(out / "tb")] == list(range(1, EPOCHS + 1))


# Hooks run in the child before training: each SIGKILLs the run at one point of epoch 2 that the test
# names, so where the kill lands does not depend on the machine's speed. ``_kill_at`` wraps a module
# function and kills on its ``nth`` matching call during epoch 2 (epochs counted by ``train_epoch``
# calls, so evaluations and checkpoints before the first epoch do not shift the count), before or
# after the call itself.
KILL_AT = """
import importlib, os, signal
import hcdrnn.train.loop as loop
_epoch, _train_epoch = [0], loop.train_epoch
def _counting(*args, **kwargs):
    _epoch[0] += 1
    return _train_epoch(*args, **kwargs)
loop.train_epoch = _counting
def _kill_at(module, name, nth, when="before", match=""):
    mod = importlib.import_module(module)
    orig, seen = getattr(mod, name), [0]
    def hooked(*args, **kwargs):
        hit = _epoch[0] == 2 and (match in str(args[0]) if args else not match)
        seen[0] += hit
        if hit and seen[0] == nth and when == "before":
            os.kill(os.getpid(), signal.SIGKILL)
        out = orig(*args, **kwargs)
        if hit and seen[0] == nth and when == "after":
            os.kill(os.getpid(), signal.SIGKILL)
        return out
    setattr(mod, name, hooked)
"""

KILL_POINTS = {
    # the 3rd dead-zone update of the (default) NumPy epoch: weights changed only in its working copies
    "mid-training": KILL_AT + '_kill_at("hcdrnn.optim.array_numpy", "_update", 3)',
    # inside the epoch's one batched evaluation of every split (evaluate_splits -> the default
    # NumPy forward pass)
    "mid-evaluation": KILL_AT + '_kill_at("hcdrnn.train.fast", "numpy_predict", 1)',
    "events-not-flushed": KILL_AT + '_kill_at("hcdrnn.train.loop", "_log_epoch", 1, "after")',
    "before-last-pt": KILL_AT + '_kill_at("hcdrnn.train.loop", "save_checkpoint", 1, match="last.pt")',
    "after-last-pt": KILL_AT + '_kill_at("hcdrnn.train.loop", "save_checkpoint", 1, "after", match="last.pt")',
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
@pytest.mark.slow
def test_sigkill_during_epoch_then_resume_is_bit_identical(setup, tmp_path, point, fork_python):
    """SIGKILL at a named point of epoch 2, then resume at once: the checkpoints load, at most one
    epoch of events is ahead of them, and the resumed run is the uninterrupted one bit for bit."""
    data, toml, ref = setup
    out = tmp_path / "killed"
    run_killed(fork_python, cli(data, toml, out), tmp_path / "killed.log", KILL_POINTS[point])
    ckpts = all_checkpoints_load(out)
    done = ckpts["last.pt"]["epoch"]
    assert done == (2 if point == "after-last-pt" else 1)
    # at most one epoch lost: events reach disk before the checkpoint that covers them, and an
    # epoch's events are written only after the previous epoch's checkpoint
    logged = max((s for s, _ in tb_scalars(out / "tb")), default=0)
    assert done <= logged <= done + 1
    assert train.main(resume_cli(data, out)) == 0
    assert_same_run(ref, out)


def die_in_write(match: str, nth: int) -> str:
    """A hook that SIGKILLs the run half-way through writing the ``nth`` checkpoint whose temp file
    name contains ``match``: half the bytes are in the temp file and on disk."""
    return f"""
import io, os, signal, torch
_save, _seen = torch.save, [0]
def _dying_save(obj, f, *args, **kwargs):
    target = os.readlink(f"/proc/self/fd/{{f.fileno()}}") if hasattr(f, "fileno") else ""
    if {match!r} in target:
        _seen[0] += 1
        if _seen[0] == {nth}:
            buf = io.BytesIO()
            _save(obj, buf, *args, **kwargs)
            f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            f.flush()
            os.fsync(f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
    return _save(obj, f, *args, **kwargs)
torch.save = _dying_save
"""


# Dies after the temp file of the first last.pt is complete and fsync-ed, just before the rename.
DIE_BEFORE_RENAME = """
import os, signal
_replace = os.replace
def _dying_replace(src, dst, *args, **kwargs):
    if ".last.pt." in str(src):
        os.kill(os.getpid(), signal.SIGKILL)
    return _replace(src, dst, *args, **kwargs)
os.replace = _dying_replace
"""


def run_killed(fork_python, argv: list[str], log: Path, prelude: str) -> None:
    """Run :func:`spawn`; it must die of SIGKILL."""
    status = fork_python.wait(spawn(fork_python, argv, log, prelude), timeout=120)
    assert status == -signal.SIGKILL, (status, log.read_text()[-2000:])


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to name the file being written")
@pytest.mark.slow
def test_kill_inside_checkpoint_writes_keeps_previous_checkpoint(setup, tmp_path, fork_python):
    """Three kills inside checkpoint writes, each restarted at once, then a resume: (1) half-way
    through the run's 2nd last.pt; (2) half-way through the first checkpoint the resumed run writes;
    (3) after the next resume's last.pt temp file is complete, before its rename. Each time every
    checkpoint still loads and is the previous one; the final resume is the uninterrupted run, its
    TensorBoard scalars included (the four runs start within seconds of each other)."""
    data, toml, ref = setup
    out = tmp_path / "torn"
    run_killed(fork_python, cli(data, toml, out), tmp_path / "torn1.log", die_in_write(".last.pt.", 2))
    assert list(out.glob(".last.pt.*.tmp")), "the hook should have left a half-written temp file"
    assert all_checkpoints_load(out)["last.pt"]["epoch"] == 1  # the previous checkpoint, intact
    run_killed(fork_python, resume_cli(data, out), tmp_path / "torn2.log", die_in_write(".pt.", 1))
    assert list(out.glob(".*.pt.*.tmp")), "the hook should have left a half-written temp file"
    assert all_checkpoints_load(out)["last.pt"]["epoch"] == 1
    run_killed(fork_python, resume_cli(data, out), tmp_path / "torn3.log", DIE_BEFORE_RENAME)
    assert list(out.glob(".last.pt.*.tmp")), "the complete temp file should be left unrenamed"
    assert all_checkpoints_load(out)["last.pt"]["epoch"] == 1
    assert train.main(resume_cli(data, out)) == 0
    assert_same_run(ref, out)


def test_resumed_event_file_is_read_after_a_killed_runs_file_of_the_same_second(tmp_path):
    """A killed run's event file (steps 1-3) named as by another process in the same second, with a
    pid that sorts after this one's: the resumed writer (purge from step 3) is still read after it,
    so TensorBoard shows steps 1-2 of the killed run and 3-4 of the resumed one, each once."""
    from torch.utils.tensorboard import SummaryWriter

    from hcdrnn.train.events import newest_event_second, open_summary_writer

    logdir = tmp_path / "tb"
    killed = SummaryWriter(str(logdir))
    for step in (1, 2, 3):
        killed.add_scalar("train/mse", float(step), step)
    killed.close()
    (old,) = logdir.glob("events.*")
    # one second ahead of the clock and pid 99999999: without the wait, a new file sorts before it
    second = int(time.time()) + 1
    old.rename(logdir / f"events.out.tfevents.{second:010d}.{os.uname().nodename}.99999999.0")
    assert newest_event_second(logdir) == second
    resumed = open_summary_writer(logdir, purge_step=3)
    for step in (3, 4):
        resumed.add_scalar("train/mse", 10.0 * step, step)
    resumed.close()
    assert tb_scalars(logdir) == [(1, 1.0), (2, 2.0), (3, 30.0), (4, 40.0)]
