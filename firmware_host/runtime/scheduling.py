"""Real-time scheduling (SCHED_FIFO) for the services' time-critical threads, best effort.

A thread's policy is inherited by the threads it starts: ``realtime_threads`` wraps the start of a
group of threads (the CAN notifier, a Zenoh session and the fleet link's threads), ``enter_realtime``
makes the calling thread real-time for good, ``enter_realtime_process`` a whole process (the
coordinator with ``--realtime-priority``). Needs CAP_SYS_NICE or RLIMIT_RTPRIO (systemd
``LimitRTPRIO``); refused, it logs and leaves the scheduling as it was. No CAN or Zenoh here.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)


def enter_realtime(priority: int) -> bool:
    """SCHED_FIFO for the calling thread and the threads it creates from now on (what systemd's
    CPUSchedulingPolicy=fifo gives a service). Logs and returns False when not permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as error:
        log.warning("no real-time priority %d (%s): running best-effort", priority, error)
        return False
    return True


@contextlib.contextmanager
def realtime_threads(priority: int | None) -> Iterator[None]:
    """Within the block the calling thread is SCHED_FIFO ``priority`` (None: unchanged), so the threads it
    starts there inherit it; its own scheduling is restored after. Best effort, like ``enter_realtime``."""
    restore = None
    if priority is not None:
        restore = os.sched_getscheduler(0), os.sched_getparam(0)
        if not enter_realtime(priority):
            restore = None
    try:
        yield
    finally:
        if restore is not None:
            os.sched_setscheduler(0, *restore)


def enter_realtime_process(priority: int) -> None:
    """SCHED_FIFO for this thread, the threads it starts and those already running (numpy's BLAS workers:
    a best-effort one would hold up a real-time caller)."""
    if not enter_realtime(priority):
        return
    for task in Path("/proc/self/task").iterdir():
        with contextlib.suppress(OSError):
            os.sched_setscheduler(int(task.name), os.SCHED_FIFO, os.sched_param(priority))
