"""The dataset model and its two file formats: HDF5 (primary) and one long CSV table.

A :class:`Dataset` holds a plant, a sample time ``dt`` and named trajectories, each split into
``train`` or ``test``. Outside tools read the HDF5 layout, so its names are fixed:

* root attributes ``plant`` (the :class:`StewartParams` JSON), ``dt`` (float, s), ``format_version``
  (int) and ``generator`` (JSON string);
* one group ``/trajectories/<name>/`` per trajectory, in the dataset's order, with attributes ``split``
  and ``kind`` and the float64 datasets ``t`` (N,) and ``pose``, ``pose_dot``, ``pose_ddot``, ``forces``,
  ``pose_ref`` (N, 6), plus any extras (N, 6); every dataset has a ``units`` attribute, the (N, 6) ones
  also ``columns`` (the CSV's column names, e.g. ``x,y,z,roll,pitch,yaw`` or ``F1,…,F6``).

String attributes are fixed-length UTF-8 (h5py reads them as ``bytes``: ``.decode()`` them). Files
use the HDF5 1.8 format (readable by HDF5 ≥ 1.8), whose metadata carries checksums, and every dataset
has a fletcher32 checksum, so a corrupt file is reported rather than read as data.

The CSV is one row per sample: ``trajectory, split, t, x … yaw, x_dot … yaw_dot, F1 … F6``, then
``x_ddot … yaw_ddot, x_ref … yaw_ref`` and extras as ``<extra>_1 … <extra>_6`` (empty cells where a
trajectory lacks that extra). Its first line is ``# hcdrnn {json}`` with the plant, dt, format
version, generator, and per trajectory its kind, row count and extras. Floats are written as
``repr`` (the shortest text that reads back as the same float64), so both formats round-trip exactly.

Every problem with a file or a dataset raises one :class:`DatasetError` naming the file and the field.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import re
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pandas as pd

from hcdrnn.errors import DatasetError
from hcdrnn.fileio import atomic_write
from hcdrnn.plant.params import StewartParams
from hcdrnn.plant.trajectories import POSE_NAMES

FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
FORCE_NAMES = ("F1", "F2", "F3", "F4", "F5", "F6")
REQUIRED_FIELDS = ("t", "pose", "pose_dot", "pose_ddot", "forces", "pose_ref")
ARRAY_FIELDS = REQUIRED_FIELDS[1:]  # the (N, 6) ones
SPLITS = ("train", "test")
UNITS = {
    "t": "s",
    "pose": "m, m, m, rad, rad, rad",
    "pose_dot": "m/s, m/s, m/s, rad/s, rad/s, rad/s",
    "pose_ddot": "m/s^2, m/s^2, m/s^2, rad/s^2, rad/s^2, rad/s^2",
    "forces": "N",
    "pose_ref": "m, m, m, rad, rad, rad",
    "forces_feedforward": "N",
    "forces_excitation": "N",
}
HDF5_SUFFIXES = (".h5", ".hdf5")
CSV_SUFFIXES = (".csv",)
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
CSV_MAGIC = "# hcdrnn "
_POSE_SUFFIX = {"pose": "", "pose_dot": "_dot", "pose_ddot": "_ddot", "pose_ref": "_ref"}
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*\Z")  # safe as an HDF5 group name and a CSV cell
_EXTRA_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_AXIS_UNITS = (
    dict.fromkeys(POSE_NAMES[:3], "m") | dict.fromkeys(POSE_NAMES[3:], "rad") | dict.fromkeys(FORCE_NAMES, "N")
)
_T_RTOL = 1e-9  # allowed deviation of t from the dt grid, relative to dt


def field_columns(name: str) -> tuple[str, ...]:
    """Column names of an (N, 6) field: ``x … yaw`` (+ ``_dot``/``_ddot``/``_ref``), ``F1 … F6``, ``<extra>_1 … _6``."""
    if name == "forces":
        return FORCE_NAMES
    if name in _POSE_SUFFIX:
        return tuple(p + _POSE_SUFFIX[name] for p in POSE_NAMES)
    return tuple(f"{name}_{i}" for i in range(1, 7))


def units_of(name: str) -> str:
    """Units of a field; an extra whose name starts with ``forces`` is in N, other extras are unspecified ("")."""
    return UNITS.get(name, "N" if name.startswith("forces") else "")


CSV_LEADING_COLUMNS = ("trajectory", "split", "t", *field_columns("pose"), *field_columns("pose_dot"), *FORCE_NAMES)
_CSV_TRAILING_FIELDS = ("pose_ddot", "pose_ref")


# ---------------------------------------------------------------------------------------- model
@dataclass(eq=False)
class TrajectoryRecord:
    """One recorded trajectory; all arrays share the sample count N of ``t``."""

    name: str
    split: str  # "train" or "test"
    t: np.ndarray  # (N,) s, on the grid t0 + k·dt
    pose: np.ndarray  # (N, 6) the plant's true response
    pose_dot: np.ndarray  # (N, 6)
    pose_ddot: np.ndarray  # (N, 6)
    forces: np.ndarray  # (N, 6) applied, zero-order hold: forces[k] acts over [t_k, t_k+1)
    pose_ref: np.ndarray  # (N, 6) the desired path
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # further (N, 6) arrays
    kind: str = ""  # e.g. "excitation", "sinusoid"

    def __len__(self) -> int:
        return int(np.shape(self.t)[0])

    def arrays(self) -> Iterator[tuple[str, np.ndarray]]:
        """``(field, array)`` for ``t``, the required (N, 6) fields, then the extras in their order."""
        for name in REQUIRED_FIELDS:
            yield name, getattr(self, name)
        yield from self.extras.items()

    def __eq__(self, other: object) -> bool:
        """Equal names, split, kind, extras' names and exactly equal array values."""
        if not isinstance(other, TrajectoryRecord):
            return NotImplemented
        if (self.name, self.split, self.kind) != (other.name, other.split, other.kind):
            return False
        if set(self.extras) != set(other.extras):
            return False
        mine, theirs = dict(self.arrays()), dict(other.arrays())
        return all(np.array_equal(mine[k], theirs[k]) for k in mine)

    __hash__ = None  # mutable

    def __repr__(self) -> str:
        return (
            f"TrajectoryRecord(name={self.name!r}, split={self.split!r}, kind={self.kind!r}, "
            f"N={np.shape(self.t)[0] if np.ndim(self.t) else '?'}, extras={list(self.extras)})"
        )


class TrajectoryNotFoundError(DatasetError, KeyError):
    """A trajectory the caller asked for by name is not in the dataset (a DatasetError and a KeyError)."""

    __str__ = Exception.__str__  # KeyError's would quote the message


class Trajectories(dict):
    """``Dataset.trajectories``: a plain ``dict`` of name → record whose missing names raise a
    :class:`TrajectoryNotFoundError` naming the file and the names that are there."""

    source = "<memory>"

    def __missing__(self, key: Any) -> TrajectoryRecord:
        raise TrajectoryNotFoundError(
            f"{self.source}: {_h5_label(str(key))}: no such trajectory; the dataset has {sorted(self)}"
        )


@dataclass
class Dataset:
    """A plant, a sample time and named trajectories, with the generator's provenance."""

    plant: StewartParams
    dt: float  # s
    trajectories: dict[str, TrajectoryRecord]
    generator: dict = field(default_factory=dict)  # JSON-able: version, seed, command line, kinds, …
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if isinstance(self.trajectories, dict) and not isinstance(self.trajectories, Trajectories):
            self.trajectories = Trajectories(self.trajectories)

    def split(self, which: str) -> list[TrajectoryRecord]:
        """The trajectories of split ``which`` ("train" or "test"), in the dataset's order."""
        if which not in SPLITS:
            raise DatasetError(f"unknown split {which!r}; expected one of {list(SPLITS)}")
        return [r for r in self.trajectories.values() if r.split == which]

    @property
    def num_samples(self) -> int:
        """Samples over all trajectories."""
        return sum(len(r) for r in self.trajectories.values())

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the plant, dt and every trajectory's name, split and arrays.

        Trajectories go in name order, arrays as float64 little-endian bytes with their field name and
        shape; the generator metadata and the kinds are provenance and are left out. Stable across
        save/load in both formats.
        """
        h = hashlib.sha256(b"hcdrnn-dataset\0")
        h.update(json.dumps(self.plant.to_dict(), sort_keys=True, separators=(",", ":")).encode())
        h.update(struct.pack("<d", float(self.dt)))
        for name in sorted(self.trajectories):
            rec = self.trajectories[name]
            h.update(f"\0{name}\0{rec.split}\0".encode())
            fields = [(k, getattr(rec, k)) for k in REQUIRED_FIELDS] + sorted(rec.extras.items())
            for key, arr in fields:
                a = np.ascontiguousarray(arr, dtype="<f8")
                h.update(f"{key}\0".encode() + struct.pack(f"<{a.ndim}q", *a.shape))
                h.update(a.tobytes())
        return h.hexdigest()

    def summary(self) -> dict[str, Any]:
        """Counts per split and kind, and the range of every pose axis and force."""
        recs = list(self.trajectories.values())

        def ranges(field_name: str, names: tuple[str, ...]) -> dict[str, list[float] | None]:
            arrays = [np.asarray(getattr(r, field_name), dtype=np.float64) for r in recs if len(r)]
            if not arrays:
                return {n: None for n in names}
            lo = np.min([a.min(0) for a in arrays], axis=0)
            hi = np.max([a.max(0) for a in arrays], axis=0)
            return {n: [float(lo[i]), float(hi[i])] for i, n in enumerate(names)}

        kinds: dict[str, int] = {}
        for r in recs:
            kinds[r.kind] = kinds.get(r.kind, 0) + 1
        return {
            "format_version": self.format_version,
            "fingerprint": self.fingerprint(),
            "dt": float(self.dt),
            "trajectories": len(recs),
            "samples": self.num_samples,
            "splits": {
                s: {"trajectories": len(part), "samples": sum(len(r) for r in part)}
                for s in SPLITS
                for part in [[r for r in recs if r.split == s]]
            },
            "kinds": kinds,
            "extras": sorted({e for r in recs for e in r.extras}),
            "pose_range": ranges("pose", POSE_NAMES),
            "force_range": ranges("forces", FORCE_NAMES),
        }

    def format_summary(self) -> str:
        """:meth:`summary` as text (``python -m hcdrnn.data info FILE``)."""
        s = self.summary()
        lines = [
            f"hcdrnn dataset, format version {s['format_version']}, fingerprint {s['fingerprint'][:16]}",
            f"  dt {s['dt']:g} s; {s['trajectories']} trajectories, {s['samples']} samples "
            f"({s['samples'] * s['dt']:.6g} s)",
        ]
        for name, part in s["splits"].items():
            lines.append(f"  {name:5s} {part['trajectories']} trajectories, {part['samples']} samples")
        lines.append("  kinds: " + (", ".join(f"{k or '(none)'} ×{n}" for k, n in s["kinds"].items()) or "-"))
        lines.append("  extras: " + (", ".join(s["extras"]) or "-"))
        for title, key in (("pose range", "pose_range"), ("force range", "force_range")):
            lines.append(f"  {title}:")
            for axis, r in s[key].items():
                text = "-" if r is None else f"{r[0]:+.6g} .. {r[1]:+.6g} {_AXIS_UNITS[axis]}"
                lines.append(f"    {axis:6s} {text}")
        if self.generator:
            lines.append("  generator: " + json.dumps(self.generator, sort_keys=True, default=str))
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (
            f"Dataset(dt={self.dt!r}, trajectories={len(self.trajectories)}, samples={self.num_samples}, "
            f"format_version={self.format_version!r})"
        )


def split_validation(
    records: list[TrajectoryRecord], fraction: float, seed: int = 0
) -> tuple[list[TrajectoryRecord], list[TrajectoryRecord]]:
    """Cut training trajectories into ``(fit, validation)`` by whole trajectory, deterministically.

    The trajectories are ranked by the SHA-256 of ``seed`` and their name (so the choice does not
    depend on their order or on any RNG), and the first ``round(fraction·n)`` (at least 1 and at most
    ``n − 1`` when ``fraction > 0``) are the validation set; ``n < 2`` or ``fraction = 0`` leaves it
    empty. Both lists keep the input order; together they are the input, without overlap.
    """
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)) or not 0.0 <= fraction < 1.0:
        raise DatasetError(f"validation fraction must be a number in [0, 1), got {fraction!r}")
    names = [r.name for r in records]
    if len(set(names)) != len(names):
        raise DatasetError("split_validation: trajectory names must be unique")
    n = len(records)
    n_val = 0 if fraction == 0 or n < 2 else min(max(1, round(fraction * n)), n - 1)
    rank = sorted(names, key=lambda name: hashlib.sha256(f"{seed}\0{name}".encode()).hexdigest())
    chosen = set(rank[:n_val])
    return [r for r in records if r.name not in chosen], [r for r in records if r.name in chosen]


# ---------------------------------------------------------------------------------------- validation
Label = Callable[[str, "str | None"], str]


def _h5_label(name: str, fld: str | None = None) -> str:
    return f"/trajectories/{name}" + (f"/{fld}" if fld else "")


def _csv_label(name: str, fld: str | None = None) -> str:
    return f"trajectory {name!r}" + (f", {fld}" if fld else "")


def _err(source: str, where: str, problem: str) -> DatasetError:
    return DatasetError(f"{source}: {where}: {problem}")


def validate(ds: Dataset, source: str = "<memory>") -> None:
    """Raise :class:`DatasetError` (naming ``source`` and the field) unless ``ds`` is a valid dataset.

    The loaders apply the same checks: a supported format version, a plant, a positive finite dt,
    JSON-able generator metadata, at least one trajectory; per trajectory a valid name and split,
    ``t`` finite on the grid ``t0 + k·dt`` with ``t0`` a whole multiple of dt, and finite (N, 6) arrays.
    """
    _validate(ds, source, _h5_label)


def _validate(ds: Dataset, source: str, label: Label) -> None:
    if not isinstance(ds, Dataset):
        raise DatasetError(f"{source}: not a Dataset but {type(ds).__name__}")
    _check_version(ds.format_version, source)
    if not isinstance(ds.plant, StewartParams):
        raise _err(source, "plant", f"must be a StewartParams, got {type(ds.plant).__name__}")
    dt = _check_dt(ds.dt, source)
    if not isinstance(ds.generator, dict):
        raise _err(source, "generator", f"must be a dict, got {type(ds.generator).__name__}")
    try:
        json.dumps(ds.generator, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise _err(source, "generator", f"is not strict JSON ({exc})") from exc
    if not isinstance(ds.trajectories, dict) or not ds.trajectories:
        raise _err(source, "trajectories", "the dataset has no trajectories")
    for key, rec in ds.trajectories.items():
        _check_record(key, rec, dt, source, label)


def _check_version(version: Any, source: str) -> None:
    if isinstance(version, (bool, np.bool_)) or not isinstance(version, (int, np.integer)):
        raise _err(source, "format_version", f"must be an integer, got {version!r}")
    if int(version) not in SUPPORTED_VERSIONS:
        raise _err(
            source, "format_version", f"unsupported version {int(version)}; supported: {list(SUPPORTED_VERSIONS)}"
        )


def _check_dt(dt: Any, source: str) -> float:
    if isinstance(dt, (bool, np.bool_)) or not isinstance(dt, (int, float, np.integer, np.floating)):
        raise _err(source, "dt", f"must be a number of seconds, got {dt!r}")
    if not (math.isfinite(float(dt)) and dt > 0):
        raise _err(source, "dt", f"must be positive and finite, got {float(dt)!r}")
    return float(dt)


def _check_record(key: Any, rec: Any, dt: float, source: str, label: Label) -> None:
    where = label(str(key))
    if not isinstance(key, str) or not _NAME_RE.match(key):
        raise _err(source, where, "invalid trajectory name: use letters, digits, '_', '.', '-'")
    if not isinstance(rec, TrajectoryRecord):
        raise _err(source, where, f"not a TrajectoryRecord but {type(rec).__name__}")
    if rec.name != key:
        raise _err(source, where, f"the record is named {rec.name!r}")
    if rec.split not in SPLITS:
        raise _err(source, where, f"split must be 'train' or 'test', got {rec.split!r}")
    if not isinstance(rec.kind, str):
        raise _err(source, where, f"kind must be a string, got {rec.kind!r}")
    n = _check_time(rec.t, dt, source, label(key, "t"))
    for fld in ARRAY_FIELDS:
        _check_array(getattr(rec, fld), n, source, label(key, fld), field_columns(fld))
    if not isinstance(rec.extras, dict):
        raise _err(source, label(key, "extras"), f"must be a dict, got {type(rec.extras).__name__}")
    for name, arr in rec.extras.items():
        if not isinstance(name, str) or not _EXTRA_RE.match(name) or name in REQUIRED_FIELDS:
            raise _err(source, label(key, str(name)), "invalid extra name: use an identifier other than a field name")
        _check_array(arr, n, source, label(key, name), field_columns(name))


def _check_numeric(arr: Any, source: str, where: str) -> None:
    if not isinstance(arr, np.ndarray):
        raise _err(source, where, f"must be a numpy array, got {type(arr).__name__}")
    if arr.dtype.kind not in "fiu":
        raise _err(source, where, f"must hold real numbers, got dtype {arr.dtype}")


def _check_time(t: Any, dt: float, source: str, where: str) -> int:
    _check_numeric(t, source, where)
    if t.ndim != 1 or t.shape[0] < 1:
        raise _err(source, where, f"must have shape (N,) with N ≥ 1, got {t.shape}")
    t = t.astype(np.float64, copy=False)
    finite = np.isfinite(t)
    if not finite.all():
        raise _err(source, where, f"contains NaN or inf at row {int(np.flatnonzero(~finite)[0])}")
    with np.errstate(all="ignore"):
        k0 = np.round(t[0] / dt)
        grid = (k0 + np.arange(t.shape[0])) * dt  # (N,)
        # 1e-9·dt, plus the few ulps of |t| that the grid's own rounding costs
        tol = _T_RTOL * dt + 4 * np.finfo(np.float64).eps * np.abs(grid)
        bad = np.flatnonzero(~(np.abs(t - grid) <= tol))
    if bad.size and bad[0] == 0:
        raise _err(source, where, f"starts at {float(t[0])!r}, which is not a whole multiple of dt = {dt!r}")
    if bad.size:
        r = int(bad[0])
        raise _err(
            source, where, f"not uniformly spaced by dt = {dt!r}: t[{r}] = {float(t[r])!r}, expected {float(grid[r])!r}"
        )
    return t.shape[0]


def _check_array(arr: Any, n: int, source: str, where: str, columns: tuple[str, ...]) -> None:
    _check_numeric(arr, source, where)
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise _err(source, where, f"must have shape (N, 6), got {arr.shape}")
    if arr.shape[0] != n:
        raise _err(source, where, f"has {arr.shape[0]} rows but t has {n}")
    bad = ~np.isfinite(arr)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise _err(source, where, f"contains NaN or inf at row {r} (column {columns[c]!r})")


@contextlib.contextmanager
def _converting(source: str, where: str, what: str = "cannot read") -> Iterator[None]:
    """Turn any failure of the layers below (h5py, pandas, json, decoding) into one DatasetError.

    Corrupt files make those libraries raise almost any exception type, so this boundary catches
    them all; errors already raised as DatasetError pass through unchanged.
    """
    try:
        yield
    except DatasetError:
        raise
    except Exception as exc:
        raise _err(source, where, f"{what} ({type(exc).__name__}: {exc})") from exc


def _parse_plant(value: Any, source: str) -> StewartParams:
    """The plant from its JSON text (HDF5) or object (CSV header); never treats the text as a path."""
    with _converting(source, "plant", "invalid plant parameters"):
        d = json.loads(value) if isinstance(value, str) else value
        return StewartParams.from_dict(d)  # ConfigError (and any other failure) → DatasetError


# ---------------------------------------------------------------------------------------- writing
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
    """Validate ``ds`` and write it atomically in the HDF5 layout of this module's docstring."""
    validate(ds, f"{os.fspath(path)} (not written)")
    _atomic_write(Path(path), lambda tmp: _write_hdf5(ds, tmp))


def save_csv(ds: Dataset, path: str | os.PathLike) -> None:
    """Validate ``ds`` and write it atomically as one long CSV table with a ``# hcdrnn {json}`` first line."""
    validate(ds, f"{os.fspath(path)} (not written)")
    _atomic_write(Path(path), lambda tmp: _write_csv(ds, tmp))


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


def _write_hdf5(ds: Dataset, tmp: Path) -> None:
    # libver v108: object headers and the superblock carry checksums, readable by HDF5 ≥ 1.8;
    # fletcher32 checksums every data chunk, so corruption is reported rather than read as data.
    with h5py.File(tmp, "w", libver=("v108", "v108"), track_order=True) as f:
        _h5_set_text(f.attrs, "plant", ds.plant.to_json())
        f.attrs["dt"] = float(ds.dt)
        f.attrs["format_version"] = int(ds.format_version)
        _h5_set_text(f.attrs, "generator", json.dumps(ds.generator, allow_nan=False))
        root = f.create_group("trajectories", track_order=True)
        for name, rec in ds.trajectories.items():
            g = root.create_group(name, track_order=True)
            _h5_set_text(g.attrs, "split", rec.split)
            _h5_set_text(g.attrs, "kind", rec.kind)
            for key, arr in rec.arrays():
                d = g.create_dataset(key, data=np.asarray(arr, dtype="<f8"), fletcher32=True)
                _h5_set_text(d.attrs, "units", units_of(key))
                if key != "t":
                    _h5_set_text(d.attrs, "columns", ",".join(field_columns(key)))


def _h5_set_text(attrs: h5py.AttributeManager, key: str, text: str) -> None:
    """A fixed-length UTF-8 string attribute: it lives in the checksummed object header, whereas a
    variable-length one lives in the global heap, whose corruption can hang the HDF5 library."""
    data = text.encode("utf-8")
    attrs.create(key, data=np.array(data, dtype=h5py.string_dtype("utf-8", max(1, len(data)))))


def _csv_header(ds: Dataset) -> dict[str, Any]:
    recs = ds.trajectories.values()
    return {
        "format_version": int(ds.format_version),
        "dt": float(ds.dt),
        "plant": ds.plant.to_dict(),
        "generator": ds.generator,
        "kinds": {r.name: r.kind for r in recs},
        "samples": {r.name: len(r) for r in recs},
        "extras": {r.name: list(r.extras) for r in recs},
    }


_CSV_FIELDS = ("pose", "pose_dot", "forces", *_CSV_TRAILING_FIELDS)  # the (N, 6) fields in the table's order


def _write_csv(ds: Dataset, tmp: Path) -> None:
    extra_names = list(dict.fromkeys(e for r in ds.trajectories.values() for e in r.extras))
    header = ["trajectory", "split", "t", *(c for key in (*_CSV_FIELDS, *extra_names) for c in field_columns(key))]
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(CSV_MAGIC + json.dumps(_csv_header(ds), allow_nan=False) + "\n")
        fh.write(",".join(header) + "\n")
        for rec in ds.trajectories.values():
            fh.writelines(_csv_rows(rec, extra_names))


def _csv_rows(rec: TrajectoryRecord, extra_names: list[str]) -> Iterator[str]:
    """The table lines of one trajectory. Floats are written as ``repr``, the shortest text that reads
    back as the same float64; an extra that this trajectory lacks is left as empty cells."""

    def text(arr: np.ndarray | None) -> list[list[str]]:
        if arr is None:
            return [[""] * len(rec)] * 6
        return [list(map(float.__repr__, col)) for col in np.asarray(arr, dtype=np.float64).T.tolist()]

    columns = text(np.asarray(rec.t)[None, :].T)
    for key in _CSV_FIELDS:
        columns += text(getattr(rec, key))
    for key in extra_names:
        columns += text(rec.extras.get(key))
    prefix = f"{rec.name},{rec.split},"  # names and splits are validated: never a comma or a quote
    for row in zip(*columns, strict=True):
        yield prefix + ",".join(row) + "\n"


# ---------------------------------------------------------------------------------------- reading
def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read an HDF5 or CSV dataset (by extension, else by content) and validate it."""
    source = os.fspath(path)
    if not os.path.exists(source):
        raise DatasetError(f"{source}: no such file")
    if os.path.isdir(source):
        raise DatasetError(f"{source}: is a directory, not a dataset file")
    fmt = _detect_format(source)
    return _load_hdf5(source) if fmt == "hdf5" else _load_csv(source)


def _detect_format(source: str) -> str:
    suffix = Path(source).suffix.lower()
    if suffix in HDF5_SUFFIXES:
        return "hdf5"
    if suffix in CSV_SUFFIXES:
        return "csv"
    with _converting(source, "file"), open(source, "rb") as fh:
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


def _h5_text(value: Any, source: str, where: str) -> str:
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(()).item()
    if isinstance(value, (bytes, np.bytes_)):
        with _converting(source, where, "not UTF-8 text"):
            value = bytes(value).decode("utf-8")
    if not isinstance(value, str):
        raise _err(source, where, f"must be a string, got {type(value).__name__}")
    return value


def _h5_scalar(value: Any) -> Any:
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(())[()]
    return value.item() if isinstance(value, np.generic) else value


def _h5_root_attr(f: h5py.File, key: str, source: str) -> Any:
    with _converting(source, key):
        if key not in f.attrs:
            raise _err(source, key, "missing root attribute")
        return f.attrs[key]


def _h5_array(g: h5py.Group, key: str, source: str, where: str, ndim: int) -> np.ndarray:
    d = g[key]
    if not isinstance(d, h5py.Dataset):
        raise _err(source, where, "is not a dataset")
    if d.dtype.kind not in "fiu":
        raise _err(source, where, f"must hold real numbers, got dtype {d.dtype}")
    if len(d.shape) != ndim or (ndim == 2 and d.shape[1] != 6):
        raise _err(source, where, f"must have shape {'(N,)' if ndim == 1 else '(N, 6)'}, got {d.shape}")
    need = d.size * d.dtype.itemsize
    if d.compression is None and d.scaleoffset is None and d.id.get_storage_size() < need:
        # also guards against a corrupt shape making us allocate far more than the file holds
        raise _err(source, where, f"truncated or incomplete: stores {d.id.get_storage_size()} of {need} bytes")
    try:
        return np.asarray(d[()], dtype=np.float64)
    except OSError as exc:
        hint = "fails its fletcher32 checksum or is otherwise corrupt" if d.fletcher32 else "corrupt"
        raise _err(source, where, f"{hint} ({exc})") from exc


def _load_hdf5(source: str) -> Dataset:
    try:
        f = h5py.File(source, "r")
    except Exception as exc:  # h5py raises OSError, but corrupt superblocks surface as other types too
        raise DatasetError(f"{source}: cannot open as HDF5 (not HDF5, truncated or corrupt: {exc})") from exc
    with f, _converting(source, "file"):
        version = _h5_scalar(_h5_root_attr(f, "format_version", source))
        _check_version(version, source)
        plant = _parse_plant(_h5_text(_h5_root_attr(f, "plant", source), source, "plant"), source)
        dt = _check_dt(_h5_scalar(_h5_root_attr(f, "dt", source)), source)
        gen_text = _h5_text(_h5_root_attr(f, "generator", source), source, "generator")
        with _converting(source, "generator", "invalid JSON"):
            generator = json.loads(gen_text)
        if not isinstance(generator, dict):
            raise _err(source, "generator", f"must be a JSON object, got {type(generator).__name__}")
        with _converting(source, "/trajectories"):
            if "trajectories" not in f or not isinstance(f["trajectories"], h5py.Group):
                raise _err(source, "/trajectories", "missing group")
            names = list(f["trajectories"])
        trajectories = {name: _h5_record(f["trajectories"], name, source) for name in names}
    ds = Dataset(plant=plant, dt=dt, trajectories=trajectories, generator=generator, format_version=int(version))
    validate(ds, source)
    ds.trajectories.source = source
    return ds


def _h5_record(root: h5py.Group, name: str, source: str) -> TrajectoryRecord:
    where = _h5_label(name)
    with _converting(source, where):
        g = root[name]
        if not isinstance(g, h5py.Group):
            raise _err(source, where, "is not a group")
        if "split" not in g.attrs:
            raise _err(source, where, "missing group attribute 'split'")
        split = _h5_text(g.attrs["split"], source, f"{where} (split)")
        kind = _h5_text(g.attrs["kind"], source, f"{where} (kind)") if "kind" in g.attrs else ""
        members = list(g)
    arrays: dict[str, np.ndarray] = {}
    for key in REQUIRED_FIELDS:
        if key not in members:
            raise _err(source, _h5_label(name, key), "missing dataset")
    for key in members:
        with _converting(source, _h5_label(name, key)):
            arrays[key] = _h5_array(g, key, source, _h5_label(name, key), 1 if key == "t" else 2)
    required = {k: arrays.pop(k) for k in REQUIRED_FIELDS}
    return TrajectoryRecord(name=name, split=split, kind=kind, extras=arrays, **required)


def _load_csv(source: str) -> Dataset:
    with _converting(source, "file"):
        raw = Path(source).read_bytes()
    if not raw.startswith(CSV_MAGIC.encode()):
        raise _err(source, "line 1", f"not an hcdrnn CSV: must start with {CSV_MAGIC.strip()!r} and JSON metadata")
    with _converting(source, "file", "not UTF-8 text"):
        text = raw.decode("utf-8")
    first, _, body = text.partition("\n")
    with _converting(source, "line 1 (metadata)", "invalid JSON"):
        meta = json.loads(first[len(CSV_MAGIC) :])
    if not isinstance(meta, dict):
        raise _err(source, "line 1 (metadata)", f"must be a JSON object, got {type(meta).__name__}")
    for key in ("format_version", "plant", "dt", "generator", "kinds"):
        if key not in meta:
            raise _err(source, key, "missing from the metadata line")
    _check_version(meta["format_version"], source)
    plant = _parse_plant(meta["plant"], source)
    dt = _check_dt(meta["dt"], source)
    generator, kinds = meta["generator"], meta["kinds"]
    samples, listed_extras = meta.get("samples"), meta.get("extras")  # optional for hand-written files
    if not isinstance(generator, dict):
        raise _err(source, "generator", f"must be a JSON object, got {type(generator).__name__}")
    _check_mapping(kinds, str, source, "kinds")
    if samples is not None:
        _check_mapping(samples, int, source, "samples")
    if listed_extras is not None:
        _check_mapping(listed_extras, list, source, "extras")
    if not text.endswith("\n"):
        raise _err(source, "file", "does not end with a newline: truncated?")
    table = _read_table(body, source)
    ds = Dataset(
        plant=plant,
        dt=dt,
        trajectories=_csv_records(table, kinds, samples, listed_extras, source),
        generator=generator,
        format_version=int(meta["format_version"]),
    )
    _validate(ds, source, _csv_label)
    ds.trajectories.source = source
    return ds


def _check_mapping(value: Any, kind: type, source: str, key: str) -> None:
    ok = isinstance(value, dict) and all(
        isinstance(v, kind) and not isinstance(v, bool) and (kind is not list or all(isinstance(e, str) for e in v))
        for v in value.values()
    )
    if not ok:
        raise _err(source, key, f"must map trajectory names to {kind.__name__} values in the metadata line")


_FIRST_ROW_LINE = 3  # line 1 is the metadata, line 2 the column header


def _read_table(body: str, source: str) -> pd.DataFrame:
    """Parse the table after the metadata line; table row ``r`` is file line ``r + _FIRST_ROW_LINE``."""
    lines = body.split("\n")[:-1]  # the text ends with a newline
    if not lines:
        raise _err(source, "line 2", "missing the table's column header")
    header = lines[0].rstrip("\r").split(",")
    for i, line in enumerate(lines[1:], start=_FIRST_ROW_LINE):
        if line.count(",") != len(header) - 1:
            raise _err(source, f"line {i}", f"expected {len(header)} fields, found {line.count(',') + 1}")
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        raise _err(source, "line 2", f"duplicate column(s) {dupes}")
    for i, want in enumerate(CSV_LEADING_COLUMNS):
        got = header[i] if i < len(header) else None
        if got != want:
            raise _err(source, f"column {want!r}", f"expected as column {i + 1}, found {got!r}")
    numeric = [c for c in header if c not in ("trajectory", "split")]
    options = dict(keep_default_na=False, na_values=[""], index_col=False, skip_blank_lines=False)
    with _converting(source, "table", "malformed CSV"):
        try:
            dtypes = {"trajectory": str, "split": str, **dict.fromkeys(numeric, np.float64)}
            return pd.read_csv(io.StringIO(body), dtype=dtypes, **options)
        except ValueError:  # a cell is not a number: find it, for a message with its line and column
            raw = pd.read_csv(io.StringIO(body), dtype=str, **options)
        for c in numeric:
            for r, cell in enumerate(raw[c]):
                if isinstance(cell, str) and not _is_finite_number(cell):
                    raise _err(source, f"line {r + _FIRST_ROW_LINE}, column {c!r}", f"not a finite number: {cell!r}")
        raise _err(source, "table", "cannot parse the numbers")


def _is_finite_number(cell: str) -> bool:
    try:
        return math.isfinite(float(cell))
    except ValueError:
        return False


def _csv_extra_columns(columns: list[str], source: str) -> dict[str, tuple[str, ...]]:
    """The extras' names and columns, after checking that the pose_ddot and pose_ref columns exist."""
    rest = columns[len(CSV_LEADING_COLUMNS) :]
    trailing = [c for key in _CSV_TRAILING_FIELDS for c in field_columns(key)]
    for c in trailing:
        if c not in rest:
            raise _err(source, f"column {c!r}", "missing")
    groups: dict[str, list[str]] = {}
    for c in rest:
        if c in trailing:
            continue
        base, sep, idx = c.rpartition("_")
        if not (sep and base and idx in ("1", "2", "3", "4", "5", "6")):
            raise _err(source, f"column {c!r}", "unexpected: extras are written as <name>_1 … <name>_6")
        groups.setdefault(base, []).append(c)
    for base, cols in groups.items():
        if sorted(cols) != list(field_columns(base)):
            raise _err(source, f"extra {base!r}", f"needs the columns {base}_1 … {base}_6, found {sorted(cols)}")
    return {base: field_columns(base) for base in groups}


def _csv_records(
    table: pd.DataFrame,
    kinds: dict[str, str],
    samples: dict[str, int] | None,
    listed_extras: dict[str, list[str]] | None,
    source: str,
) -> dict[str, TrajectoryRecord]:
    """Split the table into records, in the metadata's order, checking it against the metadata."""
    extra_cols = _csv_extra_columns(list(table.columns), source)
    for col in ("trajectory", "split"):
        empty = np.flatnonzero(table[col].isna().to_numpy())
        if empty.size:
            raise _err(source, f"line {int(empty[0]) + _FIRST_ROW_LINE}, column {col!r}", "empty")
    rows_of = table.groupby("trajectory", sort=False).indices  # name → row positions, in file order
    missing, unknown = sorted(set(kinds) - set(rows_of)), sorted(set(rows_of) - set(kinds))
    if missing:
        raise _err(source, "trajectory", f"the metadata lists {missing}, but the table has no rows for them")
    if unknown:
        raise _err(source, "trajectory", f"the table has rows for {unknown}, which the metadata does not list")
    numeric = [c for c in table.columns if c not in ("trajectory", "split")]
    values = table[numeric].to_numpy(np.float64)  # (rows, numeric columns)
    splits = table["split"].to_numpy(object)
    out: dict[str, TrajectoryRecord] = {}
    for name, kind in kinds.items():
        rows = rows_of[name]  # (N,)
        if samples is not None and samples.get(name) != rows.size:
            problem = f"the metadata says {samples.get(name)} rows, the table has {rows.size}"
            raise _err(source, _csv_label(name), problem)
        changed = np.flatnonzero(splits[rows] != splits[rows[0]])
        if changed.size:
            where = f"line {int(rows[changed[0]]) + _FIRST_ROW_LINE}"
            raise _err(source, where, f"split changes within trajectory {name!r}")
        cells = _CsvBlock(values[rows], rows, numeric, name, source)
        arrays = {"t": cells.finite(("t",), "t")[:, 0]}
        arrays.update({fld: cells.finite(field_columns(fld), fld) for fld in ARRAY_FIELDS})
        # The metadata lists each trajectory's extras; without that list, an extra is present where filled.
        filled = [e for e, cols in extra_cols.items() if not cells.empty(cols)]
        wanted = filled if listed_extras is None else listed_extras.get(name, [])
        for e in filled:
            if e not in wanted:
                raise _err(source, _csv_label(name, e), "has values, but the metadata does not list this extra")
        for e in wanted:
            if e not in extra_cols:
                raise _err(source, _csv_label(name, e), "listed in the metadata, but the table has no such columns")
        extras = {e: cells.finite(extra_cols[e], e) for e in wanted}
        out[name] = TrajectoryRecord(name=name, split=str(splits[rows[0]]), kind=kind, extras=extras, **arrays)
    return out


class _CsvBlock:
    """One trajectory's numeric cells, cut into fields with errors that name the file line."""

    def __init__(self, values: np.ndarray, rows: np.ndarray, columns: list[str], name: str, source: str):
        self.values, self.rows, self.name, self.source = values, rows, name, source  # values: (N, columns)
        self.index = {c: i for i, c in enumerate(columns)}

    def empty(self, cols: tuple[str, ...]) -> bool:
        return bool(np.isnan(self.values[:, [self.index[c] for c in cols]]).all())

    def finite(self, cols: tuple[str, ...], fld: str) -> np.ndarray:
        arr = self.values[:, [self.index[c] for c in cols]]  # (N, len(cols))
        bad = ~np.isfinite(arr)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            where = f"line {int(self.rows[r]) + _FIRST_ROW_LINE}, column {cols[c]!r}"
            raise _err(self.source, where, f"{_csv_label(self.name, fld)} at row {r}: empty, NaN or inf")
        return arr
