"""Benchmark the Monte-Carlo study: scenarios/s as one batched closed loop against a per-scenario loop.

Run: ``python bench/bench_monte_carlo.py [--scenarios 200] [--loop 10] [--duration 0.2] [--no-nmpc]``.
Both modes run :func:`hcdrnn.experiments.monte_carlo.run_chunk` (the study's own task) on the same
scenarios of ``configs/monte_carlo/default.toml``'s ranges: once with all ``--scenarios`` in one
batch (one :class:`~hcdrnn.plant.PlantBatch` simulation, per-row pulses and noise), and once per
scenario for the first ``--loop`` of them (the rate is per scenario, so the loop need not run all).
Then the same for the HCDRNN-NMPC when its checkpoint exists (fewer scenarios and steps: it is slow),
and the plant alone: RK4 steps of a ``PlantBatch`` against the nominal plant at the same batch.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import torch

from hcdrnn.experiments import monte_carlo as mc
from hcdrnn.plant import PlantBatch, default_params, rk4_step
from hcdrnn.plant.trajectories import HOME_POSE


def scenario_rate(controller: str, scenarios, duration: float, batched: bool, checkpoints: str, data: str) -> float:
    """Scenarios per second of ``controller`` over ``scenarios``, batched or one at a time."""
    payload = {"controller": controller, "path": "sinusoid", "duration": duration, "checkpoints": checkpoints,
               "data": data}
    chunks = [scenarios] if batched else [[s] for s in scenarios]
    mc.run_chunk({**payload, "scenarios": [asdict(scenarios[0])]})  # warm-up: model loading, caches
    start = time.perf_counter()
    for chunk in chunks:
        mc.run_chunk({**payload, "scenarios": [asdict(s) for s in chunk]})
    return len(scenarios) / (time.perf_counter() - start)


def plant_rate(batch: int, per_row: bool, min_time: float = 1.0) -> float:
    plant = default_params()
    g = torch.Generator().manual_seed(0)
    q = torch.tensor(HOME_POSE, dtype=torch.float64) + 0.05 * torch.randn(batch, 6, generator=g, dtype=torch.float64)
    qd = torch.randn(batch, 6, generator=g, dtype=torch.float64)
    f = torch.full((batch, 6), 6.0, dtype=torch.float64)
    params = PlantBatch(plant, 0.8 + 0.4 * torch.rand(batch, generator=g, dtype=torch.float64)) if per_row else plant
    rk4_step(q, qd, f, 0.01, params, substeps=2)
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_time:
        rk4_step(q, qd, f, 0.01, params, substeps=2)
        calls += 1
    return calls * batch / elapsed


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--scenarios", type=int, default=200, help="batch of the cheap controller (default %(default)s)")
    p.add_argument("--loop", type=int, default=10, help="scenarios run one at a time (default %(default)s)")
    p.add_argument("--duration", type=float, default=0.2, help="s of path (27) per scenario (default %(default)s)")
    p.add_argument("--controller", default="pid", help="controller identifier (default %(default)s)")
    p.add_argument("--nmpc", default="hcdrnn_nmpc", help="NMPC controller to time as well (default %(default)s)")
    p.add_argument("--nmpc-scenarios", type=int, default=50)
    p.add_argument("--nmpc-loop", type=int, default=2)
    p.add_argument("--nmpc-duration", type=float, default=0.05)
    p.add_argument("--no-nmpc", action="store_true")
    p.add_argument("--checkpoints", default="checkpoints")
    p.add_argument("--data", default="data/stewart.h5")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    study = mc.load_study(Path(__file__).resolve().parents[1] / "configs" / "monte_carlo" / "default.toml")
    rows = []
    runs = [(args.controller, args.scenarios, args.loop, args.duration)]
    if not args.no_nmpc:
        try:
            mc.check_available(mc.Study(controllers=(args.nmpc,)), args.checkpoints, args.data)
            runs.append((args.nmpc, args.nmpc_scenarios, args.nmpc_loop, args.nmpc_duration))
        except Exception as exc:  # noqa: BLE001 - no checkpoint: time the cheap controller only
            print(f"skipping {args.nmpc}: {exc}")
    for name, n, loop, duration in runs:
        scen = mc.draw_scenarios(study, range(n))
        batched = scenario_rate(name, scen, duration, True, args.checkpoints, args.data)
        looped = scenario_rate(name, scen[:loop], duration, False, args.checkpoints, args.data)
        steps = int(round(duration / mc.DT)) + 1
        rows.append((name, n, loop, steps, batched, looped))
    plant = [(n, plant_rate(n, False), plant_rate(n, True)) for n in (args.scenarios, 4096)]
    print(f"torch {torch.__version__}, {args.threads} thread(s), float64; path (27), scenarios of default.toml")
    print(f"{'controller':<16} {'steps':>5} {'batch':>6} {'batched (sc/s)':>15} {'loop (sc/s)':>12} {'ratio':>8}")
    for name, n, loop, steps, b, lp in rows:
        print(f"{name:<16} {steps:>5} {n:>6} {b:>15,.2f} {lp:>12,.3f} {b / lp:>7.1f}x   (loop over {loop})")
    print(f"{'plant RK4 step':<16} {'batch':>6} {'nominal (rows/s)':>17} {'PlantBatch (rows/s)':>20} {'ratio':>7}")
    for n, nominal, per_row in plant:
        print(f"{'':<16} {n:>6} {nominal:>17,.0f} {per_row:>20,.0f} {per_row / nominal:>6.2f}x")


if __name__ == "__main__":
    main()
