"""Setpoint sources: what the control cycle asks each period for "length and rate at time t, or nothing".

A source is any object with ``sample(t_s) -> Setpoint | None`` and a ``needs_homing`` flag; the cycle
never runs on a stale setpoint: ``None`` makes the executor ramp to a stop and hold. ``RampSource`` is
the jog, hold and stop source (ruckig, one DOF in free cable length): a continuous jog is a move
towards the end of the allowed range at the commanded speed that ends with a stop ramp when its
dead-man lease runs out; an incremental jog is a move to a target; a hold is a stop ramp. The fleet
executor plugs a trajectory source in the same way.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Protocol

from ruckig import ControlInterface, InputParameter, Ruckig, Trajectory


@dataclasses.dataclass(frozen=True)
class Setpoint:
    """Free cable length and its rate (positive = paying out)."""

    length_m: float
    rate_mps: float


class SetpointSource(Protocol):
    """Anything the cycle can sample. Sampling must be fast and never block (no I/O)."""

    needs_homing: bool

    def sample(self, t_s: float) -> Setpoint | None:
        """The setpoint at time ``t_s`` (agent clock), or None when there is no fresh one."""
        ...


@dataclasses.dataclass(frozen=True)
class RampLimits:
    max_speed_mps: float
    max_accel_mps2: float
    max_jerk_mps3: float


class RampSource:
    """Jerk-limited moves in one DOF, replanned on every command (thread-safe)."""

    needs_homing = False

    def __init__(self, length_m: float, rate_mps: float, t_s: float, bounds_m: tuple[float, float],
                 limits: RampLimits, lease_s: float | None = None) -> None:
        self.bounds_m = bounds_m
        self.limits = limits
        self.lease_s = lease_s
        self._lock = threading.Lock()
        self._ruckig = Ruckig(1)
        self._trajectory = Trajectory(1)
        self._t0_s = t_s
        self._velocity_mode = True
        self._lease_until_s: float | None = None
        self._plan(t_s, (length_m, rate_mps, 0.0), target_speed_mps=0.0)

    def _state(self, t_s: float) -> tuple[float, float, float]:
        dt = min(max(t_s - self._t0_s, 0.0), self._trajectory.duration)
        (p,), (v,), (a,) = self._trajectory.at_time(dt)
        beyond = max(t_s - self._t0_s - self._trajectory.duration, 0.0)
        if self._velocity_mode:
            p += v * beyond
        return p, v, a

    def _plan(self, t_s: float, state: tuple[float, float, float], target_speed_mps: float | None = None,
              target_m: float | None = None, speed_mps: float | None = None) -> None:
        inp = InputParameter(1)
        inp.current_position, inp.current_velocity, inp.current_acceleration = [state[0]], [state[1]], [state[2]]
        inp.max_acceleration = [self.limits.max_accel_mps2]
        inp.max_jerk = [self.limits.max_jerk_mps3]
        inp.max_velocity = [min(speed_mps or self.limits.max_speed_mps, self.limits.max_speed_mps)]
        if target_m is None:
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity = [target_speed_mps or 0.0]
        else:
            low, high = self.bounds_m
            inp.control_interface = ControlInterface.Position
            inp.target_position = [min(max(target_m, low), high)]
            inp.target_velocity = [0.0]
        trajectory = Trajectory(1)
        self._ruckig.calculate(inp, trajectory)
        self._trajectory, self._t0_s, self._velocity_mode = trajectory, t_s, target_m is None

    def jog(self, speed_mps: float, t_s: float, until_s: float | None = None) -> None:
        """Continuous jog at ``speed_mps`` (positive pays out) until the lease runs out, or ``until_s`` if that
        comes first; 0 (or an ``until_s`` already past) stops."""
        with self._lock:
            self._expire(t_s)
            state = self._state(t_s)
            if speed_mps == 0.0 or (until_s is not None and until_s <= t_s):
                self._lease_until_s = None
                self._plan(t_s, state, target_speed_mps=0.0)
                return
            end = self.bounds_m[1] if speed_mps > 0 else self.bounds_m[0]
            self._plan(t_s, state, target_m=end, speed_mps=abs(speed_mps))
            ends = [end_s for end_s in (None if self.lease_s is None else t_s + self.lease_s, until_s)
                    if end_s is not None]
            self._lease_until_s = min(ends, default=None)

    def move_by(self, distance_m: float, t_s: float, speed_mps: float | None = None) -> float:
        """Incremental jog: move ``distance_m`` from the current setpoint (clamped to the bounds).
        Returns the target length."""
        with self._lock:
            self._expire(t_s)
            state = self._state(t_s)
            target = min(max(state[0] + distance_m, self.bounds_m[0]), self.bounds_m[1])
            self._lease_until_s = None
            self._plan(t_s, state, target_m=target, speed_mps=speed_mps)
            return target

    def stop(self, t_s: float) -> None:
        """Ramp to a standstill and hold there."""
        with self._lock:
            self._lease_until_s = None
            self._plan(t_s, self._state(t_s), target_speed_mps=0.0)

    def _expire(self, t_s: float) -> None:
        if self._lease_until_s is not None and t_s > self._lease_until_s:
            at = self._lease_until_s
            self._lease_until_s = None
            self._plan(at, self._state(at), target_speed_mps=0.0)

    def sample(self, t_s: float) -> Setpoint:
        with self._lock:
            self._expire(t_s)
            p, v, _ = self._state(t_s)
            return Setpoint(p, v)

    def settled(self, t_s: float) -> bool:
        """True once the current move or stop has ended (no more motion planned)."""
        with self._lock:
            self._expire(t_s)
            done = t_s - self._t0_s >= self._trajectory.duration
            return done and (not self._velocity_mode or abs(self._state(t_s)[1]) < 1e-9)
