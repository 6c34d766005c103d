"""The dynamics' rows on NumPy arrays: the forward and inverse dynamics of batch-last poses, the same
numbers as :mod:`hcdrnn.plant.dynamics` computes on torch tensors, arranged for NumPy.

A dynamics call that needs no autograd, on at most ``ops.NUMPY_MAX_BATCH`` poses, runs on NumPy views
of its tensors (:mod:`hcdrnn.plant.ops`). At such batches a call is bound by its number of array
operations, and an operation costs about twice as much when NumPy has to take its general iterator:
when its operands differ in shape, or one is a strided view. The functions here evaluate the stacked
dynamics' expressions, every element by the same operations in the same order (the same bits;
``tests/test_plant.py``), in fewer and cheaper array operations:

- the cross products of several vector fields with one (or pairwise) are one gather and one multiply,
  the results laid out one after another (contiguous), not interleaved (:func:`_cross`);
- the Euler-angle maps run on rows (B,), operands of one shape;
- the 3 × 3 products sum contiguous partial products;
- a forward evaluation sums the wrench's and the mass matrix's leg terms in one call.

Torch keeps the stacked form, with fewer kernels, and an autograd graph (so gradients) as it was.
What rounds as its implementation chooses is computed by torch here too (:mod:`hcdrnn.plant.ops`);
the 3 × 3 product ``R I`` is summed in the order of the batched product torch computes it with
(``tests/test_plant.py``).
"""

from __future__ import annotations

import numpy as np
import torch

from hcdrnn.plant.kinematics import _Geometry
from hcdrnn.plant.ops import NUMPY
from hcdrnn.plant.params import PlantTensors

# Component i of u × v is u_{i+1} v_{i+2} − u_{i+2} v_{i+1} (indices mod 3).
_CROSS_U, _CROSS_V = (1, 2, 0, 2, 0, 1), (2, 0, 1, 1, 2, 0)
_GATHERS: dict = {}


def _cross(u: np.ndarray, v: np.ndarray, nu: int = 1, nv: int = 1, out: np.ndarray | None = None) -> np.ndarray:
    """``u_k × v_k`` of ``u`` (3·nu, ...) and ``v`` (3·nv, ...) holding ``nu`` and ``nv`` vector fields one
    after another (a single field pairs with each of the other's): (3·n, ...), pair ``k`` in rows 3k … 3k + 2
    (written into ``out`` if given)."""
    key = (nu, nv)
    if key not in _GATHERS:
        n = max(nu, nv)
        pick = lambda order, count: np.array([(k if count > 1 else 0) * 3 + order[h * 3 + c]  # noqa: E731
                                              for h in range(2) for k in range(n) for c in range(3)])
        _GATHERS[key] = pick(_CROSS_U, nu), pick(_CROSS_V, nv), 3 * n
    iu, iv, n = _GATHERS[key]
    products = u.take(iu, 0) * v.take(iv, 0)
    return np.subtract(products[:n], products[n:], out=out)


def _sum3(p: np.ndarray) -> np.ndarray:
    """``(p_0 + p_1) + p_2`` over the first dimension (size 3)."""
    return p[0] + p[1] + p[2]


def _matvec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``m v`` with ``m`` (3, 3, ...) indexed [i, j] and ``v`` (3, ...): the partial products laid out [j, i]."""
    return _sum3(np.multiply(m.swapaxes(0, 1), v[:, None], order="C"))


def _leg_sums(terms: np.ndarray) -> np.ndarray:
    """``terms`` (n, 6, B) summed over the legs (n, B), by torch (its order, as the stacked dynamics)."""
    return torch.from_numpy(terms).sum(1).numpy()


def motion(geo: _Geometry, qd: np.ndarray, qdd: np.ndarray | None = None):
    """Velocity (3, 1, B), angular velocity and acceleration (6, 1, B, one after the other) and linear
    acceleration (3, 1, B) of the platform from batch-last rates (6, B), as
    :func:`~hcdrnn.plant.dynamics._platform_motion`; the linear acceleration is None without ``qdd``
    (zero; the angular one then is ``Ė η̇``)."""
    rates = np.empty((6, 1, qd.shape[1]), qd.dtype)
    omega, alpha = rates[:3, 0], rates[3:, 0]
    _euler_map(geo, qd[3:], omega)
    if qdd is None:
        _euler_rate_product(geo, qd, alpha)
        return qd[:3, None], rates, None
    _euler_map(geo, qdd[3:], alpha)
    alpha += _euler_rate_product(geo, qd, np.empty_like(alpha))
    return qd[:3, None], rates, qdd[:3, None]


def _euler_rate_product(geo: _Geometry, qd: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``Ė η̇`` (3, B) for batch-last rates (6, B), written into ``out`` (3, B)."""
    cp, sp, cy, sy = geo.cos[1], geo.sin[1], geo.cos[2], geo.sin[2]
    dr, dp, dy = qd[3], qd[4], qd[5]
    cy_dy, sy_dy = cy * dy, sy * dy
    # The stacked rows of Ė hold −sin y: (−sin y) dy is −(sin y dy) to the bit.
    np.subtract(((-sy_dy) * cp - cy * sp * dp) * dr, cy_dy * dp, out=out[0])
    np.subtract((cy_dy * cp - sy * sp * dp) * dr, sy_dy * dp, out=out[1])
    np.multiply(-cp * dp, dr, out=out[2])
    return out


def _euler_map(geo: _Geometry, rates: np.ndarray, out: np.ndarray) -> None:
    """``E(η) η̇`` for Euler rates (3, B), written into ``out`` (3, B); ``E``'s first column is ``R``'s,
    and its stacked rows hold −sin y: x + (−a) b is x − a b to the bit."""
    (r00, r10, r20), (dr, dp, dy), cy, sy = geo.R[:, 0, 0], rates, geo.cos[2], geo.sin[2]
    np.subtract(r00 * dr, sy * dp, out=out[0])
    np.add(r10 * dr, cy * dp, out=out[1])
    np.add(r20 * dr, dy, out=out[2])


def euler_accel(geo: _Geometry, r: np.ndarray, out: np.ndarray) -> None:
    """``η̈`` solving ``E(η) η̈ = r`` (3, B) (:func:`~hcdrnn.plant.kinematics._euler_accel_rows`), written
    into ``out`` (3, B)."""
    (r0, r1, r2), cp, sp, cy, sy = r, geo.cos[1], geo.sin[1], geo.cos[2], geo.sin[2]
    np.divide(cy * r0 + sy * r1, cp, out=out[0])
    np.subtract(cy * r1, sy * r0, out=out[1])  # −sy r0 + cy r1 to the bit
    np.add(r2, sp * out[0], out=out[2])


def wrench(geo: _Geometry, pt: PlantTensors, v, omega_alpha, acc, legs_too: np.ndarray | None = None):
    """The inertia-and-gravity wrench ``W`` (6, B) (:func:`~hcdrnn.plant.dynamics._wrench`), from
    :func:`motion`'s velocities and accelerations (``acc`` None: zero).

    ``legs_too`` (n, 6, B), if given, are more leg terms summed over the legs with the wrench's own:
    returns ``(W, their sums (n, B))``.
    """
    g, points, R, omega = pt.g_col, geo.points, geo.R, omega_alpha[:3]
    both = _cross(omega_alpha, points, 2)  # ω × points, α × points (6, 7, B)
    omega_x_points = both[:3]
    # With no linear acceleration, (0 + 0.0) + x is x + 0.0 to the bit.
    a_points = (both[3:] + 0.0 if acc is None else acc + 0.0 + both[3:]) + _cross(omega, omega_x_points)
    # Platform: force at the COM; moment about the COM from body-frame inertia, moved to the origin.
    force = pt.m * (a_points[:, 6:] - g)
    columns = omega_alpha.reshape(2, 3, -1).swapaxes(0, 1)  # (3, 2, B): ω, α
    body = _sum3(np.multiply(R, columns[:, None], order="C"))  # Rᵀ ω, Rᵀ α (3, 2, B)
    i_body = _matvec(pt.inertia_cols, body)
    gyro_lever = _cross(np.concatenate((body[:, :1], points[:, 6:])), np.concatenate((i_body[:, :1], force)), 2, 2)
    n_body = i_body[:, 1:] + 0.0 + gyro_lever[:3]
    moment = _matvec(R, n_body) + 0.0 + gyro_lever[3:]
    # Legs: platform-joint motion, the leg's angular motion, then both parts' COM accelerations.
    s, inv_l = geo.s, geo.inv_length
    v_joint = v + 0.0 + omega_x_points[:, :6]
    a_joint = a_points[:, :6]
    rate = _sum3(s * v_joint)
    s_x = _cross(s, np.concatenate((v_joint, a_joint)), 1, 2)  # s × v_joint, s × a_joint
    w_leg = s_x[:3] * inv_l
    alpha_leg = (s_x[3:] - 2.0 * rate * w_leg) * inv_l
    w2 = _sum3(w_leg * w_leg)
    x_s = _cross(np.concatenate((alpha_leg, alpha_leg * (pt.it * inv_l))), s, 2)  # α_leg × s, the spin
    tangential = x_s[:3] - w2 * s
    f1 = pt.m1 * (pt.e1 * tangential - g)
    f2 = pt.m2 * (a_joint - pt.e2 * tangential - g)
    k1, k2 = pt.e1 * inv_l, pt.e2 * inv_l
    radial = k1 * f1 - k2 * f2
    along = _sum3(s * radial)
    f_joint = f2 + radial - along * s + x_s[3:]
    parts = (f_joint, _cross(points[:, :6], f_joint))
    legs = _leg_sums(np.concatenate(parts if legs_too is None else (*parts, legs_too)))
    w = np.concatenate((force, moment))[:, 0] + legs[:6]
    return w if legs_too is None else (w, legs[6:])


_EYE = np.eye(3, dtype=bool)[:, :, None]
# M_x (6 × 6, row-major) as rows of (+0, −0, s0, s1_0, s1_1, s1_2, −s1_0, −s1_1, −s1_2, B_00 … B_22):
# [[s0 I, −[s1]×], [[s1]×, B]] ([s1]× as the stacked form's take of (0, s1, −s1), negated).
_MASS_ROWS = np.array((2, 0, 0, 1, 5, 7,  0, 2, 0, 8, 1, 3,  0, 0, 2, 4, 6, 1,
                       0, 8, 4, 9, 10, 11,  5, 0, 6, 12, 13, 14,  7, 3, 0, 15, 16, 17))
_COEFFICIENTS: dict = {}


def _beta_coefficients(pt: PlantTensors, dtype) -> tuple[np.ndarray, np.ndarray]:
    """``(e1, e2, 1)`` and ``(m1, m2, it)`` as (3, 1, 1) arrays of ``dtype`` (cached)."""
    key = (pt.e1, pt.e2, pt.m1, pt.m2, pt.it, dtype)
    if key not in _COEFFICIENTS:
        _COEFFICIENTS[key] = (np.array((pt.e1, pt.e2, 1.0), dtype).reshape(3, 1, 1),
                              np.array((pt.m1, pt.m2, pt.it), dtype).reshape(3, 1, 1))
    return _COEFFICIENTS[key]


def mass_terms(geo: _Geometry, pt: PlantTensors) -> tuple[np.ndarray, np.ndarray]:
    """``β`` (6, B) and the leg terms (13, 6, B) whose sums over the legs :func:`task_mass_matrix` takes
    (:func:`~hcdrnn.plant.dynamics._task_mass_matrix`)."""
    lever, mass = _beta_coefficients(pt, geo.inv_length.dtype)
    k = lever * geo.inv_length  # k1, k2, 1/l (3, 6, B)
    kk = k**2
    kk[1] -= 2.0 * k[1]  # k2² − 2 k2
    weighted = mass * kk
    beta = weighted[0] + weighted[1] + weighted[2]  # m1 k1² + m2 (k2² − 2 k2) + it / l²
    rb = geo.points[:, :6]
    alpha = pt.m2 + beta
    arb = alpha * rb  # (3, 6, B)
    return beta, np.concatenate((alpha[None], arb, (arb[:, None] * rb[None]).reshape(9, 6, -1)))


def task_mass_matrix(geo: _Geometry, pt: PlantTensors, jcols: np.ndarray, beta: np.ndarray,
                     legs: np.ndarray) -> np.ndarray:
    """``M_x`` (B, 6, 6) from :func:`mass_terms`' ``β`` and leg sums ``legs`` (13, B)."""
    r, R = geo.points[:, 6], geo.R  # (3, B)
    s0 = legs[:1] + pt.m  # (1, B)
    s1 = legs[1:4] + pt.m * r  # (3, B)
    rr = legs[4:].reshape(3, 3, -1) + pt.m * r[:, None] * r[None]  # (3, 3, B)
    trace = rr[0, 0] + rr[1, 1] + rr[2, 2]
    # R I (3, 3, B) [i, k]: the partial products R_ij I_jk laid out [j, i, k], added from 0 (torch's
    # batched product of the (B, 3, 3) form, at these sizes).
    partial = np.multiply(R.swapaxes(0, 1), pt.inertia_cols.reshape(3, 1, 3, -1), order="C")
    r_i = partial[0] + 0.0
    r_i += partial[1]
    r_i += partial[2]
    rir = NUMPY.sum_in_order(r_i[:, None] * R[None, :, :, 0], 2)  # R I Rᵀ
    br = np.where(_EYE, trace, 0.0) - rr + rir
    zeros = np.zeros((2, s0.shape[1]), s0.dtype)
    zeros[1] = -0.0
    mx = np.concatenate((zeros, s0, s1, -s1, br.reshape(9, -1))).take(_MASS_ROWS, 0).reshape(6, 6, -1)
    # Σ_legs (β J_x)ᵢ (J_x)ⱼ, its partial products laid out [leg, i, j]
    partial = np.multiply((jcols * beta).swapaxes(0, 1)[:, :, None], jcols.swapaxes(0, 1)[:, None], order="C")
    return (mx - NUMPY.sum_in_order(partial, 0)).transpose(2, 0, 1)


# R (row-major) from cos, sin of (roll, pitch, yaw) and cos y sin p, sin y sin p, as rows
# (c_r, c_p, c_y, s_r, s_p, s_y, c_y s_p, s_y s_p): the products of the stacked form's entries,
# then its sums, differences and −sin p (the stacked form's _rotation_entries, to the bit).
_ROTATION_FACTORS = np.array((2, 5, 1, 1, 6, 7, 6, 7, 5, 2, 5, 2)), np.array((1, 1, 3, 0, 0, 3, 3, 0, 3, 0, 0, 3))
_ROTATION_ROWS = np.array((0, 6, 4, 1, 5, 7, 8, 2, 3))


def posed(q: np.ndarray, pt: PlantTensors) -> tuple[_Geometry, np.ndarray]:
    """The leg geometry of batch-last poses ``q`` (6, B) and ``J_x`` stacked (6, 6, B)
    (:func:`~hcdrnn.plant.dynamics._posed`)."""
    cos, sin = NUMPY.cos(q[3:6]), NUMPY.sin(q[3:6])
    trig = np.concatenate((cos, sin))
    factors = np.concatenate((trig, trig[2::3] * trig[4]))  # … c_y s_p, s_y s_p
    products = factors.take(_ROTATION_FACTORS[0], 0) * factors.take(_ROTATION_FACTORS[1], 0)
    # c_y c_p, s_y c_p, c_p s_r, c_p c_r; c_y s_p c_r + s_y s_r, s_y s_p s_r + c_y c_r; c_y s_p s_r − s_y c_r,
    # s_y s_p c_r − c_y s_r; −s_p
    entries = np.concatenate((products[:4], products[4:6] + products[8:10], products[6:8] - products[10:],
                              -trig[4:5]))
    R = entries.take(_ROTATION_ROWS, 0).reshape(3, 3, 1, -1)
    points = _matvec(R, pt.joints)  # (3, 7, B)
    leg = q[0:3, None] + points[:, :6] - pt.a_cols
    length = NUMPY.sqrt(_sum3(leg * leg))
    inv = 1.0 / length
    jcols = np.empty((6, *leg.shape[1:]), leg.dtype)
    s = np.multiply(leg, inv, out=jcols[:3])
    _cross(points[:, :6], s, out=jcols[3:])
    return _Geometry(R, points, s, length, inv, cos, sin), jcols


def forward_rows(posed: tuple, qd: np.ndarray, load: np.ndarray, pt: PlantTensors) -> np.ndarray:
    """Pose acceleration (6, B) (:func:`~hcdrnn.plant.dynamics._forward_rows`)."""
    geo, jcols = posed
    beta, terms = mass_terms(geo, pt)
    w0, legs = wrench(geo, pt, *motion(geo, qd), legs_too=terms)
    rhs = NUMPY.sum_in_order(jcols * load[None], 1) - w0
    acc = NUMPY.solve(task_mass_matrix(geo, pt, jcols, beta, legs), rhs.T)
    out = np.empty_like(rhs)
    out[:3] = acc[:, :3].T
    euler_accel(geo, acc[:, 3:].T, out[3:])
    return out


def inverse_rows(posed: tuple, qd: np.ndarray, qdd: np.ndarray, pt: PlantTensors) -> np.ndarray:
    """Leg forces (B, 6) (:func:`~hcdrnn.plant.dynamics._inverse_rows`)."""
    geo, jcols = posed
    return NUMPY.solve(jcols.transpose(2, 0, 1), wrench(geo, pt, *motion(geo, qd, qdd)).T)
