"""examples/track_sinusoid.py: a user's own loop around load_controller tracks path (27), and the
controller it loads is the experiments' HCDRNN-NMPC, force for force."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

from hcdrnn.control import load_controller
from hcdrnn.control.registry import PREHISTORY_SAMPLES, load_control_models
from hcdrnn.experiments import tracking
from hcdrnn.plant import default_params, rk4_step
from hcdrnn.plant.trajectories import paper_sinusoid

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = ROOT / "checkpoints"


def _example():
    spec = importlib.util.spec_from_file_location("track_sinusoid", ROOT / "examples" / "track_sinusoid.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_tracks_the_sinusoid(capsys):
    """40 samples of path (27). Measured: IAE 2.6e-6 m over 50 samples and 2.2e-6 m over the whole
    path; the bound 1e-5 m leaves a 4× margin and is 60× below the PID's IAE on this path
    (6e-4 m, docs/results.md), so a controller that does not track fails it."""
    example = _example()
    out = example.track(40, str(CHECKPOINTS))
    assert 0 < out["IAE xyz (m)"] < 1e-5
    plant = default_params()
    assert plant.force_min <= out["F min (N)"] and out["F max (N)"] <= plant.force_max
    assert example.main(["--steps", "2", "--checkpoints", str(CHECKPOINTS)]) == 0
    assert "hcdrnn_nmpc, 2 steps of path (27): IAE xyz (m)" in capsys.readouterr().out


def test_load_controller_reproduces_the_experiments_hcdrnn_nmpc_force_for_force():
    """The first 30 samples of the sinusoid experiment: tracking.run_experiment (the harness, the
    experiments' factory) against a plain loop of load_controller("hcdrnn_nmpc") with the same
    pre-history (the path's past), reference windows (the formula continued) and RK4 plant."""
    exp, plant, dt, n = tracking.EXPERIMENTS["sinusoid"], default_params(), 0.01, 30
    make = tracking.controller_factories(plant, load_control_models(CHECKPOINTS, ["hcdrnn_hp10"]), None)["hcdrnn_nmpc"]
    harness = tracking.run_experiment(exp, make, plant, dt, steps=n)
    assert harness.failure is None and harness.forces.shape == (1, n, 6)

    past = paper_sinusoid(dt, t0=-PREHISTORY_SAMPLES * dt, duration=PREHISTORY_SAMPLES * dt)
    ctrl = load_controller("hcdrnn_nmpc", CHECKPOINTS, plant=plant, prehistory=past)
    path = exp.sample(dt, after=tracking.PATH_PREVIEW)
    q, qd = path.pose[0], path.pose_dot[0]
    forces, poses = [], []
    for k in range(n):
        poses.append(q)
        force = ctrl.step(q.numpy(), path.pose[k : k + ctrl.horizon + 1].numpy())  # NumPy in, NumPy out
        forces.append(torch.from_numpy(force))
        q, qd = rk4_step(q, qd, forces[-1], dt, plant, substeps=tracking.PLANT_SUBSTEPS)
    forces = torch.stack(forces)
    torch.testing.assert_close(forces, harness.forces[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.stack(poses), harness.pose[0], rtol=0, atol=1e-12)
    assert (forces[1:] - forces[:-1]).abs().max() > 1e-3  # the forces do move
