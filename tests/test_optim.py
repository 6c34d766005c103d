"""Tests of hcdrnn.optim: the dead-zone kernel and optimizer, the chaos annealer, learning."""

from __future__ import annotations

import io
import math

import pytest
import torch

from hcdrnn.errors import ConfigError
from hcdrnn.models import PredictorArray, Windows, build_model, make_windows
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

RATES = dict(lr_out=0.1, lr_in=0.1, lr_ctx=0.1, lr_delta=0.01)


# ------------------------------------------------------------------------------ the kernel
def two_neuron_case():
    """G = 1 network, n = 2 neurons, m = 2 inputs, v = 1, B = 1 sample."""
    weights = DeadZoneWeights(torch.zeros(1, 2, 2), torch.zeros(1, 2, 1), torch.tensor([[1.0, 0.5]]))
    deltas = DeadZoneDeltas(torch.full((1,), 1e-4), torch.full((1,), 1e-4), torch.full((1, 2), 1e-4))
    trace = DeadZoneTrace(
        error=torch.tensor([[0.5]]),
        x=torch.tensor([[[1.0, 2.0]]]),
        gamma=torch.tensor([[[0.6, 0.8]]]),
        context=torch.tensor([[[[1.0], [0.5]]]]),
    )
    return weights, deltas, trace


def test_kernel_two_neuron_example_by_hand():
    weights, deltas, trace = two_neuron_case()
    new_w, new_d = dead_zone_update(weights, deltas, trace, **RATES)
    # F' = 1 - γ² = [0.64, 0.36]; F'_min = 0.36; φ = W^o ∘ F' = [0.64, 0.18]; e = 0.5
    # output: ‖γ‖² = 1, den 2: ΔW^o = 2·0.1·0.5·γ/2 = 0.05·γ; ΔΔ^o = 2·0.01·0.5/2 = 0.005
    torch.testing.assert_close(new_w.w_out, torch.tensor([[1.0 + 0.03, 0.5 + 0.04]]))
    torch.testing.assert_close(new_d.out, torch.tensor([1e-4 + 0.005]))
    # hidden: ‖φ‖² = 0.4096 + 0.0324 = 0.442, ‖X‖² = 5, den 1 + 2.21 = 3.21
    # ΔW^I = 2·0.1·0.36·0.5/3.21 · φ Xᵀ = (0.036/3.21)·[[0.64, 1.28], [0.18, 0.36]]
    torch.testing.assert_close(new_w.w_in, 0.036 / 3.21 * torch.tensor([[[0.64, 1.28], [0.18, 0.36]]]))
    torch.testing.assert_close(new_d.inp, torch.tensor([1e-4 + 2 * 0.01 * 0.36 * 0.5 / 3.21]))
    # context: den_1 = 1 + 0.64²·1² = 1.4096, den_2 = 1 + 0.18²·0.5² = 1.0081
    # ΔW^D_1 = 2·0.1·0.36·0.5·0.64·1.0/1.4096, ΔW^D_2 = 2·0.1·0.36·0.5·0.18·0.5/1.0081
    torch.testing.assert_close(new_w.w_ctx, torch.tensor([[[0.02304 / 1.4096], [0.00324 / 1.0081]]]))
    torch.testing.assert_close(new_d.ctx, 1e-4 + torch.tensor([[0.0036 / 1.4096, 0.0036 / 1.0081]]))


def test_kernel_gates_each_layer_on_its_own_dead_zone():
    weights, deltas, trace = two_neuron_case()
    closed = DeadZoneDeltas(torch.tensor([0.5]), torch.tensor([1e-4]), torch.tensor([[1e-4, 0.7]]))  # |e| = 0.5
    new_w, new_d = dead_zone_update(weights, closed, trace, **RATES)
    assert torch.equal(new_w.w_out, weights.w_out) and torch.equal(new_d.out, closed.out)  # |e| ≤ Δ^o
    assert not torch.equal(new_w.w_in, weights.w_in) and new_d.inp > closed.inp
    assert new_w.w_ctx[0, 0, 0] != 0 and new_w.w_ctx[0, 1, 0] == 0  # Δ^D is per neuron
    assert new_d.ctx[0, 0] > 1e-4 and new_d.ctx[0, 1] == 0.7
    shut = DeadZoneDeltas(torch.tensor([0.6]), torch.tensor([0.6]), torch.full((1, 2), 0.6))
    new_w, new_d = dead_zone_update(weights, shut, trace, **RATES)
    assert all(torch.equal(a, b) for a, b in zip(new_w, weights))
    assert all(torch.equal(a, b) for a, b in zip(new_d, shut))


def test_kernel_never_divides_by_zero():
    weights = DeadZoneWeights(torch.zeros(2, 3, 4), torch.zeros(2, 3, 2), torch.zeros(2, 3))
    deltas = DeadZoneDeltas(torch.zeros(2), torch.zeros(2), torch.zeros(2, 3))
    zeros = DeadZoneTrace(torch.zeros(5, 2), torch.zeros(5, 2, 4), torch.zeros(5, 2, 3), torch.zeros(5, 2, 3, 2))
    new_w, new_d = dead_zone_update(weights, deltas, zeros, **RATES)
    assert all(torch.equal(a, b) for a, b in zip(new_w, weights))  # e = 0 changes nothing
    saturated = zeros._replace(error=torch.ones(5, 2), gamma=torch.ones(5, 2, 3))  # F' = 0: F'_min floored
    new_w, new_d = dead_zone_update(weights._replace(w_out=torch.ones(2, 3)), deltas, saturated, **RATES)
    assert all(torch.isfinite(t).all() for t in (*new_w, *new_d))


def test_kernel_batch_is_the_mean_of_per_sample_updates():
    g = torch.Generator().manual_seed(0)
    weights = DeadZoneWeights(*(torch.randn(*shape, generator=g) for shape in ((3, 4, 5), (3, 4, 2), (3, 4))))
    deltas = DeadZoneDeltas(torch.full((3,), 0.3), torch.full((3,), 0.3), torch.full((3, 4), 0.3))
    trace = DeadZoneTrace(
        torch.randn(2, 3, generator=g), torch.randn(2, 3, 5, generator=g),
        torch.rand(2, 3, 4, generator=g) * 2 - 1, torch.rand(2, 3, 4, 2, generator=g) * 2 - 1,
    )
    def update(tr: DeadZoneTrace) -> list[torch.Tensor]:
        new_w, new_d = dead_zone_update(weights, deltas, tr, **RATES)
        return [*new_w, *new_d]

    samples = [DeadZoneTrace(*(t[b : b + 1] for t in trace)) for b in range(2)]
    for got, first, second in zip(update(trace), *map(update, samples)):
        torch.testing.assert_close(got, (first + second) / 2)


# --------------------------------------------------------------------------- the optimizer
def drnn_run(model, opt, xs, ys, state):
    """Online dead-zone steps of a DRNN stack over the time axis of xs (B, T, G, m), ys (B, T, G)."""
    for t in range(xs.shape[1]):
        y_hat, new = model.step(xs[:, t], state)
        opt.step(trace=DeadZoneTrace.from_step(ys[:, t] - y_hat, xs[:, t], state, new))
        state = new
    return state


def test_optimizer_validates_hyperparameters_and_params():
    model = build_model("drnn", groups=2, n_inputs=3)
    params = dead_zone_params(model)
    for bad in (dict(lr_out=-0.1), dict(lr_delta=float("nan")), dict(delta_init=-1e-4)):
        with pytest.raises(ValueError):
            DeadZone(params, **bad)
    with pytest.raises(ValueError, match=r"\[W\^I, W\^D, W\^o\]"):
        DeadZone(params[:2])
    with pytest.raises(ValueError, match="expects"):
        DeadZone([params[0], params[2], params[1]])
    with pytest.raises(ConfigError):
        dead_zone_params(build_model("gru"))
    with pytest.raises(ConfigError, match="bias"):
        dead_zone_params(build_model("drnn", bias=True))
    opt = DeadZone(params)
    assert opt.defaults == dict(lr_out=0.01, lr_in=0.01, lr_ctx=0.01, lr_delta=1e-6, delta_init=1e-4)
    with pytest.raises(ValueError, match="exactly one"):
        opt.step()


def test_optimizer_step_is_the_kernel_and_creates_state_on_first_use():
    torch.manual_seed(0)
    model = build_model("hcdrnn", groups=2, n_inputs=3, hidden=4)
    opt = DeadZone(dead_zone_params(model), **RATES)
    assert len(opt.state) == 0
    x, state = torch.randn(5, 2, 3), model.initial_state((5,))
    y_hat, new = model.step(x, state)
    trace = DeadZoneTrace.from_step(torch.randn(5, 2), x, state, new)
    start = DeadZoneDeltas(torch.full((2,), 1e-4), torch.full((2,), 1e-4), torch.full((2, 4), 1e-4))
    weights = DeadZoneWeights(model.w_in, model.w_ctx, model.w_out)
    expected_w, expected_d = dead_zone_update(weights, start, trace, **RATES)
    loss = opt.step(closure=lambda: trace)
    torch.testing.assert_close(loss, 0.5 * trace.error.square().mean())
    for p, want in zip((model.w_in, model.w_ctx, model.w_out), expected_w):
        torch.testing.assert_close(p.detach(), want)
    for p, want in zip((model.w_out, model.w_in, model.w_ctx), expected_d):
        torch.testing.assert_close(opt.state[p]["delta"], want)


def test_optimizer_state_dict_keeps_runs_in_lockstep():
    g = torch.Generator().manual_seed(1)
    xs, ys = torch.randn(4, 10, 2, 3, generator=g), torch.randn(4, 10, 2, generator=g)
    torch.manual_seed(2)
    model_a = build_model("hcdrnn", groups=2, n_inputs=3, hidden=4)
    opt_a = DeadZone(dead_zone_params(model_a), **RATES)
    state = drnn_run(model_a, opt_a, xs[:, :5], ys[:, :5], model_a.initial_state((4,)))
    buffer = io.BytesIO()
    torch.save({"model": model_a.state_dict(), "optimizer": opt_a.state_dict()}, buffer)
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    torch.manual_seed(3)
    model_b = build_model("hcdrnn", groups=2, n_inputs=3, hidden=4)
    opt_b = DeadZone(dead_zone_params(model_b))  # default rates: restored from the state dict
    model_b.load_state_dict(saved["model"])
    opt_b.load_state_dict(saved["optimizer"])
    assert opt_b.param_groups[0]["lr_out"] == 0.1
    state_a = drnn_run(model_a, opt_a, xs[:, 5:], ys[:, 5:], state)
    state_b = drnn_run(model_b, opt_b, xs[:, 5:], ys[:, 5:], type(state)(*(t.clone() for t in state)))
    for a, b in zip(dead_zone_params(model_a), dead_zone_params(model_b)):
        assert torch.equal(a, b)
        assert torch.equal(opt_a.state[a]["delta"], opt_b.state[b]["delta"])
    assert all(torch.equal(a, b) for a, b in zip(state_a, state_b))
    assert opt_a.state[model_a.w_out]["delta"].gt(1e-4).all()  # the zones did grow


# ---------------------------------------------------------------------------- the annealer
def test_annealer_follows_eq_3():
    model = build_model("hcdrnn", groups=3)
    model.chaos.zero_()
    annealer = ChaosAnnealer(model)
    assert torch.all(model.chaos == 4.0)  # a starts at μ_max
    assert torch.all(annealer.step(0.5) == 4.0)  # ē(0) = 0.5, β = 0
    torch.testing.assert_close(annealer.step(0.25), torch.full((3,), 4.0 * math.exp(-0.5 / 0.07)))  # β = 0.5
    assert torch.all(annealer.step(0.9) == 4.0)  # error above ē(0): β clipped to 0
    assert torch.all(annealer.step(0.01) == 0.0) and torch.all(model.chaos == 0.0)  # ē ≤ ε
    per_network = ChaosAnnealer(model, mu_0=1.0)
    per_network.step(torch.tensor([0.5, 0.5, 0.5]))
    a = per_network.step(torch.tensor([0.5, 0.15, 0.005]))  # β = 0, 0.7, -
    torch.testing.assert_close(a, torch.tensor([4.0, 1.0 + 3.0 * math.exp(-0.7 / 0.07), 0.0]))
    torch.testing.assert_close(model.chaos, a)


def test_annealer_budget_reaches_the_end_state_on_an_error_floor():
    # an error that never falls (a floor): eq. (3) alone keeps a = μ_max; with a budget of 4 steps,
    # β = k/4 after step k, and a = 0 exactly at the end of the budget
    model = build_model("hcdrnn", groups=2)
    plain = ChaosAnnealer(model)
    assert all(torch.all(plain.step(0.3) == 4.0) for _ in range(6))
    budget = ChaosAnnealer(model)
    for k in range(1, 4):
        torch.testing.assert_close(budget.step(0.3, progress=k / 4), torch.full((2,), 4.0 * math.exp(-(k / 4) / 0.07)))
    assert torch.all(budget.step(0.3, progress=1.0) == 0.0) and torch.all(model.chaos == 0.0)
    assert torch.all(budget.step(0.3, progress=1.5) == 0.0)  # stays at the end state
    # a fast-falling error anneals faster than the budget: β = max(1 − ē/ē(0), progress)
    fast = ChaosAnnealer(model)
    fast.step(0.4, progress=0.1)
    torch.testing.assert_close(fast.step(0.2, progress=0.2), torch.full((2,), 4.0 * math.exp(-0.5 / 0.07)))
    with pytest.raises(ValueError, match="progress"):
        fast.step(0.2, progress=-1.0)


def test_training_with_anneal_epochs_ends_with_a_zero(tmp_path):
    from hcdrnn.data import GeneratorConfig, generate_dataset
    from hcdrnn.train import load_checkpoint, resolve_config, run_training

    ds = generate_dataset(None, GeneratorConfig(trajectories=3, duration=0.4, paper_paths=False), progress=False)
    cfg = resolve_config("predictor_array", {"model": {"hp": 1}, "train": {"anneal_epochs": 2}}, {"epochs": 3})
    run_training(cfg, ds, tmp_path, progress=False)
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert [h["a"] for h in ckpt["metrics"]["history"]][1:] == [0.0, 0.0]
    assert torch.all(ckpt["state_dict"]["member.chaos"] == 0.0)


def test_annealer_state_dict_round_trip():
    model = build_model("predictor_array", member="hcdrnn")
    annealer = ChaosAnnealer(model, t_a=0.1)
    annealer.step(torch.linspace(0.2, 0.4, 18))
    annealer.step(torch.linspace(0.1, 0.3, 18))
    twin = build_model("predictor_array", member="hcdrnn")
    restored = ChaosAnnealer(twin)
    restored.load_state_dict(annealer.state_dict())
    assert torch.equal(twin.member.chaos, model.member.chaos) and restored.t_a == 0.1
    assert torch.equal(restored.step(0.15), annealer.step(0.15))


def test_annealer_validates():
    with pytest.raises(ConfigError, match="no chaos buffer"):
        ChaosAnnealer(build_model("predictor_array", member="drnn"))
    for bad in (dict(t_a=0.0), dict(mu_0=5.0), dict(eps=-1.0), dict(mu_max=float("inf"))):
        with pytest.raises(ValueError):
            ChaosAnnealer(build_model("hcdrnn"), **bad)


# ------------------------------------------------------------------------------- learning
def plant(n_traj: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A damped oscillator with a hardening spring and a saturating actuator, explicit Euler at
    dt = 0.01, driven by white-noise forces (zero-order hold)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(n_traj, n, 1, generator=g)
    x, v, ys = torch.zeros(n_traj, 1), torch.zeros(n_traj, 1), []
    for t in range(n):
        ys.append(x)
        v = v + 0.01 * (-4.0 * v - 50.0 * x - 20.0 * x**3 + 40.0 * torch.tanh(u[:, t]))
        x = x + 0.01 * v
    return torch.stack(ys, 1), u


def plant_windows(pose: torch.Tensor, forces: torch.Tensor, hp: int = 2) -> Windows:
    """(B, T, …) windows, one stream per trajectory."""
    per_traj = [make_windows(p, f, n_u=3, n_y=2, hp=hp) for p, f in zip(pose, forces)]
    return Windows(*(torch.stack(field) for field in zip(*per_traj)))


def step_mse(array: PredictorArray, windows: Windows) -> torch.Tensor:
    """(H_p,) mean squared network error per prediction step."""
    with torch.no_grad():
        pred, _ = array(windows.pose_hist, windows.force_hist, windows.forces)
    return ((windows.target - pred) / array.pose_scale / array.target_scale).square().mean(dim=(0, 1, 3))


@pytest.fixture(scope="module")
def plant_data():
    train, test = plant(8, 300, seed=0), plant(4, 300, seed=1)
    return list(zip(*train)), plant_windows(*train), plant_windows(*test)


def small_plant_array(member: str, **cfg) -> PredictorArray:
    return build_model("predictor_array", member=member, n_outputs=1, n_forces=1, hp=2, skip=False, **cfg)


def extrapolation_mse(trajectories, windows: Windows) -> torch.Tensor:
    """step_mse of the constant-velocity extrapolation alone (a network that outputs 0)."""
    array = small_plant_array("mlp")
    array.fit_normalization(trajectories)
    with torch.no_grad():
        array.member.w_out.zero_()
        array.member.b_out.zero_()
    return step_mse(array, windows)


@pytest.mark.parametrize(("member", "epochs", "factor"), [("drnn", 3, 0.15), ("hcdrnn", 4, 0.3)])
def test_dead_zone_training_lowers_held_out_error(plant_data, member, epochs, factor):
    trajectories, train, test = plant_data
    torch.manual_seed(0)
    array = small_plant_array(member)
    array.fit_normalization(trajectories)
    before = step_mse(array, test)
    opt = DeadZone(dead_zone_params(array.member), lr_out=0.1, lr_in=0.1, lr_ctx=0.1)
    annealer = ChaosAnnealer(array) if member == "hcdrnn" else None
    for _ in range(epochs):
        error = dead_zone_array_epoch(array, opt, train)
        if annealer is not None:
            annealer.step(error)
    after = step_mse(array, test)
    assert torch.all(after < factor * before), (before, after)
    assert torch.all(after < 0.3 * extrapolation_mse(trajectories, test)), after  # beats extrapolation 3×
    if annealer is not None:
        assert torch.all(array.member.chaos < 0.1)  # a annealed away as the error fell


@pytest.mark.parametrize("member", ["mlp", "gru"])
def test_adam_trains_the_baselines(plant_data, member):
    trajectories, train, test = plant_data
    torch.manual_seed(0)
    array = small_plant_array(member, member_options={"hidden": 16})
    array.fit_normalization(trajectories)
    before = step_mse(array, test)
    chunks = Windows(*(w[:, :290].reshape(8 * 29, 10, *w.shape[2:]) for w in train))  # streams of 10 windows
    opt = torch.optim.Adam(array.parameters(), lr=1e-2)
    for _ in range(60):
        pred, _ = array(chunks.pose_hist, chunks.force_hist, chunks.forces)
        loss = ((chunks.target - pred) / array.pose_scale / array.target_scale).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = step_mse(array, test)
    assert torch.all(after < 0.2 * before), (before, after)
