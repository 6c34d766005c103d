"""Command line: ``python -m hcdrnn.data generate …`` and ``python -m hcdrnn.data info FILE``."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from hcdrnn.errors import ArgumentParser, ConfigError, DatasetError, HcdrnnError, report
from hcdrnn.fileio import check_output_file
from hcdrnn.parallel import limit_threads


def get_args_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="python -m hcdrnn.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="simulate the plant and write a dataset")
    gen.add_argument("--out", type=Path, default=Path("data/stewart.h5"), help="HDF5 file to write (default: %(default)s)")
    gen.add_argument("--csv", type=Path, default=None, help="also write the same data as one long CSV table")
    gen.add_argument("--trajectories", type=int, default=40, help="random excitation paths (default: %(default)s)")
    gen.add_argument("--duration", type=float, default=20.0, help="seconds per random path (default: %(default)s)")
    gen.add_argument("--dt", type=float, default=0.01, help="sampling interval in s (default: %(default)s)")
    gen.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    gen.add_argument("--plant", type=Path, default=None, help="plant parameters JSON (default: the built-in plant)")
    gen.add_argument("--no-paper-paths", action="store_true", help="leave out the paper's paths (27)-(29)")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    info = sub.add_parser("info", help="print a summary of a dataset (HDF5 or CSV)")
    info.add_argument("file", type=Path)
    return parser


def generate(args: argparse.Namespace) -> None:
    from hcdrnn.data.dataset import CSV_SUFFIXES, HDF5_SUFFIXES, save_dataset
    from hcdrnn.data.generate import GeneratorConfig, generate_dataset
    from hcdrnn.plant.params import StewartParams, default_params

    # Check the output names and that they can be written before the minutes of simulation, not after.
    for path, suffixes, option in ((args.out, HDF5_SUFFIXES + CSV_SUFFIXES, "--out"), (args.csv, CSV_SUFFIXES, "--csv")):
        if path is not None and path.suffix.lower() not in suffixes:
            raise DatasetError(f"{path}: {option} needs a file name ending in {' or '.join(suffixes)}")
        if path is not None and path.is_dir():
            raise DatasetError(f"{path}: {option} is a directory, not a file name")
        if path is not None:
            check_output_file(path, option)
    try:
        params = StewartParams.from_json(args.plant) if args.plant else default_params()
    except ConfigError as exc:  # name the file (from_json names it only when it cannot read it)
        if str(args.plant) in str(exc):
            raise
        raise ConfigError(f"{args.plant}: {exc}") from exc
    cfg = GeneratorConfig(
        trajectories=args.trajectories,
        duration=args.duration,
        dt=args.dt,
        seed=args.seed,
        paper_paths=not args.no_paper_paths,
    )
    command = shlex.join(["python", "-m", "hcdrnn.data", *sys.argv[1:]])
    start = time.perf_counter()
    ds = generate_dataset(params, cfg, command=command, progress=not args.quiet)
    save_dataset(ds, args.out)
    written = [str(args.out)]
    if args.csv is not None:
        save_dataset(ds, args.csv)
        written.append(str(args.csv))
    print(f"wrote {', '.join(written)} in {time.perf_counter() - start:.1f} s")
    print(ds.format_summary())


def main(argv: list[str] | None = None) -> int:
    args = get_args_parser().parse_args(argv)
    # The simulation runs many small tensor ops: one thread is faster than several (and deterministic).
    limit_threads(1)
    try:
        if args.command == "generate":
            generate(args)
        else:
            from hcdrnn.data.dataset import load_dataset

            print(load_dataset(args.file).format_summary())
    except (HcdrnnError, OSError) as exc:
        return report(exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
