"""The project's one execution backend: run many independent tasks locally or on a Ray cluster.

    from hcdrnn.parallel import run_tasks
    outcomes = run_tasks(fn, {"a": payload_a, "b": payload_b}, backend="local", max_concurrent=2)
    outcomes["a"].ok, outcomes["a"].value, outcomes["b"].error      # keyed, in the input order

``fn(payload)`` must be a picklable module-level function (it runs in other processes); its payloads
and return values must be picklable too. Backends:

``"local"``
    ``max_concurrent=1`` (or a single task): in this process, one task after the other. Otherwise a
    :class:`~concurrent.futures.ProcessPoolExecutor` of ``max_concurrent`` workers (default
    ``os.cpu_count()``) started with the ``"spawn"`` context (forking a process that has run torch is
    unsafe); every worker runs torch and NumPy's BLAS on one thread (:func:`limit_threads`).
``"ray"``
    Ray remote tasks (``pip install .[ray]``), at most ``max_concurrent`` in flight. Connects to
    ``ray_address`` when given (``"auto"`` or ``HOST:PORT`` of a cluster started with ``ray start
    --head``), otherwise starts a local Ray with ``max_concurrent`` (default ``os.cpu_count()``) CPUs,
    unless Ray is already initialised. A Ray session started here is left running for later calls in
    this process (``ray.shutdown()`` ends it).

A failing task (an exception in ``fn``, or its worker process dying) is retried ``retries`` times and
then reported as a :class:`TaskOutcome` with ``error`` set; it never stops the other tasks. On the
local pool a dying worker breaks the whole pool: the tasks that were running in it are then re-run one
at a time, each in a fresh single-worker process, so that the crash is charged to the task that
caused it (only those isolated runs count as its attempts). ``KeyboardInterrupt`` is not caught.
"""

from __future__ import annotations

import os
import time
import traceback as _traceback
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from hcdrnn.errors import ConfigError

__all__ = ["BACKENDS", "TaskOutcome", "run_tasks"]

BACKENDS = ("local", "ray")


@dataclass
class TaskOutcome:
    """What became of one task."""

    key: str  # the task's key
    value: Any = None  # fn's return value on success
    error: str | None = None  # "ExcType: message" of the last failure, None on success
    attempts: int = 1  # tries made (1 = succeeded or failed at the first)
    traceback: str | None = None  # formatted traceback of the last failure (where available)
    seconds: float = 0.0  # wall time of the last attempt

    @property
    def ok(self) -> bool:
        return self.error is None


def _describe(exc: BaseException) -> str:
    msg = str(exc).strip()
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def limit_threads(threads: int = 1) -> None:
    """Run torch's intra-op pool and NumPy's BLAS on ``threads`` threads in this process.

    The NMPC's and the networks' operations are many and small: one thread is faster and keeps the
    numbers independent of the machine. NumPy's OpenBLAS otherwise starts one thread per core, and
    two such processes on two cores oversubscribe them (an MLP-NMPC step slowed 7x in a loaded run).
    """
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(limits=threads, user_api="blas")


def _call(fn: Callable[[Any], Any], payload: Any) -> tuple[bool, Any, str | None, float]:
    """Run ``fn(payload)``; never raises (but KeyboardInterrupt): ``(ok, value or error, traceback, seconds)``."""
    t0 = time.perf_counter()
    try:
        value = fn(payload)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - reported in the outcome, never raised
        return False, _describe(exc), _traceback.format_exc(), time.perf_counter() - t0
    return True, value, None, time.perf_counter() - t0


def _worker_call(fn: Callable[[Any], Any], payload: Any) -> tuple[bool, Any, str | None, float]:
    """:func:`_call` in a pool or Ray worker (one torch thread)."""
    limit_threads()
    return _call(fn, payload)


def _check_args(tasks: Mapping[str, Any], backend: str, max_concurrent: int | None, retries: int) -> None:
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r}; choose one of {list(BACKENDS)}")
    if max_concurrent is not None and (not isinstance(max_concurrent, int) or max_concurrent < 1):
        raise ConfigError(f"max_concurrent must be a positive integer or None, got {max_concurrent!r}")
    if not isinstance(retries, int) or retries < 0:
        raise ConfigError(f"retries must be an integer >= 0, got {retries!r}")
    bad = [k for k in tasks if not isinstance(k, str)]
    if bad:
        raise ConfigError(f"task keys must be strings, got {bad[:3]!r}")


def _record(done: dict, key: str, result: tuple, attempts: int, retries: int) -> bool:
    """Store the outcome of one attempt ``(ok, value or error, traceback, seconds)`` in ``done``;
    False (nothing stored) when it failed and ``retries`` allow another attempt."""
    ok, value, tb, secs = result
    if ok:
        done[key] = TaskOutcome(key, value=value, attempts=attempts, seconds=secs)
    elif attempts <= retries:
        return False
    else:
        done[key] = TaskOutcome(key, error=value, attempts=attempts, traceback=tb, seconds=secs)
    return True


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Mapping[str, Any],
    *,
    backend: str = "local",
    max_concurrent: int | None = None,
    ray_address: str | None = None,
    retries: int = 1,
    progress: bool = True,
    desc: str = "tasks",
) -> dict[str, TaskOutcome]:
    """Run ``fn(payload)`` for every ``key: payload`` of ``tasks``; return ``{key: TaskOutcome}`` in input order.

    Raises
    ------
    ConfigError
        For an unknown backend, a bad ``max_concurrent``/``retries``, or ``backend="ray"`` without Ray
        installed. Failures of the tasks themselves are never raised: they are in the outcomes.
    """
    _check_args(tasks, backend, max_concurrent, retries)
    if not tasks:
        return {}
    from tqdm.auto import tqdm

    bar = tqdm(total=len(tasks), desc=desc, unit="task", disable=not progress)
    try:
        if backend == "ray":
            done = _run_ray(fn, tasks, max_concurrent, ray_address, retries, bar)
        elif (max_concurrent or os.cpu_count() or 1) == 1 or len(tasks) == 1:
            done = _run_sequential(fn, tasks, retries, bar)
        else:
            done = _run_pool(fn, tasks, max_concurrent or os.cpu_count() or 1, retries, bar)
    finally:
        bar.close()
    return {key: done[key] for key in tasks}


def _finish(bar: Any, outcome: TaskOutcome) -> None:
    bar.update(1)
    if not outcome.ok:
        bar.set_postfix_str(f"{outcome.key} failed", refresh=False)


def _run_sequential(fn, tasks, retries, bar) -> dict[str, TaskOutcome]:
    done: dict[str, TaskOutcome] = {}
    for key, payload in tasks.items():
        for attempt in range(1, retries + 2):
            if _record(done, key, _call(fn, payload), attempt, retries):
                break
        _finish(bar, done[key])
    return done


def _new_pool(workers: int):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=limit_threads)


def _run_pool(fn, tasks, workers, retries, bar) -> dict[str, TaskOutcome]:
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    workers = min(workers, len(tasks))
    done: dict[str, TaskOutcome] = {}
    attempts = dict.fromkeys(tasks, 0)
    queue = deque(tasks)  # keys still to submit (retries go to the back)
    suspects: list[str] = []  # running in a pool that broke: re-run in isolation below
    pool = _new_pool(workers)
    running: dict[Any, str] = {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                key = queue.popleft()
                try:
                    running[pool.submit(_worker_call, fn, tasks[key])] = key
                except BrokenProcessPool:
                    queue.appendleft(key)
                    break
            if not running:  # the pool broke before anything could be submitted
                pool.shutdown(wait=False, cancel_futures=True)
                pool = _new_pool(workers)
                continue
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            broken = False
            for fut in finished:
                key = running.pop(fut)
                exc = fut.exception()
                if isinstance(exc, BrokenProcessPool):
                    suspects.append(key)
                    broken = True
                    continue
                attempts[key] += 1
                if exc is not None:  # e.g. the result could not be pickled
                    ok, value, tb, secs = False, _describe(exc), None, 0.0
                else:
                    ok, value, tb, secs = fut.result()
                if not _record(done, key, (ok, value, tb, secs), attempts[key], retries):
                    queue.append(key)  # failed, with a retry left
                    continue
                _finish(bar, done[key])
            if broken:  # every future of a broken pool fails: collect them all, start a fresh pool
                for fut, key in list(running.items()):
                    suspects.append(key)
                running.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = _new_pool(workers)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    for key in suspects:  # one fresh process per try: a crash is the task's own
        for attempt in range(1, retries + 2):
            iso = _new_pool(1)
            try:
                ok, value, tb, secs = iso.submit(_worker_call, fn, tasks[key]).result()
            except BrokenProcessPool:
                ok, value, tb, secs = False, "WorkerCrashedError: the worker process died while running the task", None, 0.0
            except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                ok, value, tb, secs = False, _describe(exc), None, 0.0
            finally:
                iso.shutdown(wait=True, cancel_futures=True)
            if _record(done, key, (ok, value, tb, secs), attempt, retries):
                break
        _finish(bar, done[key])
    return done


def _ray_init(max_concurrent: int | None, ray_address: str | None):
    try:
        import ray
    except ImportError:
        raise ConfigError("backend 'ray' needs Ray: install the ray extra: pip install .[ray]") from None
    if not ray.is_initialized():
        if ray_address is not None:
            ray.init(address=ray_address, logging_level="warning")
        else:
            ray.init(num_cpus=max_concurrent or os.cpu_count() or 1, include_dashboard=False,
                     logging_level="warning", log_to_driver=False)
    return ray


def _run_ray(fn, tasks, max_concurrent, ray_address, retries, bar) -> dict[str, TaskOutcome]:
    ray = _ray_init(max_concurrent, ray_address)
    limit = max_concurrent or max(int(ray.cluster_resources().get("CPU", 1)), 1)
    remote = ray.remote(num_cpus=1, max_retries=0)(_worker_call)
    fn_ref = ray.put(fn)
    done: dict[str, TaskOutcome] = {}
    attempts = dict.fromkeys(tasks, 0)
    queue = deque(tasks)
    running: dict[Any, str] = {}
    try:
        while queue or running:
            while queue and len(running) < limit:
                key = queue.popleft()
                running[remote.remote(fn_ref, tasks[key])] = key
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                key = running.pop(ref)
                attempts[key] += 1
                try:
                    ok, value, tb, secs = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - worker crashed, object lost, unpicklable result
                    ok, value, tb, secs = False, _describe(exc).splitlines()[0], None, 0.0
                if not _record(done, key, (ok, value, tb, secs), attempts[key], retries):
                    queue.append(key)  # failed, with a retry left
                    continue
                _finish(bar, done[key])
    except BaseException:
        for ref in running:
            ray.cancel(ref, force=True)
        raise
    return done
