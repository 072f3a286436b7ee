"""Crossbar alignment: the turn to make, and the platform rotation a misalignment causes."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.calibration.alignment import (
    align_crossbars,
    bearing_deg,
    misalignment_sensitivity,
    platform_rotation,
    required_rotation_deg,
    side_bearing_deg,
)
from coordinator.calibration.gps import crossbar_pulleys_m
from coordinator.errors import InputError
from coordinator.model.robot import Robot

CENTRE = np.array([0.0, 0.0, 3.0])


def test_bearings_and_turns(paper_robot: Robot) -> None:
    assert bearing_deg(np.array([0.0, 1.0, 0.0])) == 0.0
    assert bearing_deg(np.array([1.0, 0.0, 0.0])) == 90.0
    assert side_bearing_deg(paper_robot, "t3/w1") == pytest.approx(90.0)
    assert side_bearing_deg(paper_robot, "t1/w1") == pytest.approx(330.0, abs=1e-4)
    assert required_rotation_deg(paper_robot, "t3/w1", 88.0) == pytest.approx(2.0)
    assert required_rotation_deg(paper_robot, "t1/w1", 5.0) == pytest.approx(-35.0, abs=1e-4)  # wraps through north
    # Turning by the answer makes the crossbar's pulleys parallel to the attachment side.
    turn = align_crossbars(paper_robot, {"t1/w1": 333.0})[0]
    pulleys = crossbar_pulleys_m(np.zeros(3), 2.0, turn.heading_deg + turn.rotation_deg)
    side = paper_robot.pairs[0].attachments_m[1] - paper_robot.pairs[0].attachments_m[0]
    assert np.allclose(pulleys[1] - pulleys[0], side, atol=1e-5)
    with pytest.raises(InputError, match="unknown pair 't7/w1'"):
        required_rotation_deg(paper_robot, "t7/w1", 0.0)


def test_aligned_crossbars_keep_the_platform_level(paper_robot: Robot) -> None:
    pose = platform_rotation(paper_robot, np.zeros(3), CENTRE)
    assert pose.rotation_deg == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(pose.position_m, CENTRE, atol=1e-9)


def test_all_crossbars_turned_alike_turn_the_platform_rigidly(paper_robot: Robot) -> None:
    pose = platform_rotation(paper_robot, np.full(3, 1.0), CENTRE)
    assert pose.yaw_deg == pytest.approx(-1.0, abs=1e-6)  # clockwise by 1 deg: yaw -1 deg
    assert abs(pose.roll_deg) < 1e-6 and abs(pose.pitch_deg) < 1e-6
    assert pose.length_residual_m < 1e-9


def test_one_misaligned_crossbar_tilts_the_platform(paper_robot: Robot) -> None:
    sensitivity = misalignment_sensitivity(paper_robot, CENTRE)
    # By symmetry each crossbar has the same effect; it tilts far more than it yaws.
    assert np.allclose(sensitivity[:, 0], sensitivity[0, 0], rtol=1e-3)
    assert sensitivity[0, 0] > 1.0 and abs(sensitivity[0, 1]) < 0.5
    small = platform_rotation(paper_robot, np.array([0.2, 0.0, 0.0]), CENTRE)
    assert small.rotation_deg == pytest.approx(0.2 * sensitivity[0, 0], rel=0.02)  # linear for small angles
    with pytest.raises(InputError, match="expected 3 finite angles"):
        platform_rotation(paper_robot, np.array([np.nan, 0.0, 0.0]), CENTRE)


def test_four_pairs_least_squares_pose(square_robot: Robot) -> None:
    pose = platform_rotation(square_robot, np.array([1.0, 0.0, 0.0, 0.0]), CENTRE)
    assert pose.rotation_deg > 0.5 and pose.length_residual_m > 0.0
