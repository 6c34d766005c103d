"""Generate Stewart-platform datasets the paper's way, with state-independent excitation on top.

For each random desired path (``random_excitation``), the applied leg forces are

    F = clip( ID(q_ref, q̇_ref, q̈_ref)                         feed-forward (the paper's method)
            + [ID(q, q̇, q̈_ref + K_p e + K_d ė) − ID(q_ref, …)]  computed-torque feedback
            + n(t),                                            excitation, independent of the state
            F_min, F_max)

computed at each sample from the measured state and held constant over the sample interval (a
zero-order hold). The platform is open-loop unstable, so the feedback keeps it on its path. The
excitation ``n(t)`` is low-pass-filtered Gaussian noise of random amplitude and bandwidth per
trajectory: without it, every force would be a function of the state and the path, and a learned
model could exploit that closed-loop correlation, which an NMPC planning forces open-loop cannot.
What is recorded is the applied (clipped) force and the plant's true response to it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from hcdrnn import __version__
from hcdrnn.data.dataset import Dataset, TrajectoryRecord
from hcdrnn.errors import ConfigError, WorkspaceError
from hcdrnn.plant.dynamics import _backend_inputs, _forward_rows, _inverse_rows, _posed, inverse_dynamics
from hcdrnn.plant.kinematics import check_finite, check_workspace, inverse_kinematics
from hcdrnn.plant.params import StewartParams, default_params
from hcdrnn.plant.simulate import check_dt, check_state, first_failed_step, rk4_rows
from hcdrnn.plant.trajectories import (
    HOME_POSE,
    PAPER_TRAJECTORIES,
    ExcitationConfig,
    Trajectory,
    random_excitation,
    time_grid,
)


@dataclass(frozen=True)
class GeneratorConfig:
    """Everything that determines a dataset, besides the plant."""

    trajectories: int = 40  # random excitation paths
    duration: float = 20.0  # s per random path
    dt: float = 0.01  # s, the paper's t_s
    seed: int = 0
    substeps: int = 2  # RK4 substeps per sample interval
    train_fraction: float = 0.7  # by trajectory, as in the paper
    feedback_bandwidth: float = 2.0  # Hz, natural frequency of the computed-torque loop (critically damped)
    noise_amplitudes: tuple[float, ...] = (0.1, 0.3, 0.6)  # N, std of the excitation, drawn per path
    noise_bandwidths: tuple[float, ...] = (2.0, 8.0, 30.0)  # Hz, low-pass corner, drawn per path
    force_margin: float = 1.0  # N kept free of feed-forward force at each bound when drawing paths
    paper_paths: bool = True  # also record the paper's paths (27)–(29), as test trajectories
    paper_step_rise: float = 0.3  # s; the recorded step path is smoothed so its derivatives exist
    paper_step_duration: float = 10.0  # s of the step path (29); its last pulse ends at 7 s
    excitation: ExcitationConfig = field(default_factory=ExcitationConfig)

    def __post_init__(self) -> None:
        for name in ("trajectories", "seed", "substeps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"GeneratorConfig.{name} must be an int, got {value!r}")
        for name in ("duration", "train_fraction", "feedback_bandwidth", "force_margin", "paper_step_rise",
                     "paper_step_duration"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"GeneratorConfig.{name} must be a finite number, got {value!r}")
        for name in ("noise_amplitudes", "noise_bandwidths"):
            values = getattr(self, name)
            if not (isinstance(values, (tuple, list)) and values
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)):
                raise ConfigError(f"GeneratorConfig.{name} must be a non-empty sequence of finite numbers, got {values!r}")
        if not isinstance(self.paper_paths, bool):
            raise ConfigError(f"GeneratorConfig.paper_paths must be a bool, got {self.paper_paths!r}")
        if not isinstance(self.excitation, ExcitationConfig):
            raise ConfigError(f"GeneratorConfig.excitation must be an ExcitationConfig, got {type(self.excitation).__name__}")
        check_dt(self.dt)
        if self.trajectories < 1:
            raise ConfigError(f"trajectories must be ≥ 1, got {self.trajectories}")
        if not (math.isfinite(self.duration) and self.duration >= 10 * self.dt):
            raise ConfigError(f"duration must be at least 10 samples (≥ {10 * self.dt} s), got {self.duration}")
        if self.substeps < 1:
            raise ConfigError(f"substeps must be ≥ 1, got {self.substeps}")
        if not 0.0 < self.train_fraction < 1.0:
            raise ConfigError(f"train_fraction must be in (0, 1), got {self.train_fraction}")
        if min(self.noise_amplitudes) < 0 or min(self.noise_bandwidths) <= 0:
            raise ConfigError("noise amplitudes must be ≥ 0 and bandwidths > 0")
        if self.feedback_bandwidth <= 0 or self.force_margin < 0:
            raise ConfigError(f"feedback_bandwidth must be > 0 and force_margin ≥ 0, got {self.feedback_bandwidth}, "
                              f"{self.force_margin}")
        if self.paper_step_rise <= 0 or self.paper_step_duration <= 0:
            raise ConfigError(f"paper_step_rise and paper_step_duration must be > 0, got {self.paper_step_rise}, "
                              f"{self.paper_step_duration}")


def _force_bounds(params: StewartParams) -> tuple[float, float]:
    lo = -math.inf if params.force_min is None else params.force_min
    hi = math.inf if params.force_max is None else params.force_max
    return lo, hi


def feasible_paths(params: StewartParams, cfg: GeneratorConfig, generator: torch.Generator, duration: float) -> Trajectory:
    """Draw random paths until ``cfg.trajectories`` of them are feasible: legs within their limits
    and feed-forward forces at least ``force_margin`` inside the force bounds. Drawn in batches; the
    paths within the leg limits get their inverse dynamics in order, as many at a time as are still
    needed (the first feasible ones of a batch, as all at once, in less time)."""
    lo, hi = _force_bounds(params)
    kept: list[Trajectory] = []
    count, attempts, drawn, outside = 0, 0, 0, 0
    while count < cfg.trajectories:
        attempts += 1
        if attempts > 50:
            raise ConfigError(
                f"could not draw {cfg.trajectories} feasible paths on this plant in 50 batches: of {drawn} drawn, "
                f"{outside} left the workspace (leg-length limits) and {drawn - outside - count} needed forces "
                f"outside [{lo + cfg.force_margin}, {hi - cfg.force_margin}] N; reduce the excitation box "
                "(ExcitationConfig.half_width) or acceleration limits (max_accel)"
            )
        cand = random_excitation(2 * cfg.trajectories, duration, cfg.dt, config=cfg.excitation, generator=generator)
        length, _ = inverse_kinematics(cand.pose, params)
        ok = torch.ones(cand.pose.shape[0], dtype=torch.bool)
        if params.leg_length_min is not None:
            ok &= (length >= params.leg_length_min).all(-1).all(-1)
        if params.leg_length_max is not None:
            ok &= (length <= params.leg_length_max).all(-1).all(-1)
        drawn, outside = drawn + len(ok), outside + int((~ok).sum())
        within = ok.nonzero().squeeze(-1)
        while len(within) and count < cfg.trajectories:
            chunk, within = within[: cfg.trajectories - count], within[cfg.trajectories - count:]
            ff = inverse_dynamics(cand.pose[chunk], cand.pose_dot[chunk], cand.pose_ddot[chunk], params)
            idx = chunk[((ff >= lo + cfg.force_margin) & (ff <= hi - cfg.force_margin)).all(-1).all(-1)]
            kept.append(Trajectory(cand.t, cand.pose[idx], cand.pose_dot[idx], cand.pose_ddot[idx], cand.name))
            count += len(idx)
    cat = lambda name: torch.cat([getattr(k, name) for k in kept])[: cfg.trajectories]  # noqa: E731
    return Trajectory(kept[0].t, cat("pose"), cat("pose_dot"), cat("pose_ddot"), "excitation")


def excitation_noise(shape: tuple[int, int], n_steps: int, cfg: GeneratorConfig, generator: torch.Generator) -> torch.Tensor:
    """Low-pass Gaussian force noise (B, N, 6), amplitude and bandwidth drawn per path; independent of the state."""
    batch = shape[0]
    pick = lambda values: torch.tensor(values, dtype=torch.float64)[  # noqa: E731
        torch.randint(len(values), (batch,), generator=generator)
    ]
    amp, bw = pick(cfg.noise_amplitudes), pick(cfg.noise_bandwidths)
    alpha = torch.exp(-2 * math.pi * bw * cfg.dt)[:, None]  # first-order low-pass pole, per path
    white = torch.randn(batch, n_steps, shape[1], generator=generator, dtype=torch.float64)
    # Stationary std of x_k = α x_{k-1} + √(1−α²) w_k equals that of w; scale to the drawn amplitude.
    gain = torch.sqrt(1 - alpha**2)
    drive = (gain[:, None] * white * amp[:, None, None]).numpy()  # √(1−α²) w_k, scaled (B, N, 6)
    out = np.empty_like(drive)
    state = (torch.randn(batch, shape[1], generator=generator, dtype=torch.float64) * amp[:, None]).numpy()
    a = alpha.numpy()
    for k in range(n_steps):  # a recursion over time, batched over paths and legs (NumPy: fewer microseconds)
        state = a * state + drive[:, k]
        out[:, k] = state
    return torch.from_numpy(out)


def track(
    ref: Trajectory,
    params: StewartParams,
    cfg: GeneratorConfig,
    noise: torch.Tensor | None = None,
    progress: tqdm | None = None,
    *,
    check_reference: bool = True,
) -> dict[str, torch.Tensor]:
    """Drive the plant along ``ref`` (B, N, 6) with feed-forward + feedback + ``noise``.

    Returns (B, N, 6) tensors: pose, pose_dot, pose_ddot (at each sample, under the force applied
    from it), forces (applied, clipped), forces_feedforward and forces_excitation. The feed-forward
    inverse dynamics checks ``ref`` (finite, legs within their limits, a well-conditioned Jacobian;
    :class:`~hcdrnn.errors.WorkspaceError`) unless ``check_reference`` is False: for a caller that
    has checked it.

    Each sample is :func:`~hcdrnn.plant.feedback_dynamics` and :func:`~hcdrnn.plant.rk4_step` (the
    same bits), composed on batch-last rows (6, B) of (N, 6, B) arrays: NumPy views where the
    dynamics would take them, so the loop converts nothing per sample.
    """
    lo, hi = _force_bounds(params)
    wn = 2 * math.pi * cfg.feedback_bandwidth
    kp, kd = wn**2, 2 * wn
    ff = inverse_dynamics(ref.pose, ref.pose_dot, ref.pose_ddot, params, check=check_reference)  # (B, N, 6)
    if noise is None:
        noise = torch.zeros_like(ff)
    # (B, N, 6) -> (N, 6, B): sample k's batch-last rows are [k]
    samples = (x.permute(1, 2, 0).contiguous() for x in (ref.pose, ref.pose_dot, ref.pose_ddot, noise))
    *refs, push, pt = _backend_inputs(params, *samples)
    empty = np.empty_like if isinstance(refs[0], np.ndarray) else torch.empty_like
    rows = {k: empty(refs[0]) for k in ("pose", "pose_dot", "pose_ddot", "forces")}
    out = {k: torch.as_tensor(v).permute(2, 0, 1) for k, v in rows.items()}  # (B, N, 6) views
    q, qd = refs[0][0], refs[1][0]  # start on the path, at its velocity
    checked = 0  # samples [0, checked) passed the workspace check
    try:
        for k in range(ff.shape[1]):
            desired = refs[2][k] + kp * (refs[0][k] - q) + kd * (refs[1][k] - qd)
            posed = _posed(q, pt)
            force = _clamp(_inverse_rows(posed, qd, desired, pt).T + push[k], lo, hi)
            accel = _forward_rows(posed, qd, force, pt)
            rows["pose"][k], rows["pose_dot"][k], rows["forces"][k], rows["pose_ddot"][k] = q, qd, force, accel
            if (k + 1) % CHECK_EVERY == 0:
                checked = _check_samples(out, params, checked, k + 1)
            if k + 1 < ff.shape[1]:
                q, qd = rk4_rows(q, qd, force, cfg.dt, pt, substeps=cfg.substeps, accel=accel)
            if progress is not None:
                progress.update(q.shape[-1])
        _check_samples(out, params, checked, ff.shape[1])
    except RuntimeError:  # a solve on a state far outside the workspace: name the first bad sample
        _check_samples(out, params, checked, k)
        check_state(torch.as_tensor(q).T, torch.as_tensor(qd).T, params, k)  # the state of sample k, recorded or not
        raise
    # Copies laid out as ff: the records' force-variance sums (NumPy's, over their layout) round so.
    out = {k: torch.empty_like(ff).copy_(v) for k, v in out.items()}
    out["forces_feedforward"] = ff
    out["forces_excitation"] = noise
    return out


def _clamp(x, lo: float, hi: float):
    """``x`` clamped to ``[lo, hi]`` by torch (on a NumPy array's memory: the same bits)."""
    return x.clamp(lo, hi) if isinstance(x, torch.Tensor) else torch.from_numpy(x).clamp(lo, hi).numpy()


# The tracking loop checks the workspace once per this many samples, vectorised over the block (a
# check per sample costs a sync each); a state that left it is still named by its own sample.
CHECK_EVERY = 100


def _check_samples(out: dict[str, torch.Tensor], params: StewartParams, start: int, stop: int) -> int:
    """Raise :class:`~hcdrnn.errors.SimulationError` for the first recorded state of samples
    ``[start, stop)`` outside the workspace; returns ``stop``."""
    bad = first_failed_step(out["pose"][:, start:stop], out["pose_dot"][:, start:stop], params)
    if bad is not None:
        check_state(out["pose"][:, start + bad], out["pose_dot"][:, start + bad], params, start + bad)
    return stop


def _paper_references(cfg: GeneratorConfig, duration: float) -> tuple[list[Trajectory], list[int]]:
    """The paper's paths over ``duration`` s (their formulas continue periodically) and their nominal lengths."""
    refs, lengths = [], []
    for name, make in PAPER_TRAJECTORIES.items():
        kwargs = {"rise_time": cfg.paper_step_rise} if name == "step" else {}
        nominal = make(cfg.dt, duration=cfg.paper_step_duration, **kwargs) if name == "step" else make(cfg.dt)
        lengths.append(len(nominal))
        refs.append(make(cfg.dt, duration=duration, **kwargs))
    return refs, lengths


def _record(ref: Trajectory, run: dict, i: int, n: int, name: str, split: str, kind: str) -> TrajectoryRecord:
    """Trajectory ``i`` of a batched run, cut to its first ``n`` samples."""
    arr = {k: v[i, :n].numpy() for k, v in run.items()}
    return TrajectoryRecord(
        name=name,
        split=split,
        t=ref.t[:n].numpy().copy(),
        pose=arr["pose"],
        pose_dot=arr["pose_dot"],
        pose_ddot=arr["pose_ddot"],
        forces=arr["forces"],
        pose_ref=ref.pose[i, :n].numpy(),
        extras={"forces_feedforward": arr["forces_feedforward"], "forces_excitation": arr["forces_excitation"]},
        kind=kind,
    )


@torch.inference_mode()
def generate_dataset(
    params: StewartParams | None = None,
    cfg: GeneratorConfig = GeneratorConfig(),
    *,
    command: str = "",
    progress: bool = True,
) -> Dataset:
    """Generate a dataset: ``cfg.trajectories`` random paths (split 70/30 by trajectory) and,
    optionally, the paper's three paths as test trajectories. Deterministic for a given seed.

    All paths run as one batch over the longest of them; each record is then cut to its own length.
    The simulation needs no gradients and runs in inference mode (torch's tensor calls skip autograd's
    bookkeeping); the records hold NumPy arrays.
    """
    params = default_params() if params is None else params
    gen = torch.Generator().manual_seed(cfg.seed)
    n_excitation = len(time_grid(cfg.duration, cfg.dt))
    paper, paper_lengths = _paper_references(cfg, cfg.duration) if cfg.paper_paths else ([], [])
    n_steps = max([n_excitation, *paper_lengths])
    duration = (n_steps - 1) * cfg.dt
    if paper and n_steps > n_excitation:
        paper, _ = _paper_references(cfg, duration)
    for p in paper:
        try:
            check_workspace(p.pose, params)
            check_finite(p.pose_dot, "pose rate")
            check_finite(p.pose_ddot, "pose acceleration")
        except WorkspaceError as exc:
            raise WorkspaceError(f"the paper's path {p.name!r} leaves this plant's workspace: {exc}") from exc
    try:  # every random path starts at rest at the home pose
        check_workspace(torch.tensor(HOME_POSE, dtype=torch.float64), params)
    except WorkspaceError as exc:
        raise WorkspaceError(f"the home pose {list(HOME_POSE)}, where every random path starts, is outside this "
                             f"plant's workspace: {exc}") from exc
    refs = feasible_paths(params, cfg, gen, duration)
    n = refs.pose.shape[0]
    n_train = min(max(1, round(cfg.train_fraction * n)), n - 1) if n > 1 else 1
    train = set(torch.randperm(n, generator=gen)[:n_train].tolist())
    noise = excitation_noise((n, 6), n_steps, cfg, gen)
    if paper:  # the paper's paths are tracked without excitation
        refs = Trajectory(refs.t, *(torch.cat([getattr(refs, f)] + [getattr(p, f)[None] for p in paper])
                                    for f in ("pose", "pose_dot", "pose_ddot")), refs.name)
        noise = torch.cat((noise, torch.zeros(len(paper), n_steps, 6, dtype=noise.dtype)))
    with tqdm(total=refs.pose.shape[0] * n_steps, unit="sample", desc="simulating", disable=not progress,
              leave=False, mininterval=0.5) as bar:
        # Checked: the paper's paths above, the random ones by feasible_paths' inverse dynamics.
        run = track(refs, params, cfg, noise, bar, check_reference=False)
    records = [_record(refs, run, i, n_excitation, f"excitation_{i:03d}", "train" if i in train else "test", "excitation")
               for i in range(n)]
    records += [_record(refs, run, n + j, length, f"paper_{p.name}", "test", p.name)
                for j, (p, length) in enumerate(zip(paper, paper_lengths))]
    meta = {
        "version": __version__,
        "seed": cfg.seed,
        "command": command,
        "kinds": sorted({r.kind for r in records}),
        "config": _jsonable(asdict(cfg)),
        "force_variance": force_variance_shares(records),
    }
    return Dataset(plant=params, dt=cfg.dt, trajectories={r.name: r for r in records}, generator=meta)


def force_variance_shares(records: list[TrajectoryRecord]) -> dict[str, float]:
    """Shares of the applied forces' variance carried by feed-forward, feedback and excitation.

    Feedback is what remains: applied − feed-forward − excitation (it includes the clipping).
    """
    forces = np.concatenate([r.forces for r in records])
    ff = np.concatenate([r.extras["forces_feedforward"] for r in records])
    exc = np.concatenate([r.extras["forces_excitation"] for r in records])
    total = forces.var(0).sum()
    parts = {"feedforward": ff, "excitation": exc, "feedback": forces - ff - exc}
    return {k: float(v.var(0).sum() / total) for k, v in parts.items()}


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x
