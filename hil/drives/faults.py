"""Fault injection for the emulated drives: frame-level faults of a bus host and named drive faults.

``FrameFaults`` sits between a ``DriveHost``'s drives and its bus: it drops, delays or silences the
frames the drives send, and can make the host deaf (bus-off). ``inject`` applies one named fault
(the vocabulary shared by tests and the world process's command channel) to a drive host.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import threading
from typing import TYPE_CHECKING, Any

import can

if TYPE_CHECKING:
    from hil.drives.drive import DriveHost

FAULT_KINDS = (
    "drive_fault", "encoder_jump", "position_loss", "drop_frames", "delay_frames", "silence",
    "bus_off", "sto", "jam", "load_torque", "power_cycle", "clear",
)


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


def inject(host: DriveHost, node_id: int, kind: str, **params: Any) -> None:
    """Apply one named fault to the drive ``node_id`` on ``host`` (frame faults hit the whole bus).

    Kinds: drive_fault [code], encoder_jump delta_counts, position_loss, drop_frames count [cob_ids],
    delay_frames delay_s, silence [on], bus_off, sto [on], jam [on], load_torque torque_permille, power_cycle,
    clear.
    """
    if kind not in FAULT_KINDS:
        raise ValueError(f"unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")
    drive = host.drives.get(node_id)
    if drive is None:
        raise ValueError(f"no drive with node id {node_id} on this bus")
    faults = host.faults
    if kind == "drive_fault":
        drive.inject_fault(int(params.get("code", 0x1000)))
    elif kind == "encoder_jump":
        drive.jump_encoder(int(params["delta_counts"]))
    elif kind == "position_loss":
        drive.lose_position()
    elif kind == "drop_frames":
        faults.drop_cob_ids = frozenset(int(c) for c in params.get("cob_ids", ()))
        faults.drop_count = int(params["count"])
    elif kind == "delay_frames":
        faults.delay_s = float(params["delay_s"])
    elif kind == "silence":
        faults.silent = bool(params.get("on", True))
    elif kind == "bus_off":
        host.bus.send(can.Message(is_error_frame=True, arbitration_id=0x20000080, data=bytes(8)))
        faults.silent = faults.deaf = True
    elif kind == "sto":
        drive.set_sto(bool(params.get("on", True)))
    elif kind == "jam":
        drive.set_jammed(bool(params.get("on", True)))
    elif kind == "load_torque":
        drive.set_load_torque(float(params["torque_permille"]))
    elif kind == "power_cycle":
        drive.power_cycle()
    elif kind == "clear":
        faults.clear()
