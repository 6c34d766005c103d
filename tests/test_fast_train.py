"""The training fast path (hcdrnn.train.fast, hcdrnn.optim.compiled_epoch): the batched evaluation of
all splits equals one evaluate() per split, and the compiled time step gives the eager weights."""

from __future__ import annotations

import copy

import pytest
import torch

from hcdrnn.data import GeneratorConfig, generate_dataset
from hcdrnn.models import Windows, build_model
from hcdrnn.optim import DeadZone, dead_zone_array_epoch, dead_zone_params
from hcdrnn.train import evaluate, prepare_array, trajectory_windows
from hcdrnn.train.fast import evaluate_splits, run_steps


@pytest.fixture(autouse=True)
def fresh_dynamo():
    """Each test compiles its own graphs: dynamo's per-function cache is bounded (then it runs eager)."""
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


@pytest.fixture(scope="module")
def dataset():
    return generate_dataset(None, GeneratorConfig(trajectories=6, duration=0.6, paper_paths=False), progress=False)


def _setup(dataset, dtype=torch.float32, **model):
    torch.manual_seed(0)
    array = build_model("predictor_array", **model)
    recs = dataset.split("train")
    w = trajectory_windows(recs, array)
    prepare_array(array, recs, w, 1e-6)
    array = array.to(dtype)
    return array, [Windows(*(x.to(dtype) for x in t)) for t in w], [Windows(*(x.to(dtype) for x in t))
                                                                     for t in trajectory_windows(dataset.split("test"), array)]


def _ragged(windows, cuts):
    """Trajectories of different lengths (the dataset's are equal): the first ``cut`` windows of each."""
    return [Windows(*(x[:, :c] for x in w)) for w, c in zip(windows, cuts)]


def test_evaluate_splits_equals_evaluate_per_split(dataset):
    array, train_w, test_w = _setup(dataset)
    train_w = _ragged(train_w, [40, 25, 33, 40])
    splits = (train_w[:3], train_w[3:], [], test_w)
    for streams in (1, 2, 32):
        tables, kept = evaluate_splits(array, splits, streams, keep=[(3, 1)])
        for split, table in zip(splits, tables):
            ref = evaluate(array, split, streams)
            assert (table is None) == (ref is None)
            if ref is not None:  # the same sums of predictions that differ by rounding at most (a
                # matrix product's kernel may depend on the number of rows); on the shipped dataset
                # the tables are bit for bit those of evaluate (docs/models.md)
                torch.testing.assert_close(table, ref, rtol=5e-5, atol=1e-12)
        ref = array(test_w[1].pose_hist, test_w[1].force_hist, test_w[1].forces)[0][0]
        torch.testing.assert_close(kept[0], ref, rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # inductor generates and compiles C++: ~40 s on 2 cores without its cache on disk
def test_compiled_dead_zone_step_gives_the_eager_weights(dataset, member="hcdrnn"):
    """float64: the compiled step (cascade, errors, update, streams that ended kept at weight 0) and
    the eager reference agree to 1e-12 after a whole pass."""
    array, train_w, _ = _setup(dataset, torch.float64, hp=2, member=member, member_options={"hidden": 4})
    chunks = _ragged(train_w, [40, 31, 31, 12])
    from hcdrnn.train.loop import stack_streams

    batch, lengths = stack_streams(chunks)
    results = []
    for compiled in (False, True):
        a = copy.deepcopy(array)
        opt = DeadZone(dead_zone_params(a.member), lr_delta=1e-3)  # dead zones that move (and gate)
        errs = [dead_zone_array_epoch(a, opt, batch, lengths=lengths, compiled=compiled)]
        errs.append(dead_zone_array_epoch(a, opt, batch, compiled=compiled))  # no lengths: every stream all along
        results.append((a, opt, errs))
    (a, oa, ea), (b, ob, eb) = results
    for (name, p), q in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(q, p, rtol=0, atol=1e-12, msg=name)
    for p, q in zip(dead_zone_params(a.member), dead_zone_params(b.member)):
        torch.testing.assert_close(ob.state[q]["delta"], oa.state[p]["delta"], rtol=0, atol=1e-12)
    for x, y in zip(ea, eb):
        torch.testing.assert_close(y, x, rtol=0, atol=1e-12)
    assert not torch.equal(array.member.w_in, a.member.w_in)  # it learned something


@pytest.mark.slow  # as above: inductor, forward and backward graphs
def test_compiled_autograd_step_gives_the_eager_gradients(dataset):
    """float64: a GRU array's loss and Adam step through the compiled cascade step equal eager to 1e-12."""
    array, train_w, _ = _setup(dataset, torch.float64, hp=2, member="gru", member_options={"hidden": 4})
    from hcdrnn.train.loop import stack_streams

    batch, _ = stack_streams(train_w[:2])
    out = []
    for compiled in (False, True):
        a = copy.deepcopy(array)
        opt = torch.optim.Adam([p for p in a.member.parameters()], lr=1e-2)
        for _ in range(2):
            opt.zero_grad(set_to_none=True)
            pred = run_steps(a, batch, teacher=None, compiled=compiled)
            loss = ((pred - batch.target) ** 2).mean()
            loss.backward()
            opt.step()
        out.append((a, float(loss.detach())))
    (a, la), (b, lb) = out
    assert abs(la - lb) < 1e-12
    for (name, p), q in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(q, p, rtol=0, atol=1e-12, msg=name)


@pytest.mark.parametrize("member", ["hcdrnn", "gru"])
@pytest.mark.slow
def test_compile_config_trains_like_eager(dataset, tmp_path, monkeypatch, member):
    """`[train] compile = true` runs the whole loop through the compiled steps (traced here with the
    aot_eager backend: the same graphs, no C++ build); float32 history to rounding."""
    from hcdrnn.optim import array as optim_array
    from hcdrnn.train import resolve_config, run_training

    monkeypatch.setattr(optim_array, "COMPILE_BACKEND", "aot_eager")

    hist = []
    for compiled in (False, True):
        cfg = resolve_config("predictor_array", {"model": {"hp": 2, "member": member, "member_options": {"hidden": 4}},
                                                 "train": {"compile": compiled, "streams": 4}}, {"epochs": 1})
        m = run_training(cfg, dataset, tmp_path / str(compiled), tmp_path / f"tb{compiled}", progress=False)
        hist.append(m)
    for key in ("train_mse", "val_mse", "test_mse", "train_loss"):
        assert hist[1][key] == pytest.approx(hist[0][key], rel=1e-4), key
