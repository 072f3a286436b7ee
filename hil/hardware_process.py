"""How a process of emulated hardware runs (the world, the link proxies): scheduling and its flag."""

from __future__ import annotations

import argparse
import sys

from firmware_host.runtime.scheduling import enter_realtime

DEFAULT_REALTIME_PRIORITY = 30  # above an agent's control loop (the example truck files suggest 20)
GIL_SWITCH_S = 0.0005  # a drive thread woken by a frame waits at most this long for another thread's turn


def enter_world_process(realtime_priority: int) -> None:
    """Scheduling of a world process, before it starts threads: a short GIL switch interval and SCHED_FIFO
    ``realtime_priority`` for every thread (0 or not permitted: best effort)."""
    sys.setswitchinterval(GIL_SWITCH_S)
    if realtime_priority > 0:
        enter_realtime(realtime_priority)


def add_realtime_argument(parser: argparse.ArgumentParser, default: int = DEFAULT_REALTIME_PRIORITY) -> None:
    """The ``--realtime-priority`` option of a world process (the drives and the plant, or the link proxies)."""
    parser.add_argument("--realtime-priority", type=int, default=default, choices=range(100),
                        metavar="0-99", help="SCHED_FIFO priority of every thread of this emulated hardware, 0 for "
                        "best effort (default %(default)s)")
