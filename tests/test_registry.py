"""The controller registry: every spec builds and steps, names are checked, evaluate and the
Monte-Carlo study read it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from hcdrnn.control import Controller, ReferenceWindow, get_controller, initial_force, list_controllers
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
