"""Determinism on CPU: the same seed gives byte-identical dataset arrays, bit-identical trained
weights and byte-identical results tables (docs/reliability.md says what is and is not guaranteed)."""

from __future__ import annotations

import h5py
import numpy as np
import pandas as pd
import pytest
import torch

from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.train import load_checkpoint, resolve_config, run_training

GEN = dict(trajectories=3, duration=0.5, paper_paths=False)
TRAIN = {"model": {"hp": 2}, "train": {"streams": 8, "seed": 11}}


@pytest.fixture(scope="module")
def datasets():
    """Two datasets generated with seed 4, one with seed 5."""
    return [generate_dataset(None, GeneratorConfig(**GEN, seed=s), progress=False) for s in (4, 4, 5)]


def h5_contents(path) -> dict[str, tuple]:
    """Every dataset's dtype, shape and raw bytes, and every attribute, by HDF5 path."""
    out: dict[str, tuple] = {}

    def visit(name, obj):
        attrs = tuple(sorted((k, np.asarray(v).tobytes()) for k, v in obj.attrs.items()))
        if isinstance(obj, h5py.Dataset):
            a = obj[()]
            out[name] = (a.dtype.str, a.shape, a.tobytes(), attrs)
        else:
            out[name] = ("group", attrs)

    with h5py.File(path, "r") as f:
        out["/"] = ("root", tuple(sorted((k, np.asarray(v).tobytes()) for k, v in f.attrs.items())))
        f.visititems(visit)
    return out


def test_same_seed_same_dataset_bytes(datasets, tmp_path):
    a, b, other = datasets
    paths = []
    for i, ds in enumerate((a, b, other)):
        save_dataset(ds, tmp_path / f"d{i}.h5")
        save_dataset(ds, tmp_path / f"d{i}.csv")
        paths.append(tmp_path / f"d{i}")
    ha, hb, ho = (h5_contents(p.with_suffix(".h5")) for p in paths)
    assert ha.keys() == hb.keys() and any(k.endswith("/pose") for k in ha)
    for key in ha:
        assert ha[key] == hb[key], key
    assert (tmp_path / "d0.csv").read_bytes() == (tmp_path / "d1.csv").read_bytes()
    assert a.fingerprint() == b.fingerprint() != other.fingerprint()
    assert ha != ho  # the seed matters


@pytest.fixture(scope="module")
def two_runs(datasets, tmp_path_factory):
    """The same tiny training twice (same seed, same data), each in its own zoo directory."""
    base = tmp_path_factory.mktemp("det")
    cfg = resolve_config("predictor_array", TRAIN, {"epochs": 2})
    zoos = []
    for i in range(2):
        zoo = base / f"zoo{i}"
        run_training(cfg, datasets[i], zoo / "hcdrnn", progress=False)
        zoos.append(zoo)
    return zoos


def test_same_seed_same_weights(two_runs, datasets, tmp_path):
    a, b = (load_checkpoint(z / "hcdrnn" / "last.pt") for z in two_runs)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True):
        for k in sa:
            assert torch.equal(sa[k], sb[k]), k
    assert a["metrics"]["test_mse_table"] == b["metrics"]["test_mse_table"]
    # another seed trains other weights (the check above is not vacuous)
    cfg = resolve_config("predictor_array", {**TRAIN, "train": {**TRAIN["train"], "seed": 12}}, {"epochs": 1})
    run_training(cfg, datasets[0], tmp_path, progress=False)
    c = load_checkpoint(tmp_path / "last.pt")
    assert not torch.equal(c["state_dict"]["member.w_in"], a["state_dict"]["member.w_in"])


def test_same_checkpoint_same_results_tables(two_runs, datasets, tmp_path):
    from hcdrnn.output import write_table
    from hcdrnn.experiments.prediction import load_zoo, step_mse, table5

    fresh = datasets[2]  # another dataset: the MSEs are computed now, not read from the checkpoint
    outs = []
    for i, zoo_dir in enumerate(two_runs):
        zoo, missing = load_zoo(zoo_dir, names={"hcdrnn": "HCDRNN (n=7)"})
        assert not missing
        out = tmp_path / f"results{i}"
        write_table(out, "table5", table5(zoo, datasets[0]), "Table 5")  # stored metrics
        write_table(out, "table5_fresh", table5(zoo, fresh), "Table 5, another dataset")  # evaluated now
        steps = step_mse(zoo["hcdrnn"].model, fresh.split("test")).tolist()
        write_table(out, "steps", pd.DataFrame({"mse": steps}, index=pd.Index(range(1, 3), name="step")), "MSE")
        outs.append(out)
    names = sorted(p.name for p in outs[0].iterdir())
    assert names == sorted(p.name for p in outs[1].iterdir()) and "table5_fresh.csv" in names
    for name in names:
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
