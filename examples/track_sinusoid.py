"""Track the paper's sinusoid (27) with the shipped HCDRNN-NMPC in a simulation loop of one's own.

    python examples/track_sinusoid.py [--steps 100] [--checkpoints checkpoints] [--controller hcdrnn_nmpc]
                                      [--data data/stewart.h5]

The loop is plain: the plant's RK4 step (:func:`hcdrnn.plant.rk4_step`) integrates the platform
over each sample with the force held, and the controller sees only the measured pose and rate and
the reference poses of the next ``H_p`` samples. Prints the IAE (eq. 25: mean ``|R − Y|`` over x,
y, z) and the force range.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from hcdrnn.control import list_controllers, load_controller
from hcdrnn.plant import default_params, rk4_step
from hcdrnn.plant.trajectories import paper_sinusoid


def track(steps: int = 100, checkpoints: str = "checkpoints", controller: str = "hcdrnn_nmpc",
          prehistory: int = 20, data: str = "data/stewart.h5") -> dict[str, float]:
    """Run the loop for ``steps`` samples; return the IAE over x, y, z (m) and the force range (N).

    ``prehistory``: samples of the path's own past the NMPC's predictor starts from (the experiments
    use 20; 0: the plant at rest before t = 0).
    """
    dt, plant = 0.01, default_params()
    past = paper_sinusoid(dt, t0=-prehistory * dt, duration=prehistory * dt) if prehistory else None
    ctrl = load_controller(controller, checkpoints, plant=plant, data=data, prehistory=past)  # data: ARX, TS fuzzy
    path = paper_sinusoid(dt, duration=(steps - 1 + ctrl.horizon) * dt)  # the reference H_p samples past the run
    pose, rate = path.pose[0].numpy(), path.pose_dot[0].numpy()  # the platform starts on the path
    errors, forces = [], []
    for k in range(steps):
        window = path.pose[k : k + ctrl.horizon + 1].numpy()  # reference now and H_p samples ahead
        force = ctrl.step(pose, window, pose_rate=rate)  # (6,) N, held over the next dt
        errors.append(window[0, :3] - pose[:3])
        forces.append(force)
        q, qd = rk4_step(torch.from_numpy(pose), torch.from_numpy(rate), torch.from_numpy(force), dt, plant)
        pose, rate = q.numpy(), qd.numpy()
    forces = np.array(forces)
    return {"IAE xyz (m)": float(np.abs(np.array(errors)).mean()), "F min (N)": float(forces.min()),
            "F max (N)": float(forces.max())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100, help="samples of 0.01 s to run (default %(default)s)")
    p.add_argument("--checkpoints", default="checkpoints", help="folder of the control checkpoints")
    p.add_argument("--data", default="data/stewart.h5", help="dataset (for arx_mpc and fuzzy_nmpc only)")
    p.add_argument("--controller", default="hcdrnn_nmpc", choices=list_controllers(nmpc=True), metavar="ID",
                   help="an NMPC of the registry (default %(default)s)")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps must be >= 1")
    torch.set_num_threads(1)
    out = track(args.steps, args.checkpoints, args.controller, data=args.data)
    print(f"{args.controller}, {args.steps} steps of path (27): "
          + ", ".join(f"{k} {v:.3g}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
