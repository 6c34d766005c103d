"""The NumPy dead-zone epoch (hcdrnn.optim.array_numpy) against the eager torch epoch, the reference:
the same weights, dead zones and mean |e_p| to rounding."""

from __future__ import annotations

import copy

import pytest
import torch

from hcdrnn.data import GeneratorConfig, generate_dataset
from hcdrnn.errors import ConfigError
from hcdrnn.models import Windows, build_model
from hcdrnn.optim import DeadZone, dead_zone_array_epoch, dead_zone_params
from hcdrnn.train import prepare_array, trajectory_windows
from hcdrnn.train.windows import stack_streams


@pytest.fixture(scope="module")
def dataset():
    return generate_dataset(None, GeneratorConfig(trajectories=6, duration=0.6, paper_paths=False), progress=False)


def _array(dataset, dtype, **model):
    """An array prepared on the dataset (normalisation, skip term) with random non-zero output
    weights, so that every layer's rule and the cascade's feedback take part from the first step."""
    torch.manual_seed(0)
    array = build_model("predictor_array", hp=3, n_y=3, n_u=2, member_options={"hidden": 5}, **model)
    recs = dataset.split("train")
    w = trajectory_windows(recs, array)
    prepare_array(array, recs, w, 1e-6)
    with torch.no_grad():
        array.member.w_out.normal_(0.0, 0.5)
    array = array.to(dtype)
    return array, [Windows(*(x.to(dtype) for x in t)) for t in w]


def _both(array, windows, **kw):
    """Two epochs (the second continues from the first's weights and dead zones) eager and NumPy."""
    out = []
    for numpy in (False, True):
        a = copy.deepcopy(array)
        opt = DeadZone(dead_zone_params(a.member), lr_delta=1e-3, delta_init=0.05)  # zones that move and gate
        errs = [dead_zone_array_epoch(a, opt, windows, numpy=numpy, **kw) for _ in range(2)]
        out.append((a, opt, errs))
    return out


def _assert_same(results, rtol, atol, of_max=0.0):
    """Elementwise ``rtol``/``atol``, plus ``of_max`` times each reference tensor's largest entry."""
    (a, oa, ea), (b, ob, eb) = results
    pairs = [(q, p, name) for (name, p), q in zip(a.named_parameters(), b.parameters())]
    pairs += [(ob.state[q]["delta"], oa.state[p]["delta"], "dead zone")
              for p, q in zip(dead_zone_params(a.member), dead_zone_params(b.member))]
    pairs += [(y, x, "mean |e|") for x, y in zip(ea, eb)]
    for got, ref, name in pairs:
        tol = atol + of_max * float(ref.detach().abs().max())
        torch.testing.assert_close(got, ref, rtol=rtol, atol=tol, msg=name)


CASES = [(member, inputs, tf) for member in ("drnn", "hcdrnn") for inputs in ("all", "own") for tf in (False, True)]


@pytest.mark.parametrize("member,inputs,teacher_forcing", CASES)
def test_numpy_epoch_equals_eager_float64(dataset, member, inputs, teacher_forcing):
    """float64, B = 1 (one trajectory, 50 steps) and B = 3 ragged streams: equal to 1e-10 relative
    (the sums run in another order: ~1e-16 per operation)."""
    array, windows = _array(dataset, torch.float64, member=member, inputs=inputs)
    single = _both(array, windows[0], teacher_forcing=teacher_forcing)
    _assert_same(single, rtol=1e-10, atol=1e-13)
    batch, lengths = stack_streams([Windows(*(x[:, :c] for x in w)) for w, c in zip(windows, [50, 37, 9])])
    _assert_same(_both(array, batch, teacher_forcing=teacher_forcing, lengths=lengths), rtol=1e-10, atol=1e-13)
    a, opt, _ = single[0]
    assert not torch.equal(a.member.w_in, array.member.w_in)  # it learned
    assert (opt.state[a.member.w_ctx]["delta"] > 0.05).all()  # the dead zones grew (the gates opened)


def test_numpy_epoch_equals_eager_float32(dataset):
    """float32 (the training dtype), the control array's layout (all pose lags, HCDRNN), 3 streams of
    60 steps: e_p = (ỹ − ŷ)/σ_r subtracts two O(1) normalised poses whose difference is O(σ_r), so
    the ~6e-8 rounding of either path is ~1e-5 of e_p here (both paths carry it, in different
    places); the weights and zones agree to 1e-4 of each tensor's largest entry (measured: ~2e-5)."""
    array, windows = _array(dataset, torch.float32, member="hcdrnn", inputs="all")
    batch, lengths = stack_streams(windows[:3])
    _assert_same(_both(array, batch, lengths=lengths), rtol=1e-4, atol=0.0, of_max=1e-4)


def test_numpy_epoch_without_skip_absolute_target(dataset):
    """The paper's literal array (no skip term, absolute target: no extrapolation) in float64."""
    array, windows = _array(dataset, torch.float64, member="hcdrnn", inputs="own", skip=False, target="absolute")
    _assert_same(_both(array, windows[1]), rtol=1e-10, atol=1e-13)


def test_numpy_epoch_empty_and_bad_input(dataset):
    array, windows = _array(dataset, torch.float64, member="drnn")
    opt = DeadZone(dead_zone_params(array.member))
    before = array.member.w_in.clone()
    empty = Windows(*(x[:, :0] for x in windows[0]))
    assert torch.equal(dead_zone_array_epoch(array, opt, empty, numpy=True), torch.zeros(array.member.w_in.shape[0],
                                                                                          dtype=torch.float64))
    assert torch.equal(array.member.w_in, before)
    with pytest.raises(ValueError, match="not both"):
        dead_zone_array_epoch(array, opt, windows[0], numpy=True, compiled=True)
    with pytest.raises(ValueError, match="non-increasing"):
        dead_zone_array_epoch(array, opt, windows[0], numpy=True, lengths=[5, 6])
    other = DeadZone(dead_zone_params(build_model("drnn", groups=array.member.w_in.shape[0], n_inputs=array.config.n_inputs)))
    with pytest.raises(ValueError, match="does not hold"):
        dead_zone_array_epoch(array, other, windows[0], numpy=True)
    gru = build_model("predictor_array", hp=3, n_y=3, n_u=2, member="gru")
    with pytest.raises(ConfigError, match="DRNN/HCDRNN"):
        dead_zone_array_epoch(gru, opt, windows[0], numpy=True)


def test_train_config_numpy_dead_zone_trains_like_eager(dataset, tmp_path):
    """`[train] numpy_dead_zone` (default on) and the eager epoch give the same run to float32 rounding."""
    from hcdrnn.train import resolve_config, run_training

    hist = []
    for numpy in (False, True):
        cfg = resolve_config("predictor_array", {"model": {"hp": 2, "member_options": {"hidden": 4}},
                                                 "train": {"numpy_dead_zone": numpy, "streams": 4}}, {"epochs": 1})
        hist.append(run_training(cfg, dataset, tmp_path / str(numpy), tmp_path / f"tb{numpy}", progress=False))
    for key in ("train_mse", "val_mse", "test_mse", "train_loss"):
        assert hist[1][key] == pytest.approx(hist[0][key], rel=1e-4), key


def _ragged(windows, counts):
    """The trajectories cut to ``counts`` steps (ragged lengths, not sorted)."""
    return [Windows(*(x[:, :c] for x in w)) for w, c in zip(windows, counts)]


@pytest.mark.parametrize("member,inputs", [(m, i) for m in ("drnn", "hcdrnn") for i in ("all", "own")])
def test_numpy_predict_equals_torch_float64(dataset, member, inputs):
    """The NumPy forward pass gives run_steps' predictions (B = 3 ragged streams, fresh state) to 1e-12
    relative; with ``lengths`` the steps inside each length are the same and the rest hold the pose mean."""
    from hcdrnn.optim.array_numpy import numpy_predict
    from hcdrnn.train.fast import run_steps

    array, windows = _array(dataset, torch.float64, member=member, inputs=inputs)
    batch, lengths = stack_streams(_ragged(windows, [50, 37, 9]))
    with torch.no_grad():
        ref = run_steps(array.eval(), batch)  # (B, T, H_p, n_out)
    torch.testing.assert_close(numpy_predict(array, batch), ref, rtol=1e-12, atol=1e-12)
    cut = numpy_predict(array, batch, lengths=lengths)
    for b, n in enumerate(lengths):
        torch.testing.assert_close(cut[b, :n], ref[b, :n], rtol=1e-12, atol=1e-12)
        assert torch.equal(cut[b, n:], array.pose_mean.expand_as(cut[b, n:]))


@pytest.mark.parametrize("member,inputs", [("drnn", "own"), ("hcdrnn", "all"), ("hcdrnn", "own")])
@pytest.mark.parametrize("streams", [1, 2])
def test_evaluate_splits_numpy_equals_torch_float32(dataset, member, inputs, streams):
    """float32 (the training dtype): evaluate_splits with ``numpy`` gives the torch pass's MSE tables and
    kept predictions to float32 rounding, over three splits of ragged trajectories (one split empty)."""
    from hcdrnn.train.fast import evaluate_splits

    array, windows = _array(dataset, torch.float32, member=member, inputs=inputs)
    traj = _ragged((windows * 2)[:6], [44, 60, 13, 60, 27, 51])
    splits = (traj[:3], traj[3:], [])
    keep = [(0, 0), (1, 2)]
    ref_tables, ref_kept = evaluate_splits(array, splits, streams, keep=keep)
    tables, kept = evaluate_splits(array, splits, streams, keep=keep, numpy=True)
    assert tables[2] is None and ref_tables[2] is None
    for got, ref in zip(tables[:2] + kept, ref_tables[:2] + ref_kept):
        assert got.shape == ref.shape
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-7)


def test_numpy_predict_other_members(dataset):
    """A GRU member has no NumPy pass: numpy_predict refuses it, evaluate_splits falls back to torch."""
    from hcdrnn.optim.array_numpy import numpy_predict
    from hcdrnn.train.fast import evaluate_splits

    _, windows = _array(dataset, torch.float32, member="drnn")
    gru = build_model("predictor_array", hp=3, n_y=3, n_u=2, member="gru")
    with pytest.raises(ConfigError, match="DRNN/HCDRNN"):
        numpy_predict(gru, windows[0])
    splits = (windows[:2], windows[2:3])
    ref, _ = evaluate_splits(gru, splits)
    got, _ = evaluate_splits(gru, splits, numpy=True)
    assert all(torch.equal(a, b) for a, b in zip(got, ref))
