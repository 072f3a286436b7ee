"""Clock-offset estimation of each truck from NTP-style round trips over the truck's clock queryable.

One exchange gives four timestamps: t1 (coordinator sends), t2 (truck receives), t3 (truck replies),
t4 (coordinator receives); t1, t4 in the coordinator's clock, t2, t3 in the truck's. Its round-trip
delay is ``(t4 - t1) - (t3 - t2)`` and its offset estimate ``((t2 - t1) + (t3 - t4)) / 2`` (truck minus
coordinator), wrong by at most half the delay whatever the asymmetry. ``ClockEstimator`` keeps a window
of exchanges, fits offset and drift (a least-squares line through the offsets of the lowest-delay
exchanges against their midpoints; drift 0 until they span 2 s) and bounds its error: each offset is
within half its delay of the truth, so the line's prediction at time t is within sum |w_i(t)| delay_i / 2
(w_i(t) the least-squares weights, growing as t moves away from the exchanges), plus the fit residual,
plus, before drift is fitted, the drift bound times the age. ``ClockPoller`` polls every truck over Zenoh and
refuses a move while any truck's bound exceeds 1 ms (``require_synchronised``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from coordinator.errors import Refusal
from firmware_host.protocol import ClockReply, ClockRequest, Outbox, ProtocolError, truck_key, unpack

logger = logging.getLogger(__name__)

DEFAULT_MAX_UNCERTAINTY_S = 1e-3
DEFAULT_DRIFT_BOUND_PPM = 200.0  # worst drift assumed before it can be fitted (quartz: tens of ppm)
MIN_DRIFT_SPAN_S = 2.0  # exchanges must span this long before drift is fitted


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
        window: int = 64,
        best_fraction: float = 0.5,
        min_samples: int = 4,
        drift_bound_ppm: float = DEFAULT_DRIFT_BOUND_PPM,
        max_delay_s: float = 0.1,
    ) -> None:
        if window < min_samples or min_samples < 1 or not 0 < best_fraction <= 1:
            raise ValueError("need window >= min_samples >= 1 and 0 < best_fraction <= 1")
        self.best_fraction = best_fraction
        self.min_samples = min_samples
        self.drift_bound_ppm = drift_bound_ppm
        self.max_delay_s = max_delay_s
        self.rejected = 0
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._samples)

    def add(self, sample: ClockSample) -> bool:
        """Record an exchange; False (and counted) if it is inconsistent or slower than ``max_delay_s``."""
        values = (sample.t1_s, sample.t2_s, sample.t3_s, sample.t4_s)
        valid = all(math.isfinite(v) for v in values) and sample.t4_s >= sample.t1_s and sample.t3_s >= sample.t2_s
        if not valid or not 0 <= sample.delay_s <= self.max_delay_s:
            self.rejected += 1
            return False
        with self._lock:
            self._samples.append(sample)
        return True

    def estimate(self, at_s: float) -> ClockEstimate | None:
        """The estimate at coordinator-clock time ``at_s``; None before ``min_samples`` exchanges."""
        with self._lock:
            samples = list(self._samples)
        if len(samples) < self.min_samples:
            return None
        delays = np.array([s.delay_s for s in samples])
        count = max(self.min_samples, math.ceil(self.best_fraction * len(samples)))
        best = np.argsort(delays, kind="stable")[:count]
        midpoints = np.array([samples[i].midpoint_s for i in best])
        offsets = np.array([samples[i].offset_s for i in best])
        half_delays = delays[best] / 2
        reference = float(midpoints.mean())
        x = midpoints - reference
        spread = float(np.sum(x**2))
        if float(midpoints.max() - midpoints.min()) >= MIN_DRIFT_SPAN_S:
            slope = float(np.sum(x * offsets) / spread)
            # Least-squares prediction at at_s is sum_i w_i offset_i.
            weights = 1.0 / count + (at_s - reference) * x / spread
            drift_error = 0.0
        else:
            slope = 0.0
            weights = np.full(count, 1.0 / count)
            drift_error = self.drift_bound_ppm * 1e-6 * float(np.mean(np.abs(at_s - midpoints)))
        intercept = float(offsets.mean())
        offset = intercept + slope * (at_s - reference)
        rms = float(np.sqrt(np.mean((offsets - (intercept + slope * x)) ** 2)))
        # Each exchange's offset is within half its delay of the truth, whatever the asymmetry, so the
        # prediction is within sum |w_i| delay_i / 2; the residual covers a clock that is not linear.
        uncertainty = float(np.sum(np.abs(weights) * half_delays)) + rms + drift_error
        return ClockEstimate(at_s, offset, slope * 1e6, uncertainty, float(delays.min()), len(samples))


def request_clock_sample(
    session, key_expr: str, outbox: Outbox, clock: Callable[[], float], timeout_s: float = 0.5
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
        period_s: float = 0.1,
        timeout_s: float = 0.5,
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
                if sample is None or not estimator.add(sample):
                    self.failures[truck] += 1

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
            self._thread.join(timeout=self.timeout_s + 1.0)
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
