"""Clock-offset estimation: the pure estimator on synthetic exchanges, and real Zenoh loopback round trips."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pytest
from helpers.waiting import wait_for
from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator.errors import InputError, Refusal
from coordinator.service.clocks import ClockEstimate, ClockEstimator, ClockPoller, ClockSample, request_clock_sample
from coordinator.zenoh_session import check_endpoint, free_tcp_endpoint, open_session, session_config
from firmware_host.runtime.clock import Clock
from firmware_host.wire import Outbox, declare_clock_responder, truck_key

SITE = "test-site"


@dataclass(frozen=True)
class SimulatedClock:
    """A truck clock against the coordinator's time c: offset + c (1 + drift) + a sinusoidal drift wander
    (amplitude ``wander_ppm``) + a step of ``step_s`` at ``step_at_s``."""

    offset_s: float
    drift_ppm: float
    wander_ppm: float = 0.0
    wander_period_s: float = 7.0
    step_at_s: float = math.inf
    step_s: float = 0.0

    def true_offset_s(self, c: float) -> float:
        """Truck minus coordinator clock at coordinator time ``c``."""
        wander = self.wander_ppm * 1e-6 * self.wander_period_s / (2 * math.pi) * math.sin(2 * math.pi * c /
                                                                                           self.wander_period_s)
        return self.offset_s + c * self.drift_ppm * 1e-6 + wander + (self.step_s if c >= self.step_at_s else 0.0)

    def exchange(self, t1: float, forward_s: float, processing_s: float, backward_s: float) -> ClockSample:
        """The four timestamps of an exchange sent at ``t1`` with these legs (coordinator-clock durations)."""
        received, replied = t1 + forward_s, t1 + forward_s + processing_s
        return ClockSample(t1, received + self.true_offset_s(received), replied + self.true_offset_s(replied),
                           replied + backward_s)


def random_legs(rng: np.random.Generator, forward_share: float = 0.5, slow_fraction: float = 0.0
                ) -> tuple[float, float, float]:
    """Forward, processing and backward times: a 0.2 ms least round trip split ``forward_share`` to the
    forward leg (asymmetric), each leg plus an exponential queueing delay of its own mean, a ``slow_fraction``
    of the exchanges 5-80 ms late on one leg."""
    forward = 0.2e-3 * forward_share + rng.exponential(rng.choice([20e-6, 60e-6, 200e-6]))
    backward = 0.2e-3 * (1 - forward_share) + rng.exponential(rng.choice([20e-6, 60e-6, 200e-6]))
    if rng.random() < slow_fraction:
        if rng.random() < 0.5:
            forward += rng.uniform(5e-3, 80e-3)
        else:
            backward += rng.uniform(5e-3, 80e-3)
    return forward, rng.uniform(10e-6, 50e-6), backward


def synthetic_samples(offset_s: float, drift_ppm: float, count: int, period_s: float, seed: int = 0,
                      outliers: int = 0) -> list[ClockSample]:
    """Exchanges every ``period_s`` from c = 10 s with a skewed clock; ``outliers`` of them 5-30 ms slow."""
    rng = np.random.default_rng(seed)
    clock = SimulatedClock(offset_s, drift_ppm)
    slow = set(rng.choice(count, size=outliers, replace=False)) if outliers else set()
    samples = []
    for k in range(count):
        forward, processing, backward = random_legs(rng)
        if k in slow:
            forward += rng.uniform(5e-3, 30e-3)
        samples.append(clock.exchange(10.0 + k * period_s, forward, processing, backward))
    return samples


def true_offset(offset_s: float, drift_ppm: float, c: float) -> float:
    return SimulatedClock(offset_s, drift_ppm).true_offset_s(c)


def run_link(clock: SimulatedClock, estimator: ClockEstimator, rng: np.random.Generator, count: int,
             slow_fraction: float, forward_share: float = 0.5, max_silence_s: float = 3.0, on_estimate=None) -> None:
    """Feed ``count`` exchanges, the k-th sent at c = 100 s + k 0.1 s + up to 40 ms of jitter; after each,
    check the truth is within the bound now and after a silence of up to ``max_silence_s``, and pass
    (k, sample, estimate now) to ``on_estimate``."""
    for index in range(count):
        forward, processing, backward = random_legs(rng, forward_share, slow_fraction)
        sample = clock.exchange(100.0 + 0.1 * index + rng.uniform(0.0, 0.04), forward, processing, backward)
        assert estimator.add(sample)
        for at_s in (sample.t4_s, sample.t4_s + rng.uniform(0.0, max_silence_s)):
            estimate = estimator.estimate(at_s)
            if estimate is None:
                continue
            error = abs(estimate.offset_s - clock.true_offset_s(at_s))
            assert error <= estimate.uncertainty_s + 1e-12, (index, at_s - sample.t4_s, error, estimate)
        if on_estimate is not None:
            on_estimate(index, sample, estimator.estimate(sample.t4_s))


def test_one_exchange():
    sample = ClockSample(t1_s=1.0, t2_s=1.5 + 0.001, t3_s=1.5 + 0.002, t4_s=1.003)  # offset 0.5 s, 1 ms each way
    assert sample.delay_s == pytest.approx(0.002)
    assert sample.offset_s == pytest.approx(0.5)
    assert sample.midpoint_s == pytest.approx(1.0015)


@pytest.mark.parametrize(("offset_s", "drift_ppm"), [(0.05, 100.0), (-0.05, -100.0), (0.05, -100.0), (-0.05, 100.0)])
def test_skewed_clock_estimated_within_the_bound(offset_s, drift_ppm):
    estimator = ClockEstimator()
    for sample in synthetic_samples(offset_s, drift_ppm, count=60, period_s=0.1, outliers=6):
        assert estimator.add(sample)
    now = 10.0 + 60 * 0.1
    estimate = estimator.estimate(now)
    error = abs(estimate.offset_s - true_offset(offset_s, drift_ppm, now))
    assert error < 1e-3
    assert error <= estimate.uncertainty_s  # the bound holds
    assert estimate.uncertainty_s < 1e-3
    assert estimate.drift_ppm == pytest.approx(drift_ppm, abs=30.0)


def test_min_delay_filtering_ignores_slow_exchanges():
    clean = ClockEstimator()
    noisy = ClockEstimator(best_fraction=0.25)
    for sample in synthetic_samples(0.02, 0.0, count=40, period_s=0.1, seed=3):
        clean.add(sample)
    for sample in synthetic_samples(0.02, 0.0, count=40, period_s=0.1, seed=3, outliers=20):
        noisy.add(sample)
    naive = np.mean([s.offset_s for s in synthetic_samples(0.02, 0.0, count=40, period_s=0.1, seed=3, outliers=20)])
    noisy_error = abs(noisy.estimate(14.0).offset_s - 0.02)
    assert abs(naive - 0.02) > 2e-3  # averaging every exchange is off by milliseconds
    assert noisy_error < 2e-4
    assert abs(clean.estimate(14.0).offset_s - 0.02) < 2e-4


def test_drift_fitted_over_a_long_window():
    estimator = ClockEstimator(window=64)
    for sample in synthetic_samples(0.0, 100.0, count=64, period_s=1.0, seed=5):
        estimator.add(sample)
    estimate = estimator.estimate(74.0)
    assert estimate.drift_ppm == pytest.approx(100.0, abs=5.0)
    assert abs(estimate.offset_s - true_offset(0.0, 100.0, 74.0)) < 1e-4


def test_no_estimate_before_enough_exchanges_and_uncertainty_grows_with_age():
    estimator = ClockEstimator(min_samples=4)
    samples = synthetic_samples(0.01, 50.0, count=30, period_s=0.1)
    for sample in samples[:3]:
        estimator.add(sample)
    assert estimator.estimate(11.0) is None
    for sample in samples[3:]:
        estimator.add(sample)
    fresh, stale = estimator.estimate(13.0), estimator.estimate(73.0)
    assert stale.uncertainty_s > fresh.uncertainty_s + 1e-3  # a minute without exchanges: not trusted


@pytest.mark.parametrize(
    "sample",
    [ClockSample(2.0, 1.0, 1.1, 1.0), ClockSample(1.0, 1.1, 1.0, 1.2), ClockSample(1.0, float("nan"), 1.1, 1.2),
     ClockSample(1.0, 5.0, 5.0, 1.5)],
    ids=["t4<t1", "t3<t2", "nan", "slow"],
)
def test_inconsistent_exchanges_rejected(sample):
    estimator = ClockEstimator()
    assert not estimator.add(sample)
    assert estimator.rejected == 1 and len(estimator) == 0


def test_estimate_maps_both_ways():
    estimate = ClockEstimate(at_s=100.0, offset_s=0.05, drift_ppm=100.0, uncertainty_s=1e-4, min_delay_s=2e-4,
                             samples=10)
    assert estimate.to_truck_s(100.0) == pytest.approx(100.05)
    assert estimate.to_truck_s(110.0) == pytest.approx(110.05 + 10 * 100e-6)
    assert estimate.to_coordinator_s(estimate.to_truck_s(123.4)) == pytest.approx(123.4, abs=1e-12)


# ------------------------------------------------------------------------ the bound's properties

offsets_s = st.floats(-1.0, 1.0)
drifts_ppm = st.floats(-100.0, 100.0)
seeds = st.integers(0, 2**32 - 1)


@settings(max_examples=30, deadline=None)
@given(offset_s=offsets_s, drift_ppm=drifts_ppm, wander_ppm=st.floats(0.0, 0.9), seed=seeds,
       slow_fraction=st.sampled_from([0.0, 0.05, 0.3]), forward_share=st.floats(0.02, 0.98))
def test_truth_always_within_a_tight_bound(offset_s, drift_ppm, wander_ppm, seed, slow_fraction, forward_share):
    """Asymmetric random delays (the least round trip 0.2 ms, split unevenly), some 5-80 ms late, a drift
    wandering within the model: the true offset is inside estimate +- uncertainty at every exchange and
    after silences, the bound is under 0.3 ms once ten exchanges are in, and nothing reads as a step."""
    clock = SimulatedClock(offset_s, drift_ppm, wander_ppm)
    estimator = ClockEstimator()
    bounds = []

    def record(index, sample, estimate):
        if index >= 10:
            bounds.append(estimate.uncertainty_s)

    run_link(clock, estimator, np.random.default_rng(seed), 160, slow_fraction, forward_share,
             on_estimate=record)
    assert estimator.restarts == 0
    assert max(bounds) < 0.3e-3, max(bounds)
    assert np.median(bounds) < 0.2e-3


@settings(max_examples=20, deadline=None)
@given(offset_s=offsets_s, drift_ppm=drifts_ppm, seed=seeds,
       step_s=st.one_of(st.floats(2e-3, 10.0), st.floats(-10.0, -2e-3)), step_index=st.integers(5, 60))
def test_a_clock_step_restarts_the_estimate(offset_s, drift_ppm, seed, step_s, step_index):
    """A step of the truck's clock: the first exchange after it drops the window (no estimate until
    ``min_samples`` agree), and the bound holds and is tight again on the new clock."""
    rng = np.random.default_rng(seed)
    estimator = ClockEstimator(min_samples=4)
    # The step falls between the exchanges step_index - 1 (over by 100 s + (step_index - 1) 0.1 s + 45 ms)
    # and step_index; no estimate is checked across it before an exchange sees it.
    clock = SimulatedClock(offset_s, drift_ppm, step_at_s=100.0 + (step_index - 0.5) * 0.1, step_s=step_s)
    after = []

    def record(index, sample, estimate):
        if index == step_index - 1:
            assert estimator.restarts == 0 and estimate is not None
        if index >= step_index:
            assert estimator.restarts == 1
            after.append(estimate)

    run_link(clock, estimator, rng, step_index + 30, 0.0, max_silence_s=0.0, on_estimate=record)
    assert [e is None for e in after[:4]] == [True, True, True, False]  # min_samples exchanges on the new clock
    assert max(e.uncertainty_s for e in after[12:]) < 0.3e-3


def test_bound_is_the_best_recent_exchange_not_an_average():
    """One quiet exchange among slow ones (a loaded machine): the bound is about its half delay, carried
    forward by the drift range, while the old fit's average-based bound would be milliseconds."""
    clock = SimulatedClock(0.02, 50.0)
    estimator = ClockEstimator()
    rng = np.random.default_rng(7)
    for k in range(60):
        forward, processing, backward = random_legs(rng)
        forward, backward = forward + 1e-3, backward + 1e-3  # round trips >= 2.2 ms
        if k == 57:
            forward, backward = 100e-6, 100e-6
        estimator.add(clock.exchange(10.0 + 0.1 * k, forward, processing, backward))
    now = 10.0 + 0.1 * 60
    estimate = estimator.estimate(now)
    assert estimate.min_delay_s < 0.25e-3
    assert abs(estimate.offset_s - clock.true_offset_s(now)) <= estimate.uncertainty_s
    # The quiet exchange's half delay (~0.12 ms) carried 0.3 s at the drift bound (200 ppm: 2 ms round trips
    # over 6 s do not pin the drift down): under half the least slow round trip.
    assert estimate.uncertainty_s < 0.2e-3


# ------------------------------------------------------------------------------------ zenoh


@pytest.fixture
def link():
    """A listening 'coordinator' session and a connected 'truck' session on a free loopback port."""
    endpoint = free_tcp_endpoint()
    coordinator = open_session(listen=[endpoint])
    truck = open_session(connect=[endpoint])
    try:
        yield coordinator, truck
    finally:
        truck.close()
        coordinator.close()


def true_offset_now(truck_clock: Clock) -> tuple[float, float, float]:
    """(coordinator time, the truck's true offset then, its tolerance): the truck clock read between two
    monotonic reads, retried until they are 20 us apart (a loaded machine may preempt in between)."""
    while True:
        before = time.monotonic()
        truck_s = truck_clock.now()
        after = time.monotonic()
        if after - before < 20e-6:
            return before, truck_s - (before + after) / 2, (after - before) / 2 + 1e-7


def check_within_bound(poller: ClockPoller, truck_clock: Clock, truck: str) -> tuple[float, float]:
    """The truck's (error, claimed bound) now, asserting the bound holds."""
    at_s, truth_s, tolerance_s = true_offset_now(truck_clock)
    estimate = poller.estimators[truck].estimate(at_s)
    error = abs(estimate.offset_s - truth_s)
    assert error <= estimate.uncertainty_s + tolerance_s, (error, estimate)
    return error, estimate.uncertainty_s


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("offset_s", "drift_ppm"), [(0.05, 100.0), (-0.05, -100.0)])
def test_zenoh_round_trip_estimates_a_skewed_truck_clock(link, offset_s, drift_ppm):
    coordinator, truck = link
    truck_clock = Clock(offset_s=offset_s, drift_ppm=drift_ppm)
    key = truck_key(SITE, "t1", "clock")
    responder = declare_clock_responder(truck, key, truck_clock.now, Outbox("t1", clock=truck_clock.now))
    poller = ClockPoller(coordinator, SITE, ["t1"], Outbox("coordinator"), period_s=0.02)
    try:
        with poller:
            def synchronised():
                estimate = poller.estimate("t1")
                return estimate if estimate and estimate.uncertainty_s < 1e-3 and estimate.samples >= 20 else None

            estimate = wait_for(synchronised, 20.0, "20 exchanges and a 1 ms bound")
            assert poller.require_synchronised(["t1"])["t1"].uncertainty_s < 1e-3
            checks = []
            for _ in range(20):  # the bound holds all along, on real round trips
                checks.append(check_within_bound(poller, truck_clock, "t1"))
                time.sleep(0.02)
            now, truth, _ = true_offset_now(truck_clock)
            predicted = poller.estimate("t1").to_truck_s(now) - now
    finally:
        responder.undeclare()
    assert abs(predicted - truth) < 1e-3
    assert estimate.min_delay_s < 5e-3
    assert poller.estimators["t1"].restarts == 0
    errors, bounds = np.array(checks).T * 1e6
    print(f"offset error max {errors.max():.1f} us, bound median {np.median(bounds):.1f} max {bounds.max():.1f} us, "
          f"min delay {estimate.min_delay_s * 1e6:.1f} us")


@pytest.mark.timeout(30)
def test_zenoh_truck_clock_step_restarts_its_estimate(link):
    coordinator, truck = link
    truck_clock = Clock(offset_s=0.02, drift_ppm=40.0)
    key = truck_key(SITE, "t1", "clock")
    responder = declare_clock_responder(truck, key, truck_clock.now, Outbox("t1", clock=truck_clock.now))
    poller = ClockPoller(coordinator, SITE, ["t1"], Outbox("coordinator"), period_s=0.02)
    try:
        with poller:
            wait_for(lambda: len(poller.estimators["t1"]) >= 10, 20.0, "10 exchanges")
            truck_clock.offset_s += 0.25  # e.g. the agent restarted its clock
            wait_for(lambda: poller.estimators["t1"].restarts >= 1, 10.0, "the step noticed")
            wait_for(lambda: poller.estimate("t1") is not None, 10.0, "an estimate on the stepped clock")
            _, bound = check_within_bound(poller, truck_clock, "t1")
    finally:
        responder.undeclare()
    assert poller.estimators["t1"].restarts == 1
    assert bound < 5e-3


@pytest.mark.timeout(30)
def test_missing_truck_refuses_a_move_and_bad_queries_get_errors(link):
    coordinator, truck = link
    truck_clock = Clock(offset_s=0.01)
    key = truck_key(SITE, "t1", "clock")
    responder = declare_clock_responder(truck, key, truck_clock.now, Outbox("t1", clock=truck_clock.now))
    try:
        # A malformed query gets an error reply; the responder keeps answering.
        def error_reply():
            replies = list(coordinator.get(key, payload=b"junk", timeout=1.0))
            return replies and replies[0].err is not None and replies[0].err.payload.to_string()

        assert "malformed" in wait_for(error_reply, 10.0, "an error reply")
        assert wait_for(lambda: request_clock_sample(coordinator, key, Outbox("c"), time.monotonic, 1.0), 10.0,
                        "a clock reply") is not None
        poller = ClockPoller(coordinator, SITE, ["t1", "t9"], Outbox("coordinator"), period_s=0.02, timeout_s=0.2)
        with poller:
            wait_for(lambda: len(poller.estimators["t1"]) >= 5 and poller.failures["t9"] >= 2, 20.0, "polls")
            # A bound this loaded machine always meets for t1: only the missing t9 may be named.
            with pytest.raises(Refusal, match="t9: no clock estimate yet") as refusal:
                poller.require_synchronised(["t1", "t9"], max_uncertainty_s=0.05)
            assert "t1" not in str(refusal.value)
            with pytest.raises(Refusal, match="clock uncertainty"):
                poller.require_synchronised(["t1"], max_uncertainty_s=1e-9)
            assert poller.to_truck_s("t1")(100.0) == pytest.approx(100.0 + poller.estimate("t1").offset_s, abs=1e-3)
    finally:
        responder.undeclare()


def test_session_endpoints_are_checked():
    assert check_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    assert check_endpoint("tcp/[::1]:7447") == "tcp/[::1]:7447"
    for bad, message in [("tcp/0.0.0.0:7447", "wildcard"), ("tcp/[::]:7447", "wildcard"), ("tcp/host:1", "literal IP"),
                         ("tcp/127.0.0.1:0", "port"), ("serial//dev/tty", "PROTO/ADDRESS:PORT"),
                         ("ws/127.0.0.1:80", "protocol"), ("udp/224.0.0.224:7446", "multicast")]:
        with pytest.raises(InputError, match=message):
            check_endpoint(bad)
    with pytest.raises(InputError, match="at least one"):
        session_config()
    config = session_config(listen=["tcp/127.0.0.1:7447"])
    assert '"enabled":false' in config.get_json("scouting/multicast").replace(" ", "")


def test_listen_port_in_use_is_a_clear_error():
    endpoint = free_tcp_endpoint()
    first = open_session(listen=[endpoint])
    try:
        with pytest.raises(InputError, match="cannot open zenoh session"):
            open_session(listen=[endpoint])
    finally:
        first.close()
