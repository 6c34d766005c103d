"""Shared test setup."""

import multiprocessing as mp
from pathlib import Path

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def single_thread():
    """Tiny tensors run fastest on one thread, and a busy machine makes extra threads spin."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# imported once by the fork server of ``fork_python``, before any process it forks: most of a fresh
# interpreter's start (torch._dynamo: torch's optimizers import it on first use); never hcdrnn
FORK_PRELOAD = ["torch", "torch._dynamo"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def fork_python():
    """``start(code, log, env=None) -> multiprocessing.Process``: ``code`` run as a script (its own
    globals, ``__name__ == "__main__"``) in a new process, in the repository root (first on
    ``sys.path``), with ``env`` added to its environment, its stdout and stderr in the file ``log``.
    The process is forked from a server that holds only :data:`FORK_PRELOAD`: it starts in a fraction
    of a fresh interpreter's time and imports everything else (hcdrnn included) itself, in the order
    ``code`` does."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(FORK_PRELOAD)

    def start(code: str, log: Path, env: dict[str, str] | None = None) -> mp.Process:
        run = (f"import os, sys\nfd = os.open({str(log)!r}, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)\n"
               f"os.dup2(fd, 1)\nos.dup2(fd, 2)\nos.chdir({str(ROOT)!r})\nsys.path.insert(0, {str(ROOT)!r})\n"
               f"os.environ.update({env or {}!r})\nexec(compile({code!r}, 'script', 'exec'), {{'__name__': '__main__'}})\n")
        proc = ctx.Process(target=exec, args=(run, {}))
        proc.start()
        return proc

    return start
