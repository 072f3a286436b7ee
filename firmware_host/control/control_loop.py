"""The control cycle of one truck bus: a timed thread that runs every winch executor, then sends SYNC.

Per period: each executor reads feedback, runs guards, samples its source and sends its RPDO; then
one SYNC makes the drives act and answer with TPDOs; the truck computer's heartbeat goes out at its own
period. Late wake-ups are counted as missed cycles (the schedule skips ahead, never bursts). Bus errors
(send failures, error frames) trip every winch.
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import sys
import threading
import time
from collections import deque

import can

from firmware_host.can.drive import CanNetwork
from firmware_host.control.executor import WinchExecutor
from firmware_host.runtime.clock import Clock
from firmware_host.runtime.scheduling import enter_realtime

log = logging.getLogger(__name__)

_SPIN_S = 0.0002  # sleep until this close to the deadline, then yield-spin
THREAD_JOIN_LIMIT_S = 2.0  # stop() waits this long for the cycle thread to end
_GIL_SWITCH_S = 0.0002


@dataclasses.dataclass(frozen=True)
class CycleStats:
    """Timing of the cycle so far (period errors are |measured period - nominal|)."""

    period_s: float
    cycles: int
    missed: int
    elapsed_s: float
    p50_error_s: float
    p99_error_s: float
    max_error_s: float
    worst_stall_s: float

    @property
    def rate_hz(self) -> float:
        return self.cycles / self.elapsed_s if self.elapsed_s > 0 else 0.0


class ControlLoop:
    """Runs the executors of one bus at a fixed period on the agent clock."""

    def __init__(self, network: CanNetwork, executors: list[WinchExecutor], period_s: float, clock: Clock,
                 host_node_id: int, host_heartbeat_period_s: float, history: int = 200_000,
                 realtime_priority: int | None = None) -> None:
        self.network = network
        self.executors = executors
        self.period_s = period_s
        self.clock = clock
        self.host_node_id = host_node_id
        self.host_heartbeat_period_s = host_heartbeat_period_s
        self.realtime_priority = realtime_priority
        self._periods: deque[float] = deque(maxlen=history)
        self._cycles = self._missed = 0
        self._worst_stall_s = 0.0
        self._started_s = 0.0
        self._last_s: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        # Python hands the GIL over every 5 ms by default: far too coarse for a 2-4 ms cycle.
        sys.setswitchinterval(min(sys.getswitchinterval(), _GIL_SWITCH_S))
        self._thread = threading.Thread(target=self._run, name="rdcr-control-loop", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def last_cycle_s(self) -> float | None:
        """Agent-clock time of the last completed cycle (None before the first)."""
        return self._last_s

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=THREAD_JOIN_LIMIT_S)

    def trip_all(self, guard: str, reason: str) -> None:
        """Latch a fault on every winch of this bus."""
        for executor in self.executors:
            executor.trip(guard, reason)

    def _sleep_until(self, deadline_s: float) -> None:
        while True:
            remaining = deadline_s - self.clock.now()
            if remaining <= 0:
                return
            time.sleep(remaining - _SPIN_S if remaining > _SPIN_S else 0.0)

    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.network.send_message(can_id, data)
        except can.CanError as error:
            self.trip_all("bus_error", f"CAN send of 0x{can_id:03X} failed: {error}")

    def _run(self) -> None:
        if self.realtime_priority is not None:
            enter_realtime(self.realtime_priority)
        deadline = self.clock.now() + self.period_s
        next_heartbeat = deadline
        self._started_s = deadline
        while not self._stop.is_set():
            self._sleep_until(deadline)
            now = self.clock.now()
            late = now - deadline
            if late >= self.period_s:
                skipped = int(late / self.period_s)
                with self._lock:
                    self._missed += skipped
                deadline += skipped * self.period_s
            for executor in self.executors:
                try:
                    executor.cycle(now, self.period_s)
                except can.CanError as error:
                    executor.trip("bus_error", f"CAN send failed: {error}")
                except Exception:  # keep the cycle (and the other winches) alive; the winch is stopped
                    log.exception("winch %s: cycle failed", executor.winch.name)
                    executor.trip("drive_fault", "internal error in the cycle (see log)")
            self._send(0x80, b"")
            if now >= next_heartbeat:
                self._send(0x700 + self.host_node_id, b"\x05")
                next_heartbeat = now + self.host_heartbeat_period_s
            with self._lock:
                if self._last_s is not None:
                    self._periods.append(now - self._last_s)
                    self._worst_stall_s = max(self._worst_stall_s, late)
                self._last_s = now
                self._cycles += 1
            deadline += self.period_s

    def counts(self) -> tuple[int, int, float]:
        """Cycles run, cycles missed and the worst stall (s) since start: cheap, for a periodic status (``stats``
        sorts the whole period history: seconds of it would hold up the cycle)."""
        with self._lock:
            return self._cycles, self._missed, self._worst_stall_s

    def stats(self) -> CycleStats:
        """Timing statistics since start (sorts the period history while the cycle waits: for benchmarks)."""
        with self._lock:
            errors = sorted(abs(p - self.period_s) for p in self._periods)
            elapsed = (self._last_s or self._started_s) - self._started_s
            cycles, missed, stall = self._cycles, self._missed, self._worst_stall_s
        if not errors:
            return CycleStats(self.period_s, cycles, missed, elapsed, 0.0, 0.0, 0.0, stall)
        p99 = errors[min(len(errors) - 1, int(0.99 * len(errors)))]
        return CycleStats(self.period_s, cycles, missed, elapsed, statistics.median(errors), p99,
                          errors[-1], stall)


class ErrorFrameListener(can.Listener):
    """Trips the loop's winches on CAN error frames (bus-off, error passive...)."""

    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.loop.trip_all("bus_error", f"CAN error frame 0x{msg.arbitration_id:08X}")
