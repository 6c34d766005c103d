"""train.py and hcdrnn.train: CLI runs, checkpoints, exact resume and the error paths."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import train
from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.errors import HcdrnnError
from hcdrnn.models import list_models
from hcdrnn.train import build_from_checkpoint, load_checkpoint, resolve_config, trajectory_windows
from hcdrnn.train.checkpoint import save_checkpoint


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def dataset():
    return generate_dataset(None, GeneratorConfig(trajectories=4, duration=1.0, paper_paths=False), progress=False)


@pytest.fixture(scope="module")
def data_file(dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    save_dataset(dataset, path)
    return path


def run(data_file, out: Path, *extra: str) -> int:
    return train.main(["--data", str(data_file), "--out", str(out), "--logdir", str(out / "tb"), "--no-progress", *extra])


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    return err[0]


@pytest.mark.parametrize(
    "model, config, trainer",
    [("predictor_array", None, "dead_zone"), ("predictor_array", '[model]\nmember = "mlp"\n', "adam")],
)
@pytest.mark.slow
def test_cli_trains_and_writes_run_dir(data_file, tmp_path, model, config, trainer):
    extra = ["--model", model, "--epochs", "2"]
    if config is not None:
        (tmp_path / "run.toml").write_text(config + "[train]\nlr = 0.002\n")
        extra += ["--config", str(tmp_path / "run.toml")]
    out = tmp_path / "run"
    assert run(data_file, out, *extra) == 0
    for name in ("last.pt", "best.pt", "config.json"):
        assert (out / name).is_file()
    events = sorted((out / "tb").rglob("events.out.tfevents.*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events[0].parent)).Reload()
    tags = acc.Tags()
    assert {"train/mse", "test/mse", "test/mse_step1/out0"} <= set(tags["scalars"])
    assert "test/prediction" in tags["images"]
    assert any(t.startswith("weights/") for t in tags["histograms"])
    if trainer == "dead_zone":
        assert "chaos/a" in tags["scalars"] and any(t.startswith("dead_zone/") for t in tags["scalars"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["model_name"] == model and cfg["train"]["epochs"] == 2
    if config is not None:
        assert cfg["model"]["member"] == "mlp" and cfg["train"]["lr"] == 0.002
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["epoch"] == 2 and len(ckpt["metrics"]["history"]) == 2
    assert torch.isfinite(torch.tensor(ckpt["metrics"]["test_mse_table"])).all()
    assert (ckpt["annealer"] is not None) == (trainer == "dead_zone")
    assert set(ckpt["normalisation"]) >= {"pose_mean", "pose_scale", "target_scale"}


def test_checkpoint_round_trip_reproduces_predictions(data_file, dataset, tmp_path):
    out = tmp_path / "run"
    assert run(data_file, out, "--model", "predictor_array_paper", "--epochs", "1") == 0
    ckpt = load_checkpoint(out / "best.pt")
    model = build_from_checkpoint(ckpt)
    ref = build_from_checkpoint(load_checkpoint(out / "best.pt"))
    w = trajectory_windows(dataset.split("test"), model)[0]
    with torch.no_grad():
        y1, _ = model(w.pose_hist, w.force_hist, w.forces)
        y2, _ = ref(w.pose_hist, w.force_hist, w.forces)
    assert torch.equal(y1, y2)
    # the weights are the trained ones, not a fresh init
    for k, v in ckpt["state_dict"].items():
        assert torch.equal(model.state_dict()[k], v)
    assert float(model.pose_scale.sum()) != 6.0  # normalisation was fitted and restored


@pytest.mark.slow
def test_resume_equals_uninterrupted(data_file, tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    assert run(data_file, full, "--model", "predictor_array", "--epochs", "4", "--seed", "3") == 0
    assert run(data_file, part, "--model", "predictor_array", "--epochs", "2", "--seed", "3") == 0
    assert run(data_file, part, "--resume", str(part / "last.pt"), "--epochs", "4") == 0
    a, b = load_checkpoint(full / "last.pt"), load_checkpoint(part / "last.pt")
    assert a["epoch"] == b["epoch"] == 4
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    def timeless(ckpt):  # rates and durations are wall-clock time, everything else must agree exactly
        clock = {"samples_per_s", "epoch_seconds"}
        return [{k: v for k, v in h.items() if k not in clock} for h in ckpt["metrics"]["history"]]

    assert timeless(a) == timeless(b)
    assert torch.equal(a["annealer"]["last_a"], b["annealer"]["last_a"])
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        for k in sa:
            assert torch.equal(torch.as_tensor(sa[k]), torch.as_tensor(sb[k])), k


def test_unknown_config_key_exits_2(data_file, tmp_path, capsys):
    (tmp_path / "bad.toml").write_text("[train]\nepochs = 1\nbogus_key = 3\n")
    assert run(data_file, tmp_path / "o", "--model", "predictor_array", "--config", str(tmp_path / "bad.toml")) == 2
    assert "bogus_key" in one_error_line(capsys)
    (tmp_path / "bad2.toml").write_text("[model]\nno_such_field = 1\n")
    assert run(data_file, tmp_path / "o", "--model", "predictor_array", "--config", str(tmp_path / "bad2.toml")) == 2
    assert "no_such_field" in one_error_line(capsys)


def test_unknown_model_exits_2_listing_names(data_file, tmp_path, capsys):
    assert run(data_file, tmp_path / "o", "--model", "no_such_model", "--epochs", "1") == 2
    line = one_error_line(capsys)
    assert "no_such_model" in line
    for name in list_models(kind="array"):
        assert name in line


def test_missing_data_file_exits_2(tmp_path, capsys):
    assert run(tmp_path / "missing.h5", tmp_path / "o", "--model", "predictor_array", "--epochs", "1") == 2
    one_error_line(capsys)


def test_corrupt_checkpoint_raises(tmp_path, capsys, data_file):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(HcdrnnError, match="corrupt"):
        load_checkpoint(bad)
    with pytest.raises(HcdrnnError, match="not found"):
        load_checkpoint(tmp_path / "none.pt")
    other = tmp_path / "other.pt"
    save_checkpoint(other, {"format_version": 999})
    with pytest.raises(HcdrnnError, match="format version"):
        load_checkpoint(other)
    save_checkpoint(other, {"format_version": 1, "model_name": "predictor_array"})
    with pytest.raises(HcdrnnError, match="lacks keys"):
        load_checkpoint(other)
    # the CLI turns it into one line and exit 2
    assert train.main(["--data", str(data_file), "--resume", str(bad), "--no-progress"]) == 2
    one_error_line(capsys)


def test_resolve_config_layers():
    cfg = resolve_config("predictor_array", {"model": {"hp": 2}, "train": {"epochs": 5, "seed": 1}}, {"epochs": 7, "seed": None})
    assert cfg["model"]["hp"] == 2 and cfg["train"]["epochs"] == 7 and cfg["train"]["seed"] == 1
    assert cfg["model"]["member"] == "hcdrnn"  # model default kept


def _tiny_setup(dataset, member=None):
    from hcdrnn.models import build_model
    from hcdrnn.train import prepare_array

    torch.manual_seed(0)
    array = build_model("predictor_array", **({} if member is None else {"member": member}))
    recs = dataset.split("train")
    w = trajectory_windows(recs, array)
    prepare_array(array, recs, w, 1e-6)
    return array, w


def test_chunks_cover_every_window_once(dataset):
    from hcdrnn.train.loop import chunk_length, chunk_windows, stack_streams

    array, w = _tiny_setup(dataset)
    lengths = [x.forces.shape[1] for x in w]
    for streams in (1, 2, 5, 16, 1000):
        n = chunk_length(lengths, streams)
        chunks = chunk_windows(w, n)
        assert len(chunks) <= max(streams, len(w))
        assert n == 1 or sum(-(-k // (n - 1)) for k in lengths) > streams  # the shortest such length
        batch, valid = stack_streams(chunks)
        assert valid == sorted(valid, reverse=True) and sum(valid) == sum(lengths)
        assert batch.forces.shape[:2] == (len(chunks), valid[0])
    # the chunks, in order, are the trajectories' windows
    joined = torch.cat([c.forces[0] for c in chunk_windows(w, 7)])
    assert torch.equal(joined, torch.cat([x.forces[0] for x in w]))


def test_batched_evaluation_equals_per_trajectory(dataset):
    from hcdrnn.train import evaluate

    array, w = _tiny_setup(dataset)
    ref = evaluate(array, w, 1)
    for streams in (2, 3, 32):
        torch.testing.assert_close(evaluate(array, w, streams), ref, rtol=5e-5, atol=1e-12)  # float32 sums


def test_dead_zone_streams_with_lengths_match_equal_length_batch(dataset):
    # equal-length streams through the `lengths` path give the same update as the plain batch path,
    # and a batch of one stream equals the old online pass
    import copy

    from hcdrnn.models import Windows
    from hcdrnn.optim import DeadZone, dead_zone_array_epoch, dead_zone_params

    array, w = _tiny_setup(dataset)
    cut = min(x.forces.shape[1] for x in w)
    batch = Windows(*(torch.cat([x[i][:, :cut] for x in w]) for i in range(4)))
    a, b = copy.deepcopy(array), copy.deepcopy(array)
    ea = dead_zone_array_epoch(a, DeadZone(dead_zone_params(a.member)), batch)
    eb = dead_zone_array_epoch(b, DeadZone(dead_zone_params(b.member)), batch, lengths=[cut] * len(w))
    torch.testing.assert_close(ea, eb)
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.equal(p, q)
    c, d = copy.deepcopy(array), copy.deepcopy(array)
    dead_zone_array_epoch(c, DeadZone(dead_zone_params(c.member)), w[0])
    dead_zone_array_epoch(d, DeadZone(dead_zone_params(d.member)), w[0], lengths=[w[0].forces.shape[1]])
    for p, q in zip(c.parameters(), d.parameters()):
        assert torch.equal(p, q)


@pytest.mark.parametrize("member", [None, "mlp"])
@pytest.mark.slow
def test_streams_training_runs_and_learns(dataset, tmp_path, member):
    from hcdrnn.train import run_training

    model = {} if member is None else {"member": member}
    for streams in (1, 8):
        cfg = resolve_config("predictor_array", {"model": model, "train": {"streams": streams}}, {"epochs": 2})
        m = run_training(cfg, dataset, tmp_path / f"s{streams}-{member}", progress=False)
        assert m["epoch"] == 2 and torch.isfinite(torch.tensor(m["test_mse_table"])).all()


def test_streams_config_validated():
    with pytest.raises(HcdrnnError, match="streams"):
        resolve_config("predictor_array", {"model": {}, "train": {"streams": 0}})


@pytest.mark.slow
def test_resume_equals_uninterrupted_online(data_file, tmp_path):
    # streams = 1 (the online rule) resumes bit-exactly too
    (tmp_path / "s1.toml").write_text("[train]\nstreams = 1\n")
    full, part = tmp_path / "full", tmp_path / "part"
    cfg = ["--config", str(tmp_path / "s1.toml"), "--model", "predictor_array_paper", "--seed", "2"]
    assert run(data_file, full, *cfg, "--epochs", "2") == 0
    assert run(data_file, part, *cfg, "--epochs", "1") == 0
    assert run(data_file, part, "--resume", str(part / "last.pt"), "--epochs", "2") == 0
    a, b = load_checkpoint(full / "last.pt"), load_checkpoint(part / "last.pt")
    assert a["config"]["train"]["streams"] == b["config"]["train"]["streams"] == 1
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k


def test_selection_and_early_stopping_use_validation_only(dataset, tmp_path):
    # 3 training trajectories: one is held out for validation, the other two are fitted; best.pt is the
    # epoch of the lowest validation MSE, whatever the test MSE does
    from hcdrnn.data import split_validation
    from hcdrnn.models import build_model
    from hcdrnn.train import run_training

    cfg = resolve_config("predictor_array", {"model": {"hp": 2, "member": "mlp"},
                                             "train": {"lr": 0.05, "validation": 0.3}}, {"epochs": 5})
    out = tmp_path / "run"
    m = run_training(cfg, dataset, out, progress=False)
    hist = load_checkpoint(out / "last.pt")["metrics"]["history"]
    vals = [h["val_mse"] for h in hist]
    assert all(v is not None for v in vals)
    best = load_checkpoint(out / "best.pt")
    assert best["epoch"] == m["best_epoch"] == 1 + vals.index(min(vals))
    assert best["metrics"]["best_val_mse"] == min(vals)
    assert best["metrics"]["best_test_mse"] == hist[best["epoch"] - 1]["test_mse"]
    # only the fitted trajectories set the normalisation
    fit, val = split_validation(dataset.split("train"), 0.3)
    assert len(fit) == 2 and len(val) == 1
    ref = build_model("predictor_array", **cfg["model"])
    ref.fit_normalization([(torch.as_tensor(r.pose, dtype=torch.float32), torch.as_tensor(r.forces, dtype=torch.float32))
                           for r in fit])
    assert torch.equal(best["state_dict"]["pose_scale"], ref.pose_scale)
    # patience: the run stops `patience` epochs after its last best epoch
    cfg["train"].update(patience=1, epochs=50)
    m = run_training(cfg, dataset, tmp_path / "stopped", progress=False)
    hist = load_checkpoint(tmp_path / "stopped" / "last.pt")["metrics"]["history"]
    assert m["epoch"] == m["best_epoch"] + 1 < 50
    assert hist[-1]["val_mse"] >= m["best_val_mse"]


def test_validation_and_patience_validated():
    with pytest.raises(HcdrnnError, match="validation"):
        resolve_config("predictor_array", {"model": {}, "train": {"validation": 1.0}})
    with pytest.raises(HcdrnnError, match="patience"):
        resolve_config("predictor_array", {"model": {}, "train": {"patience": -1}})


def test_the_array_before_training_is_the_first_candidate(dataset, tmp_path):
    # with lr = 0 no epoch changes the weights, so no epoch beats the prepared array (epoch 0) on
    # validation: best.pt is it, and it predicts exactly as a freshly prepared array
    from hcdrnn.data import split_validation
    from hcdrnn.models import build_model
    from hcdrnn.train import prepare_array, run_training

    cfg = resolve_config("predictor_array", {"model": {"hp": 2, "member": "mlp"}, "train": {"lr": 0.0}}, {"epochs": 2})
    m = run_training(cfg, dataset, tmp_path / "a", progress=False)
    best = load_checkpoint(tmp_path / "a" / "best.pt")
    assert best["epoch"] == m["best_epoch"] == 0 and best["metrics"]["history"] == []
    torch.manual_seed(cfg["train"]["seed"])
    fresh = build_model("predictor_array", **cfg["model"])
    fit, _ = split_validation(dataset.split("train"), cfg["train"]["validation"])
    prepare_array(fresh, fit, trajectory_windows(fit, fresh), cfg["train"]["ridge"])
    for k, v in fresh.state_dict().items():
        assert torch.equal(best["state_dict"][k], v), k
    cfg["train"]["select_initial"] = False
    assert run_training(cfg, dataset, tmp_path / "b", progress=False)["best_epoch"] == 1
