"""The CasADi rebuild of the predictor array and the IPOPT reference of bench/bench_nmpc.py."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

casadi = pytest.importorskip("casadi")

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))
import bench_nmpc  # noqa: E402
from casadi_model import IpoptNMPC  # noqa: E402

from hcdrnn.control import ArrayPredictor, NMPCProblem  # noqa: E402
from hcdrnn.models import build_model  # noqa: E402

D = torch.float64


def random_array(member: str, inputs: str, seed: int = 0, hp: int = 3, hidden: int = 3):
    """A float64 array with random weights, normalisation, skip term and target scale."""
    torch.manual_seed(seed)
    array = build_model("predictor_array", member=member, member_options={"hidden": hidden}, hp=hp,
                        inputs=inputs).to(D)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        array.pose_mean.copy_(torch.randn(6, generator=g, dtype=D))
        array.pose_scale.copy_(0.5 + torch.rand(6, generator=g, dtype=D))
        array.force_mean.copy_(8.0 + torch.randn(6, generator=g, dtype=D))
        array.force_scale.copy_(3.0 + torch.rand(6, generator=g, dtype=D))
        array.target_scale.copy_(0.05 + 0.1 * torch.rand(6, generator=g, dtype=D))
        array.skip_weight.copy_(0.3 * torch.randn(array.skip_weight.shape, generator=g, dtype=D))
        array.skip_bias.copy_(0.3 * torch.randn(array.skip_bias.shape, generator=g, dtype=D))
        if member == "hcdrnn":
            array.member.chaos.copy_(0.5 + torch.rand(array.member.chaos.shape, generator=g, dtype=D))
    return array


def random_context(array, seed: int = 2) -> ArrayPredictor:
    """An ArrayPredictor with a random pose/force history and a random (non-initial) recurrent state."""
    g = torch.Generator().manual_seed(seed)
    pred = ArrayPredictor(array)
    pred.reset(1)
    cfg = array.config
    pred.pose_hist = array.pose_mean + 0.1 * torch.randn(1, cfg.n_y, 6, generator=g, dtype=D)
    pred.force_hist = 8.0 + torch.randn(1, cfg.n_u - 1, 6, generator=g, dtype=D)

    def leaf(name: str, t: torch.Tensor) -> torch.Tensor:
        u = torch.rand(t.shape, generator=g, dtype=D)
        return 0.05 + 0.9 * u if name == "z" else 2 * u - 1  # Z in (0, 1); contexts and GRU states in (-1, 1)

    levels = array.initial_state((1,))
    pred.state = tuple(type(s)(*(leaf(f, t) for f, t in zip(s._fields, s))) if s else s for s in levels)
    return pred


CASES = [(m, i, "MX") for m in ("hcdrnn", "drnn", "mlp", "gru") for i in ("own", "all")]
CASES += [(m, i, "SX") for m in ("hcdrnn", "drnn") for i in ("own", "all")]


@pytest.mark.parametrize(("member", "inputs", "sym"), CASES)
def test_casadi_predictions_match_torch(member, inputs, sym):
    """Ŷ and J of the CasADi rebuild equal torch's NMPCProblem.predict and .cost (float64, random weights)."""
    array = random_array(member, inputs)
    pred = random_context(array)
    problem = NMPCProblem(pred, hp=3, hu=2)
    ip = IpoptNMPC(array, problem, sym=sym)
    g = torch.Generator().manual_seed(3)
    R = torch.randn(1, 3, 6, generator=g, dtype=D)
    p = ip.params(pred.pose_hist, pred.force_hist, pred.state, R, pred.force_hist[:, -1])
    for _ in range(3):
        U = 8.0 + 2.0 * torch.randn(1, 2, 6, generator=g, dtype=D)
        Y = problem.predict(U)[0].detach().numpy()
        assert np.abs(ip.predict(U[0].numpy(), p) - Y).max() <= 1e-9
        with torch.no_grad():
            J = float(problem.cost(U, R, pred.force_hist[:, -1]))
        assert abs(ip.cost(U[0].numpy(), p) - J) <= 1e-9 * (1 + J)


@pytest.mark.parametrize("member", ["hcdrnn", "drnn"])
def test_ipopt_is_the_reference_of_gauss_newton(member):
    """On a small problem with a reachable target, Gauss–Newton ends at (about) IPOPT's optimum, never below."""
    array = random_array(member, "all", seed=4)
    pred = random_context(array, seed=5)
    g = torch.Generator().manual_seed(6)
    u_prev = 8.0 + torch.randn(1, 6, generator=g, dtype=D)
    target = u_prev.unsqueeze(1) + torch.rand(1, 2, 6, generator=g, dtype=D) * 2 - 1  # inside the rate limits
    gn = NMPCProblem(pred, hp=3, hu=2, solver="gauss_newton", iterations=20)
    with torch.no_grad():
        R = gn.predict(target) + 2e-4 * torch.randn(1, 3, 6, generator=g, dtype=D)  # not exactly reachable
    guess = u_prev.unsqueeze(1).repeat(1, 2, 1)
    res = gn.solve(R, u_prev, guess)
    ip = IpoptNMPC(array, gn, sym="MX")
    sol = ip.solve(ip.params(pred.pose_hist, pred.force_hist, pred.state, R, u_prev), gn.project(guess, u_prev)[0].numpy())
    assert sol.success, sol.status
    with torch.no_grad():
        J_gn = float(gn.cost(res.U.detach(), R, u_prev))
        J_ip = float(gn.cost(torch.as_tensor(sol.U).unsqueeze(0), R, u_prev))
        start = float(gn.cost(gn.project(guess, u_prev), R, u_prev))
    assert J_gn >= J_ip * (1 - 1e-6)
    assert J_gn <= J_ip * 1.03
    assert J_ip < 0.5 * start  # the problem is not trivial


def test_ipopt_respects_the_hard_constraints():
    """A far target: IPOPT's plan saturates the rate limit and stays within the box and rate set."""
    array = random_array("hcdrnn", "own", seed=7)
    pred = random_context(array, seed=8)
    problem = NMPCProblem(pred, hp=3, hu=2, du_max=0.5)
    u_prev = torch.full((1, 6), 15.8, dtype=D)
    with torch.no_grad():
        R = problem.predict(torch.full((1, 2, 6), 2.0, dtype=D))  # reachable only far below u_prev
    ip = IpoptNMPC(array, problem, sym="SX")
    sol = ip.solve(ip.params(pred.pose_hist, pred.force_hist, pred.state, R, u_prev), np.full((2, 6), 15.8))
    U = np.vstack([u_prev.numpy(), sol.U])
    assert sol.U.min() >= -1e-7 and sol.U.max() <= 16 + 1e-7
    assert np.abs(np.diff(U, axis=0)).max() <= 0.5 + 1e-7
    assert np.isclose(np.abs(np.diff(U, axis=0)).max(), 0.5, atol=1e-6)


def test_cli_bad_paths_exit_2(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        bench_nmpc.main(["--checkpoint", str(tmp_path / "missing"), "--data", str(tmp_path / "none.h5")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0]
