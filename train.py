"""Train a predictor array on a recorded dataset (a thin entry point; the work is in hcdrnn.train).

    python train.py --data data/stewart.h5 --model predictor_array [--config run.toml] [--epochs N]
                    [--seed K] [--device cpu|cuda] [--out checkpoints/NAME] [--logdir runs/NAME]
                    [--resume checkpoints/NAME/last.pt]
    python train.py --sweep configs/sweeps/table1.toml [--backend local|ray] [--ray-address ADDR]
                    [--max-concurrent N] [--data data/stewart.h5] [--out sweeps/NAME]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from hcdrnn.data import load_dataset
from hcdrnn.errors import ArgumentParser, ConfigError, HcdrnnError, report
from hcdrnn.models import list_models
from hcdrnn.train import load_checkpoint, load_toml, resolve_config, run_training, write_config


def get_args_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description="Train an H_p-step predictor array (HCDRNN, DRNN, MLP or GRU members).")
    p.add_argument("--data", default=None, help="dataset file (.h5 or .csv) from `hcdrnn-data` "
                        "(required, but with --sweep: default data/stewart.h5)")
    p.add_argument("--model", default=None,
                   help=f"array model; one of {list_models(kind='array')} (default: the config's model_name, "
                        "or the checkpoint's with --resume)")
    p.add_argument("--config", default=None, help="TOML file with [model] and [train] sections")
    p.add_argument("--epochs", type=int, default=None, help="total number of epochs (with --resume: to reach)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--device", choices=["cpu", "cuda"], default=None)
    p.add_argument("--out", default=None, help="run directory for config.json, last.pt, best.pt "
                        "(default checkpoints/MODEL; with --resume the checkpoint's directory)")
    p.add_argument("--logdir", default=None, help="TensorBoard directory (default runs/<name of --out>)")
    p.add_argument("--resume", default=None, help="checkpoint to continue from exactly")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    s = p.add_argument_group("sweeps (hcdrnn.train.sweep; README 'Scaling out')")
    s.add_argument("--sweep", default=None, help="sweep TOML file: base config + [sweep]; --out defaults to sweeps/<stem>")
    s.add_argument("--backend", choices=["local", "ray"], default="local", help="where the trials run (default local)")
    s.add_argument("--ray-address", default=None, help="Ray cluster to join: auto or HOST:PORT (default: a local Ray)")
    s.add_argument("--max-concurrent", type=int, default=None, help="trials at a time (default: the CPU count)")
    return p


def sweep_main(args: argparse.Namespace) -> int:
    """``--sweep``: run or resume a sweep; 0 when every trial finished, 1 when some failed."""
    from hcdrnn.train.sweep import run_sweep

    clash = [f for f in ("model", "config", "epochs", "seed", "device", "logdir", "resume") if getattr(args, f) is not None]
    if clash:
        raise ConfigError(f"--sweep takes everything from the sweep file; drop {['--' + f for f in clash]}")
    summary = run_sweep(args.sweep, args.data or "data/stewart.h5", args.out, backend=args.backend,
                        max_concurrent=args.max_concurrent, ray_address=args.ray_address, progress=not args.no_progress)
    failed = summary[summary["status"] != "done"]
    cols = [c for c in ("id", "status", "train_mse", "test_mse", "train_seconds") if c in summary]
    print(summary[cols].to_string())
    if len(failed):
        print(f"{len(failed)} of {len(summary)} trials failed (see their status)", file=sys.stderr)
    return 1 if len(failed) else 0


def main(argv: list[str] | None = None) -> int:
    args = get_args_parser().parse_args(argv)
    torch.set_num_threads(1)  # many tiny ops: one thread is much faster here
    if args.sweep is None and args.data is None:
        get_args_parser().error("the following arguments are required: --data")
    if args.sweep is not None:
        try:
            return sweep_main(args)
        except (HcdrnnError, OSError) as exc:
            return report(exc)
    try:
        resume = None
        cli = {"epochs": args.epochs, "seed": args.seed, "device": args.device}
        if args.resume is not None:
            from hcdrnn.train.checkpoint import check_resumable

            resume = load_checkpoint(args.resume)
            check_resumable(resume, f"checkpoint {args.resume!r}")
            if args.config is not None:
                raise ConfigError("--resume takes its config from the checkpoint; drop --config")
            if args.model is not None and args.model != resume["model_name"]:
                raise ConfigError(f"--model {args.model!r} differs from the checkpoint's {resume['model_name']!r}")
            if args.seed is not None and args.seed != resume["config"]["train"]["seed"]:
                raise ConfigError("--seed cannot change on --resume")
            model_name = resume["model_name"]
            saved = resume["config"]
            config = resolve_config(model_name, {"model": saved["model"], "train": saved["train"]}, cli)
        else:
            file_cfg = load_toml(args.config) if args.config is not None else {}
            model_name = file_cfg.pop("model_name", None)
            model_name = args.model or model_name
            if model_name is None:
                raise ConfigError(f"--model (or model_name in --config) is required; one of {list_models(kind='array')}")
            config = resolve_config(model_name, file_cfg, cli)
        dataset = load_dataset(args.data)
        out = Path(args.out) if args.out is not None else Path("checkpoints") / model_name
        if args.out is None and args.resume is not None:
            out = Path(args.resume).parent  # a resumed run goes on writing where it was
        logdir = Path(args.logdir) if args.logdir is not None else Path("runs") / out.name
        write_config(config, out)
        metrics = run_training(config, dataset, out, logdir, resume=resume, progress=not args.no_progress)
    except (HcdrnnError, OSError) as exc:
        return report(exc)
    val, test = metrics.get("best_val_mse"), metrics.get("best_test_mse")
    chosen = f"best.pt: epoch {metrics.get('best_epoch')}, selection MSE {val:.4g}"
    chosen += "" if test is None else f", test MSE {test:.4g}"
    print(f"done: {metrics.get('epoch', 0)} epochs, {chosen}, checkpoints in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
