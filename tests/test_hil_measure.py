"""What the benchmarks read from the plant log: freezes of a moving cable."""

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
