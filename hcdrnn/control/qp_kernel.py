"""The box-and-rate QP of one Gauss–Newton step of the NMPC, compiled (numba).

One call solves, for each batch row, the model ``min ½δᵀHδ + g₀ᵀδ`` over ``lo ≤ C δ ≤ hi``, where the
decision variables are the ``n = H_u·6`` force increments of a plan ``U`` and ``C = [D; I]`` stacks the rate
rows (``(D δ)_i = δ_i − δ_{i−6}``, the change of a leg's force from one sample to the next) on the box rows:

1. the bounds ``lo ≤ 0 ≤ hi`` of ``C δ`` at ``U`` (the rates' room about ``D U − [u(t−1); 0]``, the box's
   about ``U``);
2. the free step ``−H⁻¹g₀`` (Cholesky), the answer where no limit of an optimised leg blocks it;
3. else Mehrotra's predictor–corrector interior point on ``G δ − h = s ≥ 0`` (the finite limits of the
   optimised legs) with multipliers ``z ≥ 0``, cold or warm-started from the last solve's ``(s, z)``; it
   names the limits whose multiplier exceeds its slack;
4. a range-space check of that set (:func:`check_set`): its minimiser, with one step of iterative
   refinement, must meet every other limit and have rightly signed multipliers (the KKT conditions, so
   the step is the unique minimiser); where it fails, up to ``corrections`` primal–dual updates of the set.

The structure of ``C`` (two nonzeros per rate row, one per box row) is used throughout: ``Gᵀ W G`` is
added to ``H`` entry by entry, ``C x`` and ``Cᵀ y`` are differences. All scratch memory is preallocated by
the caller (``workspace``), so a call allocates nothing. The NumPy active-set rounds of
:class:`hcdrnn.control.nmpc._NumpySolver` remain the fallback for rows whose set no check confirms
(status ``UNVERIFIED``), and the torch solver the reference the tests compare with.
"""

from __future__ import annotations

import numpy as np
from numba import njit

FREE, VERIFIED, UNVERIFIED, SINGULAR = 0, 1, 2, 3  # a row's status: how its step was found


def _jit(function):
    """``njit`` with an on-disk cache (compiled once per install) where numba finds a writable place for one,
    else compiled once per process."""
    try:
        return njit(cache=True, nogil=True, error_model="numpy")(function)
    except RuntimeError:  # numba: "no locator available" (a read-only install without a user cache)
        return njit(nogil=True, error_model="numpy")(function)


@_jit
def _cholesky(M, L):
    """The lower Cholesky factor of the symmetric ``M`` (its lower triangle is read) into ``L``; False where
    ``M`` is not numerically positive definite."""
    n = M.shape[0]
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, n):
            t = M[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return True


@_jit
def _cho_solve(L, b, out):
    """``out = (L Lᵀ)⁻¹ b`` (``out`` may be ``b``)."""
    n = L.shape[0]
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * out[k]
        out[i] = t / L[i, i]
    for i in range(n - 1, -1, -1):
        t = out[i]
        for k in range(i + 1, n):
            t -= L[k, i] * out[k]
        out[i] = t / L[i, i]


@_jit
def _c_times(x, out):
    """``out (2n) = C x``: the rate rows ``x_i − x_{i−6}`` (``x_i`` for the first sample), then the box rows."""
    n = x.shape[0]
    for i in range(n):
        out[i] = x[i] - x[i - 6] if i >= 6 else x[i]
        out[n + i] = x[i]


@_jit
def _ct_times(y, out):
    """``out (n) = Cᵀ y`` for ``y (2n)``."""
    n = out.shape[0]
    for i in range(n):
        t = y[i] + y[n + i]
        if i + 6 < n:
            t -= y[i + 6]
        out[i] = t


@_jit
def _matvec(H, x, out):
    """``out = H x``."""
    n = x.shape[0]
    for i in range(n):
        t = 0.0
        for j in range(n):
            t += H[i, j] * x[j]
        out[i] = t


@_jit
def _max_abs(x):
    m = 0.0
    for i in range(x.shape[0]):
        a = abs(x[i])
        if a > m:
            m = a
    return m


@_jit
def independent(state):
    """``state`` (2n; −1 at a lower bound, +1 at an upper one, 0 off) without the working rows that would make
    it linearly dependent, in place: on a leg, working rows form a graph on ``ground, 0 … H_u−1`` (rate row
    ``j`` joins ``j−1`` and ``j``, box row ``j`` the ground and ``j``); a box row is dropped where rate and box
    rows already tie its sample to the ground."""
    n = state.shape[0] // 2
    for leg in range(6):
        grounded = True
        for j in range(leg, n, 6):
            grounded = grounded and state[j] != 0
            if grounded:
                state[n + j] = 0
            grounded = grounded or state[n + j] != 0


@_jit
def independent_rows(states):
    """:func:`independent` on each row of ``states`` (B, 2n)."""
    for b in range(states.shape[0]):
        independent(states[b])


@_jit
def _step_bounds(U, u_prev, lower, upper, lo, hi):
    """``lo ≤ 0 ≤ hi`` (2n) of ``C δ`` at the plan ``U (n)``: the room of ``C U − [u(t−1); 0; 0]`` to the
    bounds ``lower``, ``upper`` (2n)."""
    n = U.shape[0]
    for i in range(2 * n):
        j = i - n if i >= n else i
        at = U[j]
        if i < 6:
            at -= u_prev[i]
        elif i < n:
            at -= U[i - 6]
        lo[i] = min(lower[i] - at, 0.0)
        hi[i] = max(upper[i] - at, 0.0)


@_jit
def _blocks(delta, lo, hi, use, rel, c):
    """Whether a limit of an optimised leg blocks the step ``delta`` from ``δ = 0``: ``C δ`` beyond
    ``[lo, hi]`` by more than the blocking tolerance (``c``: scratch, 2n)."""
    _c_times(delta, c)
    eps = rel * (1.0 + _max_abs(delta))
    for i in range(c.shape[0]):
        if use[i] and (c[i] < lo[i] or c[i] > hi[i]) and abs(c[i]) > eps:
            return True
    return False


@_jit
def _dual_residual(g0, rows, sign, z, c, rd):
    """``rd = g₀ − Gᵀz`` at ``δ = 0`` (``G``'s row ``i`` is ``sign_i`` times row ``rows_i`` of ``C``)."""
    c[:] = 0.0
    for i in range(rows.shape[0]):
        c[rows[i]] += sign[i] * z[i]
    _ct_times(c, rd)
    for j in range(rd.shape[0]):
        rd[j] = g0[j] - rd[j]


@_jit
def _direction(L, rows, sign, rd, rp, w, base, c, t, ds, dz):
    """The Newton step ``(ds, dz)`` of the interior point for the right-hand side ``base`` (``L``: the factor of
    ``H + Gᵀ W G``): ``dx = −(H + GᵀWG)⁻¹(rd + Gᵀ base)``, ``ds = G dx + rp``, ``dz = −(W G dx + base)``."""
    c[:] = 0.0
    for i in range(rows.shape[0]):
        c[rows[i]] += sign[i] * base[i]
    _ct_times(c, t)
    for j in range(t.shape[0]):
        t[j] = -rd[j] - t[j]
    _cho_solve(L, t, t)
    _c_times(t, c)
    for i in range(rows.shape[0]):
        gdx = sign[i] * c[rows[i]]
        ds[i] = gdx + rp[i]
        dz[i] = -(w[i] * gdx + base[i])


@_jit
def _length(v, d):
    """The longest step ``≤ 1`` along ``d`` that keeps ``v = (s, z) ≥ 0``."""
    a = 1.0
    for i in range(v.shape[0]):
        if d[i] < 0.0:
            a = min(a, v[i] / -d[i])
    return a


@_jit
def _newton_matrix(H, rows, w, K):
    """``K = H + Gᵀ W G`` (lower triangle): a rate row ``i`` adds ``w`` at ``(i, i)``, ``(i−6, i−6)`` and ``−w``
    at ``(i, i−6)``, a box row ``w`` at its diagonal."""
    n = H.shape[0]
    for i in range(n):
        for j in range(i + 1):
            K[i, j] = H[i, j]
    for q in range(rows.shape[0]):
        r = rows[q]
        if r >= n:
            K[r - n, r - n] += w[q]
        else:
            K[r, r] += w[q]
            if r >= 6:
                K[r - 6, r - 6] += w[q]
                K[r, r - 6] -= w[q]


@_jit
def _interior_point(H, g0, lo, hi, rows, sign, v, warm, floor, iterations, vecs, d, c, t, K, L):
    """Mehrotra's predictor–corrector on ``G δ − h = s ≥ 0``, ``z ≥ 0`` from ``δ = 0``; ``v = (s, z)`` (2k) in
    and out (the warm start where ``warm``). Cold, it starts from the affine step from ``s = z = 1``, shifted
    positive and balanced (Gertz and Wright's OOQP); warm, from the room at ``δ = 0`` and the last
    multipliers, each floored at ``floor`` of its scale. Steps 0.99 of the way to the boundary and scales the
    residuals by ``1 − α`` (the Newton equations are linear) until the duality gap is below ``1e−8`` of the
    model's scale and the bounds are met to ``1e−9``. Returns the number of Newton steps, −1 where a Newton
    matrix was not positive definite."""
    k = rows.shape[0]
    s, z, ds, dz = v[:k], v[k:], d[:k], d[k:]
    h, rp, w, base, rd = vecs[0, :k], vecs[1, :k], vecs[2, :k], vecs[3, :k], vecs[4, : g0.shape[0]]
    for i in range(k):
        h[i] = lo[rows[i]] if sign[i] > 0 else -hi[rows[i]]
    hmax = _max_abs(h)
    gap_tol = 1e-8 * (1.0 + _max_abs(g0) * (1.0 + hmax))
    bound_tol = 1e-9 * (1.0 + hmax)
    first = 0
    if warm:
        zmax = 0.0
        for i in range(k):
            zmax = max(zmax, z[i])
        for i in range(k):
            s[i] = max(-h[i], floor * (1.0 + hmax))
            z[i] = max(z[i], floor * zmax)
        first = 1
    else:
        for i in range(2 * k):
            v[i] = 1.0
    _dual_residual(g0, rows, sign, z, c, rd)
    for i in range(k):
        rp[i] = -s[i] - h[i]
    steps = 0
    for it in range(first, iterations):
        gap = 0.0
        for i in range(k):
            gap += s[i] * z[i]
        if it and gap <= gap_tol and _max_abs(rp) <= bound_tol:
            break
        for i in range(k):
            w[i] = z[i] / s[i]
            base[i] = z[i] + w[i] * rp[i]  # the affine predictor: target 0
        _newton_matrix(H, rows, w, K)
        if not _cholesky(K, L):
            return -1
        steps += 1
        _direction(L, rows, sign, rd, rp, w, base, c, t, ds, dz)
        if it == 0:  # the start: the affine step's slacks and multipliers, shifted positive and balanced
            ms, mz = np.inf, np.inf
            for i in range(k):
                s[i] += ds[i]
                z[i] += dz[i]
                ms, mz = min(ms, s[i]), min(mz, z[i])
            sz, ss, zs = 0.0, 0.0, 0.0
            for i in range(k):
                s[i] += max(-1.5 * ms, 0.0)
                z[i] += max(-1.5 * mz, 0.0)
                sz, ss, zs = sz + s[i] * z[i], ss + s[i], zs + z[i]
            for i in range(k):
                s[i] += 0.5 * sz / zs
                z[i] += 0.5 * sz / ss
            _dual_residual(g0, rows, sign, z, c, rd)
            for i in range(k):
                rp[i] = -s[i] - h[i]
            continue
        a = _length(v, d)
        trial = 0.0
        for i in range(k):
            trial += (s[i] + a * ds[i]) * (z[i] + a * dz[i])
        sigma_mu = (trial / max(gap, 1e-300)) ** 3 * gap / k
        for i in range(k):
            base[i] += (ds[i] * dz[i] - sigma_mu) / s[i]  # the centred corrector
        _direction(L, rows, sign, rd, rp, w, base, c, t, ds, dz)
        a = 0.99 * _length(v, d)
        for i in range(2 * k):
            v[i] += a * d[i]
        for j in range(rd.shape[0]):
            rd[j] *= 1.0 - a
        for i in range(k):
            rp[i] *= 1.0 - a
    return steps


@_jit
def _check(H, L, g0, free, lo, hi, state, use, rel, release_tol, delta, corrected, vecs, idx, F, M, LM):
    """The range-space check of the working set ``state`` (2n): its minimiser ``δ = δ_free − F_Wᵀλ``,
    ``F_W = C_W H⁻¹``, ``M_WW λ = C_W δ_free − b_W``, refined once on the residuals of ``H δ + C_Wᵀλ = −g₀``
    and ``C_W δ = b_W`` (``M`` squares the condition of the model), into ``delta``. True where ``δ`` meets
    every other limit (to the blocking tolerance) and every multiplier is rightly signed (``state·λ ≥ 0`` to
    the release tolerance); ``corrected``: the set without its wrongly signed limits and with the violated
    ones (one primal–dual active-set update), kept independent."""
    n = g0.shape[0]
    m = 2 * n
    cf, cx, lam, bw, r1 = vecs[0, :m], vecs[1, :m], vecs[2, :m], vecs[3, :m], vecs[4, :n]
    size = 0
    for i in range(m):
        if state[i] != 0:
            size += 1
    delta[:] = free
    lam[:] = 0.0
    if size:
        q = 0
        for i in range(m):
            if state[i] != 0:
                idx[q] = i
                bw[q] = lo[i] if state[i] < 0 else hi[i]
                q += 1
        Mw, Lw = M[:size, :size], LM[:size, :size]
        for a in range(size):  # F_W's rows H⁻¹ c_a and M_WW = F_W C_Wᵀ
            cx[:] = 0.0
            cx[idx[a]] = 1.0
            _ct_times(cx, F[a])
            _cho_solve(L, F[a], F[a])
            _c_times(F[a], cx)
            for b in range(size):
                Mw[a, b] = cx[idx[b]]
        if not _cholesky(Mw, Lw):
            corrected[:] = state
            return False
        _c_times(free, cf)
        rhs = vecs[5, :size]
        for a in range(size):
            rhs[a] = cf[idx[a]] - bw[a]
        _cho_solve(Lw, rhs, rhs)
        for a in range(size):
            for j in range(n):
                delta[j] -= rhs[a] * F[a, j]
        # refinement on the KKT residuals r1 = g₀ + Hδ + C_Wᵀλ, r2 = C_W δ − b_W
        cx[:] = 0.0
        for a in range(size):
            cx[idx[a]] = rhs[a]
        _ct_times(cx, r1)
        t = vecs[6, :n]
        _matvec(H, delta, t)
        for j in range(n):
            r1[j] += g0[j] + t[j]
        _c_times(delta, cx)
        dl = vecs[7, :size]
        for a in range(size):
            fr = 0.0
            for j in range(n):
                fr += F[a, j] * r1[j]
            dl[a] = cx[idx[a]] - bw[a] - fr
        _cho_solve(Lw, dl, dl)
        _cho_solve(L, r1, t)
        for j in range(n):
            delta[j] -= t[j]
        for a in range(size):
            for j in range(n):
                delta[j] -= dl[a] * F[a, j]
            lam[idx[a]] = rhs[a] + dl[a]
    _c_times(delta, cx)
    grad = vecs[6, :n]
    _matvec(H, delta, grad)
    for j in range(n):
        grad[j] += g0[j]
    eps = rel * (1.0 + _max_abs(delta))
    release = release_tol * (1.0 + _max_abs(grad))
    ok = True
    for i in range(m):
        corrected[i] = state[i]
        if state[i] == 0:
            if use[i] and (cx[i] > hi[i] + eps or cx[i] < lo[i] - eps):
                ok = False
                corrected[i] = -1 if cx[i] < lo[i] - eps else 1
        elif state[i] * lam[i] < -release:
            ok = False
            corrected[i] = 0
    if not ok:
        independent(corrected)
    return ok


@_jit
def _named_set(rows, sign, v, state):
    """The limits the interior point names active (multiplier above slack) as a working set (2n), independent."""
    k = rows.shape[0]
    state[:] = 0
    for i in range(k):
        if v[k + i] > v[i]:
            state[rows[i]] += -1 if sign[i] > 0 else 1
    independent(state)


@_jit
def box_rate_step(H, g0, U, u_prev, lower, upper, use, rows, sign, rel, release_tol, floor, iterations, corrections,
                  warm, warm_ok, delta, lo, hi, found, status, steps, vecs, idx, states, F, K, LK, L, M, LM):
    """The constrained minimiser ``delta (B, n)`` of each row's model (module doc), with its bounds ``lo``,
    ``hi`` (B, 2n), the interior point's named set ``found`` (B, 2n), ``status`` (B,: FREE, VERIFIED,
    UNVERIFIED, SINGULAR) and Newton ``steps`` (B,). ``warm (B, 2k)``, ``warm_ok (B,)``: each row's last
    ``(s, z)`` and whether it is one, in and out. The rest is scratch (``workspace``)."""
    batch, n = g0.shape
    k = rows.shape[0]
    v, d, c, t = vecs[10, : 2 * k], vecs[11, : 2 * k], vecs[12, : 2 * n], vecs[13, :n]
    state, corrected = states[0], states[1]
    for b in range(batch):
        steps[b] = 0
        _step_bounds(U[b], u_prev[b], lower, upper, lo[b], hi[b])
        if not _cholesky(H[b], L):
            status[b], warm_ok[b] = SINGULAR, False
            continue
        for j in range(n):
            delta[b, j] = -g0[b, j]
        _cho_solve(L, delta[b], delta[b])
        found[b, :] = 0
        if not _blocks(delta[b], lo[b], hi[b], use, rel, c):  # feasible: the constrained minimiser too
            status[b], warm_ok[b] = FREE, False
            continue
        v[:] = warm[b]
        count = _interior_point(H[b], g0[b], lo[b], hi[b], rows, sign, v, warm_ok[b], floor, iterations, vecs, d, c,
                                t, K, LK)
        if count < 0:
            status[b], warm_ok[b] = SINGULAR, False
            continue
        steps[b], warm[b], warm_ok[b] = count, v, True
        _named_set(rows, sign, v, state)
        found[b] = state
        free = vecs[14, :n]
        free[:] = delta[b]
        status[b] = UNVERIFIED
        for _ in range(1 + corrections):
            if _check(H[b], L, g0[b], free, lo[b], hi[b], state, use, rel, release_tol, delta[b], corrected, vecs, idx,
                      F, M, LM):
                status[b] = VERIFIED
                break
            state[:] = corrected
        if status[b] == UNVERIFIED:
            delta[b] = free


def workspace(batch: int, n: int, k: int, dtype) -> dict[str, np.ndarray]:
    """The scratch arrays of :func:`box_rate_step` for ``batch`` rows, ``n`` variables and ``k`` live limits."""
    width = max(2 * k, 2 * n)
    return {"vecs": np.zeros((15, width), dtype=dtype), "idx": np.zeros(2 * n, dtype=np.int64),
            "states": np.zeros((2, 2 * n), dtype=np.int64), "F": np.zeros((2 * n, n), dtype=dtype),
            "K": np.zeros((n, n), dtype=dtype), "LK": np.zeros((n, n), dtype=dtype), "L": np.zeros((n, n), dtype=dtype),
            "M": np.zeros((2 * n, 2 * n), dtype=dtype), "LM": np.zeros((2 * n, 2 * n), dtype=dtype)}


def outputs(batch: int, n: int, k: int, dtype) -> dict[str, np.ndarray]:
    """The output arrays of :func:`box_rate_step` (``warm``, ``warm_ok`` in and out) for ``batch`` rows, ``n``
    variables and ``k`` live limits; no warm start yet."""
    return {"warm": np.zeros((batch, 2 * k), dtype=dtype), "warm_ok": np.zeros(batch, dtype=bool),
            "delta": np.zeros((batch, n), dtype=dtype), "lo": np.zeros((batch, 2 * n), dtype=dtype),
            "hi": np.zeros((batch, 2 * n), dtype=dtype), "found": np.zeros((batch, 2 * n), dtype=np.int64),
            "status": np.zeros(batch, dtype=np.int64), "steps": np.zeros(batch, dtype=np.int64)}


def inequalities(live: np.ndarray, dtype) -> tuple[np.ndarray, np.ndarray]:
    """The interior point's ``G δ − h ≥ 0`` from the mask ``live`` (4n,) of the limits that can bind (the
    lower bounds of ``C δ``, then its upper ones): each one's row of ``C`` and sign (+1 lower, −1 upper)."""
    index, rows = np.flatnonzero(live), live.size // 2
    return index % rows, np.where(index < rows, 1.0, -1.0).astype(dtype)


def check_set(H, g0, lo, hi, state, use, rel: float, release_tol: float):
    """The range-space check (:func:`_check`) of one model's working set ``state`` (2n; −1 at a lower bound, +1
    at an upper one), for tests and diagnostics: ``(δ, ok, corrected set)``."""
    n = g0.shape[0]
    scratch = workspace(1, n, 2 * n, H.dtype)
    L = scratch["L"]
    if not _cholesky(H, L):
        raise np.linalg.LinAlgError("H is not positive definite")
    free = -g0.copy()
    _cho_solve(L, free, free)
    delta, corrected = np.zeros(n, dtype=H.dtype), np.zeros(2 * n, dtype=np.int64)
    ok = _check(H, L, g0, free, lo, hi, np.array(state, dtype=np.int64), use, rel, release_tol, delta, corrected,
                scratch["vecs"], scratch["idx"], scratch["F"], scratch["M"], scratch["LM"])
    return delta, ok, corrected


def warm_up(dtype=np.float64) -> None:
    """Load the compiled kernel for ``dtype`` (compiling and caching it, once per install, where no cache
    has it yet: about 13 s): one call on a trivial model of one sample (``H = I``, ``g₀ = 0``, unit limits)."""
    dtype = np.dtype(dtype)
    n, k = 6, 24  # one sample of six legs, its 4n limits
    rows, sign = inequalities(np.ones(4 * n, dtype=bool), dtype)  # every limit finite: k = 4n
    box_rate_step(np.eye(n, dtype=dtype)[None], np.zeros((1, n), dtype=dtype), np.zeros((1, n), dtype=dtype),
                  np.zeros((1, 6), dtype=dtype), -np.ones(2 * n, dtype=dtype), np.ones(2 * n, dtype=dtype),
                  np.ones(2 * n, dtype=bool), rows, sign, 1e-12, 1e-9, 0.03, 40, 2,  # (the solver's argument types)
                  **outputs(1, n, k, dtype), **workspace(1, n, k, dtype))
