"""Cable tensions holding the platform at a pose, and wrench feasibility, vectorized over poses.

Both cables of pair i pull along the same unit vector ``u_i`` (towards the virtual pulley). Write a
pair's attachments as ``c_i +- s_i`` (midpoint and half spacing) and its cable tensions as
``t_i1 = (T_i + D_i) / 2``, ``t_i2 = (T_i - D_i) / 2``. Force and moment balance about P then read::

    sum_i T_i u_i                              = -(F_gravity + F_ext)
    sum_i T_i (c_i x u_i) + D_i (s_i x u_i)    = -(com x F_gravity + M_ext)

3 pairs (6 cables): the force rows give the pair sums T, then the moment rows the differences D:
two 3x3 systems solved in closed form (Cramer's rule, written out per component over chunks of poses
that fit in cache), which is what makes the equilibrium check fast. 4 pairs (8 cables): the 6x8
system has a 2-D null space; we use the closed-form tension distribution (Pott): the tensions nearest
(2-norm) to the middle of the tension window that balance the wrench, ``t = t_ref + A^+ (w - A t_ref)``
(A^+ from a batched QR of A^T, whose last two columns also span the null space). Where that violates
a bound, the pose is decided exactly by enumerating the vertices of the feasible polygon
``{lambda : lower <= t + N lambda <= upper}`` in the null space (a 2-D linear program); at poses found
feasible that way, ``cable_tensions`` computes the tensions with the largest smallest margin to the
bounds by a small linear program. Poses where the cables cannot balance every wrench direction (e.g.
the platform level with the pulleys) are infeasible.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from coordinator.model.robot import GRAVITY_MPS2, Robot

# Reference tension per cable for 4 pairs when the window has no upper bound.
_UNBOUNDED_REFERENCE_FRACTION = 0.5
# Tensions within this of a bound count as inside (newtons): float noise, not physics.
_TOLERANCE_N = 1e-6
# Poses per block in the vectorized loops: keeps temporaries in cache.
_CHUNK_POSES = 8192
_VERTEX_CHUNK_POSES = 512
_REDUNDANT_CHUNK_POSES = 16384  # 4 pairs: bounds the memory of the (N, 6, 8) matrices and their QR
# A 4-pair structure matrix whose smallest QR pivot is below this fraction of its largest is singular.
_SINGULAR_PIVOT_RATIO = 1e-9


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


# Vectors as (x, y, z) tuples of arrays (or floats): component-wise arithmetic avoids the
# overhead of np.cross/einsum on (N, 3) arrays and keeps every temporary a contiguous 1-D array.
def _cross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: tuple, b: tuple) -> Any:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _solve3(c0: tuple, c1: tuple, c2: tuple, rhs: tuple) -> tuple:
    """Solve ``x0 c0 + x1 c1 + x2 c2 = rhs`` (Cramer: the inverse's rows are cross products / det)."""
    r0, r1, r2 = _cross(c1, c2), _cross(c2, c0), _cross(c0, c1)
    inv_det = 1.0 / _dot(c0, r0)
    return _dot(rhs, r0) * inv_det, _dot(rhs, r1) * inv_det, _dot(rhs, r2) * inv_det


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


def _three_pair_blocks(robot: Robot, points: np.ndarray, wrench: Wrench) -> Iterator[tuple[slice, list[np.ndarray]]]:
    """Per chunk of poses: its slice and the six tensions [t_11, t_12, t_21, ...] as 1-D arrays.

    Non-finite where the pose is singular (e.g. level with the pulleys).
    """
    force, moment = _applied_wrench(robot, wrench)
    pulleys = [tuple(b) for b in robot.virtual_pulleys_m.tolist()]
    attachments = robot.attachments_m
    centres = [tuple(c) for c in attachments.mean(axis=1).tolist()]
    halves = [tuple(s) for s in ((attachments[:, 0] - attachments[:, 1]) / 2).tolist()]
    for start in range(0, len(points), _CHUNK_POSES):
        p = np.ascontiguousarray(points[start : start + _CHUNK_POSES].T)
        # Unnormalized directions v_i = B_iv - P: solve for tau_i = T_i / |v_i|, delta_i = D_i / |v_i|.
        # Singular poses give inf/nan, which the bound checks treat as infeasible.
        with np.errstate(divide="ignore", invalid="ignore"):
            v = [(b[0] - p[0], b[1] - p[1], b[2] - p[2]) for b in pulleys]
            tau = _solve3(v[0], v[1], v[2], tuple(force.tolist()))
            rest = moment.tolist()
            for tau_i, centre, v_i in zip(tau, centres, v, strict=True):
                lever = _cross(centre, v_i)
                for k in range(3):
                    rest[k] = rest[k] - tau_i * lever[k]
            delta = _solve3(*(_cross(half, v_i) for half, v_i in zip(halves, v, strict=True)), tuple(rest))
            cables = []
            for i in range(3):
                half_length = 0.5 * np.sqrt(_dot(v[i], v[i]))
                cables += [(tau[i] + delta[i]) * half_length, (tau[i] - delta[i]) * half_length]
        yield slice(start, start + len(p[0])), cables


def _three_pair_tensions(robot: Robot, points: np.ndarray, wrench: Wrench) -> np.ndarray:
    """(N, 3, 2) tensions; non-finite where the pose is singular."""
    tensions = np.empty((len(points), 6))
    for block, cables in _three_pair_blocks(robot, points, wrench):
        for k, cable in enumerate(cables):
            tensions[block, k] = cable
    return tensions.reshape(len(points), 3, 2)


def _three_pair_feasible(robot: Robot, points: np.ndarray, wrench: Wrench, bounds: np.ndarray) -> np.ndarray:
    """(N,) whether the 3-pair tensions are finite and inside ``bounds`` (n, 2), chunk by chunk."""
    lower = (bounds[:, 0] - _TOLERANCE_N).tolist()
    # An infinite upper bound becomes the largest float so that infinite (singular) tensions fail.
    upper = np.minimum(bounds[:, 1] + _TOLERANCE_N, np.finfo(float).max).tolist()
    feasible = np.empty(len(points), dtype=bool)
    for block, cables in _three_pair_blocks(robot, points, wrench):
        inside = None
        for k, cable in enumerate(cables):
            cable_inside = (cable >= lower[k // 2]) & (cable <= upper[k // 2])
            inside = cable_inside if inside is None else inside & cable_inside
        feasible[block] = inside
    return feasible


def _within(tensions: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(N,) every tension (N, ...) finite and inside [lower, upper] (broadcast) up to the tolerance."""
    inside = np.isfinite(tensions) & (tensions >= lower - _TOLERANCE_N) & (tensions <= upper + _TOLERANCE_N)
    return np.all(inside.reshape(len(tensions), -1), axis=1)


def _reference_tensions(bounds_n: np.ndarray, weight_n: float, cable_count: int) -> np.ndarray:
    lower, upper = bounds_n[:, 0], bounds_n[:, 1]
    unbounded_reference = lower + _UNBOUNDED_REFERENCE_FRACTION * weight_n * 2 / cable_count
    middle = np.where(np.isfinite(upper), (lower + upper) / 2, unbounded_reference)
    return np.repeat(middle, 2)


def _linear_program_tensions(
    matrix: np.ndarray, rhs: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray | None:
    """Tensions balancing ``matrix @ t = rhs`` within bounds with the largest smallest margin, or None."""
    from scipy.optimize import linprog  # only here: keeps scipy.optimize out of every CLI start-up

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
    if result.status != 0 or result.x[-1] < -_TOLERANCE_N:
        return None
    return result.x[:cables]


def _null_space_feasible(
    tensions: np.ndarray, null_basis: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """(M,) whether some ``t + N lambda`` lies in [lower, upper]: a vertex of that polygon exists.

    ``tensions`` (M, c) balance the wrench, ``null_basis`` (M, c, 2) spans the null space. The
    constraints ``G lambda <= h`` have no line in common (N has rank 2), so the polygon, if not empty,
    has a vertex: the intersection of two constraint lines that satisfies every constraint.
    """
    finite = np.isfinite(upper)
    g = np.concatenate([-null_basis, null_basis[:, finite]], axis=1)  # (M, J, 2)
    h = np.concatenate([tensions - lower, (upper - tensions)[:, finite]], axis=1)  # (M, J)
    first, second = np.triu_indices(g.shape[1], k=1)
    ga, gb, ha, hb = g[:, first], g[:, second], h[:, first], h[:, second]  # (M, P, 2), (M, P)
    det = ga[..., 0] * gb[..., 1] - ga[..., 1] * gb[..., 0]
    regular = np.abs(det) > 1e-12
    det = np.where(regular, det, 1.0)
    lam0 = (ha * gb[..., 1] - hb * ga[..., 1]) / det
    lam1 = (ga[..., 0] * hb - gb[..., 0] * ha) / det
    slack = h[:, None, :] - (g[:, None, :, 0] * lam0[..., None] + g[:, None, :, 1] * lam1[..., None])
    vertex_ok = regular & np.all(slack >= -_TOLERANCE_N, axis=2)
    return np.any(vertex_ok, axis=1)


def redundant_distribution(
    robot: Robot, points: np.ndarray, wrench: Wrench, bounds_n: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form 4-pair tensions (N, 8), whether they fit (N,), exact feasibility (N,), matrices."""
    force, moment = _applied_wrench(robot, wrench)
    rhs = np.concatenate([force, moment])
    matrix = structure_matrix(robot, points)  # (N, 6, 8)
    cables = matrix.shape[2]
    reference = _reference_tensions(bounds_n, robot.weight_n, cables)
    lower, upper = np.repeat(bounds_n[:, 0], 2), np.repeat(bounds_n[:, 1], 2)
    # A^T = Q R: A^+ b = Q1 R1^-T b; the last two columns of Q span the null space of A.
    q, r = np.linalg.qr(matrix.transpose(0, 2, 1), mode="complete")
    r1 = r[:, :6, :]
    pivots = np.abs(np.diagonal(r1, axis1=1, axis2=2))
    regular = pivots.min(axis=1) > _SINGULAR_PIVOT_RATIO * pivots.max(axis=1)
    r1 = np.where(regular[:, None, None], r1, np.eye(6))
    correction = rhs[None, :] - matrix @ reference
    y = np.linalg.solve(r1.transpose(0, 2, 1), correction[:, :, None])
    tensions = reference[None, :] + (q[:, :, :6] @ y)[:, :, 0]
    fits = regular & _within(tensions, lower, upper)
    feasible = fits.copy()
    todo = np.flatnonzero(regular & ~fits)
    null_basis = q[:, :, 6:]
    for start in range(0, len(todo), _VERTEX_CHUNK_POSES):
        block = todo[start : start + _VERTEX_CHUNK_POSES]
        feasible[block] = _null_space_feasible(tensions[block], null_basis[block], lower, upper)
    return tensions, fits, feasible, matrix


def _redundant_tensions(
    robot: Robot, points: np.ndarray, wrench: Wrench, bounds_n: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    force, moment = _applied_wrench(robot, wrench)
    rhs = np.concatenate([force, moment])
    lower, upper = np.repeat(bounds_n[:, 0], 2), np.repeat(bounds_n[:, 1], 2)
    tensions, feasible = np.empty((len(points), 2 * robot.pair_count)), np.empty(len(points), dtype=bool)
    for start in range(0, len(points), _REDUNDANT_CHUNK_POSES):
        block = slice(start, start + _REDUNDANT_CHUNK_POSES)
        block_tensions, fits, block_feasible, matrix = redundant_distribution(robot, points[block], wrench, bounds_n)
        for index in np.flatnonzero(block_feasible & ~fits):
            exact = _linear_program_tensions(matrix[index], rhs, lower, upper)
            if exact is None:
                block_feasible[index] = False
            else:
                block_tensions[index] = exact
        tensions[block], feasible[block] = block_tensions, block_feasible
    return tensions.reshape(len(points), robot.pair_count, 2), feasible


def _bounds(robot: Robot, bounds_n: np.ndarray | None) -> np.ndarray:
    return robot.tension_bounds_n() if bounds_n is None else np.asarray(bounds_n, dtype=float)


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
    bounds = _bounds(robot, bounds_n)
    if robot.pair_count == 3:
        tensions = _three_pair_tensions(robot, points, wrench)
        return TensionSolution(tensions, _within(tensions, bounds[None, :, 0, None], bounds[None, :, 1, None]))
    tensions, feasible = _redundant_tensions(robot, points, wrench, bounds)
    return TensionSolution(tensions, feasible)


def _feasible(robot: Robot, points: np.ndarray, wrench: Wrench, bounds: np.ndarray) -> np.ndarray:
    """(N,) whether some tensions in the window balance gravity and ``wrench`` (no tensions computed)."""
    if robot.pair_count == 3:
        return _three_pair_feasible(robot, points, wrench, bounds)
    feasible = np.empty(len(points), dtype=bool)
    for start in range(0, len(points), _REDUNDANT_CHUNK_POSES):
        block = slice(start, start + _REDUNDANT_CHUNK_POSES)
        feasible[block] = redundant_distribution(robot, points[block], wrench, bounds)[2]
    return feasible


def wrench_feasible(
    robot: Robot,
    positions_m: np.ndarray,
    wrenches: Sequence[Wrench] = (),
    bounds_n: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) True where gravity plus each external wrench (and gravity alone) is held within bounds."""
    points = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    bounds = _bounds(robot, bounds_n)
    feasible = _feasible(robot, points, Wrench(), bounds)
    for wrench in wrenches:
        remaining = np.flatnonzero(feasible)
        feasible[remaining] = _feasible(robot, points[remaining], wrench, bounds)
    return feasible


def equilibrium_feasible(robot: Robot, positions_m: np.ndarray) -> np.ndarray:
    """(N,) True where gravity is held with every cable tension >= 0 (the static-equilibrium workspace)."""
    bounds = np.column_stack([np.zeros(robot.pair_count), np.full(robot.pair_count, np.inf)])
    return wrench_feasible(robot, positions_m, (), bounds)
