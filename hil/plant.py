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

import math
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
_EYE = np.eye(3)
_MAX_PREDICTED_CHANGE_M = 0.05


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
        self._lengths_m: np.ndarray | None = None  # of the last settled state ...
        self._taut_pairs: np.ndarray = np.zeros(0, dtype=int)  # ... its taut pairs ...
        self._taut_units: np.ndarray = np.zeros((0, 3))  # ... and their directions (pulley to platform)

    def _energy_gradient(self, point: np.ndarray, lengths_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        offsets = point - self._pulleys_m  # (n, 3), pointing from pulley to platform
        distances = np.sqrt(np.einsum("ij,ij->i", offsets, offsets))
        stretch = np.maximum(distances - lengths_m, 0.0)
        units = offsets / distances[:, None]
        gradient = self.stiffness_npm * (stretch @ units)
        gradient[2] += self._weight_n + self.payload_n
        # Hessian of the taut springs: k (u u^T (1 - s/d) + s/d I) summed over the pairs (slack ones are 0).
        ratio = stretch / distances
        taut = (stretch > 0.0).astype(float)
        hessian = self.stiffness_npm * ((units * (taut - ratio)[:, None]).T @ units + float(ratio.sum()) * _EYE)
        return gradient, hessian

    def _initial_guess(self, lengths_m: np.ndarray) -> np.ndarray:
        if self._position_m is not None and self._lengths_m is not None:
            # Warm start moved to first order: each taut pair's distance changes by its length change (a
            # step that left a pair slack at the old pose would make Newton wander on the others). Not
            # for jumps (a stall, a fault) where the pairs that stay taut are anyone's guess.
            change_m = lengths_m[self._taut_pairs] - self._lengths_m[self._taut_pairs]
            if len(self._taut_pairs) < 3 or float(np.max(np.abs(change_m))) > _MAX_PREDICTED_CHANGE_M:
                return self._position_m
            if len(self._taut_pairs) == 3:
                return self._position_m + np.linalg.solve(self._taut_units, change_m)
            return self._position_m + np.linalg.lstsq(self._taut_units, change_m, rcond=None)[0]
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
            step = np.linalg.solve(hessian + _REGULARISATION_NPM * _EYE, gradient)
            norm = math.sqrt(float(step @ step))
            if norm > _MAX_STEP_M:
                step *= _MAX_STEP_M / norm
            point = point - step
            if norm < _TOLERANCE_M:
                break
        offsets = point - self._pulleys_m
        distances = np.sqrt(np.einsum("ij,ij->i", offsets, offsets))
        pair_tension = self.stiffness_npm * np.maximum(distances - lengths, 0.0)
        slack = pair_tension <= 0.0
        self._position_m, self._lengths_m = point, lengths.copy()
        self._taut_pairs = np.flatnonzero(~slack)
        self._taut_units = offsets[self._taut_pairs] / distances[self._taut_pairs, None]
        return PlantState(point.copy(), pair_tension, slack)

    def cable_tensions_n(self, state: PlantState) -> np.ndarray:
        """Per-cable tensions (n, 2) at a settled state, from the moment balance of statics."""
        return cable_tensions(self.robot, state.position_m).tension_n[0]

    def lengths_for(self, position_m: np.ndarray) -> np.ndarray:
        """The free lengths (n,) that hold the platform at ``position_m`` including elastic stretch."""
        nominal = inverse_kinematics(self.robot, position_m)[0]
        pair_tension = cable_tensions(self.robot, position_m).pair_tension_n[0]
        return nominal - np.maximum(pair_tension, 0.0) / self.stiffness_npm
