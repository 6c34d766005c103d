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


class ForkedPython:
    """Python scripts in new processes forked from one server that has imported :attr:`PRELOAD` (most
    of a fresh interpreter's start; ``torch._dynamo``: torch's optimizers import it on first use).
    A process starts in a fraction of a fresh interpreter's time and imports everything else
    (hcdrnn included) itself, in the order its script does."""

    PRELOAD = ["torch", "torch._dynamo"]

    def __init__(self, root: Path):
        self.root = root
        self.ctx = mp.get_context("forkserver")
        self.ctx.set_forkserver_preload(self.PRELOAD)

    def start(self, code: str, log: Path, env: dict[str, str] | None = None, stdout: Path | None = None) -> mp.Process:
        """Run ``code`` as a script (its own globals, ``__name__ == "__main__"``) from the repository
        root (first on ``sys.path``), with ``env`` added to its environment, its stderr in the file
        ``log``, its stdout there too or in the file ``stdout``."""
        run = (f"import os, sys\nmode = os.O_WRONLY | os.O_CREAT | os.O_TRUNC\n"
               f"os.dup2(os.open({str(log)!r}, mode), 2)\n"
               f"os.dup2(os.open({str(stdout)!r}, mode) if {stdout is not None} else 2, 1)\n"
               f"os.chdir({str(self.root)!r})\nsys.path.insert(0, {str(self.root)!r})\n"
               f"os.environ.update({env or {}!r})\n"
               f"exec(compile({code!r}, 'script', 'exec'), {{'__name__': '__main__'}})\n")
        proc = self.ctx.Process(target=exec, args=(run, {}))
        proc.start()
        return proc

    @staticmethod
    def wait(proc: mp.Process, timeout: float) -> int | None:
        """``proc``'s exit status (negative: the signal that ended it); None if it ran past ``timeout``
        seconds (then it is killed)."""
        proc.join(timeout)
        if proc.exitcode is None:
            proc.kill()
            proc.join()
            return None
        return proc.exitcode


@pytest.fixture(scope="session")
def fork_python() -> ForkedPython:
    return ForkedPython(Path(__file__).resolve().parents[1])


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray (2 CPUs) for every test that needs one, shut down at the end of the session."""
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, logging_level="warning", log_to_driver=False)
    yield ray
    ray.shutdown()
