"""The project's exception hierarchy.

Every error the library raises on bad input is an :class:`HcdrnnError`, so callers (and the CLIs,
which turn it into one line on stderr and exit status 2) can catch the project's errors apart from
programming bugs.
"""

import argparse as _argparse
import sys as _sys


class HcdrnnError(Exception):
    """Base class of every error this package raises on bad input or bad state."""


class ConfigError(HcdrnnError, ValueError):
    """A parameter, configuration key or value is missing, unknown, of the wrong type or out of range."""


class WorkspaceError(HcdrnnError, ValueError):
    """A pose lies outside the platform's workspace: a leg beyond its length limits, or a near-singular Jacobian."""


class SimulationError(HcdrnnError, RuntimeError):
    """A simulation produced a non-finite state or left the workspace."""


class DatasetError(HcdrnnError, ValueError):
    """A dataset file is missing, unreadable, truncated, of another format version, or holds invalid data."""


class DivergenceError(HcdrnnError, RuntimeError):
    """Training diverged: a non-finite loss or weight, or a weight above ``TrainConfig.max_abs_weight``."""


# ---------------------------------------------------------------------------------------- command lines
# Every CLI prints a bad input as one line, ``error: …``, on stderr and exits with status 2
# (docs/errors.md lists the cases): library errors are caught as HcdrnnError, command-line errors by
# this parser.
class ArgumentParser(_argparse.ArgumentParser):
    """An ``argparse.ArgumentParser`` that reports a bad command line as one line (``error: PROG:
    MESSAGE (see PROG --help)``) on stderr and exits with status 2, like the library's errors."""

    def error(self, message: str):  # type: ignore[override]
        message = " ".join(str(message).split())
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def positive(kind: type = int):
    """An argparse ``type`` accepting a finite number > 0 of ``kind`` (int or float)."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise _argparse.ArgumentTypeError(f"must be a positive {kind.__name__}, got {text!r}") from None
        if not (value > 0 and value != float("inf")):
            raise _argparse.ArgumentTypeError(f"must be a positive {kind.__name__}, got {text!r}")
        return value

    parse.__name__ = f"positive {kind.__name__}"
    return parse


def one_line(exc: BaseException) -> str:
    """``exc``'s message on one line (the lines of a multi-line message joined by ``"; "``)."""
    text = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return text or type(exc).__name__


def report(exc: BaseException) -> int:
    """Print ``error: MESSAGE`` for a bad input on stderr, as one line; return the exit status 2.

    An ``OSError`` (a file that cannot be read or written) is shown as ``FILE: REASON``."""
    if isinstance(exc, OSError) and not isinstance(exc, HcdrnnError) and exc.strerror:
        names = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        text = f"{names}: {exc.strerror}" if names else exc.strerror
    else:
        text = one_line(exc)
    print(f"error: {text}", file=_sys.stderr)
    return 2
