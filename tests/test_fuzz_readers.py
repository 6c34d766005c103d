"""Property tests: the dataset reader (HDF5 and CSV) and the checkpoint loader never crash.

On random bytes and on random mutations of valid files (byte edits, truncation, deleted and renamed
keys, values of the wrong type or shape), ``load_dataset``, ``load_checkpoint`` and
``build_from_checkpoint`` either succeed (and what they return is valid) or raise the project's own
:class:`~hcdrnn.errors.HcdrnnError`; any other exception fails the test. Random byte edits and
truncations of valid dataset files are in tests/test_dataset.py; this file adds the rest.

Every property runs a fixed, derandomised number of examples (CI is deterministic); the outcome
counts are printed at the end of the module and recorded in docs/errors.md.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hcdrnn.data.dataset import (
    CSV_MAGIC,
    HDF5_SIGNATURE,
    Dataset,
    TrajectoryRecord,
    load_dataset,
    save_dataset,
    validate,
)
from hcdrnn.errors import HcdrnnError
from hcdrnn.plant.params import default_params
from hcdrnn.train import (
    TrainConfig,
    build_from_checkpoint,
    load_checkpoint,
    run_training,
)
from hcdrnn.train.checkpoint import check_resumable, validate_checkpoint

EXAMPLES = {  # property → examples; the last test checks that each ran this many
    "dataset_random_bytes": 120,
    "hdf5_structure": 200,
    "csv_structure": 200,
    "checkpoint_random_bytes": 80,
    "checkpoint_bytes": 200,
    "checkpoint_structure": 250,
}
pytestmark = [
    pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning"),  # random bytes that look like a pickle
    pytest.mark.filterwarnings("ignore:Generating overly large repr"),  # the module's fixture holds a checkpoint
]
OUTCOMES: dict[str, Counter] = {name: Counter() for name in EXAMPLES}
NOT_RESUMABLE: Counter = Counter()  # checkpoints that load, but that check_resumable refuses
DT = 0.01


def fuzz(name: str) -> settings:
    """The fixed, derandomised settings of property ``name``."""
    return settings(max_examples=EXAMPLES[name], deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module", autouse=True)
def summary(request):
    yield
    lines = [f"  {name}: {sum(c.values())} cases, {dict(sorted(c.items()))}"
             + (f", {NOT_RESUMABLE[name]} of those loaded not resumable" if NOT_RESUMABLE[name] else "")
             for name, c in OUTCOMES.items()]
    text = "\nfuzz summary (property: cases, outcomes)\n" + "\n".join(lines)
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    if capture is None:
        print(text)
        return
    with capture.global_and_fixture_disabled():  # past pytest's capture, also with -q
        print(text)


def _outcome(name: str, call):
    """Run ``call``; count it as loaded or as the HcdrnnError subclass it raised; anything else propagates."""
    try:
        result = call()
    except HcdrnnError as exc:
        OUTCOMES[name][type(exc).__name__] += 1
        return None
    OUTCOMES[name]["loaded"] += 1
    return result


# ---------------------------------------------------------------------------------------- valid files
def _record(rng, name: str, split: str, n: int, extras=()) -> TrajectoryRecord:
    arr = lambda: rng.standard_normal((n, 6))
    return TrajectoryRecord(name=name, split=split, t=np.arange(n) * DT, pose=arr(), pose_dot=arr(), pose_ddot=arr(),
                            forces=arr(), pose_ref=arr(), extras={e: arr() for e in extras}, kind="excitation")


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict:
    """Small valid files: a dataset (HDF5, CSV) of two short trajectories, and a checkpoint trained on
    a synthetic dataset for one epoch."""
    root = tmp_path_factory.mktemp("fuzz_readers")
    rng = np.random.default_rng(11)
    small = Dataset(plant=default_params(), dt=DT, generator={"seed": 11}, trajectories={
        "a": _record(rng, "a", "train", 6, ("forces_excitation",)), "b": _record(rng, "b", "test", 4)})
    for fmt in ("h5", "csv"):
        save_dataset(small, root / f"valid.{fmt}")

    # the checkpoint: a real training run (one epoch, online) on smooth synthetic trajectories
    recs = {}
    for i, split in enumerate(("train", "train", "test")):
        t = np.arange(30) * DT
        wave = 0.01 * np.sin(2 * np.pi * (1 + i) * t)[:, None] * np.ones(6)
        pose = wave + np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        recs[f"s{i}"] = TrajectoryRecord(name=f"s{i}", split=split, t=t, pose=pose, pose_dot=np.gradient(pose, DT, axis=0),
                                         pose_ddot=np.zeros((30, 6)), forces=6 + wave * 100, pose_ref=pose)
    train_ds = Dataset(plant=default_params(), dt=DT, trajectories=recs)
    config = {"model_name": "predictor_array",
              "model": build_model_config(), "train": TrainConfig(epochs=1, streams=1).to_dict()}
    run_training(config, train_ds, root / "run", None, progress=False)
    return {
        "root": root,
        "h5": (root / "valid.h5").read_bytes(),
        "csv": (root / "valid.csv").read_text(),
        "pt": (root / "run" / "last.pt").read_bytes(),
        "ckpt": torch.load(root / "run" / "last.pt", weights_only=True),
    }


def build_model_config() -> dict:
    from hcdrnn.models import build_model

    return build_model("predictor_array", hp=2).config.to_dict()


def test_the_valid_files_load(files):
    root = files["root"]
    validate(load_dataset(root / "valid.h5"))
    validate(load_dataset(root / "valid.csv"))
    build_from_checkpoint(load_checkpoint(root / "run" / "last.pt"))


# ---------------------------------------------------------------------------------------- datasets
def _load_valid(name: str, path: Path) -> None:
    loaded = _outcome(name, lambda: load_dataset(path))
    if loaded is not None:
        validate(loaded)  # whatever loads is a valid dataset


@fuzz("dataset_random_bytes")
@given(suffix=st.sampled_from([".h5", ".csv", ".dat"]),
       head=st.sampled_from([b"", HDF5_SIGNATURE, CSV_MAGIC.encode(), (CSV_MAGIC + "{}\n").encode()]),
       body=st.binary(max_size=4096))
def test_dataset_reader_on_random_bytes(files, suffix, head, body):
    path = files["root"] / f"random{suffix}"
    path.write_bytes(head + body)
    _load_valid("dataset_random_bytes", path)


def _h5_objects(f: h5py.File) -> list[str]:
    names: list[str] = []
    f.visit(names.append)
    return names


WRONG_VALUES = st.one_of(
    st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8), st.binary(max_size=8),
    st.sampled_from([np.zeros(3), np.zeros((2, 6), np.int64), np.array([b"x"]), np.zeros((4, 6), np.complex128),
                     np.ones((0, 6)), np.array(True), np.full((6, 6), np.nan), np.zeros((6, 6, 2))]),
)
H5_OPS = st.lists(st.tuples(st.sampled_from(["delete", "rename", "replace", "set_attr", "del_attr", "add_group"]),
                            st.integers(0, 10_000), WRONG_VALUES), min_size=1, max_size=4)


def _apply_h5(f: h5py.File, op: str, index: int, value) -> None:
    objects = _h5_objects(f)
    target = objects[index % len(objects)] if objects else None
    if op == "delete" and target is not None:
        del f[target]
    elif op == "rename" and target is not None:
        f.move(target, target + "_x" if index % 2 else target.rpartition("/")[0] + "/zz" if "/" in target else "zz")
    elif op == "replace" and target is not None and isinstance(f[target], h5py.Dataset):
        del f[target]
        f[target] = value
    elif op in ("set_attr", "del_attr"):
        holder = f if target is None or index % 3 == 0 else f[target]
        keys = list(holder.attrs) or ["dt"]
        key = keys[index % len(keys)]
        if op == "del_attr":
            if key in holder.attrs:
                del holder.attrs[key]
        else:
            holder.attrs[key] = value
    elif op == "add_group":
        parent = f if target is None or not isinstance(f[target], h5py.Group) else f[target]
        if "extra" not in parent:
            parent.create_group("extra") if index % 2 else parent.create_dataset("extra", data=np.zeros((2, 6)))


@fuzz("hdf5_structure")
@given(ops=H5_OPS)
def test_hdf5_reader_on_structural_mutations(files, ops):
    path = files["root"] / "mutated.h5"
    path.write_bytes(files["h5"])
    with h5py.File(path, "r+") as f:
        for op, index, value in ops:
            try:
                _apply_h5(f, op, index, value)
            except (TypeError, ValueError, KeyError, OSError):  # h5py cannot store that value: skip the edit
                pass
    _load_valid("hdf5_structure", path)


CELLS = st.sampled_from(["", "nan", "inf", "-inf", "1e999", "-0", "abc", '"', "1,2", "0x10", " 1", "1e-400", "train",
                         "test", "a", "paper_sinusoid", "\u00e9", "\r"])
CSV_OPS = st.lists(st.tuples(st.sampled_from(["del_line", "dup_line", "swap_lines", "cell", "header", "del_column",
                                              "meta_del", "meta_set"]),
                             st.integers(0, 10_000), st.integers(0, 10_000), CELLS, WRONG_VALUES.filter(
                                 lambda v: not isinstance(v, (bytes, np.ndarray)))),
                   min_size=1, max_size=4)
META_KEYS = ["format_version", "dt", "plant", "generator", "kinds", "samples", "extras"]


def _apply_csv(lines: list[str], op: str, i: int, j: int, cell: str, value) -> list[str]:
    body = len(lines) - 1  # the last line is "", after the final newline
    if op == "del_line" and body > 0:
        del lines[i % body]
    elif op == "dup_line" and body > 0:
        lines.insert(i % body, lines[i % body])
    elif op == "swap_lines" and body > 1:
        a, b = i % body, j % body
        lines[a], lines[b] = lines[b], lines[a]
    elif op in ("cell", "header", "del_column") and body > 1:
        row = 1 if op == "header" else 1 + i % (body - 1) if op == "cell" else None
        width = len(lines[1].split(","))
        col = j % width
        if op == "del_column":
            lines[1:body] = [",".join(c for k, c in enumerate(ln.split(",")) if k != col) for ln in lines[1:body]]
        else:
            cells = lines[row].split(",")
            cells[col % len(cells)] = cell
            lines[row] = ",".join(cells)
    elif op in ("meta_del", "meta_set") and body > 0 and lines[0].startswith(CSV_MAGIC):
        try:
            meta = json.loads(lines[0][len(CSV_MAGIC) :])
        except ValueError:
            return lines
        key = META_KEYS[i % len(META_KEYS)]
        if op == "meta_del":
            meta.pop(key, None)
        elif isinstance(meta.get(key), dict) and meta[key] and j % 2:  # one level down: plant parameters, kinds, …
            inner = sorted(meta[key])[j % len(meta[key])]
            meta[key][inner] = value
        else:
            meta[key] = value
        lines[0] = CSV_MAGIC + json.dumps(meta)
    return lines


@fuzz("csv_structure")
@given(ops=CSV_OPS)
def test_csv_reader_on_structural_mutations(files, ops):
    lines = files["csv"].split("\n")
    for op, i, j, cell, value in ops:
        lines = _apply_csv(lines, op, i, j, cell, value)
    path = files["root"] / "mutated.csv"
    path.write_text("\n".join(lines), encoding="utf-8", errors="surrogatepass")
    _load_valid("csv_structure", path)


# ---------------------------------------------------------------------------------------- checkpoints
def _load_ckpt(name: str, path: Path) -> None:
    ckpt = _outcome(name, lambda: load_checkpoint(path))
    if ckpt is not None:
        validate_checkpoint(ckpt)
        build_from_checkpoint(ckpt)  # what loads builds: it was validated against the model
        try:  # and train.py --resume either accepts it or says why not
            check_resumable(ckpt)
        except HcdrnnError:
            NOT_RESUMABLE[name] += 1


@fuzz("checkpoint_random_bytes")
@given(head=st.sampled_from([b"", b"PK\x03\x04", b"\x80\x02", b"\x80\x04\x95"]), body=st.binary(max_size=4096))
def test_checkpoint_loader_on_random_bytes(files, head, body):
    path = files["root"] / "random.pt"
    path.write_bytes(head + body)
    _load_ckpt("checkpoint_random_bytes", path)


@fuzz("checkpoint_bytes")
@given(edits=st.lists(st.tuples(st.sampled_from(["head", "tail", "any"]), st.integers(0, 1 << 20), st.integers(0, 255)),
                      min_size=1, max_size=6),
       cut=st.one_of(st.none(), st.floats(0.0, 1.0)))
def test_checkpoint_loader_on_byte_edits_and_truncation(files, edits, cut):
    data = bytearray(files["pt"])
    n = len(data)
    for where, pos, value in edits:  # the zip's local headers and pickle are at the head, its directory at the tail
        index = {"head": pos % min(n, 4096), "tail": n - 1 - pos % min(n, 2048), "any": pos % n}[where]
        data[index] = value
    if cut is not None:
        data = data[: int(cut * n)]
    path = files["root"] / "mutated.pt"
    path.write_bytes(bytes(data))
    _load_ckpt("checkpoint_bytes", path)


TENSORS = st.sampled_from([torch.zeros(0), torch.zeros(3), torch.zeros(18, 7, 20), torch.ones(6, dtype=torch.int64),
                           torch.ones(6, dtype=torch.bool), torch.zeros(6, dtype=torch.complex64),
                           torch.full((6,), float("nan")), torch.full((6,), -1.0), torch.zeros(2, 3, dtype=torch.float16),
                           torch.zeros(6, dtype=torch.uint8)])
CKPT_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-5, 50), st.floats(allow_nan=True), st.text(max_size=6),
                        st.lists(st.integers(0, 3), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(0, 3),
                                                                                 max_size=2), TENSORS)
CKPT_OPS = st.lists(st.tuples(st.sampled_from(["delete", "rename", "replace"]), st.lists(st.integers(0, 1000), min_size=1,
                                                                                         max_size=3), CKPT_VALUES),
                    min_size=1, max_size=3)


def _mutate(ckpt: dict, op: str, path: list[int], value) -> None:
    """Apply ``op`` at a key chosen by ``path`` (indices into sorted keys, one per level of dicts)."""
    node = ckpt
    for depth, index in enumerate(path):
        keys = sorted(node, key=str)
        if not keys:
            return
        key = keys[index % len(keys)]
        if depth + 1 < len(path) and isinstance(node[key], dict) and node[key]:
            node[key] = dict(node[key])  # copy on the way down: the valid checkpoint stays intact
            node = node[key]
            continue
        if op == "delete":
            del node[key]
        elif op == "rename":
            node[f"{key}_renamed"] = node.pop(key)
        else:
            node[key] = value
        return


@fuzz("checkpoint_structure")
@given(ops=CKPT_OPS, via_file=st.booleans())
def test_checkpoint_loader_on_deleted_renamed_and_mistyped_keys(files, ops, via_file):
    ckpt = dict(files["ckpt"])
    for op, path, value in ops:
        _mutate(ckpt, op, path, value)
    if via_file:
        path = files["root"] / "structure.pt"
        torch.save(ckpt, path)
        _load_ckpt("checkpoint_structure", path)
    else:
        _outcome("checkpoint_structure", lambda: build_from_checkpoint(ckpt))


def test_zz_every_property_ran_its_examples():
    """Runs last in this module: each property ran its fixed number of examples (hypothesis may stop
    a little early once it has tried every distinct example of a small strategy)."""
    ran = {name: sum(c.values()) for name, c in OUTCOMES.items()}
    if not all(ran.values()):
        pytest.skip(f"not every property ran (selected with -k?): {ran}")
    for name, n in ran.items():
        assert 0.9 * EXAMPLES[name] <= n <= EXAMPLES[name], (name, n)
