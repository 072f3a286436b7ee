"""Clock-offset estimation of each truck from NTP-style round trips over the truck's clock queryable.

One exchange gives four timestamps: t1 (coordinator sends), t2 (truck receives), t3 (truck replies),
t4 (coordinator receives); t1, t4 in the coordinator's clock, t2, t3 in the truck's. Its round-trip
delay is ``d = (t4 - t1) - (t3 - t2)`` and its offset ``o = ((t2 - t1) + (t3 - t4)) / 2`` (truck minus
coordinator): whatever the asymmetry of the two legs, the true offset at the exchange's midpoint lies in
``o +- h`` with ``h = d / 2 + slope_max (t4 - t1)`` (the second term, under a microsecond, covers the
offset moving during the exchange).

``ClockEstimator`` turns a window of such intervals into a rigorous bound under one assumption: the
offset's rate (the relative drift of the two clocks) stays within ``drift_wander_ppm`` of some constant
``r`` with ``|r| <= drift_bound_ppm`` over the window (quartz: tens of ppm, wandering far less than 1 ppm
in a minute). Every pair of exchanges then bounds ``r`` (their intervals must be joined by a line of that
slope); those bounds are exact for this model, and no ``r`` fitting them all (an empty range) means the
truck's clock stepped or left the model: the older exchanges are dropped (``restarts`` counts it) and the
estimate restarts from the latest ones that agree. To give the offset at time t, each exchange's interval
is carried to t with every slope the drift range allows and the intervals are intersected
(Marzullo-style: the lowest-delay recent exchanges set the width); the estimate is the midpoint of the
intersection and ``uncertainty_s`` its half-width, which contains the true offset whenever the model holds
(slightly wider than the exact feasible set: the drift and the offset are bounded one after the other).
A time daemon slewing either computer's monotonic clock (chrony, ntpd: up to 500 ppm) breaks the model;
it reads as a clock step.
The drift reported (used to map times a little ahead) is the least-squares slope of the lowest-delay
exchanges once they span ``MIN_DRIFT_SPAN_S`` (0 before), clamped into the feasible range.

``ClockPoller`` polls every truck over Zenoh and refuses a move while any truck's bound exceeds 1 ms
(``require_synchronised``).
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from coordinator.errors import Refusal
from firmware_host.wire import ClockReply, ClockRequest, Outbox, ProtocolError, truck_key, unpack

logger = logging.getLogger(__name__)

DEFAULT_MAX_UNCERTAINTY_S = 1e-3
DEFAULT_DRIFT_BOUND_PPM = 200.0  # largest relative drift of two clocks believed (quartz: tens of ppm)
DEFAULT_DRIFT_WANDER_PPM = 1.0  # how far the drift may wander from constant over the window (temperature)
MIN_DRIFT_SPAN_S = 2.0  # the lowest-delay exchanges must span this long before drift is fitted
CLOCK_QUERY_TIMEOUT_S = 0.5  # a clock exchange with no reply within this is dropped
CLOCK_POLL_PERIOD_S = 0.1  # the poller exchanges with every truck this often
THREAD_JOIN_MARGIN_S = 1.0  # close() waits a query's timeout plus this for the polling thread to end


@dataclass(frozen=True)
class ClockSample:
    """One exchange's four timestamps."""

    t1_s: float
    t2_s: float
    t3_s: float
    t4_s: float

    @property
    def delay_s(self) -> float:
        """Round-trip network delay, the truck's processing time excluded."""
        return (self.t4_s - self.t1_s) - (self.t3_s - self.t2_s)

    @property
    def offset_s(self) -> float:
        """Truck clock minus coordinator clock, at ``midpoint_s`` (error at most delay / 2)."""
        return ((self.t2_s - self.t1_s) + (self.t3_s - self.t4_s)) / 2

    @property
    def midpoint_s(self) -> float:
        """Coordinator-clock time the offset refers to."""
        return (self.t1_s + self.t4_s) / 2


@dataclass(frozen=True)
class ClockEstimate:
    """Offset (truck minus coordinator) at ``at_s`` (coordinator clock), drift and the error bound."""

    at_s: float
    offset_s: float
    drift_ppm: float
    uncertainty_s: float
    min_delay_s: float
    samples: int

    def to_truck_s(self, coordinator_s: float) -> float:
        """The truck-clock time at coordinator-clock time ``coordinator_s``."""
        return coordinator_s + self.offset_s + (coordinator_s - self.at_s) * self.drift_ppm * 1e-6

    def to_coordinator_s(self, truck_s: float) -> float:
        """The coordinator-clock time at truck-clock time ``truck_s``."""
        rate = 1.0 + self.drift_ppm * 1e-6
        return self.at_s + (truck_s - self.at_s - self.offset_s) / rate


class ClockEstimator:
    """Offset and drift of one remote clock from exchanges; pure computation (feed it ``ClockSample``s)."""

    def __init__(
        self,
        window: int = 128,
        best_fraction: float = 0.5,
        min_samples: int = 4,
        drift_bound_ppm: float = DEFAULT_DRIFT_BOUND_PPM,
        max_delay_s: float = 0.1,
        drift_wander_ppm: float = DEFAULT_DRIFT_WANDER_PPM,
    ) -> None:
        if window < min_samples or min_samples < 1 or not 0 < best_fraction <= 1:
            raise ValueError("need window >= min_samples >= 1 and 0 < best_fraction <= 1")
        if not (drift_bound_ppm > 0 and drift_wander_ppm >= 0 and max_delay_s > 0):  # NaN fails too
            raise ValueError("need drift_bound_ppm > 0, drift_wander_ppm >= 0 and max_delay_s > 0")
        self.best_fraction = best_fraction
        self.min_samples = min_samples
        self.drift_bound_ppm = drift_bound_ppm
        self.drift_wander_ppm = drift_wander_ppm
        self.max_delay_s = max_delay_s
        self.rejected = 0
        self.restarts = 0  # times an exchange disagreed with the window (clock step): older exchanges dropped
        self._drift_bound = drift_bound_ppm * 1e-6
        self._wander = drift_wander_ppm * 1e-6
        # One row per exchange kept: midpoint, offset, half-width of the true offset's interval, delay.
        self._rows: deque[tuple[float, float, float, float]] = deque(maxlen=window)
        self._drift_range = (-self._drift_bound, self._drift_bound)  # feasible mean drift of the window
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, sample: ClockSample) -> bool:
        """Record an exchange; False (and counted) if it is inconsistent or slower than ``max_delay_s``.

        An exchange no drift within the model can reconcile with the window (a clock step) is kept and the
        older exchanges it disagrees with are dropped, ``restarts`` counting it.
        """
        values = (sample.t1_s, sample.t2_s, sample.t3_s, sample.t4_s)
        valid = all(math.isfinite(v) for v in values) and sample.t4_s >= sample.t1_s and sample.t3_s >= sample.t2_s
        if not valid or not 0 <= sample.delay_s <= self.max_delay_s:
            self.rejected += 1
            return False
        slope_bound = self._drift_bound + self._wander  # the offset moves at most this fast during the exchange
        half_width = sample.delay_s / 2 + slope_bound * (sample.t4_s - sample.t1_s)
        with self._lock:
            self._rows.append((sample.midpoint_s, sample.offset_s, half_width, sample.delay_s))
            rows = np.array(self._rows)
            drift_range = self._feasible_drift(rows)
            if drift_range is None:
                # Consistency only improves as exchanges are dropped, and one alone is always consistent:
                # bisect for the longest consistent tail.
                consistent, inconsistent = len(rows) - 1, 0
                while consistent - inconsistent > 1:
                    middle = (consistent + inconsistent) // 2
                    if self._feasible_drift(rows[middle:]) is None:
                        inconsistent = middle
                    else:
                        consistent = middle
                for _ in range(consistent):
                    self._rows.popleft()
                drift_range = self._feasible_drift(rows[consistent:])
                self.restarts += 1
            self._drift_range = drift_range
        return True

    def _feasible_drift(self, rows: np.ndarray) -> tuple[float, float] | None:
        """The range of mean drift (dimensionless) every pair of exchanges allows; None if it is empty."""
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        midpoints, lower, upper = rows[:, 0], rows[:, 1] - rows[:, 2], rows[:, 1] + rows[:, 2]
        first, second = _pairs(len(rows))
        span = midpoints[second] - midpoints[first]
        apart = span > 0
        together = ~apart  # same midpoint: their intervals must overlap
        if np.any(lower[second][together] > upper[first][together]) or np.any(
            lower[first][together] > upper[second][together]
        ):
            return None
        low, high = -self._drift_bound, self._drift_bound
        if np.any(apart):
            first, second, span = first[apart], second[apart], span[apart]
            low = max(low, float(np.max((lower[second] - upper[first]) / span)) - self._wander)
            high = min(high, float(np.min((upper[second] - lower[first]) / span)) + self._wander)
        return (low, high) if low <= high else None

    def _fitted_drift(self, rows: np.ndarray) -> float:
        """Least-squares slope of the lowest-delay exchanges' offsets (dimensionless); 0 over a short span."""
        count = max(self.min_samples, math.ceil(self.best_fraction * len(rows)))
        best = rows[np.argsort(rows[:, 3], kind="stable")[:count]]
        midpoints, offsets = best[:, 0], best[:, 1]
        if float(midpoints.max() - midpoints.min()) < MIN_DRIFT_SPAN_S:
            return 0.0
        x = midpoints - midpoints.mean()
        return float(np.sum(x * (offsets - offsets.mean())) / np.sum(x**2))

    def estimate(self, at_s: float) -> ClockEstimate | None:
        """The estimate at coordinator-clock time ``at_s``; None before ``min_samples`` exchanges."""
        with self._lock:
            rows = np.array(self._rows)
            drift_low, drift_high = self._drift_range
        if len(rows) < self.min_samples:
            return None
        midpoints, offsets, half_widths = rows[:, 0], rows[:, 1], rows[:, 2]
        # Carry each interval to at_s with the extreme slopes the drift range and its wander allow.
        age = at_s - midpoints
        slow, fast = (drift_low - self._wander) * age, (drift_high + self._wander) * age
        low = float(np.max(offsets - half_widths + np.minimum(slow, fast)))
        high = float(np.min(offsets + half_widths + np.maximum(slow, fast)))
        drift = min(max(self._fitted_drift(rows), drift_low), drift_high)
        # high >= low whenever the drift range is not empty; max() only absorbs rounding.
        return ClockEstimate(at_s, (low + high) / 2, drift * 1e6, max(0.0, (high - low) / 2),
                             float(rows[:, 3].min()), len(rows))


@functools.cache
def _pairs(count: int) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (i, j) of every pair i < j among ``count`` items (cached: the window's sizes are few)."""
    return np.triu_indices(count, 1)


def request_clock_sample(
    session, key_expr: str, outbox: Outbox, clock: Callable[[], float], timeout_s: float = CLOCK_QUERY_TIMEOUT_S
) -> ClockSample | None:
    """One exchange with a truck's clock queryable over a Zenoh ``session``; None on timeout or a bad reply."""
    t1 = clock()
    request = outbox.pack(key_expr, ClockRequest(t1_s=t1), time_s=t1)
    for reply in session.get(key_expr, payload=request, timeout=timeout_s):
        t4 = clock()
        if reply.ok is None:
            logger.warning("clock query %s: error reply %r", key_expr, reply.err.payload.to_string())
            continue
        try:
            body = unpack(reply.ok.payload, key_expr, ClockReply).body
        except ProtocolError as error:
            logger.warning("clock query %s: %s", key_expr, error)
            continue
        if body.t1_s != t1:
            logger.warning("clock query %s: reply to another request (t1 %r, sent %r)", key_expr, body.t1_s, t1)
            continue
        return ClockSample(t1, body.t2_s, body.t3_s, t4)
    return None


class ClockPoller:
    """Polls each truck's clock queryable on a background thread and keeps one estimator per truck.

    ``clock`` is the coordinator's clock (monotonic seconds). ``estimate(truck)`` and ``to_truck_s(truck)``
    serve the planner's chunks; ``require_synchronised`` is the gate before a move.
    """

    def __init__(
        self,
        session,
        site: str,
        trucks: Iterable[str],
        outbox: Outbox,
        *,
        clock: Callable[[], float] = time.monotonic,
        period_s: float = CLOCK_POLL_PERIOD_S,
        timeout_s: float = CLOCK_QUERY_TIMEOUT_S,
        estimator_factory: Callable[[], ClockEstimator] = ClockEstimator,
    ) -> None:
        self.session = session
        self.site = site
        self.outbox = outbox
        self.clock = clock
        self.period_s = period_s
        self.timeout_s = timeout_s
        self._estimator_factory = estimator_factory
        self.estimators: dict[str, ClockEstimator] = {}
        self.failures: dict[str, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        for truck in trucks:
            self.add_truck(truck)

    def add_truck(self, truck: str) -> None:
        """Start estimating ``truck``'s clock (e.g. when its presence appears)."""
        truck_key(self.site, truck, "clock")  # validates the name
        with self._lock:
            self.estimators.setdefault(truck, self._estimator_factory())
            self.failures.setdefault(truck, 0)

    def remove_truck(self, truck: str) -> None:
        """Forget ``truck`` (its presence is gone); a returning truck starts a fresh estimate."""
        with self._lock:
            self.estimators.pop(truck, None)
            self.failures.pop(truck, None)

    def poll_once(self) -> None:
        """One exchange with every truck."""
        with self._lock:
            trucks = list(self.estimators)
        for truck in trucks:
            key = truck_key(self.site, truck, "clock")
            sample = request_clock_sample(self.session, key, self.outbox, self.clock, self.timeout_s)
            with self._lock:
                estimator = self.estimators.get(truck)
                if estimator is None:
                    continue
                restarts = estimator.restarts
                if sample is None or not estimator.add(sample):
                    self.failures[truck] += 1
                elif estimator.restarts > restarts:
                    logger.warning("truck %s: clock exchange disagrees with the earlier ones beyond any drift of "
                                   "%g ppm (a clock step?): estimate restarted from its last %d exchanges",
                                   truck, estimator.drift_bound_ppm, len(estimator))

    def start(self) -> ClockPoller:
        """Poll every ``period_s`` on a daemon thread until ``close``."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="clock-poller", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self.poll_once()
            except Exception:  # keep polling: a transient session error must not end clock sync
                logger.exception("clock poll failed")
            self._stop.wait(max(0.0, self.period_s - (time.monotonic() - started)))

    def close(self) -> None:
        """Stop polling and wait for the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.timeout_s + THREAD_JOIN_MARGIN_S)
            self._thread = None

    def __enter__(self) -> ClockPoller:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def estimate(self, truck: str) -> ClockEstimate | None:
        """``truck``'s clock estimate now, or None (unknown truck, too few exchanges)."""
        with self._lock:
            estimator = self.estimators.get(truck)
        return None if estimator is None else estimator.estimate(self.clock())

    def to_truck_s(self, truck: str) -> Callable[[float], float]:
        """The coordinator-to-truck clock map of the current estimate (for ``planner.plan_chunks``)."""
        estimate = self.require_synchronised([truck])[truck]
        return estimate.to_truck_s

    def require_synchronised(
        self, trucks: Iterable[str], max_uncertainty_s: float = DEFAULT_MAX_UNCERTAINTY_S
    ) -> dict[str, ClockEstimate]:
        """Every truck's estimate, or Refusal naming each truck whose clock is not known within the bound."""
        estimates, problems = {}, []
        for truck in trucks:
            estimate = self.estimate(truck)
            if estimate is None:
                problems.append(f"{truck}: no clock estimate yet")
            elif estimate.uncertainty_s > max_uncertainty_s:
                problems.append(f"{truck}: clock uncertainty {estimate.uncertainty_s * 1e3:.2f} ms")
            else:
                estimates[truck] = estimate
        if problems:
            raise Refusal(f"clocks not synchronised within {max_uncertainty_s * 1e3:g} ms: " + "; ".join(problems))
        return estimates
