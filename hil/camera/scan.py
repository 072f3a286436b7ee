"""Frames of a scan: the renderer's frames at points along a path, with the pose error the estimator does not know.

The platform flies the path's polyline at ``speed_mps``; a frame is taken every ``spacing_m`` of path (the camera's
frame period times the speed, or a multiple of it). Each frame's true position is on the path; the estimated one
(what a mapper is given) is off it by seeded Gaussian noise of ``pose_sigma_m`` per horizontal axis, as the
estimator's error and the platform's swing would put it.
"""

from __future__ import annotations

from collections.abc import Callable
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


def flight_frames(renderer: Renderer, times_s: np.ndarray, positions_m: np.ndarray, spacing_m: float,
                  estimate_m: Callable[[float], np.ndarray | None]) -> list[ScanFrame]:
    """The frames of a flown path (the plant's true positions (N, 3) at ``times_s``, UNIX seconds): one each
    ``spacing_m`` of horizontal travel, rendered at the true pose and velocity there, with ``estimate_m(time_s)``
    (what the coordinator estimated then) as its estimated position; a frame without an estimate is left out."""
    times, positions = np.asarray(times_s, dtype=float), np.asarray(positions_m, dtype=float)
    travelled_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions[:, :2], axis=0), axis=1))])
    picks = np.unique(np.searchsorted(travelled_m, np.arange(0.0, travelled_m[-1] + 1e-9, spacing_m)))
    frames = []
    for index in picks[picks < len(times)]:
        estimated = estimate_m(float(times[index]))
        if estimated is None:
            continue
        before, after = max(index - 1, 0), min(index + 1, len(times) - 1)
        span_s = times[after] - times[before]
        velocity = (positions[after] - positions[before]) / span_s if span_s > 0.0 else np.zeros(3)
        frames.append(ScanFrame(float(times[index]), positions[index], np.asarray(estimated, dtype=float), velocity,
                                renderer.render(positions[index], velocity)))
    return frames


__all__ = ["ScanFrame", "flight_frames", "points_along", "scan_frames"]
