"""Sweep throughput: trials per hour of a 12-trial sweep of tiny models, process pool against one
trial at a time, in one run (so both see the same machine load).

* **one at a time**: ``--max-concurrent 1``, every trial in this process, one after the other;
* **process pool**: the local backend's spawn pool of ``--workers`` processes (default: the CPU count),
  one torch thread each (what ``train.py --sweep`` runs by default);
* **ray** (``--ray``): the Ray backend on a local Ray of ``--workers`` CPUs (start-up included).

Stacking trials into one batched model is not implemented (hcdrnn/train/sweep.py says why), so there
is no stacked row. The dataset is generated small (``--trajectories``, ``--duration``), so that
per-trial overheads (process start, imports, checkpoints, TensorBoard) weigh as in a real sweep of
small models.

    python bench/bench_sweep.py [--workers N] [--epochs 2] [--trajectories 6] [--duration 2] [--ray]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.train.sweep import run_sweep

SWEEP = """
model_name = "predictor_array"
[model]
member = "hcdrnn"
[train]
epochs = {epochs}
[sweep]
method = "grid"
seeds = [0, 1, 2, 3]
[sweep.parameters]
"model.member_options.hidden" = [3, 5, 7]
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, default=os.cpu_count())
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--trajectories", type=int, default=6)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--ray", action="store_true", help="also time the Ray backend (local Ray)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds = generate_dataset(None, GeneratorConfig(trajectories=args.trajectories, duration=args.duration,
                                                    paper_paths=False), progress=False)
        data = tmp / "data.h5"
        save_dataset(ds, data)
        sweep = tmp / "bench.toml"
        sweep.write_text(SWEEP.format(epochs=args.epochs))
        modes = [("one at a time", "local", 1), (f"process pool ({args.workers})", "local", args.workers)]
        if args.ray:
            modes.append((f"ray, local ({args.workers})", "ray", args.workers))
        rows = []
        for label, backend, workers in modes:
            t0 = time.perf_counter()
            summary = run_sweep(sweep, data, tmp / label.split()[0], backend=backend, max_concurrent=workers, progress=False)
            seconds = time.perf_counter() - t0
            n_done = int((summary["status"] == "done").sum())
            rows.append((label, n_done, seconds, 3600 * n_done / seconds))
            print(f"{label}: {n_done} trials in {seconds:.1f} s", flush=True)
    base = rows[0][3]
    print(f"\n{len(summary)}-trial sweep, {args.epochs} epochs, {args.trajectories} trajectories of {args.duration} s, "
          f"{os.cpu_count()} CPUs\n")
    print("| mode | trials | wall (s) | trials/hour | vs one at a time |")
    print("|---|---|---|---|---|")
    for label, n, s, rate in rows:
        print(f"| {label} | {n} | {s:.1f} | {rate:.0f} | {rate / base:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
