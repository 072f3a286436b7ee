"""Crossbar alignment: how far to turn each crossbar, and what a residual misalignment does to the platform.

The translation-only property needs each crossbar parallel to its side of the end-effector (the pair's
attachment vector ``a_i2 - a_i1``). Headings are bearings, degrees clockwise from north (+y), of the
crossbar from pulley 1 to pulley 2 (compass or GPS course). A crossbar turned by ``delta`` about its
pole (vertical axis through the crossbar centre) breaks the parallelogram: the two cables of the pair
are still paid out equally by one drum, so the six cable lengths of a 3-pair robot fix the platform's
full pose, and it turns. ``platform_rotation`` solves those six length equations (a 6-6 cable
platform's forward kinematics; for 4 pairs, the least-squares pose of equally stiff cables).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from coordinator.errors import InputError
from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.robot import Robot

# The misalignment used to measure the linear sensitivity (small enough to be linear, large enough for float).
_SENSITIVITY_STEP_DEG = 0.1


def bearing_deg(vector: np.ndarray) -> float:
    """Bearing of a vector's horizontal part, degrees clockwise from north (+y), in [0, 360)."""
    return math.degrees(math.atan2(float(vector[0]), float(vector[1]))) % 360.0


def wrap_deg(angle_deg: float) -> float:
    """An angle wrapped to (-180, 180]."""
    wrapped = (angle_deg + 180.0) % 360.0 - 180.0
    return 180.0 if wrapped == -180.0 else wrapped


def side_bearing_deg(robot: Robot, key: str, platform_yaw_deg: float = 0.0) -> float:
    """Bearing of a pair's side of the end-effector (attachment 1 -> 2) with the platform turned by a yaw."""
    pair = robot.pairs[pair_index(robot, key)]
    side = pair.attachments_m[1] - pair.attachments_m[0]
    return (bearing_deg(side) - platform_yaw_deg) % 360.0  # yaw counter-clockwise lowers the bearing


def pair_index(robot: Robot, key: str) -> int:
    """Index of pair ``TRUCK/WINCH``; InputError naming the robot's pairs otherwise."""
    if key not in robot.keys:
        raise InputError(f"{robot.source}: unknown pair '{key}' (pairs: {', '.join(robot.keys)})")
    return robot.keys.index(key)


def required_rotation_deg(robot: Robot, key: str, heading_deg: float, platform_yaw_deg: float = 0.0) -> float:
    """How far to turn a crossbar (degrees, positive clockwise seen from above) to make it parallel to its side."""
    return wrap_deg(side_bearing_deg(robot, key, platform_yaw_deg) - heading_deg)


def _rotated_pulleys(robot: Robot, misalignment_deg: np.ndarray) -> np.ndarray:
    """(n, 2, 3) pulleys with each crossbar turned clockwise by its misalignment about its centre."""
    pulleys = robot.pulleys_m.copy()
    for i, delta in enumerate(np.radians(misalignment_deg)):
        centre = pulleys[i].mean(axis=0)
        turn = Rotation.from_rotvec([0.0, 0.0, -delta])  # clockwise seen from above = negative about +z
        pulleys[i] = centre + turn.apply(pulleys[i] - centre)
    return pulleys


@dataclass(frozen=True)
class PlatformRotation:
    """The platform pose that results from misaligned crossbars at one commanded position."""

    commanded_m: np.ndarray  # (3,)
    position_m: np.ndarray  # (3,) where the control point actually is
    roll_deg: float
    pitch_deg: float
    yaw_deg: float  # counter-clockwise seen from above
    length_residual_m: float  # RMS cable-length misfit (0 for 3 pairs)
    rotation_deg: float  # total rotation angle (tilt and yaw together)


def platform_rotation(robot: Robot, misalignment_deg: np.ndarray, position_m: np.ndarray) -> PlatformRotation:
    """Pose of the platform when the drums pay out the nominal lengths for ``position_m`` but the
    crossbars are turned by ``misalignment_deg`` (n,) (positive clockwise seen from above)."""
    misalignment = np.asarray(misalignment_deg, dtype=float)
    if misalignment.shape != (robot.pair_count,) or not np.all(np.isfinite(misalignment)):
        raise InputError(f"misalignment_deg: expected {robot.pair_count} finite angles, got {misalignment_deg!r}")
    commanded = np.asarray(position_m, dtype=float).reshape(3)
    lengths = inverse_kinematics(robot, commanded)[0]  # both cables of a pair get the pair's length
    pulleys = _rotated_pulleys(robot, misalignment)
    attachments = robot.attachments_m

    def residuals(x: np.ndarray) -> np.ndarray:
        turn = Rotation.from_rotvec(x[3:])
        ends = x[:3] + turn.apply(attachments.reshape(-1, 3)).reshape(attachments.shape)
        return (np.linalg.norm(pulleys - ends, axis=2) - lengths[:, None]).ravel()

    solution = least_squares(residuals, np.r_[commanded, 0.0, 0.0, 0.0], xtol=1e-14, ftol=1e-14, gtol=1e-14)
    roll, pitch, yaw = Rotation.from_rotvec(solution.x[3:]).as_euler("xyz", degrees=True)
    rms = float(np.sqrt(np.mean(solution.fun**2)))
    angle = math.degrees(float(np.linalg.norm(solution.x[3:])))
    return PlatformRotation(commanded, solution.x[:3], float(roll), float(pitch), float(yaw), rms, angle)


def misalignment_sensitivity(robot: Robot, position_m: np.ndarray) -> np.ndarray:
    """(n, 2): platform rotation angle and yaw (degrees) per degree of misalignment of each crossbar alone."""
    sensitivity = np.zeros((robot.pair_count, 2))
    for i in range(robot.pair_count):
        misalignment = np.zeros(robot.pair_count)
        misalignment[i] = _SENSITIVITY_STEP_DEG
        pose = platform_rotation(robot, misalignment, position_m)
        sensitivity[i] = [pose.rotation_deg, pose.yaw_deg]
    return sensitivity / _SENSITIVITY_STEP_DEG


@dataclass(frozen=True)
class CrossbarAlignment:
    """One crossbar's heading, the turn that aligns it, and the side it should be parallel to."""

    key: str
    heading_deg: float
    side_bearing_deg: float
    rotation_deg: float  # turn by this much, positive clockwise seen from above


def align_crossbars(
    robot: Robot, headings_deg: dict[str, float], platform_yaw_deg: float = 0.0
) -> list[CrossbarAlignment]:
    """The turn of each crossbar with a known heading so it is parallel to its side of the end-effector."""
    result = []
    for key, heading in headings_deg.items():
        if not math.isfinite(heading):
            raise InputError(f"heading of {key}: not a finite number ({heading!r})")
        rotation = required_rotation_deg(robot, key, heading, platform_yaw_deg)
        result.append(CrossbarAlignment(key, heading % 360.0, side_bearing_deg(robot, key, platform_yaw_deg), rotation))
    return result
