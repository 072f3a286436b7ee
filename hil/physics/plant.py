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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from coordinator.model.kinematics import ForwardKinematicsError, forward_kinematics, inverse_kinematics
from coordinator.model.robot import GRAVITY_MPS2, Robot
from coordinator.model.statics import cable_tensions

# Axial stiffness of one pair (two cables) over its length, N/m. Stiffer than real fibre rope (about
# 1e5 N/m over 30 m) so the sag from stretch stays under a millimetre: the planner does not yet
# compensate cable elasticity.
DEFAULT_STIFFNESS_NPM = 1.0e7
# A little stiffness everywhere keeps the Newton step finite while fewer than three pairs are taut.
_REGULARISATION_NPM = 1.0
_MAX_STEP_M = 1.0
_NEWTON_ITERATIONS = 50
_TOLERANCE_M = 1e-9
_MAX_PREDICTED_CHANGE_M = 0.05


Vector = tuple[float, float, float]


def _solve3(a: Sequence[Sequence[float]], b: Sequence[float]) -> Vector | None:
    """x with ``a x = b`` for a 3x3 ``a`` by its adjugate; None when ``a`` is singular."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    c00, c01, c02 = a11 * a22 - a12 * a21, a12 * a20 - a10 * a22, a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0:
        return None
    c10, c11, c12 = a02 * a21 - a01 * a22, a00 * a22 - a02 * a20, a01 * a20 - a00 * a21
    c20, c21, c22 = a01 * a12 - a02 * a11, a02 * a10 - a00 * a12, a00 * a11 - a01 * a10
    b0, b1, b2 = b
    return ((c00 * b0 + c10 * b1 + c20 * b2) / det, (c01 * b0 + c11 * b1 + c21 * b2) / det,
            (c02 * b0 + c12 * b1 + c22 * b2) / det)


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
        self._pulley_rows = [tuple(map(float, row)) for row in self._pulleys_m]  # plain floats: 3-vectors
        self._weight_n = robot.platform.mass_kg * GRAVITY_MPS2  # in Python are cheaper than numpy calls
        self.payload_n = 0.0  # a downward load on the control point beside the weight (the tether's tension)
        self._position_m: Vector | None = None
        self._lengths_m: list[float] = []  # of the last settled state ...
        self._taut_pairs: list[int] = []  # ... its taut pairs ...
        self._taut_units: list[Vector] = []  # ... and their directions (pulley to platform)

    def _newton_step(self, point: Vector, lengths_m: list[float]) -> Vector:
        """Newton step of the potential energy (gravity plus the taut springs) at ``point``."""
        k = self.stiffness_npm
        px, py, pz = point
        gx, gy, gz = 0.0, 0.0, self._weight_n + self.payload_n
        h00 = h11 = h22 = _REGULARISATION_NPM
        h01 = h02 = h12 = 0.0
        for (bx, by, bz), length_m in zip(self._pulley_rows, lengths_m, strict=True):
            ox, oy, oz = px - bx, py - by, pz - bz
            distance = math.sqrt(ox * ox + oy * oy + oz * oz)
            stretch = distance - length_m
            if stretch <= 0.0:  # slack: no force, no stiffness
                continue
            ux, uy, uz = ox / distance, oy / distance, oz / distance
            force = k * stretch
            gx, gy, gz = gx + force * ux, gy + force * uy, gz + force * uz
            # Hessian of one spring: k (u u^T (1 - s/d) + s/d I)
            axial, lateral = k * (1.0 - stretch / distance), k * stretch / distance
            h00 += axial * ux * ux + lateral
            h11 += axial * uy * uy + lateral
            h22 += axial * uz * uz + lateral
            h01 += axial * ux * uy
            h02 += axial * ux * uz
            h12 += axial * uy * uz
        step = _solve3(((h00, h01, h02), (h01, h11, h12), (h02, h12, h22)), (gx, gy, gz))
        assert step is not None  # the regularisation keeps the Hessian positive definite
        return step

    def _initial_guess(self, lengths_m: list[float]) -> Vector:
        if self._position_m is not None:
            # Warm start moved to first order: each taut pair's distance changes by its length change (a
            # step that left a pair slack at the old pose would make Newton wander on the others). Not
            # for jumps (a stall, a fault) where the pairs that stay taut are anyone's guess.
            change_m = [lengths_m[i] - self._lengths_m[i] for i in self._taut_pairs]
            if len(change_m) < 3 or max(map(abs, change_m)) > _MAX_PREDICTED_CHANGE_M:
                return self._position_m
            units = self._taut_units
            if len(units) == 3:
                move = _solve3(units, change_m)
            else:  # least squares over more taut pairs: the normal equations
                move = _solve3([[sum(u[r] * u[c] for u in units) for c in range(3)] for r in range(3)],
                               [sum(u[r] * dl for u, dl in zip(units, change_m, strict=True)) for r in range(3)])
            if move is None or max(map(abs, move)) > 10.0 * max(map(abs, change_m)):  # taut pairs (nearly) in a plane
                return self._position_m
            return tuple(p + m for p, m in zip(self._position_m, move, strict=True))
        try:
            guess = forward_kinematics(self.robot, np.asarray(lengths_m), tolerance_m=np.inf).position_m[0]
        except ForwardKinematicsError:  # non-positive lengths: start below the pulleys' centroid
            guess = self._pulleys_m.mean(axis=0) - np.array([0.0, 0.0, min(lengths_m)])
        return tuple(map(float, guess))

    def settle(self, lengths_m: np.ndarray) -> PlantState:
        """Settle the platform for free pair lengths (n,) in metres and return its state."""
        lengths = [float(length) for length in np.asarray(lengths_m, dtype=float)]
        px, py, pz = self._initial_guess(lengths)
        for _ in range(_NEWTON_ITERATIONS):
            sx, sy, sz = self._newton_step((px, py, pz), lengths)
            norm = math.sqrt(sx * sx + sy * sy + sz * sz)
            if norm > _MAX_STEP_M:
                sx, sy, sz = (v * _MAX_STEP_M / norm for v in (sx, sy, sz))
            px, py, pz = px - sx, py - sy, pz - sz
            if norm < _TOLERANCE_M:
                break
        tensions, units = [], []
        for (bx, by, bz), length_m in zip(self._pulley_rows, lengths, strict=True):
            ox, oy, oz = px - bx, py - by, pz - bz
            distance = math.sqrt(ox * ox + oy * oy + oz * oz)
            tensions.append(self.stiffness_npm * max(distance - length_m, 0.0))
            units.append((ox / distance, oy / distance, oz / distance))
        self._position_m, self._lengths_m = (px, py, pz), lengths
        self._taut_pairs = [i for i, tension in enumerate(tensions) if tension > 0.0]
        self._taut_units = [units[i] for i in self._taut_pairs]
        pair_tension = np.array(tensions)
        return PlantState(np.array([px, py, pz]), pair_tension, pair_tension <= 0.0)

    def cable_tensions_n(self, state: PlantState) -> np.ndarray:
        """Per-cable tensions (n, 2) at a settled state, from the moment balance of statics."""
        return cable_tensions(self.robot, state.position_m).tension_n[0]

    def lengths_for(self, position_m: np.ndarray) -> np.ndarray:
        """The free lengths (n,) that hold the platform at ``position_m`` including elastic stretch."""
        nominal = inverse_kinematics(self.robot, position_m)[0]
        pair_tension = cable_tensions(self.robot, position_m).pair_tension_n[0]
        return nominal - np.maximum(pair_tension, 0.0) / self.stiffness_npm
