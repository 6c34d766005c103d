"""Kinematics of the Stewart platform: rotations, inverse kinematics, Jacobians, workspace checks.

Pose ``q = [x, y, z, roll, pitch, yaw]`` is the platform frame's origin and orientation in the base
frame, with ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``. Every public function is batched over leading
dimensions, takes and returns torch tensors and is differentiable; the stacked helpers of the hot
path also run on NumPy arrays (:mod:`hcdrnn.plant.ops`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from hcdrnn.errors import WorkspaceError
from hcdrnn.plant.ops import ops_of
from hcdrnn.plant.params import PlantBatch, PlantTensors, StewartParams

# Pitch is kept this far (rad) from ±90°, where the ZYX Euler-rate map is singular.
PITCH_LIMIT = 1.4
# Condition number of the leg Jacobian above which a pose counts as near-singular.
MAX_CONDITION = 1e6


def cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Cross product over the last dimension (broadcasting)."""
    u0, u1, u2 = u.unbind(-1)
    v0, v1, v2 = v.unbind(-1)
    return torch.stack((u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0), dim=-1)


def rotation_matrix(euler: torch.Tensor) -> torch.Tensor:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` from ``euler = [roll, pitch, yaw]``; (..., 3) -> (..., 3, 3)."""
    cr, cp, cy = torch.cos(euler).unbind(-1)
    sr, sp, sy = torch.sin(euler).unbind(-1)
    rows = (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def euler_rate_matrix(euler: torch.Tensor) -> torch.Tensor:
    """``E`` with angular velocity ``ω = E(η) η̇`` in the base frame; (..., 3) -> (..., 3, 3)."""
    _, pitch, yaw = euler.unbind(-1)
    cp, sp, cy, sy = torch.cos(pitch), torch.sin(pitch), torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(cp), torch.ones_like(cp)
    rows = ((cy * cp, -sy, zero), (sy * cp, cy, zero), (-sp, zero, one))
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


# ---------------------------------------------------------------- stacked form (the hot path)
# On the CPU, PyTorch is slow at reductions over a trailing dimension of size 3 and at broadcasting
# along the innermost dimension. The dynamics therefore work "batch-last" on vector fields stacked
# component first: tensors (3, N, B) with N = 1 for the platform and N = 6 for the legs. Every
# helper evaluates the same expression, in the same order, as the formula on separate components,
# so the results are the same to the bit; a reduction over the legs is ``sum(1)`` of (3, 6, B),
# which adds in the order of ``sum(0)`` of each (6, B) component.


# Up to this batch, ``_cross`` gathers whole operands (4 array calls, for dispatch-bound batches); above
# it, it works per component (12 calls, but fewer passes over memory).
_GATHERED_CROSS_MAX_BATCH = 512
# Component i of u × v is u_{i+1} v_{i+2} − u_{i+2} v_{i+1} (indices mod 3): the factors of both
# products of all three components, gathered along the first dimension.
_CROSS_U, _CROSS_V = (1, 2, 0, 2, 0, 1), (2, 0, 1, 1, 2, 0)


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``u × v`` of (3, ...) vector fields (broadcasting)."""
    xp = ops_of(u)
    if max(u.shape[-1], v.shape[-1]) <= _GATHERED_CROSS_MAX_BATCH:
        products = xp.take(u, _CROSS_U) * xp.take(v, _CROSS_V)
        return products[:3] - products[3:]
    u0, u1, u2 = xp.unbind(u, 0)
    v0, v1, v2 = xp.unbind(v, 0)
    return xp.stack((u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0))


def _sum3(p: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """``(p_0 + p_1) + p_2`` along ``dim`` (size 3), dropping it."""
    a, b, c = ops_of(p).unbind(p, dim)
    return a + b + c


def _dot(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``u_0 v_0 + u_1 v_1 + u_2 v_2`` of (3, ...) vector fields; (...)."""
    return _sum3(u * v)


def _matvec(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``m v`` with ``m`` (3, 3, ...) indexed [i, j] and ``v`` (3, ...); (3, ...)."""
    return _sum3(m * v[None], 1)


def _matvec_t(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``mᵀ v`` with ``m`` (3, 3, ...) indexed [i, j] and ``v`` (3, ...); (3, ...)."""
    return _sum3(m * v[:, None])


# Kinematics and inverse dynamics of more poses than this run in blocks of this many (the last one
# takes the remainder), whose temporaries stay in the CPU's cache. Each pose is computed on its own,
# and the size is a multiple of torch's vector loops (16 doubles), so the poses that fall to the
# loops' scalar tails are those of the whole batch: the same bits (blocks of 8 or 24 poses would differ).
BLOCK_ROWS = 2048


def _blocks(rows: list[torch.Tensor], params: StewartParams | PlantBatch) -> list[list[torch.Tensor]]:
    """Batch-last rows (d, B) split into contiguous column blocks of ``BLOCK_ROWS``, the last one longer
    (one block, the rows themselves: for a :class:`PlantBatch`, whose parameters are per row, and
    under ``torch.compile``)."""
    batch = rows[0].shape[1]
    if batch <= BLOCK_ROWS or isinstance(params, PlantBatch) or torch.compiler.is_compiling():
        return [rows]
    bounds = [*range(0, batch - BLOCK_ROWS + 1, BLOCK_ROWS), batch]  # the last block takes the remainder
    return [[r[:, i:j].contiguous() for r in rows] for i, j in zip(bounds, bounds[1:])]


def _rows(x: torch.Tensor) -> torch.Tensor:
    """(..., d) -> (d, B), batch last and contiguous."""
    return x.reshape(-1, x.shape[-1]).T.contiguous()


def _unrows(x: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
    """(d, B) -> (..., d)."""
    return x.T.reshape(*batch_shape, x.shape[0])


class _Geometry(NamedTuple):
    """Leg geometry as stacked vector fields: the fast internal form of :class:`LegGeometry`."""

    R: torch.Tensor  # (3, 3, 1, B) indexed [i, j]
    points: torch.Tensor  # (3, 7, B): R b_1 … R b_6 and the COM offset R c
    s: torch.Tensor  # (3, 6, B) unit leg vectors
    length: torch.Tensor  # (6, B)
    inv_length: torch.Tensor  # (6, B)
    cos: torch.Tensor  # (3, B) cosines of roll, pitch, yaw
    sin: torch.Tensor  # (3, B) sines of roll, pitch, yaw

    @property
    def rb(self) -> torch.Tensor:
        """Platform joints relative to the platform origin, base frame (3, 6, B)."""
        return self.points[:, :6]

    @property
    def r(self) -> torch.Tensor:
        """The platform COM relative to its origin, base frame (3, 1, B)."""
        return self.points[:, 6:]


def _rotation_entries(cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """``R`` (3, 3, 1, B) from the cosines and sines (3, B) of roll, pitch and yaw."""
    xp = ops_of(cos)
    (cr, cp, cy), (sr, sp, sy) = xp.unbind(cos, 0), xp.unbind(sin, 0)
    cy_sp, sy_sp = cy * sp, sy * sp
    rows = (
        (cy * cp, cy_sp * sr - sy * cr, cy_sp * cr + sy * sr),
        (sy * cp, sy_sp * sr + cy * cr, sy_sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )
    return xp.stack([e for row in rows for e in row]).reshape(3, 3, 1, -1)


def _geometry(q: torch.Tensor, pt: PlantTensors) -> _Geometry:
    """Leg geometry of poses ``q`` given batch-last, (6, B)."""
    xp = ops_of(q)
    cos, sin = xp.cos(q[3:6]), xp.sin(q[3:6])
    R = _rotation_entries(cos, sin)
    points = _matvec(R, pt.joints)  # (3, 7, B)
    leg = q[0:3, None] + points[:, :6] - pt.a_cols
    length = xp.sqrt(_dot(leg, leg))
    inv = 1.0 / length
    return _Geometry(R, points, leg * inv, length, inv, cos, sin)


def _euler_map(geo: _Geometry, rates: torch.Tensor, yaw_pair: tuple) -> torch.Tensor:
    """``E(η) η̇`` (3, B) for Euler rates (3, B); ``yaw_pair`` from :func:`_yaw_pair`.

    ``E``'s first column (cos y cos p, sin y cos p, −sin p) is ``R``'s, shared with the geometry.
    """
    (_, u), d = yaw_pair, rates
    first = geo.R[:, 0, 0]
    return ops_of(d).cat((first[:2] * d[0] + u * d[1], first[2:] * d[0] + d[2:]))


def _yaw_pair(geo: _Geometry) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos y, sin y)`` and ``(−sin y, cos y)``, each (2, B): rows of ``E`` and ``Ė``, stacked."""
    cy, sy = geo.cos[2], geo.sin[2]
    xp = ops_of(cy)
    return xp.stack((cy, sy)), xp.stack((-sy, cy))


def _angular_rows(geo: _Geometry, qd: torch.Tensor, qdd: torch.Tensor | None = None):
    """Angular velocity ``ω = E η̇`` and acceleration ``α = E η̈ + Ė η̇`` (base frame) of batch-last poses
    (6, B), (3, B) each; without ``qdd``, ``α`` is ``Ė η̇``, the velocity-product part."""
    yaw_pair = _yaw_pair(geo)
    (w, u), cp, sp = yaw_pair, geo.cos[1], geo.sin[1]
    dr, dp, dy = qd[3:4], qd[4:5], qd[5:6]
    omega = _euler_map(geo, qd[3:], yaw_pair)
    edot = ops_of(qd).cat(((u * dy * cp - w * sp * dp) * dr - w * dy * dp, -cp * dp * dr))
    return omega, edot if qdd is None else _euler_map(geo, qdd[3:], yaw_pair) + edot


def _euler_accel_rows(geo: _Geometry, r: torch.Tensor) -> torch.Tensor:
    """``η̈`` (3, B) solving ``E(η) η̈ = r`` in closed form (valid away from pitch = ±90°), ``r = α − Ė η̇`` (3, B)."""
    xp = ops_of(r)
    w, u = _yaw_pair(geo)
    both = xp.stack((w, u)) * r[None, :2]  # (2, 2, B)
    roll_pitch = both[:, 0] + both[:, 1]
    roll = roll_pitch[:1] / geo.cos[1]
    return xp.cat((roll, roll_pitch[1:], r[2:] + geo.sin[1] * roll))


def _twist_jacobian(geo: _Geometry) -> torch.Tensor:
    """``J_x`` (B, 6, 6): row i is ``[s_iᵀ, (R b_i × s_i)ᵀ]``."""
    xp = ops_of(geo.s)
    return xp.permute(xp.cat((geo.s, _cross(geo.rb, geo.s))), 2, 1, 0)


def _rotation(geo: _Geometry) -> torch.Tensor:
    """The rotation matrices (B, 3, 3) from the stacked form."""
    return geo.R.reshape(9, -1).T.reshape(-1, 3, 3)


class LegGeometry(NamedTuple):
    """Leg vectors of a batch of poses."""

    R: torch.Tensor  # (..., 3, 3) platform orientation
    rb: torch.Tensor  # (..., 6, 3) platform joints relative to the platform origin, base frame (R b_i)
    length: torch.Tensor  # (..., 6) leg lengths l_i
    unit: torch.Tensor  # (..., 6, 3) unit leg vectors s_i, base joint -> platform joint


def leg_geometry(q: torch.Tensor, pt: PlantTensors) -> LegGeometry:
    """Inverse kinematics with the intermediate quantities, as (..., 6, 3) tensors."""
    geo = _geometry(_rows(q), pt)
    shape = q.shape[:-1]
    vec = lambda v: v.permute(2, 1, 0).reshape(*shape, 6, 3)  # noqa: E731
    return LegGeometry(_rotation(geo).reshape(*shape, 3, 3), vec(geo.rb), _unrows(geo.length, shape), vec(geo.s))


def inverse_kinematics(q: torch.Tensor, params: StewartParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Leg lengths (..., 6) and unit leg vectors (..., 6, 3) of poses ``q`` (..., 6), in blocks of
    ``BLOCK_ROWS`` poses (the bits and the memory layout of one block)."""
    pt = params.tensors(q.dtype, q.device)
    blocks = _blocks([_rows(q)], params)
    if len(blocks) == 1:
        geo = leg_geometry(q, pt)
        return geo.length, geo.unit
    geos = [_geometry(rows, pt) for (rows,) in blocks]
    shape = q.shape[:-1]
    unit = torch.cat([geo.s for geo in geos], 2).permute(2, 1, 0).reshape(*shape, 6, 3)
    return _unrows(torch.cat([geo.length for geo in geos], 1), shape), unit


def twist_jacobian(geo: LegGeometry) -> torch.Tensor:
    """``J_x`` (..., 6, 6) with ``l̇ = J_x [ṗ; ω]``: row i is ``[s_iᵀ, (R b_i × s_i)ᵀ]``."""
    return torch.cat((geo.unit, cross(geo.rb, geo.unit)), dim=-1)


def leg_jacobian(q: torch.Tensor, params: StewartParams) -> torch.Tensor:
    """``J = ∂l/∂q`` (..., 6, 6) in pose coordinates, so ``l̇ = J q̇`` and leg forces map as ``Jᵀ F``."""
    jx = _twist_jacobian(_geometry(_rows(q), params.tensors(q.dtype, q.device))).reshape(*q.shape[:-1], 6, 6)
    e = euler_rate_matrix(q[..., 3:])
    return torch.cat((jx[..., :3], jx[..., 3:] @ e), dim=-1)


def _index_of(flat_index: int, batch_shape: torch.Size) -> tuple[int, ...]:
    idx = []
    for size in reversed(batch_shape):
        idx.append(flat_index % size)
        flat_index //= size
    return tuple(reversed(idx))


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise :class:`WorkspaceError` naming the first sample of ``x`` (..., d) that is NaN or inf."""
    bad = ~torch.isfinite(x).all(-1)
    if bool(bad.any()):
        where = _index_of(int(bad.flatten().nonzero()[0]), bad.shape)
        raise WorkspaceError(f"{name} is not finite at sample {where}")


def check_legs(length: torch.Tensor, params: StewartParams) -> None:
    """Raise :class:`WorkspaceError` naming the first (sample, leg) outside the length limits."""
    lo, hi = params.leg_length_min, params.leg_length_max
    bad = torch.zeros_like(length, dtype=torch.bool)
    if lo is not None:
        bad |= length < lo
    if hi is not None:
        bad |= length > hi
    bad |= ~torch.isfinite(length)
    if bool(bad.any()):
        flat = int(bad.flatten().nonzero()[0])
        where = _index_of(flat, bad.shape)
        sample, leg = where[:-1], where[-1]
        value = float(length.flatten()[flat])
        raise WorkspaceError(
            f"leg {leg + 1} at sample {sample} has length {value:.4g} m, outside its limits [{lo}, {hi}] m"
        )


def check_workspace(q: torch.Tensor, params: StewartParams, max_condition: float = MAX_CONDITION) -> None:
    """Raise :class:`WorkspaceError` if any pose in ``q`` (..., 6) is outside the workspace.

    Checks, in order: finite values, pitch within ±``PITCH_LIMIT``, leg lengths within their limits,
    and a leg Jacobian whose condition number stays below ``max_condition``.
    """
    check_finite(q, "pose")
    pitch = q[..., 4]
    bad = pitch.abs() > PITCH_LIMIT
    if bool(bad.any()):
        where = _index_of(int(bad.flatten().nonzero()[0]), bad.shape)
        raise WorkspaceError(f"pitch at sample {where} is beyond ±{PITCH_LIMIT} rad (Euler singularity at ±π/2)")
    geo = _geometry(_rows(q), params.tensors(q.dtype, q.device))
    check_legs(_unrows(geo.length, q.shape[:-1]), params)
    check_conditioning(_twist_jacobian(geo).reshape(*q.shape[:-1], 6, 6), max_condition)


def check_conditioning(jx: torch.Tensor, max_condition: float = MAX_CONDITION) -> None:
    """Raise :class:`WorkspaceError` naming the first sample whose leg Jacobian is near-singular."""
    with torch.no_grad():
        cond = _condition_numbers(jx.reshape(-1, 6, 6), max_condition).reshape(jx.shape[:-2])
    bad = ~(cond < max_condition)
    if bool(bad.any()):
        flat = int(bad.flatten().nonzero()[0])
        raise WorkspaceError(
            f"leg Jacobian is near-singular at sample {_index_of(flat, bad.shape)}: "
            f"condition number {float(cond.flatten()[flat]):.3g} ≥ {max_condition:.3g}"
        )


def _condition_numbers(jx: torch.Tensor, max_condition: float) -> torch.Tensor:
    """2-norm condition numbers of ``jx`` (B, 6, 6), or a bound below ``max_condition`` / 2 where one
    holds: ``cond₂ ≤ ‖J‖_F ‖J⁻¹‖_F`` costs an LU instead of an SVD, which only the others get."""
    j64 = jx.to(torch.float64)
    inv, info = torch.linalg.inv_ex(j64)
    bound = torch.linalg.matrix_norm(j64) * torch.linalg.matrix_norm(inv)
    exact = ~((info == 0) & (bound < max_condition / 2))
    if bool(exact.any()):
        bound[exact] = torch.linalg.cond(jx[exact]).to(torch.float64)
    return bound.to(jx.dtype)
