"""The oracle's fast path (PlantPredictor.linearise) against the autograd reference (NMPCProblem.jacobian)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hcdrnn.control import NMPCProblem, PlantPredictor, run_closed_loop
from hcdrnn.control.base import Measurement
from hcdrnn.control.harness import ClosedLoopConfig
from hcdrnn.control.predictors import _rk4_sensitivities
from hcdrnn.experiments import tracking
from hcdrnn.plant import default_params
from hcdrnn.plant.trajectories import paper_sinusoid

D = torch.float64
TOL = 1e-10
ORACLE = "oracle_nmpc"  # registry identifier


def _oracle(batch: int, hp: int, substeps: int, seed: int) -> PlantPredictor:
    """A plant predictor observing random states near the sinusoid (27)."""
    g = torch.Generator().manual_seed(seed)
    path = paper_sinusoid(dt=0.01)
    rows = torch.randint(0, len(path.t), (batch,), generator=g)
    pose = path.pose[rows] + 1e-3 * torch.randn(batch, 6, generator=g, dtype=D)
    rate = path.pose_dot[rows] + 0.05 * torch.randn(batch, 6, generator=g, dtype=D)
    pred = PlantPredictor(default_params(), 0.01, substeps=substeps, hp=hp)
    pred.reset(batch)
    pred.observe(Measurement(0.0, pose, rate, torch.zeros(batch, 6, dtype=D)), torch.zeros(batch, 6, dtype=D))
    return pred


def _close(x: torch.Tensor, ref: torch.Tensor) -> bool:
    return bool((x - ref).abs().max() <= TOL * ref.abs().max())


@pytest.mark.parametrize("batch, hp, hu, substeps", [(1, 3, 2, 1), (3, 4, 4, 2), (2, 5, 1, 1), (1, 6, 3, 2),
                                                     (4, 10, 10, 1)])
def test_plant_fast_path_matches_autograd(batch, hp, hu, substeps):
    """Ŷ and ∂Ŷ/∂U at random states and forces equal autograd's to 1e-10 relative (Ŷ is predict's
    exactly); the line search's candidates (extra leading axes, no seed) equal predict's."""
    pred = _oracle(batch, hp, substeps, seed=hp + batch)
    problem = NMPCProblem(pred, hp=hp, hu=hu)
    g = torch.Generator().manual_seed(hu)
    U = 8.0 + 2.0 * torch.randn(batch, hu, 6, generator=g, dtype=D)
    Y_ref, J_ref = problem.jacobian(U)
    Y, J = problem.linearise(U)
    assert J.shape == J_ref.shape == (batch, hp * 6, hu * 6)
    assert _close(Y, Y_ref) and _close(J, J_ref)
    with torch.no_grad():
        assert torch.equal(Y, problem.predict(U))  # the same rollout as predict, bit for bit
    assert float(J_ref.abs().max()) > 0
    for lead in ((3,), (2, 3)):
        cands = 8.0 + 2.0 * torch.randn(*lead, batch, hu, 6, generator=g, dtype=D)
        with torch.no_grad():
            Yc_ref = problem.predict(cands)
        Yc, none = problem.linearise(cands, jacobian=False)
        assert none is None and Yc.shape == Yc_ref.shape and _close(Yc, Yc_ref)


def test_rk4_sensitivities_of_a_linear_system():
    """For ``a = A_q q + A_v q̇ + A_F F`` (constant Jacobians) one RK4 step is the matrix polynomial
    ``Φ = I + hM + (hM)²/2 + (hM)³/6 + (hM)⁴/24`` of ``M = [[0, I, 0], [A_q, A_v, A_F]]`` restricted
    to the state, with the input column block ``h (I + hM/2 + (hM)²/6 + (hM)³/24) [0; A_F]``."""
    rng = np.random.default_rng(0)
    hp, substeps, h = 3, 2, 0.05
    Ja = rng.standard_normal((6, 18))
    M = np.zeros((12, 12))
    M[:6, 6:] = np.eye(6)
    M[6:] = Ja[:, :12]
    Bm = np.vstack([np.zeros((6, 6)), Ja[:, 12:]])
    hM = h * M
    phi = np.eye(12) + hM + hM @ hM / 2 + hM @ hM @ hM / 6 + hM @ hM @ hM @ hM / 24
    gam = h * (np.eye(12) + hM / 2 + hM @ hM / 6 + hM @ hM @ hM / 24) @ Bm
    seed = rng.standard_normal((hp * 6, 5))
    jac = np.broadcast_to(Ja, (4 * substeps * hp, 2, 6, 18))  # S stage points, batch of 2
    out = _rk4_sensitivities(jac, seed, hp, substeps, h)
    x, want = np.zeros((12, 5)), []
    for k in range(hp):
        for _ in range(substeps):
            x = phi @ x + gam @ seed[6 * k : 6 * k + 6]
        want.append(x[:6])
    assert out.shape == (2, hp * 6, 5)
    np.testing.assert_allclose(out[1], np.concatenate(want), rtol=1e-12, atol=1e-14)


def test_oracle_closed_loop_fast_equals_autograd():
    """The oracle NMPC on path (27) (short horizons to keep it quick): the fast path with the NumPy
    solver gives the forces of autograd with the torch solver (``fast=False``)."""
    plant = default_params()
    exp = tracking.EXPERIMENTS["sinusoid"]
    ref = exp.path(0.01)
    q0, qd0, u0 = tracking.initial_conditions(exp, ref, plant)
    setup = tracking.NMPCSetup(horizons={ORACLE: (4, 3)})
    make = tracking.controller_factories(plant, {}, None, setup=setup)[ORACLE]
    runs = []
    for fast in (True, False):
        ctrl = make(u0, exp)
        ctrl.problem.fast = fast
        out = run_closed_loop(plant, ctrl, exp.sample(0.01, after=tracking.PATH_PREVIEW),
                              ClosedLoopConfig(dt=0.01, substeps=tracking.PLANT_SUBSTEPS),
                              initial_pose=q0, initial_rate=qd0, steps=8)
        assert not any(info.fallback for info in out.infos)
        runs.append(out.requested)
    assert (runs[0] - runs[1]).abs().max() <= 1e-9 * runs[1].abs().max()


def test_per_row_plant_has_no_fast_path():
    """A PlantBatch (one plant per row) cannot take the replicated Jacobian pass: no fast path."""
    from hcdrnn.plant.params import PlantBatch

    plant = default_params()
    pred = PlantPredictor(PlantBatch.from_params([plant, plant]), 0.01, substeps=1, hp=2)
    assert pred.linearise(np.full((2, 2, 6), 8.0), np.eye(12)) is None
