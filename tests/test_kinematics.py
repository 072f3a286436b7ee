"""Kinematics: IK/FK round trip, Jacobian against finite differences, refusals with numbers."""

from __future__ import annotations

import re

import numpy as np
import pytest
from helpers.geometry import sew_points
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from coordinator.model.kinematics import (
    ForwardKinematicsError,
    cable_rates,
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    trilaterate,
)
from coordinator.model.robot import Robot
from coordinator.model.statics import equilibrium_feasible

_FRACTION = st.floats(0.15, 0.85)  # of the pulleys' bounding box: mostly inside the workspace
_HEIGHT = st.floats(-5.0, 8.5, allow_nan=False)


def test_inverse_kinematics_is_the_distance_between_real_pulley_and_attachment(paper_robot: Robot) -> None:
    point = np.array([1.5, -2.0, 3.0])
    lengths = inverse_kinematics(paper_robot, point)[0]
    for pair, length in zip(paper_robot.pairs, lengths, strict=True):
        for pulley, attachment in zip(pair.pulleys_m, pair.attachments_m, strict=True):
            assert np.linalg.norm(pulley - (point + attachment)) == pytest.approx(length, abs=1e-12)


@pytest.mark.parametrize("fixture", ["paper_robot", "square_robot"])
@settings(max_examples=40, deadline=None)
@given(u=_FRACTION, v=_FRACTION, z=_HEIGHT)
def test_round_trip_within_a_nanometre(fixture: str, u: float, v: float, z: float, request) -> None:
    robot = request.getfixturevalue(fixture)
    corners = robot.virtual_pulleys_m[:, :2]
    low, high = corners.min(axis=0), corners.max(axis=0)
    point = np.array([low[0] + u * (high[0] - low[0]), low[1] + v * (high[1] - low[1]), z])
    assume(equilibrium_feasible(robot, point)[0])
    solution = forward_kinematics(robot, inverse_kinematics(robot, point))
    assert np.max(np.abs(solution.position_m[0] - point)) < 1e-9
    assert solution.residual_m[0] < 1e-9


@pytest.mark.parametrize("fixture", ["paper_robot", "square_robot"])
def test_round_trip_batch_over_the_workspace(fixture: str, request) -> None:
    robot = request.getfixturevalue(fixture)
    points = sew_points(robot, 5000, seed=1)
    solution = forward_kinematics(robot, inverse_kinematics(robot, points))
    assert np.max(np.abs(solution.position_m - points)) < 1e-9


def test_upper_root_mirrors_the_lower_one_in_the_pulley_plane(paper_robot: Robot) -> None:
    point = np.array([2.0, 1.0, 4.0])
    centres = paper_robot.virtual_pulleys_m
    radii = inverse_kinematics(paper_robot, point)[0]
    lower, lower_miss = trilaterate(centres, radii, root="lower")
    upper, _ = trilaterate(centres, radii, root="upper")
    np.testing.assert_allclose(lower[0], point, atol=1e-9)
    # All pulleys at 10 m: the other root is the mirror image through z = 10.
    np.testing.assert_allclose(upper[0], [2.0, 1.0, 16.0], atol=1e-9)
    assert lower_miss[0] == 0.0
    with pytest.raises(ValueError, match="root"):
        trilaterate(centres, radii, root="middle")


@pytest.mark.parametrize("fixture", ["paper_robot", "square_robot"])
def test_jacobian_matches_finite_differences(fixture: str, request) -> None:
    robot = request.getfixturevalue(fixture)
    points = sew_points(robot, 20, seed=2)
    step_m = 1e-6
    matrices = jacobian(robot, points)
    for k in range(3):
        offset = np.zeros(3)
        offset[k] = step_m
        numeric = (inverse_kinematics(robot, points + offset) - inverse_kinematics(robot, points - offset)) / (
            2 * step_m
        )
        # dL/dt = M dP/dt, so column k of M is dL/dP_k.
        np.testing.assert_allclose(matrices[:, :, k], numeric, atol=1e-8)


def test_cable_rates_match_the_length_change_along_the_velocity(paper_robot: Robot) -> None:
    point, velocity = np.array([1.0, 2.0, 3.0]), np.array([0.3, -0.2, 0.1])
    dt_s = 1e-6
    numeric = (inverse_kinematics(paper_robot, point + velocity * dt_s) - inverse_kinematics(
        paper_robot, point - velocity * dt_s)) / (2 * dt_s)
    np.testing.assert_allclose(cable_rates(paper_robot, point, velocity), numeric, atol=1e-8)


def _reported_mm(message: str) -> float:
    match = re.search(r"miss by (\d+\.\d) mm", message)
    assert match, message
    return float(match.group(1))


@pytest.mark.parametrize("shortfall_m", [0.1, 0.5, 3.0])
def test_spheres_miss_is_reported_in_mm(paper_robot: Robot, shortfall_m: float) -> None:
    # At pulley height minus 1 m the spheres meet at a shallow angle: shortened lengths make them miss.
    point = np.array([0.0, 0.0, 9.0])
    lengths = inverse_kinematics(paper_robot, point)[0] - shortfall_m
    _, miss = trilaterate(paper_robot.virtual_pulleys_m, lengths)
    with pytest.raises(ForwardKinematicsError) as caught:
        forward_kinematics(paper_robot, lengths)
    message = str(caught.value)
    assert all(key in message for key in paper_robot.keys)
    assert _reported_mm(message) == pytest.approx(miss[0] * 1e3, abs=0.05)
    assert miss[0] > 0
    # Lengthening the shortened cables back by the reported amount (or more) makes the spheres meet.
    _, restored = trilaterate(paper_robot.virtual_pulleys_m, lengths + shortfall_m)
    assert restored[0] == 0.0


def test_a_miss_within_the_tolerance_is_accepted(paper_robot: Robot) -> None:
    point = np.array([0.0, 0.0, 9.0])
    lengths = inverse_kinematics(paper_robot, point)[0] - 0.02
    _, miss = trilaterate(paper_robot.virtual_pulleys_m, lengths)
    assert 0 < miss[0] < 5e-3
    solution = forward_kinematics(paper_robot, lengths)
    # The returned point is the radical centre: every length within the miss of its sphere. Near the
    # pulley plane that is a large error in z (here 1 m): FK is ill-conditioned there.
    mismatch = inverse_kinematics(paper_robot, solution.position_m)[0] - lengths
    assert np.max(np.abs(mismatch)) == pytest.approx(miss[0], rel=1e-6)
    with pytest.raises(ForwardKinematicsError):
        forward_kinematics(paper_robot, lengths, tolerance_m=miss[0] / 2)


def test_spheres_miss_in_a_batch_names_the_pose(paper_robot: Robot) -> None:
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 9.0]])
    lengths = inverse_kinematics(paper_robot, points)
    lengths[1] -= 1.0
    with pytest.raises(ForwardKinematicsError, match=r"^pose 2: "):
        forward_kinematics(paper_robot, lengths)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -1.0, 0.0])
def test_non_finite_or_non_positive_lengths_are_refused(paper_robot: Robot, bad: float) -> None:
    lengths = inverse_kinematics(paper_robot, np.array([0.0, 0.0, 2.0]))[0]
    lengths[1] = bad
    with pytest.raises(ForwardKinematicsError):
        forward_kinematics(paper_robot, lengths)


@pytest.mark.parametrize("pair_index", [0, 1, 2, 3])
def test_four_pair_inconsistent_lengths_are_refused_with_each_pairs_residual(
    square_robot: Robot, pair_index: int
) -> None:
    point = np.array([3.0, -2.0, 4.0])
    lengths = inverse_kinematics(square_robot, point)[0]
    lengths[pair_index] += 0.1
    with pytest.raises(ForwardKinematicsError) as caught:
        forward_kinematics(square_robot, lengths)
    message = str(caught.value)
    assert "inconsistent" in message and "tolerance 5.0 mm" in message
    reported = {key: float(mm) for key, mm in re.findall(r"(t\d/w\d) ([+-]\d+\.\d) mm", message)}
    assert list(reported) == square_robot.keys
    # The residuals are those of the least-squares fit: model distances minus the given lengths.
    fit = forward_kinematics(square_robot, lengths, tolerance_m=1.0).position_m
    expected_mm = (inverse_kinematics(square_robot, fit)[0] - lengths) * 1e3
    np.testing.assert_allclose(list(reported.values()), expected_mm, atol=0.051)
    rms_mm = float(re.search(r"RMS residual (\d+\.\d) mm", message).group(1))
    assert rms_mm == pytest.approx(np.sqrt(np.mean(expected_mm**2)), abs=0.051)


def test_four_pair_small_noise_is_accepted_with_its_residual(square_robot: Robot) -> None:
    point = np.array([3.0, -2.0, 4.0])
    lengths = inverse_kinematics(square_robot, point)[0] + np.array([0.002, -0.001, 0.0, 0.001])
    solution = forward_kinematics(square_robot, lengths)
    assert 0 < solution.residual_m[0] < 5e-3
    assert np.linalg.norm(solution.position_m[0] - point) < 0.01


def test_four_pair_lengths_whose_first_spheres_miss_are_refused_not_crashed(square_robot: Robot) -> None:
    # The first three spheres do not meet: the start lies in the pulley plane (singular Gauss-Newton).
    with pytest.raises(ForwardKinematicsError, match="inconsistent"):
        forward_kinematics(square_robot, np.array([30.0, 30.0, 30.0, 31.0]))
