"""Benchmark the plant: batched inverse dynamics and forward simulation against a per-sample loop.

Run: ``python bench/bench_plant.py [--threads 1] [--batch 4096] [--compile]``. Prints samples/s of
inverse dynamics and sample-steps/s of forward simulation (one RK4 sample interval with the default
substeps), at batch 1 and at a large batch, beside a Python loop over samples; eager calls without
autograd on batches up to ``hcdrnn.plant.ops.NUMPY_MAX_BATCH`` run on the NumPy path.
"""

from __future__ import annotations

import time

import torch

from hcdrnn.errors import ArgumentParser, HcdrnnError, positive, report
from hcdrnn.plant import default_params, inverse_dynamics, rk4_step
from hcdrnn.plant.trajectories import HOME_POSE


def rate(fn, items: int, min_time: float = 1.0) -> float:
    """Items per second of ``fn`` (repeated for at least ``min_time`` s, after one warm-up call)."""
    fn()
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_time:
        fn()
        calls += 1
    return calls * items / elapsed


def states(n: int):
    g = torch.Generator().manual_seed(0)
    q = torch.tensor(HOME_POSE, dtype=torch.float64) + 0.05 * torch.randn(n, 6, generator=g, dtype=torch.float64)
    return q, torch.randn(n, 6, generator=g, dtype=torch.float64), torch.randn(n, 6, generator=g, dtype=torch.float64)


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=positive(int), default=1, help="torch threads (default 1: one core)")
    parser.add_argument("--batch", type=positive(int), default=4096, help="large batch size (default %(default)s)")
    parser.add_argument("--loop", type=positive(int), default=256, help="samples in the Python-loop baseline")
    parser.add_argument("--substeps", type=positive(int), default=2, help="RK4 substeps per sample interval")
    parser.add_argument("--dt", type=positive(float), default=0.01, help="sample interval in s (default %(default)s)")
    parser.add_argument("--compile", action="store_true",
                        help="also time torch.compile'd inverse dynamics and forward simulation (a minute or more of compilation)")
    args = parser.parse_args(argv)
    try:
        bench(args)
    except HcdrnnError as exc:
        return report(exc)
    return 0


def bench(args) -> None:
    torch.set_num_threads(args.threads)
    plant = default_params()
    force = torch.full((1, 6), 6.0, dtype=torch.float64)
    rows = []
    q, qd, qdd = states(args.loop)
    id_loop = rate(lambda: [inverse_dynamics(q[i : i + 1], qd[i : i + 1], qdd[i : i + 1], plant, check=False)
                            for i in range(args.loop)], args.loop)
    sim_loop = rate(lambda: [rk4_step(q[i : i + 1], qd[i : i + 1], force, args.dt, plant, substeps=args.substeps)
                             for i in range(args.loop)], args.loop)
    rows.append(("inverse dynamics", "loop", 1, id_loop, 1.0))
    for n in (1, args.batch):
        q, qd, qdd = states(n)
        r = rate(lambda: inverse_dynamics(q, qd, qdd, plant, check=False), n)
        rows.append(("inverse dynamics", "batched", n, r, r / id_loop))
    if args.compile:
        fn = torch.compile(lambda a, b, c: inverse_dynamics(a, b, c, plant, check=False), dynamic=False)
        r = rate(lambda: fn(q, qd, qdd), args.batch)
        rows.append(("inverse dynamics", "compiled", args.batch, r, r / id_loop))
    rows.append(("forward simulation", "loop", 1, sim_loop, 1.0))
    for n in (1, args.batch):
        q, qd, _ = states(n)
        f = force.expand(n, 6)
        r = rate(lambda: rk4_step(q, qd, f, args.dt, plant, substeps=args.substeps), n)
        rows.append(("forward simulation", "batched", n, r, r / sim_loop))
    if args.compile:
        fn = torch.compile(lambda a, b, c: rk4_step(a, b, c, args.dt, plant, substeps=args.substeps), dynamic=False)
        r = rate(lambda: fn(q, qd, f), args.batch)
        rows.append(("forward simulation", "compiled", args.batch, r, r / sim_loop))
    print(f"torch {torch.__version__}, {args.threads} thread(s), float64, RK4 substeps={args.substeps}")
    print(f"{'operation':<20} {'mode':<8} {'batch':>7} {'rate (/s)':>14} {'vs loop':>9}")
    for op, mode, n, r, ratio in rows:
        unit = "samples" if op.startswith("inverse") else "sample-steps"
        print(f"{op:<20} {mode:<8} {n:>7} {r:>14,.0f} {ratio:>8.1f}x  {unit}")


if __name__ == "__main__":
    raise SystemExit(main())
