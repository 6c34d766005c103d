"""How the NMPC experiments are posed: pre-history (primed predictors), end-of-path preview, metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.utils._pytree import tree_leaves

from hcdrnn.control import ClosedLoopConfig, StepInfo, run_closed_loop
from hcdrnn.control.base import Measurement, ReferenceWindow
from hcdrnn.control.nmpc import NMPCController, NMPCProblem
from hcdrnn.control.predictors import ArrayPredictor, LinearPredictor, PlantPredictor
from hcdrnn.errors import ConfigError
from hcdrnn.experiments import tracking
from hcdrnn.models import build_model
from hcdrnn.plant import default_params, inverse_dynamics
from hcdrnn.plant.trajectories import HOME_POSE, paper_sinusoid, paper_step, paper_two_frequency

D = torch.float64
PLANT = default_params()
torch.set_num_threads(1)


def meas(pose, last) -> Measurement:
    pose = torch.as_tensor(pose, dtype=D).reshape(-1, 6)
    return Measurement(0.0, pose, torch.zeros_like(pose), torch.as_tensor(last, dtype=D).reshape(-1, 6))


# ------------------------------------------------------------------ paths sampled outside their span
@pytest.mark.parametrize("path", [paper_sinusoid, paper_two_frequency, paper_step])
def test_a_path_sampled_from_t0_is_its_formula_shifted(path):
    base = path(0.01)
    longer = path(0.01, t0=-0.05, duration=float(base.t[-1]) + 0.15)
    assert len(longer) == len(base) + 15
    torch.testing.assert_close(longer.t[5:-10], base.t, rtol=0, atol=1e-12)
    torch.testing.assert_close(longer.pose[5:-10], base.pose, rtol=0, atol=1e-12)


def test_experiment_sample_continues_the_formula_past_both_ends():
    exp = tracking.EXPERIMENTS["sinusoid"]
    ref = exp.sample(0.01, before=3, after=4)
    t = ref.t.numpy()
    np.testing.assert_allclose(t[:3], [-0.03, -0.02, -0.01], atol=1e-12)
    np.testing.assert_allclose(ref.pose[:, 1].numpy(), 0.2 * np.sin(3 * t), atol=1e-12)  # y = 0.2 sin 3t
    assert len(ref) == len(exp.path(0.01)) + 7
    with pytest.raises(ConfigError):
        exp.sample(0.01, before=-1)


def test_prehistory_is_the_paths_past_and_ends_at_the_initial_force():
    exps = [tracking.EXPERIMENTS["sinusoid"], tracking.EXPERIMENTS["step"]]
    poses, forces = tracking.prehistory(exps, PLANT, 0.01, 5)
    assert poses.shape == forces.shape == (2, 5, 6)
    t = -0.01 * np.arange(5, 0, -1)
    np.testing.assert_allclose(poses[0, :, 0].numpy(), 0.2 * np.sin(3 * t), atol=1e-12)  # x = 0.2 sin 3t (shifted)
    torch.testing.assert_close(poses[1], torch.tensor([HOME_POSE], dtype=D).expand(5, 6))  # at rest before the step
    for b, e in enumerate(exps):  # u(−1) is the force the NMPCs assume at the first step
        _, _, u0 = tracking.initial_conditions(e, e.path(0.01), PLANT)
        torch.testing.assert_close(forces[b, -1], u0[0])
    rest = inverse_dynamics(poses[1, :1], torch.zeros(1, 6, dtype=D), torch.zeros(1, 6, dtype=D), PLANT)
    torch.testing.assert_close(forces[1], rest.expand(5, 6))


# ------------------------------------------------------------------ primed predictors
def _arx_record(n: int, seed: int = 0):
    """A stable ARX(2, 3) model and a record it generates from random forces (its own output exactly)."""
    g = torch.Generator().manual_seed(seed)
    A = [0.5 * torch.eye(6, dtype=D), 0.3 * torch.eye(6, dtype=D)]
    B = [0.01 * torch.randn(6, 6, generator=g, dtype=D) for _ in range(3)]
    c = 0.1 * torch.randn(6, generator=g, dtype=D)
    u = 6 + torch.randn(n, 6, generator=g, dtype=D)
    y = [torch.randn(6, generator=g, dtype=D) for _ in range(2)]
    for t in range(1, n - 1):
        y.append(c + y[t] @ A[0].T + y[t - 1] @ A[1].T + sum(u[t - j] @ B[j].T for j in range(3)))
    return A, B, c, torch.stack(y), u


def test_primed_linear_predictor_predicts_its_own_record_exactly():
    A, B, c, y, u = _arx_record(20)
    pred = LinearPredictor(A, B, c, hp=4)
    pred.reset(1)
    pred.prime(y[None, 2:10], u[None, 2:10])  # y(−8) … y(−1), u(−8) … u(−1) with t = 0 at index 10
    pred.observe(meas(y[10], u[9]), u[9:10])
    torch.testing.assert_close(pred.predict(u[None, 10:14]), y[None, 11:15], rtol=0, atol=1e-12)


def test_unprimed_linear_predictor_assumes_the_plant_at_rest():
    A, B, c, y, u = _arx_record(20)
    pred = LinearPredictor(A, B, c, hp=2)
    pred.reset(1)
    pred.observe(meas(y[10], u[9]), u[9:10])
    torch.testing.assert_close(pred.pose_hist, y[10].expand(1, 2, 6))
    torch.testing.assert_close(pred.force_hist, u[9].expand(1, 2, 6))


def test_primed_array_predictor_warms_its_state_along_the_prehistory():
    torch.manual_seed(0)
    array = build_model("predictor_array").double()  # the HCDRNN array, recurrent
    pred = ArrayPredictor(array)
    g = torch.Generator().manual_seed(3)
    L, hp = 6, array.config.hp
    poses = torch.tensor(HOME_POSE, dtype=D) + 0.01 * torch.randn(2, L, 6, generator=g, dtype=D)
    forces = 6 + torch.randn(2, L, 6, generator=g, dtype=D)
    pred.reset(2)
    pred.prime(poses, forces)
    state = array.initial_state((2,))  # by hand: the array stepped at every τ with full lags up to τ = −2
    ahead = torch.cat([forces, forces[:, -1:].expand(2, hp, 6)], 1)
    for i in range(max(array.config.n_y, array.config.n_u) - 1, L - 1):
        _, state = array.step(poses[:, i + 1 - array.config.n_y : i + 1], forces[:, i + 1 - array.config.n_u : i],
                              ahead[:, i : i + hp], state)
    for got, want in zip(tree_leaves(pred.state), tree_leaves(state)):
        torch.testing.assert_close(got, want)
    assert any(not torch.equal(a, b) for a, b in zip(tree_leaves(state), tree_leaves(array.initial_state((2,)))))
    torch.testing.assert_close(pred.pose_hist, poses[:, -array.config.n_y:])
    torch.testing.assert_close(pred.force_hist, forces[:, L - array.config.n_u : -1])


def test_array_predictor_with_a_shorter_horizon_is_the_first_levels():
    torch.manual_seed(0)
    array = build_model("predictor_array").double()
    full, short = ArrayPredictor(array), ArrayPredictor(array, hp=2)
    for p in (full, short):
        p.reset(1)
        p.observe(meas(torch.tensor(HOME_POSE), torch.full((6,), 6.0)), torch.full((1, 6), 6.0, dtype=D))
    U = 6 + torch.rand(1, 2, 6, dtype=D)
    held = torch.cat([U, U[:, -1:].expand(1, array.config.hp - 2, 6)], 1)
    torch.testing.assert_close(short.predict(U), full.predict(held)[:, :2])
    with pytest.raises(ConfigError):
        ArrayPredictor(array, hp=array.config.hp + 1)


@pytest.mark.parametrize("bad", [torch.zeros(1, 1, 6, dtype=D), torch.zeros(3, 4, 6, dtype=D),
                                 torch.full((1, 4, 6), math.nan, dtype=D)])
def test_prime_rejects_short_mismatched_or_non_finite_prehistory(bad):
    A, B, c, _, _ = _arx_record(5)
    pred = LinearPredictor(A, B, c)
    pred.reset(2)
    with pytest.raises(ConfigError):
        pred.prime(bad, bad)


def test_controller_primes_at_reset_where_the_prehistory_fits_the_batch():
    """The pre-history is handed to ``prime`` by ``reset`` (so the first step costs what the others do):
    at construction (B = 1) a one-row pre-history primes at once, a two-row one waits for ``reset(2)``;
    the primed histories are the pre-history's last samples either way."""
    A, B, c, y, u = _arx_record(20)
    for rows in (1, 2):
        past = (y[None, :10].expand(rows, 10, 6), u[None, :10].expand(rows, 10, 6))
        ctrl = NMPCController(NMPCProblem(LinearPredictor(A, B, c), hp=3, hu=2, solver="gauss_newton"),
                              prehistory=past)
        pred = ctrl.problem.predictor
        assert (pred.pose_hist is None) == (rows == 2)
        ctrl.reset(2)
        torch.testing.assert_close(pred.pose_hist, y[None, 10 - pred.n_y : 10].expand(2, pred.n_y, 6))
        torch.testing.assert_close(pred.force_hist, u[None, 10 - pred.n_u : 9].expand(2, pred.n_u - 1, 6))


def test_prehistory_needs_a_predictor_that_can_take_it():
    class NoPrime(PlantPredictor):
        prime = None

    with pytest.raises(ConfigError, match="prime"):
        NMPCController(NMPCProblem(NoPrime(PLANT)), prehistory=(torch.zeros(1, 3, 6), torch.zeros(1, 3, 6)))


# ------------------------------------------------------------------ the end-of-path rule
class Recorder:
    """Feeds forward the reference's inverse-dynamics force and records the reference windows it is shown."""

    horizon = 4

    def reset(self, batch=1):
        self.windows = []

    def step(self, measurement, reference):
        self.windows.append(reference.pose.clone())
        return inverse_dynamics(measurement.pose, measurement.pose_dot, reference.pose_ddot[:, 0], PLANT), StepInfo()


def test_run_with_steps_scores_the_path_and_previews_the_formula_past_its_end():
    exp = tracking.EXPERIMENTS["sinusoid"]
    path, longer = exp.path(0.01), exp.sample(0.01, after=4)
    ctrl = Recorder()
    result = run_closed_loop(PLANT, ctrl, longer, ClosedLoopConfig(substeps=1), steps=len(path))
    assert result.pose.shape[1] == len(ctrl.windows) == len(path)
    torch.testing.assert_close(result.pose_ref[0], path.pose)
    torch.testing.assert_close(ctrl.windows[-1][0], longer.pose[-5:])  # the formula, not the last sample repeated
    with pytest.raises(ConfigError, match="steps"):
        run_closed_loop(PLANT, ctrl, path, steps=len(path) + 1)


@pytest.mark.slow
def test_run_experiments_previews_every_row_and_cuts_each_to_its_path():
    exps = [tracking.EXPERIMENTS["step"], tracking.EXPERIMENTS["sinusoid"]]  # 10 s and 2.1 s
    bank = {}

    def make(u0, exp=None):
        bank["c"] = Recorder()
        return bank["c"]

    out = tracking.run_experiments(exps, {"rec": make}, PLANT, preview=3)["rec"]
    for b, e in enumerate(exps):
        path = e.path(0.01)
        assert out[b].pose.shape[1] == len(path)
        last, longer = bank["c"].windows[len(path) - 1][b], e.sample(0.01, after=3).pose
        torch.testing.assert_close(last[:4], longer[-4:])  # the path's end and 3 samples of its formula beyond
        torch.testing.assert_close(last[4], longer[-1])  # then held


# ------------------------------------------------------------------ metrics before and after the start-up
def test_metrics_split_the_start_up_from_the_steady_state():
    n = 50
    t = torch.arange(n, dtype=D) * 0.01
    err = torch.where(t < tracking.START_TRANSIENT - 1e-9, 1e-3, 1e-5)[:, None].expand(n, 6)
    result = type("R", (), {})()
    result.error, result.forces, result.t = err[None], torch.zeros(1, n, 6, dtype=D), t
    result.violations, result.infos = 0, [StepInfo() for _ in range(n)]
    m = tracking.metrics(result)
    assert m[f"IAE xyz t < {tracking.START_TRANSIENT} s"] == pytest.approx(1e-3)
    assert m[f"IAE xyz t >= {tracking.START_TRANSIENT} s"] == pytest.approx(1e-5)
    assert m["IAE xyz"] == pytest.approx((20 * 1e-3 + 30 * 1e-5) / 50)


def test_error_log_figure_draws_the_position_error_norm_on_a_log_scale():
    from hcdrnn.control import ClosedLoopResult
    from hcdrnn.experiments.figures import error_log

    n = 6
    t = torch.arange(n, dtype=D) * 0.01
    ref = torch.zeros(1, n, 6, dtype=D)
    pose = torch.zeros(1, n, 6, dtype=D)
    pose[0, :, 0], pose[0, :, 1], pose[0, :, 3] = 3e-4, 4e-4, 1.0  # |e| over x, y, z = 5e-4; roll ignored
    pose[0, 0] = 0.0  # no error at t = 0: drawn at the floor
    res = ClosedLoopResult(t, pose, pose, ref, pose, pose, 0)
    fig = error_log({"a": res}, "test")
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [1e-9] + [5e-4] * (n - 1), rtol=1e-12)


def test_array_predictor_in_initial_state_mode_predicts_from_the_initial_state_every_step():
    torch.manual_seed(0)
    array = build_model("predictor_array").double()
    g = torch.Generator().manual_seed(5)
    stateless, fresh = ArrayPredictor(array, state="initial"), ArrayPredictor(array)
    stateless.reset(1)
    for _ in range(4):
        pose = torch.tensor(HOME_POSE, dtype=D) + 0.01 * torch.randn(1, 6, generator=g, dtype=D)
        force = 6 + torch.randn(1, 6, generator=g, dtype=D)
        stateless.observe(meas(pose, force), force)
        stateless.commit(force[:, None].repeat(1, array.config.hp, 1))
    fresh.reset(1)
    fresh.pose_hist, fresh.force_hist = stateless.pose_hist, stateless.force_hist
    fresh.state = array.initial_state((1,))
    U = 6 + torch.rand(1, array.config.hp, 6, dtype=D)
    torch.testing.assert_close(stateless.predict(U), fresh.predict(U))
    with pytest.raises(ConfigError, match="state"):
        ArrayPredictor(array, state="frozen")


def test_initial_state_mode_is_primed_without_warming_and_follows_in_place_changes():
    torch.manual_seed(0)
    array = build_model("predictor_array").double()  # HCDRNN members: the initial state holds the buffer z0
    pred = ArrayPredictor(array, state="initial")
    g = torch.Generator().manual_seed(3)
    poses = torch.tensor(HOME_POSE, dtype=D) + 0.01 * torch.randn(1, 6, 6, generator=g, dtype=D)
    forces = 6 + torch.randn(1, 6, 6, generator=g, dtype=D)
    pred.reset(1)
    pred.prime(poses, forces)
    for got, want in zip(tree_leaves(pred.state), tree_leaves(array.initial_state((1,)))):
        assert torch.equal(got, want)
    with torch.no_grad():
        array.member.z0.mul_(0.5)  # in place, as load_state_dict would
    pred.observe(meas(poses[:, -1], forces[:, -1]), forces[:, -1])
    for got, want in zip(tree_leaves(pred.state), tree_leaves(array.initial_state((1,)))):
        assert torch.equal(got, want)


# ------------------------------------------------------------------ offset-free tracking
UNBOUNDED = dict(u_min=-math.inf, u_max=math.inf, du_max=math.inf, y_min=(-math.inf,) * 6, y_max=(math.inf,) * 6)


def _closed_loop_with_bias(A, B, bias, gain, profile, steps=150, target=0.3):
    """An ARX plant whose constant term the model lacks (a constant disturbance), under the NMPC on
    the model; returns the final tracking error and the controller."""
    eye = torch.eye(6, dtype=D)
    model = LinearPredictor([a * eye for a in A], [b * eye for b in B], hp=5)
    ctrl = NMPCController(NMPCProblem(model, hp=5, hu=5, solver="gauss_newton", y_scale=1.0, **UNBOUNDED),
                          initial_force=torch.zeros(1, 6, dtype=D), disturbance_gain=gain, disturbance_profile=profile)
    ctrl.reset(1)
    ys, u_last = [torch.zeros(1, 6, dtype=D)] * len(A), torch.zeros(1, 6, dtype=D)
    ref = torch.full((1, 6, 6), target, dtype=D)
    for _ in range(steps):
        u, _ = ctrl.step(Measurement(0.0, ys[-1], torch.zeros(1, 6, dtype=D), u_last),
                         ReferenceWindow(ref, torch.zeros_like(ref), torch.zeros_like(ref)))
        ys.append(bias + sum(a * ys[-1 - i] for i, a in enumerate(A)) + B[0] * u)
        u_last = u
    return float((ys[-1] - target).abs().max()), ctrl


@pytest.mark.parametrize("A, profile", [([0.0], "constant"), ([2.0, -1.0], "integrating")],
                         ids=["static plant, output offset", "double integrator, force bias"])
def test_disturbance_estimate_removes_the_offset_a_constant_bias_leaves(A, profile):
    off, _ = _closed_loop_with_bias(A, [0.1], 0.01, 0.0, profile)
    on, ctrl = _closed_loop_with_bias(A, [0.1], 0.01, 0.5, profile)
    assert off > 1e-3  # the model-based loop keeps an offset
    assert on < 1e-8
    torch.testing.assert_close(ctrl.disturbance, torch.full((1, 6), 0.01, dtype=D))  # d → the one-step bias


def test_disturbance_estimate_is_the_filtered_one_step_error():
    eye = torch.eye(6, dtype=D)
    model = LinearPredictor([eye], [0.1 * eye], hp=3)
    ctrl = NMPCController(NMPCProblem(model, hp=3, hu=3, solver="gauss_newton", y_scale=1.0, **UNBOUNDED),
                          initial_force=torch.zeros(1, 6, dtype=D), disturbance_gain=0.25)
    ref = torch.zeros(1, 4, 6, dtype=D)
    win = ReferenceWindow(ref, ref, ref)
    ctrl.reset(1)
    u, _ = ctrl.step(Measurement(0.0, torch.zeros(1, 6, dtype=D), torch.zeros(1, 6, dtype=D), torch.zeros(1, 6, dtype=D)), win)
    predicted = 0.1 * u  # ŷ(t+1|t) of the model y(t+1) = y(t) + 0.1 u(t)
    y = predicted + 0.04
    ctrl.step(Measurement(0.01, y, torch.zeros(1, 6, dtype=D), u), win)
    torch.testing.assert_close(ctrl.disturbance, torch.full((1, 6), 0.25 * 0.04, dtype=D))
    with pytest.raises(ConfigError):
        NMPCController(ctrl.problem, disturbance_gain=1.5)
    with pytest.raises(ConfigError):
        NMPCController(ctrl.problem, disturbance_profile="ramp")


def test_nmpc_controller_primes_its_predictor_at_the_first_step_of_every_run():
    A, B, c, y, u = _arx_record(20)
    pred = LinearPredictor(A, B, c, hp=3)
    past = (torch.stack([y[2:10], y[3:11]]), torch.stack([u[2:10], u[3:11]]))  # two rows
    ctrl = NMPCController(NMPCProblem(pred, hp=3, hu=3, solver="gauss_newton", **UNBOUNDED),
                          initial_force=torch.stack([u[9], u[10]]), prehistory=past)
    ref = torch.zeros(2, 4, 6, dtype=D)
    for _ in range(2):  # a second run starts from the pre-history again
        ctrl.reset(2)
        ctrl.step(Measurement(0.0, torch.stack([y[10], y[11]]), torch.zeros(2, 6, dtype=D), torch.zeros(2, 6, dtype=D)),
                  ReferenceWindow(ref, ref, ref))
        torch.testing.assert_close(pred.pose_hist, torch.stack([y[9:11], y[10:12]]))
        torch.testing.assert_close(pred.force_hist, torch.stack([u[8:10], u[9:11]]))


def test_study_force_statistics():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from nmpc_formulation import force_stats

    f = np.zeros((5, 6))
    f[:, 0] = [0.0, 1.0, 0.0, 1.0, 3.0]  # steps +1, −1, +1, +2: two of three consecutive pairs reverse
    stats = force_stats(f)
    assert stats["effort"] == pytest.approx(5 / 4)
    assert stats["max |dF|"] == 2.0
    assert stats["sign flips"] == pytest.approx(2 / 18)  # zero steps on legs 2–6 never count as a reversal


@pytest.mark.parametrize("lags", [(2, 3), (3, 4)])
def test_arx_mpc_uses_the_configured_window_fitted_on_the_training_split(lags):
    from hcdrnn.control.predictors import fit_arx
    from hcdrnn.data import GeneratorConfig, generate_dataset

    ds = generate_dataset(None, GeneratorConfig(trajectories=3, duration=0.6, paper_paths=False), progress=False)
    setup = tracking.NMPCSetup(arx_lags=lags, prehistory=0)
    make = tracking.controller_factories(PLANT, {}, ds, setup=setup)["arx_mpc"]
    u0 = inverse_dynamics(*(torch.tensor([v], dtype=D) for v in (HOME_POSE, [0.0] * 6, [0.0] * 6)), PLANT)
    model = make(u0).problem.predictor
    assert (model.n_y, model.n_u) == lags
    ref = fit_arx([(torch.as_tensor(r.pose), torch.as_tensor(r.forces)) for r in ds.split("train")], *lags)
    torch.testing.assert_close(model.A, torch.stack(list(ref.A)), rtol=0, atol=0)
    torch.testing.assert_close(model.B, torch.stack(list(ref.B)), rtol=0, atol=0)
