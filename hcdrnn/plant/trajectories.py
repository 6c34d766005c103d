"""Reference trajectories: the paper's three paths (eqs. 27–29) and random smooth excitation.

Every generator returns a :class:`Trajectory` with pose, pose rate and pose acceleration on a time
grid, in the base frame of the plant (metres and radians). The paper gives positions only; its
orientation is zero on all three paths.

Judgement calls (``docs/plant.md`` explains each; all are arguments):

* (27) is centred at x = −1.5 m in the paper but (28) at x = 0: the paper's centre lies far outside
  any base that also serves (28). We shift (27) by ``x_offset = +1.5`` m so that both share the home
  pose (0, 0, 1) m of the default plant.
* (28)'s range "0 ≤ ω₁t, ω₂t ≤ 2" is read as ``ω₁t, ω₂t ≤ 2π``: t ∈ [0, 2π/3] s.
* (29) is a displacement in cm from the home pose; each axis is one pulse (u is the Heaviside step),
  simulated for 10 s. ``rise_time > 0`` smooths the steps with a quintic so the derivatives exist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hcdrnn.errors import ConfigError

HOME_POSE = (0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
# the pose coordinates, in this order everywhere (R = Rz(yaw) Ry(pitch) Rx(roll))
POSE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass
class Trajectory:
    """A reference path sampled at ``t`` (N,); pose tensors are (..., N, 6)."""

    t: torch.Tensor
    pose: torch.Tensor
    pose_dot: torch.Tensor
    pose_ddot: torch.Tensor
    name: str = "trajectory"

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    def __len__(self) -> int:
        return self.t.shape[0]


def time_grid(duration: float, dt: float) -> torch.Tensor:
    """``0, dt, …`` up to and including ``duration`` (within rounding)."""
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a positive finite number of seconds, got {dt!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration >= dt):
        raise ConfigError(f"duration must be a finite number of seconds ≥ dt, got {duration!r}")
    n = int(math.floor(duration / dt + 1e-9)) + 1
    return torch.arange(n, dtype=torch.float64) * dt


def _sines(t: torch.Tensor, centre, terms) -> tuple[torch.Tensor, ...]:
    """Pose, rate and acceleration of ``centre + Σ amp·sin(ω t)`` per axis; ``terms[axis] = [(amp, ω)]``."""
    pose = torch.tensor(centre, dtype=torch.float64).repeat(t.shape[0], 1)
    rate, acc = torch.zeros_like(pose), torch.zeros_like(pose)
    for axis, axis_terms in terms.items():
        for amp, w in axis_terms:
            pose[:, axis] += amp * torch.sin(w * t)
            rate[:, axis] += amp * w * torch.cos(w * t)
            acc[:, axis] -= amp * w * w * torch.sin(w * t)
    return pose, rate, acc


def paper_sinusoid(
    dt: float = 0.01, *, omega: float = 3.0, amplitude: float = 0.2, x_offset: float = 1.5, duration: float | None = None,
    t0: float = 0.0,
) -> Trajectory:
    """Eq. (27): x = −1.5 + 0.2 sin ωt (shifted by ``x_offset``), y = 0.2 sin ωt, z = 1 + 0.2 sin ωt.

    Sampled from ``t0`` (negative: the formula's past) over ``duration`` (default one period, 2π/ω).
    """
    t = t0 + time_grid(2 * math.pi / omega if duration is None else duration, dt)
    terms = {axis: [(amplitude, omega)] for axis in range(3)}
    pose, rate, acc = _sines(t, (-1.5 + x_offset, 0.0, 1.0, 0.0, 0.0, 0.0), terms)
    return Trajectory(t, pose, rate, acc, "sinusoid")


def paper_two_frequency(
    dt: float = 0.01, *, omega1: float = 3.0, omega2: float = 2.0, duration: float | None = None, t0: float = 0.0
) -> Trajectory:
    """Eq. (28): x = 0.2 sin ω₁t + 0.4 sin ω₂t, y = 0.2 sin ω₁t, z = 1 + 0.2 sin ω₂t (orientation 0).

    Sampled from ``t0`` over ``duration`` (default 2π / max(ω₁, ω₂)).
    """
    t = t0 + time_grid(2 * math.pi / max(omega1, omega2) if duration is None else duration, dt)
    terms = {0: [(0.2, omega1), (0.4, omega2)], 1: [(0.2, omega1)], 2: [(0.2, omega2)]}
    pose, rate, acc = _sines(t, HOME_POSE, terms)
    return Trajectory(t, pose, rate, acc, "two_frequency")


def _smooth_step(t: torch.Tensor, start: float, rise: float) -> tuple[torch.Tensor, ...]:
    """Heaviside ``u(t − start)`` (rise = 0) or a quintic 0→1 over ``rise`` s, with its derivatives."""
    if rise <= 0:
        step = (t >= start).to(t.dtype)
        return step, torch.zeros_like(t), torch.zeros_like(t)
    s = ((t - start) / rise).clamp(0.0, 1.0)
    inside = ((t > start) & (t < start + rise)).to(t.dtype)
    value = s**3 * (10 - 15 * s + 6 * s**2)
    rate = inside * 30 * s**2 * (1 - s) ** 2 / rise
    acc = inside * 60 * s * (1 - s) * (1 - 2 * s) / rise**2
    return value, rate, acc


def paper_step(dt: float = 0.01, *, duration: float = 10.0, rise_time: float = 0.0, t0: float = 0.0) -> Trajectory:
    """Eq. (29): x = 3.5(u(t) − u(t−5)), y = 3(u(t) − u(t−1)), z = 5.3(u(t) − u(t−7)) cm from home.

    Sampled from ``t0`` over ``duration`` (before t = 0 the platform is at home, at rest).
    """
    t = t0 + time_grid(duration, dt)
    pose = torch.tensor(HOME_POSE, dtype=torch.float64).repeat(t.shape[0], 1)
    rate, acc = torch.zeros_like(pose), torch.zeros_like(pose)
    for axis, (height_cm, end) in enumerate(((3.5, 5.0), (3.0, 1.0), (5.3, 7.0))):
        for start, sign in ((0.0, 1.0), (end, -1.0)):
            v, r, a = _smooth_step(t, start, rise_time)
            pose[:, axis] += sign * height_cm / 100 * v
            rate[:, axis] += sign * height_cm / 100 * r
            acc[:, axis] += sign * height_cm / 100 * a
    return Trajectory(t, pose, rate, acc, "step")


PAPER_TRAJECTORIES = {"sinusoid": paper_sinusoid, "two_frequency": paper_two_frequency, "step": paper_step}


@dataclass(frozen=True)
class ExcitationConfig:
    """Random multisine excitation inside a workspace box around the home pose."""

    # Chosen on the default plant so that ~99% of paths need feed-forward forces inside [1, 15] N
    # (docs/plant.md): wide in translation, where the paper's paths move, narrow in rotation.
    half_width: tuple[float, ...] = (0.35, 0.3, 0.2, 0.06, 0.06, 0.1)  # box half-widths per axis (m, rad)
    max_accel: tuple[float, ...] = (2.5, 2.5, 2.0, 0.8, 0.8, 1.5)  # peak acceleration per axis (m/s², rad/s²)
    freq_range: tuple[float, float] = (0.05, 0.8)  # Hz; above it the acceleration limit dominates
    n_sines: int = 4  # sinusoids per axis
    ramp_time: float = 1.0  # s of quintic fade-in, so each path starts at home, at rest

    def __post_init__(self) -> None:
        if len(self.half_width) != 6 or len(self.max_accel) != 6:
            raise ConfigError("half_width and max_accel need six entries (x, y, z, roll, pitch, yaw)")
        if min(self.half_width) < 0 or min(self.max_accel) < 0:
            raise ConfigError("half_width and max_accel must be non-negative")
        lo, hi = self.freq_range
        if not 0 < lo < hi:
            raise ConfigError(f"freq_range must satisfy 0 < low < high, got {self.freq_range}")
        if self.n_sines < 1 or self.ramp_time < 0:
            raise ConfigError("n_sines must be ≥ 1 and ramp_time ≥ 0")


def random_excitation(
    n: int, duration: float, dt: float = 0.01, *, config: ExcitationConfig = ExcitationConfig(), generator=None
) -> Trajectory:
    """``n`` random smooth paths (n, N, 6) with exact analytic derivatives.

    Per axis, ``n_sines`` sinusoids of random frequency, phase and weight whose amplitudes sum to the
    box half-width, faded in from the home pose at rest, then scaled down where their peak
    acceleration exceeds the limit.
    """
    if n < 1:
        raise ConfigError(f"need at least one trajectory, got n={n}")
    t = time_grid(duration, dt)
    shape = (n, 6, config.n_sines)
    lo, hi = config.freq_range
    omega = 2 * math.pi * (lo + (hi - lo) * torch.rand(shape, generator=generator, dtype=torch.float64))
    phase = 2 * math.pi * torch.rand(shape, generator=generator, dtype=torch.float64)
    weight = torch.rand(shape, generator=generator, dtype=torch.float64) + 0.1
    half = torch.tensor(config.half_width, dtype=torch.float64)[:, None]
    amp = weight * half / weight.sum(-1, keepdim=True)  # (n, 6, K): Σ amp = half-width
    arg = omega[:, None] * t[None, :, None, None] + phase[:, None]  # (n, N, 6, K)
    sin = torch.sin(arg)
    base = (amp[:, None] * sin).sum(-1)
    rate = (amp[:, None] * omega[:, None] * torch.cos(arg)).sum(-1)
    acc = -(amp[:, None] * omega[:, None] ** 2 * sin).sum(-1)
    # Fade in from home at rest; the quintic envelope has zero value, rate and acceleration at t = 0.
    env, env_d, env_dd = (x[:, None] for x in _smooth_step(t, 0.0, config.ramp_time))
    offset = env * base  # (n, N, 6)
    offset_dot = env_d * base + env * rate
    offset_ddot = env_dd * base + 2 * env_d * rate + env * acc
    # Everything is linear in the amplitudes: rescale each path and axis to its acceleration limit.
    amax = torch.tensor(config.max_accel, dtype=torch.float64)
    peak = offset_ddot.abs().amax(-2, keepdim=True).clamp_min(1e-12)
    gain = (amax / peak).clamp(max=1.0)  # (n, 1, 6)
    home = torch.tensor(HOME_POSE, dtype=torch.float64)
    pose, pose_dot, pose_ddot = home + gain * offset, gain * offset_dot, gain * offset_ddot
    return Trajectory(t, pose, pose_dot, pose_ddot, "excitation")
