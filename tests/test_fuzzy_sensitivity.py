"""The TS fuzzy model's fast path (TSFuzzyModel.linearisation) against predict and autograd, and the fuzzy NMPC
on it against the autograd reference (fast=False)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hcdrnn.control import HistoryModelPredictor, NMPCProblem, fit_ts_fuzzy
from hcdrnn.control.fuzzy import TSFuzzyModel
from hcdrnn.control.nmpc import _NumpySolver

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_fast_solver import TIGHT, active_sets  # noqa: E402

D = torch.float64
TOL = 1e-10
HP = 6


def nonlinear_system(n_traj: int, n: int, seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Trajectories ``(pose, forces)`` of a bounded nonlinear ARX system (n_y = 2, n_u = 2), forces about 8 N:
    ``y(t+1) = 0.5 y(t) + 0.2 y(t−1) + 0.3 tanh(M y(t) + N₁ (u(t) − 8) + N₂ (u(t−1) − 8))``, so that the
    local models of a TS fit differ from rule to rule."""
    g = torch.Generator().manual_seed(0)
    M = 1.5 * torch.randn(6, 6, generator=g, dtype=D)
    N1, N2 = 0.4 * torch.randn(6, 6, generator=g, dtype=D), 0.2 * torch.randn(6, 6, generator=g, dtype=D)
    g.manual_seed(seed)
    out = []
    for _ in range(n_traj):
        u = 8.0 + torch.randn(n, 6, generator=g, dtype=D)
        y = torch.zeros(n, 6, dtype=D)
        for t in range(1, n - 1):
            y[t + 1] = 0.5 * y[t] + 0.2 * y[t - 1] + 0.3 * torch.tanh(M @ y[t] + N1 @ (u[t] - 8) + N2 @ (u[t - 1] - 8))
        out.append((y, u))
    return out


@pytest.fixture(scope="module")
def model() -> TSFuzzyModel:
    return fit_ts_fuzzy(nonlinear_system(3, 400, seed=1), n_y=2, n_u=3, rules=(3, 3))


def context(model: TSFuzzyModel, batch: int) -> HistoryModelPredictor:
    """A fuzzy predictor on histories from a fresh trajectory, where several rules are active in every row."""
    pose, forces = nonlinear_system(1, 200, seed=2)[0]
    ts = 40 + 37 * torch.arange(batch)
    pred = HistoryModelPredictor(model, hp=HP, n_u=3, n_y=2)
    pred.reset(batch)
    pred.pose_hist = torch.stack([pose[t - 1 : t + 1] for t in ts])
    pred.force_hist = torch.stack([forces[t - 2 : t] for t in ts])
    w = model.memberships(pred.pose_hist[:, -1])
    assert (w.max(-1).values < 0.8).all() and ((w > 0.05).sum(-1) >= 3).all()  # not saturated
    return pred


def autograd_jacobian(model: TSFuzzyModel, pose_hist, force_hist, U: torch.Tensor,
                      memberships: bool = True) -> np.ndarray:
    """``∂Ŷ/∂U`` (..., H_p·6, H_p·6) row by row by torch.autograd.functional.jacobian (``memberships=False``:
    the rule weights held fixed, the blend of local models alone)."""
    lead = U.shape[:-2]
    grow = lambda x: x.expand(*lead[:-1], *x.shape)  # noqa: E731
    if not memberships:
        model.memberships = lambda pose: TSFuzzyModel.memberships(model, pose.detach())
    try:
        jac = torch.autograd.functional.jacobian(lambda u: model.predict(grow(pose_hist), grow(force_hist), u), U)
    finally:
        model.__dict__.pop("memberships", None)
    rows = U[..., 0, 0].numel()
    jac = jac.reshape(rows, HP * 6, rows, HP * 6)
    return torch.stack([jac[i, :, i] for i in range(rows)]).reshape(*lead, HP * 6, HP * 6).numpy()


@pytest.mark.parametrize("batch", [1, 3])
def test_fuzzy_linearise_matches_predict_and_autograd(model, batch):
    """Identity seed, with and without an extra leading axis of plans: Ŷ as predict, ∂Ŷ/∂U as autograd; the
    memberships' own term is far above the tolerance (holding the rule weights fixed changes the Jacobian)."""
    pred = context(model, batch)
    g = torch.Generator().manual_seed(3)
    for lead in ((), (2,)):
        U = 8.0 + torch.randn(*lead, batch, HP, 6, generator=g, dtype=D)
        Y, J = pred.linearise(U.numpy(), np.eye(HP * 6))
        with torch.no_grad():
            Y_ref = pred.predict(U).numpy()
        J_ref = autograd_jacobian(model, pred.pose_hist, pred.force_hist, U)
        assert Y.shape == Y_ref.shape and J.shape == (*lead, batch, HP * 6, HP * 6)
        assert np.abs(Y - Y_ref).max() <= TOL * (1 + np.abs(Y_ref).max())
        assert np.abs(J - J_ref).max() <= TOL * np.abs(J_ref).max()
        blend = autograd_jacobian(model, pred.pose_hist, pred.force_hist, U, memberships=False)
        assert np.abs(J - blend).max() > 1e-4 * np.abs(J_ref).max()


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("hu", [1, 3, HP])
def test_fuzzy_fast_path_matches_nmpc_autograd(model, batch, hu):
    """Through NMPCProblem: the seed ∂F/∂U of H_u < H_p (the last input held), and the line search's
    candidates (a leading axis, no Jacobian)."""
    problem = NMPCProblem(context(model, batch), hp=HP, hu=hu)
    g = torch.Generator().manual_seed(hu)
    U = 8.0 + torch.randn(batch, hu, 6, generator=g, dtype=D)
    Y_ref, J_ref = problem.jacobian(U)
    Y, J = problem.linearise(U)
    assert (Y - Y_ref).abs().max() <= TOL * (1 + Y_ref.abs().max())
    assert (J - J_ref).abs().max() <= TOL * J_ref.abs().max()
    cands = 8.0 + torch.randn(4, batch, hu, 6, generator=g, dtype=D)
    with torch.no_grad():
        Yc_ref = problem.predict(cands)
    Yc, none = problem.linearise(cands, jacobian=False)
    assert none is None and (Yc - Yc_ref).abs().max() <= TOL * (1 + Yc_ref.abs().max())


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("solver", ["gauss_newton", "paper"])
def test_fuzzy_nmpc_fast_solve_equals_autograd_solve(model, solver, batch):
    """Whole solves with binding box and rate limits: the fast path (NumPy solver) and the reference
    (fast=False: autograd and the torch solver) give the same plans, predictions, costs and active limits."""
    pred = context(model, batch)
    touched = 0
    for case, (hu, iterations, reach) in enumerate([(2, 1, 0.3), (5, None, 0.3), (3, 4, 2.0)]):
        problem = NMPCProblem(pred, hp=HP, hu=hu, solver=solver, iterations=iterations, y_scale=0.05, eta=1e-3,
                              **TIGHT)
        g = torch.Generator().manual_seed(20 + case)
        R = pred.pose_hist[:, -1:] + reach * torch.randn(batch, HP, 6, generator=g, dtype=D)
        u_prev = 8.0 + 2.0 * torch.randn(batch, 6, generator=g, dtype=D)
        assert _NumpySolver.of(problem).solve(R, u_prev, None) is not None  # the fast path is taken
        ref = dataclasses.replace(problem, fast=False).solve(R, u_prev)
        new = problem.solve(R, u_prev)
        assert (new.U - ref.U).abs().max() <= TOL * (1 + ref.U.abs().max())
        assert (new.Y - ref.Y).abs().max() <= TOL * (1 + ref.Y.abs().max())
        assert ((new.cost - ref.cost).abs() <= TOL * (1 + ref.cost.abs())).all()
        assert torch.equal(new.converged, ref.converged) and new.iterations == ref.iterations
        act = active_sets(problem, ref.U, u_prev)
        assert (active_sets(problem, new.U, u_prev) == act).all()
        touched += int(act.sum())
    assert touched > 0  # the limits did bind


@pytest.mark.parametrize(("n_y", "n_u", "scheduling", "rules"), [(3, 1, (1, 1, 4), (2, 2, 2)), (1, 4, (5,), (4,))])
def test_fuzzy_fast_path_with_other_lags_and_schedulings(n_y, n_u, scheduling, rules):
    """No force history (n_u = 1), a pose axis scheduled twice, a single scheduling axis."""
    model = fit_ts_fuzzy(nonlinear_system(2, 300, seed=5), n_y=n_y, n_u=n_u, rules=rules, scheduling=scheduling)
    pose, forces = nonlinear_system(1, 100, seed=6)[0]
    pred = HistoryModelPredictor(model, hp=HP, n_u=n_u, n_y=n_y)
    pred.reset(2)
    pred.pose_hist = torch.stack([pose[t - n_y + 1 : t + 1] for t in (30, 60)])
    pred.force_hist = torch.stack([forces[t - n_u + 1 : t] for t in (30, 60)])
    problem = NMPCProblem(pred, hp=HP, hu=4)
    U = 8.0 + torch.randn(2, 4, 6, generator=torch.Generator().manual_seed(7), dtype=D)
    Y_ref, J_ref = problem.jacobian(U)
    Y, J = problem.linearise(U)
    assert (Y - Y_ref).abs().max() <= TOL * (1 + Y_ref.abs().max())
    assert (J - J_ref).abs().max() <= TOL * J_ref.abs().max()


def test_fuzzy_fast_path_follows_buffers_changed_in_place():
    model = fit_ts_fuzzy(nonlinear_system(2, 200, seed=4), n_y=2, n_u=3, rules=(3, 2))
    pred = HistoryModelPredictor(model, hp=HP, n_u=3, n_y=2)
    pred.reset(1)
    pred.pose_hist, pred.force_hist = 0.1 * torch.ones(1, 2, 6, dtype=D), torch.full((1, 2, 6), 8.0, dtype=D)
    U = torch.full((1, HP, 6), 8.5, dtype=D)
    for _ in range(2):
        with torch.no_grad():
            Y_ref = pred.predict(U).numpy()
        assert np.abs(pred.linearise(U.numpy())[0] - Y_ref).max() <= TOL
        with torch.no_grad():
            model.theta.mul_(0.9)
            model.centres.add_(0.05)


def test_model_without_linearisation_has_no_fast_path(model):
    """A plain callable (here the bound predict) gives HistoryModelPredictor no fast path: the NMPC solves by
    autograd, to the same plan as the fast path."""
    fast = context(model, 2)
    plain = HistoryModelPredictor(model.predict, hp=HP, n_u=3, n_y=2)
    plain.reset(2)
    plain.pose_hist, plain.force_hist = fast.pose_hist, fast.force_hist
    assert plain.linearise(np.full((2, HP, 6), 8.0)) is None and plain.linearisation() is None
    R = fast.pose_hist[:, -1:].repeat(1, HP, 1) + 0.1
    u_prev = torch.full((2, 6), 8.0, dtype=D)
    a = NMPCProblem(plain, hp=HP, hu=2, y_scale=0.05, **TIGHT).solve(R, u_prev)
    b = NMPCProblem(fast, hp=HP, hu=2, y_scale=0.05, **TIGHT).solve(R, u_prev)
    assert (a.U - b.U).abs().max() <= TOL * (1 + b.U.abs().max())
