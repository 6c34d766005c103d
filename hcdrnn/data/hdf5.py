"""The HDF5 file format of a dataset (the primary one).

Outside tools read this layout, so its names are fixed:

* root attributes ``plant`` (the :class:`StewartParams` JSON), ``dt`` (float, s), ``format_version``
  (int) and ``generator`` (JSON string);
* one group ``/trajectories/<name>/`` per trajectory, in the dataset's order, with attributes ``split``
  and ``kind`` and the float64 datasets ``t`` (N,) and ``pose``, ``pose_dot``, ``pose_ddot``, ``forces``,
  ``pose_ref`` (N, 6), plus any extras (N, 6); every dataset has a ``units`` attribute, the (N, 6) ones
  also ``columns`` (the CSV's column names, e.g. ``x,y,z,roll,pitch,yaw`` or ``F1,…,F6``).

String attributes are fixed-length UTF-8 (h5py reads them as ``bytes``: ``.decode()`` them). Files
use the HDF5 1.8 format (readable by HDF5 ≥ 1.8), whose metadata carries checksums, and every dataset
has a fletcher32 checksum, so a corrupt file is reported rather than read as data.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from hcdrnn.data.records import REQUIRED_FIELDS, Dataset, TrajectoryRecord, field_columns, h5_label, units_of
from hcdrnn.data.validation import check_dt, check_version, converting, field_error, parse_plant, validate
from hcdrnn.errors import DatasetError

HDF5_SUFFIXES = (".h5", ".hdf5")
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def write_hdf5(ds: Dataset, tmp: Path) -> None:
    """Write ``ds`` to ``tmp`` in this module's layout, unvalidated and in place
    (:func:`~hcdrnn.data.files.save_hdf5` validates and writes atomically)."""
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


def _h5_text(value: Any, source: str, where: str) -> str:
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(()).item()
    if isinstance(value, (bytes, np.bytes_)):
        with converting(source, where, "not UTF-8 text"):
            value = bytes(value).decode("utf-8")
    if not isinstance(value, str):
        raise field_error(source, where, f"must be a string, got {type(value).__name__}")
    return value


def _h5_scalar(value: Any) -> Any:
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(())[()]
    return value.item() if isinstance(value, np.generic) else value


def _h5_root_attr(f: h5py.File, key: str, source: str) -> Any:
    with converting(source, key):
        if key not in f.attrs:
            raise field_error(source, key, "missing root attribute")
        return f.attrs[key]


def _h5_array(g: h5py.Group, key: str, source: str, where: str, ndim: int) -> np.ndarray:
    d = g[key]
    if not isinstance(d, h5py.Dataset):
        raise field_error(source, where, "is not a dataset")
    if d.dtype.kind not in "fiu":
        raise field_error(source, where, f"must hold real numbers, got dtype {d.dtype}")
    if len(d.shape) != ndim or (ndim == 2 and d.shape[1] != 6):
        raise field_error(source, where, f"must have shape {'(N,)' if ndim == 1 else '(N, 6)'}, got {d.shape}")
    need = d.size * d.dtype.itemsize
    if d.compression is None and d.scaleoffset is None and d.id.get_storage_size() < need:
        # also guards against a corrupt shape making us allocate far more than the file holds
        raise field_error(source, where, f"truncated or incomplete: stores {d.id.get_storage_size()} of {need} bytes")
    try:
        return np.asarray(d[()], dtype=np.float64)
    except OSError as exc:
        hint = "fails its fletcher32 checksum or is otherwise corrupt" if d.fletcher32 else "corrupt"
        raise field_error(source, where, f"{hint} ({exc})") from exc


def load_hdf5(source: str) -> Dataset:
    """Read and validate the HDF5 dataset ``source``; every problem is one :class:`DatasetError`."""
    try:
        f = h5py.File(source, "r")
    except Exception as exc:  # h5py raises OSError, but corrupt superblocks surface as other types too
        raise DatasetError(f"{source}: cannot open as HDF5 (not HDF5, truncated or corrupt: {exc})") from exc
    with f, converting(source, "file"):
        version = _h5_scalar(_h5_root_attr(f, "format_version", source))
        check_version(version, source)
        plant = parse_plant(_h5_text(_h5_root_attr(f, "plant", source), source, "plant"), source)
        dt = check_dt(_h5_scalar(_h5_root_attr(f, "dt", source)), source)
        gen_text = _h5_text(_h5_root_attr(f, "generator", source), source, "generator")
        with converting(source, "generator", "invalid JSON"):
            generator = json.loads(gen_text)
        if not isinstance(generator, dict):
            raise field_error(source, "generator", f"must be a JSON object, got {type(generator).__name__}")
        with converting(source, "/trajectories"):
            if "trajectories" not in f or not isinstance(f["trajectories"], h5py.Group):
                raise field_error(source, "/trajectories", "missing group")
            names = list(f["trajectories"])
        trajectories = {name: _h5_record(f["trajectories"], name, source) for name in names}
    ds = Dataset(plant=plant, dt=dt, trajectories=trajectories, generator=generator, format_version=int(version))
    validate(ds, source)
    ds.trajectories.source = source
    return ds


def _h5_record(root: h5py.Group, name: str, source: str) -> TrajectoryRecord:
    where = h5_label(name)
    with converting(source, where):
        g = root[name]
        if not isinstance(g, h5py.Group):
            raise field_error(source, where, "is not a group")
        if "split" not in g.attrs:
            raise field_error(source, where, "missing group attribute 'split'")
        split = _h5_text(g.attrs["split"], source, f"{where} (split)")
        kind = _h5_text(g.attrs["kind"], source, f"{where} (kind)") if "kind" in g.attrs else ""
        members = list(g)
    arrays: dict[str, np.ndarray] = {}
    for key in REQUIRED_FIELDS:
        if key not in members:
            raise field_error(source, h5_label(name, key), "missing dataset")
    for key in members:
        with converting(source, h5_label(name, key)):
            arrays[key] = _h5_array(g, key, source, h5_label(name, key), 1 if key == "t" else 2)
    required = {k: arrays.pop(k) for k in REQUIRED_FIELDS}
    return TrajectoryRecord(name=name, split=split, kind=kind, extras=arrays, **required)
