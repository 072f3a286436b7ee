"""Drum model and CiA 402 pure logic: conversions round-trip and agree with their derivatives."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_host.can import cia402 as od
from firmware_host.can.winch import CableModel
from firmware_host.config import DrumConfig

PLAIN = DrumConfig(radius_m=0.1, gear_ratio=10.0, counts_per_rev=4096, direction=1, cable_length_m=80.0,
                   routing_offset_m=3.0)
BUILDUP = DrumConfig(radius_m=0.1, gear_ratio=10.0, counts_per_rev=4096, direction=-1, cable_length_m=80.0,
                     routing_offset_m=3.0, layer_buildup_m=0.004, turns_per_layer=25)


def test_plain_drum_is_linear() -> None:
    model = CableModel(PLAIN)
    counts_per_m = 10.0 * 4096 / (2 * math.pi * 0.1)
    assert model.counts(77.0) == pytest.approx(0.0)  # all cable paid out
    assert model.counts(76.0) == pytest.approx(counts_per_m)  # reeling in raises counts (direction +1)
    assert model.length_m(model.counts(12.5)) == pytest.approx(12.5)


@given(st.floats(min_value=2.0, max_value=70.0))
def test_buildup_round_trip(length_m: float) -> None:
    model = CableModel(BUILDUP)
    assert model.length_m(model.counts(length_m)) == pytest.approx(length_m, abs=1e-9)


@given(st.floats(min_value=2.0, max_value=70.0), st.floats(min_value=-1.0, max_value=1.0))
def test_rates_match_the_derivative(length_m: float, rate_mps: float) -> None:
    model = CableModel(BUILDUP)
    counts = model.counts(length_m)
    h = 1e-4
    numeric = (model.counts(length_m + h) - model.counts(length_m - h)) / (2 * h)
    assert model.counts_per_s(rate_mps, counts) == pytest.approx(numeric * rate_mps, rel=1e-4, abs=1e-6)
    assert model.rate_mps(model.counts_per_s(rate_mps, counts), counts) == pytest.approx(rate_mps, abs=1e-12)


def test_buildup_grows_the_radius() -> None:
    model = CableModel(BUILDUP)
    assert model.radius_m(model.counts(77.0)) == pytest.approx(0.1)
    assert model.radius_m(model.counts(10.0)) > 0.1 + 0.004 * 3  # ~67 m wound: several layers


@given(st.floats(min_value=0.0, max_value=10_000.0), st.floats(min_value=2.0, max_value=70.0))
def test_torque_and_tension_are_inverse(tension_n: float, length_m: float) -> None:
    for drum in (PLAIN, BUILDUP):
        model = CableModel(drum)
        counts = model.counts(length_m)
        assert model.tension_n(model.torque_nm(tension_n, counts), counts) == pytest.approx(tension_n, abs=1e-9)


def test_tension_from_torque_uses_gear_and_radius() -> None:
    model = CableModel(PLAIN)
    assert model.tension_n(2.0, 0.0) == pytest.approx(2.0 * 10.0 / 0.1)


@pytest.mark.parametrize(("word", "state"), [
    (0x0250, od.State.SWITCH_ON_DISABLED), (0x0231, od.State.READY_TO_SWITCH_ON),
    (0x0233, od.State.SWITCHED_ON), (0x1237, od.State.OPERATION_ENABLED), (0x0217, od.State.QUICK_STOP_ACTIVE),
    (0x021F, od.State.FAULT_REACTION_ACTIVE), (0x0218, od.State.FAULT), (0x0000, od.State.NOT_READY_TO_SWITCH_ON),
])
def test_statusword_decoding(word: int, state: od.State) -> None:
    assert od.decode_state(word) is state


def test_interpolation_period() -> None:
    assert od.interpolation_period(0.004) == (4, -3)
    assert od.interpolation_period(0.0025) == (25, -4)
    with pytest.raises(ValueError, match="no exact"):
        od.interpolation_period(1 / 300)
