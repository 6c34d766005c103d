"""Reading and writing dataset files in either format (:mod:`hcdrnn.data.hdf5`, :mod:`hcdrnn.data.csv_io`).

The format is chosen by the extension, else (reading) by the content; every write is validated first
and atomic. Every problem with a file or a dataset raises one :class:`DatasetError` naming the file
and the field.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from hcdrnn.data.csv_io import CSV_MAGIC, CSV_SUFFIXES, load_csv, write_csv
from hcdrnn.data.hdf5 import HDF5_SIGNATURE, HDF5_SUFFIXES, load_hdf5, write_hdf5
from hcdrnn.data.records import Dataset
from hcdrnn.data.validation import converting, validate
from hcdrnn.errors import DatasetError
from hcdrnn.fileio import atomic_write


def save_dataset(ds: Dataset, path: str | os.PathLike) -> None:
    """Validate ``ds`` and write it atomically as HDF5 (``.h5``/``.hdf5``) or CSV (``.csv``)."""
    suffix = Path(path).suffix.lower()
    if suffix in HDF5_SUFFIXES:
        save_hdf5(ds, path)
    elif suffix in CSV_SUFFIXES:
        save_csv(ds, path)
    else:
        raise DatasetError(f"{os.fspath(path)}: unknown dataset extension {suffix!r}; use .h5, .hdf5 or .csv")


def save_hdf5(ds: Dataset, path: str | os.PathLike) -> None:
    """Validate ``ds`` and write it atomically in the layout of :mod:`hcdrnn.data.hdf5`."""
    validate(ds, f"{os.fspath(path)} (not written)")
    _atomic_write(Path(path), lambda tmp: write_hdf5(ds, tmp))


def save_csv(ds: Dataset, path: str | os.PathLike) -> None:
    """Validate ``ds`` and write it atomically as one long CSV table with a ``# hcdrnn {json}`` first line."""
    validate(ds, f"{os.fspath(path)} (not written)")
    _atomic_write(Path(path), lambda tmp: write_csv(ds, tmp))


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """:func:`hcdrnn.fileio.atomic_write`, an ``OSError`` reported as a :class:`DatasetError` naming ``path``."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot create the directory {path.parent}: {exc}") from exc
    try:
        atomic_write(path, write)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot write: {exc}") from exc


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read an HDF5 or CSV dataset (by extension, else by content) and validate it."""
    source = os.fspath(path)
    if not os.path.exists(source):
        raise DatasetError(f"{source}: no such file")
    if os.path.isdir(source):
        raise DatasetError(f"{source}: is a directory, not a dataset file")
    fmt = _detect_format(source)
    return load_hdf5(source) if fmt == "hdf5" else load_csv(source)


def _detect_format(source: str) -> str:
    suffix = Path(source).suffix.lower()
    if suffix in HDF5_SUFFIXES:
        return "hdf5"
    if suffix in CSV_SUFFIXES:
        return "csv"
    with converting(source, "file"), open(source, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        head = fh.read(len(CSV_MAGIC))
        for offset in [0] + [512 << k for k in range(32)]:  # HDF5 looks for its signature here
            if offset + len(HDF5_SIGNATURE) > size:
                break
            fh.seek(offset)
            if fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                return "hdf5"
    if head == CSV_MAGIC.encode():
        return "csv"
    expected = f"neither HDF5 (no signature) nor hcdrnn CSV (no {CSV_MAGIC.strip()!r} first line)"
    raise DatasetError(f"{source}: not a dataset file: {expected}")
