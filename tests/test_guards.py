"""Numerical guards: divergence stops training with one clear error and keeps the last good
checkpoint; the dead-zone kernel cannot divide by zero."""

from __future__ import annotations

import math

import pytest
import torch

import train
from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.errors import ConfigError, DivergenceError, HcdrnnError
from hcdrnn.models import build_model
from hcdrnn.optim import (
    ChaosAnnealer,
    DeadZone,
    DeadZoneDeltas,
    DeadZoneTrace,
    DeadZoneWeights,
    dead_zone_array_epoch,
    dead_zone_params,
    dead_zone_update,
)
from hcdrnn.train import load_checkpoint, loop, resolve_config, run_training

TINY = {"model": {"hp": 2}, "train": {"streams": 8}}


@pytest.fixture(scope="module")
def dataset():
    return generate_dataset(None, GeneratorConfig(trajectories=3, duration=0.6, paper_paths=False, seed=2), progress=False)


def config(epochs: int, **train_kw):
    return resolve_config("predictor_array", {"model": TINY["model"], "train": {**TINY["train"], **train_kw}},
                          {"epochs": epochs})


def nan_at_epoch(monkeypatch, bad_epoch: int, poison):
    """Make epoch ``bad_epoch`` (1-based) of the next run end with ``poison(trainer)`` applied."""
    real, calls = loop.train_epoch, [0]

    def patched(trainer, windows, order):
        stats = real(trainer, windows, order)
        calls[0] += 1
        if calls[0] == bad_epoch:
            poison(trainer)
        return stats

    monkeypatch.setattr(loop, "train_epoch", patched)


def assert_finite_checkpoint(path, epoch):
    ckpt = load_checkpoint(path)
    assert ckpt["epoch"] == epoch
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())
    return ckpt


# ------------------------------------------------------------------------------ divergence in training
def test_nan_weight_stops_with_epoch_and_layer_and_keeps_last_good(dataset, tmp_path, monkeypatch):
    def poison(trainer):
        with torch.no_grad():
            trainer.array.member.w_ctx[0, 0, 0] = math.nan

    nan_at_epoch(monkeypatch, 3, poison)
    with pytest.raises(DivergenceError, match=r"epoch 3: 1 of \d+ values of 'member.w_ctx' are NaN/inf") as err:
        run_training(config(5), dataset, tmp_path, progress=False)
    assert "\n" not in str(err.value) and "last.pt (epoch 2)" in str(err.value)
    assert_finite_checkpoint(tmp_path / "last.pt", 2)
    assert load_checkpoint(tmp_path / "best.pt")["epoch"] <= 2
    assert not list(tmp_path.glob(".*.tmp"))


def test_nan_dead_zone_state_is_caught(dataset, tmp_path, monkeypatch):
    def poison(trainer):
        trainer.optimizer.state[trainer.array.member.w_out]["delta"][0] = math.inf

    nan_at_epoch(monkeypatch, 1, poison)
    with pytest.raises(DivergenceError, match="epoch 1: optimizer state 'delta' of 'member.w_out'.*no checkpoint"):
        run_training(config(2), dataset, tmp_path, progress=False)
    assert not (tmp_path / "last.pt").exists()


def test_absurd_learning_rate_exits_2_with_one_line(dataset, tmp_path, capsys):
    data = tmp_path / "tiny.h5"
    save_dataset(dataset, data)
    (tmp_path / "hot.toml").write_text("[model]\nhp = 2\n[train]\nstreams = 8\nlr_out = 1e9\nlr_in = 1e9\nlr_ctx = 1e9\n")
    out = tmp_path / "run"
    code = train.main(["--data", str(data), "--config", str(tmp_path / "hot.toml"), "--model", "predictor_array",
                       "--epochs", "3", "--out", str(out), "--logdir", str(out / "tb"), "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: training diverged at epoch 1: ")
    assert "'member.w_" in err[0]  # names the exploding layer
    assert not (out / "last.pt").exists()
    assert load_checkpoint(out / "best.pt")["epoch"] == 0  # only the array before training (select_initial)


def test_huge_value_in_the_data_is_caught(dataset, tmp_path):
    # a corrupt sample in a test trajectory: finite weights, but the test MSE overflows
    import copy

    bad = copy.deepcopy(dataset)
    rec = bad.split("test")[0]
    rec.pose[len(rec.pose) // 2, 0] = 1e30
    with pytest.raises(DivergenceError, match="epoch 1: the test MSE is not finite .*first bad network: step k=1, output j=0"):
        run_training(config(2), bad, tmp_path, progress=False)
    assert not (tmp_path / "last.pt").exists()


def test_exploding_weight_threshold_is_configurable(dataset, tmp_path):
    assert config(1)["train"]["max_abs_weight"] == 1e4  # the documented default
    with pytest.raises(DivergenceError, match=r"epoch 1: max \|w\| of 'skip_weight' is [\d.e+-]+ > max_abs_weight = 0.001"):
        run_training(config(1, max_abs_weight=1e-3), dataset, tmp_path, progress=False)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ConfigError, match="max_abs_weight"):
            config(1, max_abs_weight=bad)
    m = run_training(config(1, max_abs_weight=math.inf), dataset, tmp_path / "inf", progress=False)
    assert m["epoch"] == 1


def test_divergence_is_a_project_error():
    assert issubclass(DivergenceError, HcdrnnError)


def test_non_finite_loss_names_the_network(dataset):
    array = build_model("predictor_array", hp=2)
    trainer = loop.make_trainer(array, loop.TrainConfig(streams=8))
    e = torch.zeros(12)
    e[7] = math.nan  # group g = (k-1)·6 + j: k = 2, j = 1
    with pytest.raises(DivergenceError, match="epoch 4: the mean .* first bad network: step k=2, output j=1"):
        loop.check_divergence(trainer, 4, {"the mean |e| per network": e, "the loss": 0.1}, 1e4)
    with pytest.raises(DivergenceError, match="epoch 4: the loss is not finite"):
        loop.check_divergence(trainer, 4, {"the loss": math.inf}, 1e4)
    loop.check_divergence(trainer, 4, {"the loss": 0.1, "none": None}, 1e4)  # all good: no error


# ------------------------------------------------------------------------------ the kernel never divides by zero
RATES = dict(lr_out=0.1, lr_in=0.1, lr_ctx=0.1, lr_delta=0.01)
G, N, M, V, B = 2, 3, 4, 2, 5


def zero_case(batch=B):
    weights = DeadZoneWeights(torch.zeros(G, N, M), torch.zeros(G, N, V), torch.zeros(G, N))
    deltas = DeadZoneDeltas(torch.zeros(G), torch.zeros(G), torch.zeros(G, N))
    trace = DeadZoneTrace(torch.zeros(batch, G), torch.zeros(batch, G, M), torch.zeros(batch, G, N),
                          torch.zeros(batch, G, N, V))
    return weights, deltas, trace


def finite(*tensors):
    return all(bool(torch.isfinite(t).all()) for t in tensors)


@pytest.mark.parametrize("case", [
    "all zero",  # zero error, inputs, hidden outputs, contexts, weights and dead zones
    "zero inputs, error on",  # ‖X‖ = ‖Γ‖ = 0 with |e| > Δ: the paper's 1 − … denominators would be 1, ours too
    "saturated",  # γ = ±1: F' = 0, F'_min floored; ‖γ‖² = n
    "unit norms",  # ‖γ‖² = 1 and ‖φ‖²‖X‖² = 1: where the paper's 1 − ‖·‖² vanishes
    "zero gains",  # μ = 0: nothing moves
])
def test_kernel_denominators_never_vanish(case):
    weights, deltas, trace = zero_case()
    rates = dict(RATES)
    if case == "zero inputs, error on":
        trace = trace._replace(error=torch.ones(B, G))
    elif case == "saturated":
        trace = trace._replace(error=torch.ones(B, G), gamma=torch.ones(B, G, N), x=torch.ones(B, G, M))
        weights = weights._replace(w_out=torch.ones(G, N))
    elif case == "unit norms":
        gamma = torch.zeros(B, G, N)
        gamma[..., 0] = 1.0 / math.sqrt(2.0)
        gamma[..., 1] = 1.0 / math.sqrt(2.0)  # ‖γ‖² = 1, F' = [0.5, 0.5, 1]
        x = torch.zeros(B, G, M)
        x[..., 0] = 1.0
        w_out = torch.zeros(G, N)
        w_out[:, 2] = 1.0  # φ = [0, 0, 1]: ‖φ‖²‖X‖² = 1
        ctx = torch.zeros(B, G, N, V)
        ctx[..., 0] = 1.0  # φ_i²‖Γ_i‖² = 1 for neuron 3
        trace = DeadZoneTrace(-torch.ones(B, G), x, gamma, ctx)
        weights = weights._replace(w_out=w_out)
    elif case == "zero gains":
        trace = trace._replace(error=torch.ones(B, G), x=torch.ones(B, G, M), gamma=torch.full((B, G, N), 0.5))
        rates = dict(lr_out=0.0, lr_in=0.0, lr_ctx=0.0, lr_delta=0.0)
    new_w, new_d = dead_zone_update(weights, deltas, trace, **rates)
    assert finite(*new_w, *new_d)
    if case in ("all zero", "zero gains"):
        for a, b in zip((*weights, *deltas), (*new_w, *new_d)):
            assert torch.equal(a, b)
    if case == "unit norms":  # den = 1 + 1 = 2 everywhere the paper's would be 0
        torch.testing.assert_close(new_d.out, torch.full((G,), 2 * 0.01 * 1.0 / 2.0))


def test_kernel_empty_batch_is_a_no_op():
    weights, deltas, trace = zero_case(batch=0)
    weights = weights._replace(w_out=torch.ones(G, N))
    new_w, new_d = dead_zone_update(weights, deltas, trace, **RATES)
    for a, b in zip((*weights, *deltas), (*new_w, *new_d)):
        assert torch.equal(a, b) and a is not b


def test_optimizer_with_zero_rates_and_zero_dead_zone_stays_finite():
    array = build_model("predictor_array", hp=1)
    opt = DeadZone(dead_zone_params(array.member), lr_out=0.0, lr_in=0.0, lr_ctx=0.0, lr_delta=0.0, delta_init=0.0)
    before = [p.detach().clone() for p in array.member.parameters()]
    from hcdrnn.models import Windows

    g = array.member.w_in.shape[0]
    zeros = Windows(torch.zeros(1, 4, 2, 6), torch.zeros(1, 4, 2, 6), torch.zeros(1, 4, 1, 6), torch.zeros(1, 4, 1, 6))
    e = dead_zone_array_epoch(array, opt, zeros)
    assert e.shape == (g,) and finite(e)
    for p, q in zip(before, array.member.parameters()):
        assert torch.equal(p, q)
    # a stream of zero length: the epoch's mean error is 0, not 0/0
    empty = Windows(*(x[:, :0] for x in zeros))
    assert torch.equal(dead_zone_array_epoch(array, opt, empty), torch.zeros(g))
    assert torch.equal(dead_zone_array_epoch(array, opt, empty, lengths=[0]), torch.zeros(g))


def test_annealer_with_zero_initial_error_stays_finite():
    array = build_model("predictor_array", hp=1)
    ann = ChaosAnnealer(array, eps=0.0)
    a0 = ann.step(torch.zeros(6))  # ē(0) = 0: β = 1 − 0/0 would be NaN
    a1 = ann.step(torch.full((6,), 1e-3))
    assert finite(a0, a1)
