"""k-step prediction scores on a split: with the recorded forces, and the **planning score**.

The planning score asks what an NMPC asks of its model. From every scored origin ``t`` of a split's
trajectories (the recorded pose history up to ``y(t)``, forces up to ``u(t−1)`` and the plant state
``(q(t), q̇(t))``), a random force plan ``U = [u(t) … u(t+H−1)]`` is drawn independently of the state:
a seeded random walk from ``u(t−1)`` with steps uniform in ``±rate`` N per sample, clipped to the
force bounds (0–16 N and ±2 N/sample, the NMPC's limits). The true plant (RK4, the dataset's
substeps) is driven by ``U`` from ``(q(t), q̇(t))``, and each model predicts ``ŷ(t+1) … ŷ(t+H)``
from the same history and ``U``. Unlike the recorded forces, such plans carry no feedback from the
state, so a model cannot score by reading the generator's controller out of the forces.

Every model is scored on the same origins (``t = lags−1 … N−1−H`` of each trajectory), targets and
units: the error of each pose axis divided by ``scale`` (the training data's pose spread), squared,
averaged over origins → ``(H, 6)``. Recurrent arrays run along each trajectory with its recorded
forces from a fresh state, as in training, and are asked about the plan from the state at ``t``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.utils._pytree import tree_map

from hcdrnn.control.predictors import LinearPredictor, fit_arx
from hcdrnn.data.dataset import Dataset, TrajectoryRecord
from hcdrnn.errors import ConfigError
from hcdrnn.models.array import EXTRAPOLATION, PredictorArray, make_windows
from hcdrnn.plant.params import StewartParams
from hcdrnn.plant.simulate import simulate
from hcdrnn.train.windows import stack_streams

__all__ = [
    "Origins", "PLAN_FORCE_BOUNDS", "PLAN_RATE", "arx_model", "best_arx_window", "extrapolation_model",
    "make_origins", "plant_model", "plant_rollout", "pose_spread", "random_plans", "score", "score_array",
]

PLAN_FORCE_BOUNDS = (0.0, 16.0)  # N, the plant's leg-force bounds
PLAN_RATE = 2.0  # N per sample, the NMPC's rate limit

# A stateless model: (origins, forces (N, H, 6)) -> predictions (N, H, 6)
StatelessModel = Callable[["Origins", Tensor], Tensor]


@dataclass
class Origins:
    """The scored origins of some trajectories, concatenated (``N`` origins, float64)."""

    pose_hist: Tensor  # (N, L, 6): y(t−L+1) … y(t)
    force_hist: Tensor  # (N, L−1, 6): u(t−L+1) … u(t−1)
    pose_dot: Tensor  # (N, 6): q̇(t)
    forces: Tensor  # (N, H, 6): the recorded u(t) … u(t+H−1)
    target: Tensor  # (N, H, 6): the recorded y(t+1) … y(t+H)
    plan: Tensor  # (N, H, 6): the random plan
    plan_target: Tensor  # (N, H, 6): the plant's response to the plan
    counts: list[int]  # origins per trajectory, in order
    lags: int  # L


def random_plans(last_force: Tensor, hp: int, generator: torch.Generator, *, rate: float = PLAN_RATE,
                 bounds: tuple[float, float] = PLAN_FORCE_BOUNDS) -> Tensor:
    """Random force plans ``(N, hp, 6)`` from ``last_force (N, 6)``: steps uniform in ``±rate``, clipped to ``bounds``.

    Clipping a walk that starts inside the bounds never lengthens a step, so every plan keeps both limits.
    """
    lo, hi = bounds
    steps = (torch.rand(last_force.shape[0], hp, 6, generator=generator, dtype=torch.float64) * 2 - 1) * rate
    u, out = last_force.to(torch.float64).clamp(lo, hi), []
    for k in range(hp):
        u = (u + steps[:, k]).clamp(lo, hi)
        out.append(u)
    return torch.stack(out, dim=1)


def plant_rollout(params: StewartParams, dt: float, substeps: int, q: Tensor, qd: Tensor, forces: Tensor) -> Tensor:
    """Poses ``(N, H, 6)`` of the plant driven from ``(q, q̇)`` by ``forces (N, H, 6)``, held per sample."""
    return simulate(q, qd, forces, dt, params, substeps=substeps, check=False).pose[:, 1:]


def make_origins(records: Sequence[TrajectoryRecord], dataset: Dataset, hp: int, *, lags: int = 4,
                 seed: int = 0) -> Origins:
    """Every origin ``t = lags−1 … N−1−hp`` of ``records``, with its plan (seeded) and the plant's response."""
    if lags < 1 or hp < 1:
        raise ConfigError(f"make_origins needs lags, hp >= 1, got {lags}, {hp}")
    substeps = int(dataset.generator.get("config", {}).get("substeps", 2))
    parts: dict[str, list[Tensor]] = {k: [] for k in ("pose_hist", "force_hist", "pose_dot", "forces", "target")}
    counts = []
    for rec in records:
        pose, forces = torch.as_tensor(rec.pose, dtype=torch.float64), torch.as_tensor(rec.forces, dtype=torch.float64)
        t = torch.arange(lags - 1, len(rec) - hp)
        counts.append(len(t))
        if not len(t):
            continue
        span = lambda x, start, n: x[t[:, None] + torch.arange(start, start + n)]  # noqa: E731
        parts["pose_hist"].append(span(pose, 1 - lags, lags))
        parts["force_hist"].append(span(forces, 1 - lags, lags - 1))
        parts["pose_dot"].append(torch.as_tensor(rec.pose_dot, dtype=torch.float64)[t])
        parts["forces"].append(span(forces, 0, hp))
        parts["target"].append(span(pose, 1, hp))
    if not sum(counts):
        raise ConfigError(f"no trajectory is long enough for lags={lags}, hp={hp}")
    cat = {k: torch.cat(v) for k, v in parts.items()}
    last = cat["force_hist"][:, -1] if lags > 1 else cat["forces"][:, 0]
    plan = random_plans(last, hp, torch.Generator().manual_seed(seed))
    q = cat["pose_hist"][:, -1]
    plan_target = plant_rollout(dataset.plant, dataset.dt, substeps, q, cat["pose_dot"], plan)
    return Origins(cat["pose_hist"], cat["force_hist"], cat["pose_dot"], cat["forces"], cat["target"], plan,
                   plan_target, counts, lags)


def pose_spread(records: Sequence[TrajectoryRecord]) -> Tensor:
    """Per-axis standard deviation of the poses of ``records`` (the units of every score), (6,)."""
    return torch.cat([torch.as_tensor(r.pose, dtype=torch.float64) for r in records]).std(0)


def _mse(pred: Tensor, target: Tensor, scale: Tensor) -> Tensor:
    return (((pred.to(torch.float64) - target) / scale) ** 2).mean(0)  # (H, 6)


def score(model: StatelessModel, origins: Origins, scale: Tensor) -> dict[str, Tensor]:
    """``{"test": (H, 6), "planning": (H, 6)}`` MSEs of a stateless model on the recorded forces and on the plans."""
    with torch.no_grad():
        return {"test": _mse(model(origins, origins.forces), origins.target, scale),
                "planning": _mse(model(origins, origins.plan), origins.plan_target, scale)}


# ------------------------------------------------------------------------------------ models
def extrapolation_model(kind: str) -> StatelessModel:
    """No-model baseline: ``"hold"`` (persistence), ``"velocity"`` or ``"acceleration"`` extrapolation of the poses."""
    coeffs = torch.tensor(EXTRAPOLATION[kind], dtype=torch.float64)  # newest first

    def predict(origins: Origins, forces: Tensor) -> Tensor:
        ys = list(origins.pose_hist.unbind(1))
        if len(ys) < len(coeffs):
            raise ConfigError(f"{kind!r} extrapolation needs {len(coeffs)} pose lags, the origins have {len(ys)}")
        for _ in range(forces.shape[1]):
            ys.append(sum(c * ys[-1 - i] for i, c in enumerate(coeffs)))
        return torch.stack(ys[len(ys) - forces.shape[1]:], dim=1)

    return predict


def arx_model(arx: LinearPredictor) -> StatelessModel:
    """A fitted ARX (:func:`~hcdrnn.control.predictors.fit_arx`) run recursively from each origin's history."""

    def predict(origins: Origins, forces: Tensor) -> Tensor:
        if arx.n_y > origins.lags or arx.n_u > origins.lags:
            raise ConfigError(f"ARX({arx.n_y}, {arx.n_u}) needs more lags than the origins' {origins.lags}")
        arx.reset(origins.pose_hist.shape[0])
        arx.pose_hist = origins.pose_hist[:, origins.lags - arx.n_y:]
        arx.force_hist = origins.force_hist[:, origins.force_hist.shape[1] - (arx.n_u - 1):]
        arx.hp = forces.shape[1]
        return arx.predict(forces)

    return predict


def plant_model(params: StewartParams, dt: float, substeps: int = 2) -> StatelessModel:
    """The true plant as a model (the oracle): RK4 from the origin's state ``(y(t), q̇(t))``."""
    return lambda origins, forces: plant_rollout(params, dt, substeps, origins.pose_hist[:, -1], origins.pose_dot, forces)


def best_arx_window(fit: Sequence[TrajectoryRecord], val: Origins, scale: Tensor, max_lags: int = 4,
                    ridge: float = 0.0) -> tuple[tuple[int, int], dict[tuple[int, int], dict[str, Tensor]]]:
    """Fit ARX(n_y, n_u) on ``fit`` for every ``n_y, n_u ≤ max_lags``; the window with the lowest mean
    validation MSE over steps, outputs and both force kinds, and every window's validation scores."""
    pairs = [(torch.as_tensor(r.pose), torch.as_tensor(r.forces)) for r in fit]
    scores = {}
    for n_y in range(1, max_lags + 1):
        for n_u in range(1, max_lags + 1):
            arx = fit_arx(pairs, n_y=n_y, n_u=n_u, hp=val.forces.shape[1], ridge=ridge)
            scores[(n_y, n_u)] = score(arx_model(arx), val, scale)
    best = min(scores, key=lambda w: float(scores[w]["test"].mean() + scores[w]["planning"].mean()))
    return best, scores


@torch.no_grad()
def score_array(array: PredictorArray, records: Sequence[TrajectoryRecord], origins: Origins,
                scale: Tensor) -> dict[str, Tensor]:
    """:func:`score` for a trained array: it runs along each trajectory (recorded forces, fresh state,
    all trajectories as one padded batch of streams) and, at every origin, also predicts the plan's
    response from the same state."""
    cfg = array.config
    if cfg.hp != origins.forces.shape[1]:
        raise ConfigError(f"the array predicts {cfg.hp} steps, the origins {origins.forces.shape[1]}")
    t0 = max(cfg.n_u, cfg.n_y) - 1
    if t0 > origins.lags - 1:
        raise ConfigError(f"the array needs {t0 + 1} lags, the origins have {origins.lags}")
    dtype, skip = array.pose_mean.dtype, origins.lags - 1 - t0  # skip: windows before the first scored origin
    windows, plans, start = [], [], 0
    for rec, n in zip(records, origins.counts, strict=True):
        pose, forces = (torch.as_tensor(x, dtype=dtype) for x in (rec.pose, rec.forces))
        w = make_windows(pose, forces, cfg.n_u, cfg.n_y, cfg.hp)  # window i is t = t0 + i
        windows.append(type(w)(*(x.unsqueeze(0) for x in w)))
        plans.append(torch.cat([w.forces[:skip], origins.plan[start:start + n].to(dtype)]))
        start += n
    batch, lengths = stack_streams(windows)  # longest first (stable)
    order = sorted(range(len(windows)), key=lambda i: -windows[i].forces.shape[1])
    plan_batch = torch.zeros_like(batch.forces)
    for r, i in enumerate(order):
        plan_batch[r, : lengths[r]] = plans[i]
    b = batch.forces.shape[0]
    twice = lambda x: torch.cat([x, x])  # noqa: E731
    state, rec_pred, plan_pred = None, [], []
    for t in range(batch.forces.shape[1]):
        both = torch.cat([batch.forces[:, t], plan_batch[:, t]])
        pred, after = array.step(twice(batch.pose_hist[:, t]), twice(batch.force_hist[:, t]), both,
                                 None if state is None else tree_map(twice, state))
        state = tree_map(lambda x: x[:b], after)  # the recorded run goes on; the plan's state is dropped
        rec_pred.append(pred[:b])
        plan_pred.append(pred[b:])
    rec_pred, plan_pred = torch.stack(rec_pred, 1), torch.stack(plan_pred, 1)  # (B, T, H, 6), sorted rows
    row = {i: r for r, i in enumerate(order)}
    take = lambda p: torch.cat([p[row[i], skip : lengths[row[i]]] for i in range(len(windows))])  # noqa: E731
    return {"test": _mse(take(rec_pred), origins.target, scale),
            "planning": _mse(take(plan_pred), origins.plan_target, scale)}
