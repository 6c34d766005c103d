"""Short training runs scored on the validation split (k-step MSE and planning score), for docs/prediction-study.md.

    python bench/prediction_study.py window [--members hcdrnn mlp gru] [--epochs 3] [--fit 8]
    python bench/prediction_study.py chaos  [--epochs 3] [--seeds 0 1 2] [--fit 8]
    python bench/prediction_study.py shares
    python bench/prediction_study.py arx
    python bench/prediction_study.py skipfit [--ridge 1e-6 1e-10 1e-13]

``window`` trains each member with each input window (pose lags n_y, force lags n_u, inputs own/all);
``chaos`` trains HCDRNN arrays with the annealer, with ``a`` fixed and with ``a ≡ 0`` over several
seeds; ``shares`` prints the feed-forward / feedback / excitation shares of the applied forces' variance.
``--fit N`` trains on the first N fitted trajectories only (a subset, to keep runs short); the
validation set is always the full one of ``split_validation(train, 0.2)``. Nothing here reads the test split.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hcdrnn.data import Dataset, load_dataset, split_validation  # noqa: E402
from hcdrnn.experiments import planning  # noqa: E402
from hcdrnn.models import build_model  # noqa: E402
from hcdrnn.train import (  # noqa: E402
    build_from_checkpoint,
    load_checkpoint,
    prepare_array,
    resolve_config,
    run_training,
    trajectory_windows,
)

WINDOWS = {  # label: (n_y, n_u, inputs)
    "paper (2,3) own": (2, 3, "own"),
    "(2,3) all": (2, 3, "all"),
    "(3,3) all": (3, 3, "all"),
    "(3,4) all": (3, 4, "all"),
    "(4,4) all": (4, 4, "all"),
}
CHAOS = {  # label: [train] overrides ({epochs} is replaced by --epochs)
    "annealed (eq. 3 alone)": {},
    "annealed, budget = epochs": {"anneal_epochs": "{epochs}"},
    "a fixed = 4": {"mu_0": 4.0, "mu_max": 4.0},
    "a = 0": {"mu_0": 0.0, "mu_max": 0.0},
}


def subset(dataset: Dataset, fit_count: int | None) -> Dataset:
    """The dataset with the first ``fit_count`` fitted training trajectories kept (and the full validation set)."""
    fit, val = split_validation(dataset.split("train"), 0.2)
    keep = {r.name for r in (fit if fit_count is None else fit[:fit_count]) + val}
    trajectories = {n: r for n, r in dataset.trajectories.items() if r.split != "train" or n in keep}
    return Dataset(dataset.plant, dataset.dt, trajectories, dataset.generator)


def val_scores(model, dataset: Dataset) -> dict[str, list[float]]:
    """k-step MSE and planning score on the full dataset's validation set, in the units of Table 5b."""
    fit, val = split_validation(dataset.split("train"), 0.2)
    origins = planning.make_origins(val, dataset, model.config.hp, lags=4, seed=1)
    s = planning.score_array(model, val, origins, planning.pose_spread(fit))
    return {k: v.mean(-1).tolist() for k, v in s.items()}


def train_and_score(label: str, model_cfg: dict, train_cfg: dict, data: Dataset, full: Dataset) -> dict:
    cfg = resolve_config("predictor_array", {"model": model_cfg, "train": {"validation": 0.2, **train_cfg}})
    t0 = time.perf_counter()
    if cfg["train"]["epochs"] == 0:  # the array as initialised: normalisation and skip term fitted, networks untrained
        torch.manual_seed(cfg["train"]["seed"])
        model = build_model("predictor_array", **cfg["model"])
        fit, _ = split_validation(data.split("train"), 0.2)
        prepare_array(model, fit, trajectory_windows(fit, model), cfg["train"]["ridge"])
        row = {"label": label, "seed": cfg["train"]["seed"], "epochs": 0,
               **{f"val_{k}": v for k, v in val_scores(model.eval(), full).items()}}
        print(json.dumps(row), flush=True)
        return row
    with tempfile.TemporaryDirectory() as tmp:
        m = run_training(cfg, data, tmp, progress=False)
        best = load_checkpoint(Path(tmp) / "best.pt")
        model = build_from_checkpoint(best)
        hist = best["metrics"]["history"]
    row = {"label": label, "seed": cfg["train"]["seed"], "epochs": m["epoch"], "best_epoch": m["best_epoch"],
           "val_mse": [h["val_mse"] for h in hist], "a": [h["a"] for h in hist],
           **{f"val_{k}": v for k, v in val_scores(model, full).items()}, "seconds": time.perf_counter() - t0}
    print(json.dumps(row), flush=True)
    return row


def arx_study(full: Dataset) -> int:
    """No-model baselines and least-squares ARX at every window up to 4 lags, on the validation origins
    (the plans Table 5b's window choice uses: seed 1)."""
    fit, val = split_validation(full.split("train"), 0.2)
    scale = planning.pose_spread(fit)
    origins = planning.make_origins(val, full, 3, lags=4, seed=1)
    rows = {kind: planning.score(planning.extrapolation_model(kind), origins, scale)
            for kind in ("hold", "velocity", "acceleration")}
    best, windows = planning.best_arx_window(fit, origins, scale)
    rows.update({f"ARX {w}": v for w, v in sorted(windows.items())})
    for label, v in rows.items():
        print(json.dumps({"model": label, "best": label == f"ARX {best}",
                          **{f"val_{k}": x.mean(-1).tolist() for k, x in v.items()}}), flush=True)
    return 0


def skip_fit_study(full: Dataset, ridges: list[float]) -> int:
    """Arrays reduced to their skip term (networks' output zero), fitted with each ridge, on validation."""
    fit, _ = split_validation(full.split("train"), 0.2)
    for label in ("paper (2,3) own", "(3,4) all", "(4,4) all"):
        n_y, n_u, inputs = WINDOWS[label]
        for ridge in ridges:
            torch.manual_seed(0)
            model = build_model("predictor_array", n_y=n_y, n_u=n_u, inputs=inputs, output_init="zero")
            prepare_array(model, fit, trajectory_windows(fit, model), ridge)
            row = {"window": label, "ridge": ridge, **{f"val_{k}": v for k, v in val_scores(model.eval(), full).items()}}
            print(json.dumps(row), flush=True)
    return 0


def generator_study(full: Dataset, factors: list[float], feedback_bandwidth: float | None = None) -> int:
    """ARX models fitted on datasets whose excitation is scaled (same seed: the same paths, split and
    noise shapes), scored on the default dataset's validation origins."""
    from dataclasses import replace

    from hcdrnn.control.predictors import fit_arx
    from hcdrnn.data import GeneratorConfig, generate_dataset
    from hcdrnn.data.generate import force_variance_shares

    fit0, val0 = split_validation(full.split("train"), 0.2)
    scale = planning.pose_spread(fit0)
    origins = planning.make_origins(val0, full, 3, lags=4, seed=1)
    base = GeneratorConfig(**{k: v for k, v in full.generator["config"].items() if k != "excitation"})
    if feedback_bandwidth is not None:
        base = replace(base, feedback_bandwidth=feedback_bandwidth)
    for factor in factors:
        cfg = replace(base, noise_amplitudes=tuple(a * factor for a in base.noise_amplitudes))
        ds = generate_dataset(full.plant, cfg, progress=False)
        fit, _ = split_validation(ds.split("train"), 0.2)
        assert [r.name for r in fit] == [r.name for r in fit0]
        assert factor != 1.0 or feedback_bandwidth is not None or ds.fingerprint() == full.fingerprint()
        clipped = float(sum(((r.forces <= 0.0) | (r.forces >= 16.0)).mean() for r in fit) / len(fit))
        pairs = [(torch.as_tensor(r.pose), torch.as_tensor(r.forces)) for r in fit]
        for n_y, n_u in ((2, 3), (3, 4), (4, 4)):
            s = planning.score(planning.arx_model(fit_arx(pairs, n_y=n_y, n_u=n_u, hp=3)), origins, scale)
            print(json.dumps({"noise_scale": factor, "feedback_bandwidth": cfg.feedback_bandwidth, "shares": force_variance_shares(fit), "clipped": clipped,
                              "arx": [n_y, n_u], **{f"val_{k}": v.mean(-1).tolist() for k, v in s.items()}}),
                  flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", choices=("arx", "skipfit", "window", "chaos", "shares", "generator"))
    p.add_argument("--ridge", type=float, nargs="+", default=[1e-6, 1e-10, 1e-13], help="skipfit: ridges")
    p.add_argument("--noise-scale", type=float, nargs="+", default=[1.0, 3.0, 6.0],
                   help="generator: excitation amplitudes multiplied by these factors")
    p.add_argument("--feedback-bandwidth", type=float, default=None, help="generator: feedback bandwidth in Hz")
    p.add_argument("--data", type=Path, default=Path("data/stewart.h5"))
    p.add_argument("--members", nargs="+", default=["hcdrnn", "mlp", "gru"])
    p.add_argument("--windows", nargs="+", default=list(WINDOWS), choices=list(WINDOWS))
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--fit", type=int, default=None, help="fitted trajectories kept (default: all)")
    p.add_argument("--model", default="{}", help="JSON of extra [model] fields for every run")
    p.add_argument("--train", default="{}", help="JSON of extra [train] fields for every run")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    full = load_dataset(args.data)
    if args.study == "shares":
        from hcdrnn.data.generate import force_variance_shares

        for split in ("train", "test"):
            recs = [r for r in full.split(split) if "forces_excitation" in r.extras]
            print(split, json.dumps(force_variance_shares(recs)))
        return 0
    if args.study == "arx":
        return arx_study(full)
    if args.study == "skipfit":
        return skip_fit_study(full, args.ridge)
    if args.study == "generator":
        return generator_study(full, args.noise_scale, args.feedback_bandwidth)
    data = subset(full, args.fit)
    extra = {"output_init": "zero", **json.loads(args.model)}  # as the proposed configs
    extra_train = json.loads(args.train)
    if args.study == "window":
        for member in args.members:
            for label in args.windows:
                n_y, n_u, inputs = WINDOWS[label]
                model = {"member": member, "n_y": n_y, "n_u": n_u, "inputs": inputs, **extra}
                train = {"epochs": args.epochs, "seed": args.seeds[0], **extra_train}
                train_and_score(f"{member} {label}", model, train, data, full)
    else:
        for label, over in CHAOS.items():
            for seed in args.seeds:
                over = {k: args.epochs if v == "{epochs}" else v for k, v in over.items()}
                train_and_score(label, {"member": "hcdrnn", **extra},
                                {"epochs": args.epochs, "seed": seed, **over, **extra_train}, data, full)
    return 0


if __name__ == "__main__":
    sys.exit(main())
