"""What the benchmarks read from the plant log: freezes of a moving cable, the swing a stop leaves."""

from __future__ import annotations

import numpy as np
import pytest

from hil.physics.measure import PlantRecords


def _records(lengths_m: np.ndarray, step_s: float = 0.004) -> PlantRecords:
    count = len(lengths_m)
    return PlantRecords(np.arange(count) * step_s, np.zeros((count, 3)), np.zeros((count, lengths_m.shape[1])),
                        lengths_m)


def test_a_moving_cable_that_stands_still_is_a_freeze_and_a_resting_one_is_not():
    moving = 10.0 + 0.001 * np.arange(40)  # 1 mm per 4 ms step
    frozen = moving.copy()
    frozen[20:25] = frozen[19]  # no new setpoint for 5 steps, then the catch-up jump to where it should be
    resting = np.full(40, 12.0)  # never moves: not a freeze
    stopping = moving.copy()
    stopping[30:] = stopping[30]  # comes to rest at the end: not a freeze
    records = _records(np.column_stack([moving, frozen, resting, stopping]))
    assert records.worst_freeze_s() == pytest.approx(5 * 0.004)
    assert _records(np.column_stack([moving, resting, stopping])).worst_freeze_s() == 0.0


def test_the_residual_motion_is_the_swing_left_two_seconds_after_the_drums_stop():
    step_s = 0.01
    times = np.arange(0.0, 6.0, step_s)
    lengths = np.where(times < 1.0, 10.0 + times, 11.0)[:, None]  # the drums stop at 1 s
    swing_m = 0.008 * np.exp(-(times - 1.0).clip(0.0) / 1.5) * np.sin(2 * np.pi * times)  # a decaying swing
    positions = np.column_stack([swing_m, np.zeros_like(times), np.full_like(times, 3.0)])
    records = PlantRecords(times, positions, np.zeros((len(times), 1)), lengths)
    after = times >= 1.0 + step_s + 2.0
    expected = np.max(np.abs(swing_m[after] - swing_m[-1]))
    assert records.residual_motion_m() == pytest.approx(expected)
    assert 0.001 < expected < 0.004  # the swing 2 s on, not the 8 mm it began with
    # Records that end before 2 s after the stop say nothing.
    assert records.between(0.0, 2.5).residual_motion_m() is None
