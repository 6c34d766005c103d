"""The dataset generator: recorded forces reproduce the recorded motion, on an independent simulator."""

import h5py
import numpy as np
import pytest
import torch

from hcdrnn.data import GeneratorConfig, generate_dataset, load_dataset, save_dataset
from hcdrnn.data.__main__ import main
from hcdrnn.plant import default_params, simulate
from hcdrnn.plant.trajectories import paper_sinusoid
from hcdrnn.plant.reference import LagrangianPlant

SMALL = GeneratorConfig(trajectories=4, duration=2.0, seed=3, paper_step_duration=2.0)


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("data") / "small.h5"
    save_dataset(generate_dataset(default_params(), SMALL, progress=False), path)
    return path


@pytest.fixture(scope="module")
def dataset(dataset_file):
    return load_dataset(dataset_file)


@pytest.mark.slow
def test_independent_simulator_replays_the_recorded_forces(dataset_file):
    """An outside simulator, reading only the file, reproduces `pose` from `forces` over 0.2 s."""
    with h5py.File(dataset_file, "r") as f:
        plant = LagrangianPlant(f.attrs["plant"])
        dt = float(f.attrs["dt"])
        names = ["excitation_000", "excitation_001", "paper_sinusoid", "paper_step"]
        groups = [f["trajectories"][n] for n in names]
        pose = torch.tensor(np.stack([g["pose"][:21] for g in groups]))
        rate = torch.tensor(np.stack([g["pose_dot"][0] for g in groups]))
        forces = torch.tensor(np.stack([g["forces"][:20] for g in groups]))
        motion_range = torch.tensor(np.stack([np.ptp(g["pose"][:], axis=0) for g in groups]))
    replay = plant.replay(pose[:, 0], rate, forces, dt, substeps=1)
    error = (replay - pose).abs().amax(1)  # (trajectories, 6)
    relative = error / motion_range.clamp_min(1e-9)
    assert relative.max() < 1e-3, relative.max()


def test_own_simulator_replays_whole_trajectories(dataset):
    recs = [r for r in dataset.trajectories.values() if r.kind == "excitation"]
    q0 = torch.tensor(np.stack([r.pose[0] for r in recs]))
    qd0 = torch.tensor(np.stack([r.pose_dot[0] for r in recs]))
    forces = torch.tensor(np.stack([r.forces[:-1] for r in recs]))
    trace = simulate(q0, qd0, forces, dataset.dt, dataset.plant, substeps=SMALL.substeps)
    np.testing.assert_allclose(trace.pose.numpy(), np.stack([r.pose for r in recs]), rtol=0, atol=1e-12)


def test_records_hold_applied_forces_within_bounds_and_the_reference(dataset):
    plant = dataset.plant
    for rec in dataset.trajectories.values():
        assert rec.forces.min() >= plant.force_min and rec.forces.max() <= plant.force_max
        # Feedback and excitation make the applied force differ from the feed-forward one.
        assert np.abs(rec.forces - rec.extras["forces_feedforward"]).max() > 1e-3
    sinusoid = dataset.trajectories["paper_sinusoid"]
    np.testing.assert_allclose(sinusoid.pose_ref, paper_sinusoid(dataset.dt).pose.numpy())
    assert np.abs(sinusoid.pose - sinusoid.pose_ref).max() < 5e-3  # tracked closely, not equal
    assert np.all(sinusoid.extras["forces_excitation"] == 0)


def test_split_is_by_trajectory_70_30_and_paper_paths_are_test(dataset):
    splits = {name: rec.split for name, rec in dataset.trajectories.items()}
    excitation = [s for n, s in splits.items() if n.startswith("excitation")]
    assert excitation.count("train") == 3 and excitation.count("test") == 1
    assert all(s == "test" for n, s in splits.items() if n.startswith("paper"))
    assert dataset.generator["seed"] == SMALL.seed
    assert set(dataset.generator["force_variance"]) == {"feedforward", "feedback", "excitation"}


def test_same_seed_gives_identical_data():
    cfg = GeneratorConfig(trajectories=2, duration=0.3, paper_paths=False, seed=11)
    a, b = (generate_dataset(None, cfg, progress=False) for _ in range(2))
    assert a.fingerprint() == b.fingerprint()
    c = generate_dataset(None, GeneratorConfig(trajectories=2, duration=0.3, paper_paths=False, seed=12), progress=False)
    assert c.fingerprint() != a.fingerprint()


def test_generation_leaves_no_inference_tensors_in_the_caches(monkeypatch):
    """generate_dataset runs in inference mode; the parameter and index caches it fills hold normal
    tensors, so a gradient through the dynamics of the same plant works afterwards."""
    import hcdrnn.plant.ops as ops
    from hcdrnn.plant import inverse_dynamics

    monkeypatch.setattr(ops, "NUMPY_MAX_BATCH", -1)  # the torch path, which fills the index caches
    monkeypatch.setattr(ops._TorchOps, "_indices", {})
    monkeypatch.setattr(ops._TorchOps, "_eyes", {})
    plant = default_params()
    ds = generate_dataset(plant, GeneratorConfig(trajectories=2, duration=0.3, paper_paths=False, seed=11),
                          progress=False)
    params = [v for pt in plant._cache.values() for v in pt if isinstance(v, torch.Tensor)]
    cached = [*ops._TorchOps._indices.values(), *ops._TorchOps._eyes.values(), *params]
    assert ops._TorchOps._indices and ops._TorchOps._eyes and params
    assert not any(t.is_inference() for t in cached)
    q = torch.tensor(ds.trajectories["excitation_000"].pose[:5], requires_grad=True)
    (grad,) = torch.autograd.grad(inverse_dynamics(q, torch.zeros_like(q), torch.zeros_like(q), plant).sum(), q)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_cli_generate_and_info(tmp_path, capsys):
    out, csv = tmp_path / "d.h5", tmp_path / "d.csv"
    args = ["generate", "--out", str(out), "--csv", str(csv), "--trajectories", "2", "--duration", "0.3",
            "--no-paper-paths", "--quiet"]
    assert main(args) == 0
    assert main(["info", str(csv)]) == 0
    text = capsys.readouterr().out
    assert "2 trajectories" in text and "force range" in text
    assert load_dataset(out).fingerprint() == load_dataset(csv).fingerprint()


@pytest.mark.parametrize(
    "args, message",
    [
        (["generate", "--dt", "0", "--quiet"], "dt"),
        (["generate", "--dt", "-0.01", "--quiet"], "dt"),
        (["generate", "--trajectories", "0", "--quiet"], "trajectories"),
        (["generate", "--plant", "/nonexistent/plant.json", "--quiet"], "plant"),
        (["info", "/nonexistent/data.h5"], "no such file"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, args, message):
    if args[0] == "generate":
        args = args + ["--out", str(tmp_path / "x.h5")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and message in err[0]
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.slow
def test_tracking_that_leaves_the_workspace_names_the_same_sample_as_a_check_per_sample(monkeypatch):
    """The tracking loop checks the workspace once per block of samples; the error it raises names
    the same sample, with the same message, as checking after every sample."""
    from hcdrnn.data import generate
    from hcdrnn.errors import SimulationError
    from hcdrnn.plant.trajectories import paper_sinusoid

    plant = default_params()
    path = paper_sinusoid(dt=0.01)
    ref = type(path)(path.t[:250], path.pose[None, :250], path.pose_dot[None, :250], path.pose_ddot[None, :250], "s")
    noise = torch.zeros(1, 250, 6, dtype=torch.float64)
    noise[:, 120:] = 16.0  # full force from sample 120: the platform flies off
    messages = []
    for every in (1, generate.CHECK_EVERY):
        monkeypatch.setattr(generate, "CHECK_EVERY", every)
        with pytest.raises(SimulationError, match="at step") as exc:
            generate.track(ref, plant, SMALL, noise)
        messages.append(str(exc.value))
    assert messages[0] == messages[1]
    assert int(messages[0].split("at step ")[1].split(":")[0]) > 120


def _feasible_all_at_once(plant, cfg, generator, duration):
    """The paths feasible_paths keeps, with each batch's inverse dynamics in one call (a reference)."""
    from hcdrnn.data.generate import _force_bounds
    from hcdrnn.plant import inverse_dynamics, inverse_kinematics
    from hcdrnn.plant.trajectories import random_excitation

    lo, hi = _force_bounds(plant)
    kept, rejected = [], 0
    while sum(len(k) for k in kept) < cfg.trajectories:
        cand = random_excitation(2 * cfg.trajectories, duration, cfg.dt, config=cfg.excitation, generator=generator)
        length = inverse_kinematics(cand.pose, plant)[0]
        ok = ((length >= plant.leg_length_min) & (length <= plant.leg_length_max)).all(-1).all(-1)
        ff = inverse_dynamics(cand.pose[ok], cand.pose_dot[ok], cand.pose_ddot[ok], plant)
        inside = ((ff >= lo + cfg.force_margin) & (ff <= hi - cfg.force_margin)).all(-1).all(-1)
        kept.append(cand.pose[ok.nonzero().squeeze(-1)[inside]])
        rejected += int((~inside).sum())
    return torch.cat(kept)[: cfg.trajectories], rejected


def test_feasible_paths_keeps_the_paths_one_pass_over_each_batch_keeps():
    """Inverse dynamics on as many paths as are still needed keeps the first feasible paths in draw
    order, as one call per batch does, with some paths rejected for their forces."""
    from hcdrnn.data.generate import feasible_paths

    torch.set_num_threads(1)
    plant, cfg = default_params(), GeneratorConfig(trajectories=6, duration=2.0, force_margin=3.5)
    with torch.inference_mode():
        got = feasible_paths(plant, cfg, torch.Generator().manual_seed(5), cfg.duration)
        want, rejected = _feasible_all_at_once(plant, cfg, torch.Generator().manual_seed(5), cfg.duration)
    assert rejected > 0 and torch.equal(got.pose, want)


def test_infeasible_paths_are_counted_in_the_error():
    """When no batch has enough feasible paths, the error counts every path drawn: the ones that left
    the workspace and the ones whose forces left the bounds."""
    from hcdrnn.data.generate import feasible_paths
    from hcdrnn.errors import ConfigError

    cfg = GeneratorConfig(trajectories=2, duration=0.2, force_margin=7.9)  # forces within [7.9, 8.1] N: none
    with torch.inference_mode(), pytest.raises(ConfigError, match=r"of 200 drawn, 0 left the workspace .* and 200 needed"):
        feasible_paths(default_params(), cfg, torch.Generator().manual_seed(0), cfg.duration)
