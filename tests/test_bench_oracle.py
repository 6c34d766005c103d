"""bench/bench_oracle.py: the cut experiments are the paths' first samples; a tiny run prints both rows."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bench_oracle  # noqa: E402

from hcdrnn.experiments import tracking  # noqa: E402


@pytest.mark.parametrize("name", ["sinusoid", "step"])
def test_first_samples_are_the_paths_start(name):
    exp = tracking.EXPERIMENTS[name]
    cut = bench_oracle.first_samples(exp, 7, 0.01)
    full, short = exp.path(0.01), cut.path(0.01)
    assert len(short) == 7
    assert torch.allclose(short.pose, full.pose[:7], rtol=0, atol=1e-15)
    assert torch.allclose(cut.sample(0.01, after=3).pose, exp.sample(0.01, after=3).pose[:10], rtol=0, atol=1e-15)


def test_tiny_run_writes_both_rows(tmp_path, capsys):
    out = tmp_path / "oracle.md"
    assert bench_oracle.main(["--steps", "2", "--batch", "1", "--out", str(out)]) == 0
    rows = [line for line in out.read_text().splitlines() if line.startswith("| 1 |")]
    assert len(rows) == 2 and "fast" in rows[0] and "autograd" in rows[1]
    assert float(rows[0].split("|")[-2]) <= 1e-9  # the same forces on both paths


def test_bad_steps_exit():
    with pytest.raises(SystemExit, match="--steps"):
        bench_oracle.main(["--steps", "1"])
