"""Trajectory playback within movement authority: hold before authority, nominal timing, stop ramp."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_host.control.playback import PlaybackError, TrajectoryPlayback
from firmware_host.wire.timescale import MAX_CATCH_UP_S, catch_up_ramp_s, path_time

STEP_S = 0.01
DURATION_S = 4.0


def _rest_to_rest(start_m: float, travel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Quintic rest-to-rest lengths and rates sampled at STEP_S over DURATION_S."""
    x = np.arange(0.0, DURATION_S + STEP_S / 2, STEP_S) / DURATION_S
    shape = 10 * x**3 - 15 * x**4 + 6 * x**5
    slope = (30 * x**2 - 60 * x**3 + 30 * x**4) / DURATION_S
    return start_m + travel_m * shape, travel_m * slope


def _playback(t0_s: float, start_m: float, travel_m: float, *, final: bool = True, chunks: int = 4):
    lengths, rates = _rest_to_rest(start_m, travel_m)
    playback = TrajectoryPlayback("m1", "w1", "0" * 64)
    for part in np.array_split(np.arange(len(lengths)), chunks):
        playback.add_chunk(t0_s + part[0] * STEP_S, STEP_S, lengths[part].tolist(), rates[part].tolist(),
                           final and part[-1] == len(lengths) - 1)
    return playback, lengths


def test_holds_the_first_sample_until_authority_arrives():
    playback, lengths = _playback(100.0, 30.0, 2.0)
    for t in (99.0, 100.0, 101.5):
        setpoint = playback.sample(t)
        assert setpoint.length_m == pytest.approx(lengths[0]) and setpoint.rate_mps == 0.0
    assert not playback.finished(101.5)


def test_full_authority_plays_nominal_timing_and_holds_the_end():
    playback, lengths = _playback(100.0, 30.0, 2.0)
    playback.grant(until_s=200.0, ramp_s=0.5, now_s=99.9)
    assert playback.sample(102.0).length_m == pytest.approx(31.0, abs=1e-6)  # half way
    assert playback.sample(102.0).rate_mps == pytest.approx(2.0 * 30 / 16 / DURATION_S, rel=1e-3)
    end = playback.sample(150.0)
    assert end.length_m == pytest.approx(lengths[-1]) and end.rate_mps == 0.0
    assert playback.finished(150.0)


def test_lapsed_authority_stops_every_winch_at_the_same_path_time():
    first, _ = _playback(100.0, 30.0, 2.0)
    second, _ = _playback(100.0, 25.0, -1.5)
    reference, _ = _playback(100.0, 30.0, 2.0)
    reference.grant(until_s=200.0, ramp_s=0.6, now_s=99.9)
    for playback in (first, second):
        playback.grant(until_s=101.0, ramp_s=0.6, now_s=99.9)
    times = np.arange(100.0, 103.0, 0.004)
    taus, _ = path_time(times, 101.0, 0.6)
    for t, tau in zip(times, taus, strict=True):
        # The ramp plays the nominal trajectory at path time tau: the same point of the same path.
        assert first.sample(t).length_m == pytest.approx(reference.sample(float(tau)).length_m, abs=1e-9)
    rest = first.sample(102.0).length_m
    assert first.sample(103.0).length_m == pytest.approx(rest) and first.sample(103.0).rate_mps == 0.0
    assert first.finished(102.0) and second.finished(102.0)
    assert abs(rest - 30.0) < 1.0  # stopped part way


def test_extensions_after_the_ramp_began_are_ignored():
    playback, _ = _playback(100.0, 30.0, 2.0)
    playback.grant(until_s=101.0, ramp_s=0.6, now_s=99.9)
    playback.grant(until_s=105.0, ramp_s=0.6, now_s=101.2)
    assert playback.authority_until_s == 101.0
    playback2, _ = _playback(100.0, 30.0, 2.0)
    playback2.grant(until_s=101.0, ramp_s=0.6, now_s=99.9)
    playback2.grant(until_s=105.0, ramp_s=0.6, now_s=100.9)
    assert playback2.authority_until_s == 105.0


def _nominal_rate_mps(t_s: float) -> float:
    nominal, _ = _playback(100.0, 30.0, 2.0)
    nominal.grant(until_s=200.0, ramp_s=0.6, now_s=99.9)
    return nominal.sample(t_s).rate_mps


def _pulled_in(until_s: float, ramp_s: float, heard_s: float) -> TrajectoryPlayback:
    playback, _ = _playback(100.0, 30.0, 2.0)
    playback.grant(until_s=110.0, ramp_s=0.6, now_s=99.9)
    playback.grant(until_s=until_s, ramp_s=ramp_s, now_s=heard_s)
    return playback


@pytest.mark.parametrize("late_s", [0.004, 0.01, MAX_CATCH_UP_S])
def test_a_pull_in_heard_late_is_caught_up_and_rests_where_the_others_do(late_s):
    on_time = _pulled_in(101.0, 0.5, heard_s=100.99)
    late = _pulled_in(101.0, 0.5, heard_s=101.0 + late_s)
    assert late.authority_until_s == 101.0 + late_s  # ramps from when it heard, shorter
    times = np.arange(101.0, 101.6, 0.001)
    gap_m = max(abs(late.sample(t).length_m - on_time.sample(t).length_m) for t in times)
    peak_rate_mps = _nominal_rate_mps(101.25)  # the highest it passes through in this stop
    # Path times at most 3/16 of the lateness apart on the way (timescale), none at rest.
    assert gap_m <= peak_rate_mps * 3 / 16 * late_s * 1.01
    assert gap_m > peak_rate_mps * late_s / 16  # it did ramp differently
    assert late.sample(101.6).length_m == pytest.approx(on_time.sample(101.6).length_m, abs=1e-9)
    assert late.finished(101.5) and on_time.finished(101.5)
    ramped_from_now = _pulled_in(101.0 + late_s, 0.5, heard_s=101.0 + late_s)  # what it did before
    rest_gap_m = ramped_from_now.sample(101.6).length_m - on_time.sample(101.6).length_m
    assert rest_gap_m == pytest.approx(_nominal_rate_mps(101.25 + late_s / 2) * late_s, rel=0.01)


def test_a_pull_in_heard_too_late_is_caught_up_only_in_part():
    on_time = _pulled_in(101.0, 0.5, heard_s=100.99)
    late = _pulled_in(101.0, 0.5, heard_s=101.04)
    rest_gap_m = late.sample(101.6).length_m - on_time.sample(101.6).length_m
    uncaught_s = 0.04 - MAX_CATCH_UP_S  # it rests this much path time further on
    assert rest_gap_m == pytest.approx(_nominal_rate_mps(101.25 + uncaught_s / 2) * uncaught_s, rel=0.01)


def test_catching_up_never_halves_a_short_ramp():
    assert catch_up_ramp_s(0.5, 0.01) == pytest.approx(0.48)
    assert catch_up_ramp_s(0.5, 1.0) == pytest.approx(0.5 - 2 * MAX_CATCH_UP_S)
    assert catch_up_ramp_s(0.04, 0.03) == pytest.approx(0.02)  # a short ramp another sender granted
    late = _pulled_in(101.0, 0.04, heard_s=101.03)
    assert late.sample(101.05) is not None and late.finished(101.06)


def test_a_pull_in_may_shorten_the_ramp_and_nothing_else_may():
    playback, _ = _playback(100.0, 30.0, 2.0)
    playback.grant(until_s=101.0, ramp_s=0.6, now_s=99.9)
    with pytest.raises(PlaybackError, match="only a pull-in may shorten it"):
        playback.grant(until_s=101.5, ramp_s=0.3, now_s=100.2)  # an extension keeps its ramp
    with pytest.raises(PlaybackError, match="ramp changed"):
        playback.grant(until_s=100.5, ramp_s=0.9, now_s=100.2)  # no pull-in lengthens it
    playback.grant(until_s=100.5, ramp_s=0.3, now_s=100.2)  # the quick ramp of an e-stop
    assert playback.authority_until_s == 100.5
    assert not playback.finished(100.79) and playback.finished(100.81)  # at rest after T_a + 0.3 s
    quick_rest = playback.sample(101.0).length_m
    slow, _ = _playback(100.0, 30.0, 2.0)
    slow.grant(until_s=100.5, ramp_s=0.6, now_s=99.9)
    assert abs(quick_rest - 30.0) < abs(slow.sample(102.0).length_m - 30.0)  # stopped sooner on the same path
    late, _ = _playback(100.0, 30.0, 2.0)
    late.grant(until_s=100.5, ramp_s=0.6, now_s=99.9)
    late.grant(until_s=100.5, ramp_s=0.3, now_s=100.6)  # the slow ramp already began: irrevocable
    assert not late.finished(100.9) and late.finished(101.11)


def test_refusals():
    playback, _ = _playback(100.0, 30.0, 2.0)
    with pytest.raises(PlaybackError, match="after the start"):
        playback.grant(until_s=110.0, ramp_s=0.6, now_s=100.5)
    playback.grant(until_s=110.0, ramp_s=0.6, now_s=100.0)
    with pytest.raises(PlaybackError, match="ramp changed"):
        playback.grant(until_s=111.0, ramp_s=0.7, now_s=100.1)
    stopped, _ = _playback(100.0, 30.0, 2.0)
    stopped.stop(99.0)
    with pytest.raises(PlaybackError, match="stopped"):
        stopped.grant(until_s=110.0, ramp_s=0.6, now_s=99.5)
    empty = TrajectoryPlayback("m2", "w1", "0" * 64)
    assert empty.sample(1.0) is None
    with pytest.raises(PlaybackError, match="before any"):
        empty.grant(until_s=2.0, ramp_s=0.5, now_s=1.0)


def test_beyond_the_streamed_samples_there_is_no_setpoint():
    lengths, rates = _rest_to_rest(30.0, 2.0)
    playback = TrajectoryPlayback("m1", "w1", "0" * 64)
    playback.add_chunk(100.0, STEP_S, lengths[:100].tolist(), rates[:100].tolist(), False)
    playback.grant(until_s=110.0, ramp_s=0.6, now_s=99.9)
    assert playback.sample(100.5) is not None
    assert playback.sample(101.5) is None


def test_a_local_pull_in_only_shortens_a_running_authority():
    playback, _ = _playback(100.0, 30.0, 2.0)
    assert not playback.pull_in(100.5, now_s=99.0)  # no authority yet: nothing to pull in
    playback.grant(until_s=101.0, ramp_s=0.6, now_s=99.9)
    assert playback.pull_in(102.0, now_s=100.0) and playback.authority_until_s == 101.0  # never extends
    assert playback.pull_in(100.4, now_s=100.2) and playback.authority_until_s == 100.4
    assert playback.pull_in(99.0, now_s=100.3) and playback.authority_until_s == 100.3  # never before now
    assert not playback.pull_in(100.35, now_s=100.5)  # the ramp began: irrevocable
    assert playback.authority_until_s == 100.3
