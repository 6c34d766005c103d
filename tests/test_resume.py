"""Crash safety: SIGKILL a training run (at a random moment, or inside a checkpoint write), check that
every checkpoint still loads, resume it and get bit for bit the weights of an uninterrupted run.

The killed runs are real ``train.py`` subprocesses; the uninterrupted reference and the resumes run
in this process through ``train.main`` (same code path, one thread, CPU).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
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


def spawn(argv: list[str], prelude: str = "") -> subprocess.Popen:
    """``train.main(argv)`` in a fresh interpreter, after ``prelude`` (a hook) has run."""
    code = f"import sys\nsys.path.insert(0, {str(ROOT)!r})\n{prelude}\nimport train\nsys.exit(train.main({argv!r}))\n"
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def wait_for(pred, proc: subprocess.Popen, timeout: float = 60.0, poll: float = 0.005) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"training exited early with {proc.returncode}: {err.decode()[-2000:]}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail("training did not reach the expected point in time")
        time.sleep(poll)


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


def test_sigkill_at_random_moment_then_resume_is_bit_identical(setup, tmp_path):
    data, toml, ref = setup
    out = tmp_path / "killed"
    proc = spawn(cli(data, toml, out))
    wait_for(lambda: (out / "last.pt").exists(), proc)
    time.sleep(random.Random(20240611).uniform(0.0, 1.0))  # seeded: some moment in epochs 2-3
    assert proc.poll() is None, "the run finished before the kill; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    ckpts = all_checkpoints_load(out)
    done = ckpts["last.pt"]["epoch"]
    assert 1 <= done < EPOCHS
    # at most one epoch lost: events reach disk before the checkpoint that covers them, and an
    # epoch's events are written only after the previous epoch's checkpoint
    logged = max((s for s, _ in tb_scalars(out / "tb")), default=0)
    assert done <= logged <= done + 1
    assert train.main(resume_cli(data, out)) == 0
    assert_same_run(ref, out)


# Dies inside the write of the 2nd last.pt (epoch 2), after half the bytes reached the temp file;
# by then epoch 2's best.pt (written first) may already have been replaced.
DIE_IN_WRITE = """
import io, os, signal, torch
_save, _seen = torch.save, [0]
def _dying_save(obj, f, *args, **kwargs):
    target = os.readlink(f"/proc/self/fd/{f.fileno()}") if hasattr(f, "fileno") else ""
    if ".last.pt." in target:
        _seen[0] += 1
        if _seen[0] == 2:
            buf = io.BytesIO()
            _save(obj, buf, *args, **kwargs)
            f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            f.flush()
            os.fsync(f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
    return _save(obj, f, *args, **kwargs)
torch.save = _dying_save
"""


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to name the file being written")
def test_kill_inside_checkpoint_writes_keeps_previous_checkpoint(setup, tmp_path):
    """Two kills inside checkpoint writes, then a resume: (1) a hook SIGKILLs the run half-way
    through writing its 2nd last.pt; (2) the resumed run is SIGKILLed the moment its first checkpoint
    temp file shows up (a tight race, up to three tries until one kill lands inside a write).
    Each time every checkpoint still loads; the final resume is the uninterrupted run."""
    data, toml, ref = setup
    out = tmp_path / "torn"
    proc = spawn(cli(data, toml, out), prelude=DIE_IN_WRITE)
    proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL
    assert list(out.glob(".last.pt.*.tmp")), "the hook should have left a half-written temp file"
    assert all_checkpoints_load(out)["last.pt"]["epoch"] == 1  # the previous checkpoint, intact
    for _ in range(3):
        events = set((out / "tb").glob("events.*"))
        proc = spawn(resume_cli(data, out))
        seen = set(out.glob(".*.tmp"))  # stale ones, which the child removes first
        wait_for(lambda ev=events: bool(set((out / "tb").glob("events.*")) - ev), proc)  # the child is training
        wait_for(lambda old=seen: bool(set(out.glob(".*.tmp")) - old), proc, poll=0.0)  # spin: a write has begun
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        all_checkpoints_load(out)
        if set(out.glob(".*.tmp")) - seen or load_checkpoint(out / "last.pt")["epoch"] >= EPOCHS - 1:
            break  # the kill hit a write (a torn temp file is left), or no epochs are left to try
    assert train.main(resume_cli(data, out)) == 0
    assert_same_run(ref, out)
