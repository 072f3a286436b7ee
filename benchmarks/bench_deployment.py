"""Deployment planner: time, truck perimeter and coverage per site, against the paper's rule of thumb and
against a brute-force global search run in the same process.

Cases: the paper's symmetric case (search area = the rule of thumb's triangle of the 50 m truck triangle)
without and with a 1 m margin, the shipped site files (paper, elongated, too large) and the paper case
with a no-park zone over truck t3's natural spot; and four trucks (examples/square-4pair.toml, 8 cables:
statically redundant) around a 20 m and a 30 m square. The 3-truck baseline is scipy's differential
evolution over free truck positions with the same constraints (coverage on the same samples, parking
clearance), seeded, without the planner's seeds: the ratio says how much faster the planner is, the note
how their perimeters compare. The 4-truck baseline is the same planner with the tensions of
``statics.cable_tensions`` (one linear program per sample the closed form cannot hold), the path before
the batched max-min margin: the ratio is the speed-up, the note whether the plans agree.

    python -m benchmarks.bench_deployment [--no-baseline]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from unittest import mock

import numpy as np
from scipy.optimize import NonlinearConstraint, differential_evolution

from benchmarks.common import Row, format_table, write_results
from coordinator.deployment import coverage as deployment
from coordinator.deployment.coverage import (
    DeploymentRequest,
    NoParkZone,
    Samples,
    parking_clearance_m,
    place_robot,
    point_margin,
)
from coordinator.deployment.search import plan_deployment
from coordinator.model.polygons import polygon_centroid_m, polygon_perimeter_m
from coordinator.model.robot import Robot, load_robot
from coordinator.model.site import load_site
from coordinator.model.statics import Wrench, cable_tensions

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
GOAL_RATIO = 5.0
BASELINE_CASES = ("paper, 1 m margin", "paper, no-park zone")
LINEAR_PROGRAM_CASES = ("4 trucks, 20 m square",)


def _request(area_m: np.ndarray, template: Robot, **options: object) -> DeploymentRequest:
    return DeploymentRequest(area_m=area_m, template=template, working_height_m=5.0, pole_height_m=10.0,
                             crossbar_length_m=2.0, **options)


def _square_m(side_m: float) -> np.ndarray:
    return 0.5 * side_m * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def cases(template: Robot, four_pair_template: Robot) -> dict[str, DeploymentRequest]:
    """The benchmark's planning requests by name."""
    trucks = template.pulleys_m.mean(axis=1)[:, :2]
    rule_triangle = (trucks + np.roll(trucks, -1, axis=0)) / 2
    crater = NoParkZone("crater", 1.05 * trucks[2] + np.array([[-6.0, -4.0], [6.0, -4.0], [6.0, 8.0], [-6.0, 8.0]]))
    return {
        "paper, no margin": _request(rule_triangle, template, margin_m=0.0),
        "paper, 1 m margin": _request(rule_triangle, template, margin_m=1.0),
        "paper, no-park zone": _request(rule_triangle, template, margin_m=0.5, no_park=(crater,)),
        "site-paper.toml": _request(load_site(EXAMPLES / "site-paper.toml").search_area_m, template),
        "site-elongated.toml": _request(load_site(EXAMPLES / "site-elongated.toml").search_area_m, template),
        "site-too-large.toml": _request(load_site(EXAMPLES / "site-too-large.toml").search_area_m, template),
        "4 trucks, 20 m square": _request(_square_m(20.0), four_pair_template),
        "4 trucks, 30 m square": _request(_square_m(30.0), four_pair_template),
    }


def _linear_program_tensions_n(robot: Robot, points_m: np.ndarray, wrench: Wrench | None,
                               bounds_n: np.ndarray) -> np.ndarray:
    """The 4-truck baseline's tensions: statics' own, a linear program per sample the closed form cannot hold."""
    return cable_tensions(robot, points_m, wrench, bounds_n).tension_n


def linear_program_plan(request: DeploymentRequest) -> tuple[float, float, float]:
    """The 4-truck baseline: (time s, perimeter m, covered fraction) of the planner on statics' tensions."""
    with mock.patch.object(deployment, "placement_tensions_n", _linear_program_tensions_n):
        started = time.perf_counter()
        plan = plan_deployment(request)
        return time.perf_counter() - started, plan.placement.perimeter_m, plan.coverage.fraction


def global_search(request: DeploymentRequest) -> tuple[float, bool]:
    """The baseline: differential evolution over free truck positions; (perimeter, covers)."""
    samples = Samples.of(request, request.optimiser_samples)
    centre = polygon_centroid_m(request.area_m)
    reach = float(np.max(np.linalg.norm(request.area_m - centre, axis=1)))
    box = 4.0 * reach + request.clearance_m
    n = request.pair_count
    bounds = [(centre[k % 2] - box, centre[k % 2] + box) for k in range(2 * n)]

    def trucks(x: np.ndarray) -> np.ndarray:
        return x.reshape(n, 2)

    def constraint(x: np.ndarray) -> np.ndarray:
        robot = place_robot(request.template, trucks(x), request.pole_height_m, request.crossbar_length_m)
        return np.array([parking_clearance_m(request, trucks(x)),
                         float(point_margin(request, robot, samples.check_m).min())])

    result = differential_evolution(lambda x: polygon_perimeter_m(trucks(x)), bounds,
                                    constraints=NonlinearConstraint(constraint, 0.0, np.inf), seed=1, popsize=12,
                                    maxiter=100, tol=1e-4, polish=False, init="sobol")
    return float(result.fun), bool(np.all(constraint(result.x) >= 0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the (slow) baselines: global search, 4-truck plan with a linear program per sample")
    args = parser.parse_args()
    template = load_robot(EXAMPLES / "paper-triangle.toml")
    rows, details = [], {}
    print(f"{'case':<22} {'time s':>7} {'evals':>6} {'perimeter m':>12} {'rule m':>8} {'covered':>8} "
          f"{'rule covers':>11} {'max length m':>12} {'max tension N':>13}")
    for name, request in cases(template, load_robot(EXAMPLES / "square-4pair.toml")).items():
        started = time.perf_counter()
        plan = plan_deployment(request)
        elapsed = time.perf_counter() - started
        rule = plan.rule_of_thumb
        rule_coverage = plan.rule_of_thumb_coverage
        details[name] = {
            "elapsed_s": elapsed,
            "evaluations": plan.evaluations,
            "perimeter_m": plan.placement.perimeter_m,
            "covered_fraction": plan.coverage.fraction,
            "covered_with_margin": plan.covered,
            "rule_perimeter_m": None if rule is None else rule.perimeter_m,
            "rule_covered_fraction": None if rule_coverage is None else rule_coverage.fraction,
            "trucks_m": plan.placement.trucks_m.tolist(),
        }
        print(f"{name:<22} {elapsed:7.2f} {plan.evaluations:6d} {plan.placement.perimeter_m:12.1f} "
              f"{rule.perimeter_m if rule else float('nan'):8.1f} {100 * plan.coverage.fraction:7.1f}%"
              f"{'*' if plan.covered else ' '} {100 * rule_coverage.fraction if rule_coverage else float('nan'):10.1f}%"
              f" {plan.coverage.max_length_m:12.1f} {plan.coverage.max_tension_n:13.0f}")
        baseline_rate = None
        note = f"perimeter {plan.placement.perimeter_m:.1f} m"
        if name in BASELINE_CASES and not args.no_baseline:
            started = time.perf_counter()
            perimeter, covers = global_search(request)
            baseline_s = time.perf_counter() - started
            baseline_rate = 1.0 / baseline_s
            details[name] |= {"baseline_s": baseline_s, "baseline_perimeter_m": perimeter, "baseline_covers": covers}
            outcome = "covers" if covers else "does not cover"
            note += f"; global search {perimeter:.1f} m ({outcome}) in {baseline_s:.1f} s"
        baseline = "differential evolution"
        if name in LINEAR_PROGRAM_CASES and not args.no_baseline:
            baseline_s, perimeter, fraction = linear_program_plan(request)
            baseline_rate, baseline = 1.0 / baseline_s, "linprog per sample"
            details[name] |= {"baseline_s": baseline_s, "baseline_perimeter_m": perimeter,
                              "baseline_covered_fraction": fraction}
            note += f"; with a linear program per sample {perimeter:.1f} m, {100 * fraction:.1f}% in {baseline_s:.1f} s"
        rows.append(Row(f"plan {name}", "seeded local search", 1.0 / elapsed,
                        baseline=baseline if baseline_rate else "",
                        baseline_rate_per_s=baseline_rate, goal_ratio=GOAL_RATIO if baseline_rate else None,
                        note=note))
    print("(* = covered with the margin)\n")
    print(format_table(rows, unit="plans/s"))  # rates below 1 show as 0: the ratio and the times above count
    print(f"results: {write_results('deployment', rows, extra={'cases': details})}")


if __name__ == "__main__":
    main()
