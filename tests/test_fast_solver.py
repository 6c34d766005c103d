"""The NumPy solvers of the fast path (nmpc._NumpySolver) against the torch reference (fast_solver=False)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hcdrnn.control import LinearPredictor, NMPCController, NMPCProblem
from hcdrnn.control import qp_kernel
from hcdrnn.control.nmpc import _NumpySolver, _tolerances

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bench_nmpc import random_array, random_context  # noqa: E402

D = torch.float64
TOL = 1e-10
TIGHT = {"u_min": 6.0, "u_max": 10.5, "du_max": 0.6}  # so that box and rate limits bind


def batched_context(array, batch: int, seed: int = 2):
    """random_context with ``batch`` different rows."""
    rows = [random_context(array, seed + i) for i in range(batch)]
    pred = random_context(array, seed)
    pred.reset(batch)
    pred.pose_hist = torch.cat([r.pose_hist for r in rows])
    pred.force_hist = torch.cat([r.force_hist for r in rows])
    pred.state = tuple(type(s)(*(torch.cat(f) for f in zip(*(r.state[k] for r in rows)))) if s else s
                       for k, s in enumerate(rows[0].state))
    return pred


def active_sets(problem: NMPCProblem, U: torch.Tensor, u_prev: torch.Tensor) -> np.ndarray:
    """Which box and rate limits a plan touches (B, 4, H_u, 6): at u_min, u_max, −Δu_max, +Δu_max."""
    u = problem.clip_previous(u_prev)
    du = torch.diff(torch.cat([u.unsqueeze(1), U], 1), dim=1)
    b, at = problem._bounds, lambda x, y: ((x - y).abs() <= 1e-8).numpy()  # noqa: E731
    return np.stack([at(U, b["u_min"]), at(U, b["u_max"]), at(du, -b["du_max"]), at(du, b["du_max"])], 1)


def assert_same(problem: NMPCProblem, R: torch.Tensor, u_prev: torch.Tensor, guess=None) -> np.ndarray:
    ref = dataclasses.replace(problem, fast_solver=False).solve(R, u_prev, guess)
    new = dataclasses.replace(problem, fast_solver=True).solve(R, u_prev, guess)
    scale = 1 + ref.U.abs().max()
    assert (new.U - ref.U).abs().max() <= TOL * scale
    assert (new.Y - ref.Y).abs().max() <= TOL * (1 + ref.Y.abs().max())
    assert ((new.cost - ref.cost).abs() <= TOL * (1 + ref.cost.abs())).all()
    assert torch.equal(new.converged, ref.converged) and new.iterations == ref.iterations
    assert new.output_violations == ref.output_violations
    act = active_sets(problem, ref.U, u_prev)
    assert (active_sets(problem, new.U, u_prev) == act).all()
    return act


def _targets(pred, batch: int, hp: int, seed: int, reach: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return pred.pose_hist[:, -1:] + reach * torch.randn(batch, hp, 6, generator=g, dtype=D)


@pytest.mark.parametrize("fixed", [(), (2, 5)])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("solver", ["gauss_newton", "paper"])
def test_numpy_solver_equals_torch_on_random_array_problems(solver, batch, fixed):
    array = random_array("hcdrnn", "all", hp=4, seed=5)
    pred = batched_context(array, batch)
    touched = 0
    for case, (hu, iterations, reach) in enumerate([(2, 1, 0.5), (4, None, 0.5), (4, 3, 5.0), (1, 10, 0.05)]):
        problem = NMPCProblem(pred, hp=4, hu=hu, solver=solver, iterations=iterations, fixed_forces=fixed,
                              y_scale=0.05, eta=1e-3, **TIGHT)
        R = _targets(pred, batch, 4, case, reach)
        g = torch.Generator().manual_seed(10 + case)
        u_prev = 8.0 + 2.0 * torch.randn(batch, 6, generator=g, dtype=D)  # some outside the box: clipped
        guess = 8.0 + torch.randn(batch, hu, 6, generator=g, dtype=D)
        for warm in (None, guess):
            touched += int(assert_same(problem, R, u_prev, warm).sum())
    assert touched > 0  # the limits did bind


@pytest.mark.parametrize("batch", [1, 4])
def test_numpy_solver_equals_torch_with_binding_output_bounds(batch):
    array = random_array("drnn", "own", hp=4, seed=7)
    pred = batched_context(array, batch, seed=9)
    y0 = pred.pose_hist[:, -1].mean(0)
    y_max = (float(y0[0]) + 0.01, *([float("inf")] * 5))
    y_min = (-float("inf"), float(y0[1]) - 0.01, *([-float("inf")] * 4))
    problem = NMPCProblem(pred, hp=4, hu=3, solver="gauss_newton", y_max=y_max, y_min=y_min, rho_y=10.0,
                          y_scale=0.05, **TIGHT)
    R = _targets(pred, batch, 4, 3, 0.3)
    u_prev = torch.full((batch, 6), 8.0, dtype=D)
    assert_same(problem, R, u_prev)
    ref = dataclasses.replace(problem, fast_solver=False).solve(R, u_prev)
    assert ref.output_violations > 0


@pytest.mark.parametrize("hu", [2, 6])
def test_numpy_solver_equals_torch_on_arx(hu):
    g = np.random.default_rng(1)
    A = [torch.tensor(0.9 * np.eye(6) + 0.01 * g.standard_normal((6, 6)))]
    B = [torch.tensor(0.05 * g.standard_normal((6, 6))), torch.tensor(0.02 * g.standard_normal((6, 6)))]
    pred = LinearPredictor(A, B, torch.zeros(6, dtype=D), hp=6)
    pred.reset(2)
    pred.pose_hist = torch.tensor(g.standard_normal((2, 1, 6)))
    pred.force_hist = torch.tensor(8.0 + g.standard_normal((2, 1, 6)))
    for solver in ("gauss_newton", "paper"):
        problem = NMPCProblem(pred, hp=6, hu=hu, solver=solver, y_scale=0.1, **TIGHT)
        R = torch.tensor(g.standard_normal((2, 6, 6)))
        assert_same(problem, R, torch.tensor(8.0 + g.standard_normal((2, 6))))


def test_numpy_active_set_step_equals_torch():
    """The active-set solve alone, on random models (well and badly scaled) with many binding limits."""
    g = np.random.default_rng(3)
    pred = random_context(random_array("mlp", "own", hp=4, seed=1))
    for trial in range(40):
        hu, batch = int(g.integers(1, 5)), int(g.integers(1, 4))
        fixed = () if trial % 3 else (1, 4)
        problem = NMPCProblem(pred, hp=4, hu=hu, solver="gauss_newton", fixed_forces=fixed, **TIGHT)
        n = 6 * hu
        u_prev = problem.clip_previous(torch.tensor(8.0 + 2 * g.standard_normal((batch, 6))))
        U = problem.project(torch.tensor(8.0 + 2 * g.standard_normal((batch, hu, 6))), u_prev)
        jac = torch.tensor(10.0 ** g.uniform(-4, -1) * g.standard_normal((batch, 24, n)))
        active = torch.tensor(g.random((batch, 24)) < 0.2)
        A = problem._residual_jacobian(jac, active)
        r = torch.tensor(10.0 ** g.uniform(0, 3) * g.standard_normal((batch, A.shape[1])))
        ref = problem._active_set_step(U, r, A, u_prev, rounds=4 * n)
        new = _NumpySolver.of(problem).active_set_step(U.numpy(), r.numpy(), A.numpy(), u_prev.numpy(), 4 * n)
        assert np.abs(new - ref.numpy()).max() <= TOL * (1 + float(U.abs().max())), trial


@pytest.mark.parametrize("limits", [dict(u_min=-np.inf, u_max=np.inf, du_max=0.6),
                                    dict(u_min=6.0, u_max=np.inf, du_max=0.6),
                                    dict(u_min=6.0, u_max=10.5, du_max=np.inf)])
def test_numpy_active_set_step_equals_torch_with_infinite_limits(limits):
    """Infinite box or rate limits are no inequality of the interior point, nor a bound of the check: the
    active-set solve still equals the torch reference's."""
    g = np.random.default_rng(5)
    pred = random_context(random_array("mlp", "own", hp=4, seed=1))
    for trial in range(14):
        hu, batch = int(g.integers(1, 5)), int(g.integers(1, 4))
        problem = NMPCProblem(pred, hp=4, hu=hu, solver="gauss_newton", **limits)
        n = 6 * hu
        u_prev = problem.clip_previous(torch.tensor(8.0 + 2 * g.standard_normal((batch, 6))))
        U = problem.project(torch.tensor(8.0 + 2 * g.standard_normal((batch, hu, 6))), u_prev)
        jac = torch.tensor(10.0 ** g.uniform(-4, -1) * g.standard_normal((batch, 24, n)))
        A = problem._residual_jacobian(jac, torch.zeros(batch, 24, dtype=torch.bool))
        r = torch.tensor(10.0 ** g.uniform(0, 3) * g.standard_normal((batch, A.shape[1])))
        ref = problem._active_set_step(U, r, A, u_prev, rounds=4 * n)
        new = _NumpySolver.of(problem).active_set_step(U.numpy(), r.numpy(), A.numpy(), u_prev.numpy(), 4 * n)
        assert np.abs(new - ref.numpy()).max() <= TOL * (1 + float(U.abs().max())), trial


def test_free_step_is_the_active_set_solution_when_no_limit_binds():
    """With loose limits the damped Gauss–Newton step is taken directly (status FREE: no interior point, no
    round); it equals the torch active-set solve, and with tight limits the direct step is refused (a limit
    would block it)."""
    g = np.random.default_rng(4)
    pred = random_context(random_array("hcdrnn", "all", hp=4, seed=2))
    direct = 0
    for trial in range(20):
        hu, batch = int(g.integers(1, 5)), int(g.integers(1, 4))
        problem = NMPCProblem(pred, hp=4, hu=hu, solver="gauss_newton", u_min=0.0, u_max=16.0, du_max=5.0)
        solver, n = _NumpySolver.of(problem), 6 * hu
        u_prev = torch.tensor(8.0 + g.standard_normal((batch, 6)))
        U = problem.project(torch.tensor(8.0 + g.standard_normal((batch, hu, 6))), u_prev)
        A = problem._residual_jacobian(torch.tensor(0.1 * g.standard_normal((batch, 24, n))),
                                       torch.zeros(batch, 24, dtype=torch.bool))
        r = torch.tensor(0.1 * g.standard_normal((batch, A.shape[1])))
        ref = problem._active_set_step(U, r, A, u_prev, rounds=4 * n)
        new = solver.active_set_step(U.numpy(), r.numpy(), A.numpy(), u_prev.numpy(), 4 * n)
        assert np.abs(new - ref.numpy()).max() <= TOL * (1 + float(U.abs().max())), trial
        direct += bool((solver._work[1]["status"] == qp_kernel.FREE).all())
    assert direct > 10
    tight = _NumpySolver.of(NMPCProblem(pred, hp=4, hu=1, solver="gauss_newton", **TIGHT))
    H, u = np.eye(6)[None], np.full((1, 6), 8.0)
    for target, expected in [(10.0, qp_kernel.VERIFIED), (0.5, qp_kernel.FREE)]:  # rate limit 0.6 N
        delta, *_, status = tight._kernel_step(H, np.full((1, 6), -target), u, u)
        assert status[0] == expected and np.allclose(delta, min(target, 0.6))


def _jump_problem(seed: int, hu: int = 4, batch: int = 1):
    """A model step that wants a large jump of every force: most rate limits bind at the minimiser."""
    g = np.random.default_rng(seed)
    pred = random_context(random_array("mlp", "own", hp=4, seed=seed))
    problem = NMPCProblem(pred, hp=4, hu=hu, solver="gauss_newton", **TIGHT)
    n = 6 * hu
    u_prev = problem.clip_previous(torch.tensor(8.0 + 0.5 * g.standard_normal((batch, 6))))
    U = problem.project(u_prev.unsqueeze(1).repeat(1, hu, 1), u_prev)
    jac = torch.tensor(1e-2 * (g.standard_normal((batch, 24, n)) + np.tile(np.eye(6), (4, hu))))
    A = problem._residual_jacobian(jac, torch.zeros(batch, 24, dtype=torch.bool))
    r = torch.zeros(batch, A.shape[1], dtype=D)
    r[:, :24] = torch.tensor(g.choice([-1.0, 1.0], (batch, 6))).repeat(1, 4) * 500.0  # far targets, per leg
    return problem, U, r, A, u_prev


def _step_bounds(solver, Uf: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bounds ``lo ≤ 0 ≤ hi`` (B, 2n) of ``C δ`` at the plan ``Uf (B, n)``, from their definition: the room
    of ``C U − [u(t−1); 0; 0]`` to ``[±Δu_max; u_min, u_max]``."""
    at = Uf @ solver.C.T
    at[:, :6] -= u_prev
    return np.minimum(solver.lower - at, 0.0), np.maximum(solver.upper - at, 0.0)


def _limits_at(solver, U, u_prev, delta) -> np.ndarray:
    """The limits (B, 2n) at their bound at the step ``delta`` (B, n) from ``U``: −1 lower, +1 upper."""
    c = delta @ solver.C.T
    lo, hi = _step_bounds(solver, U.flatten(1).numpy(), u_prev.numpy())
    return np.where(np.abs(c - lo) <= 1e-9, -1, np.where(np.abs(c - hi) <= 1e-9, 1, 0))


def _reference_and_fast_step(problem, U, r, A, u_prev, unverified=False):
    """The torch reference's active-set step and the NumPy one (checked equal to TOL), and whether the NumPy
    solve fell back to the crash and rounds; ``unverified``: the kernel's verified rows marked unverified."""
    n = A.shape[-1]
    ref = problem._active_set_step(U, r, A, u_prev, rounds=4 * n)
    solver = _NumpySolver.of(problem)
    crashes = []
    solver._crash = lambda *a, f=solver._crash: crashes.append(1) or f(*a)
    if unverified:
        def kernel(*args, f=solver._kernel_step):
            *out, status = f(*args)
            return (*out, np.where(status == qp_kernel.VERIFIED, qp_kernel.UNVERIFIED, status))

        solver._kernel_step = kernel
    try:
        new = solver.active_set_step(U.numpy(), r.numpy(), A.numpy(), u_prev.numpy(), 4 * n)
    finally:
        vars(solver).pop("_crash"), vars(solver).pop("_kernel_step", None)
    assert np.abs(new - ref.numpy()).max() <= TOL * (1 + float(U.abs().max()))
    return ref, new, bool(crashes)


@pytest.mark.parametrize("seed, batch", [(0, 1), (1, 1), (2, 3)])
def test_interior_point_finds_the_active_set_of_a_many_limit_step(seed, batch):
    """On steps where most of the 2·H_u·6 limits bind, the interior-point method names a set that its check
    confirms (no crash, no round), the limits active at the torch reference's minimiser (known answer)."""
    problem, U, r, A, u_prev = _jump_problem(seed, batch=batch)
    solver, n = _NumpySolver.of(problem), A.shape[-1]
    ref, new, crashes = _reference_and_fast_step(problem, U, r, A, u_prev)
    assert not crashes
    at = _limits_at(solver, U, u_prev, ref.flatten(1).numpy())
    assert (at != 0).sum() >= n // 2  # many limits do bind
    assert np.array_equal(solver._independent(_limits_at(solver, U, u_prev, new.reshape(batch, n))),
                          solver._independent(at))


def test_each_batch_row_takes_its_own_route():
    """A batch of a row whose free step no limit blocks (no residual: the step is zero) and one where most
    limits bind: the first takes the free step, the second the interior point's checked set, both equal to
    the torch reference's rows; only the second leaves a warm start."""
    problem, U, r, A, u_prev = _jump_problem(1, batch=2)
    r[0] = 0.0
    solver = _NumpySolver.of(problem)
    ref, new, crashes = _reference_and_fast_step(problem, U, r, A, u_prev)
    assert not crashes and np.abs(new[0]).max() == 0.0 and np.abs(new[1]).max() > 0.1
    assert solver._work[1]["status"].tolist() == [qp_kernel.FREE, qp_kernel.VERIFIED]
    assert solver.warm_start.tolist() == [False, True] and solver.newton_steps[0] == 0 < solver.newton_steps[1]


def test_solves_use_the_kernel_that_construction_compiled():
    """The solver's construction compiles (or loads) the kernel with the argument types its solves pass, at
    B = 1 and B > 1, free and saturated rows: no solve compiles another one mid-loop."""
    qp_kernel.warm_up(np.float64)
    compiled = set(qp_kernel.box_rate_step.signatures)
    for batch in (1, 3):
        problem, U, r, A, u_prev = _jump_problem(0, batch=batch)
        _reference_and_fast_step(problem, U, r, A, u_prev)
        r[:] = 0.0
        _reference_and_fast_step(problem, U, r, A, u_prev)
    assert set(qp_kernel.box_rate_step.signatures) == compiled


def test_verify_accepts_the_constrained_minimiser_and_corrects_a_wrong_set():
    """Known answer: with H = I, g₀ = −t and rate limits too loose to bind, the minimiser is the box clip of t.
    The check confirms the box rows that clip, and names what is wrong with a set that lacks one (violated:
    added) or holds one that pulls the wrong way (its multiplier's sign: dropped)."""
    pred = random_context(random_array("mlp", "own", hp=4, seed=1))
    problem = NMPCProblem(pred, hp=4, hu=2, solver="gauss_newton", u_min=6.0, u_max=10.5, du_max=50.0)
    solver, n = _NumpySolver.of(problem), 12
    lo, hi = (b[0] for b in _step_bounds(solver, np.full((1, n), 8.0), np.full((1, 6), 8.0)))
    t = np.linspace(-4.0, 4.0, n)  # steps to −4 … +4 N: the box (−2, +2.5 N about 8 N) clips the ends
    clip = np.clip(t, -2.0, 2.5)
    right = np.zeros(2 * n, dtype=np.int64)
    right[n:] = np.where(t < -2.0, -1, np.where(t > 2.5, 1, 0))

    def check(state):
        return qp_kernel.check_set(np.eye(n), -t, lo, hi, state, solver._use2, *_tolerances(np.dtype(np.float64)))

    delta, ok, state = check(right)
    assert ok and np.abs(delta - clip).max() <= 1e-12 and np.array_equal(state, right)
    missing = right.copy()
    missing[n] = 0  # the lowest sample's lower bound left out: its step −4 N violates it
    delta, ok, state = check(missing)
    assert not ok and np.array_equal(state, right)
    extra = right.copy()
    extra[n + 6] = 1  # a sample whose step (0.36 N) is well inside held at its upper bound: it pulls down
    delta, ok, state = check(extra)
    assert not ok and np.array_equal(state, right)


def test_interior_point_warm_start_gives_the_same_step_and_reset_clears_it():
    """Solving the same model twice: the second interior-point solve starts from the first one's slacks and
    multipliers, in fewer Newton steps, at the same step (the check confirms the minimiser either way);
    NMPCController.reset clears the warm start."""
    problem, U, r, A, u_prev = _jump_problem(1)
    solver, n = _NumpySolver.of(problem), A.shape[-1]
    args = (U.numpy(), r.numpy(), A.numpy(), u_prev.numpy(), 4 * n)
    steps = [(solver.active_set_step(*args), int(solver.newton_steps[0])) for _ in range(2)]
    (cold, cold_calls), (warm, warm_calls) = steps
    assert 0 < warm_calls < cold_calls
    assert np.abs(warm - cold).max() <= 1e-12 * (1 + float(U.abs().max()))
    assert solver.warm_start is not None
    NMPCController(problem)  # (its reset)
    assert solver.warm_start is None


def test_rounds_reach_the_minimiser_where_the_check_fails():
    """Where the check confirms no set (degenerate limits), the reference's rounds from the interior point's
    set reach the minimiser: forced here by marking every verified row unverified."""
    for seed, batch in [(0, 1), (2, 3)]:
        problem, U, r, A, u_prev = _jump_problem(seed, batch=batch)
        assert _reference_and_fast_step(problem, U, r, A, u_prev, unverified=True)[2]  # (equal: checked there)


@pytest.mark.parametrize("du_max", [0.3, 50.0])  # the rate limits bind, or only the box does
def test_numpy_projection_equals_torch_exactly(du_max):
    g = torch.Generator().manual_seed(0)
    pred = random_context(random_array("drnn", "own", hp=4, seed=3))
    for hu, lead in [(1, ()), (3, ()), (4, (5,))]:
        problem = NMPCProblem(pred, hp=4, hu=hu, solver="gauss_newton", u_min=6.0, u_max=10.5, du_max=du_max)
        u_prev = problem.clip_previous(8.0 + 3.0 * torch.randn(2, 6, generator=g, dtype=D))
        U = 8.0 + 3.0 * torch.randn(*lead, 2, hu, 6, generator=g, dtype=D)
        new = torch.from_numpy(_NumpySolver.of(problem).project(U.numpy(), u_prev.numpy()))
        ref = torch.stack([problem.project(u, u_prev) for u in U.reshape(-1, 2, hu, 6)]).reshape(U.shape)
        assert torch.equal(new, ref)
