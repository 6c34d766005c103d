"""Validation of a :class:`~hcdrnn.data.records.Dataset`, and the checks the file readers share.

Every problem raises one :class:`DatasetError` naming the source (a file, or ``<memory>``) and the field.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from hcdrnn.data.records import (
    ARRAY_FIELDS,
    REQUIRED_FIELDS,
    SPLITS,
    SUPPORTED_VERSIONS,
    Dataset,
    TrajectoryRecord,
    field_columns,
    h5_label,
)
from hcdrnn.errors import DatasetError
from hcdrnn.plant.params import StewartParams


_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*\Z")  # safe as an HDF5 group name and a CSV cell
_EXTRA_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_T_RTOL = 1e-9  # allowed deviation of t from the dt grid, relative to dt

Label = Callable[[str, "str | None"], str]  # how messages name a trajectory or its field: h5_label, csv_label


def field_error(source: str, where: str, problem: str) -> DatasetError:
    """The error for ``problem`` at ``where`` (a field, a line) of ``source``."""
    return DatasetError(f"{source}: {where}: {problem}")


def validate(ds: Dataset, source: str = "<memory>", label: Label = h5_label) -> None:
    """Raise :class:`DatasetError` (naming ``source`` and the field) unless ``ds`` is a valid dataset.

    The loaders apply the same checks: a supported format version, a plant, a positive finite dt,
    JSON-able generator metadata, at least one trajectory; per trajectory a valid name and split,
    ``t`` finite on the grid ``t0 + k·dt`` with ``t0`` a whole multiple of dt, and finite (N, 6) arrays.
    ``label`` names a trajectory's fields in the messages (the CSV reader passes ``csv_label``).
    """
    if not isinstance(ds, Dataset):
        raise DatasetError(f"{source}: not a Dataset but {type(ds).__name__}")
    check_version(ds.format_version, source)
    if not isinstance(ds.plant, StewartParams):
        raise field_error(source, "plant", f"must be a StewartParams, got {type(ds.plant).__name__}")
    dt = check_dt(ds.dt, source)
    if not isinstance(ds.generator, dict):
        raise field_error(source, "generator", f"must be a dict, got {type(ds.generator).__name__}")
    try:
        json.dumps(ds.generator, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise field_error(source, "generator", f"is not strict JSON ({exc})") from exc
    if not isinstance(ds.trajectories, dict) or not ds.trajectories:
        raise field_error(source, "trajectories", "the dataset has no trajectories")
    for key, rec in ds.trajectories.items():
        _check_record(key, rec, dt, source, label)


def check_version(version: Any, source: str) -> None:
    """Raise unless ``version`` is an integer format version this code reads."""
    if isinstance(version, (bool, np.bool_)) or not isinstance(version, (int, np.integer)):
        raise field_error(source, "format_version", f"must be an integer, got {version!r}")
    if int(version) not in SUPPORTED_VERSIONS:
        raise field_error(
            source, "format_version", f"unsupported version {int(version)}; supported: {list(SUPPORTED_VERSIONS)}"
        )


def check_dt(dt: Any, source: str) -> float:
    """``dt`` as a float; raise unless it is a positive finite number."""
    if isinstance(dt, (bool, np.bool_)) or not isinstance(dt, (int, float, np.integer, np.floating)):
        raise field_error(source, "dt", f"must be a number of seconds, got {dt!r}")
    if not (math.isfinite(float(dt)) and dt > 0):
        raise field_error(source, "dt", f"must be positive and finite, got {float(dt)!r}")
    return float(dt)


def _check_record(key: Any, rec: Any, dt: float, source: str, label: Label) -> None:
    where = label(str(key))
    if not isinstance(key, str) or not _NAME_RE.match(key):
        raise field_error(source, where, "invalid trajectory name: use letters, digits, '_', '.', '-'")
    if not isinstance(rec, TrajectoryRecord):
        raise field_error(source, where, f"not a TrajectoryRecord but {type(rec).__name__}")
    if rec.name != key:
        raise field_error(source, where, f"the record is named {rec.name!r}")
    if rec.split not in SPLITS:
        raise field_error(source, where, f"split must be 'train' or 'test', got {rec.split!r}")
    if not isinstance(rec.kind, str):
        raise field_error(source, where, f"kind must be a string, got {rec.kind!r}")
    n = _check_time(rec.t, dt, source, label(key, "t"))
    for fld in ARRAY_FIELDS:
        _check_array(getattr(rec, fld), n, source, label(key, fld), field_columns(fld))
    if not isinstance(rec.extras, dict):
        raise field_error(source, label(key, "extras"), f"must be a dict, got {type(rec.extras).__name__}")
    for name, arr in rec.extras.items():
        if not isinstance(name, str) or not _EXTRA_RE.match(name) or name in REQUIRED_FIELDS:
            problem = "invalid extra name: use an identifier other than a field name"
            raise field_error(source, label(key, str(name)), problem)
        _check_array(arr, n, source, label(key, name), field_columns(name))


def _check_numeric(arr: Any, source: str, where: str) -> None:
    if not isinstance(arr, np.ndarray):
        raise field_error(source, where, f"must be a numpy array, got {type(arr).__name__}")
    if arr.dtype.kind not in "fiu":
        raise field_error(source, where, f"must hold real numbers, got dtype {arr.dtype}")


def _check_time(t: Any, dt: float, source: str, where: str) -> int:
    _check_numeric(t, source, where)
    if t.ndim != 1 or t.shape[0] < 1:
        raise field_error(source, where, f"must have shape (N,) with N ≥ 1, got {t.shape}")
    t = t.astype(np.float64, copy=False)
    finite = np.isfinite(t)
    if not finite.all():
        raise field_error(source, where, f"contains NaN or inf at row {int(np.flatnonzero(~finite)[0])}")
    with np.errstate(all="ignore"):
        k0 = np.round(t[0] / dt)
        grid = (k0 + np.arange(t.shape[0])) * dt  # (N,)
        # 1e-9·dt, plus the few ulps of |t| that the grid's own rounding costs
        tol = _T_RTOL * dt + 4 * np.finfo(np.float64).eps * np.abs(grid)
        bad = np.flatnonzero(~(np.abs(t - grid) <= tol))
    if bad.size and bad[0] == 0:
        raise field_error(source, where, f"starts at {float(t[0])!r}, which is not a whole multiple of dt = {dt!r}")
    if bad.size:
        r = int(bad[0])
        raise field_error(
            source, where, f"not uniformly spaced by dt = {dt!r}: t[{r}] = {float(t[r])!r}, expected {float(grid[r])!r}"
        )
    return t.shape[0]


def _check_array(arr: Any, n: int, source: str, where: str, columns: tuple[str, ...]) -> None:
    _check_numeric(arr, source, where)
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise field_error(source, where, f"must have shape (N, 6), got {arr.shape}")
    if arr.shape[0] != n:
        raise field_error(source, where, f"has {arr.shape[0]} rows but t has {n}")
    bad = ~np.isfinite(arr)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise field_error(source, where, f"contains NaN or inf at row {r} (column {columns[c]!r})")


@contextlib.contextmanager
def converting(source: str, where: str, what: str = "cannot read") -> Iterator[None]:
    """Turn any failure of the layers below (h5py, pandas, json, decoding) into one DatasetError.

    Corrupt files make those libraries raise almost any exception type, so this boundary catches
    them all; errors already raised as DatasetError pass through unchanged.
    """
    try:
        yield
    except DatasetError:
        raise
    except Exception as exc:
        raise field_error(source, where, f"{what} ({type(exc).__name__}: {exc})") from exc


def parse_plant(value: Any, source: str) -> StewartParams:
    """The plant from its JSON text (HDF5) or object (CSV header); never treats the text as a path."""
    with converting(source, "plant", "invalid plant parameters"):
        d = json.loads(value) if isinstance(value, str) else value
        return StewartParams.from_dict(d)  # ConfigError (and any other failure) → DatasetError
