"""The one clock of a truck agent: seconds from a monotonic source with an injectable offset and drift.

Every timed part (control cycle, leases, heartbeats, setpoint sampling) asks ``Clock.now()``; the HIL
gives each truck its own skewed clock with ``Clock(offset_s=..., drift_ppm=...)``.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class Clock:
    """now() = (source() - epoch) * (1 + drift_ppm * 1e-6) + offset_s."""

    def __init__(self, offset_s: float = 0.0, drift_ppm: float = 0.0,
                 source: Callable[[], float] = time.monotonic) -> None:
        self._source = source
        self._epoch = source()
        self.offset_s = offset_s
        self.drift_ppm = drift_ppm

    def now(self) -> float:
        """Current time in seconds on this clock."""
        return (self._source() - self._epoch) * (1.0 + self.drift_ppm * 1e-6) + self.offset_s
