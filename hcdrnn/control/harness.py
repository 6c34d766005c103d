"""Closed-loop simulation: any :class:`~hcdrnn.control.base.Controller` around the Stewart plant.

The plant runs at ``dt`` (the paper's t_s = 0.01 s) with zero-order-hold forces and RK4 substeps.
Options: measurement noise, disturbance pulses on any leg, and a plant whose parameters differ from
the nominal ones the controller was built for (parameter mismatch). Every option can also differ per
batch row (a :class:`~hcdrnn.plant.PlantBatch`, a :class:`PulseBatch`, per-row noise), and with
``mask_failures`` a row that leaves the workspace stops alone: many scenarios run as one batch
(:mod:`hcdrnn.experiments.monte_carlo`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from hcdrnn.control.base import Controller, Measurement, ReferenceWindow, StepInfo
from hcdrnn.errors import ConfigError, SimulationError
from hcdrnn.plant.params import PlantBatch, StewartParams
from hcdrnn.plant.simulate import check_dt, check_state, failed_rows, rk4_step
from hcdrnn.plant.trajectories import Trajectory


@dataclass(frozen=True)
class Pulse:
    """An external force ``amplitude`` (N) along leg ``leg`` (1-based) for ``start ≤ t < end``."""

    leg: int
    amplitude: float
    start: float
    end: float

    def __post_init__(self) -> None:
        if not 1 <= self.leg <= 6:
            raise ConfigError(f"disturbance leg must be 1..6, got {self.leg}")
        if not self.end > self.start:
            raise ConfigError(f"disturbance must end after it starts, got [{self.start}, {self.end})")


PAPER_DISTURBANCE = Pulse(leg=2, amplitude=0.4, start=1.0, end=1.4)  # §3.3, link 2 [J, docs/paper.md §6]


@dataclass(frozen=True)
class ClosedLoopConfig:
    """How the loop is run; the defaults are the paper's nominal case."""

    dt: float = 0.01
    substeps: int = 2
    noise_pose: float = 0.0  # std of additive Gaussian measurement noise on the pose (m, rad)
    noise_rate: float = 0.0  # std on the pose rate (m/s, rad/s)
    disturbances: tuple[Pulse, ...] = ()
    seed: int = 0  # for the measurement noise

    def __post_init__(self) -> None:
        check_dt(self.dt)
        if self.substeps < 1 or self.noise_pose < 0 or self.noise_rate < 0:
            raise ConfigError("substeps must be ≥ 1 and noise levels ≥ 0")


@dataclass
class ClosedLoopResult:
    """A closed-loop run: states at the sample instants and what the controller did."""

    t: torch.Tensor  # (N,)
    pose: torch.Tensor  # (B, N, 6) true poses
    pose_dot: torch.Tensor  # (B, N, 6)
    pose_ref: torch.Tensor  # (B, N, 6)
    forces: torch.Tensor  # (B, N, 6) applied over [t_k, t_k+1) (after saturation)
    requested: torch.Tensor  # (B, N, 6) what the controller returned
    violations: int  # force samples the controller returned outside the bounds (saturated here)
    infos: list[StepInfo] = field(default_factory=list)
    failure: str | None = None  # why the run stopped early (the plant left its workspace), if it did
    # Per-row mode (``mask_failures=True``): why and when each row left the workspace (None: it did
    # not); its samples from then on are NaN and ``valid`` is False there.
    row_failures: list[str | None] = field(default_factory=list)
    valid: torch.Tensor | None = None  # (B, N) bool: a real state of the row was recorded at that sample
    row_violations: torch.Tensor | None = None  # (B,) force samples outside the bounds, per row

    @property
    def error(self) -> torch.Tensor:
        """Tracking error ``R − Y`` (B, N, 6)."""
        return self.pose_ref - self.pose

    @property
    def failed(self) -> torch.Tensor:
        """(B,) bool: rows that left the workspace (per-row mode; otherwise all ``failure is not None``)."""
        if self.row_failures:
            return torch.tensor([r is not None for r in self.row_failures], dtype=torch.bool)
        return torch.full((self.pose.shape[0],), self.failure is not None, dtype=torch.bool)


class PulseBatch:
    """Disturbance pulses per batch row: row ``b`` gets the pulses ``rows[b]`` (any number, may be empty).

    Each pulse acts as in :class:`Pulse` (``amplitude`` N along its leg for ``start ≤ t < end``, held
    over the sample interval); the tensors are padded with zero-amplitude pulses.
    """

    def __init__(self, rows: Sequence[Sequence[Pulse]]) -> None:
        rows = [tuple(r) for r in rows]
        if not rows:
            raise ConfigError("PulseBatch needs at least one row")
        for r in rows:
            for p in r:
                if not isinstance(p, Pulse):
                    raise ConfigError(f"PulseBatch rows must hold Pulse objects, got {type(p).__name__}")
        width = max(1, max(len(r) for r in rows))
        pad = lambda r, f, z: [f(p) for p in r] + [z] * (width - len(r))  # noqa: E731
        self.rows = rows
        self.leg = torch.tensor([pad(r, lambda p: p.leg - 1, 0) for r in rows], dtype=torch.long)  # (B, P)
        self.amplitude = torch.tensor([pad(r, lambda p: float(p.amplitude), 0.0) for r in rows], dtype=torch.float64)
        self.start = torch.tensor([pad(r, lambda p: float(p.start), math.inf) for r in rows], dtype=torch.float64)
        self.end = torch.tensor([pad(r, lambda p: float(p.end), math.inf) for r in rows], dtype=torch.float64)
        self._first = float(self.start.min())
        self._last = float(self.end[torch.isfinite(self.start)].max()) if bool(torch.isfinite(self.start).any()) else -math.inf

    def __len__(self) -> int:
        return len(self.rows)

    def at(self, t: float, dtype: torch.dtype = torch.float64) -> torch.Tensor | None:
        """External leg forces (B, 6) at time ``t``, or None when no pulse of any row is active."""
        if not self._first <= t + 1e-12 < self._last:
            return None
        active = (self.start <= t + 1e-12) & (t + 1e-12 < self.end)
        if not bool(active.any()):
            return None
        d = torch.zeros(len(self.rows), 6, dtype=dtype)
        return d.scatter_add_(1, self.leg, torch.where(active, self.amplitude, 0.0).to(dtype))


def _reference_window(ref: Trajectory, k: int, horizon: int, batch: int) -> ReferenceWindow:
    """Rows k … k+horizon of the reference, the last row repeated past the end of the path."""
    idx = torch.clamp(torch.arange(k, k + horizon + 1), max=len(ref) - 1)

    def take(x: torch.Tensor) -> torch.Tensor:
        x = x if x.ndim == 3 else x.unsqueeze(0)
        return x[:, idx].expand(batch, -1, -1)

    return ReferenceWindow(take(ref.pose), take(ref.pose_dot), take(ref.pose_ddot))


class ControllerBank:
    """Several controllers on one batched plant: controller ``i`` drives rows ``i·rows … (i+1)·rows − 1``.

    So that many controllers share one simulation (the plant costs per call, not per row, at small
    batch): ``run_closed_loop(plant, ControllerBank({...}, rows), ...)`` with ``rows·len(controllers)``
    rows. Each controller sees only its own rows (and the reference window its ``horizon`` asks
    for); once every one of its rows has left the workspace (``Measurement.active``, with
    ``mask_failures``) it is no longer called. Each step's :class:`StepInfo` holds every
    controller's own info in ``extra["controllers"][name]`` (its solve time measured alone).
    """

    def __init__(self, controllers: dict[str, Controller], rows: int) -> None:
        if not controllers or rows < 1:
            raise ConfigError("ControllerBank needs at least one controller and rows >= 1")
        self.controllers, self.rows = dict(controllers), rows
        self.horizon = max(c.horizon for c in self.controllers.values())

    def reset(self, batch: int = 1) -> None:
        if batch != self.rows * len(self.controllers):
            raise ConfigError(f"ControllerBank of {len(self.controllers)} × {self.rows} rows run on {batch} rows")
        for c in self.controllers.values():
            c.reset(self.rows)

    def step(self, measurement: Measurement, reference: ReferenceWindow) -> tuple[torch.Tensor, StepInfo]:
        forces, infos = [], {}
        for i, (name, c) in enumerate(self.controllers.items()):
            rows = slice(i * self.rows, (i + 1) * self.rows)
            live = None if measurement.active is None else measurement.active[rows]
            if live is not None and not bool(live.any()):  # all its rows failed: nothing to control
                forces.append(measurement.last_forces[rows])
                infos[name] = StepInfo()
                continue
            meas = Measurement(measurement.t, measurement.pose[rows], measurement.pose_dot[rows],
                               measurement.last_forces[rows], live)
            window = ReferenceWindow(*(x[rows, : c.horizon + 1] for x in
                                       (reference.pose, reference.pose_dot, reference.pose_ddot)))
            start = time.perf_counter()
            out = c.step(meas, window)
            elapsed = time.perf_counter() - start
            f, info = out if isinstance(out, tuple) else (out, StepInfo())
            info.solve_time = info.solve_time or elapsed
            forces.append(f.reshape(self.rows, 6))
            infos[name] = info
        info = StepInfo(solve_time=sum(i.solve_time for i in infos.values()),
                        fallback=any(i.fallback for i in infos.values()), extra={"controllers": infos})
        return torch.cat(forces), info


def _rows_of(x: Any) -> int:
    if x is None:
        return 1
    return len(x) if isinstance(x, (PlantBatch, PulseBatch)) else int(x.shape[0])


def _batched(x: torch.Tensor) -> torch.Tensor:
    """A reference field as (B or 1, N, 6)."""
    return x if x.ndim == 3 else x.unsqueeze(0)


def _check_run(
    plant: StewartParams | PlantBatch, reference: Trajectory, config: ClosedLoopConfig, batch: int,
    stop_on_failure: bool, mask_failures: bool, row_disturbances: PulseBatch | Sequence[Sequence[Pulse]] | None,
    noise: tuple[torch.Tensor | None, torch.Tensor | None] | None, steps: int | None,
) -> tuple[int, int, PulseBatch | None, torch.Tensor | None, torch.Tensor | None]:
    """Check :func:`run_closed_loop`'s arguments against each other; returns the batch size, the
    number of samples, the per-row pulses as a :class:`PulseBatch` and the pose and rate noise."""
    if abs(reference.dt - config.dt) > 1e-12:
        raise ConfigError(f"reference sampled at {reference.dt} s but the loop runs at dt = {config.dt} s")
    if stop_on_failure and mask_failures:
        raise ConfigError("choose stop_on_failure (stop the whole run) or mask_failures (per row), not both")
    if row_disturbances is not None and not isinstance(row_disturbances, PulseBatch):
        row_disturbances = PulseBatch(row_disturbances)
    pose_noise, rate_noise = (None, None) if noise is None else noise
    per_row = {"plant": plant if isinstance(plant, PlantBatch) else None, "row_disturbances": row_disturbances,
               "pose noise": pose_noise, "rate noise": rate_noise}
    batch = max(batch, _batched(reference.pose).shape[0], *(_rows_of(v) for v in per_row.values()))
    for name, value in per_row.items():
        if value is not None and _rows_of(value) != batch:
            raise ConfigError(f"{name} has {_rows_of(value)} rows but the batch has {batch}")
    n = len(reference) if steps is None else int(steps)
    if not 1 <= n <= len(reference):
        raise ConfigError(f"steps must lie in 1..{len(reference)} (the reference's length), got {steps}")
    for name, value in (("pose noise", pose_noise), ("rate noise", rate_noise)):
        if value is not None and tuple(value.shape) != (batch, n, 6):
            raise ConfigError(f"{name} must have shape ({batch}, {n}, 6), got {tuple(value.shape)}")
    return batch, n, row_disturbances, pose_noise, rate_noise


class _Loop:
    """The state of one closed-loop run between samples, and the records it keeps.

    :meth:`measure` gives the controller's measurement at sample ``k``; :meth:`act` calls the
    controller, saturates and counts its forces and records the sample; :meth:`advance` integrates
    the plant to ``k + 1`` and handles a workspace exit; :meth:`result` assembles the run."""

    def __init__(
        self, plant: StewartParams | PlantBatch, reference: Trajectory, config: ClosedLoopConfig, batch: int,
        n: int, initial_pose: torch.Tensor | None, initial_rate: torch.Tensor | None, *, stop_on_failure: bool,
        mask_failures: bool, row_disturbances: PulseBatch | None,
        pose_noise: torch.Tensor | None, rate_noise: torch.Tensor | None,
    ) -> None:
        self.plant, self.reference, self.config, self.batch, self.n = plant, reference, config, batch, n
        self.stop_on_failure, self.mask_failures = stop_on_failure, mask_failures
        self.row_disturbances, self.pose_noise, self.rate_noise = row_disturbances, pose_noise, rate_noise
        self.ref_pose = _batched(reference.pose)
        self.q = (self.ref_pose[:, 0] if initial_pose is None else initial_pose).expand(batch, 6).clone()
        ref_rate = _batched(reference.pose_dot)
        self.qd = (ref_rate[:, 0] if initial_rate is None else initial_rate).expand(batch, 6).clone()
        self.lo = plant.force_min if plant.force_min is not None else -float("inf")
        self.hi = plant.force_max if plant.force_max is not None else float("inf")
        self.gen = torch.Generator().manual_seed(config.seed)
        dtype = self.q.dtype
        fill = torch.full if mask_failures else lambda shape, _, dtype: torch.empty(shape, dtype=dtype)
        self.out = {k: fill((batch, n, 6), math.nan, dtype=dtype) for k in ("pose", "pose_dot", "forces", "requested")}
        self.last = torch.zeros(batch, 6, dtype=dtype)  # the forces applied over the last interval
        self.infos: list[StepInfo] = []
        self.violations, self.failure = 0, None
        self.row_violations = torch.zeros(batch, dtype=torch.long)
        self.active = torch.ones(batch, dtype=torch.bool)  # rows still integrated (mask_failures)
        self.fail_step = torch.full((batch,), n, dtype=torch.long)
        self.row_failures: list[str | None] = [None] * batch

    def _noisy(self, x: torch.Tensor, std: float) -> torch.Tensor:
        return x + std * torch.randn(x.shape, generator=self.gen, dtype=x.dtype) if std > 0 else x

    def measure(self, k: int) -> Measurement:
        """The measurement at sample ``k``: the state with the config's noise and the given noise."""
        mq, mqd = self._noisy(self.q, self.config.noise_pose), self._noisy(self.qd, self.config.noise_rate)
        if self.pose_noise is not None:
            mq = mq + self.pose_noise[:, k].to(self.q.dtype)
        if self.rate_noise is not None:
            mqd = mqd + self.rate_noise[:, k].to(self.q.dtype)
        return Measurement(k * self.config.dt, mq, mqd, self.last, self.active.clone() if self.mask_failures else None)

    def act(self, k: int, controller: Controller, meas: Measurement) -> torch.Tensor:
        """Step ``controller`` on ``meas``, saturate its forces into the bounds (counting the samples
        outside them) and record sample ``k``; returns the forces applied over ``[t_k, t_k+1)``."""
        start = time.perf_counter()
        result = controller.step(meas, _reference_window(self.reference, k, controller.horizon, self.batch))
        elapsed = time.perf_counter() - start
        forces, info = result if isinstance(result, tuple) else (result, StepInfo())
        info.solve_time = info.solve_time or elapsed
        forces = forces.detach().to(self.q.dtype).expand(self.batch, 6)
        outside = ~torch.isfinite(forces) | (forces < self.lo) | (forces > self.hi)
        row_out = outside.sum(-1) * self.active
        self.violations += int(row_out.sum())
        self.row_violations += row_out
        applied = torch.nan_to_num(forces, nan=max(self.lo, 0.0)).clamp(self.lo, self.hi)
        out = self.out
        out["pose"][:, k], out["pose_dot"][:, k] = self.q, self.qd
        out["requested"][:, k], out["forces"][:, k] = forces, applied
        self.infos.append(info)
        if not bool(self.active.all()):
            for key in out:
                out[key][~self.active, k] = math.nan
        return applied

    def advance(self, k: int, applied: torch.Tensor) -> bool:
        """Integrate the plant from sample ``k`` to ``k + 1`` under ``applied`` and the disturbances;
        False when the run ends there (every row failed, or the plant failed with ``stop_on_failure``)."""
        config, plant, q, qd = self.config, self.plant, self.q, self.qd
        t = k * config.dt
        dist = _disturbance(config.disturbances, t, self.batch, q.dtype)
        if self.row_disturbances is not None:
            rows = self.row_disturbances.at(t, q.dtype)
            dist = rows if dist is None else (dist if rows is None else dist + rows)
        if bool(self.active.all()):
            q_new, qd_new = rk4_step(q, qd, applied, config.dt, plant, substeps=config.substeps, disturbance=dist)
        else:  # integrate the live rows only (a frozen row keeps its last valid state)
            idx = self.active.nonzero()[:, 0]
            sub = plant.select(idx) if isinstance(plant, PlantBatch) else plant
            q_new, qd_new = q.clone(), qd.clone()
            q_new[idx], qd_new[idx] = rk4_step(q[idx], qd[idx], applied[idx], config.dt, sub,
                                               substeps=config.substeps,
                                               disturbance=None if dist is None else dist[idx])
        if self.mask_failures:
            idx = self.active.nonzero()[:, 0]
            bad = failed_rows(q_new[idx], qd_new[idx], plant)
            for j, reason in bad.items():
                row = int(idx[j])
                self.row_failures[row] = f"t = {(k + 1) * config.dt:.2f} s: {reason} (at step {k + 1})"
                self.active[row] = False
                self.fail_step[row] = k + 1
                q_new[row], qd_new[row] = q[row], qd[row]  # frozen at its last valid state
            self.q, self.qd = q_new, qd_new
            return bool(self.active.any())
        self.q, self.qd = q_new, qd_new
        try:
            check_state(q_new, qd_new, plant, k + 1)
        except SimulationError as exc:
            if not self.stop_on_failure:
                raise
            self.failure, self.n = f"t = {(k + 1) * config.dt:.2f} s: {exc}", k + 1
            return False
        return True

    def result(self) -> ClosedLoopResult:
        """The run so far: its first ``n`` samples."""
        n, out = self.n, self.out
        cut = lambda x: x[:, :n]  # noqa: E731
        valid = torch.arange(n)[None, :] < self.fail_step[:, None]
        return ClosedLoopResult(self.reference.t[:n], cut(out["pose"]), cut(out["pose_dot"]),
                                cut(self.ref_pose.expand(self.batch, -1, -1)), cut(out["forces"]),
                                cut(out["requested"]), self.violations, self.infos, self.failure,
                                self.row_failures if self.mask_failures else [], valid, self.row_violations)


def run_closed_loop(
    plant: StewartParams | PlantBatch,
    controller: Controller,
    reference: Trajectory,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    *,
    initial_pose: torch.Tensor | None = None,
    initial_rate: torch.Tensor | None = None,
    batch: int = 1,
    stop_on_failure: bool = False,
    mask_failures: bool = False,
    row_disturbances: PulseBatch | Sequence[Sequence[Pulse]] | None = None,
    noise: tuple[torch.Tensor | None, torch.Tensor | None] | None = None,
    steps: int | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` on ``plant`` along ``reference`` (N samples at ``config.dt``).

    ``steps`` (default N) runs only the first ``steps`` samples: the controller's reference window
    still reads the reference beyond them, so a reference longer than the run is the *preview* a
    predictive controller sees past the scored path's end. Past the reference's own last sample the
    window repeats that sample.

    The plant starts on the reference's first pose and rate unless ``initial_pose``/``initial_rate``
    (B, 6) are given. ``batch`` independent copies run together (e.g. different noise draws). When
    the plant leaves its workspace, :class:`~hcdrnn.errors.SimulationError` is raised, or with
    ``stop_on_failure`` the run ends there and the result keeps the samples so far and the reason.

    Per-row scenarios (one batched simulation of many, e.g. a Monte-Carlo study):

    * ``plant`` a :class:`~hcdrnn.plant.PlantBatch`: row ``b`` moves under its own platform mass and
      inertia (the controller keeps whatever model it was built with).
    * ``row_disturbances``: a :class:`PulseBatch` or one sequence of :class:`Pulse` per row, on top of
      ``config.disturbances`` (which act on every row).
    * ``noise``: ``(pose_noise, rate_noise)``, each (B, N, 6) or None, added to the measurements at
      each sample (on top of the config's seeded Gaussian noise).
    * ``mask_failures``: a row that leaves the workspace is marked failed (``result.row_failures``
      gives when and why), frozen at its last valid state (no longer integrated; the controller still
      sees that state, its forces are ignored) and recorded as NaN from then on (``result.valid``);
      the other rows carry on. The run stops early only when every row has failed.

    Row ``b`` of such a batch computes what a single run with ``plant.row(b)``, its pulses and its
    noise computes (to rounding).
    """
    batch, n, row_disturbances, pose_noise, rate_noise = _check_run(
        plant, reference, config, batch, stop_on_failure, mask_failures, row_disturbances, noise, steps)
    loop = _Loop(plant, reference, config, batch, n, initial_pose, initial_rate, stop_on_failure=stop_on_failure,
                 mask_failures=mask_failures, row_disturbances=row_disturbances, pose_noise=pose_noise,
                 rate_noise=rate_noise)
    controller.reset(batch)
    for k in range(n):
        applied = loop.act(k, controller, loop.measure(k))
        if k + 1 < n and not loop.advance(k, applied):
            break
        loop.last = applied
    return loop.result()


def _disturbance(pulses: tuple[Pulse, ...], t: float, batch: int, dtype: torch.dtype) -> torch.Tensor | None:
    """External leg forces (B, 6) active at time ``t`` (held over the interval, like the forces)."""
    active = [p for p in pulses if p.start <= t + 1e-12 < p.end]
    if not active:
        return None
    d = torch.zeros(batch, 6, dtype=dtype)
    for p in active:
        d[:, p.leg - 1] += p.amplitude
    return d


def iae(result: ClosedLoopResult) -> torch.Tensor:
    """Eq. (25): the mean absolute tracking error per axis, (B, 6)."""
    return result.error.abs().mean(-2)
