"""Calibration of the pole tops: the entry points the CLI and a guided calibration call, and the reports.

* ``calibrate_from_ground``: ground-point calibration (``calibration_ground``) plus the placement check
  against well-spread points (``calibration_design``).
* ``suggest_ground_points``: where the next ground points shrink the worst pole-top uncertainty most.
* ``ground_report`` / ``ground_report_text``: the JSON and text report (millimetres, 1 sigma).
GPS pole tops live in ``calibration_gps``; crossbar alignment in ``alignment``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from coordinator.calibration.design import (
    SuggestedPoint,
    candidate_points,
    design_information,
    greedy_design,
    placement_inflation,
    pole_top_sigmas_m,
)
from coordinator.calibration.ground import GroundCalibration, calibrate_ground
from coordinator.calibration.measurements import DEFAULT_LENGTH_SIGMA_M, DEFAULT_SURVEY_SIGMA_M, Measurements
from coordinator.errors import InputError
from coordinator.model.robot import Robot

# Worse than this factor against well-spread points of the same count: "badly placed".
PLACEMENT_INFLATION_WARNING = 1.5


def _design_sigmas(measurements: Measurements | None) -> tuple[float, np.ndarray]:
    """Typical length and survey sigma of a measurement set (defaults without one)."""
    surveyed = [] if measurements is None else measurements.surveyed
    if not surveyed:
        return DEFAULT_LENGTH_SIGMA_M, np.full(3, DEFAULT_SURVEY_SIGMA_M)
    length = float(np.median([p.length_sigma_m for p in measurements.points]))
    return length, np.median([p.sigma_m for p in surveyed], axis=0)


def calibrate_from_ground(
    robot: Robot,
    measurements: Measurements,
    *,
    use_priors: bool = True,
    drop: list[str] | None = None,
    candidates_m: np.ndarray | None = None,
    fit_length_offsets: bool = False,
    fit_rope: bool = False,
) -> GroundCalibration:
    """Ground-point calibration, dropping the named points, with a warning when the points are badly placed."""
    if drop:
        measurements = measurements.without(drop)
    result = calibrate_ground(robot, measurements, use_priors=use_priors, fit_length_offsets=fit_length_offsets,
                              fit_rope=fit_rope)
    surveyed = np.array([p.fitted_position_m for p in result.points if p.surveyed])
    if len(surveyed) < 3:
        return result
    if candidates_m is None:
        candidates_m = candidate_points(robot, ground_z_m=float(np.median(surveyed[:, 2])))
    length_sigma, survey_sigma = _design_sigmas(measurements)
    virtual = result.robot.virtual_pulleys_m
    ratio, reference_m, worst_key = placement_inflation(
        robot, virtual, surveyed, candidates_m, length_sigma, survey_sigma, use_priors
    )
    if math.isfinite(ratio) and ratio > PLACEMENT_INFLATION_WARNING:
        nearest = np.min(np.linalg.norm(surveyed[:, :2] - virtual[robot.keys.index(worst_key), :2], axis=1))
        message = (
            f"the ground points are badly placed: the worst pole-top bound ({worst_key}) is {ratio:.1f}x that of "
            f"{len(surveyed)} well-spread points ({reference_m * 1e3:.0f} mm); the nearest point is "
            f"{nearest:.1f} m from it horizontally: see `rdcr calibrate suggest`"
        )
        result = dataclasses.replace(result, warnings=(*result.warnings, message))
    return result


@dataclass(frozen=True)
class Suggestion:
    """Suggested next ground points and the worst pole-top bound now and after each."""

    current_worst_sigma_m: float
    current_worst_key: str
    points: list[SuggestedPoint]
    length_sigma_m: float
    survey_sigma_m: np.ndarray


def suggest_ground_points(
    robot: Robot,
    measurements: Measurements | None = None,
    *,
    count: int = 3,
    use_priors: bool = True,
    candidates_m: np.ndarray | None = None,
) -> Suggestion:
    """Greedy optimal next ground points, given the points measured so far (or none) and the pole priors."""
    if count < 1:
        raise InputError(f"count must be >= 1, got {count}")
    length_sigma, survey_sigma = _design_sigmas(measurements)
    virtual = robot.virtual_pulleys_m
    ground = np.zeros((0, 3))
    if measurements is not None and measurements.surveyed:
        measurements.check_robot(robot)
        ground = np.array([p.position_m for p in measurements.surveyed])
        if len(ground) >= 3:
            virtual = calibrate_ground(robot, measurements, use_priors=use_priors).robot.virtual_pulleys_m
    if candidates_m is None:
        candidates_m = candidate_points(robot, ground_z_m=float(np.median(ground[:, 2])) if len(ground) else 0.0)
    if len(candidates_m) == 0:
        raise InputError("no candidate ground point where the end-effector can be held: check the region")
    information = design_information(robot, virtual, ground, length_sigma, survey_sigma, use_priors)
    sigmas = pole_top_sigmas_m(information)
    worst = int(np.argmax(sigmas))
    chosen = greedy_design(robot, virtual, information, candidates_m, count, length_sigma, survey_sigma)
    return Suggestion(float(sigmas[worst]), robot.keys[worst], chosen, length_sigma, survey_sigma)


# ----------------------------------------------------------------------------------------- reports


def _mm(values: Any) -> Any:
    return np.round(np.asarray(values, dtype=float) * 1e3, 3).tolist()


def ground_report(result: GroundCalibration) -> dict[str, Any]:
    """The calibration report as JSON-able data (millimetres, 1 sigma)."""
    return {
        "method": result.method,
        "robot": result.robot.name,
        "model_hash": result.robot.model_hash(),
        "chi_square": result.chi_square,
        "dof": result.dof,
        "variance_factor": None if result.dof <= 0 else result.variance_factor,
        "rms_length_residual_mm": round(result.rms_length_residual_m * 1e3, 4),
        "poles": [
            {
                "pair": pole.key,
                "pole_top_m": pole.pole_top_m.tolist(),
                "pulleys_m": pole.pulleys_m.tolist(),
                "sigma_mm": _mm(pole.sigma_m),
                "sigma_3d_mm": round(pole.sigma_3d_m * 1e3, 3),
                "cramer_rao_sigma_mm": _mm(pole.bound_sigma_m),
                "covariance_mm2": np.round(pole.covariance_m2 * 1e6, 4).tolist(),
                "prior_sigma_mm": None if pole.prior_sigma_m is None else [
                    None if math.isinf(s) else round(s * 1e3, 3) for s in pole.prior_sigma_m
                ],
            }
            for pole in result.poles
        ],
        "points": [
            {
                "name": point.name,
                "surveyed": point.surveyed,
                "length_residual_mm": {key: round(v * 1e3, 4) for key, v in point.length_residual_m.items()},
                "survey_adjustment_mm": None if point.adjustment_m is None else _mm(point.adjustment_m),
                "fitted_position_m": point.fitted_position_m.tolist(),
                "test_statistic": None if math.isnan(point.test_statistic) else round(point.test_statistic, 3),
                "test_threshold": None if math.isnan(point.test_threshold) else round(point.test_threshold, 3),
                "outlier": point.outlier,
            }
            for point in result.points
        ],
        "length_offsets_mm": None if result.length_offsets_m is None else {
            key: {"offset": round(value * 1e3, 3), "sigma": round(result.length_offset_sigma_m[key] * 1e3, 3)}
            for key, value in result.length_offsets_m.items()
        },
        "rope": None if result.rope_fit is None else {
            name: {"value": value, "sigma": sigma} for name, (value, sigma) in result.rope_fit.items()},
        "outliers": result.outliers,
        "warnings": list(result.warnings),
    }


def ground_report_text(result: GroundCalibration) -> str:
    """The calibration report for a person."""
    lines = [f"calibration of {result.robot.name}: {result.method}, {len(result.points)} point(s)"]
    if result.dof > 0:
        lines.append(
            f"  residuals: RMS {result.rms_length_residual_m * 1e3:.2f} mm, chi^2 {result.chi_square:.1f} "
            f"for {result.dof} dof (variance factor {result.variance_factor:.2f})"
        )
    else:
        lines.append("  no redundancy: residuals cannot be checked (add points or priors)")
    lines.append("  pole tops (crossbar centre), 1 sigma x/y/z [Cramer-Rao bound of these data]:")
    for pole in result.poles:
        x, y, z = pole.pole_top_m
        sx, sy, sz = pole.sigma_m * 1e3
        bx, by, bz = pole.bound_sigma_m * 1e3
        lines.append(
            f"    {pole.key:<10} ({x:9.4f}, {y:9.4f}, {z:8.4f}) m  +- {sx:5.1f} / {sy:5.1f} / {sz:5.1f} mm "
            f"[{bx:.1f} / {by:.1f} / {bz:.1f}]"
        )
    if result.length_offsets_m is not None:
        offsets = ", ".join(
            f"{key} {value * 1e3:+.1f} +- {result.length_offset_sigma_m[key] * 1e3:.1f}"
            for key, value in result.length_offsets_m.items()
        )
        lines.append(f"  length offsets (read minus true, mm): {offsets}")
    if result.rope_fit is not None:
        units = {"axial stiffness": "N", "linear mass": "kg/m"}
        fitted = ", ".join(f"{name} {value:.4g} +- {sigma:.2g} {units[name]}"
                           for name, (value, sigma) in result.rope_fit.items())
        lines.append(f"  rope: {fitted or 'nothing fitted'} (the calibrated file's [cable])")
    lines.append("  points: length residuals (mm), survey adjustment (mm), deletion test")
    for point in result.points:
        residuals = " ".join(f"{v * 1e3:+6.2f}" for v in point.length_residual_m.values())
        adjustment = "unsurveyed" if point.adjustment_m is None else "adj " + " ".join(
            f"{v * 1e3:+5.1f}" for v in point.adjustment_m
        )
        test = ""
        if not math.isnan(point.test_statistic):
            test = f"  test {point.test_statistic:5.1f}/{point.test_threshold:.1f}"
        flag = "  OUTLIER" if point.outlier else ""
        lines.append(f"    {point.name:<8} {residuals}  {adjustment}{test}{flag}")
    lines += [f"  warning: {warning}" for warning in result.warnings]
    return "\n".join(lines)


def suggestion_report(suggestion: Suggestion) -> dict[str, Any]:
    """The suggestion as JSON-able data."""
    return {
        "current_worst_sigma_mm": round(suggestion.current_worst_sigma_m * 1e3, 3),
        "current_worst_pair": suggestion.current_worst_key,
        "length_sigma_mm": suggestion.length_sigma_m * 1e3,
        "survey_sigma_mm": _mm(suggestion.survey_sigma_m),
        "points": [
            {
                "position_m": point.position_m.tolist(),
                "worst_sigma_after_mm": round(point.worst_sigma_after_m * 1e3, 3),
                "worst_pair_after": point.worst_key_after,
            }
            for point in suggestion.points
        ],
    }


def suggestion_text(suggestion: Suggestion) -> str:
    """The suggestion for a person."""
    now = suggestion.current_worst_sigma_m * 1e3
    now_text = "undetermined" if now > 1e4 else f"{now:.1f} mm"
    lines = [f"worst pole-top bound now: {now_text} ({suggestion.current_worst_key}); place the next points at:"]
    for k, point in enumerate(suggestion.points, 1):
        x, y, z = point.position_m
        after = point.worst_sigma_after_m * 1e3
        after_text = f"worst bound then {after:.1f} mm ({point.worst_key_after})"
        if after > 1e4:
            after_text = "still undetermined"
        lines.append(f"  {k}. ({x:7.2f}, {y:7.2f}, {z:5.2f}) m  -> {after_text}")
    return "\n".join(lines)
