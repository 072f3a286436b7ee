"""Clock-offset estimation: the pure estimator on synthetic exchanges, and real Zenoh loopback round trips."""

from __future__ import annotations

import time

import numpy as np
import pytest

from coordinator.clocksync import ClockEstimate, ClockEstimator, ClockPoller, ClockSample, request_clock_sample
from coordinator.errors import InputError, Refusal
from coordinator.zenoh_session import check_endpoint, free_tcp_endpoint, open_session, session_config
from firmware_host.clock import Clock
from firmware_host.protocol import Outbox, declare_clock_responder, truck_key

SITE = "test-site"


def synthetic_samples(offset_s: float, drift_ppm: float, count: int, period_s: float, seed: int = 0,
                      outliers: int = 0) -> list[ClockSample]:
    """Exchanges with a remote clock r(c) = offset + c (1 + drift), asymmetric random delays."""
    rng = np.random.default_rng(seed)

    def remote(c: float) -> float:
        return offset_s + c * (1 + drift_ppm * 1e-6)

    samples = []
    slow = set(rng.choice(count, size=outliers, replace=False)) if outliers else set()
    for k in range(count):
        t1 = 10.0 + k * period_s
        forward = 80e-6 + rng.exponential(60e-6) + (rng.uniform(5e-3, 30e-3) if k in slow else 0.0)
        backward = 120e-6 + rng.exponential(40e-6)
        processing = rng.uniform(10e-6, 50e-6)
        t2 = remote(t1 + forward)
        t3 = t2 + processing * (1 + drift_ppm * 1e-6)
        t4 = t1 + forward + processing + backward
        samples.append(ClockSample(t1, t2, t3, t4))
    return samples


def true_offset(offset_s: float, drift_ppm: float, c: float) -> float:
    return offset_s + c * drift_ppm * 1e-6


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


def wait_for(condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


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
            now = time.monotonic()
            truth = truck_clock.now() - now
            predicted = poller.estimate("t1").to_truck_s(now) - now
    finally:
        responder.undeclare()
    assert abs(estimate.offset_s - truth) < 1e-3
    assert abs(predicted - truth) < 1e-3
    assert estimate.min_delay_s < 5e-3
    print(f"offset error {abs(estimate.offset_s - truth) * 1e6:.1f} us, bound {estimate.uncertainty_s * 1e6:.1f} us, "
          f"min delay {estimate.min_delay_s * 1e6:.1f} us")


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
