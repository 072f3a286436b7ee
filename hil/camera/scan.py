"""Frames of a scan: the renderer's frames at points along a path, with the pose error the estimator does not know.

The platform flies the path's polyline at ``speed_mps``; a frame is taken every ``spacing_m`` of path (the camera's
frame period times the speed, or a multiple of it). Each frame's true position is on the path; the estimated one
(what a mapper is given) is off it by seeded Gaussian noise of ``pose_sigma_m`` per horizontal axis, as the
estimator's error and the platform's swing would put it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.camera.render import Renderer


@dataclass(frozen=True)
class ScanFrame:
    """One rendered frame of a scan with its truth and its estimate."""

    time_s: float
    true_position_m: np.ndarray
    estimated_position_m: np.ndarray
    velocity_mps: np.ndarray
    image: np.ndarray


def points_along(waypoints_m: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) every ``spacing_m`` along a polyline (its start included) and the unit direction there."""
    waypoints = np.asarray(waypoints_m, dtype=float)
    steps = np.diff(waypoints, axis=0)
    lengths = np.linalg.norm(steps, axis=1)
    keep = lengths > 0.0
    steps, lengths, starts = steps[keep], lengths[keep], waypoints[:-1][keep]
    distance = np.concatenate([[0.0], np.cumsum(lengths)])
    along = np.arange(0.0, distance[-1] + 1e-9, spacing_m)
    segment = np.clip(np.searchsorted(distance, along, side="right") - 1, 0, len(steps) - 1)
    fraction = (along - distance[segment]) / lengths[segment]
    return starts[segment] + fraction[:, None] * steps[segment], steps[segment] / lengths[segment][:, None]


def scan_frames(renderer: Renderer, waypoints_m: np.ndarray, spacing_m: float, speed_mps: float,
                pose_sigma_m: float, seed: int = 0, start_time_s: float = 1.0e9) -> list[ScanFrame]:
    """The frames of a scan along ``waypoints_m`` (see the module's docstring)."""
    rng = np.random.default_rng(seed)
    positions, directions = points_along(waypoints_m, spacing_m)
    frames = []
    for index, (position, direction) in enumerate(zip(positions, directions, strict=True)):
        error = np.array([*rng.normal(0.0, pose_sigma_m, 2), 0.0])
        velocity = speed_mps * direction
        frames.append(ScanFrame(start_time_s + index * spacing_m / speed_mps, position, position + error, velocity,
                                renderer.render(position, velocity)))
    return frames


__all__ = ["ScanFrame", "points_along", "scan_frames"]
