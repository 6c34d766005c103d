"""Fixed-step RK4 integration of the Stewart platform with zero-order-hold leg forces."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hcdrnn.errors import ConfigError, SimulationError
from hcdrnn.plant.dynamics import _backend_inputs, _batched, _forward_rows, _posed
from hcdrnn.plant.kinematics import _rows, check_legs, inverse_kinematics
from hcdrnn.plant.params import PlantBatch, PlantTensors, StewartParams
from hcdrnn.shapes import broadcast_shapes


def rk4_step(
    q: torch.Tensor,
    qd: torch.Tensor,
    forces: torch.Tensor,
    dt: float,
    params: StewartParams | PlantBatch,
    *,
    substeps: int = 1,
    disturbance: torch.Tensor | None = None,
    accel: torch.Tensor | None = None,
    stages: list | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advance ``(q, q̇)`` by ``dt`` with ``forces`` (..., 6) held constant, in ``substeps`` RK4 steps.

    ``accel``, if given, is ``forward_dynamics(q, qd, forces, params, disturbance)`` already computed
    by the caller: the first stage reuses it instead of evaluating it again (the same numbers).
    ``stages``, if given, gets the ``(q, q̇)`` of each of the ``4·substeps`` stages appended in order
    (the points where the dynamics is evaluated, for sensitivities along the step).

    The step runs on batch-last rows (6, B) (:func:`rk4_rows`), on NumPy views where the dynamics
    would (the same bits: the stages combine elementwise).
    """
    total = forces if disturbance is None else forces + disturbance
    shape = broadcast_shapes(q.shape, qd.shape, total.shape)[:-1]
    given = (q, qd, total) if accel is None else (q, qd, total, accel)
    q, qd, load, *first, pt = _backend_inputs(params, *(_rows(x.expand(*shape, 6)) for x in given))
    record = None if stages is None else (lambda q_, qd_: stages.append((_batched(q_, shape), _batched(qd_, shape))))
    q, qd = rk4_rows(q, qd, load, dt, pt, substeps=substeps, accel=first[0] if first else None, record=record)
    return _batched(q, shape), _batched(qd, shape)


def rk4_rows(q, qd, load, dt: float, pt: PlantTensors, *, substeps: int = 1, accel=None, record=None):
    """:func:`rk4_step` on batch-last rows (6, B): tensors, or NumPy arrays with the plant's
    :meth:`~hcdrnn.plant.params.StewartParams.arrays` as ``pt``; ``accel`` the rows of the first
    stage's acceleration, if known; ``record(q, q̇)`` called at each stage. Returns ``(q, q̇)`` rows."""
    h = dt / substeps

    def f(q_, qd_, known=None):
        if record is not None:
            record(q_, qd_)
        return qd_, _forward_rows(_posed(q_, pt), qd_, load, pt) if known is None else known

    for i in range(substeps):
        k1q, k1v = f(q, qd, accel if i == 0 else None)
        k2q, k2v = f(q + 0.5 * h * k1q, qd + 0.5 * h * k1v)
        k3q, k3v = f(q + 0.5 * h * k2q, qd + 0.5 * h * k2v)
        k4q, k4v = f(q + h * k3q, qd + h * k3v)
        q = q + (h / 6.0) * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + (h / 6.0) * (k1v + 2 * k2v + 2 * k3v + k4v)
    return q, qd


@dataclass
class Trace:
    """A simulated run: states at the sample instants ``t_0 … t_N`` and the forces applied between them."""

    pose: torch.Tensor  # (..., N + 1, 6)
    pose_dot: torch.Tensor  # (..., N + 1, 6)
    forces: torch.Tensor  # (..., N, 6) held over [t_k, t_k+1)


def check_dt(dt: float) -> float:
    """Validate a sampling interval; return it as a float."""
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0 or dt != dt or dt == float("inf"):
        raise ConfigError(f"dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)


def check_state(q: torch.Tensor, qd: torch.Tensor, params: StewartParams, step: int) -> None:
    """Raise :class:`SimulationError` if a state is non-finite or a leg left its length limits."""
    finite = torch.isfinite(q).all(-1) & torch.isfinite(qd).all(-1)
    if not bool(finite.all()):
        sample = tuple(int(i) for i in (~finite).nonzero()[0])
        raise SimulationError(f"simulation diverged (non-finite state) at step {step}, sample {sample}")
    try:
        check_legs(inverse_kinematics(q, params)[0], params)
    except Exception as exc:  # re-raise as a simulation error, keeping the message
        raise SimulationError(f"at step {step}: {exc}") from exc


def _state_faults(q: torch.Tensor, qd: torch.Tensor, params: StewartParams | PlantBatch):
    """``(finite (...), legs_bad (..., 6), length (..., 6))`` of states ``q``, ``qd`` (..., 6): the
    checks of :func:`check_state`, vectorised (non-finite rows measured at the zero pose)."""
    finite = torch.isfinite(q).all(-1) & torch.isfinite(qd).all(-1)
    length = inverse_kinematics(torch.where(finite[..., None], q, torch.zeros((), dtype=q.dtype)), params)[0]
    legs_bad = ~torch.isfinite(length)
    if params.leg_length_min is not None:
        legs_bad |= length < params.leg_length_min
    if params.leg_length_max is not None:
        legs_bad |= length > params.leg_length_max
    return finite, legs_bad, length


def first_failed_step(q: torch.Tensor, qd: torch.Tensor, params: StewartParams) -> int | None:
    """The first sample ``k`` of the states ``q``, ``qd`` (B, T, 6) that :func:`check_state` would
    reject in any row (None: all pass); one vectorised check instead of one per step."""
    finite, legs_bad, _ = _state_faults(q, qd, params)
    bad = (~finite | legs_bad.any(-1)).any(0)  # (T,)
    return int(bad.nonzero()[0]) if bool(bad.any()) else None


def failed_rows(q: torch.Tensor, qd: torch.Tensor, params: StewartParams | PlantBatch) -> dict[int, str]:
    """Rows of the states ``q``, ``qd`` (B, 6) that :func:`check_state` would reject, with the reason.

    ``{row: reason}``, empty when every row is finite with its legs inside their length limits (the
    per-row form of :func:`check_state`, for runs that carry on with the other rows).
    """
    finite, legs_bad, length = _state_faults(q, qd, params)
    lo, hi = params.leg_length_min, params.leg_length_max
    bad = ~finite | legs_bad.any(-1)
    if not bool(bad.any()):
        return {}
    out = {}
    for row in bad.nonzero()[:, 0].tolist():
        if not bool(finite[row]):
            out[row] = "simulation diverged (non-finite state)"
            continue
        leg = int(legs_bad[row].nonzero()[0])
        out[row] = f"leg {leg + 1} has length {float(length[row, leg]):.4g} m, outside its limits [{lo}, {hi}] m"
    return out


def simulate(
    q0: torch.Tensor,
    qd0: torch.Tensor,
    forces: torch.Tensor,
    dt: float,
    params: StewartParams,
    *,
    substeps: int = 2,
    disturbance: torch.Tensor | None = None,
    check: bool = True,
) -> Trace:
    """Open-loop simulation: replay ``forces`` (..., N, 6) from ``(q0, qd0)`` (..., 6).

    ``disturbance`` (..., N, 6), if given, adds external forces along the legs. The loop runs over
    time steps only; every step is batched over the leading dimensions.
    """
    dt = check_dt(dt)
    if forces.shape[-1] != 6 or forces.shape[:-2] != q0.shape[:-1]:
        raise ConfigError(f"forces must have shape (..., N, 6) matching q0 {tuple(q0.shape)}, got {tuple(forces.shape)}")
    q, qd = q0, qd0
    poses, rates = [q], [qd]
    for k in range(forces.shape[-2]):
        d = None if disturbance is None else disturbance[..., k, :]
        q, qd = rk4_step(q, qd, forces[..., k, :], dt, params, substeps=substeps, disturbance=d)
        if check:
            check_state(q, qd, params, k + 1)
        poses.append(q)
        rates.append(qd)
    return Trace(torch.stack(poses, -2), torch.stack(rates, -2), forces)
