"""Frame-level faults of an emulated drive host's bus (``hil.drives.injection`` names every fault).

``FrameFaults`` sits between a ``DriveHost``'s drives and its bus: it drops, delays or silences the
frames the drives send, and can make the host deaf (bus-off).
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import threading

import can


@dataclasses.dataclass
class FrameFaults:
    """Frame-level faults applied to every frame a drive host sends."""

    drop_count: int = 0  # drop this many of the next frames matching drop_cob_ids (all if empty)
    drop_cob_ids: frozenset[int] = frozenset()
    delay_s: float = 0.0
    silent: bool = False  # send nothing, heartbeat included
    deaf: bool = False  # receive nothing

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._sequence = itertools.count()

    def outgoing(self, msg: can.Message, now_s: float) -> list[can.Message]:
        """The frames to put on the bus now for one frame a drive wants to send."""
        with self._lock:
            if self.silent:
                return []
            if self.drop_count > 0 and (not self.drop_cob_ids or msg.arbitration_id in self.drop_cob_ids):
                self.drop_count -= 1
                return []
            if self.delay_s > 0.0:
                heapq.heappush(self._delayed, (now_s + self.delay_s, next(self._sequence), msg))
                return []
            return [msg]

    def due(self, now_s: float) -> list[can.Message]:
        """Delayed frames whose time has come."""
        with self._lock:
            ready = []
            while self._delayed and self._delayed[0][0] <= now_s:
                ready.append(heapq.heappop(self._delayed)[2])
            return ready

    def clear(self) -> None:
        """Remove every frame-level fault."""
        with self._lock:
            self.drop_count, self.drop_cob_ids, self.delay_s = 0, frozenset(), 0.0
            self.silent = self.deaf = False
