"""TensorBoard event files that stay in order across kill-and-resume.

TensorBoard reads the event files of a run directory in the order of their names,
``events.out.tfevents.<second>.<host>.<pid>.<n>``, not in the order they were written. A resumed run
relies on that order: its file starts with a purge marker at ``purge_step`` that hides what a killed
run logged after its last checkpoint, so it has to be read after every earlier file. When a restart
follows within the same second (a job scheduler restarting a killed run at once), the names compare
by host and by the pid *as text* ("10002" < "9998"), and a later run's file can be read first: the
earlier file's steps then look like a restart of their own and purge what the later run wrote.

:func:`open_summary_writer` therefore waits, before it creates the new file, until the clock is past
the newest second named in the directory (under a second for a quick restart, nothing otherwise), so
the new name sorts after every existing one whatever the host and pid.
"""

from __future__ import annotations

import re
import time
import warnings
from pathlib import Path
from typing import Any

__all__ = ["MAX_CLOCK_WAIT_S", "newest_event_second", "open_summary_writer"]

# Longest wait for the clock to pass the newest event file's second; a file dated further ahead comes
# from a clock that runs ahead of this one, and waiting for it would stall the run.
MAX_CLOCK_WAIT_S = 2.0

_EVENT_NAME = re.compile(r"events\.out\.tfevents\.(\d+)\.")


def newest_event_second(logdir: str | Path) -> int | None:
    """The newest ``<second>`` in the names of the event files directly in ``logdir`` (None: none)."""
    logdir = Path(logdir)
    if not logdir.is_dir():
        return None
    seconds = [int(m.group(1)) for p in logdir.iterdir() if (m := _EVENT_NAME.match(p.name))]
    return max(seconds, default=None)


def open_summary_writer(logdir: str | Path, purge_step: int) -> Any:
    """A :class:`~torch.utils.tensorboard.SummaryWriter` on ``logdir`` whose event file sorts after
    every event file already there, starting with a purge of the steps ``>= purge_step``."""
    from torch.utils.tensorboard import SummaryWriter

    newest = newest_event_second(logdir)
    if newest is not None:
        ahead = newest + 1 - time.time()
        if ahead > MAX_CLOCK_WAIT_S:
            warnings.warn(
                f"{logdir}: an event file is dated {ahead:.0f} s ahead of this clock; TensorBoard may "
                "read this run's events before it and show steps that a resume replaced", stacklevel=2,
            )
        else:
            while int(time.time()) <= newest:
                time.sleep(max(newest + 1 - time.time(), 0.001))
    return SummaryWriter(str(logdir), purge_step=purge_step)
