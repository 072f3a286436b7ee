"""Monte Carlo accuracy of the ground-point calibration on the paper's example, beside the Cramer-Rao bound.

For every cell (length noise x survey noise x ground points x with/without a 10 mm pole-height prior)
the runner draws synthetic measurements (true control-point positions = surveyed marks + survey noise,
lengths = true distances + length noise, prior = true height + prior noise), calibrates with
``calibrate_ground`` and compares the pole tops with the truth. Columns:

* ``rms_mm``: RMS 3-D pole-top error over trials and poles; ``bound_mm``: the Cramer-Rao bound
  sqrt(mean trace) at the truth; ``ratio`` = rms / bound (goal <= 1.2 with 6 or more points);
* ``reported_mm``: RMS of the sigma the calibration reports; ``nees``: mean normalised error squared per
  pole divided by 3 (1 when the reported covariance is honest); ``sigma_ok``: nees within [0.75, 1.33].

Ground points: the exchange-optimal layout of each count on the candidate grid (what `rdcr calibrate
suggest` would pick at 1 mm / 5 mm), printed first. Trials per cell: ``--trials`` (default 60: about
2-3 minutes on a loaded 2-core machine; the RMS is then known to about +-4 %, 1 sigma).

    python -m benchmarks.bench_calibration [--trials N] [--seed S]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from benchmarks.common import write_results
from coordinator.calibration.design import candidate_points, design_information, exchange_design
from coordinator.calibration.ground import CalibrationRefusal, GroundProblem, calibrate_ground, pole_top_prior
from coordinator.calibration.measurements import GroundPoint, Measurements
from coordinator.model.robot import PolePrior, Robot, load_robot

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "paper-triangle.toml"
LENGTH_NOISE_MM = (0.5, 1.0, 2.0, 5.0)
SURVEY_NOISE_MM = (2.0, 10.0)
POINT_COUNTS = (3, 4, 6, 9)
PRIOR_SIGMA_M = 0.010
RATIO_GOAL = 1.2
GOAL_CELL = (1.0, 5.0, 6, True)  # length mm, survey mm, points, prior: pole tops within 15 mm RMS
GOAL_CELL_RMS_MM = 15.0


def layouts(robot: Robot) -> dict[int, np.ndarray]:
    """The exchange-optimal ground points of each count (1 mm lengths, 5 mm survey, no priors)."""
    virtual = robot.virtual_pulleys_m
    candidates = candidate_points(robot)
    survey = np.full(3, 0.005)
    base = design_information(robot, virtual, np.zeros((0, 3)), 0.001, survey, use_priors=False)
    return {count: exchange_design(robot, virtual, base, candidates, count, 0.001, survey)[0] for count in POINT_COUNTS}


def _with_height_priors(robot: Robot, heights_m: np.ndarray) -> Robot:
    pairs = tuple(
        dataclasses.replace(pair, pole=PolePrior(top_height_m=float(h), top_height_sigma_m=PRIOR_SIGMA_M))
        for pair, h in zip(robot.pairs, heights_m, strict=True)
    )
    return dataclasses.replace(robot, pairs=pairs)


def _measurements(robot: Robot, marks_m: np.ndarray, true_m: np.ndarray, lengths_m: np.ndarray, length_sigma_m: float,
                  survey_sigma_m: float) -> Measurements:
    points = tuple(
        GroundPoint(f"g{k + 1}", dict(zip(robot.keys, lengths_m[k].tolist(), strict=True)), length_sigma_m,
                    marks_m[k], np.full(3, survey_sigma_m))
        for k in range(len(marks_m))
    )
    return Measurements(points, robot.name)


def run_cell(robot: Robot, ground_m: np.ndarray, length_mm: float, survey_mm: float, prior: bool, trials: int,
             rng: np.random.Generator) -> dict:
    """Monte Carlo of one cell; returns its statistics."""
    length_sigma, survey_sigma = length_mm * 1e-3, survey_mm * 1e-3
    virtual = robot.virtual_pulleys_m
    tops = robot.pulleys_m.mean(axis=1)
    truth_robot = _with_height_priors(robot, tops[:, 2]) if prior else robot
    priors = [pole_top_prior(pair) for pair in truth_robot.pairs]
    truth = _measurements(robot, ground_m, ground_m, np.linalg.norm(virtual[None] - ground_m[:, None], axis=2),
                          length_sigma, survey_sigma)
    problem = GroundProblem(truth_robot, list(truth.points), priors)
    bound = problem.pole_top_covariance(problem.theta(virtual, ground_m))
    bound_rms = math.sqrt(np.mean([np.trace(c) for c in bound]))
    squared, reported, nees, failures = [], [], [], 0
    for _ in range(trials):
        true_points = ground_m + rng.normal(0.0, survey_sigma, ground_m.shape)
        lengths = np.linalg.norm(virtual[None] - true_points[:, None], axis=2)
        lengths = lengths + rng.normal(0.0, length_sigma, lengths.shape)
        trial_robot = robot
        if prior:
            trial_robot = _with_height_priors(robot, tops[:, 2] + rng.normal(0.0, PRIOR_SIGMA_M, len(tops)))
        try:
            result = calibrate_ground(
                trial_robot, _measurements(robot, ground_m, true_points, lengths, length_sigma, survey_sigma)
            )
        except CalibrationRefusal:
            failures += 1
            continue
        for pole, top in zip(result.poles, tops, strict=True):
            error = pole.pole_top_m - top
            squared.append(float(error @ error))
            reported.append(float(np.trace(pole.covariance_m2)))
            nees.append(float(error @ np.linalg.solve(pole.covariance_m2, error)) / 3.0)
    rms = math.sqrt(np.mean(squared)) if squared else math.nan
    return {
        "length_noise_mm": length_mm,
        "survey_noise_mm": survey_mm,
        "points": len(ground_m),
        "height_prior": prior,
        "trials": trials,
        "failures": failures,
        "rms_mm": rms * 1e3,
        "bound_mm": bound_rms * 1e3,
        "ratio": rms / bound_rms,
        "reported_mm": math.sqrt(np.mean(reported)) * 1e3 if reported else math.nan,
        "nees": float(np.mean(nees)) if nees else math.nan,
    }


def _format(cells: list[dict]) -> str:
    header = ["prior", "points", "survey_mm", "length_mm", "rms_mm", "bound_mm", "ratio", "goal", "reported_mm",
              "nees", "sigma_ok", "fail"]
    rows = []
    for cell in cells:
        goal = "-"
        if cell["points"] >= 6:
            goal = "yes" if cell["ratio"] <= RATIO_GOAL else "NO"
        rows.append([
            "10 mm" if cell["height_prior"] else "none", str(cell["points"]), f"{cell['survey_noise_mm']:g}",
            f"{cell['length_noise_mm']:g}", f"{cell['rms_mm']:.1f}", f"{cell['bound_mm']:.1f}", f"{cell['ratio']:.2f}",
            goal, f"{cell['reported_mm']:.1f}", f"{cell['nees']:.2f}",
            "yes" if 0.75 <= cell["nees"] <= 1.33 else "NO", str(cell["failures"]),
        ])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Run every cell and the goal cell, print the table, write the JSON record."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_calibration")
    parser.add_argument("--trials", type=int, default=60)
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args(argv)
    robot = load_robot(EXAMPLE)
    rng = np.random.default_rng(args.seed)
    started = time.perf_counter()
    points = layouts(robot)
    print("ground points (x, y) m, exchange-optimal layouts:")
    for count, layout in points.items():
        print(f"  {count}: " + " ".join(f"({x:.1f}, {y:.1f})" for x, y in layout[:, :2]))
    cells = [
        run_cell(robot, points[count], length, survey, prior, args.trials, rng)
        for prior in (False, True)
        for count in POINT_COUNTS
        for survey in SURVEY_NOISE_MM
        for length in LENGTH_NOISE_MM
    ]
    length, survey, count, prior = GOAL_CELL
    goal = run_cell(robot, points[count], length, survey, prior, 4 * args.trials, rng)
    elapsed = time.perf_counter() - started
    print(_format(cells))
    worst = max((c for c in cells if c["points"] >= 6), key=lambda c: c["ratio"])
    print(f"\nworst ratio with >= 6 points: {worst['ratio']:.2f} (goal <= {RATIO_GOAL}); "
          f"{'met' if worst['ratio'] <= RATIO_GOAL else 'NOT met'}")
    per_axis = goal["rms_mm"] / math.sqrt(3.0)
    verdict = "met" if goal["rms_mm"] <= GOAL_CELL_RMS_MM else "NOT met (3-D)"
    print(f"goal cell (height prior, {count} points, {length:g} mm lengths, {survey:g} mm survey, "
          f"{goal['trials']} trials): RMS {goal['rms_mm']:.1f} mm 3-D ({per_axis:.1f} mm per axis), bound "
          f"{goal['bound_mm']:.1f} mm; goal {GOAL_CELL_RMS_MM:g} mm: {verdict}")
    print(f"{len(cells) + 1} cells, {args.trials} trials each ({4 * args.trials} in the goal cell), "
          f"{elapsed:.0f} s")
    path = write_results("calibration", [], extra={"cells": cells, "goal_cell": goal, "trials": args.trials,
                                                    "layouts_m": {k: v.tolist() for k, v in points.items()}})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
