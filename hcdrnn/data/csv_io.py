"""The CSV file format of a dataset: one long table.

One row per sample: ``trajectory, split, t, x … yaw, x_dot … yaw_dot, F1 … F6``, then
``x_ddot … yaw_ddot, x_ref … yaw_ref`` and extras as ``<extra>_1 … <extra>_6`` (empty cells where a
trajectory lacks that extra). Its first line is ``# hcdrnn {json}`` with the plant, dt, format
version, generator, and per trajectory its kind, row count and extras. Floats are written as
``repr`` (the shortest text that reads back as the same float64), so the table round-trips exactly.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hcdrnn.data.records import ARRAY_FIELDS, FORCE_NAMES, Dataset, TrajectoryRecord, csv_label, field_columns
from hcdrnn.data.validation import check_dt, check_version, converting, field_error, parse_plant, validate

CSV_SUFFIXES = (".csv",)
CSV_MAGIC = "# hcdrnn "

CSV_LEADING_COLUMNS = ("trajectory", "split", "t", *field_columns("pose"), *field_columns("pose_dot"), *FORCE_NAMES)
_CSV_TRAILING_FIELDS = ("pose_ddot", "pose_ref")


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


def write_csv(ds: Dataset, tmp: Path) -> None:
    """Write ``ds`` to ``tmp`` as this module's table, unvalidated and in place
    (:func:`~hcdrnn.data.files.save_csv` validates and writes atomically)."""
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


def load_csv(source: str) -> Dataset:
    """Read and validate the CSV dataset ``source``; every problem is one :class:`DatasetError`."""
    with converting(source, "file"):
        raw = Path(source).read_bytes()
    if not raw.startswith(CSV_MAGIC.encode()):
        problem = f"not an hcdrnn CSV: must start with {CSV_MAGIC.strip()!r} and JSON metadata"
        raise field_error(source, "line 1", problem)
    with converting(source, "file", "not UTF-8 text"):
        text = raw.decode("utf-8")
    first, _, body = text.partition("\n")
    with converting(source, "line 1 (metadata)", "invalid JSON"):
        meta = json.loads(first[len(CSV_MAGIC) :])
    if not isinstance(meta, dict):
        raise field_error(source, "line 1 (metadata)", f"must be a JSON object, got {type(meta).__name__}")
    for key in ("format_version", "plant", "dt", "generator", "kinds"):
        if key not in meta:
            raise field_error(source, key, "missing from the metadata line")
    check_version(meta["format_version"], source)
    plant = parse_plant(meta["plant"], source)
    dt = check_dt(meta["dt"], source)
    generator, kinds = meta["generator"], meta["kinds"]
    samples, listed_extras = meta.get("samples"), meta.get("extras")  # optional for hand-written files
    if not isinstance(generator, dict):
        raise field_error(source, "generator", f"must be a JSON object, got {type(generator).__name__}")
    _check_mapping(kinds, str, source, "kinds")
    if samples is not None:
        _check_mapping(samples, int, source, "samples")
    if listed_extras is not None:
        _check_mapping(listed_extras, list, source, "extras")
    if not text.endswith("\n"):
        raise field_error(source, "file", "does not end with a newline: truncated?")
    table = _read_table(body, source)
    ds = Dataset(
        plant=plant,
        dt=dt,
        trajectories=_csv_records(table, kinds, samples, listed_extras, source),
        generator=generator,
        format_version=int(meta["format_version"]),
    )
    validate(ds, source, csv_label)
    ds.trajectories.source = source
    return ds


def _check_mapping(value: Any, kind: type, source: str, key: str) -> None:
    ok = isinstance(value, dict) and all(
        isinstance(v, kind) and not isinstance(v, bool) and (kind is not list or all(isinstance(e, str) for e in v))
        for v in value.values()
    )
    if not ok:
        raise field_error(source, key, f"must map trajectory names to {kind.__name__} values in the metadata line")


_FIRST_ROW_LINE = 3  # line 1 is the metadata, line 2 the column header


def _read_table(body: str, source: str) -> pd.DataFrame:
    """Parse the table after the metadata line; table row ``r`` is file line ``r + _FIRST_ROW_LINE``."""
    lines = body.split("\n")[:-1]  # the text ends with a newline
    if not lines:
        raise field_error(source, "line 2", "missing the table's column header")
    header = lines[0].rstrip("\r").split(",")
    for i, line in enumerate(lines[1:], start=_FIRST_ROW_LINE):
        if line.count(",") != len(header) - 1:
            raise field_error(source, f"line {i}", f"expected {len(header)} fields, found {line.count(',') + 1}")
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        raise field_error(source, "line 2", f"duplicate column(s) {dupes}")
    for i, want in enumerate(CSV_LEADING_COLUMNS):
        got = header[i] if i < len(header) else None
        if got != want:
            raise field_error(source, f"column {want!r}", f"expected as column {i + 1}, found {got!r}")
    numeric = [c for c in header if c not in ("trajectory", "split")]
    options = dict(keep_default_na=False, na_values=[""], index_col=False, skip_blank_lines=False)
    with converting(source, "table", "malformed CSV"):
        try:
            dtypes = {"trajectory": str, "split": str, **dict.fromkeys(numeric, np.float64)}
            return pd.read_csv(io.StringIO(body), dtype=dtypes, **options)
        except ValueError:  # a cell is not a number: find it, for a message with its line and column
            raw = pd.read_csv(io.StringIO(body), dtype=str, **options)
        for c in numeric:
            for r, cell in enumerate(raw[c]):
                if isinstance(cell, str) and not _is_finite_number(cell):
                    where = f"line {r + _FIRST_ROW_LINE}, column {c!r}"
                    raise field_error(source, where, f"not a finite number: {cell!r}")
        raise field_error(source, "table", "cannot parse the numbers")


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
            raise field_error(source, f"column {c!r}", "missing")
    groups: dict[str, list[str]] = {}
    for c in rest:
        if c in trailing:
            continue
        base, sep, idx = c.rpartition("_")
        if not (sep and base and idx in ("1", "2", "3", "4", "5", "6")):
            raise field_error(source, f"column {c!r}", "unexpected: extras are written as <name>_1 … <name>_6")
        groups.setdefault(base, []).append(c)
    for base, cols in groups.items():
        if sorted(cols) != list(field_columns(base)):
            problem = f"needs the columns {base}_1 … {base}_6, found {sorted(cols)}"
            raise field_error(source, f"extra {base!r}", problem)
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
            raise field_error(source, f"line {int(empty[0]) + _FIRST_ROW_LINE}, column {col!r}", "empty")
    rows_of = table.groupby("trajectory", sort=False).indices  # name → row positions, in file order
    missing, unknown = sorted(set(kinds) - set(rows_of)), sorted(set(rows_of) - set(kinds))
    if missing:
        raise field_error(source, "trajectory", f"the metadata lists {missing}, but the table has no rows for them")
    if unknown:
        raise field_error(source, "trajectory", f"the table has rows for {unknown}, which the metadata does not list")
    numeric = [c for c in table.columns if c not in ("trajectory", "split")]
    values = table[numeric].to_numpy(np.float64)  # (rows, numeric columns)
    splits = table["split"].to_numpy(object)
    out: dict[str, TrajectoryRecord] = {}
    for name, kind in kinds.items():
        rows = rows_of[name]  # (N,)
        if samples is not None and samples.get(name) != rows.size:
            problem = f"the metadata says {samples.get(name)} rows, the table has {rows.size}"
            raise field_error(source, csv_label(name), problem)
        changed = np.flatnonzero(splits[rows] != splits[rows[0]])
        if changed.size:
            where = f"line {int(rows[changed[0]]) + _FIRST_ROW_LINE}"
            raise field_error(source, where, f"split changes within trajectory {name!r}")
        cells = _CsvBlock(values[rows], rows, numeric, name, source)
        arrays = {"t": cells.finite(("t",), "t")[:, 0]}
        arrays.update({fld: cells.finite(field_columns(fld), fld) for fld in ARRAY_FIELDS})
        # The metadata lists each trajectory's extras; without that list, an extra is present where filled.
        filled = [e for e, cols in extra_cols.items() if not cells.empty(cols)]
        wanted = filled if listed_extras is None else listed_extras.get(name, [])
        for e in filled:
            if e not in wanted:
                raise field_error(source, csv_label(name, e), "has values, but the metadata does not list this extra")
        for e in wanted:
            if e not in extra_cols:
                problem = "listed in the metadata, but the table has no such columns"
                raise field_error(source, csv_label(name, e), problem)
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
            raise field_error(self.source, where, f"{csv_label(self.name, fld)} at row {r}: empty, NaN or inf")
        return arr
