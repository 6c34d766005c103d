"""Command line ``hcdrnn-evaluate`` (also ``python evaluate.py``): the paper's tables and figures
from trained checkpoints, or a Monte-Carlo study.

    hcdrnn-evaluate [--checkpoints checkpoints/] [--data data/stewart.h5] [--out results/]
                    [--only NAME ...] [--controllers ID ...] [--max-concurrent N]
    hcdrnn-evaluate --monte-carlo configs/monte_carlo/default.toml [--backend local|ray]
                    [--ray-address ADDR] [--max-concurrent N]

Writes results/table{1..6}.md/.csv, results/fig5_*.png … fig13_*.png and results/REPORT.md. A run
that could write nothing it was asked for (no usable checkpoint for any selected stage, an output
directory that cannot be written) exits with status 2 and one ``error:`` line before any work.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hcdrnn.errors import ArgumentParser, HcdrnnError
from hcdrnn.errors import report as report_error
from hcdrnn.fileio import check_output_dir
from hcdrnn.parallel import limit_threads

__all__ = ["get_args_parser", "main"]


def get_args_parser() -> argparse.ArgumentParser:
    from hcdrnn.control.registry import list_controllers
    from hcdrnn.experiments.run import PREDICTION_STAGES
    from hcdrnn.experiments.tracking import ABLATIONS, EXPERIMENTS

    p = ArgumentParser(description="Reproduce the paper's tables and figures from trained checkpoints.")
    p.add_argument("--checkpoints", type=Path, default=Path("checkpoints"), help="model zoo directory (default: %(default)s)")
    p.add_argument("--data", type=Path, default=Path("data/stewart.h5"), help="dataset (default: %(default)s)")
    p.add_argument("--out", type=Path, default=Path("results"), help="output directory (default: %(default)s)")
    p.add_argument("--only", nargs="+", default=(), metavar="NAME",
                   help=f"run these stages (default: all but the ablations); prediction: {', '.join(PREDICTION_STAGES)}; "
                        f"closed-loop experiments: {', '.join(EXPERIMENTS)}; NMPC ablations: {', '.join(ABLATIONS)}")
    p.add_argument("--controllers", nargs="+", default=(), metavar="ID",
                   help=f"run only these controllers (default: all whose checkpoints exist): {', '.join(list_controllers())}")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    mc = p.add_argument_group("where tasks run (the closed-loop stages, one task per controller; or a Monte-Carlo study)")
    mc.add_argument("--monte-carlo", type=Path, default=None, metavar="FILE.toml",
                    help="run the study file's scenarios for every controller it lists "
                         "(e.g. configs/monte_carlo/default.toml): Table 7, Figure 14, a REPORT.md section")
    mc.add_argument("--backend", choices=("local", "ray"), default="local",
                    help="where the tasks run (default: %(default)s; ray: pip install .[ray])")
    mc.add_argument("--ray-address", default=None, metavar="ADDR",
                    help="Ray cluster to join ('auto' or HOST:PORT; default: start a local Ray)")
    mc.add_argument("--max-concurrent", type=int, default=None, metavar="N",
                    help="tasks at once (default: the CPU count; 1: in this process, one after the other)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    args = get_args_parser().parse_args(argv)
    from hcdrnn.experiments.run import EvalOptions, run_evaluation

    limit_threads(1)  # torch and NumPy's BLAS: many small ops, one thread is faster
    opts = EvalOptions(args.checkpoints, args.data, args.out, tuple(args.only), tuple(args.controllers),
                       not args.no_progress, args.max_concurrent, args.backend, args.ray_address)
    try:
        check_output_dir(opts.out, "--out")
        if args.monte_carlo is not None:
            from hcdrnn.experiments.monte_carlo import run_monte_carlo

            report = run_monte_carlo(args.monte_carlo, checkpoints=opts.checkpoints, data=opts.data, out=opts.out,
                                     backend=args.backend, max_concurrent=args.max_concurrent,
                                     ray_address=args.ray_address, progress=opts.progress)
        else:
            report = run_evaluation(opts)  # checks the checkpoints first (run.check_checkpoints)
    except (HcdrnnError, OSError) as exc:
        return report_error(exc)
    print(f"wrote {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
