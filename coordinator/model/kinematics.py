"""Kinematics of the translation-only cable robot, vectorized over batches of poses.

Each pair i acts as one cable from its virtual pulley ``B_iv`` to the control point P:
inverse kinematics is ``L_i = |B_iv - P|``, inverse velocity is ``dL/dt = M dP/dt`` with
``M = -[unit(B_iv - P)^T]``, and forward kinematics is a sphere intersection (closed form for
3 pairs, Gauss-Newton least squares for 4). Arrays: positions (N, 3), lengths (N, n).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coordinator.errors import Refusal
from coordinator.model.robot import Robot

# Inconsistency tolerated between measured lengths and the model before FK refuses.
DEFAULT_FK_TOLERANCE_M = 5e-3
_GAUSS_NEWTON_ITERATIONS = 8
# Rows per block in trilaterate: keeps its temporaries in cache.
_CHUNK_ROWS = 8192
# Levenberg damping of the Gauss-Newton normal matrix (its trace is the pair count): keeps the step
# defined when the start lies in the pulleys' plane (no vertical information), negligible otherwise.
_GAUSS_NEWTON_DAMPING = 1e-12


class ForwardKinematicsError(Refusal):
    """The lengths admit no position: the spheres miss each other, or a 4-pair fit is inconsistent."""

    code = "no_forward_solution"


@dataclass(frozen=True)
class ForwardSolution:
    """Positions from forward kinematics and how well the lengths agree with them."""

    position_m: np.ndarray  # (N, 3)
    residual_m: np.ndarray  # (N,) RMS of length residuals (0 for an exact 3-pair solution)


def _as_points(positions_m: np.ndarray) -> np.ndarray:
    points = np.asarray(positions_m, dtype=float)
    return points.reshape(-1, 3)


def inverse_kinematics(robot: Robot, positions_m: np.ndarray) -> np.ndarray:
    """Pair lengths (N, n) in metres for control-point positions (N, 3) or (3,)."""
    points = _as_points(positions_m)
    return np.linalg.norm(robot.virtual_pulleys_m[None, :, :] - points[:, None, :], axis=2)


def jacobian(robot: Robot, positions_m: np.ndarray) -> np.ndarray:
    """The inverse-velocity matrices M (N, n, 3): ``dL/dt = M @ dP/dt``."""
    points = _as_points(positions_m)
    towards_pulley = robot.virtual_pulleys_m[None, :, :] - points[:, None, :]
    return -towards_pulley / np.linalg.norm(towards_pulley, axis=2, keepdims=True)


def cable_rates(robot: Robot, positions_m: np.ndarray, velocities_mps: np.ndarray) -> np.ndarray:
    """Pair length rates (N, n) in m/s for positions and velocities (N, 3)."""
    velocities = _as_points(velocities_mps)
    return np.einsum("nij,nj->ni", jacobian(robot, positions_m), velocities)


def trilaterate(
    centres_m: np.ndarray, radii_m: np.ndarray, root: str = "lower"
) -> tuple[np.ndarray, np.ndarray]:
    """Intersect three spheres per row, closed form; never raises.

    ``centres_m`` (N, 3, 3), or (3, 3) shared by every row (the frame is then computed once),
    ``radii_m`` (N, 3) or (3,). ``root`` picks the intersection
    with the lower or upper world z. Returns ``(points (N, 3), miss_m (N,))`` where ``miss_m`` is 0
    when the spheres meet, else how much the radii fall short of meeting at the radical centre
    (the point returned in that case).
    """
    if root not in ("lower", "upper"):
        raise ValueError(f"root must be 'lower' or 'upper', got {root!r}")
    centres = np.asarray(centres_m, dtype=float).reshape(-1, 3, 3)
    radii = np.asarray(radii_m, dtype=float).reshape(-1, 3)
    count = max(len(centres), len(radii))
    if len(centres) not in (1, count) or len(radii) not in (1, count):
        raise ValueError(f"{len(centres)} centre triples do not match {len(radii)} radius triples")
    points, miss = np.empty((count, 3)), np.empty(count)
    for start in range(0, count, _CHUNK_ROWS):
        block = slice(start, start + _CHUNK_ROWS)
        points[block], miss[block] = _trilaterate_block(
            centres if len(centres) == 1 else centres[block], radii if len(radii) == 1 else radii[block], root
        )
    return points, miss


def _trilaterate_block(centres: np.ndarray, radii: np.ndarray, root: str) -> tuple[np.ndarray, np.ndarray]:
    """``trilaterate`` on one chunk; the frame has one row per centre triple (1 when shared)."""
    c1, c2, c3 = centres[:, 0], centres[:, 1], centres[:, 2]
    d12 = c2 - c1
    d = np.linalg.norm(d12, axis=1)
    ex = d12 / d[:, None]
    d13 = c3 - c1
    i = np.einsum("ij,ij->i", ex, d13)
    ey_raw = d13 - i[:, None] * ex
    j = np.linalg.norm(ey_raw, axis=1)
    ey = ey_raw / j[:, None]
    ez = np.cross(ex, ey)
    # Per-row work on contiguous 1-D components (radii squared once).
    r1_sq, r2_sq, r3_sq = np.ascontiguousarray(radii.T) ** 2
    x = (r1_sq - r2_sq + d**2) / (2 * d)
    y = (r1_sq - r3_sq + i**2 + j**2) / (2 * j) - (i / j) * x
    z_squared = r1_sq - x * x - y * y
    # Choose the sign of z along ez so that the root has the requested world height.
    sign = np.where(ez[:, 2] >= 0, -1.0, 1.0) if root == "lower" else np.where(ez[:, 2] >= 0, 1.0, -1.0)
    z = sign * np.sqrt(np.maximum(z_squared, 0.0))
    points = np.empty((len(x), 3))
    for k in range(3):
        points[:, k] = c1[:, k] + x * ex[:, k] + y * ey[:, k] + z * ez[:, k]
    # At the radical centre every sphere has the same power -z^2: distance_k = sqrt(r_k^2 - z^2).
    shortfall = np.maximum(-z_squared, 0.0)
    miss = np.zeros(len(x))
    short = np.flatnonzero(shortfall > 0)
    if len(short):
        for r_sq in (r1_sq, r2_sq, r3_sq):
            r_short = r_sq if len(r_sq) == 1 else r_sq[short]
            miss[short] = np.maximum(miss[short], np.sqrt(r_short + shortfall[short]) - np.sqrt(r_short))
    return points, miss


def _gauss_newton(centres_m: np.ndarray, lengths_m: np.ndarray, start_m: np.ndarray) -> np.ndarray:
    """Refine positions (N, 3) to the least-squares fit of |c_i - P| = L_i."""
    points = start_m.copy()
    for _ in range(_GAUSS_NEWTON_ITERATIONS):
        offsets = points[:, None, :] - centres_m[None, :, :]  # (N, n, 3)
        distances = np.linalg.norm(offsets, axis=2)
        residuals = distances - lengths_m
        jac = offsets / distances[:, :, None]
        normal = np.einsum("nki,nkj->nij", jac, jac) + _GAUSS_NEWTON_DAMPING * np.eye(3)
        gradient = np.einsum("nki,nk->ni", jac, residuals)
        points = points - np.linalg.solve(normal, gradient[:, :, None])[:, :, 0]
    return points


def forward_kinematics(
    robot: Robot, lengths_m: np.ndarray, tolerance_m: float = DEFAULT_FK_TOLERANCE_M
) -> ForwardSolution:
    """Control-point positions for pair lengths (N, n) or (n,), in the robot's pair order.

    3 pairs: the lower root of the three-sphere intersection. 4 pairs: least squares, refusing
    lengths whose RMS residual exceeds ``tolerance_m``. Raises ForwardKinematicsError naming the
    pose, the pairs and by how much they miss.
    """
    lengths = np.asarray(lengths_m, dtype=float).reshape(-1, robot.pair_count)
    if not np.all(np.isfinite(lengths)):
        raise ForwardKinematicsError("cable lengths must be finite numbers")
    if np.any(lengths <= 0):
        raise ForwardKinematicsError("cable lengths must be positive")
    centres = robot.virtual_pulleys_m
    points, miss = trilaterate(centres[:3], lengths[:, :3])
    if robot.pair_count == 3:
        worst = int(np.argmax(miss))
        if miss[worst] > tolerance_m:
            pose = f"pose {worst + 1}: " if len(lengths) > 1 else ""
            raise ForwardKinematicsError(
                f"{pose}the spheres of {', '.join(robot.keys)} do not meet: they miss by "
                f"{miss[worst] * 1e3:.1f} mm (lengths inconsistent with the model: a sensing or model error)"
            )
        return ForwardSolution(points, np.zeros(len(lengths)))
    points = _gauss_newton(centres, lengths, points)
    residuals = np.linalg.norm(centres[None, :, :] - points[:, None, :], axis=2) - lengths
    rms = np.sqrt(np.mean(residuals**2, axis=1))
    worst = int(np.argmax(rms))
    if rms[worst] > tolerance_m:
        pose = f"pose {worst + 1}: " if len(lengths) > 1 else ""
        # With one redundant pair every single-length error leaves the same residual pattern, so no
        # one pair can be blamed: report each pair's residual (model distance minus measured length).
        per_pair = ", ".join(
            f"{key} {residual * 1e3:+.1f} mm" for key, residual in zip(robot.keys, residuals[worst], strict=True)
        )
        raise ForwardKinematicsError(
            f"{pose}the {robot.pair_count} lengths are inconsistent: RMS residual {rms[worst] * 1e3:.1f} mm "
            f"(tolerance {tolerance_m * 1e3:.1f} mm); residuals {per_pair}"
        )
    return ForwardSolution(points, rms)
