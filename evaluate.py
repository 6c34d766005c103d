"""Evaluate the shipped checkpoints: ``python evaluate.py …`` is ``hcdrnn-evaluate …``
(the command line is :mod:`hcdrnn.experiments.cli`; ``--help`` lists its options)."""

import sys

from hcdrnn.experiments.cli import get_args_parser, main

__all__ = ["get_args_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
