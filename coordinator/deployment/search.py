"""Deployment planning, the search: truck positions and crossbar headings whose workspace covers the area.

Truck i stands on a ray from the search area's centroid, near the direction its pair's attachment
side faces (the side faces its truck)::

    truck_i = centroid + r_i (cos(phi_i + delta_i), sin(phi_i + delta_i))

Seeds (the paper's rule of thumb turned around, turned as a whole, fitted to the area's shape, and
trucks on their rays) are repaired out of no-park zones, scaled to the smallest covering size, and
the best are improved by COBYLA: the smallest truck-polygon perimeter subject to coverage (the
smallest limit margin over the samples >= 0) and parking clearance; a bisection on the fine samples
makes the answer cover exactly. When nothing covers, COBYLA maximises a smoothed covered fraction
instead, and the plan says what is left out (docs/deployment.md).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from scipy.optimize import NonlinearConstraint, minimize, minimize_scalar

from coordinator.deployment.coverage import (
    LENGTH_MARGIN_SCALE_M,
    DeploymentPlan,
    DeploymentRequest,
    Placement,
    Samples,
    evaluate_coverage,
    facing_angles_rad,
    parking_clearance_m,
    place_robot,
    planned_robot,
    point_margin,
    truck_clearances_m,
)
from coordinator.errors import Refusal
from coordinator.model.polygons import polygon_centroid_m, polygon_perimeter_m
from coordinator.model.robot import Robot

# How far a truck may turn off its pair's facing direction.
MAX_TURN_RAD = math.radians(50.0)
# Seeds on the facing rays: (factor on the least clear radius, turn in degrees); local searches run.
SEED_RAYS = ((1.0, 0.0), (1.3, 0.0), (1.7, 0.0), (1.3, 25.0), (1.3, -25.0))
LOCAL_SEARCHES = 3
# The rule of thumb's triangle turned as a whole by these angles gives more seeds (0: the paper's rule).
SEED_TURNS_DEG = (0.0, -30.0, -15.0, 15.0, 30.0)
# Scales searched when tightening a placement (its polygon about its mean).
TIGHTEN_SCALE_RANGE = (0.4, 3.0)
# The local search's first step, as a fraction of the area's reach.
LOCAL_STEP_FRACTION = 0.05
# Steps in which a seed's truck is moved out of a no-park zone.
REPAIR_STEP_M = 1.0
REPAIR_STEP_DEG = 2.0
# The partial-coverage search: scales tried for its start, and the margin over which a point counts half.
PARTIAL_START_SCALES = (0.4, 0.55, 0.7, 0.85, 1.0)
PARTIAL_SMOOTHING = 0.02

# ----------------------------------------------------------------------------------------- rule of thumb


def midpoint_triangle_trucks_m(request: DeploymentRequest, normal_angles_rad: np.ndarray) -> np.ndarray | None:
    """The 3 trucks whose midpoint triangle is the smallest holding the buffered area, with given side normals.

    The midpoint triangle's side facing truck i is parallel to the truck triangle's side opposite i;
    with outward normal n_i, pushing each side to the buffered area's extreme along n_i gives the
    smallest such triangle, and the trucks are its vertices mirrored through its centroid at twice
    the distance. None when the normals do not close a triangle around the area.
    """
    normals = np.column_stack([np.cos(normal_angles_rad), np.sin(normal_angles_rad)])
    support = np.max(request.area_m @ normals.T, axis=0) + request.margin_m  # (3,)
    vertices = []
    for i in range(3):
        j, k = [m for m in range(3) if m != i]
        matrix = np.array([normals[j], normals[k]])
        if abs(np.linalg.det(matrix)) < 1e-9:
            return None
        vertex = np.linalg.solve(matrix, support[[j, k]])
        if normals[i] @ vertex >= support[i]:  # the opposite vertex must lie inside side i
            return None
        vertices.append(vertex)
    midpoint_triangle = np.array(vertices)  # vertex i is opposite the side facing truck i
    centroid = midpoint_triangle.mean(axis=0)
    return centroid - 2.0 * (midpoint_triangle - centroid)


def rule_of_thumb_trucks_m(request: DeploymentRequest) -> np.ndarray | None:
    """The paper's rule of thumb turned around: the trucks on their pairs' facing directions whose
    midpoint triangle (the rule's workspace) just holds the buffered area. Only for 3 trucks (else None).
    """
    if request.pair_count != 3:
        return None
    return midpoint_triangle_trucks_m(request, facing_angles_rad(request.template))


def fitted_rule_of_thumb_trucks_m(request: DeploymentRequest) -> np.ndarray | None:
    """The rule of thumb with each side's normal turned (up to MAX_TURN_RAD) to the smallest truck perimeter.

    A cheap, physics-free seed that fits the triangle to elongated areas. Only for 3 trucks.
    """
    if request.pair_count != 3:
        return None
    facing = facing_angles_rad(request.template)

    def perimeter(turn: np.ndarray) -> float:
        trucks = midpoint_triangle_trucks_m(request, facing + np.clip(turn, -MAX_TURN_RAD, MAX_TURN_RAD))
        return math.inf if trucks is None else polygon_perimeter_m(trucks)

    result = minimize(perimeter, np.zeros(3), method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-3})
    return midpoint_triangle_trucks_m(request, facing + np.clip(result.x, -MAX_TURN_RAD, MAX_TURN_RAD))


# ----------------------------------------------------------------------------------------- planning


class _Evaluator:
    """Maps optimiser parameters (radius and turn of each truck on its ray) to placements; counts evaluations."""

    def __init__(self, request: DeploymentRequest) -> None:
        self.request = request
        self.count = 0
        self.centre = polygon_centroid_m(request.area_m)
        self.angles = facing_angles_rad(request.template)
        self.reach_m = float(np.max(np.linalg.norm(request.area_m - self.centre, axis=1))) + request.margin_m

    def bounds(self) -> list[tuple[float, float]]:
        n = self.request.pair_count
        lengths = [p.max_length_m for p in self.request.template.pairs if p.max_length_m is not None]
        far = min(lengths) + self.reach_m if lengths else 6.0 * self.reach_m
        radius = (0.3 * self.reach_m, max(far, 1.5 * self.reach_m + self.request.clearance_m))
        return [radius] * n + [(-MAX_TURN_RAD, MAX_TURN_RAD)] * n

    def trucks(self, x: np.ndarray) -> np.ndarray:
        n = self.request.pair_count
        angle = self.angles + x[n:]
        return self.centre + x[:n, None] * np.column_stack([np.cos(angle), np.sin(angle)])

    def parameters(self, trucks_m: np.ndarray) -> np.ndarray:
        offset = np.asarray(trucks_m, dtype=float) - self.centre
        turn = (np.arctan2(offset[:, 1], offset[:, 0]) - self.angles + math.pi) % (2 * math.pi) - math.pi
        return np.concatenate([np.linalg.norm(offset, axis=1), turn])

    def robot(self, trucks_m: np.ndarray) -> Robot:
        self.count += 1
        return place_robot(self.request.template, trucks_m, self.request.pole_height_m, self.request.crossbar_length_m)

    def margins(self, trucks_m: np.ndarray, points_m: np.ndarray) -> np.ndarray:
        return point_margin(self.request, self.robot(trucks_m), points_m)

    def feasible(self, trucks_m: np.ndarray, samples: Samples) -> bool:
        return (parking_clearance_m(self.request, trucks_m) >= 0
                and float(self.margins(trucks_m, samples.check_m).min()) >= 0)

    def local_search(self, objective: Callable[[np.ndarray], float], start_m: np.ndarray,
                     constraint: Callable[[np.ndarray], np.ndarray] | None, max_iterations: int) -> np.ndarray:
        """COBYLA over the trucks' radii and turns from ``start_m``; functions take truck positions (n, 2).

        The turns are searched as metres of arc at the area's reach, so one step moves a truck about
        as far along its ray as across it. Returns the trucks found (check the constraint yourself).
        """
        n = self.request.pair_count
        scale = np.concatenate([np.ones(n), np.full(n, 1.0 / self.reach_m)])
        bounds = np.array(self.bounds()) / scale[:, None]
        start = np.clip(self.parameters(start_m) / scale, bounds[:, 0], bounds[:, 1])
        constraints = () if constraint is None else NonlinearConstraint(
            lambda y: constraint(self.trucks(y * scale)), 0.0, np.inf)
        result = minimize(lambda y: objective(self.trucks(y * scale)), start, method="COBYLA", bounds=bounds,
                          constraints=constraints,
                          options={"maxiter": max_iterations, "rhobeg": LOCAL_STEP_FRACTION * self.reach_m,
                                   "tol": 1e-3})
        return self.trucks(result.x * scale)

    def seeds(self) -> list[np.ndarray]:
        """Starting placements: for 3 trucks the rule of thumb fitted to the area, and turned as a whole;
        then trucks on their rays (straight or turned) at 1 to 1.7 times the least clear radius.
        """
        seeds = [fitted_rule_of_thumb_trucks_m(self.request)]
        if self.request.pair_count == 3:
            seeds += [midpoint_triangle_trucks_m(self.request, self.angles + math.radians(turn))
                      for turn in SEED_TURNS_DEG]
        seeds = [trucks for trucks in seeds if trucks is not None]
        n = self.request.pair_count
        for factor, turn_deg in SEED_RAYS:
            angle = self.angles + math.radians(turn_deg)
            normals = np.column_stack([np.cos(angle), np.sin(angle)])
            support = np.max((self.request.area_m - self.centre) @ normals.T, axis=0)
            radius = factor * (support + self.request.margin_m + self.request.clearance_m)
            seeds.append(self.trucks(np.concatenate([radius, np.full(n, math.radians(turn_deg))])))
        return [seed for k, seed in enumerate(seeds) if not any(np.allclose(seed, other) for other in seeds[:k])]


def _scaled(trucks_m: np.ndarray, factor: float) -> np.ndarray:
    """The truck polygon scaled about its mean."""
    centre = trucks_m.mean(axis=0)
    return centre + factor * (trucks_m - centre)


def _worst_margin(evaluator: _Evaluator, trucks_m: np.ndarray, samples: Samples) -> float:
    """The placement's smallest margin: parking clearance (m) or coverage (normalised, in LENGTH_MARGIN_SCALE_M)."""
    return min(parking_clearance_m(evaluator.request, trucks_m),
               LENGTH_MARGIN_SCALE_M * float(evaluator.margins(trucks_m, samples.check_m).min()))


def _roomiest_scale(evaluator: _Evaluator, trucks_m: np.ndarray, samples: Samples) -> tuple[float, float]:
    """The scale of the truck polygon (about its mean) with the largest worst margin, and that margin.

    Scaling up tightens slack cables and moves trucks off the area but lengthens and loads the
    cables, so the worst margin is unimodal in the scale: Brent's method finds its peak.
    """
    best = minimize_scalar(lambda factor: -_worst_margin(evaluator, _scaled(trucks_m, factor), samples),
                           bounds=TIGHTEN_SCALE_RANGE, method="bounded", options={"xatol": 1e-3})
    return float(best.x), -float(best.fun)


def _tighten(evaluator: _Evaluator, trucks_m: np.ndarray, samples: Samples,
             roomiest: tuple[float, float] | None = None, steps: int = 10) -> np.ndarray | None:
    """The truck polygon scaled to the smallest scale that covers (None if none does): bisection below
    the roomiest scale (``_roomiest_scale``, computed unless given)."""
    high, room = roomiest or _roomiest_scale(evaluator, trucks_m, samples)
    if room < 0:
        return None
    low = TIGHTEN_SCALE_RANGE[0]
    if _worst_margin(evaluator, _scaled(trucks_m, low), samples) >= 0:
        return _scaled(trucks_m, low)
    for _ in range(steps):
        middle = 0.5 * (low + high)
        if _worst_margin(evaluator, _scaled(trucks_m, middle), samples) >= 0:
            high = middle
        else:
            low = middle
    return _scaled(trucks_m, high)


def _shrink_locally(evaluator: _Evaluator, trucks_m: np.ndarray, samples: Samples) -> np.ndarray:
    """From a placement: towards the smallest perimeter with coverage and parking clearance."""

    def constraint(trucks: np.ndarray) -> np.ndarray:
        # One constraint per truck and per sample: each is smooth where a min over all would have kinks.
        return np.concatenate([truck_clearances_m(evaluator.request, trucks),
                               LENGTH_MARGIN_SCALE_M * evaluator.margins(trucks, samples.check_m)])

    return evaluator.local_search(polygon_perimeter_m, trucks_m, constraint, max_iterations=400)


def _best_partial(evaluator: _Evaluator, seeds: list[np.ndarray], samples: Samples) -> np.ndarray:
    """The placement with the largest covered fraction that parks every truck legally."""
    request = evaluator.request

    def fraction(trucks_m: np.ndarray) -> float:
        if parking_clearance_m(request, trucks_m) < 0:
            return -1.0
        return float(np.mean(evaluator.margins(trucks_m, samples.area_m) >= 0))

    def smooth_fraction(trucks_m: np.ndarray) -> float:
        margin = evaluator.margins(trucks_m, samples.area_m)
        return -float(np.mean(0.5 * (1.0 + np.tanh(margin / PARTIAL_SMOOTHING))))

    def parking(trucks_m: np.ndarray) -> np.ndarray:
        return np.array([parking_clearance_m(request, trucks_m)])

    scored = [(fraction(candidate), polygon_perimeter_m(candidate), candidate) for seed in seeds
              for candidate in (_scaled(seed, factor) for factor in PARTIAL_START_SCALES)]
    scored.sort(key=lambda entry: (-entry[0], entry[1]))  # the most covered, then the smallest
    best_fraction, _, best = scored[0]
    for _, _, start in scored[:LOCAL_SEARCHES]:
        candidate = evaluator.local_search(smooth_fraction, start, parking, max_iterations=300)
        if fraction(candidate) > best_fraction:
            best, best_fraction = candidate, fraction(candidate)
    return best


def _legal_seeds(evaluator: _Evaluator, seeds: list[np.ndarray]) -> list[np.ndarray]:
    """The seeds that park legally, and for each other seed its repairs: every illegal truck moved out
    along its ray, or turned either way, in small steps until it is clear. Refusal if none can park."""
    request = evaluator.request
    n = request.pair_count
    out = np.r_[np.ones(n), np.zeros(n)] * REPAIR_STEP_M
    turn = np.r_[np.zeros(n), np.ones(n)] * math.radians(REPAIR_STEP_DEG)
    low, high = np.array(evaluator.bounds()).T
    legal = []
    for seed in seeds:
        illegal = truck_clearances_m(request, seed) < 0
        if not illegal.any():
            legal.append(seed)
            continue
        for step in (out, turn, -turn):
            x = evaluator.parameters(seed)
            moving = np.r_[illegal, illegal]
            while np.any(truck_clearances_m(request, evaluator.trucks(x))[illegal] < 0):
                x = np.where(moving, x + step, x)
                if np.any(x < low) or np.any(x > high):
                    break
            else:
                if parking_clearance_m(request, evaluator.trucks(x)) >= 0:
                    legal.append(evaluator.trucks(x))
    if not legal:
        raise Refusal(
            f"{request.source}: found no parking spot for every truck outside the search area and the "
            f"no-park zones with {request.clearance_m:g} m clearance (within "
            f"{math.degrees(MAX_TURN_RAD):.0f} deg of the direction its pair faces)"
        )
    return legal


def plan_deployment(request: DeploymentRequest, name: str | None = None) -> DeploymentPlan:
    """Plan truck positions and crossbar headings for the request (see the module docstring)."""
    started = time.perf_counter()
    evaluator = _Evaluator(request)
    coarse = Samples.of(request, request.optimiser_samples)
    fine = Samples.of(request, request.check_samples)
    seeds = _legal_seeds(evaluator, evaluator.seeds())
    # Rank the seeds: covering ones by their tightened perimeter first, then the others by their margin.
    # A local search starts from a covering seed at its roomiest scale, away from the constraints' kinks.
    ranked = []
    for seed in seeds:
        factor, room = roomiest = _roomiest_scale(evaluator, seed, coarse)
        roomy = _scaled(seed, factor)
        tight = _tighten(evaluator, seed, coarse, roomiest)
        ranked.append(((0, polygon_perimeter_m(tight)), roomy) if tight is not None else ((1, -room), roomy))
    ranked.sort(key=lambda entry: entry[0])
    best: np.ndarray | None = None
    near_misses = []
    for _, origin in ranked[:LOCAL_SEARCHES]:
        # The local search may end a hair outside its constraints: tightening on the fine samples settles it.
        for option in (_shrink_locally(evaluator, origin, coarse), origin):
            candidate = _tighten(evaluator, option, fine)
            if candidate is None:
                near_misses.append(option)
            elif best is None or polygon_perimeter_m(candidate) < polygon_perimeter_m(best):
                best = candidate
    if best is None and near_misses:
        # Covering on the coarse samples but not on the fine ones (e.g. at the cable-length limit): search
        # once more on the fine samples.
        best = _tighten(evaluator, _shrink_locally(evaluator, near_misses[0], fine), fine)
    trucks = best if best is not None else _best_partial(evaluator, seeds, coarse)
    robot = planned_robot(request.template, trucks, request.pole_height_m, request.crossbar_length_m,
                          name or f"{request.template.name}-planned")
    coverage = evaluate_coverage(request, robot, fine)
    rule_trucks = rule_of_thumb_trucks_m(request)
    rule_placement = rule_coverage = None
    if rule_trucks is not None:
        rule_robot = evaluator.robot(rule_trucks)
        rule_placement = Placement(rule_trucks, rule_robot)
        rule_coverage = evaluate_coverage(request, rule_robot, fine)
    return DeploymentPlan(request, Placement(trucks, robot), coverage, rule_placement, rule_coverage,
                          evaluator.count, time.perf_counter() - started)
