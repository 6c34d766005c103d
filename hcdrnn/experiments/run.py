"""The evaluation pipeline behind ``evaluate.py``: checkpoints in, tables, figures and REPORT.md out."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch
from tqdm.auto import tqdm

from hcdrnn.control.nmpc import NMPCProblem
from hcdrnn.control.registry import (
    CONTROL_SUFFIX,
    check_controllers,
    controller_specs,
    get_controller,
    load_control_models,
)
from hcdrnn.data.dataset import load_dataset
from hcdrnn.errors import ConfigError
from hcdrnn.experiments import REPORT_MARKERS, figures, paper, prediction, tracking
from hcdrnn.output import save_figure, write_table, write_text
from hcdrnn.parallel import run_tasks
from hcdrnn.plant.params import default_params

PREDICTION_STAGES = ("table1", "table2", "table5", "fig5")
CLOSED_LOOP = {**tracking.EXPERIMENTS, **tracking.ABLATIONS}  # stage name -> Experiment
STAGES = PREDICTION_STAGES + tuple(CLOSED_LOOP)
DEFAULT_STAGES = PREDICTION_STAGES + tuple(tracking.EXPERIMENTS)  # the ablations are opt-in
# Controllers drawn in the path and force figures (all are in the tables).
FIGURE_CONTROLLERS = ("hcdrnn_nmpc", "drnn_nmpc", "arx_mpc", "oracle_nmpc", "pid", "sliding_mode")


@dataclass(frozen=True)
class EvalOptions:
    checkpoints: Path = Path("checkpoints")
    data: Path = Path("data/stewart.h5")
    out: Path = Path("results")
    only: tuple[str, ...] = ()  # stages (PREDICTION_STAGES and CLOSED_LOOP names); empty: DEFAULT_STAGES
    controllers: tuple[str, ...] = ()  # controller identifiers (hcdrnn.control.registry); empty: all available
    progress: bool = True
    # where the closed-loop runs go (hcdrnn.parallel; one task per group of controllers, as many
    # groups as workers): worker processes (None: the CPU count; 1: this process), local or on Ray
    max_concurrent: int | None = None
    backend: str = "local"
    ray_address: str | None = None

    def stages(self) -> tuple[str, ...]:
        unknown = sorted(set(self.only) - set(STAGES))
        if unknown:
            raise ConfigError(f"unknown --only name(s) {unknown}; choose from {list(STAGES)}")
        return tuple(s for s in STAGES if s in (self.only or DEFAULT_STAGES))


# Zoo members each prediction stage reads (any one of them is enough for the stage to write something).
STAGE_MODELS = {"table1": tuple(prediction.TABLE1_SIZES), "table2": tuple(prediction.ZOO),
                "table5": tuple(prediction.ZOO), "fig5": ("hcdrnn",)}


def check_checkpoints(opts: EvalOptions) -> None:
    """Raise :class:`ConfigError`, before any work, when the run cannot write what it was asked for:
    ``opts.checkpoints`` is not a directory, a selected controller is not registered or its control
    checkpoint is missing, the directory holds no checkpoint of the zoo while a selected stage reads
    checkpoints, or no selected stage has what it needs. Checks that ``CHECKPOINTS/<name>/best.pt``
    exist; loading them checks them."""
    stages, where = opts.stages(), f"--checkpoints {str(opts.checkpoints)!r}"
    if not opts.checkpoints.is_dir():
        raise ConfigError(f"{where}: no such directory")
    selected = [get_controller(c) for c in check_controllers(opts.controllers, "--controllers: ")]
    control = [c for s in controller_specs() for c in s.checkpoints]
    names = list(dict.fromkeys([*prediction.ZOO, *control]))
    found = {n for n in names if (opts.checkpoints / n / "best.pt").is_file()}
    learned = [s for s in selected if s.checkpoints]
    for spec in learned:
        for c in spec.checkpoints:
            path = opts.checkpoints / c / "best.pt"
            if not path.is_file():
                raise ConfigError(f"--controllers {spec.name!r} needs the checkpoint {str(path)!r}, which is missing")
    reads = [s for s in stages if s in PREDICTION_STAGES or not opts.controllers or learned]
    if reads and not found:
        raise ConfigError(f"{where}: no checkpoint of the model zoo (looked for <name>/best.pt, name in {names}); "
                          f"the stages {reads} read them")
    usable = [s for s in stages if s not in PREDICTION_STAGES or found & set(STAGE_MODELS[s])]
    if not usable:
        raise ConfigError(f"{where}: nothing to evaluate: the stages {list(stages)} need one of "
                          f"{sorted({m for s in stages for m in STAGE_MODELS[s]})}, found only {sorted(found)}")


def run_evaluation(opts: EvalOptions) -> Path:
    """Run the selected stages; write ``results/`` and return the path of ``REPORT.md``."""
    stages = opts.stages()
    check_checkpoints(opts)
    dataset = load_dataset(opts.data)
    zoo, missing = prediction.load_zoo(opts.checkpoints)
    sections: list[str] = []
    predictions = [s for s in stages if s in PREDICTION_STAGES]
    bar = tqdm(predictions, desc="prediction", unit="stage", disable=not opts.progress or not predictions)
    for stage in bar:
        bar.set_postfix_str(stage)
        sections.append(_prediction_stage(stage, zoo, dataset, opts.out))
    experiments = [s for s in stages if s in CLOSED_LOOP]
    if experiments:
        runs, failures = _closed_loop_runs(opts, experiments, dataset)
        sections.append(_tracking_outputs(runs, opts.out))
        if failures:
            sections.append("## Runs that failed\n\n" + "\n".join(f"- {f}" for f in failures) + "\n")
    report = _report(sections, missing, dataset) + _kept_monte_carlo(opts.out / "REPORT.md")
    return write_text(opts.out / "REPORT.md", report)


def _kept_monte_carlo(report: Path) -> str:
    """The Monte-Carlo section of an existing REPORT.md (``evaluate.py --monte-carlo``), kept on a rerun."""
    begin, end = REPORT_MARKERS
    text = report.read_text() if report.exists() else ""
    i, j = text.find(begin), text.find(end)
    return "\n\n" + text[i : j + len(end)] + "\n" if 0 <= i < j else ""


# ------------------------------------------------------------------------------ prediction
def _prediction_stage(stage: str, zoo, dataset, out: Path) -> str:
    if not zoo:
        return f"## {stage}\n\nSkipped: no checkpoints found.\n"
    units = "MSE in normalised pose units (each axis divided by its training-data scale), mean over the six outputs."
    if stage == "table1":
        return write_table(out, "table1", prediction.table1(zoo, dataset),
                           "Table 1: hidden-layer size against training MSE and time (HCDRNN array)",
                           [units, "Training time: wall time to the best epoch on one CPU thread, training and "
                                   "evaluation included; the paper's time is MATLAB's, on unknown hardware.",
                            "Paper: 27 neurons shows 9.65e-8, probably a typo for 9.65e-5 (docs/paper.md §7)."])
    if stage == "table2":
        return write_table(out, "table2", prediction.table2(zoo, dataset),
                           "Table 2: k-step-ahead MSE on the sinusoidal path (27)",
                           [units, "The paper's Table 2 lost its values in the OCR; nothing to compare with."])
    if stage == "table5":
        text = write_table(out, "table5", prediction.table5(zoo, dataset),
                           "Table 5: DRNN against HCDRNN (train and test), with the MLP and GRU baselines",
                           [units, "Paper: DRNN step-3 training MSE 9.10e-1 is probably 9.10e-3 (docs/paper.md §7). "
                                   "The paper's normalisation is unknown, so its values are not in our units."])
        scores = prediction.table5_scores(zoo, dataset)
        return text + "\n" + write_table(
            out, "table5_scores", scores,
            "Table 5b: k-step MSE on the test split, recorded forces and random plans (planning score)",
            [units.replace("its training-data scale", "the spread of the fitted training poses"),
             "test k: the recorded forces; planning k: from every test origin a seeded random force plan "
             "(0-16 N, ±2 N/sample, independent of the state) drives the true plant; the model predicts its response.",
             "ARX: least squares on the training trajectories less the validation set; the best window "
             "(n_y, n_u <= 4) is chosen on the validation set."]) + "\n" + _prediction_targets(scores, zoo)
    if "hcdrnn" not in zoo:
        return "## Figure 5\n\nSkipped: no HCDRNN checkpoint.\n"
    save_figure(prediction.figure5(zoo["hcdrnn"]), out / "fig5_training.png")
    return "## Figure 5: training traces (HCDRNN, n = 7)\n\n![Figure 5](fig5_training.png)\n"


def _prediction_targets(scores: pd.DataFrame, zoo) -> str:
    """Table 5b against the targets: the best zoo member, and the HCDRNN array, at or below the best ARX."""
    members = [prediction.ZOO.get(n, n) for n in zoo]
    arx = scores.loc[[i for i in scores.index if str(i).startswith("ARX")]].min()
    best = scores.loc[members].min()
    lines = ["Against the targets (each column of Table 5b; ratio < 1: below the best least-squares ARX):", ""]
    rows = [("best zoo member", best)]
    if "hcdrnn" in zoo:
        rows.append((prediction.ZOO.get("hcdrnn", "hcdrnn"), scores.loc[prediction.ZOO.get("hcdrnn", "hcdrnn")]))
    for name, row in rows:
        ratio = row / arx
        verdict = "met" if bool((ratio <= 1).all()) else f"missed in {int((ratio > 1).sum())} of {len(ratio)} columns, by up to {float(ratio.max()) - 1:.2%}"
        lines.append(f"- {name} ≤ best ARX: {verdict} (ratios " + ", ".join(f"{v:.5g}" for v in ratio) + ")")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ tracking
def _controllers(opts: EvalOptions, dataset) -> dict:
    """Identifier -> factory (:func:`tracking.controller_factories`) of ``opts.controllers``, or of every
    registered controller whose control checkpoints are in ``opts.checkpoints``, in the registry's order."""
    present = lambda s: all((opts.checkpoints / c / "best.pt").exists() for c in s.checkpoints)  # noqa: E731
    if opts.controllers:
        specs = [get_controller(n) for n in check_controllers(opts.controllers, "--controllers: ")]
        for s in specs:
            if not present(s):
                raise ConfigError(f"controller {s.name!r} needs the control checkpoint(s) "
                                  f"{[str(opts.checkpoints / c / 'best.pt') for c in s.checkpoints]}")
    else:
        specs = [s for s in controller_specs() if present(s)]
    models = load_control_models(opts.checkpoints, [c for s in specs for c in s.checkpoints])
    factories = tracking.controller_factories(default_params(), models, dataset)
    return {k: v for k, v in factories.items() if k in {s.name for s in specs}}


def _closed_loop_runs(opts: EvalOptions, experiments: list[str], dataset) -> tuple[list[tracking.Run], list[str]]:
    """Every selected controller on every selected experiment, through :func:`hcdrnn.parallel.run_tasks`:
    the controllers split into one group per worker, balanced by their expected cost per step; each
    group's controllers and experiments run as one batched closed loop (:func:`run_controllers`)."""
    factories = _controllers(opts, dataset)
    workers = opts.max_concurrent or os.cpu_count() or 1
    groups: list[list[str]] = [[] for _ in range(min(workers, len(factories)))]
    load = [0.0] * len(groups)
    for name in sorted(factories, key=lambda n: -get_controller(n).cost):  # longest first
        g = load.index(min(load))
        groups[g].append(name)
        load[g] += get_controller(name).cost
    tasks = {" + ".join(get_controller(c).label for c in g): {
        "checkpoints": str(opts.checkpoints), "data": str(opts.data), "run": g, "experiments": experiments}
        for g in groups if g}
    outcomes = run_tasks(run_controllers, tasks, backend=opts.backend, max_concurrent=opts.max_concurrent,
                         ray_address=opts.ray_address, retries=0, progress=opts.progress, desc="closed loop")
    runs = [r for o in outcomes.values() if o.ok for r in o.value]
    runs.sort(key=lambda r: (experiments.index(r.experiment), list(factories).index(r.controller)))
    return runs, [f"{k}: {o.error}" for k, o in outcomes.items() if not o.ok]


def run_controllers(task: dict) -> list[tracking.Run]:
    """A group of controllers on the experiments (a task of :func:`_closed_loop_runs`; runs in a worker):
    all of them on every experiment with the same fixed forces as one batched loop
    (:func:`tracking.run_experiments`); the NMPC ablations only for the NMPCs."""
    opts = EvalOptions(Path(task["checkpoints"]), Path(task["data"]), controllers=tuple(task["run"]))
    factories = _controllers(opts, load_dataset(opts.data))
    batches: dict[tuple, list[str]] = {}
    for name in task["experiments"]:
        exp = CLOSED_LOOP[name]
        batches.setdefault((exp.fixed_forces, exp.nmpc_only), []).append(name)
    runs = []
    for (_, nmpc_only), names in batches.items():
        makes = {c: factories[c] for c in task["run"] if get_controller(c).nmpc or not nmpc_only}
        if not makes:
            continue
        torch.manual_seed(0)
        results = tracking.run_experiments([CLOSED_LOOP[n] for n in names], makes, default_params())
        runs += [tracking.Run(n, c, r, tracking.metrics(r)) for c, rs in results.items() for n, r in zip(names, rs)]
    return runs


def _tracking_outputs(runs: list[tracking.Run], out: Path) -> str:
    text = []
    by_exp: dict[str, dict] = {}
    for r in runs:
        by_exp.setdefault(r.experiment, {})[r.controller] = r.result
    detail = pd.DataFrame([{"experiment": r.experiment, "controller": r.label, **r.metrics,
                            "diverged": r.result.failure or ""} for r in runs])
    write_table(out, "closed_loop_metrics", detail.set_index("experiment"), "All closed-loop metrics")
    if "two_frequency" in by_exp:
        df = tracking.error_range_table(runs, "two_frequency")
        df.loc[f"paper ({get_controller('hcdrnn_nmpc').label})"] = [f"[{lo:.3e}, {hi:.3e}]" for lo, hi in paper.TABLE3.values()]
        text.append(write_table(out, "table3", df, "Table 3: tracking-error range (m) on x, y, z, two-frequency path (28)",
                                ["Error = reference − position over the whole run; a diverged run's range is up to its stop."]))
    if "step" in by_exp:
        text.append(write_table(out, "table4", tracking.error_range_table(runs, "step"),
                                "Table 4: tracking-error range (m) on x, y, z, two-level step path (29)",
                                ["The paper's Table 4 lost its values in the OCR; its text gives [-5.1, 5.5] (units unclear)."]))
    table6 = tracking.iae_table(runs)
    ids = {r.label: r.controller for r in runs}
    table6["paper IAE"] = [paper.TABLE6.get(ids[c]) for c in table6.index]
    text.append(write_table(out, "table6", table6, "Table 6: IAE (eq. 25, mean |R − Y| over x, y, z, m)",
                            ["The paper does not say on which experiment its single IAE per controller was measured."]))
    text.append(write_table(out, "table6_effort", tracking.effort_table(runs),
                            "Control effort (mean Σ|ΔF| over the six legs per sample, N)",
                            ["Beside Table 6: an NMPC that chatters shows here, not in the IAE."]))
    text.append(_differences(runs))
    text.append(_closed_loop_targets(runs))
    text.append(_figures(by_exp, {r.controller: r.label for r in runs}, out))
    return "\n".join(text)


def _setup() -> str:
    """How the closed-loop runs were set up (from the code's own constants, so it cannot drift)."""
    nmpc = {f.name: f.default for f in dataclasses.fields(NMPCProblem)}  # the experiments keep these defaults
    paper_k = NMPCProblem(None, solver="paper").iterations  # K when not given
    return "\n".join([
        "How these runs were set up (judgement calls, all configurable; docs/results.md gives the evidence):",
        "",
        f"- Learned-model NMPCs plan over (H_p, H_u) = {tracking.LEARNED_HORIZONS} on the arrays "
        f"`checkpoints/<name>{CONTROL_SUFFIX}` (all six pose lags per network) and on the ARX and TS fuzzy models; "
        f"the oracle over (H_p, H_u) = {tracking.ORACLE_HORIZONS} with the true dynamics "
        "(docs/nmpc-formulation.md: the horizon study, `bench/nmpc_formulation.py`).",
        f"- The NMPCs' predictors start from {tracking.PREHISTORY_SAMPLES} samples of the path's own past (poses and "
        "inverse-dynamics forces; at rest before the step path), not from a plant at rest; the arrays predict "
        f"with their recurrent state {'carried' if tracking.ARRAY_STATE == 'carry' else 'reset to the initial state every step'}. "
        f"The IAE is also given before and after t = {tracking.START_TRANSIENT} s (the start-up).",
        f"- End of a path: every controller sees the path's own formula continued past its end ({tracking.PATH_PREVIEW} "
        "samples); the run and its score stop at the end.",
        "- Offset-free disturbance estimate of the NMPCs: "
        + (f"on, κ = {tracking.DISTURBANCE_GAIN}." if tracking.DISTURBANCE_GAIN > 0 else "off."),
        f"- Gauss–Newton NMPCs run {tracking.NMPC_ITERATIONS} iteration per sample from the shifted previous plan "
        f"(the real-time iteration); the paper solver is eq. (19) with K = {paper_k}, η = {nmpc['eta']:g}.",
        "- Every NMPC tracks the paths as given, the raw steps of (29) included. Ablation `step_smoothed` "
        "(`python evaluate.py --only step_smoothed`): the NMPCs track the reference trajectory "
        f"r(t+k) = w(t+k) − α^k (w(t) − y(t)), α = {tracking.STEP_REFERENCE_SMOOTHING}, errors still against the raw steps.",
        "- All six forces are driven; the paper's link-1-only variant is the ablation `sinusoid_link1`.",
        f"- Forces in [{nmpc['u_min']:g}, {nmpc['u_max']:g}] N, |Δu| ≤ {nmpc['du_max']:g} N per sample, errors weighed "
        f"in {nmpc['y_scale'] * 1e3:g} mm (y_scale = {nmpc['y_scale']:.0e})".replace("e-0", "e-") + ".",
    ]) + "\n"


def _differences(runs: list[tracking.Run]) -> str:
    """Measured IAE on path (27) against the paper's single IAE per controller, with the ratios."""
    sin = {r.controller: r.metrics["IAE xyz"] for r in runs if r.experiment == "sinusoid" and not r.result.failure}
    label = {r.controller: r.label for r in runs}
    lines = ["## Where the closed-loop results differ from the paper", "", _setup()]
    compared = [(label[c], sin[c], paper.TABLE6[c]) for c in sin if c in paper.TABLE6]
    if compared:
        lines += ["IAE on path (27) (m, mean over x, y, z) against the paper's one IAE per controller (its experiment "
                  "is not stated):", ""]
        lines += [f"- {c}: measured {m:.2e}, paper {p:.2e}: {m / p:.3g}× the paper's" for c, m, p in compared]
    learned = sorted((m, label[c]) for c, m in sin.items() if get_controller(c).nmpc)
    if learned:
        lines += ["", "The predictive controllers on path (27), best first: "
                  + ", ".join(f"{c} {m:.2e}" for m, c in learned) + "."]
    oracle, hcdrnn = sin.get("oracle_nmpc"), sin.get("hcdrnn_nmpc")
    if oracle is not None and hcdrnn is not None:
        lines += ["", f"The NMPC that knows the true plant (the oracle, (H_p, H_u) = {tracking.ORACLE_HORIZONS}) "
                      f"reaches {oracle:.2e} m on path (27), {oracle / 2.9e-8:.3g}× the paper's HCDRNN-NMPC IAE "
                      f"(2.9e-8 m); the {label['hcdrnn_nmpc']} measured here reaches {hcdrnn:.2e} m, "
                      f"{hcdrnn / oracle:.3g}× the oracle and {hcdrnn / 2.9e-8:.3g}× the paper's. No learned model can beat the oracle on the "
                      "same plant and sampling, so the paper's figure needs a model about as good as the true plant "
                      "(docs/nmpc-formulation.md)."]
    return "\n".join(lines) + "\n"


def _closed_loop_targets(runs: list[tracking.Run], subject: str = "hcdrnn_nmpc") -> str:
    """The HCDRNN-NMPC against the closed-loop targets, per experiment: IAE ≤ 1/10 of PID's, effort ≤ 2×
    the oracle's, no force or rate violation and no fallback; its IAE against the oracle and the ARX-MPC."""
    got = {(r.experiment, r.controller): r for r in runs if not r.result.failure}
    exps = [e for e in dict.fromkeys(r.experiment for r in runs) if (e, subject) in got]
    if not exps:
        return ""
    lines = [f"## Against the targets ({get_controller(subject).label})", "",
             "| experiment | IAE ÷ PID's (≤ 0.1) | effort ÷ oracle's (≤ 2) | violations, fallbacks | IAE ÷ oracle's | IAE ÷ ARX-MPC's |",
             "|---|---|---|---|---|---|"]
    for e in exps:
        m = got[(e, subject)].metrics
        ratio = lambda other, key: (f"{m[key] / got[(e, other)].metrics[key]:.3g}"  # noqa: E731
                                    if (e, other) in got else "–")
        pid = ratio("pid", "IAE xyz")
        met = "" if pid == "–" else (" (met)" if float(pid) <= 0.1 else f" (missed, {float(pid) / 0.1:.3g}×)")
        effort = ratio("oracle_nmpc", "effort |dF| (N)")
        lines.append(f"| {e} | {pid}{met} | {effort} | {m['force violations']}, {m['fallbacks']} | "
                     f"{ratio('oracle_nmpc', 'IAE xyz')} | {ratio('arx_mpc', 'IAE xyz')} |")
    lines += ["", f"- The oracle here plans over {tracking.ORACLE_HORIZONS}, its best formulation; the target "
              f"'IAE ≤ 3× the oracle at the same formulation' ({tracking.LEARNED_HORIZONS}) is measured with "
              "`bench/nmpc_formulation.py` (docs/nmpc-formulation.md §7).",
              "- On the step path the error right after each jump equals its height for every controller, "
              "which sets the IAE there."]
    return "\n".join(lines) + "\n"


def _figures(by_exp: dict[str, dict], labels: dict[str, str], out: Path) -> str:
    """Figures 6–13 of the runs ``by_exp[experiment][controller id]``, drawn under their ``labels``."""
    lines = ["## Figures 6–13"]
    numbers = {"sinusoid": (6, 7), "two_frequency": (8, 9), "step": (10, 11)}
    for exp, (n3d, nforce) in numbers.items():
        if exp not in by_exp:
            continue
        subset = {labels[k]: v for k, v in by_exp[exp].items() if k in FIGURE_CONTROLLERS}
        title = CLOSED_LOOP[exp].title
        save_figure(figures.path_3d(subset, f"Tracking the {title}"), out / f"fig{n3d}_{exp}_path.png")
        save_figure(figures.force_link(subset, f"Force on link 1, {title}"), out / f"fig{nforce}_{exp}_force1.png")
        save_figure(figures.error_log(subset, f"Tracking error, {title}"), out / f"{exp}_error_log.png")
        lines += [f"![Figure {n3d}](fig{n3d}_{exp}_path.png)", f"![error, log scale]({exp}_error_log.png)",
                  f"![Figure {nforce}](fig{nforce}_{exp}_force1.png)"]
    if "disturbance" in by_exp:
        pulse = tracking.EXPERIMENTS["disturbance"].disturbances[0]
        window = (pulse.start, pulse.end)
        subset = {labels[k]: v for k, v in by_exp["disturbance"].items() if k in FIGURE_CONTROLLERS}
        save_figure(figures.tracking_error(subset, "Disturbance rejection: 0.4 N on link 2, 1.0–1.4 s", window),
                    out / "fig12_disturbance.png")
        save_figure(figures.error_log(subset, "Tracking error, 0.4 N on link 2, 1.0–1.4 s", window),
                    out / "disturbance_error_log.png")
        name = "hcdrnn_nmpc" if "hcdrnn_nmpc" in by_exp["disturbance"] else next(iter(by_exp["disturbance"]))
        save_figure(figures.disturbance_figure(by_exp["disturbance"][name], labels[name], window),
                    out / "fig13_disturbance_detail.png")
        lines += ["![Figure 12](fig12_disturbance.png)", "![error, log scale](disturbance_error_log.png)",
                  "![Figure 13](fig13_disturbance_detail.png)"]
    return "\n\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ report
def _report(sections: list[str], missing: list[str], dataset) -> str:
    head = [
        "# HCDRNN-NMPC: measured results beside the paper's",
        "",
        "Produced by `python evaluate.py` from the shipped checkpoints and the default dataset "
        f"(fingerprint `{dataset.fingerprint()[:16]}`). Every number below is measured here; the paper's "
        "reported values stand beside them where the OCR kept them. Nothing was tuned to match the paper.",
        "",
        "See [docs/results.md](../docs/results.md) for how to read these results, the judgement calls behind "
        "them, and where and why they differ from the paper.",
    ]
    if missing:
        head += ["", f"Missing checkpoints (their rows are absent): {', '.join(missing)}."]
    return "\n".join(head) + "\n\n" + "\n\n".join(sections)
