"""Closed-loop experiments of the paper (§3.2–3.3): every controller on paths (27)–(29) and the
disturbance test, on one harness with one plant and the same force bounds.

Judgement calls (REPORT.md and docs/results.md repeat them):

* The plant starts on the path's first pose and velocity for (27) and (28) (so a moving reference
  costs no start-up transient), and at home at rest for the step path (29), whose reference jumps at
  t = 0 (exact Heaviside steps, 10 s).
* By default every NMPC drives all six forces; the paper's "link 1 only" variant is the opt-in
  ablation ``sinusoid_link1`` (legs 2–6 held at their initial force).
* The NMPCs start from ``u(−1)`` = the inverse-dynamics forces at the initial state, so the
  rate limit does not let a hovering platform fall at the first sample.
* The NMPCs' predictors start from ``PREHISTORY_SAMPLES = 20`` samples of the path's own past
  (poses, and the inverse-dynamics forces along it; at rest for the step path; :func:`prehistory`;
  an array with a carried state warms it along them), instead of assuming the plant at rest while
  it starts on the path at 0.6 m/s per axis. The metrics give the IAE before and after
  ``START_TRANSIENT = 0.2`` s apart.
* The arrays predict from their initial recurrent state at every step (``ARRAY_STATE``): a state
  carried along the closed loop makes the DRNN-family NMPCs chatter (docs/nmpc-formulation.md).
* The NMPCs carry an offset-free disturbance estimate over the horizon (``DISTURBANCE_GAIN = 0.3``,
  integrating profile; :class:`~hcdrnn.control.NMPCController`): the learned models' bias on a path
  is otherwise their largest error.
* **End-of-path rule**, one for every controller: past a path's end the reference continues the
  path's own formula (``PATH_PREVIEW = 10`` samples, the longest H_p); the run and its scoring stop
  at the end (a repeated last sample would make the H_p = 10 NMPCs brake in the last 0.1 s).
* Horizons ``LEARNED_HORIZONS = (10, 5)`` for the NMPCs on learned models and ``ORACLE_HORIZONS =
  (10, 10)`` for the oracle, from a measured study on tuning paths that are none of the experiments
  (``bench/nmpc_formulation.py``).
* Every NMPC with the Gauss–Newton solver runs ``NMPC_ITERATIONS = 1`` iteration per sample from the
  shifted previous plan (the real-time iteration scheme); more iterations change the IAE on path (27)
  by less than 0.1% (docs/results.md) and cost time.
* Every NMPC tracks the paths as given (the raw steps of (29) included), as the paper does. The
  opt-in ablation ``step_smoothed`` has them track the reference trajectory
  ``r(t+k) = w(t+k) − α^k (w(t) − y(t))``, ``α = STEP_REFERENCE_SMOOTHING = 0.9``
  (:class:`~hcdrnn.control.NMPCController`), which an oracle at H_p = 3 needs on the step path; the
  error is always measured against the raw steps.
* The plant is integrated with ``PLANT_SUBSTEPS = 1`` RK4 step per sample (zero-order-hold forces),
  half the cost of the harness default of 2: over 0.3 s of path (27) in open loop it differs from 8
  substeps by 1.6e-7 m (2 substeps: 1.0e-8 m), far below every tracking error measured. The oracle
  integrates the same way, so it predicts the plant exactly (without noise and disturbances).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch

from hcdrnn.control import (
    PAPER_DISTURBANCE,
    ClosedLoopConfig,
    ClosedLoopResult,
    ControllerBank,
    Pulse,
    run_closed_loop,
)
from hcdrnn.control.registry import (  # noqa: F401 - the formulation constants, re-exported
    ARRAY_STATE,
    ARX_LAGS,
    DISTURBANCE_GAIN,
    HISTORY_MODEL_HP,
    LEARNED_HORIZONS,
    NMPC_ITERATIONS,
    ORACLE_HORIZONS,
    ORACLE_SUBSTEPS,
    PREHISTORY_SAMPLES,
    ControllerSpec,
    ControlResources,
    NMPCSetup,
    controller_specs,
    initial_force,
    path_prehistory,
)
from hcdrnn.data.dataset import Dataset
from hcdrnn.errors import ConfigError
from hcdrnn.plant.params import StewartParams
from hcdrnn.plant.trajectories import HOME_POSE, POSE_NAMES, Trajectory, paper_sinusoid, paper_step, paper_two_frequency


# The NMPC formulation (horizons, pre-history, array state, κ, ARX lags, iterations) is the
# controller registry's (hcdrnn.control.registry, where each judgement call is explained).
# Reference samples past a path's end that every controller sees: the path's formula continued [J]
PATH_PREVIEW = 10
START_TRANSIENT = 0.2  # s: the metrics give the IAE before and after it apart
STEP_REFERENCE_SMOOTHING = 0.9  # α of the reference trajectory in the step_smoothed ablation [J]
# RK4 steps per sample of the simulated plant [J]: the oracle's, so that it predicts the plant exactly
PLANT_SUBSTEPS = ORACLE_SUBSTEPS


@dataclass(frozen=True)
class Experiment:
    """A closed-loop experiment. ``path(dt, t0=…, duration=…)`` samples the path's formula (its own
    duration by default), also before 0 and past its end (:meth:`sample`)."""

    name: str
    title: str
    path: Callable[..., Trajectory]
    start_on_path: bool = True
    disturbances: tuple[Pulse, ...] = ()
    reference_smoothing: float = 0.0  # α of the NMPCs' reference trajectory (0: track the path itself)
    fixed_forces: tuple[int, ...] = ()  # legs whose force the NMPCs hold at u(−1)
    nmpc_only: bool = False  # an NMPC ablation: the other controllers are not run

    def sample(self, dt: float, before: int = 0, after: int = 0) -> Trajectory:
        """The path from ``−before·dt`` to ``after`` samples past its end, continuing its own formula."""
        if before < 0 or after < 0:
            raise ConfigError(f"before and after must be >= 0 samples, got {before}, {after}")
        ref = self.path(dt)
        if before == after == 0:
            return ref
        span = float(ref.t[-1] - ref.t[0]) + (before + after) * dt
        out = self.path(dt, t0=-before * dt, duration=span)
        if len(out) != len(ref) + before + after:  # a path whose formula does not take t0 / duration
            raise ConfigError(f"path of experiment {self.name!r} cannot be sampled outside its own span")
        return out


def _step_path(dt: float, **kwargs) -> Trajectory:
    return paper_step(dt, **kwargs)


EXPERIMENTS = {
    e.name: e
    for e in (
        Experiment("sinusoid", "sinusoidal path (27)", paper_sinusoid),
        Experiment("two_frequency", "two-frequency path (28)", paper_two_frequency),
        Experiment("step", "two-level step path (29)", _step_path, start_on_path=False),
        Experiment("disturbance", "path (27) with a 0.4 N pulse on link 2, 1.0–1.4 s", paper_sinusoid,
                   disturbances=(PAPER_DISTURBANCE,)),
    )
}
# Opt-in ablations (evaluate.py --only NAME), NMPCs only.
ABLATIONS = {
    e.name: e
    for e in (
        Experiment("step_smoothed", f"step path (29), NMPCs tracking a reference trajectory (α = {STEP_REFERENCE_SMOOTHING})",
                   _step_path, start_on_path=False, reference_smoothing=STEP_REFERENCE_SMOOTHING, nmpc_only=True),
        Experiment("sinusoid_link1", "path (27), NMPC on link 1 only, legs 2–6 held (the paper's variant)",
                   paper_sinusoid, fixed_forces=(2, 3, 4, 5, 6), nmpc_only=True),
    )
}


@dataclass
class Run:
    """One controller (its registry identifier) on one experiment; ``label`` is what the tables and
    figures show (default: the registered label; an unregistered name shows as itself)."""

    experiment: str
    controller: str
    result: ClosedLoopResult
    metrics: dict[str, Any] = field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        if not self.label:
            self.label = next((s.label for s in controller_specs() if s.name == self.controller), self.controller)


def initial_state(exp: Experiment, ref: Trajectory) -> tuple[torch.Tensor, torch.Tensor]:
    if exp.start_on_path:
        return ref.pose[:1].clone(), ref.pose_dot[:1].clone()
    home = torch.tensor([HOME_POSE], dtype=torch.float64)
    return home, torch.zeros_like(home)


def prehistory(exps: Sequence[Experiment], plant: StewartParams, dt: float, samples: int) -> tuple[torch.Tensor, ...]:
    """Poses ``y(−L) … y(−1)`` and forces ``u(−L) … u(−1)`` (each (len(exps), L, 6)) before each
    experiment's start: the path's own past (at rest at the initial pose for a run that does not
    start on its path) and ``u(τ)`` = the inverse-dynamics force at ``τ + 1``
    (:func:`~hcdrnn.control.registry.path_prehistory`), so ``u(−1)`` is the force the NMPCs assume
    at the first step."""
    poses, forces = [], []
    for e in exps:
        ref = e.sample(dt, before=samples)
        if e.start_on_path:
            q, qd, qdd = (x[: samples + 1] for x in (ref.pose, ref.pose_dot, ref.pose_ddot))
        else:
            q = torch.tensor([HOME_POSE], dtype=torch.float64).expand(samples + 1, 6)
            qd = qdd = torch.zeros_like(q)
        past = path_prehistory(q, qd, qdd, plant)
        poses.append(past[0])
        forces.append(past[1])
    return torch.stack(poses), torch.stack(forces)


def controller_factory(spec: ControllerSpec, resources: ControlResources) -> Callable[..., Any]:
    """``make(u_init, experiment=None)``: the controller ``spec`` built fresh for a run (or a batch
    of experiments, one per row); an NMPC takes the experiments' reference smoothing, fixed forces
    and pre-history (``resources.setup``)."""
    def make(u0, exp: Experiment | Sequence[Experiment] | None = None):
        if not spec.nmpc:
            return spec.build(resources)
        rows = [exp] if isinstance(exp, Experiment) else list(exp or [Experiment("default", "", paper_sinusoid)])
        fixed = {e.fixed_forces for e in rows}
        if len(fixed) > 1:
            raise ConfigError(f"one batch of experiments needs one set of fixed forces, got {sorted(fixed)}")
        samples = resources.setup.prehistory
        past = prehistory(rows, resources.plant, resources.dt, samples) if samples and spec.prehistory else None
        return spec.build(resources, initial_force=u0, reference_smoothing=[e.reference_smoothing for e in rows],
                          fixed_forces=fixed.pop(), prehistory=past)
    return make


def controller_factories(plant: StewartParams, models: dict[str, torch.nn.Module], dataset: Dataset | None,
                         dt: float = 0.01, setup: NMPCSetup = NMPCSetup()) -> dict[str, Callable[..., Any]]:
    """Identifier -> ``make(u_init, experiment=None)`` (:func:`controller_factory`) of every registered
    controller whose resources are here, in the registry's order.

    ``models`` maps control checkpoint names (``hcdrnn_hp10``, …) to trained predictor arrays; the
    ARX and TS fuzzy models are fitted on the dataset's training split on first use, then shared by
    every run; the oracle uses the true plant.
    """
    resources = ControlResources(plant, dt, models, dataset, setup)
    return {s.name: controller_factory(s, resources) for s in controller_specs() if resources.has(s)}


def initial_conditions(exp: Experiment, ref: Trajectory, plant: StewartParams) -> tuple[torch.Tensor, ...]:
    """Initial pose, rate and force ``u(−1)`` (each (1, 6)) of an experiment
    (:func:`~hcdrnn.control.registry.initial_force`: on a path, the force of its acceleration)."""
    q0, qd0 = initial_state(exp, ref)
    return q0, qd0, initial_force(plant, q0, qd0, ref.pose_ddot[:1] if exp.start_on_path else None)


def run_experiment(exp: Experiment, make, plant: StewartParams, dt: float = 0.01,
                   preview: int = PATH_PREVIEW, steps: int | None = None) -> ClosedLoopResult:
    """One controller on one experiment; the run stops where the plant leaves its workspace. The
    controller sees ``preview`` samples of the path's formula past its end (the run stops at the end,
    or after its first ``steps`` samples)."""
    ref = exp.path(dt)
    q0, qd0, u0 = initial_conditions(exp, ref, plant)
    config = ClosedLoopConfig(dt=dt, substeps=PLANT_SUBSTEPS, disturbances=exp.disturbances)
    return run_closed_loop(plant, make(u0, exp), exp.sample(dt, after=preview), config, initial_pose=q0,
                           initial_rate=qd0, stop_on_failure=True, steps=len(ref) if steps is None else steps)


def run_experiments(exps: Sequence[Experiment], makes: dict[str, Callable], plant: StewartParams,
                    dt: float = 0.01, preview: int = PATH_PREVIEW) -> dict[str, list[ClosedLoopResult]]:
    """Several controllers on several experiments as *one* batched closed loop, cut apart.

    Row ``(c, b)`` is controller ``c`` on experiment ``b`` (a :class:`~hcdrnn.control.ControllerBank`):
    it follows that path (its formula continued for ``preview`` samples past its end, then held at
    that last pose: the rows past their own end are cut off), starts from its initial state and
    feels its own disturbances; a row that leaves the workspace stops alone (``mask_failures``).
    Each result is cut to its experiment's length, or to the sample where it left the workspace, as
    :func:`run_experiment` would stop it. Rows are independent, so each equals the single run to
    rounding; the batch costs about one run of the longest path per controller plus *one* plant
    simulation, since small tensor operations cost per call, not per row. A controller's solve
    time per step covers its ``len(exps)`` rows at once.
    """
    refs = [e.path(dt) for e in exps]
    longer = [e.sample(dt, after=preview) for e in exps]
    steps, n, k = max(len(r) for r in refs), max(len(r) for r in longer), len(makes)

    def padded(x: torch.Tensor, hold: bool) -> torch.Tensor:  # (N, 6) -> (n, 6): last pose held, rates 0
        tail = x[-1:] if hold else torch.zeros_like(x[-1:])
        return torch.cat([x, tail.expand(n - len(x), 6)])

    stack = lambda xs: torch.stack(xs).repeat(k, 1, 1)  # noqa: E731 - (k·B, n, 6), controller-major
    batch = Trajectory(torch.arange(n, dtype=torch.float64) * dt, stack([padded(r.pose, True) for r in longer]),
                       stack([padded(r.pose_dot, False) for r in longer]),
                       stack([padded(r.pose_ddot, False) for r in longer]), "batch")
    q0, qd0, u0 = (torch.cat(x) for x in zip(*(initial_conditions(e, r, plant) for e, r in zip(exps, refs))))
    bank = ControllerBank({name: make(u0, exps) for name, make in makes.items()}, rows=len(exps))
    result = run_closed_loop(plant, bank, batch, ClosedLoopConfig(dt=dt, substeps=PLANT_SUBSTEPS),
                             initial_pose=q0.repeat(k, 1), initial_rate=qd0.repeat(k, 1), mask_failures=True,
                             row_disturbances=[e.disturbances for e in exps] * k, steps=steps)
    out: dict[str, list[ClosedLoopResult]] = {}
    for c, name in enumerate(makes):
        infos = [i.extra["controllers"][name] for i in result.infos]
        out[name] = []
        for b, ref in enumerate(refs):
            row = c * len(exps) + b
            m = min(len(ref), int(result.valid[row].sum()))  # samples up to the end or the failure
            cut = lambda x: x[row : row + 1, :m]  # noqa: E731
            failure = result.row_failures[row] if m < len(ref) else None
            out[name].append(ClosedLoopResult(result.t[:m], cut(result.pose), cut(result.pose_dot), cut(result.pose_ref),
                                              cut(result.forces), cut(result.requested),
                                              int(result.row_violations[row]), infos[:m], failure))
    return out


def metrics(result: ClosedLoopResult) -> dict[str, Any]:
    """IAE per axis (eq. 25), error range, effort, constraint violations, solve times."""
    err = result.error[0].numpy()  # (N, 6)
    forces = result.forces[0].numpy()
    times = np.array([i.solve_time for i in result.infos]) * 1e3
    row: dict[str, Any] = {f"IAE {a}": float(np.abs(err[:, i]).mean()) for i, a in enumerate(POSE_NAMES)}
    row["IAE xyz"] = float(np.abs(err[:, :3]).mean())
    early = result.t.numpy() < START_TRANSIENT - 1e-9
    for key, part in ((f"IAE xyz t < {START_TRANSIENT} s", early), (f"IAE xyz t >= {START_TRANSIENT} s", ~early)):
        row[key] = float(np.abs(err[part, :3]).mean()) if part.any() else float("nan")
    for i, a in enumerate(POSE_NAMES[:3]):
        row[f"e{a} min"], row[f"e{a} max"] = float(err[:, i].min()), float(err[:, i].max())
    row["effort |dF| (N)"] = float(np.abs(np.diff(forces, axis=0)).sum(-1).mean())
    row["F min (N)"], row["F max (N)"] = float(forces.min()), float(forces.max())
    row["force violations"] = int(result.violations)
    row["fallbacks"] = int(sum(i.fallback for i in result.infos))
    row["solve mean (ms)"], row["solve p99 (ms)"] = float(times.mean()), float(np.percentile(times, 99))
    return row


def error_range_table(runs: list[Run], experiment: str) -> pd.DataFrame:
    """Tables 3 and 4: [min, max] of the tracking error on x, y, z (m); diverged runs are marked."""
    def cell(r: Run, a: str) -> str:
        text = f"[{r.metrics[f'e{a} min']:.3e}, {r.metrics[f'e{a} max']:.3e}]"
        return text + (f" until divergence at {float(r.result.t[-1]):.2f} s" if r.result.failure else "")

    rows = {r.label: {a: cell(r, a) for a in "xyz"} for r in runs if r.experiment == experiment}
    return pd.DataFrame.from_dict(rows, orient="index").rename_axis("controller")


def effort_table(runs: list[Run]) -> pd.DataFrame:
    """Control effort (mean Σ|ΔF| over the legs per sample, N) of every controller on every experiment;
    a run that left the workspace shows when."""
    def cell(r: Run):
        return f"diverged at {float(r.result.t[-1]):.2f} s" if r.result.failure else r.metrics["effort |dF| (N)"]

    df = pd.DataFrame([{"controller": r.label, "experiment": r.experiment, "effort": cell(r)} for r in runs])
    return df.pivot(index="controller", columns="experiment", values="effort")


def iae_table(runs: list[Run]) -> pd.DataFrame:
    """Table 6: IAE over x, y, z (m) of every controller on every experiment; a run that left the
    workspace shows when, not an IAE over its truncated record."""
    def cell(r: Run):
        return f"diverged at {float(r.result.t[-1]):.2f} s" if r.result.failure else r.metrics["IAE xyz"]

    df = pd.DataFrame([{"controller": r.label, "experiment": r.experiment, "IAE": cell(r)} for r in runs])
    return df.pivot(index="controller", columns="experiment", values="IAE")
