"""Closed-loop NMPC step times: what a real-time loop at t_s = 10 ms sees, binding limits included.

Run: ``python bench/bench_closed_loop.py [--checkpoint checkpoints/hcdrnn_hp10] [--data data/stewart.h5]
[--controller hcdrnn_nmpc] [--repeats 1]``.

The controller of the experiments (``tracking.controller_factories``: on the checkpoint's array, or on a
model fitted on the dataset's training split, ``arx_mpc``, ``fuzzy_nmpc``) runs every paper path at B = 1
(``run_experiment``), then all of them as one batch (B = 4, ``run_experiments``, as ``evaluate.py`` runs
them). Per run the script prints the median, p99 and maximum of the controller's step time (observation,
solve and bookkeeping: ``StepInfo.solve_time``, wall clock), the same of the step's thread CPU time
(what the step computed, without the time the machine gave to other work: on a shared machine the
wall-clock tail moves with every preemption), and the closed-loop IAE over x, y, z, so that a change of
solver can be checked to leave the loop's numbers alone while it moves the tail of the step times. On
one thread. ``bench/bench_nmpc.py`` times the solve alone, against IPOPT.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from hcdrnn.control.registry import get_controller
from hcdrnn.data import load_dataset
from hcdrnn.errors import ArgumentParser, ConfigError, HcdrnnError, positive, report
from hcdrnn.experiments.tracking import EXPERIMENTS, controller_factories, metrics, run_experiment, run_experiments
from hcdrnn.train import build_from_checkpoint, load_checkpoint


def quantiles(seconds) -> str:
    """Median, p99 and maximum of step times given in s, in ms."""
    x = np.asarray(seconds) * 1e3
    return f"{np.median(x):7.3f} {np.percentile(x, 99):7.3f} {x.max():7.3f}"


def step_times(result) -> str:
    """:func:`quantiles` of a run's controller steps (``StepInfo.solve_time``)."""
    return quantiles([info.solve_time for info in result.infos])


def cpu_timed(make, sink: list):
    """``make`` whose controllers append each step's thread CPU time (s) to ``sink``."""
    def build(*args, **kwargs):
        controller = make(*args, **kwargs)
        step = controller.step

        def timed(*a, **k):
            start = time.thread_time()
            out = step(*a, **k)
            sink.append(time.thread_time() - start)
            return out

        controller.step = timed
        return controller

    return build


def run(args) -> None:
    torch.set_num_threads(1)
    path = Path(args.checkpoint)
    array = build_from_checkpoint(load_checkpoint(path / "best.pt" if path.is_dir() else path))
    data = load_dataset(args.data)
    plant = data.plant
    makes = controller_factories(plant, {path.stem if path.is_file() else path.name: array}, data)
    if args.controller not in makes:
        raise ConfigError(f"--controller {args.controller!r} is not built on {args.checkpoint}; choose from {sorted(makes)}")
    make = makes[args.controller]
    source = args.data if get_controller(args.controller).needs_dataset else args.checkpoint
    print(f"{args.controller} on {source}: step time median / p99 / max (ms, wall clock), the same in thread CPU "
          "time, IAE xyz (m)")
    for rep in range(1, args.repeats + 1):
        for name, exp in EXPERIMENTS.items():
            cpu: list[float] = []
            result = run_experiment(exp, cpu_timed(make, cpu), plant)
            print(f"run {rep}  B = 1  {name:14s} {step_times(result)}  cpu {quantiles(cpu)}  "
                  f"{metrics(result)['IAE xyz']:.12e}", flush=True)
        cpu = []
        results = run_experiments(list(EXPERIMENTS.values()), {args.controller: cpu_timed(make, cpu)}, plant)
        iae = " ".join(f"{metrics(r)['IAE xyz']:.12e}" for r in results[args.controller])
        print(f"run {rep}  B = 4  {'all paths':14s} {step_times(results[args.controller][0])}  cpu {quantiles(cpu)}  "
              f"{iae}", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="bench_closed_loop", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="checkpoints/hcdrnn_hp10", help="control array (dir or best.pt)")
    p.add_argument("--data", default="data/stewart.h5",
                   help="dataset whose plant runs the loops (and whose training split arx_mpc, fuzzy_nmpc fit)")
    p.add_argument("--controller", default="hcdrnn_nmpc",
                   help="registry name of a controller on that array or on the dataset")
    p.add_argument("--repeats", type=positive(int), default=1, help="runs of the whole set (default 1)")
    args = p.parse_args(argv)
    try:
        run(args)
    except HcdrnnError as exc:
        return report(exc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
