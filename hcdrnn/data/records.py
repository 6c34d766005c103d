"""The dataset model: trajectory records, datasets, their field names and units, and the validation split.

A :class:`Dataset` holds a plant, a sample time ``dt`` and named trajectories, each split into
``train`` or ``test``. Its file formats are :mod:`hcdrnn.data.hdf5` and :mod:`hcdrnn.data.csv_io`;
:mod:`hcdrnn.data.files` reads and writes either, :mod:`hcdrnn.data.validation` checks a dataset.
"""

from __future__ import annotations

import hashlib
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hcdrnn.errors import DatasetError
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
_POSE_SUFFIX = {"pose": "", "pose_dot": "_dot", "pose_ddot": "_ddot", "pose_ref": "_ref"}
_AXIS_UNITS = (
    dict.fromkeys(POSE_NAMES[:3], "m") | dict.fromkeys(POSE_NAMES[3:], "rad") | dict.fromkeys(FORCE_NAMES, "N")
)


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


def h5_label(name: str, fld: str | None = None) -> str:
    """Where a trajectory (or one of its fields) is, as the HDF5 path in messages."""
    return f"/trajectories/{name}" + (f"/{fld}" if fld else "")


def csv_label(name: str, fld: str | None = None) -> str:
    """Where a trajectory (or one of its fields) is, as the CSV's messages name it."""
    return f"trajectory {name!r}" + (f", {fld}" if fld else "")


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
            f"{self.source}: {h5_label(str(key))}: no such trajectory; the dataset has {sorted(self)}"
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
