"""Training throughput, eager against NumPy (``[train] numpy_dead_zone``) and compiled (``[train]
compile = true``), in one run.

1. **Dead-zone steps** of the control array (the ``[model]`` of ``configs/hcdrnn_hp10.toml``: H_p = 10,
   six outputs, n = 7, all pose lags: G = 60 networks) at ``B`` streams: network-sample updates per
   second (one dead-zone update of one network from one sample counts as one), from thread CPU time
   (median of ``--repeats``), for :func:`~hcdrnn.optim.dead_zone_array_epoch` eager, NumPy and (with
   ``--compiled``) compiled, the ratios, and the compile time (wall and thread) of the compiled
   step's first call.
2. With ``--data``: **epochs** of the config (``--epochs``, default 2) by
   :func:`~hcdrnn.train.run_training` with TensorBoard (so the per-epoch figure is drawn), eager (all
   torch), NumPy (``numpy_dead_zone`` and ``numpy_eval``), then (with ``--compiled``) compiled, each
   split into training (``train_epoch``), evaluation of every split, logging
   (the figure included), and ``fit_skip`` (once per run), wall and thread CPU seconds. The
   compiled run's first epoch holds its compile.

One thread (``torch.set_num_threads(1)``) unless ``--threads`` says otherwise. The timings wrap the
functions by name in :mod:`hcdrnn.train.loop`, so the epoch split times an older checkout too.

    python bench/bench_train.py [--streams 1 32] [--steps 200] [--data data/stewart.h5] [--epochs 2]
                                [--config configs/hcdrnn_hp10.toml] [--compiled]
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
import tempfile
import time
from pathlib import Path

import torch

from hcdrnn.errors import ArgumentParser, HcdrnnError, positive, report
from hcdrnn.models import PredictorArray, Windows, build_model
from hcdrnn.optim import DeadZone, dead_zone_array_epoch, dead_zone_params
from hcdrnn.train import load_toml, resolve_config


def random_windows(array, batch: int, steps: int, seed: int = 0) -> Windows:
    """Windows ``(B, T, …)`` of unit-size poses and forces (the cost does not depend on the values)."""
    cfg = array.config
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: 0.5 * torch.randn(batch, steps, *s, generator=g)  # noqa: E731
    return Windows(r(cfg.n_y, cfg.n_outputs), r(cfg.n_u - 1, cfg.n_forces), r(cfg.hp, cfg.n_forces), r(cfg.hp, cfg.n_outputs))


def clocks() -> tuple[float, float]:
    return time.perf_counter(), time.thread_time()


def since(start: tuple[float, float]) -> tuple[float, float]:
    wall, cpu = clocks()
    return wall - start[0], cpu - start[1]


def step_rates(config: dict, streams: list[int], steps: int, repeats: int, compiled_too: bool) -> None:
    torch.manual_seed(0)
    array = build_model(config["model_name"], **config["model"])
    g = array.member.w_in.shape[0]
    print(f"{config['model_name']} {config['model']['member']}: G = {g} networks (H_p={array.config.hp}, "
          f"n={array.member.config.hidden}, m={array.config.n_inputs})")
    paths = {"eager": {}, "numpy": {"numpy": True}}  # keywords of dead_zone_array_epoch
    if compiled_too:
        paths["compiled"] = {"compiled": True}
    for b in streams:
        w = random_windows(array, b, steps, seed=b)
        rates = {}
        for name, kw in paths.items():
            opt = DeadZone(dead_zone_params(array.member))
            start = clocks()
            dead_zone_array_epoch(array, opt, Windows(*(x[:, :2] for x in w)), **kw)  # warm-up / compile
            first = since(start)
            times = []
            for _ in range(repeats):
                start = clocks()
                dead_zone_array_epoch(array, opt, w, **kw)
                times.append(since(start)[1])
            mid = statistics.median(times)
            rates[name] = g * b * steps / mid
            extra = f"  first call {first[0]:.1f} s wall, {first[1]:.1f} s thread (the compile)" if name == "compiled" else ""
            print(f"  B = {b:>3} {name:<9} {rates[name]:>12,.0f} network-sample updates/s "
                  f"({mid / steps * 1e3:.3f} ms/step){extra}")
        print(f"  B = {b:>3} " + ", ".join(f"{k} / eager = {rates[k] / rates['eager']:.2f}x" for k in rates if k != "eager"))


class PhaseTimer:
    """Wall and thread seconds of every call of the wrapped functions, per phase."""

    def __init__(self) -> None:
        self.calls: dict[str, list[tuple[float, float]]] = {}

    def wrap(self, owner, name: str, phase: str) -> None:
        fn = getattr(owner, name)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            start = clocks()
            try:
                return fn(*args, **kwargs)
            finally:
                self.calls.setdefault(phase, []).append(since(start))

        setattr(owner, name, timed)
        self._undo.append((owner, name, fn))

    def __enter__(self) -> PhaseTimer:
        self._undo: list = []
        return self

    def __exit__(self, *exc) -> None:
        for owner, name, fn in reversed(self._undo):
            setattr(owner, name, fn)


def epoch_split(config: dict, data: str, epochs: int, mode: str) -> None:
    from hcdrnn.data import load_dataset
    from hcdrnn.train import loop

    from hcdrnn.train.config import TrainConfig

    switches = {"compile": mode == "compiled", "numpy_dead_zone": mode == "numpy", "numpy_eval": mode == "numpy"}
    known = {f.name for f in dataclasses.fields(TrainConfig)}  # an older checkout lacks some: its eager is torch
    train_cfg = {**config["train"], "epochs": epochs, **{k: v for k, v in switches.items() if k in known}}
    cfg = {**config, "train": train_cfg}
    dataset = load_dataset(data)
    evaluator = "evaluate_splits" if hasattr(loop, "evaluate_splits") else "evaluate"
    with tempfile.TemporaryDirectory() as tmp, PhaseTimer() as timer:
        timer.wrap(loop, "train_epoch", "train")
        timer.wrap(loop, evaluator, "eval")
        timer.wrap(loop, "_log_epoch", "log+figure")
        timer.wrap(PredictorArray, "fit_skip", "fit_skip")
        start = clocks()
        loop.run_training(cfg, dataset, Path(tmp) / "run", Path(tmp) / "tb", progress=False)
        total = since(start)
    c = timer.calls
    per_epoch = 1 if evaluator == "evaluate_splits" else 3  # evaluate: one call per split (train, val, test)
    first_eval = len(c["eval"]) - per_epoch * epochs  # select_initial's evaluation before epoch 1
    print(f"  {mode}: {epochs} epochs in {total[0]:.1f} s wall, {total[1]:.1f} s thread "
          f"(fit_skip {sum(x[0] for x in c.get('fit_skip', [])):.2f} s wall, "
          f"evaluation before epoch 1 {sum(x[0] for x in c['eval'][:first_eval]):.2f} s wall)")
    for e in range(epochs):
        ev = c["eval"][first_eval + e * per_epoch : first_eval + (e + 1) * per_epoch]
        parts = {"train": c["train"][e], "eval": tuple(map(sum, zip(*ev))), "log+figure": c["log+figure"][e]}
        wall = sum(p[0] for p in parts.values())
        text = ", ".join(f"{k} {v[0]:.2f}/{v[1]:.2f}" for k, v in parts.items())
        print(f"    epoch {e + 1}: {wall:.2f} s wall ({text}; wall/thread s)")


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/hcdrnn_hp10.toml", help="run config (its [model] is benched)")
    p.add_argument("--streams", type=positive(int), nargs="+", default=[1, 32])
    p.add_argument("--steps", type=positive(int), default=200, help="time steps of the dead-zone runs")
    p.add_argument("--repeats", type=positive(int), default=3, help="median of this many runs")
    p.add_argument("--data", default=None, help="dataset for the epoch split (omit: step rates only)")
    p.add_argument("--epochs", type=positive(int), default=2)
    p.add_argument("--compiled", action="store_true", help="also the compiled step (pays a compile of minutes)")
    p.add_argument("--threads", type=positive(int), default=1)
    args = p.parse_args(argv)
    try:
        torch.set_num_threads(args.threads)
        file_cfg = load_toml(args.config)
        config = resolve_config(file_cfg.pop("model_name", "predictor_array"), file_cfg, {})
        print(f"torch {torch.__version__}, {args.threads} thread(s), {args.config}")
        step_rates(config, args.streams, args.steps, args.repeats, args.compiled)
        if args.data is not None:
            print(f"epochs of {args.config} on {args.data}:")
            for mode in ("eager", "numpy", "compiled") if args.compiled else ("eager", "numpy"):
                epoch_split(config, args.data, args.epochs, mode)
    except HcdrnnError as exc:
        return report(exc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
