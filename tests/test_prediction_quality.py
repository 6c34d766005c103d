"""Does training make the default array a useful predictor? Held-out MSE per step k = 1..H_p against
persistence and a least-squares linear ARX model on the same inputs.

All errors are in normalised pose units (pose residual divided by the training spread
``array.pose_scale``, squared, averaged over the six outputs), on the test split.

* persistence: ŷ(t+k) = y(t);
* ARX: a direct k-step linear model per step, ŷ(t+k) = A_k · [y(t-n_y+1) … y(t), u(t-n_u+1) … u(t+k-1), 1]
  (the lags of all six pose coordinates and all forces, normalised), fitted by least squares on the
  training windows. It sees at least what any network of the array sees (the default array's
  networks see their own pose lags, ``inputs="own"``).
"""

from __future__ import annotations

import pytest
import torch

from hcdrnn.data import GeneratorConfig, generate_dataset
from hcdrnn.models import Windows
from hcdrnn.train import build_from_checkpoint, evaluate, load_checkpoint, resolve_config, run_training, trajectory_windows

EPOCHS = 4


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ds = generate_dataset(None, GeneratorConfig(trajectories=6, duration=4.0, paper_paths=False, seed=1), progress=False)
        out = tmp_path_factory.mktemp("quality")
        # validation = 0: the array fits every training trajectory, as the ARX models below do;
        # output_init = "zero", as the proposed zoo configs (docs/prediction-study.md)
        cfg = resolve_config("predictor_array", {"model": {"output_init": "zero"}, "train": {"validation": 0.0}},
                             {"epochs": EPOCHS})
        run_training(cfg, ds, out / "run", progress=False)
        ckpt = load_checkpoint(out / "run" / "last.pt")
        array = build_from_checkpoint(ckpt)
        train_w = trajectory_windows(ds.split("train"), array)
        test_w = trajectory_windows(ds.split("test"), array)
        model = evaluate(array, test_w).mean(-1)  # (H_p,)
        skip_only = build_from_checkpoint(ckpt)
        with torch.no_grad():
            skip_only.member.w_out.zero_()  # the array's fitted affine (ARX) skip term alone, in cascade
        first = torch.tensor(ckpt["metrics"]["history"][0]["test_mse_table"]).mean(-1)
        return {
            "model": model,
            "after_epoch_1": first,
            "skip_only": evaluate(skip_only, test_w).mean(-1),
            "persistence": persistence_mse(array, test_w),
            "arx_own": arx_mse(array, train_w, test_w, own=True),
            "arx_all": arx_mse(array, train_w, test_w, own=False),
        }
    finally:
        torch.set_num_threads(old)


def _cat(windows: list[Windows]) -> Windows:
    return Windows(*(torch.cat([w[i][0] for w in windows]) for i in range(4)))  # (sum W, …)


def persistence_mse(array, windows: list[Windows]) -> torch.Tensor:
    w = _cat(windows)
    err = (w.target - w.pose_hist[:, -1:, :]) / array.pose_scale  # (W, H_p, n_out)
    return err.square().mean(dim=(0, 2))


def _arx_features(array, w: Windows, k: int, j: int | None) -> torch.Tensor:
    """[y lags (output j's own, or all), u lags up to u(t+k-1), 1], normalised, float64; ``(W, f)``."""
    y = (w.pose_hist - array.pose_mean) / array.pose_scale  # (W, n_y, n_out)
    if j is not None:
        y = y[..., j]
    u = (torch.cat([w.force_hist, w.forces[:, :k]], dim=1) - array.force_mean) / array.force_scale
    x = torch.cat([y.flatten(1), u.flatten(1), torch.ones(y.shape[0], 1)], dim=1)
    return x.double()


def arx_mse(array, train_w: list[Windows], test_w: list[Windows], own: bool) -> torch.Tensor:
    """Direct k-step ARX per step (``own``: one model per output on its own pose lags, as the
    default array's networks; else all pose lags); test MSE per step ``(H_p,)``."""
    tr, te = _cat(train_w), _cat(test_w)
    n_out = array.config.n_outputs
    out = []
    for k in range(array.config.hp):
        target = ((tr.target[:, k] - array.pose_mean) / array.pose_scale).double()  # (W, n_out)
        truth = ((te.target[:, k] - array.pose_mean) / array.pose_scale).double()
        err = []
        for j in range(n_out) if own else [None]:
            cols = slice(None) if j is None else slice(j, j + 1)
            coef = torch.linalg.lstsq(_arx_features(array, tr, k + 1, j), target[:, cols]).solution
            err.append(_arx_features(array, te, k + 1, j) @ coef - truth[:, cols])
        out.append(torch.cat(err, dim=1).square().mean())
    return torch.stack(out).float()


def _report(r) -> str:
    rows = [f"{name:>14}: " + "  ".join(f"k={k + 1}: {float(v):.3e}" for k, v in enumerate(r[name]))
            for name in ("model", "after_epoch_1", "skip_only", "persistence", "arx_own", "arx_all")]
    return "\n".join(rows)


@pytest.mark.slow
def test_trained_array_beats_persistence(results):
    print("\nheld-out MSE per step (normalised pose units)\n" + _report(results))
    assert torch.isfinite(results["model"]).all()
    assert (results["model"] < 0.05 * results["persistence"]).all(), _report(results)


@pytest.mark.slow
def test_training_lowers_held_out_mse(results):
    # The networks start at zero output (output_init="zero"): the array starts at its skip (ARX) term.
    # Measured (seed 1, 4 epochs): the networks move it by < 0.5 % per step, k = 1 up by 0.2 %, k = 3
    # down by 0.1 %. Assert that training does not spoil the skip term and lowers the mean over steps.
    r = results
    assert (r["model"] < 1.01 * r["skip_only"]).all(), _report(r)
    assert r["model"].mean() < r["skip_only"].mean() and r["model"].mean() < r["after_epoch_1"].mean(), _report(r)


@pytest.mark.slow
def test_trained_array_against_linear_arx(results):
    # Measured (seed 1, 4 epochs): the cascade matches the own-lag ARX at k = 1 (its skip term is that
    # least-squares fit) but a direct k-step linear fit beats it at k = 2, 3 (about 1.2x, 1.5x), and
    # the all-lag ARX beats it everywhere (about 2.7-2.9x). Assert what holds, with margin.
    r = results
    assert r["model"][0] < 1.1 * r["arx_own"][0], _report(r)
    assert (r["model"] < 2.0 * r["arx_own"]).all(), _report(r)
    assert (r["model"] < 4.0 * r["arx_all"]).all(), _report(r)
