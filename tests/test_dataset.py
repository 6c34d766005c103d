"""Tests of hcdrnn.data.dataset: exact round trips in both formats, the fixed file layouts, one clear
DatasetError for every kind of bad input, atomic writes, and a fuzz test of the loaders."""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hcdrnn.data import csv_io
from hcdrnn.data import dataset as dsmod
from hcdrnn.data.dataset import (
    FORMAT_VERSION,
    Dataset,
    TrajectoryRecord,
    load_dataset,
    save_csv,
    save_dataset,
    save_hdf5,
    validate,
)
from hcdrnn.errors import DatasetError
from hcdrnn.plant.params import StewartParams, default_params

DT = 0.01
CSV_FIRST_COLUMNS = [
    "trajectory", "split", "t",
    "x", "y", "z", "roll", "pitch", "yaw",
    "x_dot", "y_dot", "z_dot", "roll_dot", "pitch_dot", "yaw_dot",
    "F1", "F2", "F3", "F4", "F5", "F6",
]  # fmt: skip
# name, split, kind, samples, extras
LAYOUT = [
    ("exc_000", "train", "excitation", 12, ("forces_feedforward", "forces_excitation")),
    ("exc_001", "test", "excitation", 7, ("forces_excitation",)),
    ("paper_sinusoid", "test", "sinusoid", 5, ()),
]


def make_record(rng: np.random.Generator, name: str, split: str, kind: str, n: int, extras=(), t0: int = 0):
    arr = lambda: rng.standard_normal((n, 6))  # noqa: E731
    return TrajectoryRecord(
        name=name,
        split=split,
        t=(t0 + np.arange(n)) * DT,
        pose=arr(),
        pose_dot=arr(),
        pose_ddot=arr(),
        forces=arr(),
        pose_ref=arr(),
        extras={e: arr() for e in extras},
        kind=kind,
    )


def make_dataset(seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    recs = [make_record(rng, *spec) for spec in LAYOUT]
    # Values whose text forms are the easiest to get wrong: signed zero, subnormals, extremes, thirds.
    recs[0].pose[:6, 0] = [-0.0, 5e-324, -1.7976931348623157e308, 1 / 3, 2.2250738585072014e-308, 1e16]
    recs[0].t += 0.0  # t starts at 0
    gen = {"version": "0.1.0", "seed": seed, "command": "python -m hcdrnn.data generate", "kinds": ["excitation"]}
    return Dataset(plant=default_params(), dt=DT, trajectories={r.name: r for r in recs}, generator=gen)


@pytest.fixture
def ds() -> Dataset:
    return make_dataset()


def check_error(exc_info, path, *parts: str) -> None:
    msg = str(exc_info.value)
    assert str(path) in msg, msg
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"


# ---------------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("suffix", [".h5", ".hdf5", ".csv"])
def test_round_trip_is_exact(tmp_path, ds, suffix):
    path = tmp_path / f"d{suffix}"
    save_dataset(ds, path)
    back = load_dataset(path)
    assert back == ds  # every array exactly equal, names, splits, kinds, extras
    assert back.plant == ds.plant and back.dt == ds.dt and back.generator == ds.generator
    assert back.format_version == FORMAT_VERSION
    assert list(back.trajectories) == list(ds.trajectories)
    for name, rec in ds.trajectories.items():
        got = back.trajectories[name]
        assert (got.split, got.kind, list(got.extras)) == (rec.split, rec.kind, list(rec.extras))
        for key, arr in rec.arrays():
            loaded = dict(got.arrays())[key]
            assert loaded.dtype == np.float64 and loaded.shape == arr.shape
            assert np.array_equal(loaded.view(np.int64), arr.view(np.int64)), key  # bit for bit: -0.0 too
    assert back.fingerprint() == ds.fingerprint()


def test_fingerprint_is_the_same_across_formats_and_sensitive_to_data(tmp_path, ds):
    save_dataset(ds, tmp_path / "d.h5")
    save_dataset(ds, tmp_path / "d.csv")
    h5, csv = load_dataset(tmp_path / "d.h5"), load_dataset(tmp_path / "d.csv")
    assert h5.fingerprint() == csv.fingerprint() == ds.fingerprint()
    save_dataset(csv, tmp_path / "again.h5")  # CSV → HDF5 keeps it too
    assert load_dataset(tmp_path / "again.h5").fingerprint() == ds.fingerprint()

    ds.generator["command"] = "something else"  # provenance: not part of the fingerprint
    assert ds.fingerprint() == h5.fingerprint()
    rec = ds.trajectories["exc_001"]
    rec.forces[2, 3] = np.nextafter(rec.forces[2, 3], np.inf)  # one ulp
    assert ds.fingerprint() != h5.fingerprint()
    rec.forces[2, 3] = h5.trajectories["exc_001"].forces[2, 3]
    rec.split = "train"
    assert ds.fingerprint() != h5.fingerprint()


def test_summary_split_and_counts(ds):
    assert [r.name for r in ds.split("train")] == ["exc_000"]
    assert [r.name for r in ds.split("test")] == ["exc_001", "paper_sinusoid"]
    assert ds.num_samples == 24
    s = ds.summary()
    assert s["trajectories"] == 3 and s["samples"] == 24
    assert s["splits"] == {"train": {"trajectories": 1, "samples": 12}, "test": {"trajectories": 2, "samples": 12}}
    assert s["kinds"] == {"excitation": 2, "sinusoid": 1}
    pose = np.concatenate([r.pose for r in ds.trajectories.values()])
    assert s["pose_range"]["yaw"] == [pose[:, 5].min(), pose[:, 5].max()]
    forces = np.concatenate([r.forces for r in ds.trajectories.values()])
    assert s["force_range"]["F4"] == [forces[:, 3].min(), forces[:, 3].max()]
    text = ds.format_summary()
    assert "3 trajectories" in text and "pitch" in text and "F6" in text and s["fingerprint"][:16] in text
    with pytest.raises(DatasetError, match="split"):
        ds.split("validation")


# ---------------------------------------------------------------------------------------- layouts
def test_hdf5_layout(tmp_path, ds):
    path = tmp_path / "d.h5"
    save_hdf5(ds, path)
    with h5py.File(path, "r") as f:
        assert set(f.attrs) == {"plant", "dt", "format_version", "generator"}
        assert StewartParams.from_dict(json.loads(f.attrs["plant"])) == ds.plant
        assert f.attrs["dt"] == DT and f.attrs["dt"].dtype == np.float64
        assert f.attrs["format_version"] == 1 and f.attrs["format_version"].dtype.kind == "i"
        assert json.loads(f.attrs["generator"]) == ds.generator
        assert list(f) == ["trajectories"]
        assert list(f["trajectories"]) == [name for name, *_ in LAYOUT]  # in the dataset's order
        for name, split, kind, n, extras in LAYOUT:
            g = f["trajectories"][name]
            assert g.attrs["split"].decode() == split and g.attrs["kind"].decode() == kind
            expected = ["t", "pose", "pose_dot", "pose_ddot", "forces", "pose_ref", *extras]
            assert list(g) == expected
            assert g["t"].shape == (n,) and g["t"].attrs["units"].decode() == "s"
            for key in expected[1:]:
                d = g[key]
                assert d.shape == (n, 6) and d.dtype == np.float64
                assert d.attrs["units"].decode() == ("N" if key.startswith("forces") else dsmod.UNITS[key])
            assert g["pose"].attrs["columns"].decode() == "x,y,z,roll,pitch,yaw"
            assert g["pose_dot"].attrs["columns"].decode() == "x_dot,y_dot,z_dot,roll_dot,pitch_dot,yaw_dot"
            assert g["forces"].attrs["columns"].decode() == "F1,F2,F3,F4,F5,F6"
            assert np.array_equal(g["pose"][()], ds.trajectories[name].pose)


def test_csv_layout(tmp_path, ds):
    path = tmp_path / "d.csv"
    save_csv(ds, path)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# hcdrnn {")
    meta = json.loads(lines[0][len("# hcdrnn ") :])
    assert meta["format_version"] == 1 and meta["dt"] == DT and meta["generator"] == ds.generator
    assert StewartParams.from_dict(meta["plant"]) == ds.plant
    assert meta["kinds"] == {name: kind for name, _, kind, *_ in LAYOUT}
    header = lines[1].split(",")
    assert header[:21] == CSV_FIRST_COLUMNS
    suffixes = [f"x{s},y{s},z{s},roll{s},pitch{s},yaw{s}".split(",") for s in ("_ddot", "_ref")]
    extras = [f"forces_{e}_{i}" for e in ("feedforward", "excitation") for i in range(1, 7)]
    assert header[21:] == suffixes[0] + suffixes[1] + extras
    table = pd.read_csv(path, skiprows=1)  # outside tools: skip the metadata line, read the table
    assert len(table) == ds.num_samples
    assert table["trajectory"].unique().tolist() == [name for name, *_ in LAYOUT]
    rec = ds.trajectories["exc_001"]
    rows = table[table["trajectory"] == "exc_001"]
    assert np.array_equal(rows[["F1", "F2", "F3", "F4", "F5", "F6"]].to_numpy(), rec.forces)
    assert rows["forces_feedforward_1"].isna().all()  # exc_001 has no feed-forward extra: empty cells


def test_save_dataset_picks_format_by_extension_and_load_sniffs(tmp_path, ds):
    for suffix in (".h5", ".HDF5", ".csv"):
        save_dataset(ds, tmp_path / f"d{suffix}")
    assert (tmp_path / "d.h5").read_bytes().startswith(b"\x89HDF")
    assert (tmp_path / "d.csv").read_bytes().startswith(b"# hcdrnn ")
    for src, dst in (("d.h5", "h5-data"), ("d.csv", "csv-data.txt")):  # no or an unknown extension
        shutil.copy(tmp_path / src, tmp_path / dst)
        assert load_dataset(tmp_path / dst) == ds
    with pytest.raises(DatasetError, match=r"\.npz"):
        save_dataset(ds, tmp_path / "d.npz")
    assert not (tmp_path / "d.npz").exists()


def test_writer_creates_parent_directories(tmp_path, ds):
    path = tmp_path / "a" / "b" / "d.h5"
    save_dataset(ds, path)
    assert load_dataset(path) == ds


# ---------------------------------------------------------------------------------------- bad files
def edit_h5(path: Path, edit) -> None:
    with h5py.File(path, "r+") as f:
        edit(f)


T0 = "trajectories/exc_000"
P0 = "/trajectories/exc_000"  # as error messages name it


def put(key: str, index, value):
    return lambda f: f[f"{T0}/{key}"].__setitem__(index, value)


def swap(key: str, data):
    def edit(f):
        del f[T0][key]
        f[T0][key] = data

    return edit


def set_attr(key: str, value, obj: str = "/"):
    return lambda f: f[obj].attrs.__setitem__(key, value)


def del_attr(key: str, obj: str = "/"):
    return lambda f: f[obj].attrs.__delitem__(key)


def delete(key: str):
    return lambda f: f.__delitem__(key)


BAD_PLANT = json.dumps(default_params().to_dict() | {"platform_mass": -1.0})
H5_CASES = {  # id: (edit, substrings of the message besides the file name)
    "nan_in_pose": (put("pose", (3, 2), np.nan), [f"{P0}/pose", "NaN", "row 3", "'z'"]),
    "inf_in_extra": (put("forces_excitation", (0, 0), np.inf), [f"{P0}/forces_excitation", "inf"]),
    "wrong_width": (swap("forces", np.zeros((12, 5))), [f"{P0}/forces", "(N, 6)", "(12, 5)"]),
    "wrong_rank": (swap("pose_ref", np.zeros(12)), [f"{P0}/pose_ref", "(N, 6)"]),
    "rows_differ_from_t": (swap("pose_dot", np.zeros((11, 6))), [f"{P0}/pose_dot", "11 rows", "t has 12"]),
    "not_numbers": (swap("pose_ddot", np.full((12, 6), b"a")), [f"{P0}/pose_ddot", "real numbers"]),
    "bad_extra_shape": (swap("forces_excitation", np.zeros((12, 3))), [f"{P0}/forces_excitation", "(N, 6)"]),
    "missing_dataset": (delete(f"{T0}/pose_ref"), [f"{P0}/pose_ref", "missing"]),
    "missing_t": (delete(f"{T0}/t"), [f"{P0}/t", "missing"]),
    "subgroup_in_trajectory": (lambda f: f[T0].create_group("junk"), [f"{P0}/junk", "not a dataset"]),
    "missing_dt": (del_attr("dt"), ["dt", "missing root attribute"]),
    "missing_plant": (del_attr("plant"), ["plant", "missing root attribute"]),
    "missing_generator": (del_attr("generator"), ["generator", "missing root attribute"]),
    "missing_version": (del_attr("format_version"), ["format_version", "missing"]),
    "unknown_version": (set_attr("format_version", 99), ["format_version", "99", "supported: [1]"]),
    "version_not_int": (set_attr("format_version", "1"), ["format_version", "integer"]),
    "dt_zero": (set_attr("dt", 0.0), ["dt", "positive"]),
    "dt_negative": (set_attr("dt", -0.01), ["dt", "positive"]),
    "dt_nan": (set_attr("dt", np.nan), ["dt", "finite"]),
    "dt_text": (set_attr("dt", "0.01"), ["dt", "number"]),
    "dt_disagrees_with_t": (set_attr("dt", 0.02), [f"{P0}/t", "uniformly"]),
    "bad_split": (set_attr("split", "validation", T0), [P0, "split", "validation"]),
    "missing_split": (del_attr("split", T0), [P0, "split"]),
    "t_not_uniform": (put("t", 4, 0.0401), [f"{P0}/t", "uniformly", "t[4]"]),
    "t_off_grid": (swap("t", (0.5 + np.arange(12)) * DT), [f"{P0}/t", "multiple of dt"]),
    "t_nan": (put("t", 0, np.nan), [f"{P0}/t", "NaN"]),
    "plant_not_json": (set_attr("plant", "{not json"), ["plant", "invalid"]),
    "plant_bad_key": (set_attr("plant", '{"mass": 1}'), ["plant", "unknown plant parameter"]),
    "plant_bad_value": (set_attr("plant", BAD_PLANT), ["plant", "platform_mass"]),
    "generator_not_json": (set_attr("generator", "{"), ["generator", "JSON"]),
    "generator_not_object": (set_attr("generator", "[1, 2]"), ["generator", "JSON object"]),
    "no_trajectories": (
        lambda f: [delete(f"trajectories/{k}")(f) for k in list(f["trajectories"])],
        ["no trajectories"],
    ),
    "no_trajectories_group": (delete("trajectories"), ["/trajectories", "missing"]),
}


@pytest.mark.parametrize("case", list(H5_CASES))
def test_bad_hdf5_content_raises_dataset_error(tmp_path, ds, case):
    edit, parts = H5_CASES[case]
    path = tmp_path / "bad.h5"
    save_hdf5(ds, path)
    edit_h5(path, edit)
    with pytest.raises(DatasetError) as exc_info:
        load_dataset(path)
    check_error(exc_info, path, *parts)


def test_missing_file_directory_and_random_bytes(tmp_path):
    with pytest.raises(DatasetError) as exc_info:
        load_dataset(tmp_path / "nope.h5")
    check_error(exc_info, tmp_path / "nope.h5", "no such file")
    with pytest.raises(DatasetError) as exc_info:
        load_dataset(tmp_path)
    check_error(exc_info, tmp_path, "directory")
    junk = np.random.default_rng(1).bytes(4096)
    for name, part in (("junk.h5", "cannot open as HDF5"), ("junk.csv", "line 1"), ("junk.bin", "not a dataset file")):
        (tmp_path / name).write_bytes(junk)
        with pytest.raises(DatasetError) as exc_info:
            load_dataset(tmp_path / name)
        check_error(exc_info, tmp_path / name, part)


def test_truncated_hdf5(tmp_path, ds):
    path = tmp_path / "cut.h5"
    save_hdf5(ds, path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError) as exc_info:
        load_dataset(path)
    check_error(exc_info, path, "truncated")


def test_corrupt_hdf5_data_is_detected_by_its_checksum(tmp_path, ds):
    path = tmp_path / "flip.h5"
    save_hdf5(ds, path)
    with h5py.File(path, "r") as f:
        offset = f[f"{T0}/pose"].id.get_chunk_info(0).byte_offset
    data = bytearray(path.read_bytes())
    data[offset + 17] ^= 0x10  # one bit of one float of the pose
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError) as exc_info:
        load_dataset(path)
    check_error(exc_info, path, "/trajectories/exc_000/pose", "checksum")


def csv_lines(ds: Dataset, path: Path) -> list[str]:
    save_csv(ds, path)
    return path.read_text().split("\n")  # ends with "", as the file ends with a newline


# Edits of a CSV file's lines (the last one is "", as the file ends with a newline); table row r is line r + 3.
def cell(row: int, column: str, value: str):
    def edit(lines):
        col = lines[1].split(",").index(column)
        cells = lines[row + 2].split(",")
        cells[col] = value
        lines[row + 2] = ",".join(cells)
        return lines

    return edit


def drop_column(column: str):
    def edit(lines):
        col = lines[1].split(",").index(column)
        rows = [",".join(c for i, c in enumerate(ln.split(",")) if i != col) if ln else ln for ln in lines[1:]]
        return lines[:1] + rows

    return edit


def add_column(column: str, value: str = "1"):
    return lambda lines: [lines[0], f"{lines[1]},{column}"] + [f"{ln},{value}" if ln else ln for ln in lines[2:]]


def rename(old: str, new: str):
    return lambda lines: [lines[0], lines[1].replace(old, new, 1), *lines[2:]]


def meta(**changes):
    def edit(lines):
        data = json.loads(lines[0][len("# hcdrnn ") :])
        for key, value in changes.items():
            if value is None:
                del data[key]
            else:
                data[key] = value
        return [f"# hcdrnn {json.dumps(data)}", *lines[1:]]

    return edit


def truncate(lines):
    text = "\n".join(lines)
    return [text[: len(text) // 2]]


CSV_CASES = {  # id: (edit of the file's lines, substrings of the message besides the file name)
    "garbage_line": (lambda ls: ls[:5] + ["this is garbage"] + ls[5:], ["line 6", "fields"]),
    "garbage_cell": (cell(3, "t", "abc"), ["line 6", "column 't'", "'abc'"]),
    "nan_text": (cell(17, "roll", "nan"), ["line 20", "column 'roll'", "'nan'"]),
    "empty_cell_in_pose": (cell(4, "yaw", ""), ["line 7", "column 'yaw'", "trajectory 'exc_000', pose", "row 4"]),
    "missing_column": (drop_column("yaw"), ["column 'yaw'"]),
    "missing_trailing_column": (drop_column("z_ref"), ["column 'z_ref'", "missing"]),
    "columns_out_of_order": (rename("x,y", "y,x"), ["column 'x'", "column 4"]),
    "duplicate_column": (rename("x_ref", "y_ref"), ["duplicate", "y_ref"]),
    "unknown_column": (add_column("extra"), ["column 'extra'", "unexpected"]),
    "incomplete_extra": (add_column("more_1"), ["extra 'more'", "more_6"]),
    "no_metadata_line": (lambda ls: ls[1:], ["line 1", "# hcdrnn"]),
    "metadata_not_json": (lambda ls: ["# hcdrnn {oops", *ls[1:]], ["line 1 (metadata)", "JSON"]),
    "metadata_missing_dt": (meta(dt=None), ["dt", "missing"]),
    "unknown_version": (meta(format_version=2), ["format_version", "2", "supported: [1]"]),
    "dt_zero": (meta(dt=0), ["dt", "positive"]),
    "dt_text": (meta(dt="0.01"), ["dt", "number"]),
    "plant_invalid": (meta(plant={"platform_mass": 1}), ["plant", "missing plant parameter"]),
    "plant_wrong_type": (meta(plant=[1, 2]), ["plant", "JSON object"]),
    "kinds_not_strings": (meta(kinds={"exc_000": 1}), ["kinds", "str"]),
    "bad_split": (lambda ls: [ln.replace(",train,", ",val,") for ln in ls], ["trajectory 'exc_000'", "split", "'val'"]),
    "split_changes": (cell(5, "split", "test"), ["line 8", "split changes", "exc_000"]),
    "empty_trajectory_cell": (cell(2, "trajectory", ""), ["line 5", "column 'trajectory'", "empty"]),
    "t_not_uniform": (cell(4, "t", "0.041"), ["trajectory 'exc_000', t", "uniformly", "t[4]"]),
    "row_removed": (lambda ls: ls[:5] + ls[6:], ["trajectory 'exc_000'", "12 rows", "11"]),
    "trajectory_missing": (
        lambda ls: [ln for ln in ls if not ln.startswith("paper_")],
        ["['paper_sinusoid']", "no rows"],
    ),
    "unlisted_trajectory": (cell(23, "trajectory", "other"), ["rows for ['other']", "does not list"]),
    "unlisted_extra_values": (
        cell(14, "forces_feedforward_2", "1.5"),
        ["'exc_001', forces_feedforward", "does not list"],
    ),
    "listed_extra_empty": (cell(0, "forces_excitation_6", ""), ["line 3", "forces_excitation_6", "empty"]),
    "truncated": (truncate, ["truncated"]),
    "cut_at_a_row": (lambda ls: ls[:-3] + [""], ["paper_sinusoid", "rows"]),
}


@pytest.mark.parametrize("case", list(CSV_CASES))
def test_bad_csv_raises_dataset_error(tmp_path, ds, case):
    edit, parts = CSV_CASES[case]
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(edit(csv_lines(ds, path))))
    with pytest.raises(DatasetError) as exc_info:
        load_dataset(path)
    check_error(exc_info, path, *parts)


def test_csv_not_utf8(tmp_path, ds):
    path = tmp_path / "bad.csv"
    save_csv(ds, path)
    path.write_bytes(path.read_bytes().replace(b"exc_001", b"exc\xff001", 1))
    with pytest.raises(DatasetError) as exc_info:
        load_dataset(path)
    check_error(exc_info, path, "UTF-8")


def test_csv_written_by_hand_without_optional_metadata(tmp_path, ds):
    """Without ``samples`` and ``extras`` in the metadata, extras are read where their cells are filled."""
    path = tmp_path / "hand.csv"
    path.write_text("\n".join(meta(samples=None, extras=None)(csv_lines(ds, path))))
    assert load_dataset(path) == ds


# ---------------------------------------------------------------------------------------- in memory
def _set(attr, value):
    return lambda d: setattr(d.trajectories["exc_000"], attr, value)


def _extra(name, value):
    return lambda d: d.trajectories["exc_000"].extras.__setitem__(name, value)


MEMORY_CASES = {
    "pose_nan": (lambda d: d.trajectories["exc_000"].pose.__setitem__((2, 1), np.nan), f"{P0}/pose"),
    "forces_shape": (_set("forces", np.zeros((12, 7))), f"{P0}/forces"),
    "pose_list": (_set("pose", [[0.0] * 6] * 12), f"{P0}/pose"),
    "complex": (_set("pose_dot", np.zeros((12, 6), complex)), f"{P0}/pose_dot"),
    "t_2d": (_set("t", np.zeros((12, 1))), f"{P0}/t"),
    "t_empty": (_set("t", np.zeros(0)), f"{P0}/t"),
    "split": (_set("split", "val"), "split"),
    "kind": (_set("kind", None), "kind"),
    "name_mismatch": (_set("name", "other"), "named 'other'"),
    "bad_name": (lambda d: d.trajectories.__setitem__("a/b", d.trajectories.pop("exc_000")), "/trajectories/a/b"),
    "extra_name": (_extra("pose", np.zeros((12, 6))), f"{P0}/pose"),
    "extra_rows": (_extra("x", np.zeros((3, 6))), f"{P0}/x"),
    "dt": (lambda d: setattr(d, "dt", -1.0), "dt"),
    "dt_bool": (lambda d: setattr(d, "dt", True), "dt"),
    "version": (lambda d: setattr(d, "format_version", 0), "format_version"),
    "plant": (lambda d: setattr(d, "plant", default_params().to_dict()), "plant"),
    "generator_not_json": (lambda d: d.generator.__setitem__("x", object()), "generator"),
    "generator_nan": (lambda d: d.generator.__setitem__("x", float("nan")), "generator"),
    "empty": (lambda d: d.trajectories.clear(), "no trajectories"),
}


@pytest.mark.parametrize("case", list(MEMORY_CASES))
def test_validate_and_writers_reject_invalid_datasets(tmp_path, ds, case):
    edit, part = MEMORY_CASES[case]
    validate(ds)
    edit(ds)
    with pytest.raises(DatasetError) as exc_info:
        validate(ds)
    check_error(exc_info, "<memory>", part)
    for suffix in (".h5", ".csv"):
        path = tmp_path / f"d{suffix}"
        with pytest.raises(DatasetError) as exc_info:
            save_dataset(ds, path)
        check_error(exc_info, f"{path} (not written)", part)
        assert not path.exists()
    assert os.listdir(tmp_path) == []


def test_validate_accepts_a_trajectory_starting_later_on_the_grid():
    rng = np.random.default_rng(3)
    ds = make_dataset()
    ds.trajectories["late"] = make_record(rng, "late", "train", "x", 4, t0=100_000)  # t from 1000 s
    validate(ds)


# ---------------------------------------------------------------------------------------- atomic writes
def _fail_on_call(original, n: int, exc: BaseException):
    calls = []

    def wrapper(*args, **kwargs):
        calls.append(1)
        if len(calls) == n:
            raise exc
        return original(*args, **kwargs)

    return wrapper


def _fail_on_second_trajectory(original):
    """``_csv_rows`` that writes the first trajectory's rows, then fails."""
    calls = []

    def rows(*args):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk on fire")
        yield from original(*args)

    return rows


@pytest.mark.parametrize(
    "suffix, target, replacement, expected",
    [
        (
            ".h5",
            h5py.Group,
            ("create_dataset", lambda f: _fail_on_call(f, 5, RuntimeError("disk on fire"))),
            RuntimeError,
        ),
        (".csv", csv_io, ("_csv_rows", _fail_on_second_trajectory), RuntimeError),
        (".h5", os, ("replace", lambda f: _fail_on_call(f, 1, OSError(28, "No space left on device"))), DatasetError),
        (".csv", os, ("fsync", lambda f: _fail_on_call(f, 1, OSError(5, "Input/output error"))), DatasetError),
    ],
    ids=["h5-midway", "csv-midway", "h5-replace-oserror", "csv-fsync-oserror"],
)
def test_failed_write_leaves_target_untouched_and_no_temp_files(
    tmp_path, monkeypatch, ds, suffix, target, replacement, expected
):
    path = tmp_path / f"d{suffix}"
    save_dataset(ds, path)
    before = path.read_bytes()
    other = make_dataset(seed=1)
    name, make = replacement
    monkeypatch.setattr(target, name, make(getattr(target, name)))
    with pytest.raises(expected) as exc_info:
        save_dataset(other, path)
    if expected is DatasetError:  # OSErrors become DatasetErrors naming the file; bugs propagate as they are
        check_error(exc_info, path, "cannot write")
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == [path.name]
    assert load_dataset(path) == ds
    new = tmp_path / "new" / f"d{suffix}"  # and with no file there before, none after
    monkeypatch.setattr(target, name, make(getattr(target, name)))
    with pytest.raises(expected):
        save_dataset(other, new)
    monkeypatch.undo()
    assert os.listdir(new.parent) == []


def test_written_file_mode_follows_the_umask(tmp_path, ds):
    umask = os.umask(0o022)
    os.umask(umask)
    save_dataset(ds, tmp_path / "d.h5")
    assert (tmp_path / "d.h5").stat().st_mode & 0o777 == 0o666 & ~umask


# ---------------------------------------------------------------------------------------- fuzzing
FUZZ_OUTCOMES: dict[str, Counter] = {"h5": Counter(), "csv": Counter()}


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory):
    """Small valid files to mutate (two short trajectories keep each load fast)."""
    root = tmp_path_factory.mktemp("fuzz")
    rng = np.random.default_rng(7)
    recs = [
        make_record(rng, "a", "train", "excitation", 6, ("forces_excitation",)),
        make_record(rng, "b", "test", "", 4),
    ]
    small = Dataset(plant=default_params(), dt=DT, trajectories={r.name: r for r in recs}, generator={"seed": 7})
    files = {}
    for fmt in ("h5", "csv"):
        save_dataset(small, root / f"valid.{fmt}")
        files[fmt] = (root, (root / f"valid.{fmt}").read_bytes())
    return files


@pytest.mark.parametrize("fmt", ["h5", "csv"])
@settings(max_examples=50, deadline=None, database=None, derandomize=True)
@given(
    edits=st.lists(st.tuples(st.integers(min_value=0), st.integers(0, 255)), min_size=1, max_size=8),
    cut=st.one_of(st.none(), st.floats(0.0, 1.0)),
)
def test_mutated_files_load_or_raise_dataset_error(valid_files, fmt, edits, cut):
    root, data = valid_files[fmt]
    mutated = bytearray(data)
    for pos, value in edits:
        mutated[pos % len(mutated)] = value
    if cut is not None:
        mutated = mutated[: int(cut * len(mutated))]
    path = root / f"mutated.{fmt}"
    path.write_bytes(bytes(mutated))
    try:
        loaded = load_dataset(path)
    except DatasetError:
        FUZZ_OUTCOMES[fmt]["DatasetError"] += 1
    else:  # whatever loads is a valid dataset
        validate(loaded)
        FUZZ_OUTCOMES[fmt]["loaded"] += 1
    total = sum(FUZZ_OUTCOMES[fmt].values())
    if total % 50 == 0:
        print(f"fuzz {fmt}: {total} examples, {dict(FUZZ_OUTCOMES[fmt])}")


# ---------------------------------------------------------------------------------------- validation split
def _named_records(names: list[str]) -> list[TrajectoryRecord]:
    z = np.zeros((3, 6))
    return [TrajectoryRecord(n, "train", np.arange(3) * DT, z, z, z, z, z) for n in names]


def test_split_validation_is_a_deterministic_partition_by_trajectory():
    from hcdrnn.data import split_validation

    recs = _named_records([f"excitation_{i:03d}" for i in range(28)])
    fit, val = split_validation(recs, 0.2, seed=0)
    assert len(val) == round(0.2 * 28) == 6 and len(fit) == 22
    assert {r.name for r in fit}.isdisjoint(r.name for r in val)
    assert sorted(r.name for r in fit + val) == sorted(r.name for r in recs)  # covers all
    assert [r.name for r in fit] == [r.name for r in recs if r in fit]  # input order kept
    # the same names in another order give the same sets; another seed gives another draw
    fit2, val2 = split_validation(recs[::-1], 0.2, seed=0)
    assert {r.name for r in val2} == {r.name for r in val}
    assert {r.name for r in split_validation(recs, 0.2, seed=1)[1]} != {r.name for r in val}


@pytest.mark.parametrize("n, fraction, expected", [(28, 0.0, 0), (1, 0.5, 0), (2, 0.01, 1), (3, 0.9, 2), (10, 0.25, 2)])
def test_split_validation_sizes(n, fraction, expected):
    from hcdrnn.data import split_validation

    fit, val = split_validation(_named_records([f"t{i}" for i in range(n)]), fraction)
    assert (len(fit), len(val)) == (n - expected, expected)


@pytest.mark.parametrize("fraction", [1.0, -0.1, True, "0.2"])
def test_split_validation_rejects_bad_fractions(fraction):
    from hcdrnn.data import split_validation

    with pytest.raises(DatasetError, match="validation fraction"):
        split_validation(_named_records(["a", "b"]), fraction)
