"""The rope's axial stiffness and linear mass from a stretch test: drum lengths and winch tensions with the
platform held still.

The field's datasheet gives EA to about 10 % and the linear mass to about 5 %, and the platform's height is
sensitive to both (docs/geometry.md, 1.1). A stretch test measures them on the rope as rigged: the platform
strapped to a ground anchor (so that it cannot move whatever the cables pull), every winch reels its pair in
step by step from just taut to well loaded, and at each step the drums' lengths and the winches' tensions are
read (``StretchReading``). A cable's tension against its unstrained length rises by 2 EA / L per metre a pair is
reeled in once straight, and more slowly while it sags (its weight): over a range of tensions the two separate.
``fit_stretch_test`` fits both, one rope for every cable, with one length offset per pair (the drum's reading
less the true unstrained length: encoder initialisation and the anchor point's error), by least squares of the
tension residuals, using the coordinator's cable model (``catenary.held_pair_tensions_n``).

The readings file (TOML, ``load_stretch_test``; ``rdcr calibrate stretch`` fits it)::

    robot = "paper-triangle"        # optional: the robot's name, checked
    held_at_m = [0.0, 0.0, 0.5]     # where the anchor holds the control point (site frame)
    tension_sigma_n = 5.0           # one tension reading's 1 sigma
    [[step]]
    lengths_m = { "t1/w1" = 28.412, "t2/w1" = 28.409, "t3/w1" = 28.415 }
    tensions_n = { "t1/w1" = 702.0, "t2/w1" = 698.5, "t3/w1" = 705.1 }
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from coordinator.errors import InputError, Refusal
from coordinator.model import limits, validate
from coordinator.model.catenary import CableModelError, held_pair_tensions_n
from coordinator.model.robot import Robot
from coordinator.model.rope import Rope

# The fit's unknowns are log-factors of EA and the linear mass: a fit beyond this factor either way is no rope's.
MAX_FACTOR = 3.0
# A property determined worse than this (relative, 1 sigma) is kept at the robot file's, with a warning.
MAX_RELATIVE_SIGMA = 0.1
MIN_READINGS = 4
# A pair's fitted length offset beyond this is no encoder's or anchor's error: the platform is not held where
# the file says (or a reading belongs to another pair).
MAX_OFFSET_M = 0.1


@dataclass(frozen=True)
class StretchReading:
    """One step of a stretch test: every pair's drum length (m) and winch tension (N), by pair key."""

    lengths_m: dict[str, float]
    tensions_n: dict[str, float]


@dataclass(frozen=True)
class StretchTest:
    """A stretch test's readings: where the platform was held, the tension sigma, the steps."""

    held_at_m: np.ndarray  # (3,)
    tension_sigma_n: float
    readings: tuple[StretchReading, ...]
    robot_name: str | None = None
    source: str = "<stretch test>"


def _pair_table(table: Any, source: str, context: str, within: limits.Range) -> dict[str, float]:
    if not isinstance(table, Mapping) or not table:
        raise InputError(f"{source}: {context}: expected a table {{ \"TRUCK/WINCH\" = number, ... }}")
    return {str(key): validate.number(value, source, f"{context}.{key}", within) for key, value in table.items()}


def parse_stretch_test(data: Mapping[str, Any], source: str = "<stretch test>") -> StretchTest:
    """Validate a stretch test given as parsed TOML; InputError naming the bad field."""
    unknown = set(data) - {"robot", "held_at_m", "tension_sigma_n", "step"}
    if unknown:
        raise InputError(f"{source}: unknown top-level field(s) {sorted(unknown)}")
    robot_name = data.get("robot")
    if robot_name is not None and (not isinstance(robot_name, str) or not robot_name):
        raise InputError(f"{source}: 'robot' must be the robot's name, got {robot_name!r}")
    if "held_at_m" not in data:
        raise InputError(f"{source}: missing held_at_m = [x, y, z]: where the anchor holds the control point")
    held_at_m = validate.vector(data["held_at_m"], source, "held_at_m", limits.COORDINATE_M)
    if "tension_sigma_n" not in data:
        raise InputError(f"{source}: missing tension_sigma_n: one tension reading's 1 sigma (N)")
    sigma_n = validate.number(data["tension_sigma_n"], source, "tension_sigma_n", limits.TENSION_N)
    if sigma_n <= 0.0:
        raise InputError(f"{source}: tension_sigma_n: must be above 0 N, got {sigma_n:g}")
    steps = data.get("step")
    if not isinstance(steps, list) or not steps:
        raise InputError(f"{source}: no [[step]] tables: record the lengths and tensions of each step")
    readings = []
    for number, step in enumerate(steps, start=1):
        if not isinstance(step, Mapping) or set(step) - {"lengths_m", "tensions_n"}:
            raise InputError(f"{source}: step {number}: expected lengths_m and tensions_n tables only")
        readings.append(StretchReading(
            _pair_table(step.get("lengths_m"), source, f"step {number}.lengths_m", limits.POSITIVE_DISTANCE_M),
            _pair_table(step.get("tensions_n"), source, f"step {number}.tensions_n", limits.TENSION_N)))
    return StretchTest(held_at_m, sigma_n, tuple(readings), robot_name, source)


def load_stretch_test(path: str | Path) -> StretchTest:
    """Read and validate a stretch-test readings file; every problem an InputError naming the file and field."""
    return parse_stretch_test(validate.load_toml(Path(path), "stretch-test file"), str(path))


@dataclass(frozen=True)
class StretchFit:
    """The rope a stretch test found, with 1-sigma figures and the fit's quality."""

    rope: Rope  # the robot file's, with the fitted EA and linear mass
    stiffness_sigma_n: float
    linear_mass_sigma_kgpm: float
    offsets_m: dict[str, float]  # per pair: drum reading less the model's unstrained length
    rms_residual_n: float
    kept: tuple[str, ...]  # the properties the readings did not determine, kept at the robot file's
    warnings: tuple[str, ...]


def _readings(robot: Robot, readings: tuple[StretchReading, ...] | list[StretchReading]
              ) -> tuple[np.ndarray, np.ndarray]:
    """(k, n) drum lengths and tensions; InputError naming a missing pair or a bad number."""
    if len(readings) < MIN_READINGS:
        raise InputError(f"stretch test: {len(readings)} reading(s); at least {MIN_READINGS} steps are needed")
    lengths, tensions = [], []
    for number, reading in enumerate(readings, start=1):
        for table, what in ((reading.lengths_m, "length"), (reading.tensions_n, "tension")):
            missing = [key for key in robot.keys if key not in table]
            extra = [key for key in table if key not in robot.keys]
            if missing or extra:
                raise InputError(f"stretch test step {number}: {what}s: "
                                 + "; ".join(([f"missing {', '.join(missing)}"] if missing else [])
                                             + ([f"unknown pair(s) {', '.join(extra)} (robot pairs: "
                                                 f"{', '.join(robot.keys)})"] if extra else [])))
        lengths.append([validate.finite(reading.lengths_m[key], f"reading {number} {key} length (m)",
                                        limits.DISTANCE_M) for key in robot.keys])
        tensions.append([validate.finite(reading.tensions_n[key], f"reading {number} {key} tension (N)",
                                         limits.TENSION_N) for key in robot.keys])
    return np.array(lengths), np.array(tensions)


def fit_stretch_test(robot: Robot, position_m: np.ndarray,
                     readings: tuple[StretchReading, ...] | list[StretchReading], tension_sigma_n: float) -> StretchFit:
    """Fit the rope's EA and linear mass (and a length offset per pair) to a stretch test with the platform held
    at ``position_m``; ``tension_sigma_n``: one tension reading's 1 sigma. Refusal when the readings cannot be
    explained by any rope (a slack pair, a fit beyond ``MAX_FACTOR``)."""
    rope = robot.cable
    if rope is None:
        raise InputError(f"{robot.source}: a stretch test fits the robot file's [cable] (a rope); it has none")
    sigma_n = validate.finite(tension_sigma_n, "tension sigma (N)", limits.TENSION_N)
    if sigma_n <= 0.0:
        raise InputError(f"tension sigma: must be above 0 N, got {sigma_n:g}")
    lengths, tensions = _readings(robot, readings)
    position = np.asarray(position_m, dtype=float)
    fitted = ["axial stiffness", "linear mass"]
    while True:
        solution, covariance = _solve(robot, rope, position, lengths, tensions, sigma_n, fitted)
        sigmas = np.sqrt(np.diag(covariance)[: len(fitted)])  # of the log-factors: relative sigmas
        unseen = [name for name, sigma in zip(fitted, sigmas, strict=True) if sigma > MAX_RELATIVE_SIGMA]
        if not unseen:
            break
        fitted = [name for name in fitted if name not in unseen]
    factors = dict(zip(fitted, np.exp(solution[: len(fitted)]), strict=True))
    relative = dict(zip(fitted, sigmas, strict=True))
    true_rope = rope.scaled(factors.get("axial stiffness", 1.0), factors.get("linear mass", 1.0))
    model = dataclasses.replace(robot, cable=true_rope)
    offsets = solution[len(fitted):]
    worst = int(np.argmax(np.abs(offsets)))
    if abs(offsets[worst]) > MAX_OFFSET_M:
        raise Refusal(f"stretch test: pair {robot.keys[worst]}'s drum readings are {offsets[worst]:+.3f} m off the "
                      f"lengths that reach the platform held at {np.round(position, 3).tolist()}: the readings "
                      "cannot be explained by a taut rope there (is the platform held where the file says?)")
    residual_n = held_pair_tensions_n(model, position, lengths - offsets) - tensions
    kept = tuple(name for name in ("axial stiffness", "linear mass") if name not in fitted)
    warnings = tuple(f"the stretch test does not show the rope's {name}: kept at the robot file's" for name in kept)
    return StretchFit(true_rope, relative.get("axial stiffness", math.nan) * true_rope.axial_stiffness_n,
                      relative.get("linear mass", math.nan) * true_rope.linear_mass_kg_per_m,
                      dict(zip(robot.keys, offsets.tolist(), strict=True)), float(np.sqrt(np.mean(residual_n**2))),
                      kept, warnings)


def _solve(robot: Robot, rope: Rope, position: np.ndarray, lengths: np.ndarray, tensions: np.ndarray,
           sigma_n: float, fitted: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The least-squares solution [log-factors of ``fitted``, offsets (n)] and its covariance."""

    def residuals(theta: np.ndarray) -> np.ndarray:
        factors = dict(zip(fitted, np.exp(theta[: len(fitted)]), strict=True))
        model = dataclasses.replace(robot, cable=rope.scaled(factors.get("axial stiffness", 1.0),
                                                             factors.get("linear mass", 1.0)))
        try:
            predicted = held_pair_tensions_n(model, position, lengths - theta[len(fitted):])
        except CableModelError as error:
            raise Refusal(f"stretch test: the readings cannot be explained by a taut rope ({error})") from None
        return ((predicted - tensions) / sigma_n).ravel()

    start = np.zeros(len(fitted) + robot.pair_count)
    bound = math.log(MAX_FACTOR)
    lower = np.concatenate([np.full(len(fitted), -bound), np.full(robot.pair_count, -np.inf)])
    upper = np.concatenate([np.full(len(fitted), bound), np.full(robot.pair_count, np.inf)])
    solution = least_squares(residuals, start, bounds=(lower, upper), x_scale="jac", xtol=1e-12, ftol=1e-12)
    if not solution.success:
        raise Refusal(f"stretch test: the fit did not converge ({solution.message})")
    if np.any(np.isclose(np.abs(solution.x[: len(fitted)]), bound)):
        raise Refusal(f"stretch test: the fitted rope is more than {MAX_FACTOR:g}x off the robot file's: check the "
                      "readings (a slipping anchor, a tension not in newtons)")
    jac = solution.jac
    dof = max(jac.shape[0] - jac.shape[1], 1)
    variance = max(1.0, 2.0 * solution.cost / dof)  # scaled up when the residuals exceed the stated sigma
    return solution.x, np.linalg.pinv(jac.T @ jac) * variance


def stretch_report(fit: StretchFit) -> dict[str, Any]:
    """The fit as JSON-able data (SI units, 1 sigma; a property kept at the robot file's has no sigma)."""
    return {
        "rope": fit.rope.name,
        "axial_stiffness_n": fit.rope.axial_stiffness_n,
        "axial_stiffness_sigma_n": None if math.isnan(fit.stiffness_sigma_n) else fit.stiffness_sigma_n,
        "linear_mass_kg_per_m": fit.rope.linear_mass_kg_per_m,
        "linear_mass_sigma_kg_per_m": None if math.isnan(fit.linear_mass_sigma_kgpm) else fit.linear_mass_sigma_kgpm,
        "length_offsets_m": fit.offsets_m,
        "rms_residual_n": fit.rms_residual_n,
        "kept": list(fit.kept),
        "warnings": list(fit.warnings),
    }


def stretch_report_text(fit: StretchFit, nominal: Rope) -> str:
    """The fit for a person, beside the robot file's rope."""
    def figure(value: float, sigma: float, base: float, unit: str) -> str:
        spread = "kept" if math.isnan(sigma) else f"+- {sigma:.3g}"
        return f"{value:.5g} {spread} {unit} ({(value / base - 1.0) * 100:+.1f} % of the robot file's)"

    lines = [f"stretch test of rope {fit.rope.name}: RMS tension residual {fit.rms_residual_n:.2f} N",
             "  axial stiffness EA " + figure(fit.rope.axial_stiffness_n, fit.stiffness_sigma_n,
                                              nominal.axial_stiffness_n, "N"),
             "  linear mass " + figure(fit.rope.linear_mass_kg_per_m, fit.linear_mass_sigma_kgpm,
                                       nominal.linear_mass_kg_per_m, "kg/m"),
             "  length offsets (drum reading less the model's, mm): "
             + ", ".join(f"{key} {value * 1e3:+.1f}" for key, value in fit.offsets_m.items())]
    return "\n".join(lines + [f"  warning: {warning}" for warning in fit.warnings])
