"""The Stewart plant against known answers: closed forms, finite differences, round trips, energy,
and an independent Lagrangian derivation."""

import json
import math
import re

import pytest
import torch
from hypothesis import event, given, settings
from hypothesis import strategies as st

from hcdrnn.errors import ConfigError, SimulationError, WorkspaceError
from hcdrnn.plant import (
    JSON_KEYS,
    StewartParams,
    check_workspace,
    default_params,
    energy,
    forward_dynamics,
    inverse_dynamics,
    inverse_kinematics,
    leg_jacobian,
    mass_matrix,
    simulate,
)
from hcdrnn.plant.kinematics import cross, leg_geometry, rotation_matrix
from hcdrnn.plant.simulate import check_state, first_failed_step, rk4_step
from hcdrnn.shapes import broadcast_shapes
from hcdrnn.plant.trajectories import HOME_POSE, PAPER_TRAJECTORIES
from hcdrnn.plant.reference import LagrangianPlant

DT = torch.float64


@pytest.fixture(scope="module")
def plant():
    return default_params()


@pytest.fixture(scope="module")
def massless(plant):
    return plant.replace(leg_lower_mass=0.0, leg_upper_mass=0.0, leg_lower_inertia=[0, 0, 0], leg_upper_inertia=[0, 0, 0])


def random_states(n, seed=0, spread=0.08):
    """Random feasible poses near home, with random rates and accelerations."""
    g = torch.Generator().manual_seed(seed)
    q = torch.tensor(HOME_POSE, dtype=DT) + spread * (2 * torch.rand(n, 6, generator=g, dtype=DT) - 1)
    return q, torch.randn(n, 6, generator=g, dtype=DT), torch.randn(n, 6, generator=g, dtype=DT)


# ---------------------------------------------------------------- parameters
def test_params_json_round_trip_has_exactly_the_schema_keys(plant, tmp_path):
    path = tmp_path / "plant.json"
    plant.to_json(path)
    d = json.loads(path.read_text())
    assert sorted(d) == sorted(JSON_KEYS)
    assert StewartParams.from_json(path) == plant
    assert StewartParams.from_json(plant.to_json()) == plant


@pytest.mark.parametrize(
    "change, message",
    [
        ({"bogus": 1}, "unknown plant parameter"),
        ({"base_joints": [[0, 0, 0]] * 5}, "base_joints"),
        ({"platform_mass": -1.0}, "platform_mass"),
        ({"platform_mass": float("nan")}, "platform_mass"),
        ({"platform_inertia": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]}, "positive definite"),
        ({"force_min": 5.0, "force_max": 1.0}, "force_min"),
    ],
)
def test_bad_params_raise_config_error(plant, change, message):
    d = plant.to_dict()
    d.update(change)
    with pytest.raises(ConfigError, match=message):
        StewartParams.from_dict(d)


def test_missing_plant_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read plant file"):
        StewartParams.from_json(tmp_path / "nope.json")


# ---------------------------------------------------------------- kinematics
def test_rotation_is_zyx_euler():
    roll, pitch, yaw = 0.3, -0.2, 0.7
    rx = torch.tensor([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]], dtype=DT)
    ry = torch.tensor([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]], dtype=DT)
    rz = torch.tensor([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]], dtype=DT)
    got = rotation_matrix(torch.tensor([roll, pitch, yaw], dtype=DT))
    torch.testing.assert_close(got, rz @ ry @ rx, rtol=0, atol=1e-15)


def test_jacobian_matches_finite_differences(plant):
    q, _, _ = random_states(16)
    jac = leg_jacobian(q, plant)
    eps = 1e-6
    cols = []
    for k in range(6):
        step = torch.zeros(6, dtype=DT)
        step[k] = eps
        cols.append((inverse_kinematics(q + step, plant)[0] - inverse_kinematics(q - step, plant)[0]) / (2 * eps))
    torch.testing.assert_close(jac, torch.stack(cols, -1), rtol=0, atol=1e-8)


def test_workspace_errors_name_leg_and_sample(plant):
    q = torch.tensor(HOME_POSE, dtype=DT).repeat(3, 1)
    q[2, 2] = 3.9  # far too high: every leg too long; the first offending is leg 1 of sample 2
    with pytest.raises(WorkspaceError, match=r"leg 1 at sample \(2,\)"):
        check_workspace(q, plant)
    q[2, 2] = float("nan")
    with pytest.raises(WorkspaceError, match="not finite"):
        check_workspace(q, plant)
    with pytest.raises(WorkspaceError, match="not finite"):
        inverse_dynamics(q, torch.zeros_like(q), torch.zeros_like(q), plant)


def test_near_singular_pose_is_rejected():
    # A yaw of the platform by ~90° lines each leg up in a singular arrangement for this geometry;
    # look for the worst-conditioned yaw instead of hard-coding it.
    plant = default_params().replace(leg_length_min=None, leg_length_max=None)
    yaws = torch.linspace(0, math.pi, 2001, dtype=DT)
    q = torch.tensor(HOME_POSE, dtype=DT).repeat(len(yaws), 1)
    q[:, 5] = yaws
    from hcdrnn.plant.kinematics import twist_jacobian

    cond = torch.linalg.cond(twist_jacobian(leg_geometry(q, plant.tensors())))
    worst = q[cond.argmax()][None]
    assert cond.max() > 1e6
    with pytest.raises(WorkspaceError, match="near-singular"):
        check_workspace(worst, plant)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_conditioning_check_names_what_the_condition_number_names(dtype):
    """The bound-screened check raises exactly where ``torch.linalg.cond`` is not below the limit,
    with its value, at every limit over a sweep through a singular yaw (plus a zero matrix)."""
    from hcdrnn.plant.kinematics import check_conditioning, twist_jacobian

    plant = default_params().replace(leg_length_min=None, leg_length_max=None)
    q = torch.tensor(HOME_POSE, dtype=DT).repeat(400, 1)
    q[:, 5] = torch.linspace(0, math.pi, 400, dtype=DT)
    jx = twist_jacobian(leg_geometry(q, plant.tensors())).to(dtype).reshape(20, 20, 6, 6).clone()
    jx[19, 7] = 0.0
    cond = torch.linalg.cond(jx)
    for limit in (3.0, 10.0, 30.0, 1e3, 1e6, float(cond[cond.isfinite()].max()) * 2):
        bad = (~(cond < limit)).flatten().nonzero()
        flat = int(bad[0])
        expected = rf"sample \({flat // 20}, {flat % 20}\): condition number {float(cond.flatten()[flat]):.3g} "
        with pytest.raises(WorkspaceError, match=expected):
            check_conditioning(jx, limit)
        check_conditioning(jx.flatten(0, 1)[:flat], limit)  # the samples before it pass


# ---------------------------------------------------------------- dynamics: closed forms
def test_static_equilibrium_equals_jacobian_transpose_closed_form(massless):
    q, _, _ = random_states(8, seed=1)
    zero = torch.zeros_like(q)
    forces = inverse_dynamics(q, zero, zero, massless)
    # Closed form: Σ F_i s_i + m g = 0 and Σ (R b_i) × F_i s_i + (R c) × m g = 0.
    pt = massless.tensors()
    geo = leg_geometry(q, pt)
    r_com = torch.einsum("bij,j->bi", geo.R, pt.c)
    jt = torch.cat((geo.unit, cross(geo.rb, geo.unit)), -1).transpose(-1, -2)  # (B, 6, 6)
    weight = torch.cat((-pt.m * pt.g.expand_as(r_com), -cross(r_com, pt.m * pt.g.expand_as(r_com))), -1)
    torch.testing.assert_close(forces, torch.linalg.solve(jt, weight), rtol=0, atol=1e-10)
    # At home, by symmetry, the legs share the weight: Σ F_i s_z,i = m g.
    assert torch.allclose((forces[..., None] * geo.unit).sum(-2)[:, 2], pt.m * 9.81 * torch.ones(8, dtype=DT))


def test_zero_force_free_fall_is_g_t_squared_over_two(massless):
    q0 = torch.tensor(HOME_POSE, dtype=DT)[None]
    steps, dt = 30, 0.01
    trace = simulate(q0, torch.zeros_like(q0), torch.zeros(1, steps, 6, dtype=DT), dt, massless, check=False)
    t = dt * torch.arange(steps + 1, dtype=DT)
    expected = q0.repeat(steps + 1, 1)
    expected[:, 2] -= 0.5 * 9.81 * t**2
    torch.testing.assert_close(trace.pose[0], expected, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- dynamics: consistency
def test_forward_of_inverse_dynamics_returns_the_acceleration(plant):
    q, qd, qdd = random_states(256, seed=2)
    forces = inverse_dynamics(q, qd, qdd, plant)
    torch.testing.assert_close(forward_dynamics(q, qd, forces, plant), qdd, rtol=0, atol=1e-9)


def test_mass_matrix_equals_inverse_dynamics_with_unit_accelerations(plant):
    q, _, _ = random_states(4, seed=3)
    zero = torch.zeros_like(q)
    jac = leg_jacobian(q, plant)
    gravity = inverse_dynamics(q, zero, zero, plant)
    cols = [jac.transpose(-1, -2) @ (inverse_dynamics(q, zero, e.expand_as(q), plant) - gravity)[..., None]
            for e in torch.eye(6, dtype=DT)]
    mass = mass_matrix(q, plant)
    torch.testing.assert_close(mass, torch.cat(cols, -1), rtol=0, atol=1e-10)
    torch.testing.assert_close(mass, mass.transpose(-1, -2), rtol=0, atol=1e-12)
    assert torch.linalg.eigvalsh(mass).min() > 0


def test_kinetic_energy_is_half_qdot_m_qdot(plant):
    q, qd, _ = random_states(16, seed=4)
    kinetic, _ = energy(q, qd, plant)
    quad = 0.5 * torch.einsum("bi,bij,bj->b", qd, mass_matrix(q, plant), qd)
    torch.testing.assert_close(kinetic, quad, rtol=1e-12, atol=1e-12)


def test_energy_balance_under_constant_forces(plant):
    q0 = torch.tensor(HOME_POSE, dtype=DT).repeat(4, 1)
    g = torch.Generator().manual_seed(5)
    forces = 5.0 + torch.rand(4, 6, generator=g, dtype=DT)
    trace = simulate(q0, torch.zeros_like(q0), forces[:, None].expand(4, 40, 6).contiguous(), 0.01, plant, substeps=8)
    k0, v0 = energy(trace.pose[:, 0], trace.pose_dot[:, 0], plant)
    k1, v1 = energy(trace.pose[:, -1], trace.pose_dot[:, -1], plant)
    work = (forces * (inverse_kinematics(trace.pose[:, -1], plant)[0] - inverse_kinematics(q0, plant)[0])).sum(-1)
    assert (k1 - k0).abs().min() > 0.01  # the platform really moved
    torch.testing.assert_close(k1 + v1 - k0 - v0, work, rtol=0, atol=1e-9)


def test_forward_dynamics_agrees_with_an_independent_lagrangian_derivation(plant):
    q, qd, _ = random_states(6, seed=6, spread=0.15)
    forces = 4.0 + 4.0 * torch.rand(6, 6, generator=torch.Generator().manual_seed(7), dtype=DT)
    reference = LagrangianPlant(plant.to_json()).accel(q, qd, forces)
    torch.testing.assert_close(forward_dynamics(q, qd, forces, plant), reference, rtol=0, atol=1e-10)


def test_disturbance_adds_to_the_leg_force(plant):
    q, qd, _ = random_states(3, seed=8)
    forces = torch.full((3, 6), 6.0, dtype=DT)
    dist = torch.zeros(3, 6, dtype=DT)
    dist[:, 1] = 0.4
    shifted = forces.clone()
    shifted[:, 1] += 0.4
    torch.testing.assert_close(forward_dynamics(q, qd, forces, plant, dist), forward_dynamics(q, qd, shifted, plant))


def test_batched_leading_dimensions_equal_flat(plant):
    q, qd, qdd = random_states(24, seed=9)
    flat = inverse_dynamics(q, qd, qdd, plant)
    nested = inverse_dynamics(q.view(2, 3, 4, 6), qd.view(2, 3, 4, 6), qdd.view(2, 3, 4, 6), plant)
    torch.testing.assert_close(nested.reshape(24, 6), flat, rtol=0, atol=1e-13)


def test_dynamics_are_differentiable(plant):
    q, qd, qdd = random_states(2, seed=10)
    q.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: inverse_dynamics(x, qd, qdd, plant, check=False), (q,))
    f = inverse_dynamics(q.detach(), qd, qdd, plant).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: forward_dynamics(q.detach(), qd, x, plant), (f,))


def test_simulation_that_leaves_the_workspace_raises(plant):
    q0 = torch.tensor(HOME_POSE, dtype=DT)[None]
    pushes = torch.full((1, 200, 6), 16.0, dtype=DT)  # full force on every leg: the platform flies off
    with pytest.raises(SimulationError, match="leg"):
        simulate(q0, torch.zeros_like(q0), pushes, 0.01, plant)


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan")])
def test_bad_dt_is_rejected(plant, dt):
    q0 = torch.tensor(HOME_POSE, dtype=DT)[None]
    with pytest.raises(ConfigError, match="dt"):
        simulate(q0, torch.zeros_like(q0), torch.zeros(1, 2, 6, dtype=DT), dt, plant)


# ---------------------------------------------------------------- the default plant and the paper's paths
@pytest.mark.parametrize("name", sorted(PAPER_TRAJECTORIES))
def test_paper_paths_are_feasible_on_the_default_plant_with_margin(plant, name):
    path = PAPER_TRAJECTORIES[name](0.01)
    check_workspace(path.pose, plant)
    forces = inverse_dynamics(path.pose, path.pose_dot, path.pose_ddot, plant)
    assert forces.min() >= plant.force_min + 1.5, forces.min()
    assert forces.max() <= plant.force_max - 3.0, forces.max()


# ------------------------------------------------------------------ property: ID/FD round trip
_BOX = (0.35, 0.3, 0.2, 0.06, 0.06, 0.1)  # the generator's excitation box around home (m, rad)


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=18, max_size=18))
def test_inverse_then_forward_dynamics_round_trip_over_random_feasible_poses(unit):
    """FD(ID(q, q̇, q̈)) = q̈ and ID(FD(q, q̇, F)) = F for random poses in the workspace box, rates and
    accelerations; poses whose legs leave their limits must raise WorkspaceError instead."""
    plant = default_params()
    u = torch.tensor(unit, dtype=torch.float64)
    q = torch.tensor(HOME_POSE, dtype=torch.float64) + u[:6] * torch.tensor(_BOX, dtype=torch.float64)
    qd, qdd = 0.5 * u[6:12], 2.0 * u[12:]
    try:
        check_workspace(q, plant)
    except WorkspaceError:
        with pytest.raises(WorkspaceError):
            inverse_dynamics(q, qd, qdd, plant)
        return
    forces = inverse_dynamics(q, qd, qdd, plant, check=False)
    torch.testing.assert_close(forward_dynamics(q, qd, forces, plant), qdd, rtol=0, atol=1e-9)
    torch.testing.assert_close(inverse_dynamics(q, qd, forward_dynamics(q, qd, forces + 1.0, plant), plant, check=False),
                               forces + 1.0, rtol=0, atol=1e-8)
    event("feasible")


def test_rk4_with_the_initial_acceleration_given_is_bit_identical(plant):
    q = torch.tensor(HOME_POSE, dtype=DT)[None] + 0.01
    qd, f = torch.full_like(q, 0.05), torch.full_like(q, 6.0)
    accel = forward_dynamics(q, qd, f, plant)
    for substeps in (1, 2):
        plain = rk4_step(q, qd, f, 0.01, plant, substeps=substeps)
        reused = rk4_step(q, qd, f, 0.01, plant, substeps=substeps, accel=accel)
        assert all(torch.equal(a, b) for a, b in zip(plain, reused))


def _rk4_reference(q, qd, forces, dt, plant, substeps, disturbance, stages):
    """RK4 on (..., 6) tensors through the public forward dynamics, the formula as written."""
    h = dt / substeps
    f = lambda q_, qd_: (stages.append((q_, qd_)), forward_dynamics(q_, qd_, forces, plant, disturbance))[1]  # noqa: E731
    for _ in range(substeps):
        k1q, k1v = qd, f(q, qd)
        k2q, k2v = qd + 0.5 * h * k1v, f(q + 0.5 * h * k1q, qd + 0.5 * h * k1v)
        k3q, k3v = qd + 0.5 * h * k2v, f(q + 0.5 * h * k2q, qd + 0.5 * h * k2v)
        k4q, k4v = qd + h * k3v, f(q + h * k3q, qd + h * k3v)
        q = q + (h / 6.0) * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + (h / 6.0) * (k1v + 2 * k2v + 2 * k3v + k4v)
    return q, qd


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("numpy_path", [True, False])
def test_rk4_on_rows_equals_the_formula_to_the_bit(plant, monkeypatch, numpy_path, dtype):
    """The row-wise RK4 step gives the bits of the formula on (..., 6) tensors, with broadcasting
    forces, a disturbance, a PlantBatch and the recorded stages."""
    from hcdrnn.plant.params import PlantBatch

    if not numpy_path:
        _torch_only(monkeypatch)
    q, qd, qdd = (x.to(dtype) for x in random_states(5, seed=11))
    forces = (100 * qdd).expand(3, 5, 6) + torch.arange(3, dtype=dtype)[:, None, None]
    dist = 0.1 * qd
    same = lambda a, b: a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)  # noqa: E731
    for p in (plant, PlantBatch(plant, 21.0 + torch.rand(15, dtype=DT), None)):
        for substeps in (1, 2):
            got_stages, want_stages = [], []
            got = rk4_step(q, qd, forces, 0.01, p, substeps=substeps, disturbance=dist, stages=got_stages)
            want = _rk4_reference(q, qd, forces, 0.01, p, substeps, dist, want_stages)
            assert all(same(a, b) for a, b in zip(got, want))
            assert all(same(a, b.expand_as(a)) for g, w in zip(got_stages, want_stages) for a, b in zip(g, w))


def test_first_failed_step_is_the_first_step_check_state_rejects(plant):
    q0 = torch.tensor(HOME_POSE, dtype=DT)[None]
    pushes = torch.full((1, 60, 6), 16.0, dtype=DT)  # the platform flies off
    trace = simulate(q0.expand(2, 6), torch.zeros(2, 6, dtype=DT), pushes.expand(2, 60, 6), 0.01, plant, check=False)
    pose, rate = trace.pose.clone(), trace.pose_dot.clone()
    pose[0] = q0  # row 0 stays home: only row 1 fails
    rate[0] = 0.0
    first = next(k for k in range(pose.shape[1]) if _rejects(pose[:, k], rate[:, k], plant))
    assert first_failed_step(pose, rate, plant) == first > 3
    assert first_failed_step(pose[:, :first], rate[:, :first], plant) is None
    rate[0, 3] = float("nan")  # an earlier non-finite state in another row
    assert first_failed_step(pose, rate, plant) == 3


def _rejects(q, qd, plant) -> bool:
    try:
        check_state(q, qd, plant, 0)
    except SimulationError:
        return True
    return False


@pytest.mark.parametrize("shapes", [[(6,), (3, 6)], [(2, 1, 6), (4, 6), (1, 1, 6)], [(), (5,)], [(0, 6), (1, 6)], [(2, 6)]])
def test_broadcast_shapes_equals_torch(shapes):
    assert broadcast_shapes(*shapes) == torch.broadcast_shapes(*shapes)


def test_broadcast_shapes_rejects_what_torch_rejects():
    with pytest.raises(RuntimeError):
        torch.broadcast_shapes((2, 6), (3, 6))
    with pytest.raises(RuntimeError, match="cannot be broadcast"):
        broadcast_shapes((2, 6), (3, 6))


@pytest.mark.parametrize("batch", [1, 7, 43, 256, 1024])  # 1024: _cross per component, not rolled
def test_stacked_helpers_equal_the_component_formulas_to_the_bit(batch):
    """The dynamics' (3, N, B) helpers round as the formulas on separate (N, B) components do: the
    cross and dot products, the 3×3 products, and a leg sum ``sum(1)`` as ``sum(0)`` of each component."""
    from hcdrnn.plant.kinematics import _cross, _dot, _matvec, _matvec_t

    g = torch.Generator().manual_seed(batch)
    u, v = (torch.randn(3, 6, batch, generator=g, dtype=DT) * 10 ** torch.randn(3, 6, batch, generator=g, dtype=DT)
            for _ in range(2))
    m = torch.randn(3, 3, 1, batch, generator=g, dtype=DT)
    (u0, u1, u2), (v0, v1, v2) = u.unbind(0), v.unbind(0)
    same = lambda a, b: torch.equal(a.view(torch.int64), b.view(torch.int64))  # noqa: E731
    assert same(_cross(u, v), torch.stack((u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0)))
    assert same(_dot(u, v), u0 * v0 + u1 * v1 + u2 * v2)
    assert same(_matvec(m, u), torch.stack([m[i, 0] * u0 + m[i, 1] * u1 + m[i, 2] * u2 for i in range(3)]))
    assert same(_matvec_t(m, u), torch.stack([m[0, i] * u0 + m[1, i] * u1 + m[2, i] * u2 for i in range(3)]))
    assert same(u.sum(1, keepdim=True), torch.stack([c.contiguous().sum(0, keepdim=True) for c in u.unbind(0)]))
    assert torch.allclose(_cross(u, v), torch.linalg.cross(u, v, dim=0))


@pytest.mark.parametrize("batch", [1, 7, 43, 256])
def test_contract_rounds_as_the_batched_matmul(batch):
    """``_contract`` of stacked (n, n, B) factors equals ``@`` on the (B, n, n) form to the bit."""
    from hcdrnn.plant.dynamics import _contract

    g = torch.Generator().manual_seed(batch)
    a, b = (torch.randn(6, 6, batch, generator=g, dtype=DT) * 10 ** torch.randn(6, 6, batch, generator=g, dtype=DT)
            for _ in range(2))
    x = torch.randn(6, batch, generator=g, dtype=DT)
    same = lambda u, v: torch.equal(u.contiguous().view(torch.int64), v.contiguous().view(torch.int64))  # noqa: E731
    am, bm = a.permute(2, 0, 1), b.permute(2, 0, 1)  # (B, 6, 6) [i, k] and [k, j]
    assert same(_contract(a[:, :, None], b[None], 1).permute(2, 0, 1), am @ bm)
    assert same(_contract(a, x[None], 1).T, (am @ x.T[..., None])[..., 0])


@pytest.mark.parametrize("batch", [1, 7, 43, 512])
@pytest.mark.parametrize("terms", [3, 6, 9])
def test_numpy_sum_in_order_adds_as_torch_does(batch, terms):
    """NumPy's in-order sum (one reduction below 8 terms) gives torch's term-by-term bits, signs of
    zero included, over the leading dimension and the one before the batch."""
    from hcdrnn.plant.ops import NUMPY, TORCH

    g = torch.Generator().manual_seed(batch + terms)
    x = torch.randn(terms, 6, terms, batch, generator=g, dtype=DT) * 10 ** torch.randn(terms, 6, terms, batch, generator=g, dtype=DT)
    x[torch.rand(x.shape, generator=g) < 0.2] = 0.0
    x[torch.rand(x.shape, generator=g) < 0.2] = -0.0
    for dim in (0, 2):
        want = TORCH.sum_in_order(x, dim).contiguous().view(torch.int64)
        assert torch.equal(torch.from_numpy(NUMPY.sum_in_order(x.numpy(), dim)).contiguous().view(torch.int64), want)


def _angular_motion_reference(euler: torch.Tensor, euler_dot: torch.Tensor, euler_ddot: torch.Tensor | None = None):
    """The per-pose formulas the stacked maps replaced: angular velocity ``ω = E η̇`` and acceleration ``α = E η̈ + Ė η̇`` (base frame).

    With ``euler_ddot=None`` returns ``(ω, Ė η̇)``: the velocity-product part of ``α``.
    """
    _, pitch, yaw = euler.unbind(-1)
    dr, dp, dy = euler_dot.unbind(-1)
    cp, sp, cy, sy = torch.cos(pitch), torch.sin(pitch), torch.cos(yaw), torch.sin(yaw)
    omega = torch.stack((cy * cp * dr - sy * dp, sy * cp * dr + cy * dp, -sp * dr + dy), dim=-1)
    # Ė η̇: derivative of E's first two columns, contracted with η̇.
    edot = torch.stack(
        (
            (-sy * dy * cp - cy * sp * dp) * dr - cy * dy * dp,
            (cy * dy * cp - sy * sp * dp) * dr - sy * dy * dp,
            -cp * dp * dr,
        ),
        dim=-1,
    )
    if euler_ddot is None:
        return omega, edot
    ar, ap, ay = euler_ddot.unbind(-1)
    alpha = torch.stack((cy * cp * ar - sy * ap, sy * cp * ar + cy * ap, -sp * ar + ay), dim=-1) + edot
    return omega, alpha


def _euler_accel_reference(euler: torch.Tensor, alpha_minus_edot: torch.Tensor) -> torch.Tensor:
    """Solve ``E(η) η̈ = r`` for ``η̈`` in closed form (valid away from pitch = ±90°)."""
    _, pitch, yaw = euler.unbind(-1)
    cp, sp, cy, sy = torch.cos(pitch), torch.sin(pitch), torch.cos(yaw), torch.sin(yaw)
    r0, r1, r2 = alpha_minus_edot.unbind(-1)
    roll_dd = (cy * r0 + sy * r1) / cp
    pitch_dd = -sy * r0 + cy * r1
    yaw_dd = r2 + sp * roll_dd
    return torch.stack((roll_dd, pitch_dd, yaw_dd), dim=-1)


@pytest.mark.parametrize("batch", [1, 7, 43, 256])
def test_stacked_euler_maps_equal_the_per_pose_formulas_to_the_bit(plant, batch):
    """The batch-last ``ω``, ``α`` and ``η̈`` maps, which reuse the geometry's cosines and ``R``,
    round as the per-pose formulas do."""
    from hcdrnn.plant.kinematics import _angular_rows, _euler_accel_rows, _geometry, _rows

    g = torch.Generator().manual_seed(batch)
    q = torch.tensor(HOME_POSE, dtype=DT) + 0.3 * torch.randn(batch, 6, generator=g, dtype=DT)
    qd, qdd, r = (torch.randn(batch, 6, generator=g, dtype=DT) for _ in range(3))
    same = lambda a, b: torch.equal(a.contiguous().view(torch.int64), b.contiguous().view(torch.int64))  # noqa: E731
    geo = _geometry(_rows(q), plant.tensors())
    for acc in (None, qdd):
        omega, alpha = _angular_rows(geo, _rows(qd), None if acc is None else _rows(acc))
        omega_ref, alpha_ref = _angular_motion_reference(q[:, 3:], qd[:, 3:], None if acc is None else acc[:, 3:])
        assert same(omega.T, omega_ref) and same(alpha.T, alpha_ref)
    assert same(_euler_accel_rows(geo, _rows(r)[3:]).T, _euler_accel_reference(q[:, 3:], r[:, 3:]))


def _torch_only(monkeypatch):
    """Route every dynamics call to the torch path (no batch qualifies for NumPy)."""
    import hcdrnn.plant.ops as ops

    monkeypatch.setattr(ops, "NUMPY_MAX_BATCH", -1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("batch", [1, 4, 7, 43, 256, 512])
def test_numpy_path_equals_the_torch_path_to_the_bit(plant, monkeypatch, batch, dtype):
    """Forward and inverse dynamics on NumPy views (calls without autograd) give torch's bits, for
    one plant and for a PlantBatch, in float64 and float32."""
    from hcdrnn.plant.kinematics import _rows
    from hcdrnn.plant.ops import numpy_ready
    from hcdrnn.plant.params import PlantBatch

    q, qd, qdd = (x.to(dtype) for x in random_states(batch, seed=batch))
    forces = (100 * qdd).to(dtype)
    rows = PlantBatch(plant, 21.0 + torch.rand(batch, dtype=DT), None)
    same = lambda a, b: a.dtype == b.dtype and torch.equal(a, b)  # noqa: E731
    assert numpy_ready(_rows(q), _rows(qd), _rows(forces))
    calls = [lambda p=p: forward_dynamics(q, qd, forces, p) for p in (plant, rows)]
    calls += [lambda p=p, c=c: inverse_dynamics(q, qd, qdd, p, check=c) for p in (plant, rows) for c in (True, False)]
    fast = [call() for call in calls]
    _torch_only(monkeypatch)
    assert not numpy_ready(_rows(q))
    for out, call in zip(fast, calls):
        assert same(out, call())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_numpy_path_keeps_the_signs_of_zeros(plant, monkeypatch, dtype):
    """At rest at the home pose, with angles, rates and accelerations of +0 and −0 (a path's first
    samples), both paths give the same bits, signs of zero included, for every dynamics call and an
    RK4 step from rest."""
    from hcdrnn.plant.dynamics import feedback_dynamics

    zero = torch.tensor([0.0, -0.0], dtype=dtype)
    signs = torch.cartesian_prod(*[zero] * 4)  # (16, 4): every sign pattern of roll, pitch, yaw and a rate
    q = torch.tensor(HOME_POSE, dtype=dtype).repeat(16, 1)
    q[:, 3:] = signs[:, :3]
    qd = torch.zeros(16, 6, dtype=dtype)
    qd[:, 2:] = signs[:, 3:]
    forces = inverse_dynamics(q, qd, torch.zeros_like(q), plant)
    bits = lambda x: x.contiguous().view(torch.int64 if dtype == torch.float64 else torch.int32)  # noqa: E731
    calls = [lambda: (forward_dynamics(q, qd, forces, plant),), lambda: (inverse_dynamics(q, -qd, qd, plant),),
             lambda: feedback_dynamics(q, qd, -qd, plant, lambda f: f.clamp(0.0, 16.0)),
             lambda: rk4_step(q, qd, forces, 0.01, plant, substeps=2)]
    fast = [call() for call in calls]
    _torch_only(monkeypatch)
    for out, call in zip(fast, calls):
        assert all(torch.equal(bits(a), bits(b)) for a, b in zip(out, call()))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("batch", [1, 7, 16, 43, 300, 2049])
def test_one_sum_over_stacked_leg_terms_adds_each_part_as_its_own_sum(batch, dtype):
    """The mass matrix sums its leg terms (6, B), (3, 6, B) and (3, 3, 6, B) stacked, in one call:
    each part gets the bits of its own sum over the legs."""
    g = torch.Generator().manual_seed(batch)
    alpha = torch.rand(6, batch, generator=g, dtype=DT).to(dtype)
    rb = torch.randn(3, 7, batch, generator=g, dtype=DT).to(dtype)[:, :6]
    arb = alpha * rb
    terms = arb[:, None] * rb[None]
    legs = torch.cat((alpha[None], arb, terms.reshape(9, 6, batch))).sum(1)
    assert torch.equal(legs[:1], alpha.sum(0, keepdim=True)) and torch.equal(legs[1:4], arb.sum(1))
    assert torch.equal(legs[4:].reshape(3, 3, batch), terms.sum(2))


@pytest.mark.parametrize("shape", [(40,), (4, 12), (71,)])
def test_blocked_inverse_dynamics_equals_one_block_to_the_bit(plant, monkeypatch, shape):
    """Inverse dynamics in blocks of poses (the last one taking the remainder) gives the bits and the
    memory layout of one call on the whole batch, and its checks name a bad pose by its place in it."""
    import hcdrnn.plant.kinematics as kinematics
    from hcdrnn.plant.kinematics import _rows

    q, qd, qdd = (x.reshape(*shape, 6) for x in random_states(math.prod(shape), seed=len(shape)))
    whole = inverse_dynamics(q, qd, qdd, plant)
    monkeypatch.setattr(kinematics, "BLOCK_ROWS", 16)
    assert len(kinematics._blocks([_rows(q)], plant)) == math.prod(shape) // 16
    blocked = inverse_dynamics(q, qd, qdd, plant)
    assert torch.equal(blocked, whole) and blocked.stride() == whole.stride()  # laid out as one solve's result
    far = q.clone()
    far.reshape(-1, 6)[-1, 2] += 2.0  # the last pose, in the last block: legs far too long
    where = str(tuple(int(i) - 1 for i in shape))
    with pytest.raises(WorkspaceError, match=rf"at sample {re.escape(where)} has length"):
        inverse_dynamics(far, qd, qdd, plant)


@pytest.mark.parametrize("shape", [(40,), (4, 12), (71,)])
def test_blocked_inverse_kinematics_equals_one_block_to_the_bit(plant, monkeypatch, shape):
    """Inverse kinematics in blocks of poses gives the lengths and unit vectors, bits and memory
    layout, of one call on the whole batch."""
    import hcdrnn.plant.kinematics as kinematics

    q = random_states(math.prod(shape), seed=len(shape))[0].reshape(*shape, 6)
    whole = inverse_kinematics(q, plant)
    monkeypatch.setattr(kinematics, "BLOCK_ROWS", 16)
    blocked = inverse_kinematics(q, plant)
    assert all(torch.equal(a, b) and a.stride() == b.stride() for a, b in zip(blocked, whole))


@pytest.mark.parametrize("numpy_path", [True, False])
def test_feedback_dynamics_equals_inverse_then_forward_to_the_bit(plant, monkeypatch, numpy_path):
    """One geometry for both calls gives their bits, for one plant and a PlantBatch; forces that need
    a gradient take the torch path and differentiate."""
    from hcdrnn.plant.dynamics import feedback_dynamics
    from hcdrnn.plant.params import PlantBatch

    if not numpy_path:
        _torch_only(monkeypatch)
    q, qd, qdd = random_states(43, seed=3)
    apply = lambda f: (f + 0.5 * qdd).clamp(-30.0, 30.0)  # noqa: E731
    for p in (plant, PlantBatch(plant, 21.0 + torch.rand(43, dtype=DT), None)):
        forces, accel = feedback_dynamics(q, qd, qdd, p, apply)
        want = apply(inverse_dynamics(q, qd, qdd, p, check=False))
        assert torch.equal(forces, want) and torch.equal(accel, forward_dynamics(q, qd, want, p))
    scale = torch.tensor(1.0, dtype=DT, requires_grad=True)
    forces, accel = feedback_dynamics(q, qd, qdd, plant, lambda f: f * scale)
    (grad,) = torch.autograd.grad(accel.sum(), scale)
    assert torch.equal(accel, forward_dynamics(q, qd, forces, plant)) and torch.isfinite(grad) and grad != 0


def test_numpy_path_is_skipped_where_a_gradient_is_needed(plant):
    """Calls that autograd, forward-mode AD or ``torch.func`` must see run on torch and differentiate."""
    import torch.autograd.forward_ad as fwAD

    from hcdrnn.plant.kinematics import _rows
    from hcdrnn.plant.ops import numpy_ready

    q, qd, f = random_states(3, seed=5)
    q.requires_grad_(True)
    assert not numpy_ready(_rows(q))
    with torch.no_grad():
        assert numpy_ready(_rows(q))
    (grad,) = torch.autograd.grad(forward_dynamics(q, qd, f, plant).sum(), q)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    q = q.detach()
    tangent = torch.randn_like(q)
    _, jvp = torch.func.jvp(lambda x: forward_dynamics(x, qd, f, plant), (q,), (tangent,))
    with fwAD.dual_level():
        dual = fwAD.make_dual(q, tangent)
        assert not numpy_ready(dual)
        dual_out = fwAD.unpack_dual(forward_dynamics(dual, qd, f, plant)).tangent
    h = 1e-6
    fd = (forward_dynamics(q + h * tangent, qd, f, plant) - forward_dynamics(q - h * tangent, qd, f, plant)) / (2 * h)
    assert torch.allclose(jvp, fd, rtol=1e-5, atol=1e-6) and torch.allclose(dual_out, jvp, rtol=1e-12, atol=1e-12)


def test_unrolled_cholesky_solve_equals_lapack(plant):
    """The compiled path's SPD solve: the plant's task mass matrices and random SPD ones of other sizes, against
    ``torch.linalg.solve``; a matrix that is not positive definite gives NaN, not a number."""
    from hcdrnn.plant.dynamics import task_mass_matrix
    from hcdrnn.plant.ops import cholesky_solve_unrolled

    g = torch.Generator().manual_seed(11)
    q = random_states(64, seed=11)[0]
    cases = [task_mass_matrix(q, plant)]
    for n in (1, 3, 6):
        X = torch.randn(32, n, n, generator=g, dtype=torch.float64)
        cases.append(X @ X.transpose(1, 2) + 0.1 * torch.eye(n, dtype=torch.float64))
    for A in cases:
        b = torch.randn(A.shape[:-1], generator=g, dtype=torch.float64)
        ref = torch.linalg.solve(A, b)
        assert torch.allclose(cholesky_solve_unrolled(A, b), ref, rtol=1e-12, atol=1e-12 * float(ref.abs().max()))
    indefinite = torch.diag(torch.tensor([1.0, -1.0, 2.0], dtype=torch.float64))[None]
    assert cholesky_solve_unrolled(indefinite, torch.ones(1, 3, dtype=torch.float64)).isnan().any()


def test_compiled_dynamics_trace_the_torch_path(plant):
    """Under ``torch.compile`` the dynamics trace torch (no NumPy views of fake tensors) in one graph; the mass
    matrix is solved there by the unrolled Cholesky factorisation, equal to the eager LU solve to rounding."""
    torch._dynamo.reset()
    q, qd, f = random_states(4, seed=6)
    fn = torch.compile(lambda a, b, c: forward_dynamics(a, b, c, plant), backend="eager", fullgraph=True)
    with torch.no_grad():
        assert torch.allclose(fn(q, qd, f), forward_dynamics(q, qd, f, plant), rtol=1e-12, atol=1e-12)
