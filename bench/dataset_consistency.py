"""Replay a dataset's recorded forces on the independent Lagrangian simulator of the tests.

Run: ``python bench/dataset_consistency.py data/stewart.h5 [--windows 8]`` (HDF5 or CSV; the file is
validated by :func:`hcdrnn.data.load_dataset` first). For each trajectory, from several start samples,
the simulator (built from the file's ``plant`` JSON alone) replays ``forces`` for 0.2 s from the
recorded pose and rate; prints the worst error relative to each axis's range of motion over the
trajectory. The dataset requirement is < 1e-3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hcdrnn.data import load_dataset
from hcdrnn.errors import ArgumentParser, ConfigError, HcdrnnError, positive, report
from hcdrnn.plant.reference import LagrangianPlant


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path)
    parser.add_argument("--windows", type=positive(int), default=4, help="start samples per trajectory")
    parser.add_argument("--horizon", type=positive(int), default=20, help="samples replayed (0.2 s at dt = 0.01)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        check(args)
    except HcdrnnError as exc:
        return report(exc)
    return 0


def check(args) -> None:
    ds = load_dataset(args.file)  # DatasetError naming the file and field for anything invalid
    plant, dt = LagrangianPlant(ds.plant.to_json()), ds.dt
    starts, poses, rates, forces, ranges = [], [], [], [], []
    for name, rec in ds.trajectories.items():
        pose, n = rec.pose, len(rec)
        if n < args.horizon + 1:
            raise ConfigError(f"{args.file}: trajectory {name!r} has {n} samples; --horizon {args.horizon} "
                              f"needs at least {args.horizon + 1}")
        for k in np.linspace(0, n - args.horizon - 1, args.windows).astype(int):
            starts.append((name, int(k)))
            poses.append(pose[k : k + args.horizon + 1])
            rates.append(rec.pose_dot[k])
            forces.append(rec.forces[k : k + args.horizon])
            ranges.append(np.ptp(pose, axis=0))
    pose = torch.tensor(np.stack(poses))
    replay = plant.replay(pose[:, 0], torch.tensor(np.stack(rates)), torch.tensor(np.stack(forces)), dt, substeps=1)
    rel = ((replay - pose).abs().amax(1) / torch.tensor(np.stack(ranges)).clamp_min(1e-9)).amax(1)
    worst = int(rel.argmax())
    print(f"{len(starts)} windows of {args.horizon * dt:.2f} s: worst error {float(rel.max()):.2e} of the range of "
          f"motion ({starts[worst][0]} from sample {starts[worst][1]}), median {float(rel.median()):.2e}")


if __name__ == "__main__":
    raise SystemExit(main())
