"""SIGTERM and SIGINT noted without locks, for a service's main thread to wait on.

A handler that sets a ``threading.Event`` the main thread waits on can deadlock: the signal often lands
on another thread, the main thread runs the Python handler only when its wait times out, at a moment
when it holds the Event's own lock again, and ``set()`` then waits for that lock forever (an agent
outlived its SIGTERM that way in CI). ``signal.sigtimedwait`` avoids handlers but returns a bogus
signal after a SIGSTOP/SIGCONT (CPython 3.11, measured). So the C-level handler writes each signal's
number to a wakeup socket (``signal.set_wakeup_fd``), the Python-level handler does nothing, and
``StopSignals.wait`` selects on the socket.
"""

from __future__ import annotations

import select
import signal
import socket
import time
from types import FrameType

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _noted(signum: int, frame: FrameType | None) -> None:
    """The Python-level handler: nothing to do, the wakeup socket already has the signal's number."""


class StopSignals:
    """From construction (in the main thread) to ``close``: SIGTERM and SIGINT end ``wait``."""

    def __init__(self) -> None:
        self._reader, self._writer = socket.socketpair()
        for end in (self._reader, self._writer):
            end.setblocking(False)
        self._previous_fd = signal.set_wakeup_fd(self._writer.fileno(), warn_on_full_buffer=False)
        self._previous = {signum: signal.signal(signum, _noted) for signum in STOP_SIGNALS}

    def wait(self, timeout_s: float) -> bool:
        """True once SIGTERM or SIGINT arrived, False after ``timeout_s`` (other signals are ignored)."""
        deadline_s = time.monotonic() + timeout_s
        while (left_s := deadline_s - time.monotonic()) > 0:
            readable, _, _ = select.select([self._reader], [], [], left_s)
            if readable and any(number in STOP_SIGNALS for number in self._reader.recv(256)):
                return True
        return False

    def close(self) -> None:
        """Restore the previous handlers and wakeup descriptor."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        signal.set_wakeup_fd(self._previous_fd)
        self._reader.close()
        self._writer.close()
