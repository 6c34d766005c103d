"""Tests of the NMPC (hcdrnn.control.nmpc) and its predictors (hcdrnn.control.predictors)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from hcdrnn.control.base import Controller, Measurement, ReferenceWindow
from hcdrnn.control.harness import iae, run_closed_loop
from hcdrnn.control.nmpc import NMPCController, NMPCProblem
from hcdrnn.control.predictors import ArrayPredictor, LinearPredictor, PlantPredictor, Predictor, fit_arx
from hcdrnn.errors import SimulationError, WorkspaceError
from hcdrnn.models import build_model
from hcdrnn.plant import default_params, inverse_dynamics
from hcdrnn.plant.trajectories import HOME_POSE, Trajectory, paper_sinusoid, time_grid

D = torch.float64
HOME = torch.tensor(HOME_POSE, dtype=D)
UNBOUNDED = dict(u_min=-math.inf, u_max=math.inf, du_max=math.inf,
                 y_min=(-math.inf,) * 6, y_max=(math.inf,) * 6)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny ops on a busy box
    yield
    torch.set_num_threads(threads)


def meas(pose, last, rate=None, t=0.0) -> Measurement:
    pose = torch.as_tensor(pose, dtype=D).reshape(-1, 6)
    rate = torch.zeros_like(pose) if rate is None else rate
    return Measurement(t, pose, rate, torch.as_tensor(last, dtype=D).reshape(-1, 6))


def window(targets: torch.Tensor) -> ReferenceWindow:
    """Reference rows 0..H_p with ``targets (B, H_p, 6)`` as rows 1..H_p."""
    pose = torch.cat([targets[:, :1], targets], dim=1)
    return ReferenceWindow(pose, torch.zeros_like(pose), torch.zeros_like(pose))


# ------------------------------------------------------------------ linear plant: known answers
def _linear_case(seed: int = 0):
    g = np.random.default_rng(seed)
    A = [0.6 * np.eye(6) + 0.05 * g.standard_normal((6, 6)), 0.2 * np.eye(6) + 0.05 * g.standard_normal((6, 6))]
    B = [np.eye(6) + 0.2 * g.standard_normal((6, 6)), 0.3 * g.standard_normal((6, 6))]
    c = 0.1 * g.standard_normal(6)
    y_old, y_now, u_old, u_prev = (g.standard_normal(6) for _ in range(4))
    R = g.standard_normal((3, 6))
    pred = LinearPredictor([torch.tensor(a) for a in A], [torch.tensor(b) for b in B], torch.tensor(c))
    pred.reset(1)
    pred.observe(meas(y_old, u_old), torch.tensor(u_old).reshape(1, 6))
    pred.observe(meas(y_now, u_prev), torch.tensor(u_prev).reshape(1, 6))

    def predict_np(U):  # U (2, 6) → Ŷ (3, 6), written out from the ARX equations
        u = [u_prev, U[0], U[1], U[1]]  # u(t-1), u(t), u(t+1), u(t+2) = u(t+1) (hold)
        y = [y_old, y_now]
        for k in range(3):
            y.append(A[0] @ y[-1] + A[1] @ y[-2] + B[0] @ u[k + 1] + B[1] @ u[k] + c)
        return np.stack(y[2:])

    phi = predict_np(np.zeros((2, 6))).ravel()
    gam = np.stack([predict_np(e.reshape(2, 6)).ravel() - phi for e in np.eye(12)], axis=1)  # (18, 12), exact (affine)
    return pred, R, u_prev, phi, gam


def _closed_form(R, u_prev, phi, gam, rho1, rho2, ys, us):
    """argmin ρ1‖(R − Φ − ΓU)/ys‖² + ρ2‖(DU − d0)/us‖² by numpy lstsq."""
    d = np.eye(12) - np.eye(12, k=-6)
    d0 = np.concatenate([u_prev, np.zeros(6)])
    a = np.vstack([math.sqrt(rho1) / ys * gam, math.sqrt(rho2) / us * d])
    b = np.concatenate([math.sqrt(rho1) / ys * (R.ravel() - phi), math.sqrt(rho2) / us * d0])
    return np.linalg.lstsq(a, b, rcond=None)[0].reshape(2, 6)


@pytest.mark.parametrize("ys", [1.0, 0.05])
def test_gauss_newton_on_linear_plant_matches_least_squares(ys):
    pred, R, u_prev, phi, gam = _linear_case()
    prob = NMPCProblem(pred, solver="gauss_newton", y_scale=ys, **UNBOUNDED)
    res = prob.solve(torch.tensor(R)[None], torch.tensor(u_prev)[None])
    want = _closed_form(R, u_prev, phi, gam, 0.8, 0.2, ys, 1.0)
    np.testing.assert_allclose(res.U[0].numpy(), want, atol=1e-6, rtol=0)
    np.testing.assert_allclose(res.Y[0].numpy().ravel(), phi + gam @ want.ravel(), atol=1e-6)
    assert bool(res.converged.all()) and res.iterations == 1  # a linear model: one exact Gauss–Newton step
    # the cost is the documented J
    e = (R.ravel() - phi - gam @ want.ravel()) / ys
    du = np.diff(np.vstack([u_prev, want]), axis=0)
    np.testing.assert_allclose(float(res.cost[0]), 0.8 * e @ e + 0.2 * (du**2).sum(), rtol=1e-9)


def _riccati_first_move(A, B, x0, u_prev, horizon, rho1, rho2):
    """First force of the finite-horizon LQR with a Δu penalty, by the backward Riccati recursion.

    Augmented state ``z = [x; u(t−1)]``, input ``v = Δu``: ``z⁺ = F z + G v``; stage cost
    ``ρ2‖v‖² + ρ1‖x⁺‖²``. Dynamic programming, independent of the NMPC's least-squares formulation.
    """
    n = A.shape[0]
    F = np.block([[A, B], [np.zeros((n, n)), np.eye(n)]])
    G = np.vstack([B, np.eye(n)])
    Q = np.diag(np.r_[np.ones(n), np.zeros(n)])
    S = np.zeros((2 * n, 2 * n))
    for _ in range(horizon):
        P = rho1 * Q + S
        K = np.linalg.solve(rho2 * np.eye(n) + G.T @ P @ G, G.T @ P @ F)
        S = F.T @ P @ F - F.T @ P @ G @ K
    return u_prev - K @ np.r_[x0, u_prev]


@pytest.mark.parametrize("horizon", [1, 4, 12])
def test_nmpc_on_a_linear_state_space_plant_matches_the_lqr_solution(horizon):
    """Unconstrained, H_u = H_p: the NMPC's first move is the finite-horizon LQR's (Riccati recursion)."""
    g = np.random.default_rng(3)
    A = 0.9 * np.linalg.qr(g.standard_normal((6, 6)))[0]  # stable, oscillatory
    B = 0.1 * g.standard_normal((6, 6)) + 0.05 * np.eye(6)
    x0, u_prev = g.standard_normal(6), g.standard_normal(6)
    pred = LinearPredictor([torch.tensor(A)], [torch.tensor(B)], hp=horizon)  # x(t+1) = A x(t) + B u(t)
    pred.reset(1)
    pred.observe(meas(x0, u_prev), torch.tensor(u_prev).reshape(1, 6))
    prob = NMPCProblem(pred, hp=horizon, hu=horizon, solver="gauss_newton", y_scale=1.0, **UNBOUNDED)
    res = prob.solve(torch.zeros(1, horizon, 6, dtype=D), torch.tensor(u_prev)[None])
    want = _riccati_first_move(A, B, x0, u_prev, horizon, 0.8, 0.2)
    np.testing.assert_allclose(res.U[0, 0].numpy(), want, atol=1e-6, rtol=0)  # LM damping λ = 1e-9


@pytest.mark.parametrize("u_lim", [5.0, 0.5])
def test_gauss_newton_reaches_the_constrained_qp_optimum(u_lim):
    """Rate limits active on a linear model (and the force box too, for u_lim = 0.5): the active-set
    Gauss–Newton step reaches the optimum of the constrained QP as solved by IPOPT (the optional
    CasADi extra)."""
    gap = 1e-7
    ca = pytest.importorskip("casadi")
    pred, R, u_prev, phi, gam = _linear_case()
    u_prev = np.clip(u_prev, -0.5, 0.5)
    R = R * 10  # far targets: limits bind
    bounds = dict(u_min=-u_lim, u_max=u_lim, du_max=0.3, y_min=(-math.inf,) * 6, y_max=(math.inf,) * 6)
    prob = NMPCProblem(pred, solver="gauss_newton", y_scale=0.05, iterations=20, **bounds)
    res = prob.solve(torch.tensor(R)[None], torch.tensor(u_prev)[None])
    U = ca.MX.sym("U", 12)
    e = (ca.DM(R.ravel()) - ca.DM(phi) - ca.DM(gam) @ U) / 0.05
    du = U - ca.vertcat(ca.DM(u_prev), U[:6])
    nlp = {"x": U, "f": 0.8 * ca.sumsqr(e) + 0.2 * ca.sumsqr(du), "g": du}
    solver = ca.nlpsol("qp", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12})
    sol = solver(x0=np.tile(u_prev, 2), lbx=-u_lim, ubx=u_lim, lbg=-0.3, ubg=0.3)
    best = float(sol["f"])
    assert solver.stats()["success"]
    assert np.abs(np.array(sol["g"])).max() > 0.3 - 1e-6  # a rate limit is active
    assert best * (1 - 1e-9) <= float(res.cost[0]) <= best * (1 + gap)


def test_gauss_newton_with_sixty_decision_variables_reaches_the_ipopt_optimum():
    """H_p = H_u = 10 (60 forces) on a linear model, with force-box and rate limits active: the
    active-set Gauss–Newton step reaches the constrained QP optimum that IPOPT finds."""
    ca = pytest.importorskip("casadi")
    g = np.random.default_rng(3)
    A = [0.6 * np.eye(6) + 0.03 * g.standard_normal((6, 6)), 0.2 * np.eye(6) + 0.03 * g.standard_normal((6, 6))]
    B = [0.1 * (np.eye(6) + 0.2 * g.standard_normal((6, 6))), 0.03 * g.standard_normal((6, 6))]
    pred = LinearPredictor([torch.tensor(a) for a in A], [torch.tensor(b) for b in B], hp=10)
    pred.reset(1)
    u_prev = np.clip(g.standard_normal(6), -0.5, 0.5)
    for y in (g.standard_normal(6), g.standard_normal(6)):
        pred.observe(meas(y, u_prev), torch.tensor(u_prev).reshape(1, 6))
    R = 2 * g.standard_normal((10, 6))
    lim = dict(u_min=-1.0, u_max=1.0, du_max=0.3, y_min=(-math.inf,) * 6, y_max=(math.inf,) * 6)
    prob = NMPCProblem(pred, hp=10, hu=10, solver="gauss_newton", y_scale=0.5, iterations=20, **lim)
    res = prob.solve(torch.tensor(R)[None], torch.tensor(u_prev)[None])
    with torch.no_grad():  # the affine model Ŷ = φ + Γ U, read off the predictor exactly
        phi = prob.predict(torch.zeros(1, 10, 6, dtype=D)).reshape(60).numpy()
        gam = np.stack([prob.predict(torch.tensor(e).reshape(1, 10, 6)).reshape(60).numpy() - phi
                        for e in np.eye(60)], axis=1)
    U = ca.MX.sym("U", 60)
    e = (ca.DM(R.ravel()) - ca.DM(phi) - ca.DM(gam) @ U) / 0.5
    du = U - ca.vertcat(ca.DM(u_prev), U[:54])
    nlp = {"x": U, "f": 0.8 * ca.sumsqr(e) + 0.2 * ca.sumsqr(du), "g": du}
    solver = ca.nlpsol("qp", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12})
    sol = solver(x0=np.tile(u_prev, 10), lbx=-1.0, ubx=1.0, lbg=-0.3, ubg=0.3)
    assert solver.stats()["success"]
    x = np.array(sol["x"]).ravel()
    assert np.abs(np.array(sol["g"])).max() > 0.3 - 1e-6 and np.abs(x).max() > 1 - 1e-6  # both limits bind
    best = float(sol["f"])
    assert best * (1 - 1e-9) <= float(res.cost[0]) <= best * (1 + 1e-7)
    np.testing.assert_allclose(res.U[0].numpy().ravel(), x, atol=1e-4)


def test_paper_solver_converges_to_its_fixed_point():
    """ΔU = ηρ1/(1+ηρ2)·Jᵀ(R−Ŷ) has the tracking least-squares optimum as fixed point (ρ2 only damps)."""
    pred, R, u_prev, phi, gam = _linear_case()
    gain = 0.01 * 0.8 / (1 + 0.01 * 0.2)
    s = np.linalg.svd(gam, compute_uv=False)
    ys = s[0] * math.sqrt(gain)  # scale so that the paper step contracts (rate 1 − (σ_min/σ_max)²)
    prob = NMPCProblem(pred, solver="paper", y_scale=ys, iterations=400, tol=1e-8, **UNBOUNDED)
    res = prob.solve(torch.tensor(R)[None], torch.tensor(u_prev)[None])
    tracking_only = _closed_form(R, u_prev, phi, gam, 0.8, 0.0, ys, 1.0)
    np.testing.assert_allclose(res.U[0].numpy(), tracking_only, atol=1e-6)
    assert bool(res.converged.all())
    one = NMPCProblem(pred, solver="paper", y_scale=ys, **UNBOUNDED)
    one = one.solve(torch.tensor(R)[None], torch.tensor(u_prev)[None])
    err = lambda u: np.abs(u - tracking_only).max()  # noqa: E731
    assert one.iterations == 1 and err(one.U[0].numpy()) < err(np.tile(u_prev, (2, 1)))  # K = 1 moves toward it


def test_gauss_newton_respects_active_constraints():
    pred, R, u_prev, phi, gam = _linear_case()
    u_prev = np.clip(u_prev, -0.5, 0.5)
    prob = NMPCProblem(pred, solver="gauss_newton", y_scale=0.05, u_min=-0.5, u_max=0.5, du_max=0.3,
                       y_min=(-math.inf,) * 6, y_max=(math.inf,) * 6)
    res = prob.solve(torch.tensor(R)[None] * 10, torch.tensor(u_prev)[None])  # far targets: bounds bind
    U = res.U[0].numpy()
    assert U.min() >= -0.5 - 1e-12 and U.max() <= 0.5 + 1e-12
    assert np.abs(np.diff(np.vstack([u_prev, U]), axis=0)).max() <= 0.3 + 1e-12
    hold = prob.cost(torch.tensor(np.tile(u_prev, (1, 2, 1))), torch.tensor(R)[None] * 10, torch.tensor(u_prev)[None])
    assert float(res.cost[0]) < float(hold[0])


def test_fit_arx_recovers_a_known_model():
    pred, *_ = _linear_case(1)
    g = torch.Generator().manual_seed(0)
    trajs = []
    for _ in range(3):
        u = torch.randn(80, 6, generator=g, dtype=D)
        y = [torch.randn(6, generator=g, dtype=D), torch.randn(6, generator=g, dtype=D)]
        for t in range(1, 79):
            y.append(pred.A[0] @ y[t] + pred.A[1] @ y[t - 1] + pred.B[0] @ u[t] + pred.B[1] @ u[t - 1] + pred.c)
        trajs.append((torch.stack(y), u))
    fit = fit_arx(trajs, n_y=2, n_u=2)
    for got, want in ((fit.A, pred.A), (fit.B, pred.B), (fit.c, pred.c)):
        torch.testing.assert_close(got, want, atol=1e-8, rtol=0)


# ------------------------------------------------------------------ Jacobian: autograd vs FD, causality
def _array_predictor(name: str, seed: int = 0) -> ArrayPredictor:
    torch.manual_seed(seed)
    pred = ArrayPredictor(build_model(name).double())
    g = torch.Generator().manual_seed(seed)
    pred.reset(2)
    for k in range(3):  # a few steps so that history and recurrent state are non-trivial
        pose = HOME + 0.01 * torch.randn(2, 6, generator=g, dtype=D)
        force = 6 + torch.randn(2, 6, generator=g, dtype=D)
        pred.observe(meas(pose, force), force)
        pred.commit(force.unsqueeze(1).repeat(1, 3, 1))
    return pred


def _plant_predictor() -> PlantPredictor:
    pred = PlantPredictor(default_params(), 0.01, substeps=1)
    pred.reset(2)
    pose = HOME + torch.tensor([[0.01, -0.02, 0.03, 0.02, -0.01, 0.03], [0.0, 0.01, -0.02, 0.0, 0.02, -0.01]], dtype=D)
    pred.observe(meas(pose, torch.zeros(2, 6), rate=torch.full((2, 6), 0.05, dtype=D)), torch.zeros(2, 6))
    return pred


PREDICTORS = {"predictor_array": lambda: _array_predictor("predictor_array"),
              "predictor_array_paper": lambda: _array_predictor("predictor_array_paper"), "plant": _plant_predictor}


@pytest.mark.parametrize("make", PREDICTORS.values(), ids=PREDICTORS.keys())
def test_jacobian_matches_finite_differences_and_is_causal(make):
    pred = make()
    prob = NMPCProblem(pred)
    g = torch.Generator().manual_seed(1)
    U = 6 + torch.randn(2, 2, 6, generator=g, dtype=D)
    Y, jac = prob.jacobian(U)
    assert jac.shape == (2, 18, 12)
    torch.testing.assert_close(Y, prob.predict(U))
    eps, fd = 1e-6, torch.empty_like(jac)
    with torch.no_grad():
        for i in range(12):
            e = torch.zeros(12, dtype=D)
            e[i] = eps
            e = e.reshape(2, 6)
            fd[:, :, i] = (prob.predict(U + e) - prob.predict(U - e)).reshape(2, 18) / (2 * eps)
    torch.testing.assert_close(jac, fd, atol=1e-7 * max(1.0, float(fd.abs().max())), rtol=1e-5)
    blocks = jac.reshape(2, 3, 6, 2, 6)  # (B, i: ŷ(t+1+i), 6, j: u(t+j), 6)
    for i in range(3):
        for j in range(2):
            if j >= i + 1:  # ŷ(t+i+1) cannot depend on u(t+j) for j ≥ i+1 (u(t+i+1) acts after it)
                assert bool((blocks[:, i, :, j] == 0).all()), (i, j)
            else:
                assert float(blocks[:, i, :, j].abs().amax()) > 0, (i, j)


# ------------------------------------------------------------------ the ArrayPredictor's state bookkeeping
def test_array_predictor_advances_state_with_measured_pose_and_applied_force():
    pred = _array_predictor("predictor_array")
    hist_y, hist_u, state = pred.pose_hist.clone(), pred.force_hist.clone(), pred.state
    plan = 5 + torch.rand(2, 3, 6, dtype=D)
    pred.commit(plan)
    applied = 4 + torch.rand(2, 6, dtype=D)
    new_pose = HOME + 0.01 * torch.rand(2, 6, dtype=D)
    pred.observe(meas(new_pose, applied), applied)
    used = plan.clone()
    used[:, 0] = applied
    _, want = pred.array.step(hist_y, hist_u, used, state)
    for a, b in zip(torch.utils._pytree.tree_leaves(pred.state), torch.utils._pytree.tree_leaves(want)):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(pred.pose_hist[:, -1], new_pose)
    torch.testing.assert_close(pred.force_hist[:, -1], applied)
    assert isinstance(pred, Predictor)


# ------------------------------------------------------------------ safety: always finite, bounded, rate-limited
_MODELS: dict = {}


def _model(seed: int, scale: float):
    if (seed, scale) not in _MODELS:
        torch.manual_seed(seed)
        model = build_model("predictor_array")
        with torch.no_grad():
            for p in model.parameters():
                p.normal_(0.0, scale)  # random weights, including absurd ones
        _MODELS[(seed, scale)] = model
    return _MODELS[(seed, scale)]


SPECIAL = st.sampled_from([math.nan, math.inf, -math.inf, 1e6, -1e6, 1e30])
POSE_ENTRY = st.one_of(st.floats(-0.1, 0.1), st.floats(-5, 5), SPECIAL)
SIX = lambda entry: st.lists(entry, min_size=6, max_size=6)  # noqa: E731
POSE = st.one_of(SIX(st.floats(-0.05, 0.05)), SIX(POSE_ENTRY))  # plausible about half the time, else anything
EXAMPLES = 100


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2),
    scale=st.sampled_from([0.1, 1.0, 100.0]),
    solver=st.sampled_from(["paper", "gauss_newton"]),
    poses=st.lists(POSE, min_size=2, max_size=2),
    ref=st.one_of(SIX(st.floats(-0.2, 0.2)), SIX(st.one_of(st.floats(-0.2, 0.2), SPECIAL))),
    last=st.lists(st.one_of(st.floats(0, 16), st.just(math.nan)), min_size=6, max_size=6),
)
def test_forces_always_finite_bounded_and_rate_limited(seed, scale, solver, poses, ref, last):
    prob = NMPCProblem(ArrayPredictor(_model(seed, scale)), solver=solver, iterations=None if solver == "paper" else 3)
    ctl = NMPCController(prob)
    ctl.reset(1)
    prev = torch.tensor(last, dtype=torch.float32).reshape(1, 6)
    target = (HOME + torch.tensor(ref, dtype=D)).reshape(1, 1, 6).repeat(1, 3, 1)
    for k, pose in enumerate(poses):
        offset = torch.tensor(pose, dtype=D)
        m = Measurement(0.01 * k, (HOME + offset).reshape(1, 6), offset.reshape(1, 6), prev.to(D))
        forces, info = ctl.step(m, window(target))
        assert forces.shape == (1, 6) and bool(torch.isfinite(forces).all())
        assert bool((forces >= 0).all() & (forces <= 16).all())
        base = torch.nan_to_num(prev, nan=0.0)  # u(t−1); a NaN (first step only) is read as 0, the box clamp
        assert float((forces - base.to(forces.dtype)).abs().max()) <= 2.0 + 1e-5
        prev = forces.detach().clone()
        if not bool(torch.isfinite(offset).all()):
            assert info.fallback  # a non-finite measurement never drives the plan
        event(f"step {k}: fallback={info.fallback}")


class _Broken:
    """A predictor whose ``predict`` raises ``error``."""

    hp, dtype = 3, D

    def __init__(self, error: BaseException | None = None) -> None:
        self.error = error

    def reset(self, batch=1): ...
    def observe(self, measurement, last_force): ...
    def commit(self, forces): ...
    def predict(self, forces):
        raise self.error


NUMERICAL = {
    "torch-linalg": torch.linalg.LinAlgError("linalg.solve: the system is singular"),
    "numpy-linalg": np.linalg.LinAlgError("Singular matrix"),
    "floating-point": FloatingPointError("overflow encountered in matmul"),
    "simulation": SimulationError("simulation diverged (non-finite state) at step 2, sample 0"),
    "workspace": WorkspaceError("leg 3 at sample 0 is 0.41 m long, beyond its 0.4 m limit"),
}


@pytest.mark.parametrize("solver", ["paper", "gauss_newton"])
@pytest.mark.parametrize("kind", list(NUMERICAL))
def test_numerical_failure_of_the_model_holds_the_last_input_and_is_counted(kind, solver):
    error = NUMERICAL[kind]
    ctl = NMPCController(NMPCProblem(_Broken(error), solver=solver))
    assert isinstance(ctl, Controller)
    ctl.reset(2)
    last = torch.tensor([[7.0] * 6, [9.0] * 6], dtype=D)
    for step in range(1, 3):
        forces, info = ctl.step(meas(HOME.expand(2, 6), last), window(HOME.expand(2, 3, 6)))
        torch.testing.assert_close(forces, last)
        assert info.fallback and info.extra["fallback_rows"] == 2
        assert info.extra["error"] == f"{type(error).__name__}: {error}"
        assert ctl.fallbacks == 2 * step


@pytest.mark.parametrize(
    "error",
    [TypeError("unsupported operand type(s) for +: 'Tensor' and 'str'"), RuntimeError("shape '[1, 3, 6]' is invalid"),
     KeyError("pose"), ZeroDivisionError("division by zero")],
    ids=["TypeError", "RuntimeError", "KeyError", "ZeroDivisionError"],
)
def test_programming_error_of_the_model_propagates(error):
    ctl = NMPCController(NMPCProblem(_Broken(error), solver="gauss_newton"))
    ctl.reset(1)
    with pytest.raises(type(error)) as info:
        ctl.step(meas(HOME, torch.full((1, 6), 7.0, dtype=D)), window(HOME.expand(1, 3, 6)))
    assert info.value is error
    assert ctl.fallbacks == 0


class _NaNRow(_Broken):
    """Predicts NaN for batch row 1 while ``bad`` is set, a constant pose otherwise."""

    bad = True

    def predict(self, forces):
        y = forces[..., :1].expand(*forces.shape) * 0 + HOME
        if self.bad:
            y = y.clone()
            y[..., 1, :, :] = math.nan
        return y


def test_non_finite_prediction_holds_that_row_and_keeps_counting():
    model = _NaNRow()
    ctl = NMPCController(NMPCProblem(model, solver="gauss_newton"))
    ctl.reset(2)
    last = torch.tensor([[7.0] * 6, [9.0] * 6], dtype=D)
    for step in range(3):
        forces, info = ctl.step(meas(HOME.expand(2, 6), last), window(HOME.expand(2, 3, 6) + 0.01))
        assert info.fallback and info.extra["fallback_rows"] == 1
        torch.testing.assert_close(forces[1], last[1])  # the bad row holds u(t−1)
        assert bool(torch.isfinite(forces).all()) and float((forces - last).abs().max()) <= 2.0 + 1e-12
        last = forces
    assert ctl.fallbacks == 3
    model.bad = False  # the model recovers: the controller plans again for every row
    forces, info = ctl.step(meas(HOME.expand(2, 6), last), window(HOME.expand(2, 3, 6) + 0.01))
    assert not info.fallback and ctl.fallbacks == 3


def test_plant_predictor_safety_on_extreme_measurements():
    prob = NMPCProblem(PlantPredictor(default_params(), 0.01, substeps=1), solver="paper")
    ctl = NMPCController(prob)
    for bad in (math.nan, math.inf, 1e6):
        ctl.reset(1)
        pose = HOME.clone()
        pose[0] = bad
        forces, info = ctl.step(meas(pose, torch.full((1, 6), 15.5)), window(HOME.expand(1, 3, 6)))
        assert bool(torch.isfinite(forces).all() & (forces >= 0).all() & (forces <= 16).all())
        assert float((forces - 15.5).abs().max()) <= 2.0 + 1e-9


# ------------------------------------------------------------------ closed loop with the oracle
def _oracle_loop(ref: Trajectory):
    params = default_params()
    pose0, rate0 = ref.pose[:1], ref.pose_dot[:1]
    feedforward = inverse_dynamics(pose0, rate0, ref.pose_ddot[:1], params)  # u(−1): the forces at the start
    prob = NMPCProblem(PlantPredictor(params, 0.01, substeps=1), solver="gauss_newton")
    return run_closed_loop(params, NMPCController(prob, initial_force=feedforward), ref)


@pytest.mark.slow
def test_oracle_tracks_a_reachable_set_point():
    """From rest at home to home + 2 cm on x, y, z (a quintic over 0.2 s), then hold it.

    A plain 2 cm step from rest is not reachable for this NMPC: with H_p = 3 (30 ms) it saturates the
    legs and, seeing no need to brake, diverges (measured: IAE 3–5 cm on the oracle).
    """
    rise = 0.2
    t = time_grid(0.3, 0.01)
    s = (t / rise).clamp(0, 1)
    inside = ((t > 0) & (t < rise)).to(D)
    shape = (s**3 * (10 - 15 * s + 6 * s**2), inside * 30 * s**2 * (1 - s) ** 2 / rise,
             inside * 60 * s * (1 - s) * (1 - 2 * s) / rise**2)
    offset = torch.tensor([0.02, 0.02, 0.02, 0, 0, 0], dtype=D)
    ref = Trajectory(t, HOME + shape[0][:, None] * offset, shape[1][:, None] * offset, shape[2][:, None] * offset)
    res = _oracle_loop(ref)
    err = iae(res)[0]
    assert bool((err[:3] < 1e-3).all()), err
    assert float(res.error[0, -1, :3].abs().max()) < 1e-4  # at the set-point at the end
    assert res.violations == 0 and not any(i.fallback for i in res.infos)


@pytest.mark.slow
def test_oracle_tracks_the_paper_sinusoid():
    res = _oracle_loop(paper_sinusoid(duration=0.2))  # starts on the path (pose and rate)
    err = iae(res)[0]
    assert bool((err[:3] < 1e-3).all()), err
    assert res.violations == 0 and not any(i.fallback for i in res.infos)
