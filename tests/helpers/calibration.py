"""Synthetic ground-point measurements for the calibration tests."""

from __future__ import annotations

import numpy as np

from coordinator.calibration.measurements import GroundPoint, Measurements
from coordinator.model.robot import Robot

# Pole tops off the plan (what calibration must find), per pair of the paper's example.
TRUE_OFFSETS_M = np.array([[0.08, -0.05, 0.012], [-0.06, 0.04, -0.008], [0.03, 0.07, 0.005], [0.02, -0.03, 0.01]])
# Well-spread ground points inside the paper example's workspace.
PAPER_POINTS_M = np.array(
    [[0.0, -10.0, 0.0], [8.66, 5.0, 0.0], [-8.66, 5.0, 0.0], [0.0, 0.0, 0.0], [6.0, -6.0, 0.0], [-6.0, -6.0, 0.0]]
)


def true_virtual(robot: Robot) -> np.ndarray:
    """The 'real' virtual pulleys of the synthetic site."""
    return robot.virtual_pulleys_m + TRUE_OFFSETS_M[: robot.pair_count]


def synthetic(
    robot: Robot,
    marks_m: np.ndarray,
    *,
    length_sigma_m: float = 1e-3,
    survey_sigma_m: float = 5e-3,
    rng: np.random.Generator | None = None,
    surveyed: list[bool] | None = None,
    virtual_m: np.ndarray | None = None,
) -> Measurements:
    """Measurements at marks (noise-free without rng): the control point is really at mark + survey noise."""
    virtual = true_virtual(robot) if virtual_m is None else virtual_m
    points = []
    for k, mark in enumerate(np.asarray(marks_m, dtype=float)):
        true = mark if rng is None else mark + rng.normal(0.0, survey_sigma_m, 3)
        lengths = np.linalg.norm(virtual - true, axis=1)
        if rng is not None:
            lengths = lengths + rng.normal(0.0, length_sigma_m, len(lengths))
        is_surveyed = True if surveyed is None else surveyed[k]
        points.append(
            GroundPoint(
                f"g{k + 1}",
                dict(zip(robot.keys, lengths.tolist(), strict=True)),
                length_sigma_m,
                mark if is_surveyed else None,
                np.full(3, survey_sigma_m) if is_surveyed else None,
            )
        )
    return Measurements(tuple(points), robot.name)
