"""How the NMPCs are posed, measured: horizons, pre-history, end-of-path preview (docs/nmpc-formulation.md).

Runs the chosen NMPCs of :func:`hcdrnn.experiments.tracking.controller_factories` over a grid of
``(H_p, H_u)`` on one or more experiments (batched, one process) and prints one row per controller,
horizon and experiment: IAE over x, y, z (whole run, before and after ``START_TRANSIENT``), the force
effort (mean Σ|ΔF| per sample), the largest force step and the share of force steps that change sign,
the mean solve time per step (ms, the experiments batched), and whether the run left the workspace.

The horizons are chosen on the ``tuning`` paths, which are none of the paper's experiments (the
two-frequency family of eq. 28 at ω₁ = 2.5, ω₂ = 1.5 rad/s, 2.5 s; and ``tuning_steps``, three
steps from home at rest; ``tuning_disturbance``, the first with 0.3 N on leg 4 over 0.8–1.3 s), so
that nothing is tuned on the experiments that the tables report::

    python bench/nmpc_formulation.py --controllers arx_mpc --hp 10 --hu 2 5 10
    python bench/nmpc_formulation.py --experiments sinusoid --prehistory 0 --preview 0   # the old setting
"""

from __future__ import annotations

import argparse
import math
import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hcdrnn.control import Pulse  # noqa: E402
from hcdrnn.control.registry import (  # noqa: E402
    check_controllers,
    get_controller,
    list_controllers,
    load_control_models,
)
from hcdrnn.experiments import tracking  # noqa: E402
from hcdrnn.parallel import limit_threads  # noqa: E402
from hcdrnn.plant.params import default_params  # noqa: E402
from hcdrnn.plant.trajectories import HOME_POSE, Trajectory, paper_two_frequency, time_grid  # noqa: E402

TUNING = tracking.Experiment("tuning", "two-frequency family, ω₁ = 2.5, ω₂ = 1.5 rad/s (tuning only)",
                             partial(paper_two_frequency, omega1=2.5, omega2=1.5))


def tuning_steps(dt: float = 0.01, *, t0: float = 0.0, duration: float = 2.0) -> Trajectory:
    """Steps from home at rest, none of eq. (29)'s: +4 cm on y at 0.3 s, −3 cm on x at 1.0 s, +2 cm on z at 1.5 s."""
    t = t0 + time_grid(duration, dt)
    pose = torch.tensor(HOME_POSE, dtype=torch.float64).repeat(len(t), 1)
    for axis, height, start in ((1, 0.04, 0.3), (0, -0.03, 1.0), (2, 0.02, 1.5)):
        pose[:, axis] += height * (t >= start - 1e-9).to(t.dtype)
    return Trajectory(t, pose, torch.zeros_like(pose), torch.zeros_like(pose), "tuning_steps")


TUNING_STEPS = tracking.Experiment("tuning_steps", "steps from home at rest (tuning only)", tuning_steps,
                                   start_on_path=False)
def force_stats(forces: np.ndarray) -> dict[str, float]:
    """Effort (mean Σ|ΔF| per sample), largest |ΔF| and the share of ΔF that reverse the previous step's sign."""
    d = np.diff(forces, axis=0)  # (N−1, 6)
    flips = (d[1:] * d[:-1] < 0).sum() / max(1, d[1:].size)
    return {"effort": float(np.abs(d).sum(-1).mean()), "max |dF|": float(np.abs(d).max()), "sign flips": float(flips)}


TUNING_DISTURBANCE = tracking.Experiment("tuning_disturbance", "tuning path with 0.3 N on leg 4, 0.8–1.3 s",
                                         TUNING.path, disturbances=(Pulse(leg=4, amplitude=0.3, start=0.8, end=1.3),))


def study(controllers, experiments, grid, prehistory, preview, checkpoints="checkpoints", data="data/stewart.h5",
          **setup):
    """Rows of metrics for every controller × (H_p, H_u) × experiment."""
    from hcdrnn.data.dataset import load_dataset

    plant = default_params()
    specs = [get_controller(c) for c in check_controllers(controllers)]
    models = load_control_models(checkpoints, [c for s in specs for c in s.checkpoints])
    dataset = load_dataset(Path(data))
    rows = []
    for hp, hu in grid:
        horizons = {} if hp is None else {c: (hp, hu) for c in controllers}
        options = tracking.NMPCSetup(horizons=horizons, prehistory=prehistory, **setup)
        makes = tracking.controller_factories(plant, models, dataset, setup=options)
        results = tracking.run_experiments(experiments, {c: makes[c] for c in controllers}, plant, preview=preview)
        for c, runs in results.items():
            for e, r in zip(experiments, runs):
                m = tracking.metrics(r)
                problem = getattr(makes[c](r.forces[0, :1], e), "problem", None)  # the horizons it ran with
                rows.append({"controller": get_controller(c).label, "H_p": getattr(problem, "hp", "–"),
                             "H_u": getattr(problem, "hu", "–"), "experiment": e.name,
                             "IAE": m["IAE xyz"] if not r.failure else math.nan,
                             "IAE start": m[f"IAE xyz t < {tracking.START_TRANSIENT} s"],
                             "IAE steady": m[f"IAE xyz t >= {tracking.START_TRANSIENT} s"],
                             **force_stats(r.forces[0].numpy()), "solve ms": m["solve mean (ms)"],
                             "fallbacks": m["fallbacks"],
                             "violations": m["force violations"], "failure": r.failure or ""})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", nargs="+", default=["oracle_nmpc", "arx_mpc", "hcdrnn_nmpc"],
                   help=f"controller identifiers: {', '.join(list_controllers())}")
    p.add_argument("--experiments", nargs="+", default=["tuning"],
                   help=f"tuning, tuning_steps, tuning_disturbance or any of {list(tracking.EXPERIMENTS)}")
    p.add_argument("--hp", nargs="+", type=int, default=None, help="H_p grid (default: each NMPC's own horizons)")
    p.add_argument("--hu", nargs="+", type=int, default=[2, 5, 10])
    p.add_argument("--prehistory", type=int, default=tracking.PREHISTORY_SAMPLES)
    p.add_argument("--preview", type=int, default=tracking.PATH_PREVIEW)
    p.add_argument("--array-state", choices=("carry", "initial"), default=tracking.ARRAY_STATE)
    p.add_argument("--disturbance-gain", type=float, default=tracking.DISTURBANCE_GAIN)
    p.add_argument("--checkpoints", default="checkpoints", help="folder holding the control zoo (*_hp10)")
    p.add_argument("--arx-lags", nargs=2, type=int, default=tracking.ARX_LAGS, metavar=("N_Y", "N_U"))
    p.add_argument("--disturbance-profile", choices=("integrating", "constant"), default="integrating")
    args = p.parse_args(argv)
    limit_threads(1)  # torch and NumPy's BLAS
    known = {e.name: e for e in (TUNING, TUNING_STEPS, TUNING_DISTURBANCE)} | tracking.EXPERIMENTS
    unknown = [e for e in args.experiments if e not in known]
    if unknown:
        p.error(f"unknown experiment(s) {unknown}; choose from {list(known)}")
    grid = [(None, None)] if args.hp is None else [(hp, hu) for hp in args.hp for hu in args.hu if hu <= hp]
    rows = study(args.controllers, [known[e] for e in args.experiments], grid, args.prehistory, args.preview,
                 checkpoints=args.checkpoints, array_state=args.array_state, disturbance_gain=args.disturbance_gain,
                 disturbance_profile=args.disturbance_profile, arx_lags=tuple(args.arx_lags))
    cols = ["controller", "H_p", "H_u", "experiment", "IAE", "IAE start", "IAE steady", "effort", "max |dF|",
            "sign flips", "solve ms", "fallbacks", "violations", "failure"]
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for r in rows:
        cells = [f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
