"""Pole tops from GNSS receivers on the pole tops: averaged fix -> site frame -> pole top -> pulleys.

The receiver's antenna sits ``antenna_height_m`` above the crossbar centre at the pulleys' exit height.
Its averaged WGS-84 fix (ellipsoidal height) is converted to the site's east-north-up frame; the crossbar
(length and heading, from the pole prior or the command line) places the two pulleys around it. The
robot file keeps the parallelogram model (pulleys = pole top -+ half the attachment vector), so the
measured crossbar is compared with it: the misalignment (and what it does to the platform, from
``alignment``) is reported, and beyond ``max_misalignment_deg`` the calibration is refused until the
crossbar is turned. The reader (``firmware_host.gnss``, shared with the truck agents) is not imported
here (coordinator imports only firmware_host.wire): its ``AveragedFix`` fits ``AveragedPosition``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from coordinator.calibration.alignment import bearing_deg, misalignment_sensitivity, pair_index, required_rotation_deg
from coordinator.errors import InputError, Refusal
from coordinator.model.robot import Robot
from coordinator.model.site import Site

# RTK fixed accuracy not visible in a short average (multipath, antenna phase centre): per-axis floor.
DEFAULT_RECEIVER_SIGMA_M = (0.010, 0.010, 0.020)
DEFAULT_MAX_MISALIGNMENT_DEG = 1.0
# Where the platform rotation per degree of misalignment is quoted: the search area's centre, 3 m up.
_QUOTE_HEIGHT_M = 3.0


class AveragedPosition(Protocol):
    """An averaged WGS-84 fix (``firmware_host.gnss.AveragedFix`` or a fix published by a truck agent)."""

    latitude_deg: float
    longitude_deg: float
    ellipsoidal_height_m: float
    count: int
    horizontal_spread_m: float
    vertical_spread_m: float
    qualities: tuple[int, ...]

    @property
    def horizontal_sigma_m(self) -> float: ...

    @property
    def vertical_sigma_m(self) -> float: ...


def crossbar_pulleys_m(pole_top_m: np.ndarray, crossbar_length_m: float, heading_deg: float) -> np.ndarray:
    """(2, 3) pulleys of a horizontal crossbar centred on the pole top with that bearing (pulley 1 -> 2)."""
    heading = math.radians(heading_deg)
    half = 0.5 * crossbar_length_m * np.array([math.sin(heading), math.cos(heading), 0.0])
    return np.array([pole_top_m - half, pole_top_m + half])


@dataclass(frozen=True)
class GpsPoleTop:
    """One pole top from GNSS and what its crossbar looks like against the model."""

    key: str
    antenna_m: np.ndarray  # (3,) site frame
    pole_top_m: np.ndarray  # (3,)
    sigma_m: np.ndarray  # (3,) 1 sigma: averaging standard error and the receiver floor
    fix: AveragedPosition
    pulleys_m: np.ndarray  # (2, 3) written to the robot (parallelogram model)
    crossbar_pulleys_m: np.ndarray | None  # (2, 3) from the measured heading and length, if a heading is known
    misalignment_deg: float | None  # turn the crossbar by this (clockwise positive) to align it
    length_mismatch_m: float | None  # crossbar length minus the attachment spacing
    rotation_per_degree_deg: float | None  # platform rotation per degree of this crossbar's misalignment
    previous_pole_top_m: np.ndarray  # (3,) what the input robot file had


@dataclass(frozen=True)
class GpsCalibration:
    """The result: the robot with one pair's pulleys from GNSS, and the report."""

    robot: Robot
    pole: GpsPoleTop
    warnings: tuple[str, ...]


def calibrate_pair_from_gps(
    robot: Robot,
    site: Site,
    key: str,
    fix: AveragedPosition,
    *,
    antenna_height_m: float = 0.0,
    heading_deg: float | None = None,
    crossbar_length_m: float | None = None,
    receiver_sigma_m: tuple[float, float, float] = DEFAULT_RECEIVER_SIGMA_M,
    max_misalignment_deg: float = DEFAULT_MAX_MISALIGNMENT_DEG,
) -> GpsCalibration:
    """Replace one pair's pulleys with those derived from its pole-top GNSS fix (input robot untouched).

    Heading and crossbar length default to the pair's pole prior; without a heading the crossbar is
    assumed aligned (and the report says so). Refusal when the crossbar is misaligned beyond
    ``max_misalignment_deg``; InputError for an unknown pair or non-finite input.
    """
    index = pair_index(robot, key)
    pair = robot.pairs[index]
    for name, value in (("antenna_height_m", antenna_height_m), ("heading_deg", heading_deg),
                        ("crossbar_length_m", crossbar_length_m)):
        if value is not None and not math.isfinite(value):
            raise InputError(f"{name}: not a finite number ({value!r})")
    if crossbar_length_m is not None and crossbar_length_m <= 0:
        raise InputError(f"crossbar_length_m: must be > 0, got {crossbar_length_m}")
    warnings: list[str] = []
    antenna = site.frame.to_local(fix.latitude_deg, fix.longitude_deg, fix.ellipsoidal_height_m)
    pole_top = antenna - np.array([0.0, 0.0, antenna_height_m])
    standard_error = np.array([fix.horizontal_sigma_m, fix.horizontal_sigma_m, fix.vertical_sigma_m])
    sigma = np.sqrt(standard_error**2 + np.square(receiver_sigma_m))
    previous = pair.pulleys_m.mean(axis=0)
    side = pair.attachments_m[1] - pair.attachments_m[0]
    pulleys = pole_top + np.array([-0.5 * side, 0.5 * side])
    if heading_deg is None and pair.pole is not None:
        heading_deg = pair.pole.heading_deg
    if crossbar_length_m is None and pair.pole is not None:
        crossbar_length_m = pair.pole.crossbar_length_m
    spacing = float(np.linalg.norm(side))
    crossbar = misalignment = mismatch = per_degree = None
    if heading_deg is None:
        warnings.append(f"{key}: no crossbar heading (--heading-deg or the pole prior): assumed aligned, unchecked")
    else:
        length = spacing if crossbar_length_m is None else crossbar_length_m
        crossbar = crossbar_pulleys_m(pole_top, length, heading_deg)
        misalignment = required_rotation_deg(robot, key, heading_deg)
        mismatch = length - spacing
        centre = np.append(site.search_area_m.mean(axis=0), _QUOTE_HEIGHT_M)
        per_degree = float(misalignment_sensitivity(robot, centre)[index, 0])
        if abs(misalignment) > max_misalignment_deg:
            raise Refusal(
                f"{key}: the crossbar (bearing {heading_deg % 360:.1f} deg) is {abs(misalignment):.1f} deg off its "
                f"side of the end-effector (bearing {bearing_deg(side):.1f} deg): turn it by {misalignment:+.1f} deg "
                f"(clockwise positive) first; each degree tilts the platform by about {per_degree:.1f} deg"
            )
        if abs(mismatch) > robot.parallel_tolerance_m:
            warnings.append(
                f"{key}: crossbar length {length:.3f} m differs from the attachment spacing {spacing:.3f} m by "
                f"{mismatch * 1e3:+.0f} mm: the pair is not a parallelogram"
            )
    moved = float(np.linalg.norm(pole_top - previous))
    if moved > 1.0:
        warnings.append(f"{key}: the pole top is {moved:.2f} m from where the robot file had it: right pair and site?")
    new_pulleys = robot.pulleys_m.copy()
    new_pulleys[index] = pulleys
    pole = GpsPoleTop(key, antenna, pole_top, sigma, fix, pulleys, crossbar, misalignment, mismatch, per_degree,
                      previous)
    return GpsCalibration(robot.with_pulleys(new_pulleys), pole, tuple(warnings))


def gps_report(result: GpsCalibration) -> dict:
    """The GNSS calibration as JSON-able data (metres, millimetres where named)."""
    pole = result.pole
    return {
        "pair": pole.key,
        "robot": result.robot.name,
        "model_hash": result.robot.model_hash(),
        "fix": {
            "latitude_deg": pole.fix.latitude_deg,
            "longitude_deg": pole.fix.longitude_deg,
            "ellipsoidal_height_m": pole.fix.ellipsoidal_height_m,
            "count": pole.fix.count,
            "qualities": sorted(set(pole.fix.qualities)),
            "horizontal_spread_mm": round(pole.fix.horizontal_spread_m * 1e3, 2),
            "vertical_spread_mm": round(pole.fix.vertical_spread_m * 1e3, 2),
        },
        "antenna_m": pole.antenna_m.tolist(),
        "pole_top_m": pole.pole_top_m.tolist(),
        "sigma_mm": np.round(pole.sigma_m * 1e3, 2).tolist(),
        "pulleys_m": pole.pulleys_m.tolist(),
        "moved_mm": round(float(np.linalg.norm(pole.pole_top_m - pole.previous_pole_top_m)) * 1e3, 1),
        "crossbar_misalignment_deg": pole.misalignment_deg,
        "crossbar_length_mismatch_mm": None if pole.length_mismatch_m is None
        else round(pole.length_mismatch_m * 1e3, 1),
        "platform_rotation_per_degree_deg": pole.rotation_per_degree_deg,
        "warnings": list(result.warnings),
    }


def gps_report_text(result: GpsCalibration) -> str:
    """The GNSS calibration for a person."""
    pole = result.pole
    x, y, z = pole.pole_top_m
    sx, sy, sz = pole.sigma_m * 1e3
    lines = [
        f"{pole.key}: pole top from {pole.fix.count} GNSS fix(es) (spread {pole.fix.horizontal_spread_m * 1e3:.1f} mm "
        f"horizontal, {pole.fix.vertical_spread_m * 1e3:.1f} mm vertical)",
        f"  pole top ({x:.4f}, {y:.4f}, {z:.4f}) m  +- {sx:.1f} / {sy:.1f} / {sz:.1f} mm; moved "
        f"{np.linalg.norm(pole.pole_top_m - pole.previous_pole_top_m) * 1e3:.0f} mm from the robot file",
    ]
    if pole.misalignment_deg is not None:
        lines.append(
            f"  crossbar misalignment {pole.misalignment_deg:+.2f} deg (turn by that, clockwise positive): "
            f"about {abs(pole.misalignment_deg) * (pole.rotation_per_degree_deg or 0):.2f} deg of platform rotation"
        )
    lines += [f"  warning: {warning}" for warning in result.warnings]
    return "\n".join(lines)
