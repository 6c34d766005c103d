"""Command line ``hcdrnn-train`` (also ``python train.py``): train a predictor array, or run a sweep.

    hcdrnn-train --data data/stewart.h5 --model hcdrnn|drnn|mlp|gru|predictor_array [--config run.toml]
                 [--epochs N] [--seed K] [--device cpu|cuda] [--out checkpoints/NAME] [--logdir runs/NAME]
                 [--resume checkpoints/NAME/last.pt]
    hcdrnn-train --sweep configs/sweeps/table1.toml [--backend local|ray] [--ray-address ADDR]
                 [--max-concurrent N] [--data data/stewart.h5] [--out sweeps/NAME]

A bad input (an unknown model, a bad config value, fewer than one epoch, fewer epochs than the
checkpoint resumed has, an output directory that cannot be written) exits with status 2 and one
``error:`` line before anything is trained. Resuming a checkpoint that already has its epochs prints
``nothing to train: …`` and exits 0 without writing any file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hcdrnn.errors import ArgumentParser, ConfigError, HcdrnnError, report
from hcdrnn.fileio import check_output_dir
from hcdrnn.models import list_models
from hcdrnn.parallel import limit_threads

__all__ = ["get_args_parser", "main", "model_choice"]


def _model_names() -> list[str]:
    return list_models(kind="array") + list_models(kind="network")


def get_args_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description="Train an H_p-step predictor array (HCDRNN, DRNN, MLP or GRU members).")
    p.add_argument("--data", default=None, help="dataset file (.h5 or .csv) from `hcdrnn-data` "
                        "(required, but with --sweep: default data/stewart.h5)")
    p.add_argument("--model", default=None,
                   help=f"an array model {list_models(kind='array')}, or a member network "
                        f"{list_models(kind='network')}: the predictor_array of those members (default: the config's "
                        "model_name, or the checkpoint's with --resume)")
    p.add_argument("--config", default=None, help="TOML file with [model] and [train] sections")
    p.add_argument("--epochs", type=int, default=None, help="total number of epochs, >= 1 (with --resume: to reach)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--device", choices=["cpu", "cuda"], default=None)
    p.add_argument("--out", default=None, help="run directory for config.json, last.pt, best.pt "
                        "(default checkpoints/MODEL, e.g. checkpoints/predictor_array_hcdrnn for --model hcdrnn; "
                        "with --resume the checkpoint's directory)")
    p.add_argument("--logdir", default=None, help="TensorBoard directory (default runs/<name of --out>)")
    p.add_argument("--resume", default=None, help="checkpoint to continue from exactly")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    s = p.add_argument_group("sweeps (hcdrnn.train.sweep; README 'Scaling out')")
    s.add_argument("--sweep", default=None, help="sweep TOML file: base config + [sweep]; --out defaults to sweeps/<stem>")
    s.add_argument("--backend", choices=["local", "ray"], default="local", help="where the trials run (default local)")
    s.add_argument("--ray-address", default=None, help="Ray cluster to join: auto or HOST:PORT (default: a local Ray)")
    s.add_argument("--max-concurrent", type=int, default=None, help="trials at a time (default: the CPU count)")
    return p


def model_choice(model: str | None, file_cfg: dict[str, Any]) -> str | None:
    """The array model to train for ``--model`` and the config file's ``model_name``.

    A member network name (``hcdrnn``, ``drnn``, ``mlp``, ``gru``, …) means the file's array model
    (default ``predictor_array``) with ``[model] member`` set to it in ``file_cfg``; a member the
    file names otherwise is a :class:`ConfigError`."""
    file_name = file_cfg.pop("model_name", None)
    if model is None or model not in list_models(kind="network"):
        return model or file_name  # resolve_config refuses an unknown name
    section = file_cfg.setdefault("model", {})
    if section.get("member", model) != model:
        raise ConfigError(f"--model {model!r} clashes with member = {section['member']!r} in --config")
    section["member"] = model
    return file_name if file_name is not None else "predictor_array"


def _resume_is_complete(config: dict[str, Any], resume: dict[str, Any], option: str) -> bool:
    """Whether the checkpoint ``resume`` already has the resolved ``config``'s epochs (nothing to train);
    :class:`ConfigError` when it has more (``option`` names where the epochs came from)."""
    epochs, done = config["train"]["epochs"], int(resume["epoch"])
    if epochs < done:
        raise ConfigError(f"{option} {epochs} is below the checkpoint's epoch {done}: a resumed run cannot train "
                          f"fewer epochs than it has; pass --epochs > {done} to continue")
    return epochs == done


def sweep_main(args: argparse.Namespace) -> int:
    """``--sweep``: run or resume a sweep; 0 when every trial finished, 1 when some failed."""
    from hcdrnn.train.sweep import run_sweep

    clash = [f for f in ("model", "config", "epochs", "seed", "device", "logdir", "resume") if getattr(args, f) is not None]
    if clash:
        raise ConfigError(f"--sweep takes everything from the sweep file; drop {['--' + f for f in clash]}")
    check_output_dir(args.out if args.out is not None else Path("sweeps") / Path(args.sweep).stem, "--out")
    summary = run_sweep(args.sweep, args.data or "data/stewart.h5", args.out, backend=args.backend,
                        max_concurrent=args.max_concurrent, ray_address=args.ray_address, progress=not args.no_progress)
    failed = summary[summary["status"] != "done"]
    cols = [c for c in ("id", "status", "train_mse", "test_mse", "train_seconds") if c in summary]
    print(summary[cols].to_string())
    if len(failed):
        print(f"{len(failed)} of {len(summary)} trials failed (see their status)", file=sys.stderr)
    return 1 if len(failed) else 0


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    args = get_args_parser().parse_args(argv)
    from hcdrnn.data import load_dataset
    from hcdrnn.train import load_checkpoint, load_toml, resolve_config, run_training, write_config
    from hcdrnn.train.config import check_epochs

    limit_threads(1)  # torch and NumPy's BLAS: many small ops, one thread is faster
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
            saved = resume["config"]
            if args.model is not None and args.model not in (resume["model_name"], saved["model"].get("member")):
                raise ConfigError(f"--model {args.model!r} differs from the checkpoint's {resume['model_name']!r} "
                                  f"of {saved['model'].get('member')!r} members")
            if args.seed is not None and args.seed != saved["train"]["seed"]:
                raise ConfigError("--seed cannot change on --resume")
            model_name = resume["model_name"]
            config = resolve_config(model_name, {"model": saved["model"], "train": saved["train"]}, cli)
            default_out = Path(args.resume).parent  # a resumed run goes on writing where it was
        else:
            file_cfg = load_toml(args.config) if args.config is not None else {}
            model_name = model_choice(args.model, file_cfg)
            if model_name is None:
                raise ConfigError(f"--model (or model_name in --config) is required; one of {_model_names()}")
            config = resolve_config(model_name, file_cfg, cli)
            member = args.model if args.model in list_models(kind="network") else None
            # a member's run goes beside the shipped zoo, never over it (checkpoints/hcdrnn is the zoo's)
            default_out = Path("checkpoints") / (model_name if member is None else f"{model_name}_{member}")
        check_epochs(config)
        if resume is not None:
            option = "--epochs" if args.epochs is not None else "the checkpoint's [train] epochs"
            if _resume_is_complete(config, resume, option):  # before any file is written: nothing changes
                print(f"nothing to train: {args.resume} is already at epoch {resume['epoch']} of {config['train']['epochs']}")
                return 0
        out = Path(args.out) if args.out is not None else default_out
        logdir = Path(args.logdir) if args.logdir is not None else Path("runs") / out.name
        check_output_dir(out, "--out")
        check_output_dir(logdir, "--logdir")
        dataset = load_dataset(args.data)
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
