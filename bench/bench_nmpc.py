"""NMPC solve time and cost reached, against a CasADi + IPOPT reference of the same problem.

For a trained array (default ``checkpoints/hcdrnn_hp10``) the script

1. runs the HCDRNN-NMPC closed loop (the controller of ``hcdrnn.experiments.tracking.controller_factories``,
   ``gauss_newton``, with this array) on a path of the paper (default: the sinusoid (27)) and snapshots,
   at every control step, what ``NMPCProblem.solve`` is given: the predictor context (pose and force
   histories, the recurrent state of every level), the targets ``R``, ``u(t−1)`` and the warm start;
   every solver below gets a copy of that controller's ``NMPCProblem`` (``dataclasses.replace``);
2. at ``--steps`` of those steps, spread over the path, solves the same problem with each of the
   project's solvers (``paper`` with K = 1, ``gauss_newton`` at several iteration caps) and with IPOPT
   on the array rebuilt in CasADi (``bench/casadi_model.py``; same weights, same context, targets,
   ``u(t−1)``, bounds and warm start; the box and rate limits as true constraints), after checking
   that the CasADi predictions equal torch's;
3. prints, per solver, the median and p99 time per control step, the first-step latency (the first solve
   of a freshly built predictor and problem, as a new controller's), the cost reached, the cost gap
   ``J_project / J_ipopt − 1`` and the time ratio ``t_ipopt / t_project``, against the targets (best
   solver within 1 % of the reference cost; the project ≥ 5× faster than IPOPT; 10 ms per step).

The project's solvers run on the predictor's fast path (``hcdrnn.control.sensitivity``, the default);
the row ``gauss_newton, autograd`` is the real-time iteration on the autograd Jacobian and the torch
solver, the path before it, and ``gauss_newton, torch solver`` the fast path's Ŷ and ∂Ŷ/∂U with the
torch solver (``NMPCProblem(fast_solver=False)``, the reference of the NumPy one), both timed in the same run. Every ``--hu`` (default 5, the experiments', and 2) is benched on the same
recorded problems (the warm start cut to its first ``H_u`` rows), each against its own IPOPT NLP.

Every cost in the table is ``NMPCProblem.cost`` evaluated in float64 (a float64 copy of the model), so
all solvers are scored by the same function; the project's solvers run in the model's own dtype
(float32 for the shipped checkpoints; ``--dtype float64`` runs them on the float64 copy). Times are
wall-clock (and thread CPU time, steadier on a shared machine) around ``NMPCProblem.solve`` and around
the IPOPT call (``nlpsol`` built once with the context as its parameter, its build time reported
apart; MX graph and exact Hessian by default, ``--ipopt-sym SX``, ``--ipopt-jit``), one thread.

    python bench/bench_nmpc.py [--checkpoint checkpoints/hcdrnn_hp10 [checkpoints/drnn_hp10 ...]]
        [--data data/stewart.h5] [--steps 40] [--iterations 1 2 3 5 10] [--hu 5 2] [--repeats 1]
        [--out results/bench_nmpc.md] [--json results/bench_nmpc.json]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils._pytree import tree_map

try:
    import casadi
except ImportError:  # pragma: no cover - depends on the environment
    casadi = None

TARGET_GAP = 0.01  # best solver within 1 % of the reference cost
TARGET_SPEEDUP = 5.0  # the project's solver ≥ 5× less time per step than IPOPT
BUDGET_S = 0.010  # real-time budget per control step (t_s = 10 ms)
PATHS = {True: {"fast": True, "fast_solver": True}, "torch": {"fast": True, "fast_solver": False},
         False: {"fast": False, "fast_solver": False}}  # NMPCProblem fields of each benched path


@dataclass
class Snapshot:
    """What ``NMPCProblem.solve`` was given at one closed-loop step."""

    step: int
    pose_hist: torch.Tensor  # (1, n_y, 6)
    force_hist: torch.Tensor  # (1, n_u-1, 6)
    state: Any  # tuple of H_p member states, batch 1
    reference: torch.Tensor  # (1, H_p, 6)
    u_prev: torch.Tensor  # (1, 6), inside the box
    guess: torch.Tensor  # (1, H_u, 6) the warm start (u(t-1) held at the first step)


@dataclass
class Series:
    """Per-step results of one solver."""

    name: str
    cap: int | None = None
    times: list[float] = field(default_factory=list)  # s wall clock, every (step, repeat)
    cpu: list[float] = field(default_factory=list)  # s thread CPU time, every (step, repeat)
    costs: list[float] = field(default_factory=list)  # float64 J per step
    iterations: list[int] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)


def fail(msg: str) -> None:
    print(f"bench_nmpc: {msg}", file=sys.stderr)
    raise SystemExit(2)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ setup
def load_array(path: str):
    from hcdrnn.train import build_from_checkpoint, load_checkpoint

    p = Path(path)
    ckpt = load_checkpoint(p / "best.pt" if p.is_dir() else p)
    return build_from_checkpoint(ckpt)


def variant(template, predictor, solver: str | None = None, iterations: int | None = None, **changes):
    """The ``NMPCProblem`` ``template`` (horizons, weights, bounds, fixed legs: every field) on ``predictor``
    with another solver and iteration cap (``None``: the template's solver, and that solver's default cap)
    and any other ``changes`` (e.g. ``hu``, ``fast``)."""
    solver = template.solver if solver is None else solver
    return dataclasses.replace(template, predictor=predictor, solver=solver, iterations=iterations, **changes)


def at_horizon(snap: "Snapshot", hu: int) -> "Snapshot":
    """The snapshot's problem for ``H_u = hu``: the warm start's first ``hu`` rows (its last one held if shorter)."""
    idx = torch.clamp(torch.arange(hu), max=snap.guess.shape[1] - 1)
    return dataclasses.replace(snap, guess=snap.guess[:, idx])


def record_closed_loop(array, plant, experiment: str, loop_iterations: int | None,
                       dtype: torch.dtype) -> tuple[list[Snapshot], Any, Any, float]:
    """Run the project's HCDRNN-NMPC controller (``tracking.controller_factories``, gauss_newton) with this
    array on ``experiment``; snapshot what every ``NMPCProblem.solve`` call is given.

    Returns the snapshots, the closed-loop result, the controller's ``NMPCProblem`` and the wall time.
    """
    from hcdrnn.experiments.tracking import EXPERIMENTS, controller_factories, run_experiment

    model = array if dtype == next(array.parameters()).dtype else copy.deepcopy(array).to(dtype)
    make = controller_factories(plant, {"hcdrnn_hp10": model}, None)["hcdrnn_nmpc"]
    snaps: list[Snapshot] = []
    used: list[Any] = []

    def make_recording(u0, *rest):  # run_experiment calls make(u0) or make(u0, experiment)
        controller = make(u0, *rest)
        problem = controller.problem
        predictor, solve = problem.predictor, problem.solve
        if loop_iterations is not None:
            problem.iterations = loop_iterations

        def recording_solve(reference, u_prev, initial_guess=None):
            u = problem.clip_previous(u_prev)
            guess = u.unsqueeze(1).repeat(1, problem.hu, 1) if initial_guess is None else initial_guess
            clone = lambda t: t.detach().clone()  # noqa: E731
            snaps.append(Snapshot(len(snaps), clone(predictor.pose_hist), clone(predictor.force_hist),
                                  tree_map(clone, predictor.state), clone(reference.to(problem.dtype)), clone(u),
                                  clone(guess.to(problem.dtype))))
            return solve(reference, u_prev, initial_guess)

        problem.solve = recording_solve  # the controller calls problem.solve once per step
        used.append(problem)
        return controller

    start = time.perf_counter()
    result = run_experiment(EXPERIMENTS[experiment], make_recording, plant)
    return snaps, result, used[-1], time.perf_counter() - start


def set_context(predictor, snap: Snapshot) -> None:
    """Put the snapshot's context into an ``ArrayPredictor`` (in its dtype). With ``state="initial"`` the
    state is the predictor's own initial state, as its ``observe`` sets it in the closed loop (the
    snapshot's state holds the same values)."""
    cast = lambda t: t.detach().to(predictor.dtype).clone()  # noqa: E731
    initial = predictor.state_mode == "initial"
    if not initial or predictor.state is None:  # (a reset would also drop the cached initial state)
        predictor.reset(1)
    predictor.pose_hist, predictor.force_hist = cast(snap.pose_hist), cast(snap.force_hist)
    predictor.state = predictor._initial_state(1) if initial else tree_map(cast, snap.state)


def pct(x: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(x), q)) if x else math.nan


# ------------------------------------------------------------------------------ one model
def bench_model(path: str, array, args, plant) -> list[dict[str, Any]]:
    """Record the closed loop once, then bench every ``--hu`` on the same recorded problems."""
    from casadi_model import member_kind

    kind = member_kind(array)
    cfg = array.config
    model_dtype = next(array.parameters()).dtype
    dtype = {"model": model_dtype, "float32": torch.float32, "float64": torch.float64}[args.dtype]
    log(f"[{path}] member {kind}, H_p = {cfg.hp}, inputs {cfg.inputs!r}, target {cfg.target!r}; "
        f"recording the closed loop on {args.experiment!r} ...")
    snaps, loop, template, loop_time = record_closed_loop(array, plant, args.experiment, args.loop_iterations, dtype)
    if not snaps:
        raise RuntimeError("the closed loop made no control step")
    idx = np.unique(np.linspace(1 if len(snaps) > 1 else 0, len(snaps) - 1, args.steps).round().astype(int))
    log(f"[{path}] closed loop: {len(snaps)} steps in {loop_time:.1f} s"
        f"{' (' + loop.failure + ')' if loop.failure else ''}; benchmarking {len(idx)} steps at H_u = {args.hu}")
    return [bench_horizon(path, array, args, kind, dtype, snaps, loop, loop_time, dataclasses.replace(template, hu=hu),
                          [at_horizon(snaps[i], hu) for i in idx]) for hu in args.hu]


def bench_horizon(path, array, args, kind, dtype, snaps, loop, loop_time, template, picked) -> dict[str, Any]:
    """Every solver and IPOPT on the recorded problems ``picked`` at the template's horizons."""
    from casadi_model import IpoptNMPC

    from hcdrnn.control import ArrayPredictor

    cfg = array.config
    model_dtype = next(array.parameters()).dtype
    # the solvers, in the run dtype; the float64 scorer; IPOPT on the same weights
    run_array = array if dtype == model_dtype else copy.deepcopy(array).to(dtype)
    mode = template.predictor.state_mode  # the recorded controller's: "initial" in the experiments
    pred = ArrayPredictor(run_array, dtype=None, hp=template.hp, state=mode)  # the run dtype, as chosen by --dtype
    # (solver, cap, path): the fast path with the NumPy solver (True, the default), and the references of the
    # real-time iteration: the fast path with the torch solver ("torch") and autograd with it (False)
    configs = [("paper", k, True) for k in args.paper_iterations] + [("gauss_newton", k, True) for k in args.iterations]
    configs += [("gauss_newton", 1, "torch"), ("gauss_newton", 1, False)] if args.autograd_reference else []
    problems = {(s, k, f): variant(template, pred, s, k, **PATHS[f]) for s, k, f in configs}
    array64 = copy.deepcopy(array).double()
    pred64 = ArrayPredictor(array64, hp=template.hp, state=mode)
    scorer = variant(template, pred64)
    jit = {"jit": True, "compiler": "shell", "jit_cleanup": True, "jit_options": {"flags": ["-O2"]}}
    ipopt = IpoptNMPC(array64, scorer, sym=args.ipopt_sym, tol=args.tol, max_iter=args.max_iter,
                      options=jit if args.ipopt_jit else None)
    log(f"[{path}] H_u = {template.hu}: IPOPT NLP ({args.ipopt_sym}{', JIT' if args.ipopt_jit else ''}) built in "
        f"{ipopt.build_time:.2f} s")

    # the CasADi model against torch's NMPCProblem.predict, at the warm start and a random plan
    gen = torch.Generator().manual_seed(0)
    dev64, dev_run = 0.0, 0.0
    for s in picked:
        set_context(pred64, s)
        set_context(pred, s)
        p = ipopt.params(s.pose_hist, s.force_hist, s.state, s.reference, s.u_prev)
        for U in (s.guess.double(), s.guess.double() + torch.randn(s.guess.shape, generator=gen, dtype=torch.float64)):
            Yc = ipopt.predict(U[0].numpy(), p)
            dev64 = max(dev64, float(np.abs(Yc - scorer.predict(U)[0].detach().numpy()).max()))
            dev_run = max(dev_run, float(np.abs(Yc - problems[configs[0]].predict(U.to(dtype))[0].detach().double()
                                                .numpy()).max()))
    log(f"[{path}] CasADi vs torch predictions: max |ΔŶ| = {dev64:.2e} m (float64), {dev_run:.2e} m ({dtype})")
    if dev64 > args.verify_tol:
        raise RuntimeError(f"the CasADi model differs from torch by {dev64:.3e} m > {args.verify_tol:g}")

    series = {c: Series(c[0] + {True: "", "torch": ", torch solver", False: ", autograd"}[c[2]], c[1]) for c in configs}
    # first-step latency: a fresh predictor and problem (as a controller builds them), its first solve timed
    for c in configs:
        fresh = variant(template, ArrayPredictor(run_array, dtype=None, hp=template.hp, state=mode), c[0], c[1],
                        **PATHS[c[2]])
        s = picked[0]
        set_context(fresh.predictor, s)
        t0 = time.perf_counter()
        fresh.solve(s.reference.to(dtype), s.u_prev.to(dtype), s.guess.to(dtype))
        series[c].extra["first_step_s"] = time.perf_counter() - t0
    ref = Series("IPOPT")
    start_cost = Series("warm start (no solve)")
    statuses: dict[str, int] = {}
    active: list[bool] = []  # per step: IPOPT's plan has a box or rate constraint active
    cost_check = 0.0  # |J_casadi − J_torch| / (1 + J) at IPOPT's solution
    infeasible = 0.0  # IPOPT's largest bound or rate violation, N
    lo, hi, dmax = (torch.as_tensor(np.broadcast_to(np.asarray(v, dtype=np.float64), (6,)).copy())
                    for v in (scorer.u_min, scorer.u_max, scorer.du_max))

    def run_once(s: Snapshot, record: bool) -> None:
        nonlocal cost_check, infeasible
        set_context(pred64, s)
        R64, u64 = s.reference.double(), s.u_prev.double()
        guess = s.guess.to(dtype)
        for c, prob in problems.items():
            set_context(pred, s)  # fresh histories for each solver: none reuses the context another built
            t0, c0 = time.perf_counter(), time.thread_time()
            res = prob.solve(s.reference.to(dtype), s.u_prev.to(dtype), guess)
            dt, dc = time.perf_counter() - t0, time.thread_time() - c0
            if record:
                ser = series[c]
                ser.times.append(dt)
                ser.cpu.append(dc)
                if len(ser.costs) < len(picked):
                    with torch.no_grad():
                        ser.costs.append(float(scorer.cost(res.U.detach().double(), R64, u64)))
                    ser.iterations.append(int(res.iterations))
        p = ipopt.params(s.pose_hist, s.force_hist, s.state, s.reference, s.u_prev)
        x0 = scorer.project(s.guess.double(), u64)  # the same projected warm start the solvers begin from
        sol = ipopt.solve(p, x0[0].numpy())
        if record:
            ref.times.append(sol.wall)
            ref.cpu.append(sol.cpu)
            if len(ref.costs) < len(picked):
                U = torch.as_tensor(sol.U).unsqueeze(0)
                with torch.no_grad():
                    J = float(scorer.cost(U, R64, u64))
                steps = torch.diff(torch.cat([u64.unsqueeze(1), U], dim=1), dim=1).abs()
                infeasible = max(infeasible, float((lo - U).max()), float((U - hi).max()), float((steps - dmax).max()))
                active.append(bool(((U - lo).min() < 1e-6) | ((hi - U).min() < 1e-6) | ((dmax - steps).min() < 1e-6)))
                cost_check = max(cost_check, abs(J - sol.cost) / (1 + abs(J)))
                ref.costs.append(J)
                ref.iterations.append(sol.iterations)
                statuses[sol.status] = statuses.get(sol.status, 0) + 1
                with torch.no_grad():
                    start_cost.costs.append(float(scorer.cost(x0, R64, u64)))

    run_once(picked[0], record=False)  # warm-up
    for rep in range(args.repeats):
        for i, s in enumerate(picked):
            run_once(s, record=True)
        log(f"[{path}] repeat {rep + 1}/{args.repeats} done")

    return summarise(path, kind, cfg, template, args, dtype, snaps, loop, loop_time, picked, series, ref, start_cost,
                     statuses, ipopt.build_time, dev64, dev_run, cost_check, infeasible, active)


def summarise(path, kind, cfg, template, args, dtype, snaps, loop, loop_time, picked, series, ref, start_cost, statuses,
              build_time, dev64, dev_run, cost_check, infeasible, active) -> dict[str, Any]:
    Jref = np.asarray(ref.costs)
    act = np.asarray(active, dtype=bool)
    t_ref = pct(ref.times, 50)
    rows = []
    for ser in [*series.values(), ref]:
        J = np.asarray(ser.costs)
        gap = J / Jref - 1
        med = pct(ser.times, 50)
        rows.append({
            "solver": ser.name, "cap": ser.cap, "median_ms": med * 1e3, "p99_ms": pct(ser.times, 99) * 1e3,
            "cpu_median_ms": pct(ser.cpu, 50) * 1e3, "cpu_speedup_vs_ipopt": pct(ref.cpu, 50) / pct(ser.cpu, 50),
            "mean_iterations": float(np.mean(ser.iterations)), "mean_cost": float(J.mean()),
            "gap_mean_cost": float(J.sum() / Jref.sum() - 1), "gap_median": float(np.median(gap)),
            "gap_max": float(gap.max()), "gap_min": float(gap.min()),
            "steps_below_ipopt": int((gap < -1e-9).sum()), "steps_within_target": int((gap <= TARGET_GAP).sum()),
            "gap_median_constrained": float(np.median(gap[act])) if act.any() else None,
            "gap_median_unconstrained": float(np.median(gap[~act])) if (~act).any() else None,
            "speedup_vs_ipopt": t_ref / med, "budget_met": bool(pct(ser.times, 99) <= BUDGET_S), "reference": ser is ref,
            "per_step_cost": ser.costs, "per_step_iterations": ser.iterations,
            "times_ms": [1e3 * t for t in ser.times], "cpu_ms": [1e3 * t for t in ser.cpu],
            "first_step_ms": 1e3 * ser.extra["first_step_s"] if "first_step_s" in ser.extra else None,
        })
    J0 = np.asarray(start_cost.costs)
    rows.append({"solver": start_cost.name, "cap": None, "median_ms": None, "p99_ms": None, "cpu_median_ms": None,
                 "first_step_ms": None,
                 "cpu_speedup_vs_ipopt": None, "mean_iterations": None,
                 "mean_cost": float(J0.mean()), "gap_mean_cost": float(J0.sum() / Jref.sum() - 1),
                 "gap_median": float(np.median(J0 / Jref - 1)), "gap_max": float((J0 / Jref - 1).max()),
                 "gap_min": float((J0 / Jref - 1).min()), "steps_below_ipopt": int((J0 / Jref - 1 < -1e-9).sum()),
                 "steps_within_target": int((J0 / Jref - 1 <= TARGET_GAP).sum()), "per_step_cost": start_cost.costs,
                 "speedup_vs_ipopt": None, "budget_met": None, "reference": False})
    project = [r for r in rows if not r["reference"] and r["median_ms"] is not None]
    best = min(project, key=lambda r: (r["gap_mean_cost"], r["median_ms"]))
    median_ok = [r for r in project if r["gap_median"] <= TARGET_GAP]
    fastest_median_ok = min(median_ok, key=lambda r: r["median_ms"]) if median_ok else None
    fastest = min(project, key=lambda r: r["p99_ms"])
    return {
        "checkpoint": str(path), "member": kind, "hp": cfg.hp, "hu": template.hu,
        "problem": {k: getattr(template, k) for k in ("rho1", "rho2", "rho_y", "y_scale", "u_scale", "u_min", "u_max",
                                                       "du_max", "fixed_forces") if hasattr(template, k)}, "inputs": cfg.inputs,
        "dtype": str(dtype).removeprefix("torch."), "experiment": args.experiment,
        "loop_steps": len(snaps), "loop_seconds": loop_time, "loop_failure": loop.failure,
        "steps": [s.step for s in picked], "repeats": args.repeats,
        "ipopt_build_s": build_time, "ipopt_status": statuses, "ipopt_tol": args.tol, "ipopt_sym": args.ipopt_sym,
        "ipopt_jit": args.ipopt_jit, "ipopt_max_violation_N": infeasible,
        "casadi_vs_torch_float64_m": dev64, "casadi_vs_torch_run_dtype_m": dev_run, "cost_check_rel": cost_check,
        "rows": rows, "best": _label(best), "best_gap": best["gap_mean_cost"],
        "best_speedup": best["speedup_vs_ipopt"], "best_budget_met": best["budget_met"],
        "best_within_target_steps": best["steps_within_target"], "ipopt_active_steps": int(act.sum()),
        "ipopt_active_per_step": [bool(a) for a in act],
        "best_gap_constrained": best["gap_median_constrained"], "best_gap_unconstrained": best["gap_median_unconstrained"],
        "fastest_median_within_gap": None if fastest_median_ok is None else {
            "solver": _label(fastest_median_ok), "gap_median": fastest_median_ok["gap_median"],
            "speedup": fastest_median_ok["speedup_vs_ipopt"], "cpu_speedup": fastest_median_ok["cpu_speedup_vs_ipopt"]},
        "fastest_p99": {"solver": _label(fastest), "p99_ms": fastest["p99_ms"]},
    }


def _label(row: dict[str, Any]) -> str:
    if row["cap"] is None:
        return row["solver"]
    return f"{row['solver']} (K = {row['cap']})" if row["solver"] == "paper" else f"{row['solver']} (≤ {row['cap']} it.)"


# ------------------------------------------------------------------------------ report
def _f(x: Any, spec: str) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _gap(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:+.3g} %"


def markdown(results: list[dict[str, Any]], header: dict[str, Any]) -> str:
    out = ["# NMPC solvers against CasADi + IPOPT", "",
           f"{header['date']}; {header['machine']}; torch {header['torch']}, casadi {header['casadi']}, "
           f"{header['threads']} thread(s); load average at start {header['load']} (shared machine: timings are noisy).",
           "", "`python " + " ".join(header["argv"]) + "`", ""]
    for r in results:
        ok = lambda b: "met" if b else "**not met**"  # noqa: E731
        out += [f"## {r['checkpoint']} ({r['member']}, H_p = {r['hp']}, H_u = {r['hu']}, inputs {r['inputs']!r})", "",
                f"Problem states: {len(r['steps'])} steps of the `gauss_newton` closed loop on `{r['experiment']}` "
                f"({r['loop_steps']} steps, {r['loop_seconds']:.0f} s{', ' + r['loop_failure'] if r['loop_failure'] else ''}); "
                f"each timed {r['repeats']}×. Project solvers run in {r['dtype']}; every cost is `NMPCProblem.cost` in "
                f"float64. CasADi model vs torch: max |ΔŶ| = {r['casadi_vs_torch_float64_m']:.1e} m (float64), "
                f"{r['casadi_vs_torch_run_dtype_m']:.1e} m ({r['dtype']}); costs CasADi vs torch at IPOPT's solutions: "
                f"{r['cost_check_rel']:.1e} (relative). IPOPT: {r['ipopt_sym']} graph{', JIT-compiled' if r['ipopt_jit'] else ''}, "
                f"exact Hessian, tol {r['ipopt_tol']:g}; NLP built once in {r['ipopt_build_s']:.2f} s (not in the times); "
                f"status {r['ipopt_status']}; largest bound/rate violation {r['ipopt_max_violation_N']:.1e} N.", "",
                "| solver | median ms/step | p99 ms/step | first step ms (÷ median) | CPU median ms | mean iterations | "
                "mean cost J | J / J_ipopt − 1 (ΣJ) | per-step median | per-step max | steps within 1 % | "
                "steps below IPOPT | t_ipopt / t (wall; CPU) | ≤ 10 ms (p99) |",
                "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for row in r["rows"]:
            name = _label(row) + (" (reference)" if row["reference"] else "")
            ref = row["reference"]
            speed = "1" if ref else (f"{_f(row['speedup_vs_ipopt'], '.3g')}; {_f(row['cpu_speedup_vs_ipopt'], '.3g')}"
                                     if row["median_ms"] is not None else "–")
            first = row.get("first_step_ms")
            first = "–" if first is None else f"{first:.2f} ({first / row['median_ms']:.2g}×)"
            out.append(f"| {name} | {_f(row['median_ms'], '.2f')} | {_f(row['p99_ms'], '.2f')} | {first} | "
                       f"{_f(row['cpu_median_ms'], '.2f')} | "
                       f"{_f(row['mean_iterations'], '.1f')} | {row['mean_cost']:.6g} | "
                       f"{'0' if ref else _gap(row['gap_mean_cost'])} | {'0' if ref else _gap(row['gap_median'])} | "
                       f"{'0' if ref else _gap(row['gap_max'])} | "
                       f"{'–' if ref else str(row['steps_within_target']) + '/' + str(len(r['steps']))} | "
                       f"{'–' if ref else row['steps_below_ipopt']} | "
                       f"{speed} | "
                       f"{'–' if row['budget_met'] is None else ('yes' if row['budget_met'] else 'no')} |")
        fm = r["fastest_median_within_gap"]
        out += ["",
                f"* Cost target (best project solver within {100 * TARGET_GAP:g} % of IPOPT): over the summed cost "
                f"ΣJ the best is {r['best']} at {_gap(r['best_gap'])}: {ok(r['best_gap'] <= TARGET_GAP)} "
                f"({r['best_within_target_steps']}/{len(r['steps'])} steps within {100 * TARGET_GAP:g} %); on the per-step "
                + ("median no solver is within it." if fm is None else
                   f"median the fastest solver within it is {fm['solver']} ({_gap(fm['gap_median'])})."),
                f"* Time target (project ≥ {TARGET_SPEEDUP:g}× faster than IPOPT, median times): {r['best']} runs at "
                f"{r['best_speedup']:.3g}× IPOPT's speed: {ok(r['best_speedup'] >= TARGET_SPEEDUP)}"
                + ("" if fm is None else f"; {fm['solver']} at {fm['speedup']:.3g}× (CPU time {fm['cpu_speedup']:.3g}×): "
                   f"{ok(fm['speedup'] >= TARGET_SPEEDUP)}") + ".",
                f"* Constraints: IPOPT's plan has a box or rate limit active at {r['ipopt_active_steps']}/{len(r['steps'])} "
                f"steps; there the per-step median gap of {r['best']} is {_gap(r['best_gap_constrained'])}, elsewhere "
                f"{_gap(r['best_gap_unconstrained'])}.",
                f"* Real-time budget {BUDGET_S * 1e3:g} ms per step (p99): {r['best']}: {ok(r['best_budget_met'])}; the "
                f"lowest p99 of any project solver is {r['fastest_p99']['p99_ms']:.1f} ms ({r['fastest_p99']['solver']}).",
                ""]
    out += ["Gaps are per step `J_solver / J_ipopt − 1` (negative: the solver found a lower cost than IPOPT's "
            "local optimum); ΣJ is the ratio of the costs summed over the steps. Times are wall clock (and thread CPU "
            "time) around `NMPCProblem.solve` and around the `nlpsol` call, both warm-started from the same (projected) "
            "plan; the targets use the wall-clock medians and p99.", ""]
    return "\n".join(out)


# ------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", nargs="+", default=["checkpoints/hcdrnn_hp10"],
                   help="checkpoint directories (their best.pt) or .pt files")
    p.add_argument("--data", default="data/stewart.h5", help="dataset whose plant runs the closed loop")
    p.add_argument("--steps", type=int, default=40, help="closed-loop steps to benchmark, spread over the path")
    p.add_argument("--experiment", default="sinusoid", help="closed-loop experiment (hcdrnn.experiments.tracking)")
    p.add_argument("--iterations", type=int, nargs="+", default=[1, 2, 3, 5, 10], help="gauss_newton caps")
    p.add_argument("--paper-iterations", type=int, nargs="*", default=[1], help="paper solver K values")
    p.add_argument("--loop-iterations", type=int, default=None, help="gauss_newton cap of the recorded loop")
    p.add_argument("--hu", type=int, nargs="+", default=[5, 2],
                   help="control horizons H_u benched on the same recorded problems (H_p: the loop's)")
    p.add_argument("--no-autograd-reference", dest="autograd_reference", action="store_false",
                   help="skip the gauss_newton (≤ 1 it.) rows with the torch solver, on the fast path and on autograd")
    p.add_argument("--dtype", choices=("model", "float32", "float64"), default="float64",
                   help="dtype the project's solvers run in (default: %(default)s, as ArrayPredictor; model: the checkpoint's)")
    p.add_argument("--repeats", type=int, default=1, help="times each step is solved (all are timed)")
    p.add_argument("--tol", type=float, default=1e-10, help="IPOPT tol")
    p.add_argument("--max-iter", type=int, default=500, help="IPOPT max_iter")
    p.add_argument("--ipopt-sym", choices=("MX", "SX"), default="MX", help="CasADi graph of the IPOPT NLP")
    p.add_argument("--ipopt-jit", action="store_true",
                   help="JIT-compile the NLP's functions with gcc -O2 (builds take minutes for H_p = 10)")
    p.add_argument("--verify-tol", type=float, default=1e-6, help="max |CasADi − torch float64| prediction, m")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="write the Markdown table here (atomically)")
    p.add_argument("--json", help="write the results as JSON here (atomically)")
    args = p.parse_args(argv)
    if casadi is None:
        fail("casadi is not installed: pip install .[bench]")
    if args.steps < 1 or args.repeats < 1 or min(args.iterations + args.paper_iterations, default=1) < 1:
        fail("--steps, --repeats and iteration caps must be >= 1")
    from hcdrnn.parallel import limit_threads

    limit_threads(args.threads)  # torch and NumPy's BLAS

    from hcdrnn.data import load_dataset
    from hcdrnn.errors import HcdrnnError
    from hcdrnn.output import write_text
    from hcdrnn.experiments.tracking import EXPERIMENTS

    if args.experiment not in EXPERIMENTS:
        fail(f"unknown --experiment {args.experiment!r}; choose from {list(EXPERIMENTS)}")
    header = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": f"{platform.machine()}, {os.cpu_count()} CPU(s)",
              "torch": torch.__version__, "casadi": casadi.__version__, "threads": args.threads,
              "load": " ".join(f"{x:.2f}" for x in os.getloadavg()), "argv": ["bench/bench_nmpc.py", *sys.argv[1:]]
              if argv is None else ["bench/bench_nmpc.py", *argv]}
    from casadi_model import member_kind

    try:
        arrays = [load_array(path) for path in args.checkpoint]
        for path, array in zip(args.checkpoint, arrays):
            try:
                member_kind(array)
            except TypeError as exc:
                fail(f"{path}: {exc}")
        plant = load_dataset(args.data).plant
        results = [r for path, array in zip(args.checkpoint, arrays) for r in bench_model(path, array, args, plant)]
        text = markdown(results, header)
        print(text)
        if args.out:
            write_text(args.out, text + "\n")
        if args.json:
            write_text(args.json, json.dumps({"header": header, "results": results}, indent=2) + "\n")
    except (HcdrnnError, OSError) as exc:
        fail(str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    raise SystemExit(main())
