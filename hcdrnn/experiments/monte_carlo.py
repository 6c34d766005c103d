"""Monte-Carlo closed-loop study: every controller over N randomised scenarios.

    python evaluate.py --monte-carlo configs/monte_carlo/default.toml [--backend local|ray] ...

A *scenario* is one closed-loop run on one path with its own true plant and its own perturbations:
platform mass and inertia scaled from the nominal (the controllers keep the **nominal** model: that
is the mismatch), Gaussian measurement noise on the pose and the pose rate, and one disturbance pulse
(amplitude, start, duration, link). A controller's scenarios run as **one batched closed loop**: one
:class:`~hcdrnn.plant.PlantBatch` simulation, one :class:`~hcdrnn.control.harness.PulseBatch`, per-row
noise and ``mask_failures`` (a scenario that leaves the workspace stops alone and counts as a
failure). Each controller × chunk of scenarios is one task for :func:`hcdrnn.parallel.run_tasks`,
so the study runs in this process, on a local process pool or on Ray, with the same numbers.

**Study file** (TOML, validated up front: unknown keys and bad ranges are a
:class:`~hcdrnn.errors.ConfigError` naming the key)::

    [study]
    scenarios = 200                 # N
    seed = 0
    path = "sinusoid"               # sinusoid (27), two_frequency (28) or step (29)
    duration = 1.0                  # s from t = 0 (a piece of the path; default: all of it)
    controllers = ["pid", ...]      # identifiers of hcdrnn.control.registry (list_controllers())
    chunk = 0                       # scenarios per task (0: all N in one task per controller)

    [ranges]                        # each: a number (fixed), [low, high] (uniform) or
    mass_scale = [0.8, 1.2]         # { low = , high = , distribution = "uniform" | "normal" }
    inertia_scale = [0.8, 1.2]      # (normal: mean (low+high)/2, std (high-low)/4, cut at low, high)
    noise_pose = [0.0, 1e-4]        # std, m and rad
    noise_rate = [0.0, 1e-3]        # std, m/s and rad/s
    disturbance_amplitude = [0.0, 2.0]   # N along the leg
    disturbance_start = [0.2, 0.6]       # s
    disturbance_duration = [0.1, 0.4]    # s (> 0)
    disturbance_leg = [1, 6]             # integers, uniform

**Draws.** Scenario ``i`` draws from its own generator ``numpy.random.default_rng([seed, i])``: one
uniform variate per range in the order above (mapped to the range, also for a fixed one), then a
noise seed; its noise sequences are ``torch.randn`` from that seed (pose first, then rate), times
its standard deviations. So scenario ``i`` is the same whatever ``N``, the chunking, the
controllers or the backend, and every controller meets the same scenarios (common random numbers).

**Metrics** per scenario: IAE on x, y, z and their mean (eq. 25: mean ``|R − Y|``) over the samples
the run recorded, force samples requested outside the bounds (saturated by the harness), and
whether and when the plant left the workspace. Per controller (Table 7): the median, 90th
percentile and worst IAE over the scenarios as empirical quantiles (inverted CDF, no interpolation)
with a failed scenario counted as worse than any other (a statistic that falls on one reads
"failed"), the failure count and the force-bound violations. Timings are in REPORT.md only, so that
the tables of two backends compare equal. The outputs name each controller by its registered label.
"""

from __future__ import annotations

import functools
import math
import os
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from hcdrnn.control.registry import check_controllers, get_controller
from hcdrnn.errors import ConfigError, HcdrnnError
from hcdrnn.experiments import REPORT_MARKERS
from hcdrnn.parallel import limit_threads

__all__ = [
    "DEFAULT_RANGES",
    "Range",
    "Scenario",
    "Study",
    "draw_scenarios",
    "load_study",
    "run_chunk",
    "run_study",
    "summary_table",
    "write_outputs",
]

PATHS = ("sinusoid", "two_frequency", "step")
DT = 0.01  # the control models were trained at t_s = 0.01 s


# ------------------------------------------------------------------------------------ study file
@dataclass(frozen=True)
class Range:
    """A scenario parameter: ``low == high`` is fixed; ``distribution`` "uniform" or "normal"."""

    low: float
    high: float
    distribution: str = "uniform"

    def map(self, u: float) -> float:
        """The value at uniform variate ``u`` in [0, 1)."""
        if self.low == self.high:
            return float(self.low)
        if self.distribution == "normal":  # truncated at ±2σ: inverse CDF of u mapped into [Φ(−2), Φ(2)]
            nd = statistics.NormalDist()
            lo, hi = nd.cdf(-2.0), nd.cdf(2.0)
            z = nd.inv_cdf(lo + u * (hi - lo))
            return float(min(max((self.low + self.high) / 2 + z * (self.high - self.low) / 4, self.low), self.high))
        return float(self.low + u * (self.high - self.low))

    def map_int(self, u: float) -> int:
        lo, hi = int(self.low), int(self.high)
        return lo + min(int(math.floor(u * (hi - lo + 1))), hi - lo)


# name -> (default range, lower limit, lower limit is strict, integer)
_RANGE_SPECS: dict[str, tuple[Range, float, bool, bool]] = {
    "mass_scale": (Range(0.8, 1.2), 0.0, True, False),
    "inertia_scale": (Range(0.8, 1.2), 0.0, True, False),
    "noise_pose": (Range(0.0, 1e-4), 0.0, False, False),
    "noise_rate": (Range(0.0, 1e-3), 0.0, False, False),
    "disturbance_amplitude": (Range(0.0, 2.0), -math.inf, False, False),
    "disturbance_start": (Range(0.2, 0.6), 0.0, False, False),
    "disturbance_duration": (Range(0.1, 0.4), 0.0, True, False),
    "disturbance_leg": (Range(1, 6), 1, False, True),
}
DEFAULT_RANGES = {k: v[0] for k, v in _RANGE_SPECS.items()}
DEFAULT_CONTROLLERS = ("hcdrnn_nmpc", "drnn_nmpc", "arx_mpc", "pid", "sliding_mode", "computed_torque")
_STUDY_KEYS = ("scenarios", "seed", "path", "duration", "controllers", "chunk", "title")


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    scenarios: int = 200
    seed: int = 0
    path: str = "sinusoid"
    duration: float | None = None  # s; None: the whole path
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS  # identifiers (hcdrnn.control.registry)
    chunk: int = 0  # scenarios per task; 0: all
    title: str = ""
    ranges: dict[str, Range] = field(default_factory=lambda: dict(DEFAULT_RANGES))
    source: str = ""  # the file it came from

    def chunks(self) -> list[tuple[int, int]]:
        """``[(first, stop), …]`` scenario index ranges, one per task."""
        size = self.chunk or self.scenarios
        return [(i, min(i + size, self.scenarios)) for i in range(0, self.scenarios, size)]


def _number(where: str, v: Any, *, integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where} must be a finite number, got {v!r}")
    if integer and float(v) != int(v):
        raise ConfigError(f"{where} must be an integer, got {v!r}")
    return float(v)


def _parse_range(name: str, value: Any, where: str) -> Range:
    _, floor, strict, integer = _RANGE_SPECS[name]
    key = f"{where}: ranges.{name}"
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - {"low", "high", "distribution"})
        if unknown:
            raise ConfigError(f"{key}: unknown key(s) {unknown}; valid: ['low', 'high', 'distribution']")
        if "low" not in value or "high" not in value:
            raise ConfigError(f"{key} needs both 'low' and 'high'")
        lo, hi = _number(f"{key}.low", value["low"], integer=integer), _number(f"{key}.high", value["high"], integer=integer)
        dist = value.get("distribution", "uniform")
        if dist not in ("uniform", "normal") or (integer and dist != "uniform"):
            allowed = ["uniform"] if integer else ["uniform", "normal"]
            raise ConfigError(f"{key}.distribution must be one of {allowed}, got {dist!r}")
    elif isinstance(value, (list, tuple)):
        if len(value) != 2:
            raise ConfigError(f"{key} must be [low, high], got {value!r}")
        lo, hi = (_number(f"{key}[{i}]", v, integer=integer) for i, v in enumerate(value))
        dist = "uniform"
    else:
        lo = hi = _number(key, value, integer=integer)
        dist = "uniform"
    if lo > hi:
        raise ConfigError(f"{key}: low {lo:g} is above high {hi:g}")
    if lo < floor or (strict and lo <= floor):
        raise ConfigError(f"{key}: values must be {'>' if strict else '≥'} {floor:g}, got low = {lo:g}")
    if integer and hi > 6:
        raise ConfigError(f"{key}: legs are 1..6, got high = {hi:g}")
    return Range(int(lo) if integer else lo, int(hi) if integer else hi, dist)


def parse_study(data: Mapping[str, Any], source: str = "<study>") -> Study:
    """Validate a study dict (the TOML's tables); see the module docstring for the keys."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: a study must be a table")
    unknown = sorted(set(data) - {"study", "ranges"})
    if unknown:
        raise ConfigError(f"{source}: unknown top-level key(s) {unknown}; valid: ['study', 'ranges']")
    st, rg = data.get("study", {}), data.get("ranges", {})
    for name, table in (("study", st), ("ranges", rg)):
        if not isinstance(table, Mapping):
            raise ConfigError(f"{source}: [{name}] must be a table")
    unknown = sorted(set(st) - set(_STUDY_KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {['study.' + k for k in unknown]}; valid: {list(_STUDY_KEYS)}")
    unknown = sorted(set(rg) - set(_RANGE_SPECS))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {['ranges.' + k for k in unknown]}; valid: {list(_RANGE_SPECS)}")
    kw: dict[str, Any] = {}
    for key, least, note in (("scenarios", 1, ""), ("seed", 0, ""), ("chunk", 0, " (0: no chunking)")):
        if key in st:
            value = _number(f"{source}: study.{key}", st[key], integer=True)
            if value < least:
                raise ConfigError(f"{source}: study.{key} must be ≥ {least}{note}, got {int(value)}")
            kw[key] = int(value)
    if "path" in st:
        if st["path"] not in PATHS:
            raise ConfigError(f"{source}: study.path must be one of {list(PATHS)}, got {st['path']!r}")
        kw["path"] = st["path"]
    if "duration" in st:
        duration = _number(f"{source}: study.duration", st["duration"])
        full = len(_full_path(kw.get("path", "sinusoid"))) * DT - DT
        if not 2 * DT <= duration <= full + 1e-9:
            raise ConfigError(f"{source}: study.duration must be in [{2 * DT:g}, {full:.4g}] s "
                              f"(the {kw.get('path', 'sinusoid')} path), got {duration:g}")
        kw["duration"] = duration
    if "title" in st:
        if not isinstance(st["title"], str):
            raise ConfigError(f"{source}: study.title must be a string")
        kw["title"] = st["title"]
    if "controllers" in st:
        names = st["controllers"]
        if isinstance(names, str) or not isinstance(names, Sequence) or not names \
                or not all(isinstance(c, str) for c in names):
            raise ConfigError(f"{source}: study.controllers must be a non-empty list of identifiers")
        check_controllers(names, f"{source}: study.controllers: ")
        if len(set(names)) != len(names):
            raise ConfigError(f"{source}: study.controllers lists a controller twice")
        kw["controllers"] = tuple(names)
    ranges = dict(DEFAULT_RANGES)
    for name, value in rg.items():
        ranges[name] = _parse_range(name, value, source)
    return Study(**kw, ranges=ranges, source=source)


def load_study(path: str | os.PathLike) -> Study:
    """Read and validate a study TOML file (:class:`ConfigError` naming the file and the key)."""
    from hcdrnn.fileio import read_toml

    return parse_study(read_toml(path, "study file", {"study": dict, "ranges": dict}), os.fspath(path))


# ------------------------------------------------------------------------------------ scenarios
@dataclass(frozen=True)
class Scenario:
    index: int
    mass_scale: float
    inertia_scale: float
    noise_pose: float
    noise_rate: float
    disturbance_amplitude: float
    disturbance_start: float
    disturbance_duration: float
    disturbance_leg: int
    noise_seed: int


def draw_scenarios(study: Study, indices: Sequence[int] | None = None) -> list[Scenario]:
    """Scenarios ``indices`` (default: all ``N``), each from its own seeded generator (module doc)."""
    out = []
    for i in range(study.scenarios) if indices is None else indices:
        rng = np.random.default_rng([study.seed, i])
        u = rng.random(len(_RANGE_SPECS))
        values = {}
        for (name, (_, _, _, integer)), ui in zip(_RANGE_SPECS.items(), u):
            r = study.ranges[name]
            values[name] = r.map_int(float(ui)) if integer else r.map(float(ui))
        out.append(Scenario(index=int(i), **values, noise_seed=int(rng.integers(2**31 - 1))))
    return out


@functools.cache
def _full_path(name: str):
    from hcdrnn.experiments.tracking import EXPERIMENTS

    return EXPERIMENTS[name].path(DT)


@functools.cache
def _previewed_path(name: str):
    """The path with its formula continued ``PATH_PREVIEW`` samples past its end (the experiments' rule)."""
    from hcdrnn.experiments.tracking import EXPERIMENTS, PATH_PREVIEW

    return EXPERIMENTS[name].sample(DT, after=PATH_PREVIEW)


def reference_path(study_path: str, duration: float | None):
    """The study's reference: the first ``duration`` s of the path (all of it for None)."""
    from hcdrnn.plant.trajectories import Trajectory

    ref = _full_path(study_path)
    if duration is None:
        return ref
    n = int(math.floor(duration / DT + 1e-9)) + 1
    return Trajectory(ref.t[:n], ref.pose[:n], ref.pose_dot[:n], ref.pose_ddot[:n], ref.name)


# ------------------------------------------------------------------------------------ one task
@functools.lru_cache(maxsize=4)
def _factory(controller: str, checkpoints: str, data: str):
    """The factory of ``controller`` (:func:`~hcdrnn.experiments.tracking.controller_factory`), loading
    only the checkpoints and dataset it needs; cached per process."""
    from hcdrnn.control.registry import ControlResources, load_control_models
    from hcdrnn.data.dataset import load_dataset
    from hcdrnn.experiments import tracking
    from hcdrnn.plant.params import default_params

    spec = get_controller(controller)
    models = load_control_models(checkpoints, spec.checkpoints)
    dataset = load_dataset(data) if spec.needs_dataset else None
    return tracking.controller_factory(spec, ControlResources(default_params(), DT, models, dataset))


def run_chunk(payload: dict[str, Any]) -> dict[str, Any]:
    """One task: ``payload["controller"]`` over the payload's scenarios as one batched closed loop.

    Module-level and picklable (for :func:`hcdrnn.parallel.run_tasks`). Returns ``{"rows": [per-scenario
    metric dicts], "seconds": wall time, "steps": control steps run}``.
    """
    from hcdrnn.control.harness import ClosedLoopConfig, Pulse, run_closed_loop
    from hcdrnn.experiments.tracking import EXPERIMENTS, PLANT_SUBSTEPS, initial_conditions
    from hcdrnn.plant.params import PlantBatch, default_params

    start = time.perf_counter()
    limit_threads(1)  # torch and NumPy's BLAS: many small ops, one thread is faster
    torch.manual_seed(0)
    scenarios = [Scenario(**s) for s in payload["scenarios"]]
    controller = payload["controller"]
    plant = default_params()
    ref = reference_path(payload["path"], payload["duration"])
    exp = EXPERIMENTS[payload["path"]]
    q0, qd0, u0 = initial_conditions(exp, ref, plant)
    make = _factory(controller, payload["checkpoints"], payload["data"])
    batch = len(scenarios)
    inertia = torch.tensor(plant.platform_inertia, dtype=torch.float64)
    plants = PlantBatch(plant, [plant.platform_mass * s.mass_scale for s in scenarios],
                        torch.stack([inertia * s.inertia_scale for s in scenarios]))
    pulses = [[Pulse(s.disturbance_leg, s.disturbance_amplitude, s.disturbance_start,
                     s.disturbance_start + s.disturbance_duration)] for s in scenarios]
    n = len(ref)
    noise_pose, noise_rate = torch.empty(batch, n, 6, dtype=torch.float64), torch.empty(batch, n, 6, dtype=torch.float64)
    for b, s in enumerate(scenarios):
        g = torch.Generator().manual_seed(s.noise_seed)
        noise_pose[b] = s.noise_pose * torch.randn(n, 6, generator=g, dtype=torch.float64)
        noise_rate[b] = s.noise_rate * torch.randn(n, 6, generator=g, dtype=torch.float64)
    ctrl = make(u0, exp)  # the experiment carries the NMPCs' reference smoothing and fixed forces
    config = ClosedLoopConfig(dt=DT, substeps=PLANT_SUBSTEPS)  # as the main experiments
    longer = _previewed_path(payload["path"])  # the controllers see the formula past the scored end
    result = run_closed_loop(plants, ctrl, longer, config, initial_pose=q0.expand(batch, 6),
                             initial_rate=qd0.expand(batch, 6), batch=batch, mask_failures=True,
                             row_disturbances=pulses, noise=(noise_pose, noise_rate), steps=n)
    err = result.error[..., :3].abs()  # (B, N, 3), NaN after a failure
    valid = result.valid
    count = valid.sum(1).clamp(min=1).to(err.dtype)
    per_axis = torch.where(valid[..., None], err, 0.0).sum(1) / count[:, None]  # (B, 3)
    emax = torch.where(valid[..., None], err, 0.0).amax(1)
    rows = []
    for b, s in enumerate(scenarios):
        reason = result.row_failures[b]
        steps = int(valid[b].sum())
        rows.append({
            "controller": get_controller(controller).label, "scenario": s.index,
            "IAE x": float(per_axis[b, 0]), "IAE y": float(per_axis[b, 1]), "IAE z": float(per_axis[b, 2]),
            "IAE xyz": float(per_axis[b].mean()), "max |e| xyz": float(emax[b].max()),
            "force violations": int(result.row_violations[b]),
            "failed": reason is not None,
            "failure time (s)": float(steps * DT) if reason is not None else math.nan,
            "failure": reason or "",
        })
    return {"rows": rows, "seconds": time.perf_counter() - start, "steps": len(result.infos)}


# ------------------------------------------------------------------------------------ the study
@dataclass
class StudyResult:
    study: Study
    scenarios: pd.DataFrame  # one row per scenario: the draws
    runs: pd.DataFrame  # one row per (controller, scenario): the metrics
    table: pd.DataFrame  # Table 7
    seconds: float  # wall time of the whole study
    task_seconds: dict[str, float]  # per task
    backend: str = "local"
    errors: dict[str, str] = field(default_factory=dict)  # failed tasks


def check_available(study: Study, checkpoints: str | os.PathLike, data: str | os.PathLike) -> None:
    """Raise :class:`ConfigError` before any task starts if a controller's checkpoint or the dataset is missing."""
    for c in study.controllers:
        for name in get_controller(c).checkpoints:
            path = Path(checkpoints) / name / "best.pt"
            if not path.exists():
                raise ConfigError(f"controller {c!r} needs the checkpoint {path}")
        if get_controller(c).needs_dataset and not Path(data).exists():
            raise ConfigError(f"controller {c!r} needs the dataset {data} (its model is fitted on it)")


def run_study(study: Study, *, checkpoints: str | os.PathLike = "checkpoints", data: str | os.PathLike = "data/stewart.h5",
              backend: str = "local", max_concurrent: int | None = None, ray_address: str | None = None,
              progress: bool = True) -> StudyResult:
    """Run every controller over the study's scenarios through :func:`hcdrnn.parallel.run_tasks`."""
    from hcdrnn.parallel import run_tasks

    check_available(study, checkpoints, data)
    start = time.perf_counter()
    scenarios = draw_scenarios(study)
    tasks = {}
    for c in study.controllers:
        label = get_controller(c).label
        for first, stop in study.chunks():
            key = label if len(study.chunks()) == 1 else f"{label} [{first}:{stop}]"
            tasks[key] = {"controller": c, "path": study.path, "duration": study.duration,
                          "checkpoints": os.fspath(checkpoints), "data": os.fspath(data),
                          "scenarios": [asdict(s) for s in scenarios[first:stop]]}
    outcomes = run_tasks(run_chunk, tasks, backend=backend, max_concurrent=max_concurrent, ray_address=ray_address,
                         progress=progress, desc="monte-carlo")
    rows, errors, seconds = [], {}, {}
    for key, oc in outcomes.items():
        seconds[key] = float(oc.seconds)
        if oc.ok:
            rows += oc.value["rows"]
        else:
            errors[key] = oc.error or "failed"
    if not rows:
        raise HcdrnnError(f"every Monte-Carlo task failed: {errors}")
    labels = [get_controller(c).label for c in study.controllers]
    order = {c: i for i, c in enumerate(labels)}
    runs = pd.DataFrame(rows)
    runs = runs.sort_values(["controller", "scenario"], key=lambda s: s.map(order) if s.name == "controller" else s)
    runs = runs.reset_index(drop=True)
    draws = pd.DataFrame([asdict(s) for s in scenarios]).rename(columns={"index": "scenario"})
    return StudyResult(study, draws, runs, summary_table(runs, labels), time.perf_counter() - start,
                       seconds, backend, errors)


def _quantile(values: np.ndarray, q: float) -> float:
    """Empirical quantile without interpolation; inf (a failure) stays inf."""
    return float(np.quantile(values, q, method="inverted_cdf"))


def summary_table(runs: pd.DataFrame, controllers: Sequence[str] = ()) -> pd.DataFrame:
    """Table 7: IAE distribution (median, p90, worst), failures and force violations per controller."""
    out = []
    names = [c for c in controllers if c in set(runs["controller"])] or list(dict.fromkeys(runs["controller"]))
    for c in names:
        r = runs[runs["controller"] == c]
        iae = np.where(r["failed"].to_numpy(bool), np.inf, r["IAE xyz"].to_numpy(float))
        cell = lambda v: "failed" if math.isinf(v) else v  # noqa: E731
        worst = int(r["scenario"].to_numpy()[int(np.argmax(iae))])
        out.append({"controller": c, "scenarios": len(r),
                    "IAE median (m)": cell(_quantile(iae, 0.5)), "IAE p90 (m)": cell(_quantile(iae, 0.9)),
                    "IAE worst (m)": cell(float(iae.max())), "worst scenario": worst,
                    "failures": int(r["failed"].sum()), "force violations": int(r["force violations"].sum())})
    return pd.DataFrame(out).set_index("controller")


# ------------------------------------------------------------------------------------ outputs
def box_plot(runs: pd.DataFrame, controllers: Sequence[str], title: str):
    """Figure 14: IAE over the scenarios, one box per controller (failed scenarios counted under the name)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(controllers)), 4.2))
    data, labels = [], []
    for c in controllers:
        r = runs[runs["controller"] == c]
        ok = r[~r["failed"].astype(bool)]["IAE xyz"].to_numpy(float)
        data.append(ok if len(ok) else np.array([np.nan]))
        labels.append(f"{c}\n({int(r['failed'].sum())}/{len(r)} failed)")
    ax.boxplot(data, whis=1.5, showfliers=True)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7, rotation=20, ha="right")
    ax.set_yscale("log")
    ax.set_ylabel("IAE over x, y, z (m, eq. 25)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    return fig


def report_section(res: StudyResult, table_md: str) -> str:
    st = res.study
    r = st.ranges
    span = lambda k, unit="": (f"{r[k].low:g}{unit}" if r[k].low == r[k].high else  # noqa: E731
                               f"{r[k].low:g}–{r[k].high:g}{unit}" + (" (normal)" if r[k].distribution == "normal" else ""))
    duration = f"{st.duration:g} s" if st.duration is not None else "the whole path"
    lines = [
        REPORT_MARKERS[0],
        f"## Monte-Carlo study{': ' + st.title if st.title else ''}",
        "",
        f"`python evaluate.py --monte-carlo {st.source}`: {st.scenarios} scenarios (seed {st.seed}) per controller on "
        f"the {st.path} path ({duration}), each controller's scenarios as one batched closed loop. Per scenario: platform "
        f"mass × {span('mass_scale')} and inertia × {span('inertia_scale')} of the nominal plant, which the controllers "
        f"keep; measurement noise std {span('noise_pose')} (pose) and {span('noise_rate')} (rate); one pulse of "
        f"{span('disturbance_amplitude', ' N')} on link {span('disturbance_leg')}, from {span('disturbance_start', ' s')} "
        f"for {span('disturbance_duration', ' s')}.",
        "",
        table_md.strip(),
        "",
        "![Figure 14](fig14_monte_carlo.png)",
        "",
        f"Per-scenario draws and metrics: `monte_carlo_scenarios.csv`, `monte_carlo_runs.csv`. Wall time "
        f"{res.seconds:.0f} s on the {res.backend} backend; per task: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in res.task_seconds.items()) + ".",
    ]
    if res.errors:
        lines += ["", "Tasks that failed (their rows are absent): "
                  + "; ".join(f"{k}: {v}" for k, v in res.errors.items()) + "."]
    lines.append(REPORT_MARKERS[1])
    return "\n".join(lines) + "\n"


def insert_section(report: Path, section: str) -> Path:
    """Insert or replace the Monte-Carlo section of ``report`` between the markers (atomically)."""
    from hcdrnn.output import write_text

    text = report.read_text(encoding="utf-8") if report.exists() else ""
    begin, end = text.find(REPORT_MARKERS[0]), text.find(REPORT_MARKERS[1])
    if begin >= 0 and end > begin:
        new = text[:begin] + section.rstrip("\n") + text[end + len(REPORT_MARKERS[1]):]
    elif text:
        new = text.rstrip("\n") + "\n\n" + section
    else:
        new = section
    return write_text(report, new if new.endswith("\n") else new + "\n")


def write_outputs(res: StudyResult, out: str | os.PathLike) -> Path:
    """Table 7 (.md/.csv), the per-scenario CSVs, Figure 14 and the REPORT.md section; return REPORT.md."""
    from hcdrnn.output import atomic_write, save_figure, write_table

    out = Path(out)
    st = res.study
    notes = ["IAE: mean |R − Y| over x, y, z (eq. 25) per scenario; median, p90 and worst are empirical quantiles "
             "over the scenarios with a failed scenario ranked worst (a statistic on one reads 'failed').",
             "Failures: scenarios whose plant left the workspace (the run of that scenario stops there).",
             "Force violations: force samples a controller requested outside [0, 16] N (saturated by the harness).",
             "The controllers keep the nominal plant model; the plant's mass and inertia vary per scenario."]
    md = write_table(out, "table7_monte_carlo", res.table,
                     f"Table 7: Monte-Carlo IAE over {st.scenarios} scenarios ({st.path} path)", notes)
    atomic_write(out / "monte_carlo_runs.csv", lambda tmp: res.runs.to_csv(tmp, index=False))
    atomic_write(out / "monte_carlo_scenarios.csv", lambda tmp: res.scenarios.to_csv(tmp, index=False))
    names = [c for c in (get_controller(i).label for i in st.controllers) if c in set(res.runs["controller"])]
    save_figure(box_plot(res.runs, names, f"Monte-Carlo IAE, {st.scenarios} scenarios, {st.path} path"),
                out / "fig14_monte_carlo.png")
    return insert_section(out / "REPORT.md", report_section(res, md))


def run_monte_carlo(study_file: str | os.PathLike, *, checkpoints="checkpoints", data="data/stewart.h5",
                    out="results", backend="local", max_concurrent=None, ray_address=None, progress=True) -> Path:
    """``evaluate.py --monte-carlo``: load, run, write; return the path of REPORT.md."""
    study = load_study(study_file)
    res = run_study(study, checkpoints=checkpoints, data=data, backend=backend, max_concurrent=max_concurrent,
                    ray_address=ray_address, progress=progress)
    return write_outputs(res, out)
