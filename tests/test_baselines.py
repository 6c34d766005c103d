"""Baseline controllers (PID, sliding mode, computed torque) and the TS fuzzy predictor."""

from __future__ import annotations

import pytest
import torch

from hcdrnn.control import ClosedLoopConfig, Measurement, ReferenceWindow, iae, run_closed_loop
from hcdrnn.control.baselines import (
    ComputedTorqueController,
    PIDController,
    SlidingModeController,
    leg_space_mass,
    pid_gains,
)
from hcdrnn.control.fuzzy import fit_ts_fuzzy, regressors
from hcdrnn.plant import default_params
from hcdrnn.plant.trajectories import HOME_POSE, Trajectory, paper_sinusoid, time_grid

torch.set_num_threads(1)

CONTROLLERS = {
    "pid": PIDController,
    "smc": SlidingModeController,
    "computed_torque": ComputedTorqueController,
}
HOME = torch.tensor(HOME_POSE, dtype=torch.float64)


@pytest.fixture(scope="module")
def params():
    return default_params()


def hold(pose: torch.Tensor, duration: float, dt: float = 0.01) -> Trajectory:
    t = time_grid(duration, dt)
    p = pose.repeat(len(t), 1)
    return Trajectory(t, p, torch.zeros_like(p), torch.zeros_like(p), "hold")


def window(pose: torch.Tensor) -> ReferenceWindow:
    p = pose.reshape(1, 1, 6)
    return ReferenceWindow(p, torch.zeros_like(p), torch.zeros_like(p))


def check_forces(result, params) -> None:
    assert torch.isfinite(result.requested).all()
    assert result.violations == 0  # the controller itself kept every force inside the bounds
    assert result.requested.min() >= params.force_min and result.requested.max() <= params.force_max


# ------------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("name", CONTROLLERS)
@pytest.mark.slow
def test_set_point_from_2cm_off_home(name, params):
    """Start 2 cm off home (two directions, one batch), hold home for 3 s: final error < 1 mm."""
    offsets = torch.tensor([[0.02, -0.02, 0.02, 0, 0, 0], [-0.02, 0.0, -0.02, 0, 0, 0]], dtype=torch.float64)
    offsets = 0.02 * offsets / offsets.norm(dim=-1, keepdim=True)  # exactly 2 cm each
    config = ClosedLoopConfig(substeps=1)  # one RK4 step per 10 ms sample: half the run time, ample for a hold
    result = run_closed_loop(params, CONTROLLERS[name](params), hold(HOME, 3.0), config, initial_pose=HOME + offsets,
                             batch=2)
    check_forces(result, params)
    assert torch.isfinite(result.pose).all()
    final = result.error[:, -1].abs()
    assert final.max() < 1e-3, f"{name}: final error {final.tolist()}"


# Regression bounds on the paper sinusoid (27) (IAE per axis, m and rad); measured values in the
# report: PID 4.6e-4 / 9.6e-4 m (x / z), 7.7e-3 rad (roll); SMC 2.9e-5 m; computed torque 4.1e-5 m.
SINUSOID_IAE_BOUND = {"pid": (2e-3, 2e-2), "smc": (5e-4, 5e-4), "computed_torque": (1e-3, 1e-3)}


@pytest.mark.parametrize("name", CONTROLLERS)
@pytest.mark.slow
def test_tracks_paper_sinusoid(name, params):
    result = run_closed_loop(params, CONTROLLERS[name](params), paper_sinusoid(), ClosedLoopConfig())
    check_forces(result, params)
    err = iae(result)[0]
    print(f"\n{name} IAE (x, y, z, roll, pitch, yaw): " + ", ".join(f"{v:.2e}" for v in err.tolist()))
    translation, rotation = SINUSOID_IAE_BOUND[name]
    assert err[:3].max() < translation and err[3:].max() < rotation, f"{name}: IAE {err.tolist()}"


# ----------------------------------------------------------------------------------- PID details
def test_pid_gains_follow_the_documented_rule(params):
    g = pid_gains(params, 0.01)
    lam_min = float(torch.linalg.eigvalsh(leg_space_mass(params)).min())
    assert g.kd == pytest.approx(1.6 * lam_min / 0.01)
    assert g.kp == pytest.approx(g.kd**2 / (4 * lam_min))
    assert g.ki == pytest.approx(g.kp)
    assert (g.kp, g.kd) == (pytest.approx(1810.2, abs=0.1), pytest.approx(45.25, abs=0.01))


def test_pid_anti_windup_keeps_the_integrator_bounded(params):
    """Held 25 cm below the reference for 2 s, every leg saturates; the integrator must not wind up,
    so once the error vanishes the forces are back at the static operating point at once."""
    pid = PIDController(params)
    pid.reset(1)
    ref = window(HOME)
    low = (HOME - torch.tensor([0, 0, 0.25, 0, 0, 0], dtype=torch.float64)).unsqueeze(0)
    last = torch.zeros(1, 6, dtype=torch.float64)
    for k in range(200):
        forces, _ = pid.step(Measurement(k * 0.01, low, torch.zeros_like(low), last), ref)
        last = forces
        assert pid.integral.abs().max() <= pid.gains.integral_limit + 1e-15
    assert (forces == params.force_max).all()  # saturated throughout
    assert pid.integral.abs().max() < 1e-12  # conditional integration: nothing integrated while saturated
    forces, _ = pid.step(Measurement(2.0, HOME.unsqueeze(0), torch.zeros(1, 6, dtype=torch.float64), last), ref)
    static = torch.full((6,), 6.4335, dtype=torch.float64)  # static forces at home (docs/plant.md)
    torch.testing.assert_close(forces[0], static, atol=1e-3, rtol=0)


def test_pid_integrator_is_clamped_without_saturation(params):
    """With infinite force bounds the clamp alone bounds the integrator."""
    pid = PIDController(params)
    pid.lo, pid.hi = -float("inf"), float("inf")  # as for a plant without force bounds
    pid.reset(1)
    off = (HOME + torch.tensor([0, 0, 0.05, 0, 0, 0], dtype=torch.float64)).unsqueeze(0)
    for k in range(150):  # 5 cm in z is ≈ 1.7 cm per leg: the 8.8 mm·s clamp is reached after ≈ 0.5 s
        pid.step(Measurement(k * 0.01, off, torch.zeros_like(off), torch.zeros_like(off)), window(HOME))
    assert pid.integral.abs().max() == pytest.approx(pid.gains.integral_limit)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_non_finite_measurement_gives_safe_forces(name, params):
    ctrl = CONTROLLERS[name](params)
    ctrl.reset(1)
    bad = torch.full((1, 6), float("nan"), dtype=torch.float64)
    last = torch.full((1, 6), 5.0, dtype=torch.float64)
    forces, info = ctrl.step(Measurement(0.0, bad, bad, last), window(HOME))
    assert torch.isfinite(forces).all() and info.fallback
    assert (forces >= params.force_min).all() and (forces <= params.force_max).all()


# ------------------------------------------------------------------------------------- TS fuzzy
def linear_arx_data(n_traj: int, n: int, seed: int):
    """Trajectories of a stable linear ARX system with n_y = 2, n_u = 3, and its parameters."""
    g = torch.Generator().manual_seed(seed)
    eye = torch.eye(6, dtype=torch.float64)
    a1 = 1.2 * eye + 0.05 * torch.randn(6, 6, generator=g, dtype=torch.float64)
    a2 = -0.5 * eye + 0.05 * torch.randn(6, 6, generator=g, dtype=torch.float64)
    bs = [0.1 * torch.randn(6, 6, generator=g, dtype=torch.float64) for _ in range(3)]
    c = 0.1 * torch.randn(6, generator=g, dtype=torch.float64)
    companion = torch.cat([torch.cat([a1, a2], 1), torch.cat([eye, 0 * eye], 1)])
    assert torch.linalg.eigvals(companion).abs().max() < 1  # stable

    def step(y1, y0, u2, u1, u0):  # y(t+1) from y(t), y(t−1), u(t), u(t−1), u(t−2)
        return a1 @ y1 + a2 @ y0 + bs[0] @ u2 + bs[1] @ u1 + bs[2] @ u0 + c

    trajs = []
    for _ in range(n_traj):
        u = torch.randn(n, 6, generator=g, dtype=torch.float64)
        y = torch.zeros(n, 6, dtype=torch.float64)
        y[:2] = torch.randn(2, 6, generator=g, dtype=torch.float64)
        for t in range(2, n):
            y[t] = step(y[t - 1], y[t - 2], u[t - 1], u[t - 2], u[t - 3] if t >= 3 else 0 * u[0])
        trajs.append((y, u))
    return trajs, step, torch.cat([a1, a2, *bs], 1).T, c


def test_ts_fuzzy_recovers_a_linear_system_exactly():
    trajs, step, theta, c = linear_arx_data(3, 300, seed=0)
    model = fit_ts_fuzzy(trajs, n_y=2, n_u=3, rules=(3, 3), scheduling=(0, 2))
    assert model.config.n_rules == 9
    # every rule collapses onto the one affine model
    torch.testing.assert_close(model.theta, theta.expand_as(model.theta), atol=1e-8, rtol=0)
    torch.testing.assert_close(model.bias, c.expand_as(model.bias), atol=1e-8, rtol=0)
    # and the recursive multi-step prediction reproduces the system on fresh data
    y, u = linear_arx_data(1, 60, seed=1)[0][0]
    t, hp = 20, 30
    pred = model.predict(y[None, t - 1 : t + 1], u[None, t - 2 : t], u[None, t : t + hp])  # (1, Hp, 6)
    ys = [y[t - 1], y[t]]
    for k in range(hp):
        ys.append(step(ys[-1], ys[-2], u[t + k], u[t + k - 1], u[t + k - 2]))
    torch.testing.assert_close(pred[0], torch.stack(ys[2:]), atol=1e-8, rtol=0)


@pytest.fixture(scope="module")
def stewart_data():
    from hcdrnn.data import GeneratorConfig, generate_dataset

    ds = generate_dataset(None, GeneratorConfig(trajectories=4, duration=2.0, paper_paths=False), progress=False)
    as_pair = lambda r: (torch.tensor(r.pose), torch.tensor(r.forces))  # noqa: E731
    train = [as_pair(r) for r in ds.trajectories.values() if r.split == "train"]
    test = [as_pair(r) for r in ds.trajectories.values() if r.split == "test"]
    assert train and test
    return train, test


@pytest.fixture(scope="module")
def stewart_model(stewart_data):
    return fit_ts_fuzzy(stewart_data[0], n_y=2, n_u=3, rules=(3, 3))


def test_ts_fuzzy_beats_persistence_on_held_out_stewart_data(stewart_model, stewart_data):
    for pose, forces in stewart_data[1]:
        pred, target = stewart_model.one_step_trajectory(pose, forces)
        _, current, _ = regressors(pose, forces, 2, 3)
        rmse = (pred - target).square().mean(0).sqrt()
        persistence = (current - target).square().mean(0).sqrt()
        print(f"\nTS fuzzy 1-step RMSE {rmse.tolist()}\npersistence       {persistence.tolist()}")
        assert (rmse < 0.5 * persistence).all()


def test_ts_fuzzy_predict_is_differentiable_and_causal(stewart_model, stewart_data):
    pose, forces = stewart_data[1][0]
    t, hp = 50, 4
    U = forces[None, t : t + hp].clone().requires_grad_(True)  # (1, Hp, 6)
    pred = stewart_model.predict(pose[None, t - 1 : t + 1], forces[None, t - 2 : t], U)
    assert pred.shape == (1, hp, 6) and torch.isfinite(pred).all()
    # the recorded forces reproduce the recorded poses closely over the horizon
    assert (pred[0] - pose[t + 1 : t + 1 + hp]).abs().max() < 1e-3
    jac = torch.autograd.functional.jacobian(
        lambda u: stewart_model.predict(pose[None, t - 1 : t + 1], forces[None, t - 2 : t], u), U.detach()
    )  # (1, Hp, 6, 1, Hp, 6)
    jac = jac[0, :, :, 0]  # (Hp, 6, Hp, 6): ∂ŷ(t+1+k)/∂u(t+j)
    assert torch.isfinite(jac).all()
    for k in range(hp):
        assert jac[k, :, k].abs().max() > 0  # u(t+k) reaches ŷ(t+k+1)
        assert (jac[k, :, k + 1 :] == 0).all()  # and nothing later does (causality)
    pred.sum().backward()
    assert U.grad is not None and torch.isfinite(U.grad).all() and U.grad.abs().max() > 0
