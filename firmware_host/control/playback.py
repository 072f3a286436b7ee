"""Playback of one winch's streamed trajectory within its movement authority: the fleet setpoint source.

The coordinator streams a winch's cable-space trajectory in chunks (``TrajectoryChunk``) and grants
movement authority (``Authority``: until T_a, ramp R, in this truck's clock). The control cycle samples
``TrajectoryPlayback.sample(t)``:

- before the first authority arrives, the winch holds the trajectory's first sample (moves start at rest);
- up to T_a the trajectory plays at nominal timing; past it, path time follows the deterministic stop
  ramp of ``timescale.path_time``: every truck applies the same T_a and R to its own part of one path,
  so the end-effector decelerates on that path with no message exchanged;
- authority is extended only while T_a has not passed (once a ramp starts it is irrevocable, so every
  truck finishes the same ramp), and may be pulled in (a stop), with the same ramp or a shorter one (the
  quick ramp of an e-stop or a fault), never a longer one; a pull-in heard after its instant is caught
  up: the ramp starts now, shortened to end where it would have (``timescale.catch_up_ramp_s``);
- after the final sample the winch holds the final length; outside the streamed samples ``None`` is
  returned and the executor holds the winch by itself (a local stop: the fault is reported).
"""

from __future__ import annotations

import threading

from firmware_host.control.setpoints import Setpoint
from firmware_host.control.trajectory import HermiteTrajectory
from firmware_host.errors import TruckError
from firmware_host.wire.timescale import catch_up_ramp_s, path_time

# How late (truck clock) the first authority may arrive after the trajectory's start and still begin.
LATE_AUTHORITY_TOLERANCE_S = 0.02


class PlaybackError(TruckError, ValueError):
    """A chunk or an authority that this playback cannot take (late, inconsistent, after a stop)."""


class TrajectoryPlayback:
    """One winch's trajectory of one move, as a setpoint source for the control cycle (thread-safe)."""

    needs_homing = True

    def __init__(self, move_id: str, winch: str, robot_hash: str) -> None:
        self.move_id = move_id
        self.winch = winch
        self.robot_hash = robot_hash
        self._trajectory = HermiteTrajectory(move_id)
        self._authority_s: float | None = None
        self._ramp_s: float | None = None
        self._stopped = False
        self._lock = threading.Lock()

    @property
    def authority_until_s(self) -> float | None:
        """The current authority time T_a (truck clock), None before the first grant."""
        return self._authority_s

    def add_chunk(self, t0_s: float, step_s: float, lengths_m: list[float], rates_mps: list[float],
                  final: bool) -> None:
        """Append streamed samples (TrajectoryError if they do not continue the trajectory)."""
        with self._lock:
            self._trajectory.add(t0_s, step_s, lengths_m, rates_mps, final)

    def grant(self, until_s: float, ramp_s: float, now_s: float) -> None:
        """Apply an authority message: first grant, extension or pull-in (PlaybackError if refused)."""
        with self._lock:
            start_s = self._trajectory.start_s
            if start_s is None:
                raise PlaybackError(f"move {self.move_id}: authority before any trajectory sample")
            if self._authority_s is None:
                if self._stopped:
                    raise PlaybackError(f"move {self.move_id}: stopped before it began; authority refused")
                if now_s > start_s + LATE_AUTHORITY_TOLERANCE_S:
                    raise PlaybackError(
                        f"move {self.move_id}: first authority arrived {now_s - start_s:.3f} s after the start"
                    )
                self._authority_s, self._ramp_s = until_s, ramp_s
                return
            if now_s >= self._authority_s:
                return  # the ramp has begun: irrevocable, every truck finishes the same one
            quicker_pull_in = ramp_s < self._ramp_s and until_s <= self._authority_s
            if ramp_s != self._ramp_s and not quicker_pull_in:
                raise PlaybackError(f"move {self.move_id}: ramp changed from {self._ramp_s} s to {ramp_s} s "
                                    "(only a pull-in may shorten it)")
            if until_s > self._authority_s:
                self._authority_s = until_s  # an extension (same ramp)
            elif until_s >= now_s:
                self._authority_s, self._ramp_s = until_s, ramp_s
            else:  # heard after its instant: catch up, to rest where every other truck comes to rest
                self._authority_s, self._ramp_s = now_s, catch_up_ramp_s(ramp_s, now_s - until_s)

    def pull_in(self, until_s: float, now_s: float) -> bool:
        """End authority at ``until_s`` if that is sooner (never before now; nothing once the ramp began).
        True if the authority was still running (whether or not it moved)."""
        with self._lock:
            if self._authority_s is None or now_s >= self._authority_s:
                return False
            self._authority_s = max(min(until_s, self._authority_s), now_s)
            return True

    def stop(self, now_s: float) -> None:
        """End authority now (local stop on the path; the fleet's stop is a pulled-in grant)."""
        with self._lock:
            self._stopped = True
            if self._authority_s is not None and now_s < self._authority_s:
                self._authority_s = now_s

    def _path_time(self, t_s: float) -> tuple[float, float]:
        start_s = self._trajectory.start_s
        assert start_s is not None
        if self._authority_s is None or self._ramp_s is None or t_s <= start_s:
            return start_s, 0.0
        tau, rate = path_time(t_s, self._authority_s, self._ramp_s)
        return max(float(tau), start_s), float(rate)

    def sample(self, t_s: float) -> Setpoint | None:
        """The setpoint at truck time ``t_s``, or None when the needed samples have not arrived."""
        with self._lock:
            if self._trajectory.start_s is None:
                return None
            tau, tau_rate = self._path_time(t_s)
            end_s = self._trajectory.end_s
            if self._trajectory.final and end_s is not None and tau >= end_s:
                return Setpoint(self._trajectory.sample(end_s).length_m, 0.0)  # type: ignore[union-attr]
            point = self._trajectory.sample(tau)
            if point is None:
                return None
            return Setpoint(point.length_m, point.rate_mps * tau_rate)

    def finished(self, t_s: float) -> bool:
        """True once the winch is at rest at the end of the move or of its stop ramp."""
        with self._lock:
            start_s = self._trajectory.start_s
            if start_s is None or self._authority_s is None or self._ramp_s is None:
                return self._stopped
            if t_s <= start_s:
                return False
            tau, tau_rate = self._path_time(t_s)
            end_s = self._trajectory.end_s
            at_end = self._trajectory.final and end_s is not None and tau >= end_s
            return at_end or tau_rate == 0.0
