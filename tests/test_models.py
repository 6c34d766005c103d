"""Tests of hcdrnn.models: the registry, the network stacks and the predictor array."""

from __future__ import annotations

import io
import math

import pytest
import torch

from hcdrnn.errors import ConfigError
from hcdrnn.models import (
    DRNN,
    HCDRNN,
    PredictorArray,
    Windows,
    build_model,
    get_model_config_class,
    get_model_defaults,
    list_models,
    make_windows,
    register_model,
)
from hcdrnn.models.drnn import DRNNConfig

NETWORKS = list_models(kind="network")
G, M, B, T = 3, 5, 2, 6  # groups, inputs, batch, time steps of the small stacks under test


def small(name: str, **cfg) -> torch.nn.Module:
    return build_model(name, groups=G, n_inputs=M, hidden=4, **cfg)


def small_array(member: str, **cfg) -> PredictorArray:
    return build_model("predictor_array", member=member, member_options={"hidden": 4}, **cfg)


def array_inputs(batch: int = B, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    pose_hist, force_hist = torch.randn(batch, 2, 6, generator=g), torch.randn(batch, 2, 6, generator=g)
    return pose_hist, force_hist, torch.randn(batch, 3, 6, generator=g)


def leaves(tree) -> list[torch.Tensor]:
    """The tensors of a nested tuple (outputs and states)."""
    return [tree] if isinstance(tree, torch.Tensor) else [t for item in tree for t in leaves(item)]


def outputs_equal(a, b) -> bool:
    la, lb = leaves(a), leaves(b)
    return len(la) == len(lb) and all(torch.equal(x, y) for x, y in zip(la, lb))


# ------------------------------------------------------------------------------------ registry
def test_registry_lists_models_by_kind():
    assert {"hcdrnn", "hcdrnn_paper", "drnn", "drnn_paper", "mlp", "gru"} <= set(NETWORKS)
    assert list_models(kind="array") == ["predictor_array", "predictor_array_paper"]
    assert list_models() == sorted(NETWORKS + list_models(kind="array"))


def test_registry_refuses_duplicates_and_unknown_names_and_keys():
    with pytest.raises(ConfigError, match="already registered"):
        register_model("drnn")(DRNN)
    with pytest.raises(ConfigError, match="'hcdrnn_paper'"):  # the message lists the valid names
        build_model("hcdrnn_papr")
    with pytest.raises(ConfigError, match=r"\['hiden', 'width'\]"):
        build_model("hcdrnn", hiden=3, width=2)


@pytest.mark.parametrize(
    ("name", "cfg", "match"),
    [
        ("hcdrnn", {"hidden": 3.0}, "must be int"),
        ("hcdrnn", {"hidden": True}, "must be int"),
        ("hcdrnn", {"zeta": "4"}, "must be a float"),
        ("hcdrnn", {"bias": 1}, "must be bool"),
        ("hcdrnn", {"hidden": 0}, ">= 1"),
        ("hcdrnn", {"zeta": 4.5}, r"\(0, 4\]"),
        ("hcdrnn", {"z_low": 0.5, "z_high": 0.4}, "z_low < z_high"),
        ("predictor_array", {"inputs": "both"}, "one of"),
        ("predictor_array", {"member": "predictor_array"}, "member must be one of"),
        ("predictor_array", {"member_options": {"groups": 2}}, "may not set"),
        ("predictor_array", {"extrapolation": "acceleration"}, "needs n_y >= 3"),
    ],
)
def test_config_values_are_checked(name, cfg, match):
    with pytest.raises(ConfigError, match=match):
        build_model(name, **cfg)


def test_configs_convert_int_to_float_and_round_trip():
    model = build_model("hcdrnn", zeta=3)
    assert model.config.zeta == 3.0 and isinstance(model.config.zeta, float)
    assert get_model_config_class("hcdrnn")(**model.config.to_dict()) == model.config
    array = build_model("predictor_array_paper")
    rebuilt = build_model("predictor_array", **array.config.to_dict())
    assert rebuilt.config == array.config


def test_paper_presets():
    assert get_model_defaults("hcdrnn_paper")["hidden"] == 7
    array = build_model("predictor_array_paper")
    assert isinstance(array.member, HCDRNN)
    assert array.member.w_in.shape == (18, 7, 20)  # H_p·6 networks, n = 7, m = 6·n_u + n_y = 20
    assert array.member.w_ctx.shape == (18, 7, 2)
    assert array.skip_weight is None and array.config.target == "absolute"
    assert build_model("predictor_array", inputs="all").member.w_in.shape[-1] == 6 * 3 + 6 * 2


# ------------------------------------------------------------------- every network model
@pytest.mark.parametrize("name", NETWORKS)
def test_network_shapes_and_finite(name):
    torch.manual_seed(0)
    model = small(name)
    y, state = model(torch.randn(B, T, G, M))
    assert y.shape == (B, T, G) and torch.isfinite(y).all()
    y1, state1 = model.step(torch.randn(4, 7, G, M), model.initial_state((4, 7)))  # any batch shape
    assert y1.shape == (4, 7, G)
    for leaf in leaves(state1):
        assert leaf.shape[:3] == (4, 7, G)


@pytest.mark.parametrize("name", NETWORKS)
def test_step_api_matches_sequence_api(name):
    torch.manual_seed(1)
    model = small(name)
    x = torch.randn(B, T, G, M)
    y_seq, final = model(x)
    state = model.initial_state((B,))
    for t in range(T):
        y, state = model.step(x[:, t], state)
        torch.testing.assert_close(y, y_seq[:, t])
    for a, b in zip(leaves(state), leaves(final)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("name", NETWORKS)
def test_group_slices_run_like_the_whole_stack(name):
    torch.manual_seed(2)
    model = small(name)
    x = torch.randn(B, T, G, M)
    y_all, _ = model(x)
    y_part, _ = model(x[..., 1:3, :], groups=slice(1, 3))
    torch.testing.assert_close(y_part, y_all[..., 1:3])


@pytest.mark.parametrize("name", NETWORKS)
def test_state_dict_round_trip_and_fixed_seed(name):
    x = torch.randn(B, T, G, M)
    torch.manual_seed(3)
    model = small(name)
    torch.manual_seed(3)
    twin = small(name)
    assert outputs_equal(model(x), twin(x))  # same seed, same model
    torch.manual_seed(4)
    other = small(name)
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    buffer.seek(0)
    other.load_state_dict(torch.load(buffer, weights_only=True))
    assert outputs_equal(model(x), other(x))


@pytest.mark.parametrize("name", NETWORKS)
def test_sequence_is_causal(name):
    torch.manual_seed(5)
    model = small(name)
    x = torch.randn(1, T, G, M)
    jac = torch.autograd.functional.jacobian(lambda x: model(x)[0], x)  # (1, T, G, 1, T, G, M)
    per_time = jac.abs().sum(dim=(0, 2, 3, 5, 6))  # (T_out, T_in)
    assert torch.all(per_time.triu(diagonal=1) == 0)
    assert torch.all(per_time.diagonal() > 0)
    cross = jac.abs().sum(dim=(0, 1, 3, 4, 6))  # (G_out, G_in): the stacked networks are independent
    assert torch.all(cross[~torch.eye(G, dtype=torch.bool)] == 0)


# ---------------------------------------------------------------------------- DRNN / HCDRNN
def test_hcdrnn_with_zero_chaos_equals_drnn():
    torch.manual_seed(6)
    hc = small("hcdrnn")
    dr = small("drnn")
    dr.load_state_dict({k: v for k, v in hc.state_dict().items() if k not in ("chaos", "z0")})
    x = torch.randn(B, T, G, M)
    assert not torch.allclose(hc(x)[0], dr(x)[0])  # a = 4 at construction
    hc.chaos.zero_()
    torch.testing.assert_close(hc(x)[0], dr(x)[0], rtol=0, atol=0)


def test_hcdrnn_forward_known_answer():
    """One network, one neuron, one input, context depth 2, computed by hand."""
    model = build_model("hcdrnn", groups=1, n_inputs=1, hidden=1, context=2, bias=True).double()
    with torch.no_grad():
        model.w_in.fill_(0.5)
        model.w_ctx.copy_(torch.tensor([[[0.3, -0.2]]]))
        model.w_out.fill_(2.0)
        model.b_hidden.fill_(0.1)
        model.b_out.fill_(-0.5)
        model.chaos.fill_(0.5)
        model.z0.fill_(0.2)
    x = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64).view(1, 3, 1, 1)
    y, state = model(x)
    # t=0: Z=0.2, context 0: S = 0.5·1 + 0.1 = 0.6
    g0 = math.tanh(0.6)
    # t=1: Z=4·0.2·0.8=0.64: S = 0.5·(-2) + 0.1 + (0.3 - 0.5·0.64)·γ0 + (-0.2 - 0.32)·0
    g1 = math.tanh(-0.9 + (0.3 - 0.32) * g0)
    # t=2: Z=4·0.64·0.36=0.9216: S = 0.25 + 0.1 + (0.3 - 0.4608)·γ1 + (-0.2 - 0.4608)·γ0
    g2 = math.tanh(0.35 + (0.3 - 0.4608) * g1 + (-0.2 - 0.4608) * g0)
    expected = torch.tensor([2 * g0 - 0.5, 2 * g1 - 0.5, 2 * g2 - 0.5], dtype=torch.float64)
    torch.testing.assert_close(y.flatten(), expected)
    torch.testing.assert_close(state.context.flatten(), torch.tensor([g2, g1], dtype=torch.float64))
    torch.testing.assert_close(state.z.flatten(), torch.tensor([4 * 0.9216 * 0.0784], dtype=torch.float64))


def test_logistic_map_matches_closed_form():
    """For ζ = 4, Z(t) = sin²(2^t θ) with Z(0) = sin²θ."""
    theta = torch.tensor([0.3, 0.7, 1.1, 2.9], dtype=torch.float64)
    model = build_model("hcdrnn", groups=1, n_inputs=1, hidden=4).double()
    model.z0.copy_(torch.sin(theta).square().unsqueeze(0))
    state = model.initial_state()
    for t in range(1, 21):
        _, state = model.step(torch.zeros(1, 1, dtype=torch.float64), state)
        torch.testing.assert_close(state.z[0], torch.sin(2.0**t * theta).square(), rtol=0, atol=1e-8)


def test_z0_is_drawn_in_range_and_part_of_the_state_dict():
    model = build_model("hcdrnn", groups=18, hidden=7)
    assert model.z0.min() >= 0.01 and model.z0.max() <= 0.99
    assert {"chaos", "z0"} <= set(model.state_dict())
    assert isinstance(model, DRNN) and isinstance(model.config, DRNNConfig)


# --------------------------------------------------------------------------------- windows
def test_make_windows_indices():
    n = 10
    pose = torch.arange(n, dtype=torch.float64).unsqueeze(-1).repeat(1, 6)  # y[t] = t
    forces = 100 + pose  # u[t] = 100 + t
    w = make_windows(pose, forces, n_u=3, n_y=2, hp=3)
    assert w.pose_hist.shape == (5, 2, 6)  # W = 10 - 3 - 2 windows, t = 2 … 6
    assert w.pose_hist[0, :, 0].tolist() == [1, 2]  # y(t-1), y(t) at t = 2
    assert w.force_hist[0, :, 0].tolist() == [100, 101]  # u(t-2), u(t-1)
    assert w.forces[0, :, 0].tolist() == [102, 103, 104]  # u(t) … u(t+2)
    assert w.target[-1, :, 0].tolist() == [7, 8, 9]  # y(t+1) … y(t+3) at t = 6
    with pytest.raises(ConfigError, match="too short"):
        make_windows(pose[:5], forces[:5], n_u=3, n_y=2, hp=3)


# --------------------------------------------------------------------------- predictor array
def selector_array(**cfg) -> PredictorArray:
    """An array whose member outputs 0 (MLP with zero read-out), so a one-hot skip picks an input."""
    array = build_model("predictor_array", member="mlp", **cfg)
    with torch.no_grad():
        array.member.w_out.zero_()
        array.member.b_out.zero_()
    return array


def select(array: PredictorArray, column: int) -> None:
    with torch.no_grad():
        array.skip_weight.zero_()
        array.skip_weight[:, column] = 1.0


def test_cascade_inputs_known_answer():
    pose_hist = torch.tensor([[[10.0] * 6, [20.0] * 6]]) + torch.arange(6.0)  # y(t-1), y(t); coord j adds j
    force_hist = torch.tensor([[[1.0] * 6, [2.0] * 6]])  # u(t-2), u(t-1)
    forces = torch.tensor([[[3.0] * 6, [4.0] * 6, [5.0] * 6]]) + 0.1 * torch.arange(6.0)  # u(t) … u(t+2)
    array = selector_array(target="absolute")
    # own inputs: [F1(t+k-1), F1(t+k-2), F1(t+k-3), …, F6(…), y_j(t+k-1), y_j(t+k-2)]
    select(array, 0)  # ŷ_j(t+k) = u_1(t+k-1)
    torch.testing.assert_close(array.step(pose_hist, force_hist, forces)[0], forces[..., :1].expand(1, 3, 6))
    select(array, 3 * 5 + 2)  # ŷ_j(t+k) = u_6(t+k-3): u_6(t-2), u_6(t-1), u_6(t)
    expected = torch.tensor([1.0, 2.0, 3.5]).view(1, 3, 1).expand(1, 3, 6)
    torch.testing.assert_close(array.step(pose_hist, force_hist, forces)[0], expected)
    select(array, 18)  # ŷ_j(t+k) = ỹ_j(t+k-1): persistence through the cascade
    torch.testing.assert_close(array.step(pose_hist, force_hist, forces)[0], pose_hist[:, 1:].expand(1, 3, 6))
    select(array, 19)  # ŷ(t+1) = y(t-1), ŷ(t+2) = y(t), ŷ(t+3) = ŷ(t+1)
    expected = pose_hist[:, [0, 1, 0]]
    torch.testing.assert_close(array.step(pose_hist, force_hist, forces)[0], expected)
    teacher = torch.full((1, 3, 6), 7.0)
    select(array, 18)  # with teacher forcing level k sees the true y(t+k-1)
    out = array.step(pose_hist, force_hist, forces, teacher=teacher)[0]
    torch.testing.assert_close(out, torch.stack([pose_hist[:, 1], teacher[:, 0], teacher[:, 1]], 1))
    coupled = selector_array(target="absolute", inputs="all")
    select(coupled, 18 + 2 * 1)  # "all": [forces, y_1 lags, y_2 lags, …]; pick y_2(t+k-1) for every j
    out = coupled.step(pose_hist, force_hist, forces)[0]
    torch.testing.assert_close(out, pose_hist[:, 1:, 1:2].expand(1, 3, 6))


@pytest.mark.parametrize(("extrapolation", "n_y"), [("hold", 2), ("velocity", 2), ("acceleration", 3)])
def test_increment_target_extrapolates(extrapolation, n_y):
    """With a zero network the prediction is the extrapolating polynomial, continued by the cascade."""
    array = selector_array(extrapolation=extrapolation, n_y=n_y, skip=False)
    poly = {
        "hold": lambda s: torch.ones_like(s),
        "velocity": lambda s: 1.0 + 0.5 * s,
        "acceleration": lambda s: 1.0 + 0.5 * s + 0.25 * s**2,
    }[extrapolation]
    pose_hist = poly(torch.arange(1.0 - n_y, 1.0)).view(1, n_y, 1).expand(1, n_y, 6)  # y(t) last
    _, force_hist, forces = array_inputs(1)
    out = array.step(pose_hist, force_hist, forces)[0]
    torch.testing.assert_close(out, poly(torch.arange(1.0, 4.0)).view(1, 3, 1).expand(1, 3, 6))


def test_normalisation_and_skip_fit_recover_a_linear_system():
    """On an exactly linear plant the fitted ARX skip term predicts all three steps."""
    pose, forces = linear_plant(4, 200, seed=0)
    array = selector_array(n_outputs=2, n_forces=2)
    trajectories = list(zip(pose, forces))
    array.fit_normalization(trajectories)
    torch.testing.assert_close(array.pose_mean, pose.flatten(0, 1).mean(0))
    torch.testing.assert_close(array.force_scale, forces.flatten(0, 1).std(0))
    windows = [make_windows(p, f, 3, 2, 3) for p, f in trajectories]
    array.fit_skip(Windows(*(torch.cat(x) for x in zip(*windows))))
    w = windows[0]
    pred, _ = array.step(w.pose_hist, w.force_hist, w.forces)
    error = (pred - w.target) / array.pose_scale
    assert error.abs().max() < 2e-4  # constant-velocity extrapolation alone is off by up to 3.5e-2


def linear_plant(n_traj: int, n: int, seed: int, n_ch: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Damped 2nd-order channels, explicit Euler at dt = 0.01, driven by a random-walk force."""
    g = torch.Generator().manual_seed(seed)
    u = torch.cumsum(torch.randn(n_traj, n, n_ch, generator=g), 1) * 0.1
    x, v, ys = torch.zeros(n_traj, n_ch), torch.zeros(n_traj, n_ch), []
    for t in range(n):
        ys.append(x)
        v = v + 0.01 * (-4.8 * v - 64.0 * x + 50.0 * u[:, t])
        x = x + 0.01 * v
    return torch.stack(ys, 1), u


def test_array_forward_is_repeated_step_and_state_dict_round_trips():
    torch.manual_seed(7)
    array = small_array("hcdrnn")
    array.fit_normalization([(torch.randn(50, 6), torch.rand(50, 6) * 16)])
    g = torch.Generator().manual_seed(1)
    ph, fh, u = (torch.randn(B, 4, length, 6, generator=g) for length in (2, 2, 3))  # T = 4 windows
    y_seq, _ = array(ph, fh, u)
    state = None
    for t in range(4):
        y, state = array.step(ph[:, t], fh[:, t], u[:, t], state)
        torch.testing.assert_close(y, y_seq[:, t])
    twin = small_array("hcdrnn")
    twin.load_state_dict(array.state_dict())
    torch.testing.assert_close(twin(ph, fh, u)[0], y_seq, rtol=0, atol=0)


def test_array_accepts_longer_histories():
    torch.manual_seed(8)
    array = small_array("drnn")
    ph, fh, u = array_inputs()
    long_ph = torch.cat([torch.randn(B, 3, 6), ph], 1)
    long_fh = torch.cat([torch.randn(B, 5, 6), fh], 1)
    torch.testing.assert_close(array.step(long_ph, long_fh, u)[0], array.step(ph, fh, u)[0])
    with pytest.raises(ConfigError, match="forces must be"):
        array.step(ph, fh, u[:, :2])


@pytest.mark.parametrize("name", NETWORKS)
@pytest.mark.parametrize("inputs", ["own", "all"])
def test_array_with_each_member_is_differentiable_and_causal(name, inputs):
    torch.manual_seed(9)
    array = small_array(name, inputs=inputs)
    ph, fh, u = array_inputs()
    u = u.requires_grad_()
    y, state = array.step(ph, fh, u)
    assert y.shape == (B, 3, 6) and torch.isfinite(y).all()
    assert len(state) == 3
    y.sum().backward()
    assert torch.isfinite(u.grad).all() and u.grad.abs().sum() > 0
    jac = torch.autograd.functional.jacobian(lambda u: array.step(ph[:1], fh[:1], u)[0], u[:1].detach())
    per_step = jac.abs().sum(dim=(0, 2, 3, 5))  # (3, 3): row i-1 = ŷ(t+i), column j = u(t+j)
    causal = torch.ones(3, 3, dtype=torch.bool).tril()  # j ≤ i-1
    assert torch.all(per_step[~causal] == 0)  # ∂ŷ(t+i)/∂u(t+j) = 0 for j ≥ i
    assert torch.all(per_step[causal] > 0)


@pytest.mark.parametrize("name", NETWORKS)
def test_array_round_trip_and_fixed_seed_for_each_member(name):
    ph, fh, u = array_inputs()
    torch.manual_seed(10)
    array = small_array(name)
    torch.manual_seed(10)
    twin = small_array(name)
    assert outputs_equal(array.step(ph, fh, u), twin.step(ph, fh, u))
    torch.manual_seed(11)
    other = small_array(name)
    other.load_state_dict(array.state_dict())
    assert outputs_equal(array.step(ph, fh, u), other.step(ph, fh, u))


def test_minmax_normalisation_maps_training_data_onto_unit_interval():
    torch.manual_seed(0)
    array = build_model("predictor_array", normalisation="minmax")
    trajectories = [(torch.randn(50, 6) * 3 + 1, torch.rand(50, 6) * 16) for _ in range(3)]
    array.fit_normalization(trajectories)
    poses = torch.cat([p for p, _ in trajectories])
    forces = torch.cat([f for _, f in trajectories])
    scaled_pose = (poses - array.pose_mean) / array.pose_scale
    scaled_force = (forces - array.force_mean) / array.force_scale
    for x in (scaled_pose, scaled_force):
        torch.testing.assert_close(x.min(0).values, -torch.ones(6), rtol=0, atol=1e-5)
        torch.testing.assert_close(x.max(0).values, torch.ones(6), rtol=0, atol=1e-5)


def test_fit_skip_resolves_the_lag_differences_and_zero_output_starts_at_it():
    # y(t+1) = y(t) + 0.98 (y(t) − y(t−1)) + 1e-4 u(t): a damped double integrator at a small step, whose
    # damping lives in the lag difference (a tiny Gram eigenvalue after normalisation). The float64 fit
    # with the default ridge recovers it; a ridge of 1e-6 cannot (the old default).
    from hcdrnn.train import evaluate, prepare_array, trajectory_windows

    g = torch.Generator().manual_seed(0)
    u = torch.cumsum(torch.randn(3, 600, 6, generator=g), 1) * 0.1
    y = torch.zeros(3, 600, 6, dtype=torch.float64)
    for t in range(1, 599):
        y[:, t + 1] = y[:, t] + 0.98 * (y[:, t] - y[:, t - 1]) + 1e-4 * u[:, t].double()
    recs = [type("R", (), {"pose": y[i].float(), "forces": u[i]})() for i in range(3)]
    mse = {}
    for ridge in (1e-13, 1e-6):
        array = build_model("predictor_array", member="mlp", n_y=2, n_u=1, hp=1, output_init="zero")
        assert torch.all(array.member.w_out == 0) and torch.all(array.member.b_out == 0)
        w = trajectory_windows(recs, array)
        prepare_array(array, recs, w, ridge)
        mse[ridge] = float(evaluate(array, w).mean() / (array.target_scale**2).mean())  # in network units
    assert mse[1e-13] < 1e-3 < mse[1e-6], mse
