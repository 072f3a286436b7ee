"""The end-effector state fused from truck telemetry: position, velocity, tensions, snag detection.

From the latest telemetry of every pair (robot file order): position by forward kinematics of the free
lengths, velocity by least squares of the cable rates on the Jacobian (``dL/dt = M v``), and the model's
pair tensions (statics, quasi-static under gravity) beside the measured ones. A pair whose measured
tension departs from the model by more than ``max(snag_threshold_n, snag_fraction * model)`` is flagged:
a cable caught on rubble carries load the model does not know of (or sheds it), and the move must stop.
``Estimator`` runs the fusion at ~25 Hz on a thread and publishes ``Estimate`` on ``estimate_key``; it keeps the
positions of the last ``history_s`` so that a report of another time (a daughter robot's) finds where the
end-effector was then (``position_at``).
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from coordinator.errors import RdcrError
from coordinator.model.catenary import cable_states, position_from_drum_lengths_m
from coordinator.model.kinematics import DEFAULT_FK_TOLERANCE_M, forward_kinematics, jacobian
from coordinator.model.robot import Robot
from coordinator.model.statics import cable_tensions
from coordinator.service.periodic import PeriodicThread
from firmware_host.wire import Estimate

log = logging.getLogger(__name__)

DEFAULT_PUBLISH_PERIOD_S = 0.04


@dataclass(frozen=True)
class EstimatorConfig:
    """Thresholds of the fusion."""

    snag_threshold_n: float = 300.0  # absolute departure of a pair's tension from the model
    snag_fraction: float = 0.5  # relative departure (of the model pair tension)
    fk_tolerance_m: float = DEFAULT_FK_TOLERANCE_M
    publish_period_s: float = DEFAULT_PUBLISH_PERIOD_S
    history_s: float = 120.0  # positions kept for position_at (3000 at 25 Hz)
    # position_at: the nearest state within this of a time beyond (or between two states further apart than
    # twice this: the estimate was lost between them)
    history_tolerance_s: float = 0.5


@dataclass(frozen=True)
class PairReading:
    """One pair's latest telemetry."""

    length_m: float
    rate_mps: float
    tension_n: float


@dataclass(frozen=True)
class FusedState:
    """The fused end-effector state at ``time_s`` (coordinator clock)."""

    time_s: float
    position_m: np.ndarray  # (3,)
    velocity_mps: np.ndarray  # (3,)
    residual_m: float
    pairs: tuple[str, ...]
    measured_tension_n: np.ndarray  # (n,) per pair
    model_tension_n: np.ndarray  # (n,) per pair
    snags: tuple[str, ...] = field(default=())  # one message per flagged pair

    def as_dict(self) -> dict[str, object]:
        """Plain data for status replies."""
        return {
            "time_s": self.time_s,
            "position_m": self.position_m.tolist(),
            "velocity_mps": self.velocity_mps.tolist(),
            "speed_mps": float(np.linalg.norm(self.velocity_mps)),
            "residual_m": self.residual_m,
            "pairs": list(self.pairs),
            "measured_tension_n": self.measured_tension_n.tolist(),
            "model_tension_n": self.model_tension_n.tolist(),
            "snags": list(self.snags),
        }


def fuse(robot: Robot, readings: Mapping[str, PairReading], time_s: float,
         config: EstimatorConfig | None = None) -> FusedState:
    """Fuse one reading per pair (keyed ``TRUCK/WINCH``) into the end-effector state.

    Raises RdcrError naming the missing pairs (no fresh telemetry, or the winch not homed) and
    ForwardKinematicsError for lengths that admit no position.
    """
    config = config or EstimatorConfig()
    missing = [key for key in robot.keys if key not in readings]
    if missing:
        raise RdcrError(f"no fresh reading of a homed winch from {', '.join(missing)}")
    ordered = [readings[key] for key in robot.keys]
    lengths = np.array([reading.length_m for reading in ordered])
    rates = np.array([reading.rate_mps for reading in ordered])
    measured = np.array([reading.tension_n for reading in ordered])
    solution = forward_kinematics(robot, lengths, config.fk_tolerance_m)  # refuses lengths admitting no position
    position = solution.position_m[0]
    if robot.cable is None:
        model = cable_tensions(robot, position).pair_tension_n[0]
    else:  # the drums read unstrained lengths and carry the tension at the pulleys
        position = position_from_drum_lengths_m(robot, lengths)[0]
        model = cable_states(robot, position).pair_tension_at_pulley_n[0]
    velocity = np.linalg.lstsq(jacobian(robot, position)[0], rates, rcond=None)[0]
    snags = []
    for key, measured_n, model_n in zip(robot.keys, measured, model, strict=True):
        allowed_n = max(config.snag_threshold_n, config.snag_fraction * abs(model_n))
        if not math.isfinite(measured_n) or abs(measured_n - model_n) > allowed_n:
            snags.append(f"pair {key}: measured tension {measured_n:.0f} N departs from the model's {model_n:.0f} N "
                         f"by more than {allowed_n:.0f} N (snagged cable?)")
    return FusedState(time_s, position, velocity, float(solution.residual_m[0]), tuple(robot.keys), measured, model,
                      tuple(snags))


def estimate_message(state: FusedState, robot_hash: str) -> Estimate:
    """The wire message of a fused state."""
    return Estimate(
        position_m=tuple(float(v) for v in state.position_m),
        velocity_mps=tuple(float(v) for v in state.velocity_mps),
        residual_m=state.residual_m,
        pairs=list(state.pairs),
        pair_tension_n=[float(v) for v in state.measured_tension_n],
        robot_hash=robot_hash,
    )


class Estimator:
    """Fuses ``readings()`` every ``publish_period_s`` on a thread; keeps the latest state and publishes it.

    ``readings`` returns the fresh readings by pair key (stale or missing pairs left out); ``publish``
    receives each Estimate message. ``latest()`` is the last good state (None when the last fusion failed,
    with ``error`` saying why). Exceptions never escape the thread.
    """

    def __init__(
        self,
        robot: Robot,
        readings: Callable[[], Mapping[str, PairReading]],
        publish: Callable[[Estimate], None],
        *,
        config: EstimatorConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robot = robot
        self.robot_hash = robot.model_hash()
        self.config = config or EstimatorConfig()
        self._readings = readings
        self._publish = publish
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: FusedState | None = None
        self._history: collections.deque[tuple[float, np.ndarray]] = collections.deque()  # (time_s, position_m)
        self.error = "no telemetry yet"
        self._thread = PeriodicThread("estimator", self.config.publish_period_s, self._cycle, log, "estimator cycle")

    def start(self) -> None:
        """Start the fusion thread."""
        self._thread.start()

    def close(self) -> None:
        """Stop the fusion thread."""
        self._thread.close()

    def latest(self) -> FusedState | None:
        """The last good fused state, or None."""
        with self._lock:
            return self._latest

    def update(self) -> FusedState | None:
        """Fuse once now; the new state (also kept as ``latest``) or None (``error`` says why)."""
        try:
            state = fuse(self.robot, self._readings(), self._clock(), self.config)
        except RdcrError as error:
            with self._lock:
                self._latest, self.error = None, str(error)
            return None
        with self._lock:
            self._latest, self.error = state, ""
            self._history.append((state.time_s, state.position_m))
            while self._history[0][0] < state.time_s - self.config.history_s:
                self._history.popleft()
        return state

    def position_at(self, time_s: float) -> np.ndarray | None:
        """Where the end-effector was at ``time_s`` (this estimator's clock): interpolated between the two fused
        states around it, else the nearest state within ``history_tolerance_s``; None when there is none that
        close (no estimate yet, the estimate lost then, or longer ago than ``history_s``)."""
        tolerance_s = self.config.history_tolerance_s
        with self._lock:
            history = list(self._history)
        times = [t for t, _ in history]
        index = bisect.bisect_left(times, time_s)
        before = history[index - 1] if index > 0 else None
        after = history[index] if index < len(history) else None
        if before is not None and after is not None and after[0] - before[0] <= 2.0 * tolerance_s:
            fraction = (time_s - before[0]) / (after[0] - before[0]) if after[0] > before[0] else 0.0
            return before[1] + fraction * (after[1] - before[1])
        near = [state for state in (before, after) if state is not None and abs(state[0] - time_s) <= tolerance_s]
        return min(near, key=lambda state: abs(state[0] - time_s))[1].copy() if near else None

    def _cycle(self) -> None:
        state = self.update()
        if state is not None:
            self._publish(estimate_message(state, self.robot_hash))
