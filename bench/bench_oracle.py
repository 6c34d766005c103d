"""Oracle NMPC step time: the plant's fast path (``PlantPredictor.linearise``, NumPy solver) against autograd.

The oracle of ``hcdrnn.experiments.tracking.controller_factories`` ((H_p, H_u) = (10, 10), one
Gauss–Newton iteration per sample) runs the closed loop twice per batch, once as shipped (``fast``:
Ŷ and ∂Ŷ/∂U by forward sensitivities through the RK4 rollout, the NumPy solver) and once with
``NMPCProblem(fast=False)`` (reverse-mode autograd over H_p·6 replicas, the torch solver):

* ``--batch 1``: path (27) alone; ``--batch 4``: the experiments' batch (paths (27), (28), (29) and the
  disturbance test as four rows of one controller, as ``tracking.run_experiments`` runs them);
  each on the first ``--steps`` samples;
* per batch and path: median and p99 wall time per control step (the solve of all rows), the
  speed-up, and the largest force difference between the two runs relative to the largest force;
* ``--iae``: both on the whole path (27), the IAE xyz (eq. 25) of each to 10 digits.

    python bench/bench_oracle.py [--steps 50] [--batch 1 4] [--iae] [--out results/bench_oracle.md]

One torch and one BLAS thread (``hcdrnn.parallel.limit_threads``); times are wall-clock, so a loaded
machine inflates both paths alike.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
from pathlib import Path

import numpy as np
import torch

from hcdrnn.errors import ConfigError
from hcdrnn.experiments import tracking
from hcdrnn.parallel import limit_threads
from hcdrnn.plant import default_params

ORACLE = "oracle_nmpc"  # registry identifier
BATCHES = {1: ("sinusoid",), 4: ("sinusoid", "two_frequency", "step", "disturbance")}


def oracle_factory(plant, fast: bool):
    """The experiments' oracle factory, its problem on the fast path or on autograd (``fast=False``)."""
    make = tracking.controller_factories(plant, {}, None)[ORACLE]

    def build(u0, exp=None):
        ctrl = make(u0, exp)
        ctrl.problem.fast = fast
        return ctrl
    build.nmpc = True
    return build


def first_samples(exp: tracking.Experiment, steps: int, dt: float) -> tracking.Experiment:
    """``exp`` cut to its first ``steps`` samples (its formula continues past them as the preview)."""
    full = exp.path

    def path(dt_, t0=0.0, duration=(steps - 1) * dt):
        return full(dt_, t0=t0, duration=duration)
    cut = dataclasses.replace(exp, path=path)
    if len(cut.path(dt)) != steps:
        raise ConfigError(f"cannot cut {exp.name!r} to {steps} samples")
    return cut


def run(plant, exps, fast: bool) -> tuple[np.ndarray, torch.Tensor, list]:
    """Step times (s), requested forces of every row (rows, N, 6) and the per-row results."""
    results = tracking.run_experiments(exps, {ORACLE: oracle_factory(plant, fast)}, plant)[ORACLE]
    times = np.array([i.solve_time for i in results[0].infos])
    n = min(len(r.requested[0]) for r in results)
    return times, torch.cat([r.requested[:, :n] for r in results]), results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=50, help="closed-loop samples timed per batch")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 4], choices=sorted(BATCHES))
    ap.add_argument("--iae", action="store_true", help="also run the whole path (27) both ways and compare the IAE")
    ap.add_argument("--out", type=Path, help="also write the tables (Markdown) here")
    args = ap.parse_args(argv)
    if args.steps < 2:
        raise SystemExit("bench_oracle: --steps must be >= 2")
    limit_threads(1)
    plant, dt = default_params(), 0.01
    lines = [f"# Oracle NMPC, fast path vs autograd ({platform.processor() or platform.machine()}, "
             f"torch {torch.__version__}, 1 thread)", "",
             f"(H_p, H_u) = {tracking.ORACLE_HORIZONS}, {tracking.NMPC_ITERATIONS} Gauss–Newton iteration per sample, "
             f"first {args.steps} samples", "",
             "| B | path | median (ms) | p99 (ms) | speed-up (median) | max force difference (relative) |",
             "|---|---|---|---|---|---|"]
    for batch in args.batch:
        exps = [first_samples(tracking.EXPERIMENTS[name], args.steps, dt) for name in BATCHES[batch]]
        runs = {fast: run(plant, exps, fast) for fast in (True, False)}
        diff = float((runs[True][1] - runs[False][1]).abs().max() / runs[False][1].abs().max())
        med = {fast: float(np.median(t)) * 1e3 for fast, (t, _, _) in runs.items()}
        for fast, (t, _, _) in runs.items():
            label = "fast (sensitivities, NumPy solver)" if fast else "autograd (torch solver)"
            lines.append(f"| {batch} | {label} | {med[fast]:.1f} | {np.percentile(t, 99) * 1e3:.1f} | "
                         f"{med[False] / med[fast]:.2f}x | {diff:.1e} |")
        print("\n".join(lines[-2:]), flush=True)
    if args.iae:
        lines += ["", "| whole path (27) | IAE xyz (m) | steps | median step (ms) |", "|---|---|---|---|"]
        for fast in (True, False):
            times, _, (result,) = run(plant, [tracking.EXPERIMENTS["sinusoid"]], fast)
            iae = tracking.metrics(result)["IAE xyz"]
            lines.append(f"| {'fast' if fast else 'autograd'} | {iae:.10e} | {len(times)} | {np.median(times) * 1e3:.1f} |")
            print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print("\n" + text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
