"""The NMPC's fast path (hcdrnn.control.sensitivity) against the autograd reference (NMPCProblem.jacobian)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hcdrnn.control import LinearPredictor, NMPCController, NMPCProblem, fit_arx
from hcdrnn.control.base import Measurement, ReferenceWindow

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bench_nmpc import random_array, random_context  # noqa: E402

D = torch.float64
TOL = 1e-10


def _compare(problem: NMPCProblem, seed: int = 0) -> None:
    """Ŷ and ∂Ŷ/∂U of the fast path equal autograd's to 1e-10 (relative to the largest entry), and
    Ŷ of a batch of candidates with a leading axis equals predict's."""
    g = torch.Generator().manual_seed(seed)
    U = 8.0 + 2.0 * torch.randn(1, problem.hu, 6, generator=g, dtype=D)
    Y_ref, J_ref = problem.jacobian(U)
    Y, J = problem.linearise(U)
    assert (Y - Y_ref).abs().max() <= TOL * (1 + Y_ref.abs().max())
    assert (J - J_ref).abs().max() <= TOL * J_ref.abs().max()
    cands = 8.0 + 2.0 * torch.randn(3, 1, problem.hu, 6, generator=g, dtype=D)
    with torch.no_grad():
        Yc_ref = problem.predict(cands)
    assert (problem.linearise(cands, jacobian=False)[0] - Yc_ref).abs().max() <= TOL * (1 + Yc_ref.abs().max())


@pytest.mark.parametrize("state", ["initial", "carry"])
@pytest.mark.parametrize("inputs", ["own", "all"])
@pytest.mark.parametrize("member", ["hcdrnn", "drnn", "mlp", "gru"])
def test_array_fast_path_matches_autograd(member, inputs, state):
    array = random_array(member, inputs, hp=4)
    pred = random_context(array)  # a random, non-initial recurrent state: the "carry" case
    pred.state_mode = state
    if state == "initial":
        pred.state = array.initial_state((1,))
    for hu in (1, 2, 4):
        _compare(NMPCProblem(pred, hp=4, hu=hu), seed=hu)


def test_array_fast_path_with_other_lags_and_fewer_levels():
    """n_y = n_u = 4 (the retrained zoo's window) and H_p below the array's own horizon."""
    torch.manual_seed(0)
    from hcdrnn.control import ArrayPredictor
    from hcdrnn.models import build_model

    array = build_model("predictor_array", member="hcdrnn", member_options={"hidden": 3}, hp=5, n_y=4, n_u=4,
                        inputs="all").to(D)
    with torch.no_grad():
        array.skip_weight.normal_(0, 0.3)
        array.target_scale.fill_(0.1)
    pred = ArrayPredictor(array, hp=3, state="initial")
    pred.reset(1)
    g = torch.Generator().manual_seed(1)
    pred.pose_hist = 0.1 * torch.randn(1, 4, 6, generator=g, dtype=D)
    pred.force_hist = 8.0 + torch.randn(1, 3, 6, generator=g, dtype=D)
    pred.state = array.initial_state((1,))
    _compare(NMPCProblem(pred, hp=3, hu=2))


def test_arx_fast_path_matches_autograd():
    g = np.random.default_rng(0)
    t = np.arange(300) * 0.01
    forces = 8.0 + np.sin(np.outer(t, np.arange(1, 7))) + 0.1 * g.standard_normal((300, 6))
    pose = np.cumsum(np.cumsum(forces - 8.0, 0), 0) * 1e-4 + 0.01 * g.standard_normal((300, 6))
    arx = fit_arx([(torch.tensor(pose), torch.tensor(forces))], n_y=3, n_u=2, hp=6)
    pred = LinearPredictor(arx.A, arx.B, arx.c, hp=6)
    pred.reset(1)
    pred.pose_hist, pred.force_hist = torch.tensor(pose[None, 5:8]), torch.tensor(forces[None, 7:8])
    for hu in (2, 6):
        _compare(NMPCProblem(pred, hp=6, hu=hu))


def test_fast_path_follows_weights_changed_in_place():
    array = random_array("drnn", "all", hp=3)
    pred = random_context(array)
    problem = NMPCProblem(pred, hp=3, hu=2)
    _compare(problem)
    with torch.no_grad():
        array.member.w_in.mul_(1.5)
        array.skip_weight.add_(0.1)
    _compare(problem)


def test_member_without_fast_path_falls_back_to_autograd():
    array = random_array("hcdrnn", "own", hp=3)
    pred = random_context(array)
    pred._sensitivity = None  # as for a member type the fast path does not know
    problem = NMPCProblem(pred, hp=3, hu=2)
    U = 8.0 + torch.zeros(1, 2, 6, dtype=D)
    Y, J = problem.linearise(U)
    Y_ref, J_ref = problem.jacobian(U)
    assert torch.equal(Y, Y_ref) and torch.equal(J, J_ref)


@pytest.mark.parametrize("solver", ["gauss_newton", "paper"])
def test_fast_and_autograd_solvers_agree_in_closed_loop(solver):
    """A few controller steps (batch of 2, binding box and rate limits, a disturbance estimate and a
    reference trajectory on one row) with the fast path and the NumPy solver, the fast path and the
    torch solver, and autograd give the same forces."""
    array = random_array("hcdrnn", "all", hp=4, seed=3)
    runs = []
    for fast, fast_solver in ((True, True), (True, False), (False, False)):
        pred = random_context(array)
        pred.reset(2)
        problem = NMPCProblem(pred, hp=4, hu=2, solver=solver, iterations=2, fast=fast, fast_solver=fast_solver,
                              u_min=6.0, u_max=10.5, du_max=0.6, y_scale=0.05)
        ctrl = NMPCController(problem, initial_force=torch.full((2, 6), 8.0, dtype=D), disturbance_gain=0.3,
                              reference_smoothing=[0.0, 0.5])
        g = torch.Generator().manual_seed(4)
        pose = array.pose_mean + 0.05 * torch.randn(2, 6, generator=g, dtype=D)
        out = []
        for i in range(6):
            ref = (pose + 0.3 * (i + 1)).unsqueeze(1).repeat(1, 5, 1)
            m = Measurement(0.01 * i, pose + 0.001 * i, torch.zeros(2, 6, dtype=D), torch.full((2, 6), 8.0, dtype=D))
            u, info = ctrl.step(m, ReferenceWindow(ref, torch.zeros_like(ref), torch.zeros_like(ref)))
            assert not info.fallback
            out.append(u)
        runs.append(torch.stack(out))
    assert (runs[0] - runs[2]).abs().max() <= 1e-9 and (runs[1] - runs[2]).abs().max() <= 1e-9


def test_fast_path_buffers_do_not_leak_between_calls_or_copies():
    """The evaluation reuses buffers per shape and caches a tangent drive per seed: calls with other leading
    shapes and other seeds (two problems on one predictor, in turn) give the numbers of a fresh predictor
    (a copy taken before any call), leave the arrays returned earlier untouched, and a copy of a used
    predictor evaluates as the original."""
    import copy
    import functools

    pred = random_context(random_array("hcdrnn", "all", hp=4))
    unused = copy.deepcopy(pred)
    problems = [NMPCProblem(pred, hp=4, hu=hu) for hu in (2, 4)]
    g = torch.Generator().manual_seed(3)
    first = problems[0].linearise(8.0 + torch.randn(1, 2, 6, generator=g, dtype=D))
    kept = [t.clone() for t in first]
    for i in range(6):
        problem = problems[i % 2]
        lead, jacobian = ((1,), True) if i % 3 else ((3, 1), False)
        U = 8.0 + torch.randn(*lead, problem.hu, 6, generator=g, dtype=D)
        Y, J = problem.linearise(U, jacobian=jacobian)
        Y_ref, J_ref = NMPCProblem(copy.deepcopy(unused), hp=4, hu=problem.hu).linearise(U, jacobian=jacobian)
        assert torch.equal(Y, Y_ref) and (J is None) == (J_ref is None) and (J is None or torch.equal(J, J_ref))
    assert all(torch.equal(a, b) for a, b in zip(first, kept))
    F = problems[1].expand(8.0 + torch.randn(1, 4, 6, generator=g, dtype=D)).numpy()
    seed = problems[1]._bounds["seed"]
    evaluate = pred.linearisation()  # (the ArrayLinearisation bound to the context)
    copied = functools.partial(copy.deepcopy(evaluate.func), *evaluate.args)
    for a, b in zip(copied(F, seed), evaluate(F, seed)):
        assert np.array_equal(a, b)
