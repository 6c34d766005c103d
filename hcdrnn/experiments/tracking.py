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

import functools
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
from hcdrnn.control.baselines import ComputedTorqueController, PIDController, SlidingModeController
from hcdrnn.control.fuzzy import fit_ts_fuzzy
from hcdrnn.control.nmpc import NMPCController, NMPCProblem
from hcdrnn.control.predictors import ArrayPredictor, HistoryModelPredictor, LinearPredictor, PlantPredictor, fit_arx
from hcdrnn.data.dataset import Dataset
from hcdrnn.errors import ConfigError
from hcdrnn.plant.dynamics import inverse_dynamics
from hcdrnn.plant.params import StewartParams
from hcdrnn.plant.trajectories import HOME_POSE, POSE_NAMES, Trajectory, paper_sinusoid, paper_step, paper_two_frequency


# (H_p, H_u) of the NMPCs, from the horizon study on the tuning paths (bench/nmpc_formulation.py,
# docs/nmpc-formulation.md) [J]. Learned models (arrays, ARX, TS fuzzy): H_p < 10 leaves the workspace
# (H_p = 3) or errs 20× more (H_p = 5) on the tuning steps; at H_p = 10 the smooth-path IAE at
# H_u = 5 is within 3 % of its H_u = 10 value (H_u = 2: 2.5–3.5× higher; H_u = 3: +7–13 % for the
# ARX, TS fuzzy and MLP models), and H_u = 5 errs 32 % less than H_u = 10 on the steps. The oracle is
# best at H_p = H_u = 10 (1.9e-8 m on the tuning path, against 1.1e-6 at (10, 5) and 5.5e-7 at the
# former (3, 2)).
HISTORY_MODEL_HP = 10
LEARNED_HORIZONS = (HISTORY_MODEL_HP, 5)
ORACLE_HORIZONS = (10, 10)
NMPC_ITERATIONS = 1  # Gauss–Newton iterations per sample: the real-time iteration [J]
# Samples of the path's own past (poses, and inverse-dynamics forces along it) that the NMPCs'
# predictors start from, the recurrent arrays' state warmed along them [J]; 0: the plant at rest
PREHISTORY_SAMPLES = 20
# Reference samples past a path's end that every controller sees: the path's formula continued [J]
PATH_PREVIEW = 10
START_TRANSIENT = 0.2  # s: the metrics give the IAE before and after it apart
# The arrays predict from their initial recurrent state at every step [J]: carried along the closed
# loop, the DRNN family's state feeds each applied force back into the next prediction and the
# forces alternate (tuning path, H_p = 10, H_u = 2: HCDRNN effort 4.4 N, 67 % of force steps change
# sign; from the initial state 0.14 N, 2 %, the IAE 2 % lower; GRU unchanged or better).
ARRAY_STATE = "initial"
# κ of the NMPCs' offset-free disturbance estimate (integrating profile) [J]: on the tuning path at
# (10, 5) κ = 0.3 cuts the IAE 10× (ARX) and 5× (HCDRNN) with 2–3 % of force steps changing sign;
# κ = 0.5 gains ≤ 8 % more at 7–18 % sign changes; κ = 1 (the plain d(t)) chatters, 64–75 %, 7–8 N.
DISTURBANCE_GAIN = 0.3
# (n_y, n_u) of the ARX-MPC's model and of the control arrays (configs/*_hp10.toml) [J]: on the tuning
# paths at (10, 5), κ = 0.3, the ARX-MPC errs 1.33e-6 m at (3, 4), 1.42e-6 at (4, 4), 6.4e-6 at (2, 3);
# with the 0.3 N pulse 2.63e-6, 5.37e-6 (effort 0.79 N), 6.82e-6 (docs/nmpc-formulation.md §6).
ARX_LAGS = (3, 4)
STEP_REFERENCE_SMOOTHING = 0.9  # α of the reference trajectory in the step_smoothed ablation [J]
PLANT_SUBSTEPS = 1  # RK4 steps per sample of the simulated plant [J]
ORACLE_SUBSTEPS = PLANT_SUBSTEPS  # and inside the oracle's predictor: it predicts the plant exactly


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
    """One controller on one experiment."""

    experiment: str
    controller: str
    result: ClosedLoopResult
    metrics: dict[str, Any] = field(default_factory=dict)


def initial_state(exp: Experiment, ref: Trajectory) -> tuple[torch.Tensor, torch.Tensor]:
    if exp.start_on_path:
        return ref.pose[:1].clone(), ref.pose_dot[:1].clone()
    home = torch.tensor([HOME_POSE], dtype=torch.float64)
    return home, torch.zeros_like(home)


@dataclass(frozen=True)
class NMPCSetup:
    """How the NMPCs of :func:`controller_factories` are posed (defaults: the module's constants).

    ``horizons`` maps controller names to ``(H_p, H_u)``, overriding :data:`LEARNED_HORIZONS` and
    :data:`ORACLE_HORIZONS` (an array's H_p cannot exceed the levels it was trained for);
    ``prehistory`` is the number of the path's past samples the predictors start from (0: the plant
    at rest before t = 0); ``array_state`` and the disturbance estimate are those of
    :class:`~hcdrnn.control.ArrayPredictor` and :class:`~hcdrnn.control.NMPCController`.
    """

    horizons: dict[str, tuple[int, int]] = field(default_factory=dict)
    prehistory: int = PREHISTORY_SAMPLES
    array_state: str = ARRAY_STATE  # ArrayPredictor(state=…): "carry" or "initial"
    disturbance_gain: float = DISTURBANCE_GAIN  # κ of the offset-free estimate (0: off)
    disturbance_profile: str = "integrating"
    arx_lags: tuple[int, int] = ARX_LAGS  # (n_y, n_u) of the ARX-MPC's model

    def __post_init__(self) -> None:
        for name, hz in self.horizons.items():
            if len(hz) != 2 or not 1 <= int(hz[1]) <= int(hz[0]):
                raise ConfigError(f"horizons[{name!r}] must be (H_p, H_u) with 1 <= H_u <= H_p, got {hz}")
        if self.prehistory < 0:
            raise ConfigError(f"prehistory must be >= 0 samples, got {self.prehistory}")


def prehistory(exps: Sequence[Experiment], plant: StewartParams, dt: float, samples: int) -> tuple[torch.Tensor, ...]:
    """Poses ``y(−L) … y(−1)`` and forces ``u(−L) … u(−1)`` (each (len(exps), L, 6)) before each
    experiment's start: the path's own past (at rest at the initial pose for a run that does not
    start on its path) and ``u(τ)`` = the inverse-dynamics force at ``τ + 1``, so ``u(−1)`` is the
    force the NMPCs assume at the first step."""
    poses, forces = [], []
    for e in exps:
        ref = e.sample(dt, before=samples)
        if e.start_on_path:
            q, qd, qdd = (x[: samples + 1] for x in (ref.pose, ref.pose_dot, ref.pose_ddot))
        else:
            q = torch.tensor([HOME_POSE], dtype=torch.float64).expand(samples + 1, 6)
            qd = qdd = torch.zeros_like(q)
        poses.append(q[:-1])
        forces.append(inverse_dynamics(q[1:], qd[1:], qdd[1:], plant))
    return torch.stack(poses), torch.stack(forces)


def controller_factories(plant: StewartParams, models: dict[str, torch.nn.Module], dataset: Dataset | None,
                         dt: float = 0.01, setup: NMPCSetup = NMPCSetup()) -> dict[str, Callable[[torch.Tensor], Any]]:
    """Name -> ``make(u_init, experiment=None)``: every controller of the comparison, built fresh per run.

    ``models`` maps zoo names (``hcdrnn``, ``drnn``, ``mlp``, ``gru``, ``hcdrnn_paper``) to trained
    predictor arrays; the linear ARX and TS fuzzy models are fitted here on the dataset's training
    split; the oracle uses the true plant. The NMPCs take the experiment's reference smoothing, fixed
    forces and pre-history (``setup``); ``make.nmpc`` tells the NMPCs from the rest.
    """
    def nmpc(label, predictor, solver="gauss_newton", oracle=False):
        hp, hu = setup.horizons.get(label, ORACLE_HORIZONS if oracle else LEARNED_HORIZONS)

        def make(u0, exp: Experiment | Sequence[Experiment] | None = None):
            rows = [exp] if isinstance(exp, Experiment) else list(exp or [Experiment("default", "", paper_sinusoid)])
            fixed = {e.fixed_forces for e in rows}
            if len(fixed) > 1:
                raise ConfigError(f"one batch of experiments needs one set of fixed forces, got {sorted(fixed)}")
            model = predictor(hp)
            iterations = NMPC_ITERATIONS if solver == "gauss_newton" else None
            problem = NMPCProblem(model, hp=hp, hu=hu, solver=solver, iterations=iterations, fixed_forces=fixed.pop())
            smoothing = [e.reference_smoothing for e in rows]  # one per batch row
            past = prehistory(rows, plant, dt, setup.prehistory) if setup.prehistory and not oracle else None
            return NMPCController(problem, initial_force=u0, reference_smoothing=smoothing, prehistory=past,
                                  disturbance_gain=setup.disturbance_gain, disturbance_profile=setup.disturbance_profile)
        make.nmpc = True
        return make

    out: dict[str, Callable] = {}
    labels = {"hcdrnn": "HCDRNN-NMPC", "drnn": "DRNN-NMPC", "mlp": "MLP-NMPC", "gru": "GRU-NMPC",
              "hcdrnn_paper": "HCDRNN-NMPC (literal model)"}
    for name, label in labels.items():
        if name in models:
            out[label] = nmpc(label, lambda hp, m=models[name]: ArrayPredictor(m, hp=hp, state=setup.array_state))
    if "hcdrnn" in models:
        label = "HCDRNN-NMPC (paper solver)"
        out[label] = nmpc(label, lambda hp, m=models["hcdrnn"]: ArrayPredictor(m, hp=hp, state=setup.array_state),
                          solver="paper")
    if dataset is not None:  # fitted on first use only, then shared by every run
        train = functools.cache(lambda: [(torch.as_tensor(r.pose), torch.as_tensor(r.forces))
                                         for r in dataset.split("train")])
        arx = functools.cache(lambda: fit_arx(train(), *setup.arx_lags))
        fuzzy = functools.cache(lambda: fit_ts_fuzzy(train()))
        out["Linear MPC (ARX)"] = nmpc("Linear MPC (ARX)", lambda hp: LinearPredictor(arx().A, arx().B, arx().c, hp=hp))
        out["Fuzzy NMPC (TS)"] = nmpc("Fuzzy NMPC (TS)", lambda hp: HistoryModelPredictor(
            fuzzy().predict, hp=hp, n_u=fuzzy().config.n_u, n_y=fuzzy().config.n_y))
    out["Oracle NMPC (true plant)"] = nmpc("Oracle NMPC (true plant)",
                                           lambda hp: PlantPredictor(plant, dt, substeps=ORACLE_SUBSTEPS, hp=hp), oracle=True)
    out["PID"] = lambda u0, exp=None: PIDController(plant, dt=dt)
    out["Sliding mode"] = lambda u0, exp=None: SlidingModeController(plant)
    out["Computed torque (model-based)"] = lambda u0, exp=None: ComputedTorqueController(plant)
    return out


def is_nmpc(make: Callable) -> bool:
    """Whether a factory of :func:`controller_factories` builds an NMPC."""
    return getattr(make, "nmpc", False)


def _start(exp: Experiment, ref: Trajectory, plant: StewartParams) -> tuple[torch.Tensor, ...]:
    """Initial pose, rate and force ``u(−1)`` (each (1, 6)) of an experiment."""
    q0, qd0 = initial_state(exp, ref)
    u0 = inverse_dynamics(q0, qd0, ref.pose_ddot[:1] if exp.start_on_path else torch.zeros_like(q0), plant)
    return q0, qd0, u0


def run_experiment(exp: Experiment, make, plant: StewartParams, dt: float = 0.01,
                   preview: int = PATH_PREVIEW) -> ClosedLoopResult:
    """One controller on one experiment; the run stops where the plant leaves its workspace. The
    controller sees ``preview`` samples of the path's formula past its end (the run stops at the end)."""
    ref = exp.path(dt)
    q0, qd0, u0 = _start(exp, ref, plant)
    config = ClosedLoopConfig(dt=dt, substeps=PLANT_SUBSTEPS, disturbances=exp.disturbances)
    return run_closed_loop(plant, make(u0, exp), exp.sample(dt, after=preview), config, initial_pose=q0,
                           initial_rate=qd0, stop_on_failure=True, steps=len(ref))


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
    q0, qd0, u0 = (torch.cat(x) for x in zip(*(_start(e, r, plant) for e, r in zip(exps, refs))))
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

    rows = {r.controller: {a: cell(r, a) for a in "xyz"} for r in runs if r.experiment == experiment}
    return pd.DataFrame.from_dict(rows, orient="index").rename_axis("controller")


def effort_table(runs: list[Run]) -> pd.DataFrame:
    """Control effort (mean Σ|ΔF| over the legs per sample, N) of every controller on every experiment;
    a run that left the workspace shows when."""
    def cell(r: Run):
        return f"diverged at {float(r.result.t[-1]):.2f} s" if r.result.failure else r.metrics["effort |dF| (N)"]

    df = pd.DataFrame([{"controller": r.controller, "experiment": r.experiment, "effort": cell(r)} for r in runs])
    return df.pivot(index="controller", columns="experiment", values="effort")


def iae_table(runs: list[Run]) -> pd.DataFrame:
    """Table 6: IAE over x, y, z (m) of every controller on every experiment; a run that left the
    workspace shows when, not an IAE over its truncated record."""
    def cell(r: Run):
        return f"diverged at {float(r.result.t[-1]):.2f} s" if r.result.failure else r.metrics["IAE xyz"]

    df = pd.DataFrame([{"controller": r.controller, "experiment": r.experiment, "IAE": cell(r)} for r in runs])
    return df.pivot(index="controller", columns="experiment", values="IAE")
