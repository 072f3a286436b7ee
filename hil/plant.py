"""Quasi-static end-effector: where the platform hangs for given free cable lengths, and the tensions.

The HIL's stand-in for physics. Each pair is modelled as an elastic cable of stiffness
``stiffness_npm`` from its virtual pulley to the control point; a cable longer than the distance
is slack and pulls nothing. The platform settles where gravity plus the cable springs are in
equilibrium (the minimum of the potential energy), found by damped Newton iterations warm-started
at the previous pose. With consistent lengths this is forward kinematics up to the elastic stretch;
with a cable paid out too far the platform hangs lower on the others and that pair goes slack, as
on the real robot. Per-cable tensions split each pair's force with the moment balance of statics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coordinator.kinematics import ForwardKinematicsError, forward_kinematics, inverse_kinematics
from coordinator.robot import GRAVITY_MPS2, Robot
from coordinator.statics import cable_tensions

# Axial stiffness of one pair (two cables) over its length, N/m. Stiffer than real fibre rope (about
# 1e5 N/m over 30 m) so the sag from stretch stays under a millimetre: the planner does not yet
# compensate cable elasticity.
DEFAULT_STIFFNESS_NPM = 1.0e7
# A little stiffness everywhere keeps the Newton step finite while fewer than three pairs are taut.
_REGULARISATION_NPM = 1.0
_MAX_STEP_M = 1.0
_NEWTON_ITERATIONS = 50
_TOLERANCE_M = 1e-9


@dataclass(frozen=True)
class PlantState:
    """The platform's settled pose and what each pair carries."""

    position_m: np.ndarray  # (3,)
    pair_tension_n: np.ndarray  # (n,) summed tension of each pair
    slack: np.ndarray  # (n,) bool: the pair carries nothing


class CablePlant:
    """The end-effector hanging on its cable pairs."""

    def __init__(self, robot: Robot, stiffness_npm: float = DEFAULT_STIFFNESS_NPM) -> None:
        self.robot = robot
        self.stiffness_npm = stiffness_npm
        self._pulleys_m = robot.virtual_pulleys_m
        self._weight_n = robot.platform.mass_kg * GRAVITY_MPS2
        self.payload_n = 0.0  # a downward load on the control point beside the weight (the tether's tension)
        self._position_m: np.ndarray | None = None

    def _energy_gradient(self, point: np.ndarray, lengths_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        offsets = point[None, :] - self._pulleys_m  # (n, 3), pointing from pulley to platform
        distances = np.linalg.norm(offsets, axis=1)
        stretch = np.maximum(distances - lengths_m, 0.0)
        units = offsets / distances[:, None]
        gradient = self.stiffness_npm * (stretch[:, None] * units).sum(axis=0)
        gradient[2] += self._weight_n + self.payload_n
        hessian = np.zeros((3, 3))
        for k in np.flatnonzero(stretch > 0):
            outer = np.outer(units[k], units[k])
            hessian += self.stiffness_npm * (outer + stretch[k] / distances[k] * (np.eye(3) - outer))
        return gradient, hessian

    def _initial_guess(self, lengths_m: np.ndarray) -> np.ndarray:
        if self._position_m is not None:
            return self._position_m
        try:
            return forward_kinematics(self.robot, lengths_m, tolerance_m=np.inf).position_m[0]
        except ForwardKinematicsError:  # non-positive lengths: start below the pulleys' centroid
            centroid = self._pulleys_m.mean(axis=0)
            return centroid - np.array([0.0, 0.0, float(np.min(lengths_m))])

    def settle(self, lengths_m: np.ndarray) -> PlantState:
        """Settle the platform for free pair lengths (n,) in metres and return its state."""
        lengths = np.asarray(lengths_m, dtype=float)
        point = np.array(self._initial_guess(lengths), dtype=float)
        for _ in range(_NEWTON_ITERATIONS):
            gradient, hessian = self._energy_gradient(point, lengths)
            step = np.linalg.solve(hessian + _REGULARISATION_NPM * np.eye(3), gradient)
            norm = float(np.linalg.norm(step))
            if norm > _MAX_STEP_M:
                step *= _MAX_STEP_M / norm
            point = point - step
            if norm < _TOLERANCE_M:
                break
        self._position_m = point
        distances = np.linalg.norm(point[None, :] - self._pulleys_m, axis=1)
        pair_tension = self.stiffness_npm * np.maximum(distances - lengths, 0.0)
        return PlantState(point.copy(), pair_tension, pair_tension <= 0.0)

    def cable_tensions_n(self, state: PlantState) -> np.ndarray:
        """Per-cable tensions (n, 2) at a settled state, from the moment balance of statics."""
        return cable_tensions(self.robot, state.position_m).tension_n[0]

    def lengths_for(self, position_m: np.ndarray) -> np.ndarray:
        """The free lengths (n,) that hold the platform at ``position_m`` including elastic stretch."""
        nominal = inverse_kinematics(self.robot, position_m)[0]
        pair_tension = cable_tensions(self.robot, position_m).pair_tension_n[0]
        return nominal - np.maximum(pair_tension, 0.0) / self.stiffness_npm
