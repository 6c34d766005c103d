"""Rigid-body dynamics of the Stewart platform by the principle of virtual work (Tsai, 1999).

The system has 13 bodies: the platform and, per leg, a cylinder on the base universal joint and a
piston on the platform spherical joint. With no leg spin about its axis (Tsai's assumption), all
their motion follows from the pose ``q``, its rate and its acceleration. Virtual work over the
platform twist ``x = [ṗ; ω]`` gives

    J_xᵀ (F + d) = W(q, q̇, q̈) = M_x(q) [p̈; α] + w₀(q, q̇),

with ``W`` the inertia-and-gravity wrench of every body mapped onto the platform twist, ``J_x`` the
twist Jacobian of the legs, ``F`` the actuator forces and ``d`` external forces along the legs.
Inverse dynamics solves it for ``F``; forward dynamics for ``[p̈; α]``, then ``η̈`` from
``α = E η̈ + Ė η̇``. ``docs/plant.md`` has the derivation.

Implementation note: the hot path works batch-last on vector fields stacked component first,
(3, 1, B) for the platform and (3, 6, B) for the legs, rather than on (..., 6, 3) tensors: PyTorch
on the CPU is slow at reductions over a trailing dimension of size 3 and at broadcasting along the
innermost dimension (``bench/bench_plant.py`` measures the result). Each stacked expression rounds
as the same formula on separate components does (``kinematics._cross`` and its neighbours). A call
that needs no autograd, on a batch of at most ``ops.NUMPY_MAX_BATCH`` poses, runs on NumPy views of
its tensors, with the same bits (:mod:`hcdrnn.plant.ops`): the forward and inverse dynamics' rows in
the arrangement of :mod:`hcdrnn.plant.numpy_path`, the rest as the same code.
"""

from __future__ import annotations

import numpy as np
import torch

from hcdrnn.errors import ConfigError
from hcdrnn.shapes import broadcast_shapes
from hcdrnn.plant.kinematics import (
    _angular_rows,
    _blocks,
    _cross,
    _dot,
    _euler_accel_rows,
    _Geometry,
    _geometry,
    _matvec,
    _matvec_t,
    _rotation,
    _rows,
    _unrows,
    check_conditioning,
    check_finite,
    check_legs,
    euler_rate_matrix,
)
from hcdrnn.plant import numpy_path
from hcdrnn.plant.ops import numpy_ready, ops_of
from hcdrnn.plant.params import PlantBatch, PlantTensors, StewartParams


def _check_rows(pt: PlantTensors, batch: int) -> None:
    """A :class:`PlantBatch` must have one plant per (flattened) batch row."""
    if type(pt.m) is not float and pt.m.shape[-1] != batch:
        raise ConfigError(f"a PlantBatch of {pt.m.shape[-1]} plants needs poses of shape ({pt.m.shape[-1]}, 6), "
                          f"got {batch} rows")


def _wrench(geo: _Geometry, pt: PlantTensors, v, omega, acc, alpha) -> torch.Tensor:
    """Inertia-and-gravity wrench ``W`` (6, B) of all 13 bodies on the platform twist.

    ``v``, ``omega``, ``acc``, ``alpha``: the platform origin's velocity, angular velocity,
    acceleration and angular acceleration (3, 1, B).
    """
    xp, g = ops_of(v), pt.g_col
    # Accelerations of the platform joints and the COM (geo.points) from the platform's motion.
    # Cross products that share a factor are taken together, stacked along dim 1.
    motion = xp.cat((omega, alpha), 1)  # (3, 2, B)
    omega_x_points, alpha_x_points = xp.unbind(_cross(motion[:, :, None], geo.points[:, None]), 1)
    a_points = acc + 0.0 + alpha_x_points + _cross(omega, omega_x_points)
    # Platform: force at the COM; moment about the COM from body-frame inertia, moved to the origin.
    r, inertia = geo.r, pt.inertia_cols
    force = pt.m * (a_points[:, 6:] - g)
    body = _matvec_t(geo.R, motion)  # (3, 2, B): ω and α in the platform frame
    i_body = _matvec(inertia, body)
    gyro_lever = _cross(xp.cat((body[:, :1], r), 1), xp.cat((i_body[:, :1], force), 1))
    n_body = i_body[:, 1:] + 0.0 + gyro_lever[:, :1]
    moment = _matvec(geo.R, n_body) + 0.0 + gyro_lever[:, 1:]

    # Legs: platform-joint motion, the leg's angular motion, then both parts' COM accelerations.
    s, inv_l, rb = geo.s, geo.inv_length, geo.rb
    v_joint = v + 0.0 + omega_x_points[:, :6]
    a_joint = a_points[:, :6]
    rate = _dot(s, v_joint)
    s_x_v, s_x_a = xp.unbind(_cross(s[:, None], xp.stack((v_joint, a_joint), 1)), 1)
    w_leg = s_x_v * inv_l
    alpha_leg = (s_x_a - 2.0 * rate * w_leg) * inv_l
    w2 = _dot(w_leg, w_leg)
    # The leg's moment is I_t α_leg: α_leg and ω_leg are perpendicular to the leg, so the axial
    # inertia and ω × Iω drop out.
    a_x_s, spin = xp.unbind(_cross(xp.stack((alpha_leg, alpha_leg * (pt.it * inv_l)), 1), s[:, None]), 1)
    tangential = a_x_s - w2 * s  # accel. at unit distance
    f1 = pt.m1 * (pt.e1 * tangential - g)
    f2 = pt.m2 * (a_joint - pt.e2 * tangential - g)
    # Map both parts' loads onto the joint velocity v_B (virtual work).
    k1, k2 = pt.e1 * inv_l, pt.e2 * inv_l
    radial = k1 * f1 - k2 * f2
    along = _dot(s, radial)
    f_joint = f2 + radial - along * s + spin  # (3, 6, B)
    legs = xp.sum(xp.cat((f_joint, _cross(rb, f_joint))), 1, keepdim=True)  # (6, 1, B)
    return (xp.cat((force, moment)) + legs)[:, 0]


def _platform_motion(geo: _Geometry, qd, qdd=None):
    """Velocity, angular velocity, acceleration and angular acceleration (each (3, 1, B)).

    ``qd``, ``qdd`` are batch-last (6, B). Without ``qdd`` the accelerations returned are the
    velocity-product part: zero linear acceleration and ``α = Ė η̇``.
    """
    omega, alpha = _angular_rows(geo, qd, qdd)
    acc = ops_of(qd).zeros_like(qd[:3, None]) if qdd is None else qdd[:3, None]
    return qd[:3, None], omega[:, None], acc, alpha[:, None]


def inverse_dynamics(
    q: torch.Tensor,
    qd: torch.Tensor,
    qdd: torch.Tensor,
    params: StewartParams | PlantBatch,
    *,
    check: bool = True,
) -> torch.Tensor:
    """Leg forces (..., 6) that produce pose acceleration ``qdd`` at ``(q, qd)``.

    Parameters
    ----------
    q, qd, qdd : (..., 6) pose, pose rate and pose acceleration.
    check : raise :class:`~hcdrnn.errors.WorkspaceError` on a non-finite input, a leg outside its
        length limits or a near-singular Jacobian (naming leg and sample). Turn off only in hot
        loops over poses already checked.
    """
    shape = broadcast_shapes(q.shape, qd.shape, qdd.shape)[:-1]
    rows = [_rows(x.expand(*shape, 6)) for x in (q, qd, qdd)]
    if check:
        for x, name in zip(rows, ("pose", "pose rate", "pose acceleration")):
            check_finite(_unrows(x, shape), name)
    blocks = [_backend_inputs(params, *block) for block in _blocks(rows, params)]
    posed = [_posed(b[0], b[-1]) for b in blocks]
    if check:
        lengths = torch.cat([torch.as_tensor(geo.length) for geo, _ in posed], 1)
        jx = torch.cat([torch.as_tensor(ops_of(jcols).permute(jcols, 2, 1, 0)) for _, jcols in posed])
        check_legs(_unrows(lengths, shape), params)
        check_conditioning(jx.reshape(*shape, 6, 6))
    forces = [torch.as_tensor(_inverse_rows(p, qd, qdd, pt)) for p, (_, qd, qdd, pt) in zip(posed, blocks)]
    # Joined in the layout of one solve's result, (B, 6) column-major: a caller's copies (empty_like)
    # and NumPy views of it are laid out as without blocks.
    return (forces[0] if len(forces) == 1 else torch.cat([f.T for f in forces], 1).T).reshape(*shape, 6)


def _posed(q, pt: PlantTensors) -> tuple[_Geometry, torch.Tensor]:
    """The leg geometry of batch-last poses ``q`` (6, B) and ``J_x`` stacked (:func:`_jacobian_cols`)
    (NumPy arrays: :func:`hcdrnn.plant.numpy_path.posed`, the same bits)."""
    if isinstance(q, np.ndarray):
        return numpy_path.posed(q, pt)
    geo = _geometry(q, pt)
    return geo, _jacobian_cols(geo)


def _inverse_rows(posed: tuple, qd, qdd, pt: PlantTensors):
    """Leg forces (B, 6) for batch-last rates and accelerations (6, B) at the poses of ``posed``
    (NumPy arrays: :func:`hcdrnn.plant.numpy_path.inverse_rows`, the same bits)."""
    if isinstance(qd, np.ndarray):
        return numpy_path.inverse_rows(posed, qd, qdd, pt)
    geo, jcols = posed
    w = _wrench(geo, pt, *_platform_motion(geo, qd, qdd))
    xp = ops_of(w)
    return xp.solve(xp.permute(jcols, 2, 0, 1), w.T)  # J_xᵀ F = W


def _backend_inputs(params: StewartParams | PlantBatch, *rows: torch.Tensor) -> tuple:
    """``rows`` (batch-last (..., d, B) tensors) and the plant's parameters, as NumPy views where
    :func:`~hcdrnn.plant.ops.numpy_ready` (the same bits, fewer microseconds), else as they are."""
    dtype = rows[0].dtype
    pt = params.tensors(dtype, rows[0].device)
    _check_rows(pt, rows[0].shape[-1])
    if numpy_ready(*rows):
        return (*(r.detach().numpy() for r in rows), params.arrays(dtype))
    return (*rows, pt)


def _contract(a: torch.Tensor, b: torch.Tensor, dim: int) -> torch.Tensor:
    """``Σ_k a_k b_k`` over ``dim`` (broadcasting), added in order from 0 as a batched matmul does.

    ``torch.sum`` over a dimension may add in another order when the batch is small, so the terms
    are added one at a time (:meth:`~hcdrnn.plant.ops._TorchOps.sum_in_order`): the same bits as
    ``@`` on the (B, n, n) form.
    """
    return ops_of(a).sum_in_order(a * b, dim)


def _jacobian_cols(geo: _Geometry) -> torch.Tensor:
    """``J_x`` stacked (6, 6, B), indexed [component, leg]: the transpose of :func:`_twist_jacobian`'s rows."""
    return ops_of(geo.s).cat((geo.s, _cross(geo.rb, geo.s)))


# Entries of [v]× in row-major order, as rows of (0, v_0, v_1, v_2, −v_0, −v_1, −v_2).
_SKEW_ROWS = (0, 6, 2, 3, 0, 4, 5, 1, 0)


def _task_mass_matrix(geo: _Geometry, pt: PlantTensors, jcols: torch.Tensor) -> torch.Tensor:
    """``M_x`` (B, 6, 6): the inertia of all 13 bodies seen from the platform twist ``[ṗ; ω]``.

    Leg i seen from its joint velocity ``v_B = G x`` (``G = [I, −[R b]×]``) has inertia
    ``α_i I − β_i s sᵀ``, so ``Gᵀ M_B G = α_i GᵀG − β_i j_i j_iᵀ`` with ``j_i`` the row of ``J_x``
    (``jcols``, from :func:`_jacobian_cols`). The platform's spatial inertia has the same ``GᵀG``
    form with mass ``m`` at ``r = R c``, plus its rotational inertia ``R I Rᵀ``.
    """
    xp, inv_l = ops_of(jcols), geo.inv_length
    k1, k2 = pt.e1 * inv_l, pt.e2 * inv_l
    beta = pt.m1 * k1**2 + pt.m2 * (k2**2 - 2.0 * k2) + pt.it * inv_l**2  # (6, B)
    alpha = pt.m2 + beta
    rb, r = geo.rb, geo.r
    # Σ weight · GᵀG over the legs (weight α_i at R b_i) and the platform (weight m at r). The three
    # sums over the legs are one torch.sum of their terms stacked (13, 6, B): it adds each (6, B) as
    # a sum of that part alone would, to the bit (tests/test_plant.py).
    arb = alpha * rb  # (3, 6, B)
    legs = xp.sum(xp.cat((alpha[None], arb, (arb[:, None] * rb[None]).reshape(9, 6, -1))), 1)  # (13, B)
    s0 = legs[:1] + pt.m  # (1, B)
    s1 = legs[1:4] + pt.m * r[:, 0]  # (3, B)
    rr = legs[4:].reshape(3, 3, -1) + pt.m * r[:, None, 0] * r[None, :, 0]  # (3, 3, B)
    trace = rr[0, 0] + rr[1, 1] + rr[2, 2]
    eye = xp.eye3(s0)
    signed = xp.cat((xp.zeros_like(s0), s1, -s1))
    skew = xp.take(signed, _SKEW_ROWS).reshape(3, 3, -1)  # [s1]×, +0.0 diagonal
    rot = _rotation(geo)
    r_i = xp.permute(xp.matmul(rot, pt.inertia), 1, 2, 0)  # (3, 3, B) [i, k]
    rir = _contract(r_i[:, None], geo.R[None, :, :, 0], 2)  # R I Rᵀ
    br = xp.where(eye, trace, 0.0) - rr + rir
    mx = xp.cat((xp.cat((xp.where(eye, s0, 0.0), -skew), 1), xp.cat((skew, br), 1)))
    return xp.permute(mx - _contract((jcols * beta)[:, None], jcols[None], 2), 2, 0, 1)


def task_mass_matrix(q: torch.Tensor, params: StewartParams) -> torch.Tensor:
    """``M_x(q)`` (..., 6, 6), the mass matrix in platform-twist coordinates ``[ṗ; ω]``."""
    pt = params.tensors(q.dtype, q.device)
    geo = _geometry(_rows(q), pt)
    return _task_mass_matrix(geo, pt, _jacobian_cols(geo)).reshape(*q.shape[:-1], 6, 6)


def forward_dynamics(
    q: torch.Tensor,
    qd: torch.Tensor,
    forces: torch.Tensor,
    params: StewartParams | PlantBatch,
    disturbance: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pose acceleration (..., 6) under leg forces ``forces`` (..., 6) plus optional ``disturbance``.

    Solves ``M_x [p̈; α] = J_xᵀ (F + d) − w₀(q, q̇)``, then ``η̈ = E⁻¹ (α − Ė η̇)``.
    """
    total = forces if disturbance is None else forces + disturbance
    shape = broadcast_shapes(q.shape, qd.shape, total.shape)[:-1]
    q, qd, load, pt = _backend_inputs(params, *(_rows(x.expand(*shape, 6)) for x in (q, qd, total)))
    return _batched(_forward_rows(_posed(q, pt), qd, load, pt), shape)


def _batched(rows, shape: torch.Size) -> torch.Tensor:
    """Batch-last rows (d, B), a tensor or a NumPy array, as a contiguous tensor (..., d)."""
    return _unrows(torch.as_tensor(rows), shape).contiguous()


def _forward_rows(posed: tuple, qd, load, pt: PlantTensors):
    """Pose acceleration (6, B) for batch-last rates and leg loads (6, B) at the poses of ``posed``
    (NumPy arrays: :func:`hcdrnn.plant.numpy_path.forward_rows`, the same bits)."""
    if isinstance(qd, np.ndarray):
        return numpy_path.forward_rows(posed, qd, load, pt)
    geo, jcols = posed
    xp = ops_of(qd)
    # With p̈ = 0 and η̈ = 0 (so α = Ė η̇): M_x [p̈; α − Ė η̇] = J_xᵀ (F + d) − w0.
    w0 = _wrench(geo, pt, *_platform_motion(geo, qd))  # (6, B)
    rhs = _contract(jcols, load[None], 1) - w0
    acc = xp.solve_spd(_task_mass_matrix(geo, pt, jcols), rhs.T)
    return xp.cat((acc[:, :3].T, _euler_accel_rows(geo, acc[:, 3:].T)))


def feedback_dynamics(q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, params: StewartParams | PlantBatch,
                      apply) -> tuple[torch.Tensor, torch.Tensor]:
    """Forces ``apply(inverse_dynamics(q, qd, qdd, params, check=False))`` and the pose acceleration
    ``forward_dynamics(q, qd, forces, params)`` they give, both (..., 6), on one leg geometry.

    ``apply`` maps the inverse dynamics' forces to the applied ones (..., 6), e.g. adding noise and
    clipping; the results have the bits of the two calls.
    """
    shape = broadcast_shapes(q.shape, qd.shape, qdd.shape)[:-1]
    qr, qdr, qddr, pt = _backend_inputs(params, *(_rows(x.expand(*shape, 6)) for x in (q, qd, qdd)))
    posed = _posed(qr, pt)
    forces = apply(torch.as_tensor(_inverse_rows(posed, qdr, qddr, pt)).reshape(*shape, 6))
    load = _rows(forces.expand(*shape, 6))
    if not isinstance(qr, torch.Tensor):
        if not numpy_ready(load):  # ``apply`` made forces that need the torch path
            return forces, forward_dynamics(q, qd, forces, params)
        load = load.numpy()
    return forces, _batched(_forward_rows(posed, qdr, load, pt), shape)


def mass_matrix(q: torch.Tensor, params: StewartParams) -> torch.Tensor:
    """Pose-space mass matrix ``M(q) = Tᵀ M_x T`` (..., 6, 6), ``T = blockdiag(I, E(η))``."""
    t = torch.zeros(*q.shape[:-1], 6, 6, dtype=q.dtype, device=q.device)
    t[..., :3, :3] = torch.eye(3, dtype=q.dtype, device=q.device)
    t[..., 3:, 3:] = euler_rate_matrix(q[..., 3:])
    return t.transpose(-1, -2) @ task_mass_matrix(q, params) @ t


def energy(q: torch.Tensor, qd: torch.Tensor, params: StewartParams | PlantBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Kinetic and potential energy (each (...,)) of all 13 bodies, from their velocities and heights."""
    shape = q.shape[:-1]
    q, qd = _rows(q), _rows(qd)
    pt = params.tensors(q.dtype, q.device)
    _check_rows(pt, q.shape[1])
    geo = _geometry(q, pt)
    v, omega, _, _ = _platform_motion(geo, qd)
    g, r = pt.g_col, geo.r
    v_com = v + 0.0 + _cross(omega, r)
    w_body = _matvec_t(geo.R, omega)
    kinetic = 0.5 * pt.m * _dot(v_com, v_com) + 0.5 * _dot(w_body, _matvec(pt.inertia_cols, w_body))
    potential = -pt.m * _dot(g, q[:3, None] + 0.0 + r)
    # Legs: ṡ = ω_leg × s, cylinder COM at a + e1 s, piston COM at B − e2 s.
    s = geo.s
    v_joint = v + 0.0 + _cross(omega, geo.rb)
    w_leg = _cross(s, v_joint) * geo.inv_length
    s_dot = _cross(w_leg, s)
    v1, v2 = s_dot * pt.e1, v_joint - pt.e2 * s_dot
    legs = 0.5 * (pt.m1 * _dot(v1, v1) + pt.m2 * _dot(v2, v2) + pt.it * _dot(w_leg, w_leg))
    joint = q[:3, None] + 0.0 + geo.rb
    pos1 = pt.a_cols + pt.e1 * s
    pos2 = joint - pt.e2 * s
    legs_pe = -(pt.m1 * _dot(g, pos1) + pt.m2 * _dot(g, pos2))
    kinetic = kinetic + legs.sum(0, keepdim=True)
    potential = potential + legs_pe.sum(0, keepdim=True)
    return kinetic.reshape(shape), potential.reshape(shape)
