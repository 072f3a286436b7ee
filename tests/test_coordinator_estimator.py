"""Fusion of pair telemetry into the end-effector state, and snag detection."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.errors import RdcrError
from coordinator.model.kinematics import ForwardKinematicsError, cable_rates, inverse_kinematics
from coordinator.model.robot import Robot
from coordinator.model.statics import cable_tensions
from coordinator.service.estimator import EstimatorConfig, PairReading, fuse


def readings_at(robot: Robot, position_m: np.ndarray, velocity_mps: np.ndarray) -> dict[str, PairReading]:
    lengths = inverse_kinematics(robot, position_m)[0]
    rates = cable_rates(robot, position_m, velocity_mps)[0]
    tensions = cable_tensions(robot, position_m).pair_tension_n[0]
    return {key: PairReading(float(length), float(rate), float(tension))
            for key, length, rate, tension in zip(robot.keys, lengths, rates, tensions, strict=True)}


@pytest.mark.parametrize("robot_name", ["paper_robot", "square_robot"])
def test_position_velocity_and_tensions_come_back(robot_name: str, request: pytest.FixtureRequest):
    robot = request.getfixturevalue(robot_name)
    position, velocity = np.array([2.0, -1.5, 3.5]), np.array([0.3, -0.1, 0.05])
    state = fuse(robot, readings_at(robot, position, velocity), time_s=12.5)
    assert state.position_m == pytest.approx(position, abs=1e-6)
    assert state.velocity_mps == pytest.approx(velocity, abs=1e-6)
    assert state.model_tension_n == pytest.approx(state.measured_tension_n, rel=1e-6)
    assert state.snags == () and state.pairs == tuple(robot.keys) and state.time_s == 12.5


def test_a_pair_far_from_the_model_tension_is_a_snag(paper_robot: Robot):
    readings = readings_at(paper_robot, np.array([0.0, 0.0, 3.0]), np.zeros(3))
    key = paper_robot.keys[1]
    model_n = readings[key].tension_n
    config = EstimatorConfig(snag_threshold_n=100.0, snag_fraction=0.2)
    within = {**readings, key: PairReading(readings[key].length_m, 0.0, model_n * 1.15)}
    assert fuse(paper_robot, within, 0.0, config).snags == ()
    snagged = {**readings, key: PairReading(readings[key].length_m, 0.0, model_n * 1.5)}
    (snag,) = fuse(paper_robot, snagged, 0.0, config).snags
    assert key in snag and "snagged" in snag


def test_missing_or_inconsistent_pairs_are_named(paper_robot: Robot):
    readings = readings_at(paper_robot, np.array([0.0, 0.0, 3.0]), np.zeros(3))
    missing = dict(readings)
    del missing[paper_robot.keys[2]]
    with pytest.raises(RdcrError, match=paper_robot.keys[2]):
        fuse(paper_robot, missing, 0.0)
    far = {**readings, paper_robot.keys[0]: PairReading(1.0, 0.0, 500.0)}  # 1 m: the spheres cannot meet
    with pytest.raises(ForwardKinematicsError, match="do not meet"):
        fuse(paper_robot, far, 0.0)
