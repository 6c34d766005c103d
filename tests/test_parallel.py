"""hcdrnn.parallel.run_tasks: the local (sequential, process pool) and Ray backends agree; retries; failures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hcdrnn.errors import ConfigError
from hcdrnn.parallel import TaskOutcome, run_tasks


def square_sum(payload: dict) -> dict:
    """Deterministic: the same in every process."""
    import torch

    g = torch.Generator().manual_seed(payload["seed"])
    x = torch.randn(payload["n"], generator=g, dtype=torch.float64)
    return {"sum": float((x * x).sum()), "threads": torch.get_num_threads()}


def flaky(payload: dict) -> str:
    """Fails on the first call per marker file, succeeds afterwards (attempts counted across processes)."""
    marker = Path(payload["marker"])
    with open(marker, "a") as f:
        f.write("x")
    if marker.stat().st_size == 1:
        raise RuntimeError("first try fails")
    return payload["name"]


def sometimes_broken(payload: dict) -> int:
    if payload["fail"]:
        raise ValueError(f"bad payload {payload['i']}")
    return payload["i"] * 10


def crash(payload: dict) -> int:
    if payload["crash"]:
        os._exit(3)  # the worker dies without an exception
    return payload["i"]


TASKS = {f"t{i}": {"seed": i, "n": 50 + i} for i in range(5)}
LOCAL = [("local", 1), ("local", 2)]


def _run(backend, mc, fn, tasks, **kw):
    return run_tasks(fn, tasks, backend=backend, max_concurrent=mc, progress=False, **kw)


@pytest.mark.slow
def test_backends_agree(ray_session):
    reference = {k: square_sum(p)["sum"] for k, p in TASKS.items()}
    for backend, mc in [*LOCAL, ("ray", 2)]:
        out = _run(backend, mc, square_sum, TASKS)
        assert list(out) == list(TASKS), backend  # keyed, in the input order
        assert all(isinstance(o, TaskOutcome) and o.ok and o.attempts == 1 for o in out.values())
        assert {k: o.value["sum"] for k, o in out.items()} == reference, (backend, mc)
        if mc > 1:
            assert all(o.value["threads"] == 1 for o in out.values())


@pytest.mark.parametrize("backend,mc", [*LOCAL, ("ray", 2)])
@pytest.mark.slow
def test_retry_then_success(backend, mc, tmp_path, request):
    if backend == "ray":
        request.getfixturevalue("ray_session")
    tasks = {f"f{i}": {"marker": str(tmp_path / f"m{i}"), "name": f"n{i}"} for i in range(3)}
    out = _run(backend, mc, flaky, tasks, retries=1)
    assert [o.value for o in out.values()] == ["n0", "n1", "n2"]
    assert all(o.ok and o.attempts == 2 for o in out.values())
    out = _run(backend, mc, flaky, {"again": {"marker": str(tmp_path / "z"), "name": "z"}}, retries=0)
    assert not out["again"].ok and out["again"].error == "RuntimeError: first try fails"


@pytest.mark.parametrize("backend,mc", [*LOCAL, ("ray", 2)])
@pytest.mark.slow
def test_failure_reported_others_finish(backend, mc, request):
    if backend == "ray":
        request.getfixturevalue("ray_session")
    tasks = {f"k{i}": {"i": i, "fail": i == 1} for i in range(4)}
    out = _run(backend, mc, sometimes_broken, tasks, retries=1)
    assert [o.ok for o in out.values()] == [True, False, True, True]
    assert out["k1"].error == "ValueError: bad payload 1" and out["k1"].attempts == 2
    assert "ValueError" in out["k1"].traceback
    assert [out[k].value for k in ("k0", "k2", "k3")] == [0, 20, 30]


@pytest.mark.slow
def test_worker_crash_local_pool():
    tasks = {f"c{i}": {"i": i, "crash": i == 2} for i in range(4)}
    out = _run("local", 2, crash, tasks, retries=1)
    assert [o.ok for o in out.values()] == [True, True, False, True]
    assert out["c2"].attempts == 2 and "died" in out["c2"].error
    assert [out[k].value for k in ("c0", "c1", "c3")] == [0, 1, 3]


@pytest.mark.slow
def test_worker_crash_ray(ray_session):
    tasks = {f"c{i}": {"i": i, "crash": i == 1} for i in range(3)}
    out = _run("ray", 2, crash, tasks, retries=1)
    assert [o.ok for o in out.values()] == [True, False, True]
    assert out["c1"].attempts == 2 and out["c1"].error


def test_bad_arguments():
    with pytest.raises(ConfigError, match="local"):
        run_tasks(square_sum, TASKS, backend="dask")
    with pytest.raises(ConfigError, match="max_concurrent"):
        run_tasks(square_sum, TASKS, max_concurrent=0)
    assert run_tasks(square_sum, {}, progress=False) == {}


def thread_counts(payload: dict) -> tuple[int, list[int]]:
    import numpy  # noqa: F401 - BLAS is loaded with NumPy
    import torch
    from threadpoolctl import threadpool_info

    return torch.get_num_threads(), [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_pool_workers_run_torch_and_blas_on_one_thread():
    out = run_tasks(thread_counts, {"a": {}, "b": {}}, backend="local", max_concurrent=2)
    for outcome in out.values():
        assert outcome.ok, outcome.error
        torch_threads, blas = outcome.value
        assert torch_threads == 1 and blas and all(n == 1 for n in blas)
