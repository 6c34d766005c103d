"""REPORT.md's target sections computed from known tables and runs."""

from __future__ import annotations

from types import SimpleNamespace

import pandas as pd

from hcdrnn.experiments import run


def test_prediction_targets_compare_the_best_member_and_the_hcdrnn_with_the_best_arx():
    cols = ["test 1", "planning 1"]
    scores = pd.DataFrame([[2.0, 4.0], [1.0, 5.0], [3.0, 3.0], [2.5, 8.0], [9.0, 9.0]], columns=cols,
                          index=["HCDRNN (n=7)", "GRU", "ARX n_y=4, n_u=4 (zoo's window)", "ARX n_y=2, n_u=3 (best window on validation)",
                                 "persistence"])
    text = run._prediction_targets(scores, {"hcdrnn": None, "gru": None})
    # best member (1, 4) against the best ARX (2.5, 3): 0.4 met, 1.3333 missed; HCDRNN (2, 4): 0.8, 1.3333
    assert "- best zoo member ≤ best ARX: missed in 1 of 2 columns, by up to 33.33% (ratios 0.4, 1.3333)" in text
    assert "- HCDRNN (n=7) ≤ best ARX: missed in 1 of 2 columns, by up to 33.33% (ratios 0.8, 1.3333)" in text
    scores.loc["GRU"] = [1.0, 2.0]
    assert "- best zoo member ≤ best ARX: met (ratios 0.4, 0.66667)" in run._prediction_targets(scores, {"gru": None})


def _run(exp, ctrl, iae, effort, violations=0, fallbacks=0, failure=None):
    metrics = {"IAE xyz": iae, "effort |dF| (N)": effort, "force violations": violations, "fallbacks": fallbacks}
    return SimpleNamespace(experiment=exp, controller=ctrl, metrics=metrics, result=SimpleNamespace(failure=failure))


def test_closed_loop_targets_table_has_the_ratios_and_verdicts():
    runs = [_run("sinusoid", "hcdrnn_nmpc", 2e-6, 0.3), _run("sinusoid", "pid", 4e-4, 0.4),
            _run("sinusoid", "oracle_nmpc", 1e-7, 0.2), _run("sinusoid", "arx_mpc", 1e-6, 0.3),
            _run("step", "hcdrnn_nmpc", 8e-4, 1.0, violations=2, fallbacks=1), _run("step", "pid", 1e-3, 1.0)]
    text = run._closed_loop_targets(runs)
    assert "| sinusoid | 0.005 (met) | 1.5 | 0, 0 | 20 | 2 |" in text
    assert "| step | 0.8 (missed, 8×) | – | 2, 1 | – | – |" in text
    assert run._closed_loop_targets([_run("sinusoid", "pid", 4e-4, 0.4)]) == ""  # no HCDRNN-NMPC run
