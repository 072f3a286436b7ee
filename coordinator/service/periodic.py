"""A daemon thread that calls one function every period until closed; its exceptions are logged, never raised."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

THREAD_JOIN_LIMIT_S = 2.0  # close() waits this long for the thread to end


class PeriodicThread:
    """Calls ``tick()`` every ``period_s`` on a daemon thread named ``name`` from ``start()`` to ``close()``.

    An exception in ``tick`` is logged to ``log`` with ``what`` and the thread goes on (it must not end).
    """

    def __init__(self, name: str, period_s: float, tick: Callable[[], None], log: logging.Logger, what: str) -> None:
        self.period_s = period_s
        self._tick = tick
        self._log = log
        self._what = what
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        """Start calling ``tick``."""
        self._thread.start()

    def close(self) -> None:
        """Stop: the thread ends after the tick it is in (waited for up to THREAD_JOIN_LIMIT_S)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=THREAD_JOIN_LIMIT_S)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self._tick()
            except Exception:
                self._log.exception("%s failed", self._what)
