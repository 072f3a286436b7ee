"""Cable compensation: where the platform really is when the drums pay out the coordinator's lengths.

``python -m benchmarks.bench_cables [--ropes R ...] [--mismatch EA MU ...]``. For each shipped rope, the
platform of the paper's site is commanded to the workspace centre and to three poses 1.5 m inside the
workspace's edge (found along rays from the centre), at rest and along a 1 m/s move through each, with
the drum lengths of the coordinator's cable model (``coordinator.model.catenary``, the robot file's
nominal rope) and, beside them, with the straight chords of inverse kinematics (no compensation). The
truth is the HIL's dynamic plant (``hil.physics.dynamic_plant``: a lumped-mass model, another code) with
a TRUE rope off the nominal one: EA and linear mass scaled by each ``--mismatch`` pair (default the four
corners of EA +-10 %, mass +-5 %). At rest the plant relaxes to its static equilibrium; along the move it
is stepped at 1 kHz with the planned lengths and its P is compared with the planned path sample by sample
(RMS, after the first 0.2 s). Goals with compensation: under 2 mm at rest and under 3 mm RMS along the
move at every pose and mismatch. Not a ratio: these are the product's accuracy goals.

``--sensitivity``: instead, the rest error at each pose with the compensator's rope off the true one by one
property only (EA +-2 % and +-10 %, linear mass +-1 % and +-5 %): how well each must be known (by ground
calibration, ``rdcr calibrate ground --fit-rope``, or measured) for the goal.
"""

from __future__ import annotations

import argparse
import itertools
import math
from dataclasses import dataclass

import numpy as np

from benchmarks.common import write_results
from coordinator.model.catenary import drum_lengths_m
from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.robot import Robot, load_robot, parse_robot, robot_to_dict
from coordinator.model.rope import Rope, shipped_ropes
from coordinator.model.workspace import feasible_points
from coordinator.motion.planner import MotionLimits, PlannerConfig, plan_move
from hil.physics.dynamic_plant import DynamicPlant

GOAL_REST_M = 2e-3
GOAL_MOVE_RMS_M = 3e-3
EDGE_INSET_M = 1.5  # the edge poses: this far inside the workspace's edge (the issue: within 2 m of it)
MOVE_LENGTH_M = 2.0  # each move runs through its pose, this long, towards the centre and back out of it
SETTLE_S = 0.2  # the first samples of a move (the platform's start from rest) are not counted
MOVE_LIMITS = MotionLimits(speed_mps=1.0, accel_mps2=0.5, jerk_mps3=2.0)


@dataclass(frozen=True)
class Case:
    """One rope, one pose, one true rope, both ways of commanding it."""

    rope: str
    pose: str
    position_m: tuple[float, float, float]
    stiffness: float
    linear_mass: float
    rest_error_m: float
    rest_error_straight_m: float
    move_rms_m: float
    move_rms_straight_m: float


def _robot(rope: str) -> Robot:
    data = robot_to_dict(load_robot("examples/paper-triangle.toml"))
    data["cable"] = {"rope": rope}
    return parse_robot(data, f"paper-triangle with {rope}")


def _edge_poses(robot: Robot, height_m: float) -> dict[str, np.ndarray]:
    """The centre and, along three rays (towards each truck... and between), a pose EDGE_INSET_M inside
    the workspace's edge at the centre's height (the edge found by bisection)."""
    centre = robot.workspace_centre_m()
    centre[2] = height_m
    poses = {"centre": centre}
    pulleys = robot.virtual_pulleys_m[:, :2] - centre[:2]
    bearings = [math.atan2(p[1], p[0]) for p in pulleys]
    rays = {"towards " + key: bearing for key, bearing in zip(robot.keys[:2], bearings[:2], strict=True)}
    rays["between " + robot.keys[1] + " and " + robot.keys[2]] = math.atan2(
        math.sin(bearings[1]) + math.sin(bearings[2]), math.cos(bearings[1]) + math.cos(bearings[2]))
    for name, bearing in rays.items():
        direction = np.array([math.cos(bearing), math.sin(bearing), 0.0])
        inside, outside = 0.0, 60.0
        while outside - inside > 0.01:
            middle = (inside + outside) / 2.0
            if feasible_points(robot, centre + middle * direction)[0]:
                inside = middle
            else:
                outside = middle
        poses[name] = centre + (inside - EDGE_INSET_M) * direction
    return poses


def _at_rest_m(robot: Robot, true_rope: Rope, position: np.ndarray, lengths: np.ndarray) -> float:
    plant = DynamicPlant.for_robot(robot, true_rope, position)
    plant.set_lengths(lengths)
    plant.relax()
    return float(np.linalg.norm(plant.position_m - position))


def _move_rms_m(robot: Robot, true_rope: Rope, start: np.ndarray, end: np.ndarray, compensate: bool) -> float:
    plan = plan_move(robot, start, end, PlannerConfig(limits=MOVE_LIMITS))
    lengths = plan.lengths_m if compensate else inverse_kinematics(robot, plan.position_m)
    plant = DynamicPlant.for_robot(robot, true_rope, start)
    step_s = plant.step_s
    times = np.arange(0.0, plan.time_s[-1], step_s)
    commanded = np.column_stack([np.interp(times, plan.time_s, lengths[:, i]) for i in range(robot.pair_count)])
    planned = np.column_stack([np.interp(times, plan.time_s, plan.position_m[:, i]) for i in range(3)])
    plant.set_lengths(commanded[0])
    plant.relax()
    errors = []
    for t_s, target, position in zip(times, commanded, planned, strict=True):
        plant.step(target)
        if t_s >= SETTLE_S:
            errors.append(float(np.linalg.norm(plant.position_m - position)))
    return math.sqrt(float(np.mean(np.square(errors))))


def run_case(robot: Robot, rope: str, pose: str, position: np.ndarray, stiffness: float, mass: float,
             centre: np.ndarray) -> Case:
    """Both ways of commanding one pose with one true rope."""
    assert robot.cable is not None
    true_rope = robot.cable.scaled(stiffness, mass)
    rest = _at_rest_m(robot, true_rope, position, drum_lengths_m(robot, position)[0])
    rest_straight = _at_rest_m(robot, true_rope, position, inverse_kinematics(robot, position)[0])
    towards = centre - position
    towards = towards / max(np.linalg.norm(towards), 1e-9) if pose != "centre" else np.array([1.0, 0.0, 0.0])
    start, end = position - towards * MOVE_LENGTH_M / 2.0, position + towards * MOVE_LENGTH_M / 2.0
    return Case(rope, pose, tuple(float(v) for v in position), stiffness, mass, rest, rest_straight,
                _move_rms_m(robot, true_rope, start, end, True), _move_rms_m(robot, true_rope, start, end, False))


SENSITIVITY_FACTORS = [(0.98, 1.0), (1.02, 1.0), (0.9, 1.0), (1.1, 1.0), (1.0, 0.99), (1.0, 1.01), (1.0, 0.95),
                       (1.0, 1.05)]


def sensitivity(ropes: list[str], height_m: float) -> None:
    """Print and record the rest error per pose with the true rope off by one property at a time."""
    rows = []
    for rope in ropes:
        robot = _robot(rope)
        assert robot.cable is not None
        for pose, position in _edge_poses(robot, height_m).items():
            lengths = drum_lengths_m(robot, position)[0]
            errors = {f"EA x{ea:g} mu x{mu:g}": _at_rest_m(robot, robot.cable.scaled(ea, mu), position, lengths)
                      for ea, mu in SENSITIVITY_FACTORS}
            rows.append({"rope": rope, "pose": pose, "rest_error_m": errors})
            print(f"{rope:20s} {pose:24s} " + "  ".join(f"{name} {value * 1e3:5.2f}" for name, value in errors.items())
                  + " (mm)", flush=True)
    path = write_results("cables-sensitivity", [], extra={"height_m": height_m, "cases": rows})
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> None:
    """Run every case, print the table, write the JSON record."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_cables", description=__doc__.split("\n")[0])
    parser.add_argument("--ropes", nargs="+", default=shipped_ropes(), choices=shipped_ropes())
    parser.add_argument("--mismatch", nargs=2, type=float, action="append", metavar=("EA", "MU"),
                        help="true rope's EA and linear mass as factors of the nominal (repeatable)")
    parser.add_argument("--height", type=float, default=5.0, help="the poses' height, m (default 5)")
    parser.add_argument("--sensitivity", action="store_true", help="the rest error per rope property off instead")
    args = parser.parse_args(argv)
    if args.sensitivity:
        sensitivity(args.ropes, args.height)
        return
    mismatches = args.mismatch or list(itertools.product((0.9, 1.1), (0.95, 1.05)))
    cases = []
    for rope in args.ropes:
        robot = _robot(rope)
        poses = _edge_poses(robot, args.height)
        for (pose, position), (stiffness, mass) in itertools.product(poses.items(), mismatches):
            case = run_case(robot, rope, pose, position, stiffness, mass, poses["centre"])
            cases.append(case)
            print(f"{rope:20s} {pose:22s} EA x{stiffness:<4g} mu x{mass:<5g}  rest {case.rest_error_m * 1e3:6.2f} mm"
                  f" (straight {case.rest_error_straight_m * 1e3:6.1f})  move RMS {case.move_rms_m * 1e3:6.2f} mm"
                  f" (straight {case.move_rms_straight_m * 1e3:6.1f})", flush=True)
    worst_rest = max(case.rest_error_m for case in cases)
    worst_move = max(case.move_rms_m for case in cases)
    met = worst_rest < GOAL_REST_M and worst_move < GOAL_MOVE_RMS_M
    print(f"\nworst with compensation: at rest {worst_rest * 1e3:.2f} mm (goal < {GOAL_REST_M * 1e3:g}), along the "
          f"move RMS {worst_move * 1e3:.2f} mm (goal < {GOAL_MOVE_RMS_M * 1e3:g}): {'met' if met else 'NOT MET'}")
    print(f"worst without: at rest {max(c.rest_error_straight_m for c in cases) * 1e3:.1f} mm, along the move "
          f"RMS {max(c.move_rms_straight_m for c in cases) * 1e3:.1f} mm")
    path = write_results("cables", [], extra={
        "goal_rest_m": GOAL_REST_M, "goal_move_rms_m": GOAL_MOVE_RMS_M, "goals_met": met,
        "worst_rest_m": worst_rest, "worst_move_rms_m": worst_move,
        "cases": [case.__dict__ for case in cases]})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
