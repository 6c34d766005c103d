"""Files in and out: the one TOML reader, the one atomic writer and the output-path checks.

Every configuration file (run configs, sweep files, Monte-Carlo study files) is read by
:func:`read_toml`; every file the project writes (datasets, checkpoints, configs, plant JSON, tables,
figures, reports) goes through :func:`atomic_write`; every command line checks its output paths with
:func:`check_output_file` / :func:`check_output_dir` before any long work.
"""

from __future__ import annotations

import contextlib
import os
import tomllib
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from hcdrnn.errors import ConfigError

__all__ = ["atomic_write", "check_output_dir", "check_output_file", "read_toml", "temp_name", "write_text"]

_TYPE_WORDS = {dict: "a table", str: "a string", int: "an integer", float: "a number", list: "an array", bool: "a boolean"}


def read_toml(path: str | os.PathLike, what: str = "config file", keys: Mapping[str, type] | None = None) -> dict[str, Any]:
    """Read the TOML file ``path`` (``what`` names it in messages) and return its top-level table.

    With ``keys`` (top-level key -> type: ``dict`` for a ``[section]``), any other top-level key or
    section, or one of another type, is a :class:`ConfigError` naming the file and the key; so are a
    missing or unreadable file and invalid TOML."""
    name = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{what} {name!r} not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read {what} {name!r}: {exc}") from None
    if keys is not None:
        unknown = sorted(set(data) - set(keys))
        if unknown:
            raise ConfigError(f"unknown config keys/sections {unknown} in {name!r}; valid: {list(keys)}")
        for key, kind in keys.items():
            if key in data and not (isinstance(data[key], kind) and not (kind is int and isinstance(data[key], bool))):
                if kind is dict:
                    raise ConfigError(f"[{key}] in {name!r} must be a table, got {data[key]!r}")
                raise ConfigError(f"{key} in {name!r} must be {_TYPE_WORDS.get(kind, kind.__name__)}, got {data[key]!r}")
    return data


def temp_name(path: Path) -> Path:
    """A fresh temporary name beside ``path``: ``.NAME.<12 hex digits>.tmp``."""
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any] | str | bytes) -> Path:
    """Write ``path`` so that it is never seen half-written; returns it as a ``Path``.

    ``write`` is the content (``str`` as UTF-8, or ``bytes``) or a function that writes a file at the
    path it is given. The file goes to a temporary name in the same directory (created if needed),
    is ``fsync``-ed and ``os.replace``-d onto ``path``, then the directory is ``fsync``-ed: after a
    crash at any moment ``path`` is the old file or the new one, never a torn one (at worst a stale
    ``.NAME.*.tmp`` is left beside it). The file gets the permissions of ``open`` (0666 less the
    umask). On any failure the temporary file is removed and the error propagates."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))  # honours the umask, unlike mkstemp
        if isinstance(write, (str, bytes)):
            tmp.write_bytes(write.encode("utf-8") if isinstance(write, str) else write)
        else:
            write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write` of ``text`` (UTF-8)."""
    return atomic_write(path, text)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (POSIX; a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------- output paths
def _creatable_dir(directory: Path, label: str) -> None:
    """``directory`` exists as a writable directory, or can be created: its nearest existing
    ancestor is a writable directory."""
    probe = directory
    while not probe.exists():
        if probe.is_symlink():
            raise ConfigError(f"{label}: cannot create {str(probe)!r}: it is a broken symbolic link")
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{label}: cannot create {str(directory)!r}: {str(probe)!r} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        verb = "cannot write into" if probe == directory else f"cannot create {str(directory)!r}:"
        raise ConfigError(f"{label}: {verb} {str(probe)!r} (not writable)")


def check_output_file(path: str | os.PathLike, option: str) -> None:
    """Check, before any long work, that the file ``path`` (given as ``option``) can be written:
    it is not a directory and its directory exists writable or can be created; else :class:`ConfigError`."""
    path = Path(path)
    label = f"{option} {str(path)!r}"
    if path.is_dir():
        raise ConfigError(f"{label}: is a directory, not a file name")
    _creatable_dir(path.parent if str(path.parent) else Path("."), label)


def check_output_dir(path: str | os.PathLike, option: str) -> None:
    """Check, before any long work, that the directory ``path`` (given as ``option``) exists writable
    or can be created, and is not a file; else :class:`ConfigError`."""
    path = Path(path)
    label = f"{option} {str(path)!r}"
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{label}: is a file, not a directory")
    _creatable_dir(path, label)
