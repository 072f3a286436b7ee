"""What a deployment plan tells the crew: placement tolerances (sensitivity), the JSON payload and the text.

Sensitivity answers "which tolerances matter": each truck in turn parks ``offset`` metres off its
planned spot (in eight compass directions; the worst one is reported), or its pole ends ``drop``
metres lower than planned (each pole alone, then all together). Each case is judged on the search
area itself (not the safety buffer), with the plan's tension margin and wrenches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from coordinator.deployment.coverage import (
    Coverage,
    DeploymentPlan,
    Placement,
    Samples,
    crossbar_bearing_deg,
    evaluate_coverage,
    parking_clearance_m,
    place_robot,
)
from coordinator.model.polygons import angular_order_m, polygon_area_m2, polygon_centroid_m, polygon_perimeter_m

DEFAULT_OFFSETS_M = (1.0, 2.0)
DEFAULT_POLE_DROPS_M = (0.5, 1.0)
COMPASS_POINTS = ("north", "north-east", "east", "south-east", "south", "south-west", "west", "north-west")


@dataclass(frozen=True)
class SensitivityCase:
    """Coverage of the search area when the trucks or poles end up off plan."""

    what: str  # e.g. "t1 parked 2 m off", "all poles 1 m low"
    truck: str | None  # None: every truck
    offset_m: float
    pole_drop_m: float
    fraction: float  # covered fraction in the worst direction (offsets) or the one case (drops)
    lost_fraction: float  # the plan's covered fraction less ``fraction``
    worst_bearing_deg: float | None  # compass direction of the worst offset


def compass_point(bearing_deg: float) -> str:
    """The nearest of eight compass points of a bearing (degrees clockwise from north)."""
    return COMPASS_POINTS[round((bearing_deg % 360.0) / 45.0) % 8]


def _fraction(plan: DeploymentPlan, trucks_m: np.ndarray, heights_m: np.ndarray, samples: Samples) -> float:
    request = plan.request
    robot = place_robot(request.template, trucks_m, heights_m, request.crossbar_length_m)
    return evaluate_coverage(request, robot, samples).fraction


def sensitivity(
    plan: DeploymentPlan,
    offsets_m: tuple[float, ...] = DEFAULT_OFFSETS_M,
    pole_drops_m: tuple[float, ...] = DEFAULT_POLE_DROPS_M,
    directions: int = 8,
) -> list[SensitivityCase]:
    """Coverage lost by parking errors (each truck, each offset, worst of ``directions``) and low poles."""
    request = plan.request
    samples = Samples.of(request, request.check_samples)
    trucks = plan.placement.trucks_m
    names = [pair.truck for pair in request.template.pairs]
    heights = np.full(len(trucks), request.pole_height_m)
    planned = _fraction(plan, trucks, heights, samples)
    bearings = np.arange(directions) * 360.0 / directions
    cases = []
    for index, name in enumerate(names):
        for offset in offsets_m:
            results = []
            for bearing in bearings:
                moved = trucks.copy()
                moved[index] += offset * np.array([math.sin(math.radians(bearing)), math.cos(math.radians(bearing))])
                results.append(_fraction(plan, moved, heights, samples))
            worst = int(np.argmin(results))
            cases.append(SensitivityCase(f"{name} parked {offset:g} m off", name, offset, 0.0, results[worst],
                                         planned - results[worst], float(bearings[worst])))
    for drop in pole_drops_m:
        for index, name in [*enumerate(names), (None, None)]:
            lowered = heights.copy()
            if index is None:
                lowered -= drop
            else:
                lowered[index] -= drop
            fraction = _fraction(plan, trucks, lowered, samples)
            label = f"all poles {drop:g} m low" if name is None else f"{name} pole {drop:g} m low"
            cases.append(SensitivityCase(label, name, 0.0, drop, fraction, planned - fraction, None))
    return cases


def left_out_statement(plan: DeploymentPlan) -> str | None:
    """A sentence on what the plan leaves uncovered and which limits cause it (None when all is covered)."""
    coverage = plan.coverage
    request = plan.request
    if coverage.covered_with_margin:
        return None
    if len(coverage.uncovered_m) == 0:
        return (f"the whole search area is covered, but not the {request.margin_m:g} m safety margin around it "
                f"(worst margin {coverage.worst_margin:+.3f})")
    centre = polygon_centroid_m(request.area_m)
    offsets = coverage.uncovered_m - centre
    mean = offsets.mean(axis=0)
    far = float(np.max(np.linalg.norm(offsets, axis=1)))
    where = "spread over the area"
    if np.linalg.norm(mean) > 0.1 * far:
        where = f"mostly to the {compass_point(math.degrees(math.atan2(mean[0], mean[1])))} of the area's centre"
    limits = ", ".join(f"{name}: {count}" for name, count in sorted(coverage.limit_counts.items(),
                                                                    key=lambda item: -item[1]))
    return (f"{100 * (1 - coverage.fraction):.1f} % of the search area (about {coverage.uncovered_area_m2:.0f} m^2) "
            f"is not covered, {where} (up to {far:.1f} m from it); limiting: {limits}")


def _coverage_payload(coverage: Coverage) -> dict[str, Any]:
    return {
        "fraction": coverage.fraction,
        "covered_with_margin": coverage.covered_with_margin,
        "worst_margin": coverage.worst_margin,
        "uncovered_area_m2": coverage.uncovered_area_m2,
        "limits": coverage.limit_counts,
        "max_length_m": None if math.isnan(coverage.max_length_m) else coverage.max_length_m,
        "max_tension_n": None if math.isnan(coverage.max_tension_n) else coverage.max_tension_n,
    }


def _trucks_payload(placement: Placement, pole_height_m: float) -> list[dict[str, Any]]:
    return [
        {
            "truck": pair.truck,
            "winch": pair.winch,
            "pole_base_m": [float(truck[0]), float(truck[1]), 0.0],
            "pole_top_m": [float(truck[0]), float(truck[1]), pole_height_m],
            "crossbar_bearing_deg": crossbar_bearing_deg(pair),
            "pulleys_m": pair.pulleys_m.tolist(),
        }
        for pair, truck in zip(placement.robot.pairs, placement.trucks_m, strict=True)
    ]


def _triangle_payload(trucks_m: np.ndarray) -> dict[str, float]:
    return {"perimeter_m": polygon_perimeter_m(trucks_m), "area_m2": polygon_area_m2(angular_order_m(trucks_m))}


def plan_payload(plan: DeploymentPlan, cases: list[SensitivityCase]) -> dict[str, Any]:
    """The plan as JSON-able data (the `rdcr plan-deployment --json` report)."""
    request = plan.request
    payload: dict[str, Any] = {
        "status": "covered" if plan.covered else "partial",
        "template": request.template.name,
        "robot": plan.placement.robot.name,
        "model_hash": plan.placement.robot.model_hash(),
        "working_height_m": request.working_height_m,
        "pole_height_m": request.pole_height_m,
        "crossbar_length_m": request.crossbar_length_m,
        "margin_m": request.margin_m,
        "tension_margin_n": request.tension_margin_n,
        "clearance_m": request.clearance_m,
        "workspace": "static-equilibrium" if request.equilibrium_only else "wrench-feasible",
        "no_park_zones": [zone.name for zone in request.no_park],
        "search_area_m2": polygon_area_m2(request.area_m),
        "trucks": _trucks_payload(plan.placement, request.pole_height_m),
        "truck_polygon": _triangle_payload(plan.placement.trucks_m),
        "coverage": _coverage_payload(plan.coverage),
        "left_out": left_out_statement(plan),
        "rule_of_thumb": None,
        "sensitivity": [
            {
                "case": case.what,
                "truck": case.truck,
                "offset_m": case.offset_m,
                "pole_drop_m": case.pole_drop_m,
                "fraction": case.fraction,
                "lost_fraction": case.lost_fraction,
                "worst_bearing_deg": case.worst_bearing_deg,
            }
            for case in cases
        ],
        "evaluations": plan.evaluations,
        "elapsed_s": plan.elapsed_s,
    }
    if plan.rule_of_thumb is not None and plan.rule_of_thumb_coverage is not None:
        rule = _triangle_payload(plan.rule_of_thumb.trucks_m)
        payload["rule_of_thumb"] = {
            "trucks_m": plan.rule_of_thumb.trucks_m.tolist(),
            **rule,
            "coverage": _coverage_payload(plan.rule_of_thumb_coverage),
            "parks_legally": parking_clearance_m(request, plan.rule_of_thumb.trucks_m) >= 0,
            "plan_perimeter_ratio": payload["truck_polygon"]["perimeter_m"] / rule["perimeter_m"],
        }
    return payload


def plan_text(payload: dict[str, Any]) -> str:
    """The report for a person, from the payload."""
    coverage = payload["coverage"]
    lines = [
        f"Deployment plan ({payload['status']}): {len(payload['trucks'])} trucks, "
        f"poles {payload['pole_height_m']:g} m, crossbars {payload['crossbar_length_m']:g} m, "
        f"working height {payload['working_height_m']:g} m",
        f"  {payload['workspace']} workspace; search area {payload['search_area_m2']:.0f} m^2, "
        f"safety margin {payload['margin_m']:g} m, "
        f"tension margin {payload['tension_margin_n']:g} N, truck clearance {payload['clearance_m']:g} m",
    ]
    for truck in payload["trucks"]:
        x, y, _ = truck["pole_base_m"]
        lines.append(f"  {truck['truck']}: park the pole base at x {x:8.2f} m, y {y:8.2f} m; crossbar bearing "
                     f"{truck['crossbar_bearing_deg']:6.1f} deg (pulley 1 -> 2)")
    polygon = payload["truck_polygon"]
    lines.append(f"  truck polygon: perimeter {polygon['perimeter_m']:.1f} m, area {polygon['area_m2']:.0f} m^2")
    max_length = coverage["max_length_m"]
    max_tension = coverage["max_tension_n"]
    lines.append(
        f"  coverage: {100 * coverage['fraction']:.1f} % of the area"
        + (", with the margin" if coverage["covered_with_margin"] else "")
        + ("" if max_length is None else f"; longest pair {max_length:.1f} m, highest tension {max_tension:.0f} N")
    )
    if payload["left_out"]:
        lines.append(f"  LEFT OUT: {payload['left_out']}")
    rule = payload["rule_of_thumb"]
    if rule is not None:
        lines.append(
            f"  paper's rule of thumb (midpoint triangle holds the area): perimeter {rule['perimeter_m']:.1f} m, "
            f"covers {100 * rule['coverage']['fraction']:.1f} %"
            + (" with the margin" if rule["coverage"]["covered_with_margin"] else "")
            + ("" if rule["parks_legally"] else " but parks a truck too close to the area or in a no-park zone")
            + f"; the plan's perimeter is {100 * rule['plan_perimeter_ratio']:.0f} % of it"
        )
    if payload["sensitivity"]:
        lines.append("  tolerances (coverage of the area when off plan; worst direction):")
        for case in payload["sensitivity"]:
            bearing = case["worst_bearing_deg"]
            direction = "" if bearing is None or case["lost_fraction"] <= 0 else f" (worst: {compass_point(bearing)})"
            lines.append(f"    {case['case']:<24} {100 * case['fraction']:5.1f} %  "
                         f"lost {100 * case['lost_fraction']:4.1f} %{direction}")
    lines.append(f"  planned in {payload['elapsed_s']:.1f} s ({payload['evaluations']} placements evaluated)")
    return "\n".join(lines)
