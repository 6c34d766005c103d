"""The controller registry: every spec builds and steps, names are checked, evaluate and the
Monte-Carlo study read it, and load_controller's object behaves as the harness's controller."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from hcdrnn.control import Controller, ReferenceWindow, get_controller, initial_force, list_controllers, load_controller
from hcdrnn.control.base import Measurement
from hcdrnn.control.registry import (
    ControllerSpec,
    ControlResources,
    check_controllers,
    controller_specs,
    load_control_models,
    register_controller,
)
from hcdrnn.data import GeneratorConfig, generate_dataset
from hcdrnn.errors import ConfigError
from hcdrnn.experiments import monte_carlo as mc
from hcdrnn.experiments import tracking
from hcdrnn.experiments.run import EvalOptions, _controllers
from hcdrnn.plant import default_params
from hcdrnn.plant.trajectories import paper_sinusoid

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
PLANT = default_params()
D = torch.float64


@pytest.fixture(scope="module")
def small_dataset():
    return generate_dataset(None, GeneratorConfig(trajectories=3, duration=0.6, paper_paths=False), progress=False)


@pytest.fixture(scope="module")
def shipped_models():
    models = load_control_models(CHECKPOINTS, ["hcdrnn_hp10", "drnn_hp10", "mlp_hp10", "gru_hp10"])
    models["hcdrnn_paper_hp10"] = models["hcdrnn_hp10"]  # not shipped: any H_p = 10 array builds it
    return models


def test_identifiers_and_labels_are_unique_and_registration_refuses_duplicates():
    specs = controller_specs()
    assert len({s.name for s in specs}) == len({s.label for s in specs}) == len(specs) == 12
    assert list_controllers() == [s.name for s in specs]
    assert set(list_controllers(nmpc=True)) | set(list_controllers(nmpc=False)) == set(list_controllers())
    assert all(s.name.isidentifier() and s.name.islower() for s in specs)
    first = specs[0]
    with pytest.raises(ConfigError, match="already registered"):
        register_controller(first)
    with pytest.raises(ConfigError, match="label .* already registered"):
        register_controller(ControllerSpec("another_id", first.label, first.builder))
    assert list_controllers() == [s.name for s in specs]  # nothing was added


def test_every_spec_builds_a_controller_that_steps_inside_the_bounds(small_dataset, shipped_models):
    res = ControlResources(PLANT, 0.01, shipped_models, small_dataset)
    path = paper_sinusoid(0.01, duration=0.2)
    u0 = initial_force(PLANT, path.pose[:1], path.pose_dot[:1])
    for spec in controller_specs():
        ctrl = spec.build(res, initial_force=u0)
        assert isinstance(ctrl, Controller), spec.name
        assert ctrl.horizon == (spec.horizons[0] if spec.nmpc else 0), spec.name
        ctrl.reset(1)
        window = ReferenceWindow(path.pose[None, : ctrl.horizon + 1], path.pose_dot[None, : ctrl.horizon + 1],
                                 path.pose_ddot[None, : ctrl.horizon + 1])
        out = ctrl.step(Measurement(0.0, path.pose[:1], path.pose_dot[:1], torch.zeros(1, 6, dtype=D)), window)
        forces = out[0] if isinstance(out, tuple) else out
        assert forces.shape == (1, 6) and bool(torch.isfinite(forces).all()), spec.name
        assert PLANT.force_min <= float(forces.min()) and float(forces.max()) <= PLANT.force_max, spec.name


def test_a_spec_without_its_resources_says_what_is_missing():
    empty = ControlResources(PLANT)
    with pytest.raises(ConfigError, match="hcdrnn_hp10"):
        get_controller("hcdrnn_nmpc").build(empty)
    with pytest.raises(ConfigError, match="dataset"):
        get_controller("arx_mpc").build(empty)
    free = {"oracle_nmpc", "pid", "sliding_mode", "computed_torque"}  # no checkpoint, no dataset
    assert set(tracking.controller_factories(PLANT, {}, None)) == free
    with pytest.raises(ConfigError, match="missing control checkpoint .*nowhere"):
        load_control_models(CHECKPOINTS, ["nowhere"])


def test_typos_and_labels_are_refused_with_the_valid_identifiers():
    valid = str(list_controllers())
    for bad in ("hcdrnn-nmpc", get_controller("pid").label):
        with pytest.raises(ConfigError) as err:
            get_controller(bad)
        assert repr(bad) in str(err.value) and valid in str(err.value)
        with pytest.raises(ConfigError, match=r"study\.controllers: unknown controller") as err:
            mc.parse_study({"study": {"controllers": ["pid", bad]}}, "study.toml")
        assert valid in str(err.value)
        with pytest.raises(ConfigError, match="unknown controller"):
            load_controller(bad, CHECKPOINTS)
    assert check_controllers(["pid", "oracle_nmpc"]) == ["pid", "oracle_nmpc"]
    with pytest.raises(ConfigError, match=r"--controllers: unknown controller\(s\) \['pdi'\]"):
        check_controllers(["pdi"], "--controllers: ")


def test_evaluate_selects_controllers_by_identifier_in_the_registry_order(small_dataset):
    chosen = _controllers(EvalOptions(checkpoints=CHECKPOINTS, controllers=("pid", "hcdrnn_nmpc")), small_dataset)
    assert list(chosen) == ["hcdrnn_nmpc", "pid"]
    everything = _controllers(EvalOptions(checkpoints=CHECKPOINTS), small_dataset)
    assert list(everything) == [n for n in list_controllers() if n != "hcdrnn_paper_nmpc"]  # not shipped
    with pytest.raises(ConfigError, match="hcdrnn_paper_hp10"):
        _controllers(EvalOptions(checkpoints=CHECKPOINTS, controllers=("hcdrnn_paper_nmpc",)), small_dataset)


def test_the_monte_carlo_study_file_names_registered_controllers():
    study = mc.load_study(Path(__file__).resolve().parents[1] / "configs" / "monte_carlo" / "default.toml")
    assert study.controllers == mc.DEFAULT_CONTROLLERS
    assert check_controllers(study.controllers) == list(study.controllers)
    with pytest.raises(ConfigError, match="needs the checkpoint"):
        mc.check_available(mc.Study(controllers=("mlp_nmpc",)), "/nonexistent", "/nonexistent.h5")


# ------------------------------------------------------------------------------ load_controller
def test_loop_controller_reproduces_the_harness_with_a_path_and_rates():
    """PID through load_controller, fed a Trajectory and the pose rate, equals tracking.run_experiment."""
    exp, n = tracking.EXPERIMENTS["disturbance"], 40
    harness = tracking.run_experiment(exp, tracking.controller_factories(PLANT, {}, None)["pid"], PLANT, steps=n)
    ctrl = load_controller("pid", CHECKPOINTS)
    path = exp.sample(0.01, after=tracking.PATH_PREVIEW)
    forces = [ctrl.step(harness.pose[0, k], path, pose_rate=harness.pose_dot[0, k]) for k in range(n)]
    torch.testing.assert_close(torch.stack(forces), harness.requested[0], rtol=0, atol=1e-12)
    assert ctrl.info is not None and ctrl.last_force.shape == (1, 6)


def test_loop_controller_keeps_the_callers_type_and_batch_and_restarts_on_reset():
    ctrl = load_controller("oracle_nmpc", CHECKPOINTS, setup=tracking.NMPCSetup(horizons={"oracle_nmpc": (3, 2)}))
    assert ctrl.horizon == 3 and ctrl.spec is get_controller("oracle_nmpc")
    path = paper_sinusoid(0.01, duration=0.1)
    window = path.pose[:4].numpy()
    first = ctrl.step(path.pose[0].numpy(), window, pose_rate=path.pose_dot[0].numpy())
    assert isinstance(first, np.ndarray) and first.shape == (6,)
    second = ctrl.step(path.pose[1], path.pose[1:5], pose_rate=path.pose_dot[1])
    assert isinstance(second, torch.Tensor) and second.shape == (6,)
    with pytest.raises(ConfigError, match="1 row"):
        ctrl.step(path.pose[:2], path.pose[:4], pose_rate=path.pose_dot[:2])
    ctrl.reset()
    again = ctrl.step(path.pose[0].numpy(), window, pose_rate=path.pose_dot[0].numpy())
    np.testing.assert_array_equal(again, first)  # the same run from the start
    ctrl.reset()
    batch = ctrl.step(path.pose[:2], torch.stack([path.pose[:4], path.pose[1:5]]), pose_rate=path.pose_dot[:2])
    assert batch.shape == (2, 6)
    torch.testing.assert_close(batch[0], torch.from_numpy(first), rtol=0, atol=1e-12)  # rows are independent


def test_loop_controller_starts_from_the_force_that_holds_the_first_pose():
    ctrl = load_controller("hcdrnn_nmpc", CHECKPOINTS)
    seen = []
    step = ctrl.controller.step
    ctrl.controller.step = lambda m, r: seen.append(m.last_forces.clone()) or step(m, r)
    path = paper_sinusoid(0.01, duration=0.2)
    pose, rate = path.pose[0], path.pose_dot[0]
    force = ctrl.step(pose, path.pose[:11], pose_rate=rate)
    torch.testing.assert_close(seen[0], initial_force(PLANT, pose[None], rate[None]), rtol=0, atol=0)
    ctrl.step(pose, path.pose[1:12])
    torch.testing.assert_close(seen[1], force[None], rtol=0, atol=0)  # then the force it returned (inside the bounds)
    ctrl.reset(initial_force=torch.full((6,), 5.0, dtype=D))
    ctrl.step(pose, path.pose[:11])
    torch.testing.assert_close(seen[2], torch.full((1, 6), 5.0, dtype=D))


@pytest.mark.parametrize("name, kwargs, match", [
    ("pid", {"reference": "poses"}, "rate and acceleration"),
    ("pid", {"rate": False}, "pose rate"),
    ("oracle_nmpc", {"rate": False}, "pose rate"),
    ("hcdrnn_nmpc", {"reference": "short"}, "11 poses"),
])
def test_loop_controller_refuses_what_the_controller_cannot_use(name, kwargs, match):
    ctrl = load_controller(name, CHECKPOINTS)
    path = paper_sinusoid(0.01, duration=0.2)
    reference = {"poses": path.pose[: ctrl.horizon + 1], "short": path.pose[:5]}.get(kwargs.get("reference"), path)
    with pytest.raises(ConfigError, match=match):
        ctrl.step(path.pose[0], reference, pose_rate=path.pose_dot[0] if kwargs.get("rate", True) else None)


def test_load_controller_needs_the_dataset_for_the_fitted_models():
    with pytest.raises(ConfigError, match="data=PATH"):
        load_controller("arx_mpc", CHECKPOINTS)
    with pytest.raises(ConfigError, match="missing control checkpoint"):
        load_controller("hcdrnn_nmpc", "/nonexistent")
    with pytest.raises(ConfigError, match="prehistory"):
        load_controller("hcdrnn_nmpc", CHECKPOINTS, prehistory=(torch.zeros(5, 6), torch.zeros(4, 6)))
