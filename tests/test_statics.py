"""Statics: balance, symmetry, the 4-pair distribution and its exact fallback, wrench feasibility."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.geometry import edited, sew_points
from scipy.optimize import linprog

from coordinator.model.robot import GRAVITY_MPS2, Robot
from coordinator.model.statics import (
    Wrench,
    cable_tensions,
    equilibrium_feasible,
    structure_matrix,
    wrench_feasible,
)


def _required_wrench(robot: Robot) -> np.ndarray:
    """What the cables must supply: the opposite of gravity acting at the com."""
    weight = np.array([0.0, 0.0, robot.platform.mass_kg * GRAVITY_MPS2])
    return np.concatenate([weight, np.cross(robot.platform.com_m, weight)])


def _flat(tensions: np.ndarray) -> np.ndarray:
    return tensions.reshape(len(tensions), -1)


def test_structure_matrix_columns_are_the_real_cables(square_robot: Robot) -> None:
    point = np.array([2.0, -3.0, 4.0])
    matrix = structure_matrix(square_robot, point)[0]
    column = 0
    for pair in square_robot.pairs:
        for pulley, attachment in zip(pair.pulleys_m, pair.attachments_m, strict=True):
            direction = pulley - (point + attachment)
            direction /= np.linalg.norm(direction)
            np.testing.assert_allclose(matrix[:3, column], direction, atol=1e-12)
            np.testing.assert_allclose(matrix[3:, column], np.cross(attachment, direction), atol=1e-12)
            column += 1


@pytest.mark.parametrize("com_m", [[0.0, 0.0, 0.0], [0.1, -0.05, -0.3]])
@pytest.mark.parametrize("robot_name", ["paper-triangle", "square-4pair"])
def test_tensions_balance_gravity(robot_name: str, com_m: list[float]) -> None:
    robot = edited(robot_name, com_m=com_m)
    points = sew_points(robot, 300, seed=4, z_range_m=(0.0, 8.0))
    solution = cable_tensions(robot, points)
    balance = np.einsum("nij,nj->ni", structure_matrix(robot, points), _flat(solution.tension_n))
    residual = balance - _required_wrench(robot)
    assert np.max(np.abs(residual)) < 1e-8 * robot.weight_n
    np.testing.assert_allclose(solution.pair_tension_n, solution.tension_n.sum(axis=2))


def test_three_pair_tensions_equal_a_direct_solve(paper_robot: Robot) -> None:
    points = sew_points(paper_robot, 200, seed=5)
    rhs = np.broadcast_to(_required_wrench(paper_robot), (len(points), 6))[:, :, None]
    direct = np.linalg.solve(structure_matrix(paper_robot, points), rhs)[:, :, 0]
    np.testing.assert_allclose(_flat(cable_tensions(paper_robot, points).tension_n), direct, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("z_m", [0.0, 5.0, 9.0])
def test_symmetric_centre_pose_has_equal_tensions(paper_robot: Robot, z_m: float) -> None:
    tensions = cable_tensions(paper_robot, np.array([0.0, 0.0, z_m])).tension_n[0]
    # The example's coordinates are rounded to 1 um: symmetric to about 1e-9.
    np.testing.assert_allclose(tensions, tensions[0, 0], rtol=1e-7)
    # Six equal tensions carry the weight: 6 t sin(elevation) = m g.
    direction = paper_robot.virtual_pulleys_m[0] - [0.0, 0.0, z_m]
    sine = direction[2] / np.linalg.norm(direction)
    assert tensions[0, 0] == pytest.approx(paper_robot.weight_n / (6 * sine), rel=1e-7)


def test_four_pair_distribution_is_balanced_and_within_bounds(square_robot: Robot) -> None:
    points = sew_points(square_robot, 500, seed=6, z_range_m=(0.0, 8.0))
    solution = cable_tensions(square_robot, points)
    bounds = square_robot.tension_bounds_n()
    assert solution.feasible.sum() > 100
    held = solution.tension_n[solution.feasible]
    assert np.all(held >= bounds[None, :, 0, None] - 1e-6) and np.all(held <= bounds[None, :, 1, None] + 1e-6)
    balance = np.einsum("nij,nj->ni", structure_matrix(square_robot, points), _flat(solution.tension_n))
    assert np.max(np.abs(balance - _required_wrench(square_robot))[solution.feasible]) < 1e-6


def _closed_form(robot: Robot, points: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """The documented distribution, computed independently: t = t_ref + A^+ (w - A t_ref)."""
    matrix = structure_matrix(robot, points)
    reference = np.repeat(bounds.mean(axis=1), 2)
    correction = _required_wrench(robot) - matrix @ reference
    return reference + np.einsum("nij,nj->ni", np.linalg.pinv(matrix), correction)


def _lp_feasible(matrix: np.ndarray, rhs: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    result = linprog(np.zeros(matrix.shape[1]), A_eq=matrix, b_eq=rhs, bounds=list(zip(lower, upper, strict=True)),
                     method="highs")
    return result.status == 0


def test_four_pair_fallback_finds_tensions_where_the_closed_form_violates_a_bound(square_robot: Robot) -> None:
    # A narrow window: the middle-of-window distribution often drives a cable out of it.
    bounds = np.tile([200.0, 800.0], (4, 1))
    rng = np.random.default_rng(7)
    points = np.column_stack([rng.uniform(-15, 15, 3000), rng.uniform(-15, 15, 3000), rng.uniform(0, 8, 3000)])
    closed = _closed_form(square_robot, points, bounds)
    closed_fits = np.all((closed >= 200.0 - 1e-6) & (closed <= 800.0 + 1e-6), axis=1)
    solution = cable_tensions(square_robot, points, bounds_n=bounds)
    fallback = solution.feasible & ~closed_fits
    assert fallback.sum() >= 10, "expected poses that only the exact fallback can hold"
    held = _flat(solution.tension_n)[fallback]
    assert np.all(held >= 200.0 - 1e-6) and np.all(held <= 800.0 + 1e-6)
    balance = np.einsum("nij,nj->ni", structure_matrix(square_robot, points[fallback]), held)
    assert np.max(np.abs(balance - _required_wrench(square_robot))) < 1e-5
    np.testing.assert_allclose(_flat(solution.tension_n)[closed_fits], closed[closed_fits], atol=1e-6)


def test_four_pair_feasibility_agrees_with_a_linear_program(square_robot: Robot) -> None:
    bounds = np.tile([200.0, 800.0], (4, 1))
    rng = np.random.default_rng(8)
    points = np.column_stack([rng.uniform(-15, 15, 400), rng.uniform(-15, 15, 400), rng.uniform(0, 8, 400)])
    decided = wrench_feasible(square_robot, points, bounds_n=bounds)
    matrices = structure_matrix(square_robot, points)
    rhs = _required_wrench(square_robot)
    lower, upper = np.full(8, 200.0), np.full(8, 800.0)
    expected = np.array([_lp_feasible(m, rhs, lower, upper) for m in matrices])
    assert 0.05 < expected.mean() < 0.95  # both outcomes are exercised
    np.testing.assert_array_equal(decided, expected)
    np.testing.assert_array_equal(cable_tensions(square_robot, points, bounds_n=bounds).feasible, expected)


@pytest.mark.parametrize("fixture", ["paper_robot", "square_robot"])
def test_wind_shrinks_the_wrench_feasible_workspace(fixture: str, request) -> None:
    robot = request.getfixturevalue(fixture)
    xs = np.arange(-25.0, 25.1, 1.0)
    grid_x, grid_y = np.meshgrid(xs, xs)
    points = np.column_stack([grid_x.ravel(), grid_y.ravel(), np.full(grid_x.size, 3.0)])
    calm = wrench_feasible(robot, points)
    windy = wrench_feasible(robot, points, [Wrench(force_n=(150.0, 0.0, 0.0))])
    gusts = wrench_feasible(robot, points, [Wrench(force_n=(150.0, 0.0, 0.0)), Wrench(force_n=(0.0, -150.0, 0.0))])
    assert not np.any(windy & ~calm) and not np.any(gusts & ~windy)
    assert gusts.sum() < windy.sum() < calm.sum()
    # Feasible under wind means the tensions for gravity plus wind are in the window.
    tensions = cable_tensions(robot, points[windy], Wrench(force_n=(150.0, 0.0, 0.0)))
    assert np.all(tensions.feasible)


def test_a_moment_is_resisted_by_the_pair_differences(paper_robot: Robot) -> None:
    point = np.array([0.0, 0.0, 3.0])
    calm = cable_tensions(paper_robot, point).tension_n[0]
    twisted = cable_tensions(paper_robot, point, Wrench(moment_nm=(0.0, 0.0, 50.0))).tension_n[0]
    np.testing.assert_allclose(calm.sum(axis=1), twisted.sum(axis=1), rtol=1e-9)  # a pure moment: same sums
    assert np.all(np.abs(np.diff(twisted, axis=1)) > 1.0)


@pytest.mark.parametrize("fixture", ["paper_robot", "square_robot"])
def test_level_with_or_above_the_pulleys_is_infeasible(fixture: str, request) -> None:
    robot = request.getfixturevalue(fixture)
    points = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 12.0], [1.0, 1.0, 10.0]])
    assert not np.any(equilibrium_feasible(robot, points))
    assert not np.any(cable_tensions(robot, points).feasible)
    assert equilibrium_feasible(robot, np.array([0.0, 0.0, 9.9]))[0]


def test_equilibrium_needs_the_com_over_the_workspace(paper_robot: Robot) -> None:
    # Outside the projected pulley triangle no positive combination of cables lifts the platform.
    assert not equilibrium_feasible(paper_robot, np.array([30.0, 0.0, 3.0]))[0]
    assert equilibrium_feasible(paper_robot, np.array([0.0, 0.0, 3.0]))[0]
