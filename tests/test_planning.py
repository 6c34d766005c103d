"""The k-step and planning scores (hcdrnn.experiments.planning): known answers."""

from __future__ import annotations

import pytest
import torch

from hcdrnn.data import GeneratorConfig, generate_dataset
from hcdrnn.experiments import planning
from hcdrnn.experiments.planning import Origins


@pytest.fixture(scope="module")
def dataset():
    return generate_dataset(None, GeneratorConfig(trajectories=3, duration=0.5, paper_paths=False, seed=2),
                            progress=False)


def synthetic_origins(pose: torch.Tensor, forces: torch.Tensor, hp: int, lags: int) -> Origins:
    """Origins of one synthetic trajectory, the plan being the recorded forces (no plant needed)."""
    t = torch.arange(lags - 1, pose.shape[0] - hp)
    span = lambda x, start, n: x[t[:, None] + torch.arange(start, start + n)]  # noqa: E731
    fut_u, fut_y = span(forces, 0, hp), span(pose, 1, hp)
    return Origins(span(pose, 1 - lags, lags), span(forces, 1 - lags, lags - 1), torch.zeros(len(t), 6),
                   fut_u, fut_y, fut_u, fut_y, [len(t)], lags)


def test_random_plans_keep_bounds_and_rate_and_are_seeded():
    last = torch.tensor([[0.0, 16.0, 8.0, 1.0, 15.0, 3.0]]).repeat(500, 1)
    plans = planning.random_plans(last, 10, torch.Generator().manual_seed(4))
    assert plans.shape == (500, 10, 6)
    assert plans.min() >= 0.0 and plans.max() <= 16.0
    steps = torch.diff(torch.cat([last[:, None], plans], 1), dim=1)
    assert steps.abs().max() <= 2.0 + 1e-12 and steps.abs().max() > 1.9  # the whole rate range is used
    assert torch.equal(plans, planning.random_plans(last, 10, torch.Generator().manual_seed(4)))


def test_true_plant_scores_zero(dataset):
    recs = dataset.split("train")
    origins = planning.make_origins(recs, dataset, 3, seed=1)
    assert sum(origins.counts) == sum(len(r) - 3 - 3 for r in recs)
    assert not torch.allclose(origins.plan, origins.forces)  # the plans are not the recorded forces
    scores = planning.score(planning.plant_model(dataset.plant, dataset.dt), origins, torch.ones(6))
    assert scores["test"].max() < 1e-24 and scores["planning"].max() == 0.0


def test_extrapolation_baselines_closed_form():
    # constant velocity motion: persistence errs by k·v·dt at step k, velocity extrapolation is exact;
    # on a parabola, acceleration extrapolation is exact and velocity extrapolation errs by a·(k dt)²/2·…
    dt, hp, v, a = 0.01, 3, torch.arange(1.0, 7.0), torch.arange(1.0, 7.0) * 0.5
    t = torch.arange(40, dtype=torch.float64)[:, None] * dt
    u = torch.zeros(40, 6, dtype=torch.float64)
    line = synthetic_origins(v * t, u, hp, 4)
    scale = torch.full((6,), 0.5, dtype=torch.float64)
    hold = planning.score(planning.extrapolation_model("hold"), line, scale)["test"]
    k = torch.arange(1, hp + 1, dtype=torch.float64)[:, None]
    torch.testing.assert_close(hold, (k * v * dt / scale) ** 2)
    assert planning.score(planning.extrapolation_model("velocity"), line, scale)["test"].max() < 1e-24
    parab = synthetic_origins(a * t**2 / 2, u, hp, 4)
    assert planning.score(planning.extrapolation_model("acceleration"), parab, scale)["planning"].max() < 1e-24
    # velocity extrapolation on a parabola: error a·dt²·k(k+1)/2 at step k
    vel = planning.score(planning.extrapolation_model("velocity"), parab, scale)["test"]
    torch.testing.assert_close(vel, (a * dt**2 * k * (k + 1) / 2 / scale) ** 2)


def test_arx_on_arx_data_is_exact_and_best_window_finds_its_lags():
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(400, 6, generator=gen, dtype=torch.float64)
    y = torch.zeros(400, 6, dtype=torch.float64)
    for i in range(2, 399):  # y(t+1) = 1.2 y(t) − 0.5 y(t−1) + 0.1 u(t) − 0.05 u(t−1)
        y[i + 1] = 1.2 * y[i] - 0.5 * y[i - 1] + 0.1 * u[i] - 0.05 * u[i - 1]
    y, u = y[10:], u[10:]
    recs = [type("R", (), {"pose": y, "forces": u})()]
    val = synthetic_origins(y, u, 3, 4)
    best, scores = planning.best_arx_window(recs, val, torch.ones(6, dtype=torch.float64))
    assert best[0] >= 2 and best[1] >= 2  # at least the true window
    assert float(scores[best]["test"].max()) < 1e-20 and float(scores[(1, 1)]["test"].max()) > 1e-6


@pytest.mark.parametrize("member", ["hcdrnn", "gru"])
def test_array_scores_match_the_training_evaluation(dataset, member):
    from hcdrnn.models import build_model
    from hcdrnn.train import evaluate, prepare_array, trajectory_windows

    torch.manual_seed(0)
    array = build_model("predictor_array", member=member, n_y=3, n_u=2, hp=2)
    recs = dataset.split("train")
    prepare_array(array, recs, trajectory_windows(recs, array), 1e-6)
    array.eval()
    scale = array.pose_scale.double()
    origins = planning.make_origins(recs, dataset, 2, lags=3, seed=0)  # the array's own first window
    scores = planning.score_array(array, recs, origins, scale)
    torch.testing.assert_close(scores["test"], evaluate(array, trajectory_windows(recs, array)).double(),
                               rtol=2e-3, atol=0)  # float32 windows against float64 targets
    # plans equal to the recorded forces: the planning score is the recorded one
    same = Origins(**{**origins.__dict__, "plan": origins.forces, "plan_target": origins.target})
    torch.testing.assert_close(planning.score_array(array, recs, same, scale)["planning"], scores["test"])
    assert not torch.allclose(scores["planning"], scores["test"])
