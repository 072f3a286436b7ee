"""Helpers for the geometry tests: robot descriptions as editable data, and sample points."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.model.robot import Robot, load_robot, parse_robot, robot_to_dict
from coordinator.model.statics import equilibrium_feasible

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def example_data(name: str) -> dict[str, Any]:
    """A shipped example as plain, editable data in the file's schema."""
    return copy.deepcopy(robot_to_dict(load_robot(EXAMPLES / f"{name}.toml")))


def example_site_text() -> str:
    """The example site file's text with its ground image by absolute path, for copies written elsewhere."""
    image = 'path = "ground-paper.jpg"'
    return (EXAMPLES / "site-paper.toml").read_text().replace(image, f'path = "{EXAMPLES / "ground-paper.jpg"}"')


def edited(name: str, **platform: Any) -> Robot:
    """A shipped example with [platform] fields replaced."""
    data = example_data(name)
    data["platform"].update(platform)
    return parse_robot(data, source=f"<{name} edited>")


def raised_pole(name: str, pair_index: int, rise_m: float) -> Robot:
    """A shipped example with one pair's pulleys raised by ``rise_m``."""
    data = example_data(name)
    for pulley in data["pair"][pair_index]["pulleys_m"]:
        pulley[2] += rise_m
    return parse_robot(data, source=f"<{name} raised>")


def sew_points(robot: Robot, count: int, seed: int = 0, z_range_m: tuple[float, float] = (-5.0, 8.0)) -> np.ndarray:
    """(count, 3) random points inside the static-equilibrium workspace (rejection sampling)."""
    rng = np.random.default_rng(seed)
    corners = robot.virtual_pulleys_m[:, :2]
    found: list[np.ndarray] = []
    while sum(len(block) for block in found) < count:
        candidates = np.column_stack([
            rng.uniform(corners[:, 0].min(), corners[:, 0].max(), 4 * count),
            rng.uniform(corners[:, 1].min(), corners[:, 1].max(), 4 * count),
            rng.uniform(*z_range_m, 4 * count),
        ])
        found.append(candidates[equilibrium_feasible(robot, candidates)])
    return np.concatenate(found)[:count]


def with_rope(robot: Robot, rope: str = "steel-6x19-6.4mm") -> Robot:
    """The robot with every cable of a shipped rope (the examples have ideal cables)."""
    data = robot_to_dict(robot)
    data["cable"] = {"rope": rope}
    return parse_robot(data, f"{robot.source} with rope {rope}")
