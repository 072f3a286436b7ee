"""Measurements on the HIL's physical truth: the plant log of a ``HilFleet`` against a planned path.

The world process writes one JSON line per plant step (``t_s`` wall clock, ``position_m``, ``tension_n``,
``lengths_m``). ``PlantLog(path).mark()`` remembers where the log is now and ``since(mark)`` reads what was
written after it, so a test or benchmark measures exactly one move; ``deviation_stats`` summarises how
far the true platform strayed from the polyline of the planned path.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


def distance_to_polyline(points_m: np.ndarray, vertices_m: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the nearest segment of the polyline through ``vertices_m``."""
    best = np.full(len(points_m), np.inf)
    for a, b in itertools.pairwise(vertices_m):
        ab = b - a
        length2 = float(ab @ ab)
        t = np.zeros(len(points_m)) if length2 == 0 else np.clip((points_m - a) @ ab / length2, 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points_m - (a + t[:, None] * ab), axis=1))
    return best


@dataclass(frozen=True)
class PlantRecords:
    """Plant steps as arrays: wall time (s), platform position (m), pair tensions (N), pair lengths (m)."""

    t_s: np.ndarray
    position_m: np.ndarray
    tension_n: np.ndarray
    lengths_m: np.ndarray

    @classmethod
    def from_lines(cls, records: list[dict[str, Any]]) -> PlantRecords:
        """Arrays from decoded log lines (empty arrays for none)."""
        if not records:
            return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 0)), np.zeros((0, 0)))
        return cls(np.array([r["t_s"] for r in records]), np.array([r["position_m"] for r in records]),
                   np.array([r["tension_n"] for r in records]), np.array([r["lengths_m"] for r in records]))

    def __len__(self) -> int:
        return len(self.t_s)

    def between(self, start_s: float, end_s: float) -> PlantRecords:
        """The steps with ``start_s <= t_s <= end_s``."""
        keep = (self.t_s >= start_s) & (self.t_s <= end_s)
        return PlantRecords(self.t_s[keep], self.position_m[keep], self.tension_n[keep], self.lengths_m[keep])

    def speed_mps(self) -> np.ndarray:
        """(N,) platform speed by finite differences (0 for the first step)."""
        if len(self) < 2:
            return np.zeros(len(self))
        steps = np.linalg.norm(np.diff(self.position_m, axis=0), axis=1) / np.maximum(np.diff(self.t_s), 1e-6)
        return np.concatenate([[0.0], steps])

    def worst_gap_s(self) -> float:
        """The longest time between two plant steps (a world-process stall)."""
        return float(np.max(np.diff(self.t_s))) if len(self) > 1 else 0.0

    def residual_motion_m(self, after_s: float = 2.0, still_m: float = 1e-6) -> float | None:
        """How far the platform still strays from where it ends up, from ``after_s`` after its drums last moved
        (more than ``still_m`` in a step) to the end of the records: the residual motion after a stop. None when
        the records end before that (or the drums never stop)."""
        if len(self) < 2:
            return None
        moved = np.flatnonzero(np.any(np.abs(np.diff(self.lengths_m, axis=0)) > still_m, axis=1))
        stopped_s = self.t_s[moved[-1] + 1] if len(moved) else self.t_s[0]
        later = self.t_s >= stopped_s + after_s
        if not np.any(later) or (moved.size and moved[-1] + 1 >= len(self) - 1):
            return None
        return float(np.max(np.linalg.norm(self.position_m[later] - self.position_m[-1], axis=1)))

    def worst_freeze_s(self, moving_m: float = 1e-4) -> float:
        """The longest time a moving cable stood still while the plant stepped on: its drive got no new
        setpoint (a stall of its agent or of the transport between them). A cable counts as moving when it
        moved more than ``moving_m`` in the steps just before and just after."""
        if len(self) < 3:
            return 0.0
        worst = 0.0
        for steps in np.abs(np.diff(self.lengths_m, axis=0)).T:
            still = np.flatnonzero(steps == 0.0)
            if not len(still):
                continue
            runs = np.split(still, np.flatnonzero(np.diff(still) > 1) + 1)
            for run in runs:
                first, last = run[0], run[-1]
                if first > 0 and last + 1 < len(steps) and steps[first - 1] > moving_m and steps[last + 1] > moving_m:
                    worst = max(worst, float(self.t_s[last + 1] - self.t_s[first]))
        return worst


class PlantLog:
    """Reads a growing plant log from remembered byte offsets."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def mark(self) -> int:
        """The current end of the log (complete lines only are read later)."""
        return self.path.stat().st_size

    def since(self, mark: int = 0) -> PlantRecords:
        """Every complete line written after ``mark``."""
        with self.path.open() as file:
            file.seek(mark)
            return PlantRecords.from_lines([json.loads(line) for line in file if line.endswith("\n")])


@dataclass(frozen=True)
class Deviation:
    """Distance of the true platform from the planned polyline over some plant steps (m)."""

    rms_m: float
    p99_m: float
    max_m: float
    samples: int

    @classmethod
    def of(cls, distances_m: np.ndarray) -> Deviation:
        """RMS, p99 and max of per-step distances from the path (ValueError for none)."""
        if len(distances_m) == 0:
            raise ValueError("no plant steps to measure the path deviation on")
        return cls(float(np.sqrt(np.mean(distances_m**2))), float(np.percentile(distances_m, 99)),
                   float(np.max(distances_m)), len(distances_m))

    def as_mm(self) -> dict[str, float]:
        """JSON-able, in millimetres."""
        return {"rms_mm": self.rms_m * 1e3, "p99_mm": self.p99_m * 1e3, "max_mm": self.max_m * 1e3,
                "samples": self.samples}


def deviation_stats(positions_m: np.ndarray, waypoints_m: np.ndarray) -> Deviation:
    """RMS, p99 and max distance of ``positions_m`` from the polyline through ``waypoints_m``."""
    return Deviation.of(distance_to_polyline(positions_m, waypoints_m))
