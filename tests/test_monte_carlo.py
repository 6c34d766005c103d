"""Monte-Carlo study: per-row plants, pulses and noise in one batched closed loop; per-row failures;
the study file's validation; reproducible draws; local and Ray backends give the same tables."""

from __future__ import annotations

import math

import pytest
import torch

from hcdrnn.control import get_controller
from hcdrnn.control.baselines import PIDController
from hcdrnn.control.harness import (
    ClosedLoopConfig,
    Pulse,
    PulseBatch,
    StepInfo,
    run_closed_loop,
)
from hcdrnn.errors import ConfigError
from hcdrnn.experiments import monte_carlo as mc
from hcdrnn.plant import PlantBatch, default_params, forward_dynamics, inverse_dynamics
from hcdrnn.plant.trajectories import HOME_POSE, Trajectory, paper_sinusoid, time_grid

torch.set_num_threads(1)
PLANT = default_params()


def short_sinusoid(seconds: float) -> Trajectory:
    ref = paper_sinusoid()
    n = int(round(seconds / 0.01)) + 1
    return Trajectory(ref.t[:n], ref.pose[:n], ref.pose_dot[:n], ref.pose_ddot[:n], "sinusoid")


def three_plants() -> PlantBatch:
    inertia = torch.tensor(PLANT.platform_inertia, dtype=torch.float64)
    return PlantBatch(PLANT, [0.8, 1.0, 1.2], torch.stack([inertia * 1.15, inertia, inertia * 0.85]))


# ------------------------------------------------------------------------------ plant
def test_plant_batch_rows_equal_single_plants():
    g = torch.Generator().manual_seed(0)
    q = torch.tensor(HOME_POSE, dtype=torch.float64) + 0.05 * torch.randn(3, 6, generator=g, dtype=torch.float64)
    qd, f = torch.randn(3, 6, generator=g, dtype=torch.float64), 6 + torch.randn(3, 6, generator=g, dtype=torch.float64)
    plants = three_plants()
    acc = forward_dynamics(q, qd, f, plants)
    forces = inverse_dynamics(q, qd, acc, plants)
    for i in range(3):
        row = plants.row(i)
        torch.testing.assert_close(acc[i : i + 1], forward_dynamics(q[i : i + 1], qd[i : i + 1], f[i : i + 1], row),
                                   rtol=0, atol=1e-12)
        torch.testing.assert_close(forces[i], f[i], rtol=0, atol=1e-9)
    assert (acc[0] - acc[2]).abs().max() > 1e-2  # the masses matter
    with pytest.raises(ConfigError, match="PlantBatch of 3"):
        forward_dynamics(q[:2], qd[:2], f[:2], plants)
    assert PlantBatch.from_params([plants.row(i) for i in range(3)]).row(2) == plants.row(2)
    assert plants.select(torch.tensor([False, True, True])).row(0) == plants.row(1)


@pytest.mark.parametrize("mass,inertia,match", [([1.0, -1.0], None, "positive"), ([[1.0]], None, "shape"),
                                                ([1.0], torch.ones(1, 3, 3), "positive definite")])
def test_bad_plant_batch_is_rejected(mass, inertia, match):
    with pytest.raises(ConfigError, match=match):
        PlantBatch(PLANT, mass, inertia)


# ------------------------------------------------------------------------------ harness
def test_batched_scenarios_equal_separate_runs():
    """Three scenarios with their own mass, inertia, pulses and noise: one batch = three single runs."""
    ref = short_sinusoid(0.25)
    plants = three_plants()
    pulses = [[Pulse(2, 1.5, 0.05, 0.15)], [], [Pulse(5, 2.0, 0.0, 0.1), Pulse(1, 0.5, 0.1, 0.2)]]
    g = torch.Generator().manual_seed(1)
    noise = (1e-4 * torch.randn(3, len(ref), 6, generator=g, dtype=torch.float64),
             1e-3 * torch.randn(3, len(ref), 6, generator=g, dtype=torch.float64))
    batched = run_closed_loop(plants, PIDController(PLANT), ref, row_disturbances=pulses, noise=noise,
                              mask_failures=True)
    assert batched.row_failures == [None] * 3 and bool(batched.valid.all())
    for i in range(3):
        single = run_closed_loop(plants.row(i), PIDController(PLANT), ref,
                                 ClosedLoopConfig(disturbances=tuple(pulses[i])),
                                 noise=(noise[0][i : i + 1], noise[1][i : i + 1]))
        torch.testing.assert_close(batched.pose[i : i + 1], single.pose, rtol=0, atol=1e-10)
        torch.testing.assert_close(batched.forces[i : i + 1], single.forces, rtol=0, atol=1e-10)
    assert (batched.pose[0] - batched.pose[2]).abs().max() > 1e-5


class PushRow:
    """Hovering forces for every row except ``row``, which gets the full 16 N (it leaves the workspace)."""

    horizon = 0

    def __init__(self, static, row):
        self.static, self.row = static, row

    def reset(self, batch=1):
        pass

    def step(self, measurement, reference):
        f = self.static.clone()
        if self.row is not None:
            f[self.row] = 16.0
        return f, StepInfo()


def test_a_failing_row_is_masked_and_the_others_carry_on():
    t = time_grid(0.6, 0.01)  # row 1 leaves at about 0.37 s
    pose = torch.tensor(HOME_POSE, dtype=torch.float64).repeat(len(t), 1)
    ref = Trajectory(t, pose, torch.zeros_like(pose), torch.zeros_like(pose), "home")
    zero = torch.zeros(1, 6, dtype=torch.float64)
    plants = three_plants()
    static = inverse_dynamics(pose[:1].expand(3, 6), zero.expand(3, 6), zero.expand(3, 6), plants)  # hover, per row
    res = run_closed_loop(plants, PushRow(static, 1), ref, mask_failures=True)
    assert res.row_failures[0] is None and res.row_failures[2] is None
    assert "leg" in res.row_failures[1] and res.row_failures[1].startswith("t = ")
    assert res.failed.tolist() == [False, True, False]
    k = int(res.valid[1].sum())
    assert 1 < k < len(t) and bool(res.valid[[0, 2]].all())
    assert torch.isnan(res.pose[1, k:]).all() and torch.isfinite(res.pose[1, :k]).all()
    assert res.pose.shape == (3, len(t), 6) and res.failure is None
    # The other rows are untouched by the failure: the same as a batch in which nothing fails.
    calm = run_closed_loop(plants, PushRow(static, None), ref, mask_failures=True)
    torch.testing.assert_close(res.pose[[0, 2]], calm.pose[[0, 2]], rtol=0, atol=1e-12)
    with pytest.raises(ConfigError, match="not both"):
        run_closed_loop(plants, PushRow(static, 1), ref, mask_failures=True, stop_on_failure=True)
    with pytest.raises(ConfigError, match="rows"):
        run_closed_loop(plants, PushRow(static, 1), ref, row_disturbances=[[], []])


def test_pulse_batch_matches_the_global_pulses():
    pb = PulseBatch([[Pulse(2, 0.4, 1.0, 1.4)], [], [Pulse(2, 0.4, 1.0, 1.4), Pulse(2, 1.0, 1.2, 1.3)]])
    assert pb.at(0.5) is None
    d = pb.at(1.25)
    assert d.shape == (3, 6) and d[0, 1] == 0.4 and d[1].abs().sum() == 0 and d[2, 1] == 1.4
    assert pb.at(1.4) is None


# ------------------------------------------------------------------------------ study file
def study_dict(**study):
    return {"study": {"scenarios": 3, "duration": 0.1, "controllers": ["pid"], **study}}


@pytest.mark.parametrize("data,key", [
    ({"study": {"scenarioz": 3}}, "study.scenarioz"),
    ({"ranges": {"mass": [0.8, 1.2]}}, "ranges.mass"),
    ({"extra": {}}, "extra"),
    ({"ranges": {"mass_scale": [1.2, 0.8]}}, "ranges.mass_scale"),
    ({"ranges": {"mass_scale": [0.0, 1.2]}}, "ranges.mass_scale"),
    ({"ranges": {"noise_pose": [-1e-3, 0.0]}}, "ranges.noise_pose"),
    ({"ranges": {"disturbance_leg": [1, 7]}}, "ranges.disturbance_leg"),
    ({"ranges": {"disturbance_leg": [1.5, 3]}}, "ranges.disturbance_leg"),
    ({"ranges": {"disturbance_duration": 0.0}}, "ranges.disturbance_duration"),
    ({"ranges": {"inertia_scale": {"low": 0.9, "high": 1.1, "distribution": "cauchy"}}}, "ranges.inertia_scale"),
    ({"ranges": {"inertia_scale": {"low": 0.9, "hi": 1.1}}}, "ranges.inertia_scale"),
    ({"ranges": {"noise_rate": [0.0, 1e-3, 2e-3]}}, "ranges.noise_rate"),
    (study_dict(controllers=["pid", "Magic MPC"]), "study.controllers"),
    (study_dict(controllers=[]), "study.controllers"),
    (study_dict(scenarios=0), "study.scenarios"),
    (study_dict(scenarios=2.5), "study.scenarios"),
    (study_dict(path="circle"), "study.path"),
    (study_dict(duration=30.0), "study.duration"),
    (study_dict(chunk=-1), "study.chunk"),
])
def test_bad_study_is_a_config_error_naming_the_key(data, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        mc.parse_study(data, "study.toml")


def test_study_files_load(tmp_path):
    default = mc.load_study("configs/monte_carlo/default.toml")
    assert default.scenarios == 200 and default.path == "sinusoid"
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\nscenarios = 3\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        mc.load_study(bad)
    with pytest.raises(ConfigError, match="study file .*missing.toml' not found"):
        mc.load_study(tmp_path / "missing.toml")
    (tmp_path / "extra.toml").write_text("[study]\nscenarios = 3\n[other]\n")
    with pytest.raises(ConfigError, match=r"unknown config keys/sections \['other'\] in '.*extra.toml'"):
        mc.load_study(tmp_path / "extra.toml")


def test_draws_are_seeded_and_independent_of_n_and_chunking():
    small = mc.parse_study(study_dict(scenarios=4, seed=7))
    large = mc.parse_study(study_dict(scenarios=9, seed=7, chunk=2))
    a, b = mc.draw_scenarios(small), mc.draw_scenarios(large)
    assert a == b[:4] and a == mc.draw_scenarios(small)
    assert mc.draw_scenarios(large, [5, 6]) == b[5:7]
    assert a != mc.draw_scenarios(mc.parse_study(study_dict(scenarios=4, seed=8)))
    assert large.chunks() == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 9)]
    for s in b:
        assert 0.8 <= s.mass_scale <= 1.2 and 1 <= s.disturbance_leg <= 6 and 0 <= s.disturbance_amplitude <= 2
    fixed = mc.parse_study({"ranges": {"mass_scale": 1.1, "disturbance_leg": 3,
                                       "inertia_scale": {"low": 0.9, "high": 1.1, "distribution": "normal"}}})
    for s in mc.draw_scenarios(fixed, range(20)):
        assert s.mass_scale == 1.1 and s.disturbance_leg == 3 and 0.9 <= s.inertia_scale <= 1.1


def test_failed_scenarios_rank_worst_in_the_table():
    import pandas as pd

    runs = pd.DataFrame({"controller": ["A"] * 4, "scenario": range(4), "IAE xyz": [1e-3, 2e-3, 3e-3, 4e-3],
                         "failed": [False, False, False, True], "force violations": [0] * 4})
    row = mc.summary_table(runs, ["A"]).loc["A"]
    assert row["IAE median (m)"] == 2e-3 and row["IAE p90 (m)"] == "failed" and row["IAE worst (m)"] == "failed"
    assert row["failures"] == 1 and row["worst scenario"] == 3


def test_report_section_is_inserted_or_replaced(tmp_path):
    report = tmp_path / "REPORT.md"
    mc.insert_section(report, "<!-- monte-carlo -->\nfirst\n<!-- /monte-carlo -->\n")
    assert report.read_text() == "<!-- monte-carlo -->\nfirst\n<!-- /monte-carlo -->\n"
    report.write_text("# head\n\n<!-- monte-carlo -->\nold\n<!-- /monte-carlo -->\n\n## tail\n")
    mc.insert_section(report, "<!-- monte-carlo -->\nnew\n<!-- /monte-carlo -->\n")
    assert report.read_text() == "# head\n\n<!-- monte-carlo -->\nnew\n<!-- /monte-carlo -->\n\n## tail\n"
    report.write_text("# head\n")
    mc.insert_section(report, "<!-- monte-carlo -->\nnew\n<!-- /monte-carlo -->\n")
    assert report.read_text() == "# head\n\n<!-- monte-carlo -->\nnew\n<!-- /monte-carlo -->\n"


# ------------------------------------------------------------------------------ the study end to end
TINY = {"study": {"scenarios": 3, "seed": 5, "duration": 0.08, "chunk": 2,
                  "controllers": ["pid", "computed_torque"]},
        "ranges": {"disturbance_start": [0.0, 0.04], "disturbance_amplitude": [1.0, 2.0]}}


@pytest.mark.slow
def test_tiny_study_local_and_ray_give_identical_tables(tmp_path, request):
    study = mc.parse_study(TINY, "tiny.toml")
    local = mc.run_study(study, backend="local", max_concurrent=1, progress=False)
    assert len(local.task_seconds) == 4 and not local.errors
    labels = [get_controller(c).label for c in study.controllers]  # the outputs show the labels
    assert list(local.runs["controller"]) == [labels[0]] * 3 + [labels[1]] * 3
    assert list(local.table.index) == labels
    assert (local.table["force violations"] == 0).all() and (local.table["failures"] == 0).all()
    assert all(math.isfinite(v) and v > 0 for v in local.runs["IAE xyz"])
    mc.write_outputs(local, tmp_path / "local")
    for name in ("table7_monte_carlo.md", "table7_monte_carlo.csv", "monte_carlo_runs.csv",
                 "monte_carlo_scenarios.csv", "fig14_monte_carlo.png", "REPORT.md"):
        assert (tmp_path / "local" / name).exists()
    assert "<!-- monte-carlo -->" in (tmp_path / "local" / "REPORT.md").read_text()

    request.getfixturevalue("ray_session")  # here: without Ray, the local half above has still run
    remote = mc.run_study(study, backend="ray", max_concurrent=2, progress=False)
    assert not remote.errors
    mc.write_outputs(remote, tmp_path / "ray")
    for name in ("table7_monte_carlo.md", "table7_monte_carlo.csv", "monte_carlo_runs.csv", "monte_carlo_scenarios.csv"):
        assert (tmp_path / "local" / name).read_text() == (tmp_path / "ray" / name).read_text(), name
