"""End to end: generate → train (tiny) → evaluate (prediction tables and one short experiment)."""

import pandas as pd
import pytest
import torch

import evaluate
import train
from hcdrnn.control import get_controller
from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset
from hcdrnn.output import markdown_table

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    data = root / "data.h5"
    cfg = GeneratorConfig(trajectories=4, duration=2.0, seed=5, paper_step_duration=2.0)
    save_dataset(generate_dataset(None, cfg, progress=False), data)
    for name, member in (("hcdrnn", "hcdrnn"), ("drnn", "drnn")):
        toml = root / f"{name}.toml"
        toml.write_text(f'model_name = "predictor_array"\n[model]\nmember = "{member}"\n[train]\nepochs = 2\nstreams = 4\n')
        args = ["--data", str(data), "--config", str(toml), "--out", str(root / "ckpt" / name),
                "--logdir", str(root / "runs" / name), "--no-progress"]
        assert train.main(args) == 0
    return root


@pytest.mark.slow
def test_prediction_tables_and_figure_from_checkpoints(workspace):
    out = workspace / "results"
    args = ["--checkpoints", str(workspace / "ckpt"), "--data", str(workspace / "data.h5"), "--out", str(out),
            "--only", "table1", "table2", "table5", "fig5", "--no-progress"]
    assert evaluate.main(args) == 0
    for name in ("table1", "table2", "table5"):
        assert (out / f"{name}.md").exists() and (out / f"{name}.csv").exists()
    assert (out / "fig5_training.png").stat().st_size > 10_000
    table5 = pd.read_csv(out / "table5.csv", index_col="step")
    assert list(table5.index) == [1, 2, 3]
    assert (table5[["DRNN test", "HCDRNN test"]] > 0).all().all()
    # Errors grow with the prediction step, as they must for a cascade.
    assert table5["HCDRNN test"].is_monotonic_increasing
    scores = pd.read_csv(out / "table5_scores.csv", index_col="model")
    assert list(scores.columns) == [f"{kind} {k}" for kind in ("test", "planning") for k in (1, 2, 3)]
    assert {"persistence", "constant velocity", "constant acceleration"} <= set(scores.index)
    assert sum(i.startswith("ARX") for i in scores.index) == 2 and (scores > 0).all().all()
    assert (scores.loc["persistence"] > scores.loc["constant velocity"]).all()
    report = (out / "REPORT.md").read_text()
    assert "Table 1" in report and "Table 5" in report and "fig5_training.png" in report


@pytest.mark.slow
def test_closed_loop_stage_writes_tables_and_figures(workspace):
    out = workspace / "results_cl"
    args = ["--checkpoints", str(workspace / "ckpt"), "--data", str(workspace / "data.h5"), "--out", str(out),
            "--only", "sinusoid", "disturbance", "--controllers", "pid", "computed_torque", "--no-progress"]
    assert evaluate.main(args) == 0
    table6 = pd.read_csv(out / "table6.csv", index_col="controller")
    assert set(table6.index) == {get_controller("pid").label, get_controller("computed_torque").label}
    assert (table6[["sinusoid", "disturbance"]] < 5e-3).all().all()
    metrics = pd.read_csv(out / "closed_loop_metrics.csv")
    assert (metrics["force violations"] == 0).all()
    for fig in ("fig6_sinusoid_path.png", "fig7_sinusoid_force1.png", "fig12_disturbance.png",
                "fig13_disturbance_detail.png", "sinusoid_error_log.png", "disturbance_error_log.png"):
        assert (out / fig).stat().st_size > 10_000


@pytest.mark.parametrize("extra, message", [
    (["--only", "bogus"], "unknown --only"),
    (["--controllers", "pdi", "--only", "sinusoid"], "unknown controller(s) ['pdi']; valid: ['hcdrnn_nmpc'"),
    (["--controllers", "mlp_nmpc", "--only", "sinusoid"], "mlp_hp10"),  # a registered id whose checkpoint is absent
])
@pytest.mark.slow
def test_bad_names_exit_2(workspace, capsys, extra, message):
    args = ["--checkpoints", str(workspace / "ckpt"), "--data", str(workspace / "data.h5"),
            "--out", str(workspace / "bad"), "--no-progress", *extra]
    assert evaluate.main(args) == 2
    assert message in capsys.readouterr().err


def test_missing_dataset_exits_2(tmp_path, capsys):
    assert evaluate.main(["--data", str(tmp_path / "none.h5"), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "error:" in capsys.readouterr().err


def test_markdown_table_formats_numbers():
    df = pd.DataFrame({"a": [1.5e-7, 2.0], "b": ["x", None]}, index=pd.Index([1, 2], name="step"))
    text = markdown_table(df)
    assert text.splitlines()[0] == "| step | a | b |"
    assert "1.500e-07" in text and "| 2 | 2 | – |" in text


def test_tables_mark_diverged_runs_instead_of_their_truncated_iae():
    from hcdrnn.control import ClosedLoopResult, StepInfo
    from hcdrnn.experiments.tracking import Run, error_range_table, iae_table, metrics

    def result(n, failure=None):
        pose = torch.zeros(1, n, 6, dtype=torch.float64)
        ref = torch.full_like(pose, 1e-3)
        forces = torch.full_like(pose, 6.0)
        infos = [StepInfo() for _ in range(n)]
        return ClosedLoopResult(torch.arange(n) * 0.01, pose, pose, ref, forces, forces, 0, infos, failure)

    runs = [Run("sinusoid", name, r, metrics(r)) for name, r in (("ok", result(50)), ("bad", result(20, "leg 6")))]
    table = iae_table(runs)
    assert table.loc["ok", "sinusoid"] == pytest.approx(1e-3)
    assert table.loc["bad", "sinusoid"] == "diverged at 0.19 s"
    assert "until divergence at 0.19 s" in error_range_table(runs, "sinusoid").loc["bad", "x"]


def test_effort_table_is_the_mean_force_step_sum():
    from hcdrnn.control import ClosedLoopResult, StepInfo
    from hcdrnn.experiments.tracking import Run, effort_table, metrics

    n = 11
    pose = torch.zeros(1, n, 6, dtype=torch.float64)
    forces = 6.0 + 0.5 * (torch.arange(n, dtype=torch.float64) % 2)[None, :, None].expand(1, n, 6)  # ±0.5 N steps
    r = ClosedLoopResult(torch.arange(n) * 0.01, pose, pose, pose, forces, forces, 0, [StepInfo() for _ in range(n)])
    table = effort_table([Run("sinusoid", "alternating", r, metrics(r))])
    assert table.loc["alternating", "sinusoid"] == pytest.approx(6 * 0.5)


@pytest.mark.slow
def test_shipped_hcdrnn_control_checkpoint_tracks_the_sinusoid():
    """The learned-model NMPC on the shipped H_p = 10 HCDRNN array follows path (27) for 1 s."""
    from pathlib import Path

    from hcdrnn.control import ArrayPredictor, NMPCController, NMPCProblem, iae, run_closed_loop
    from hcdrnn.plant import default_params, inverse_dynamics
    from hcdrnn.plant.trajectories import Trajectory, paper_sinusoid
    from hcdrnn.train import build_from_checkpoint, load_checkpoint

    array = build_from_checkpoint(load_checkpoint(Path(__file__).parents[1] / "checkpoints/hcdrnn_hp10/best.pt"))
    plant, path = default_params(), paper_sinusoid()
    path = Trajectory(path.t[:101], path.pose[:101], path.pose_dot[:101], path.pose_ddot[:101])
    f0 = inverse_dynamics(path.pose[:1], path.pose_dot[:1], path.pose_ddot[:1], plant)
    nmpc = NMPCController(NMPCProblem(ArrayPredictor(array), hp=array.config.hp, solver="gauss_newton"),
                          initial_force=f0)
    result = run_closed_loop(plant, nmpc, path, initial_pose=path.pose[:1], initial_rate=path.pose_dot[:1],
                             stop_on_failure=True)
    assert result.failure is None and result.violations == 0
    assert iae(result)[0, :3].max() < 5e-4


def test_figure5_traces_the_whole_run_and_marks_the_selected_epoch():
    """best.pt holds the prepared array (epoch 0); the figure still shows every epoch of the run
    (last.pt's history) and the selected epoch's own values."""
    from hcdrnn.experiments.prediction import Trained, figure5

    run = [{"epoch": e, "train_mse": 2.0 + e, "val_mse": 1.5 + e, "test_mse": 3.0 + e, "a": 4.0 / e} for e in (1, 2, 3)]
    best = {"epoch": 0, "metrics": {"history": [], "train_mse": 1.0, "val_mse": 0.5, "test_mse": 2.0}}
    fig = figure5(Trained("hcdrnn", best, None, run))
    mse, chaos = fig.axes
    traces = {ln.get_label(): list(ln.get_xdata()) for ln in mse.get_lines()}
    assert traces["train"] == traces["validation"] == traces["test"] == [1, 2, 3]
    stars = [list(ln.get_ydata()) for ln in mse.get_lines() if ln.get_marker() == "*"]
    assert sorted(v for (v,) in stars) == [0.5, 1.0, 2.0]
    assert [list(ln.get_xdata()) for ln in chaos.get_lines() if ln.get_marker() == "o"] == [[1, 2, 3]]


def test_report_setup_text_reads_the_nmpc_bounds_from_the_code(monkeypatch):
    import dataclasses

    from hcdrnn.control.nmpc import NMPCProblem
    from hcdrnn.experiments import run

    assert "Forces in [0, 16] N, |Δu| ≤ 2 N per sample, errors weighed in 0.1 mm (y_scale = 1e-4)." in run._setup()
    assert "eq. (19) with K = 1, η = 0.01." in run._setup()

    @dataclasses.dataclass
    class Other(NMPCProblem):
        u_min: float = 1.0
        u_max: float = 12.0
        du_max: float = 0.5
        y_scale: float = 1e-3
        eta: float = 0.05

    monkeypatch.setattr(run, "NMPCProblem", Other)
    assert "Forces in [1, 12] N, |Δu| ≤ 0.5 N per sample, errors weighed in 1 mm (y_scale = 1e-3)." in run._setup()
    assert "η = 0.05." in run._setup()
