"""Prediction results of the paper from trained checkpoints: Tables 1, 2, 5 and Figure 5.

All MSEs are in the array's normalised pose units (each pose axis divided by its training-data
scale, ``PredictorArray.pose_scale``), averaged over the six outputs, so they are comparable across
models; the paper normalises too but does not say how, so its numbers are not in the same units.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from hcdrnn.data.dataset import Dataset, TrajectoryRecord
from hcdrnn.experiments import paper
from hcdrnn.train.checkpoint import build_from_checkpoint, load_checkpoint
from hcdrnn.train.loop import evaluate, trajectory_windows

# The shipped model zoo: checkpoint directory -> label. Table 1 uses the three HCDRNN sizes.
ZOO = {
    "hcdrnn": "HCDRNN (n=7)",
    "hcdrnn_paper": "HCDRNN, literal (absolute target, no skip)",
    "hcdrnn_n27": "HCDRNN (n=27)",
    "hcdrnn_n43": "HCDRNN (n=43)",
    "drnn": "DRNN (n=7)",
    "mlp": "MLP",
    "gru": "GRU",
}
TABLE1_SIZES = {"hcdrnn": 7, "hcdrnn_n27": 27, "hcdrnn_n43": 43}


@dataclass
class Trained:
    """A loaded checkpoint and its model."""

    name: str
    checkpoint: dict[str, Any]  # best.pt: the selected epoch
    model: torch.nn.Module
    run_history: list[dict[str, Any]] | None = None  # every epoch of the run (last.pt), when known

    @property
    def history(self) -> list[dict[str, Any]]:
        """The epochs up to the selected one (best.pt's own history)."""
        return self.checkpoint["metrics"].get("history", [])


def load_zoo(checkpoint_dir: str | Path, names=ZOO) -> tuple[dict[str, Trained], list[str]]:
    """Load ``<dir>/<name>/best.pt`` for each name present; also return the names that are missing."""
    zoo, missing = {}, []
    for name in names:
        path = Path(checkpoint_dir) / name / "best.pt"
        if not path.exists():
            missing.append(name)
            continue
        ckpt = load_checkpoint(path)
        last = path.with_name("last.pt")
        run = load_checkpoint(last)["metrics"].get("history", []) if last.exists() else None
        zoo[name] = Trained(name, ckpt, build_from_checkpoint(ckpt), run)
    return zoo, missing


@torch.no_grad()
def step_mse(model: torch.nn.Module, records: list[TrajectoryRecord]) -> torch.Tensor:
    """MSE per prediction step ``(H_p,)``, averaged over outputs, fresh state per trajectory; the
    trajectories run as one padded batch (the MSE of one run per trajectory, to rounding)."""
    windows = trajectory_windows(records, model)
    return evaluate(model, windows, streams=len(windows)).mean(-1)


def stored_or_fresh(trained: Trained, dataset: Dataset, split: str) -> torch.Tensor:
    """The per-step MSE of ``split``: from the checkpoint if it was trained on this very dataset
    (same fingerprint; the numbers are those of its best epoch), else computed now."""
    ckpt = trained.checkpoint
    table = ckpt["metrics"].get(f"{split}_mse_table")
    if table is not None and ckpt.get("dataset_fingerprint") == dataset.fingerprint():
        return torch.tensor(table).mean(-1)
    return step_mse(trained.model, dataset.split(split))


def training_seconds(trained: Trained) -> float | None:
    """Wall time of training up to the best epoch (None when the checkpoint did not record it)."""
    times = [h.get("epoch_seconds") for h in trained.history[: trained.checkpoint["epoch"]]]
    return float(sum(times)) if times and all(t is not None for t in times) else None


def table1(zoo: dict[str, Trained], dataset: Dataset) -> pd.DataFrame:
    rows = []
    for name, n in TABLE1_SIZES.items():
        if name not in zoo:
            continue
        mse = stored_or_fresh(zoo[name], dataset, "train").mean().item()
        paper_mse, paper_time = paper.TABLE1[n]
        rows.append({"hidden neurons": n, "training MSE": mse, "training time (s)": training_seconds(zoo[name]),
                     "epochs": zoo[name].checkpoint["epoch"], "paper MSE": paper_mse, "paper time (s)": paper_time})
    return pd.DataFrame(rows).set_index("hidden neurons")


def table2(zoo: dict[str, Trained], dataset: Dataset, trajectory: str = "paper_sinusoid") -> pd.DataFrame:
    """1-, 2- and 3-step-ahead MSE on the sinusoidal path (27), recorded in the dataset."""
    record = [dataset.trajectories[trajectory]]
    cols = {ZOO[name]: step_mse(t.model, record).tolist() for name, t in zoo.items()}
    df = pd.DataFrame(cols, index=pd.Index(range(1, len(next(iter(cols.values()))) + 1), name="step"))
    return df


def table5(zoo: dict[str, Trained], dataset: Dataset) -> pd.DataFrame:
    """DRNN against HCDRNN, train and test, steps 1..H_p; other models' test MSE as extra columns."""
    columns: dict[str, list[float]] = {}
    for name, label in (("drnn", "DRNN"), ("hcdrnn", "HCDRNN")):
        if name in zoo:
            columns[f"{label} train"] = stored_or_fresh(zoo[name], dataset, "train").tolist()
            columns[f"{label} test"] = stored_or_fresh(zoo[name], dataset, "test").tolist()
    for name in ("hcdrnn_paper", "mlp", "gru"):
        if name in zoo:
            columns[f"{ZOO[name]} test"] = stored_or_fresh(zoo[name], dataset, "test").tolist()
    hp = len(next(iter(columns.values())))
    for j, label in enumerate(("DRNN train", "DRNN test", "HCDRNN train", "HCDRNN test")):
        columns[f"paper {label}"] = [paper.TABLE5.get(k + 1, (None,) * 4)[j] for k in range(hp)]
    return pd.DataFrame(columns, index=pd.Index(range(1, hp + 1), name="step"))


def table5_scores(zoo: dict[str, Trained], dataset: Dataset, *, validation: float = 0.2, seed: int = 0,
                  max_lags: int = 4) -> pd.DataFrame:
    """Every zoo member, no-model baselines and least-squares ARX models on the test split: k-step MSE
    with the recorded forces (``test k``) and the planning score (``planning k``,
    :mod:`hcdrnn.experiments.planning`), on the same origins, targets and units.

    The ARX models are fitted on the training trajectories less the validation set (as the zoo's
    checkpoints with ``validation = 0.2``); one has the zoo's window, the other the window up to
    ``max_lags`` lags with the best validation score. Units: each axis divided by the spread of those
    training poses, mean over the six outputs. The plans are drawn with ``seed``.
    """
    from hcdrnn.control.predictors import fit_arx
    from hcdrnn.data.dataset import split_validation
    from hcdrnn.experiments import planning

    fit, val = split_validation(dataset.split("train"), validation)
    test = dataset.split("test")
    hp = {t.model.config.hp for t in zoo.values()} or {3}
    if len(hp) > 1:
        raise ValueError(f"the zoo's arrays predict different horizons {sorted(hp)}")
    hp = hp.pop()
    lags = max([max_lags] + [max(t.model.config.n_u, t.model.config.n_y) for t in zoo.values()])
    scale = planning.pose_spread(fit)
    origins = planning.make_origins(test, dataset, hp, lags=lags, seed=seed)
    best, _ = planning.best_arx_window(fit, planning.make_origins(val, dataset, hp, lags=lags, seed=seed + 1),
                                       scale, max_lags)
    pairs = [(torch.as_tensor(r.pose), torch.as_tensor(r.forces)) for r in fit]
    zoo_window = (zoo["hcdrnn"].model.config.n_y, zoo["hcdrnn"].model.config.n_u) if "hcdrnn" in zoo else (2, 3)
    rows: dict[str, dict[str, torch.Tensor]] = {}
    for name, t in zoo.items():
        rows[ZOO.get(name, name)] = planning.score_array(t.model, test, origins, scale)
    for label, kind in (("persistence", "hold"), ("constant velocity", "velocity"), ("constant acceleration", "acceleration")):
        rows[label] = planning.score(planning.extrapolation_model(kind), origins, scale)
    for tag, (n_y, n_u) in (("zoo's window", zoo_window), ("best window on validation", best)):
        arx = fit_arx(pairs, n_y=n_y, n_u=n_u, hp=hp)
        rows[f"ARX n_y={n_y}, n_u={n_u} ({tag})"] = planning.score(planning.arx_model(arx), origins, scale)
    table = {label: {f"{kind} {k + 1}": float(v[kind][k].mean()) for kind in ("test", "planning") for k in range(hp)}
             for label, v in rows.items()}
    return pd.DataFrame.from_dict(table, orient="index").rename_axis("model")


def figure5(trained: Trained):
    """Traces of the MSE (train, validation, test) and of the chaos parameter ``a`` over every epoch of
    the run (last.pt's history when known), with the epoch ``best.pt`` selected (the paper's Fig. 5)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hist = trained.run_history if trained.run_history is not None else trained.history
    epochs = [h["epoch"] for h in hist]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    selected, chosen = int(trained.checkpoint["epoch"]), trained.checkpoint["metrics"]
    for key, label, marker in (("train_mse", "train", "o"), ("val_mse", "validation", "^"), ("test_mse", "test", "s")):
        if hist and all(h.get(key) is not None for h in hist):
            (line,) = ax1.semilogy(epochs, [h[key] for h in hist], marker=marker, label=label)
            if selected not in epochs and chosen.get(key) is not None:  # the prepared array, epoch 0
                ax1.semilogy([selected], [chosen[key]], marker="*", ms=10, color=line.get_color())
    for ax in (ax1, ax2):
        ax.axvline(selected, color="0.5", ls="--", lw=0.8, label=f"best.pt (epoch {selected})")
    ax1.set(xlabel="epoch", ylabel="MSE (normalised)", title="(a) training MSE")
    ax1.legend(fontsize=8)
    a = [h.get("a") for h in hist]
    ax2.plot(epochs, [float("nan") if v is None else v for v in a], marker="o", color="C3")
    ax2.set(xlabel="epoch", ylabel="a", title="(b) chaos parameter a (eq. 3)")
    fig.suptitle(f"{ZOO.get(trained.name, trained.name)}: training traces")
    return fig

