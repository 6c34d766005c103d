"""Train a predictor array on a recorded dataset: ``python train.py …`` is ``hcdrnn-train …``
(the command line is :mod:`hcdrnn.train.cli`; ``--help`` lists its options)."""

import sys

from hcdrnn.train.cli import get_args_parser, main, sweep_main

__all__ = ["get_args_parser", "main", "sweep_main"]

if __name__ == "__main__":
    sys.exit(main())
