"""Cable tensions holding the platform at a pose, and wrench feasibility, vectorized over poses.

Both cables of pair i pull along the same unit vector ``u_i`` (towards the virtual pulley). Write a
pair's attachments as ``c_i +- s_i`` (midpoint and half spacing) and its cable tensions as
``t_i1 = (T_i + D_i) / 2``, ``t_i2 = (T_i - D_i) / 2``. Force and moment balance about P then read::

    sum_i T_i u_i                              = -(F_gravity + F_ext)
    sum_i T_i (c_i x u_i) + D_i (s_i x u_i)    = -(com x F_gravity + M_ext)

3 pairs (6 cables): the force rows give the pair sums T, then the moment rows the differences D:
two 3x3 systems solved in closed form (Cramer's rule), which is what makes the equilibrium check
fast. 4 pairs (8 cables): the 6x8 system has a 2-D null space; we use the closed-form tension
distribution (Pott): the tensions nearest (2-norm) to the middle of the tension window that balance
the wrench, ``t = t_ref + A^+ (w - A t_ref)``; poses where that violates a bound are decided exactly
by a small linear program that maximises the smallest margin to the bounds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from coordinator.robot import GRAVITY_MPS2, Robot

# Reference tension per cable for 4 pairs when the window has no upper bound.
_UNBOUNDED_REFERENCE_FRACTION = 0.5


@dataclass(frozen=True)
class Wrench:
    """An external force and moment on the platform, about the control point (world frame)."""

    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    moment_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TensionSolution:
    """Cable tensions per pose and whether they lie in the tension window."""

    tension_n: np.ndarray  # (N, n, 2): per pose, pair, cable
    feasible: np.ndarray  # (N,) bool: balanced with every tension in [min, max]

    @property
    def pair_tension_n(self) -> np.ndarray:
        """(N, n) summed tension of each pair (what one winch motor carries)."""
        return self.tension_n.sum(axis=2)


def _det3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Row-wise determinant of the 3x3 matrices with columns a, b, c (each (N, 3))."""
    return np.einsum("ij,ij->i", a, np.cross(b, c))


def _solve3(columns: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve (N, 3, 3)-column systems ``sum_k x_k columns[:, k] = rhs`` by Cramer's rule."""
    c0, c1, c2 = columns[:, 0], columns[:, 1], columns[:, 2]
    det = _det3(c0, c1, c2)
    return np.stack([_det3(rhs, c1, c2), _det3(c0, rhs, c2), _det3(c0, c1, rhs)], axis=1) / det[:, None]


def _directions(robot: Robot, points: np.ndarray) -> np.ndarray:
    towards = robot.virtual_pulleys_m[None, :, :] - points[:, None, :]
    return towards / np.linalg.norm(towards, axis=2, keepdims=True)


def _applied_wrench(robot: Robot, wrench: Wrench) -> tuple[np.ndarray, np.ndarray]:
    """The force and moment the cables must supply: minus gravity and the external wrench."""
    gravity = np.array([0.0, 0.0, -robot.platform.mass_kg * GRAVITY_MPS2])
    force = -(gravity + np.asarray(wrench.force_n, dtype=float))
    moment = -(np.cross(robot.platform.com_m, gravity) + np.asarray(wrench.moment_nm, dtype=float))
    return force, moment


def structure_matrix(robot: Robot, positions_m: np.ndarray) -> np.ndarray:
    """(N, 6, 2n) map from per-cable tensions (pair-major: t_11, t_12, t_21, ...) to the wrench."""
    points = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    u = _directions(robot, points)  # (N, n, 3)
    attachments = robot.attachments_m  # (n, 2, 3)
    moments = np.cross(attachments[None, :, :, :], u[:, :, None, :])  # (N, n, 2, 3)
    forces = np.broadcast_to(u[:, :, None, :], moments.shape)
    stacked = np.concatenate([forces, moments], axis=3)  # (N, n, 2, 6)
    return stacked.reshape(len(points), 2 * robot.pair_count, 6).transpose(0, 2, 1)


def _three_pair_tensions(robot: Robot, points: np.ndarray, wrench: Wrench) -> np.ndarray:
    force, moment = _applied_wrench(robot, wrench)
    u = _directions(robot, points)  # (N, 3, 3)
    attachments = robot.attachments_m
    centre = attachments.mean(axis=1)  # (3, 3)
    half_spacing = (attachments[:, 0] - attachments[:, 1]) / 2  # (3, 3)
    n = len(points)
    pair_sum = _solve3(u, np.broadcast_to(force, (n, 3)))  # (N, 3)
    lever = np.cross(centre[None], u)  # (N, 3, 3)
    moment_rest = moment[None, :] - np.einsum("np,npj->nj", pair_sum, lever)
    pair_difference = _solve3(np.cross(half_spacing[None], u), moment_rest)
    return np.stack([(pair_sum + pair_difference) / 2, (pair_sum - pair_difference) / 2], axis=2)


def _reference_tensions(bounds_n: np.ndarray, weight_n: float, cable_count: int) -> np.ndarray:
    lower, upper = bounds_n[:, 0], bounds_n[:, 1]
    unbounded_reference = lower + _UNBOUNDED_REFERENCE_FRACTION * weight_n * 2 / cable_count
    middle = np.where(np.isfinite(upper), (lower + upper) / 2, unbounded_reference)
    return np.repeat(middle, 2)


def _linear_program_tensions(
    matrix: np.ndarray, rhs: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray | None:
    """Tensions balancing ``matrix @ t = rhs`` within bounds with the largest smallest margin, or None."""
    cables = matrix.shape[1]
    finite_upper = np.isfinite(upper)
    # Variables: t (cables), margin m; maximise m s.t. t - m >= lower, t + m <= upper.
    cost = np.zeros(cables + 1)
    cost[-1] = -1.0
    equality = np.hstack([matrix, np.zeros((6, 1))])
    rows = [np.hstack([-np.eye(cables), np.ones((cables, 1))])]
    limits = [-lower]
    if finite_upper.any():
        rows.append(np.hstack([np.eye(cables)[finite_upper], np.ones((int(finite_upper.sum()), 1))]))
        limits.append(upper[finite_upper])
    result = linprog(
        cost,
        A_ub=np.vstack(rows),
        b_ub=np.concatenate(limits),
        A_eq=equality,
        b_eq=rhs,
        bounds=[(None, None)] * cables + [(None, 1e6)],
        method="highs",
    )
    if result.status != 0 or result.x[-1] < 0:
        return None
    return result.x[:cables]


def _redundant_tensions(
    robot: Robot, points: np.ndarray, wrench: Wrench, bounds_n: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    force, moment = _applied_wrench(robot, wrench)
    rhs = np.concatenate([force, moment])
    matrix = structure_matrix(robot, points)  # (N, 6, 8)
    cables = matrix.shape[2]
    reference = _reference_tensions(bounds_n, robot.weight_n, cables)
    lower, upper = np.repeat(bounds_n[:, 0], 2), np.repeat(bounds_n[:, 1], 2)
    pseudo_inverse = np.linalg.pinv(matrix)  # (N, 8, 6)
    correction = rhs[None, :] - np.einsum("nij,j->ni", matrix, reference)
    tensions = reference[None, :] + np.einsum("nij,nj->ni", pseudo_inverse, correction)
    feasible = np.all((tensions >= lower - 1e-9) & (tensions <= upper + 1e-9), axis=1)
    for index in np.flatnonzero(~feasible):
        exact = _linear_program_tensions(matrix[index], rhs, lower, upper)
        if exact is not None:
            tensions[index] = exact
            feasible[index] = True
    return tensions.reshape(len(points), robot.pair_count, 2), feasible


def cable_tensions(
    robot: Robot,
    positions_m: np.ndarray,
    wrench: Wrench | None = None,
    bounds_n: np.ndarray | None = None,
) -> TensionSolution:
    """Per-cable tensions holding the platform at each position (N, 3) under gravity and ``wrench``.

    ``bounds_n`` (n, 2) is the per-cable [min, max] window (default: the robot file's, 0 and
    unbounded where unset). 3 pairs have a unique solution; 4 pairs use the documented distribution.
    """
    points = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    wrench = wrench or Wrench()
    bounds = robot.tension_bounds_n() if bounds_n is None else np.asarray(bounds_n, dtype=float)
    if robot.pair_count == 3:
        tensions = _three_pair_tensions(robot, points, wrench)
        lower, upper = bounds[None, :, 0, None], bounds[None, :, 1, None]
        finite = np.all(np.isfinite(tensions), axis=(1, 2))
        feasible = finite & np.all((tensions >= lower - 1e-9) & (tensions <= upper + 1e-9), axis=(1, 2))
        return TensionSolution(tensions, feasible)
    tensions, feasible = _redundant_tensions(robot, points, wrench, bounds)
    return TensionSolution(tensions, feasible)


def wrench_feasible(
    robot: Robot,
    positions_m: np.ndarray,
    wrenches: Sequence[Wrench] = (),
    bounds_n: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) True where gravity plus each external wrench (and gravity alone) is held within bounds."""
    points = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    feasible = cable_tensions(robot, points, None, bounds_n).feasible
    for wrench in wrenches:
        feasible &= cable_tensions(robot, points, wrench, bounds_n).feasible
    return feasible


def equilibrium_feasible(robot: Robot, positions_m: np.ndarray) -> np.ndarray:
    """(N,) True where gravity is held with every cable tension >= 0 (the static-equilibrium workspace)."""
    bounds = np.column_stack([np.zeros(robot.pair_count), np.full(robot.pair_count, np.inf)])
    return cable_tensions(robot, positions_m, None, bounds).feasible
