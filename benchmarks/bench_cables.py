"""Cable compensation: where the platform really is when the drums pay out the coordinator's lengths.

``python -m benchmarks.bench_cables [--ropes R ...] [--mismatch EA MU ...]``. For each shipped rope, the
platform of the paper's site is commanded to the workspace centre and to three poses 1.5 m inside the
workspace's edge (found along rays from the centre), at rest and along a 1 m/s move through each, with
the drum lengths of the coordinator's cable model (``coordinator.model.catenary``, the robot file's
nominal rope) and, beside them, with the straight chords of inverse kinematics (no compensation). The
truth is the HIL's dynamic plant (``hil.physics.dynamic_plant``: a lumped-mass model, another code) with
a TRUE rope off the nominal one: EA and linear mass scaled by each ``--mismatch`` pair (default the four
corners of EA +-10 %, mass +-5 %), and with the rope a stretch test on that true rope identifies
(``coordinator.calibration.stretch_test``: the platform held at the centre 0.5 m up, the pairs reeled in over 8
steps, winch tensions read with a 1 % gain error and 2 N noise). At rest the plant relaxes to its static
equilibrium; along the move it
is stepped at 1 kHz with the planned lengths and its P is compared with the planned path sample by sample
(RMS, after the first 0.2 s). Goals with compensation: under 2 mm at rest and under 3 mm RMS along the
move at every pose and mismatch. Not a ratio: these are the product's accuracy goals.

``--sensitivity``: instead, the rest error at each pose with the compensator's rope off the true one by one
property only (EA +-2 % and +-10 %, linear mass +-1 % and +-5 %): how well each must be known (by ground
calibration, ``rdcr calibrate ground --fit-rope``, or measured) for the goal.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np

from benchmarks.common import write_results
from coordinator.calibration.stretch_test import StretchReading, fit_stretch_test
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
# The stretch test (see the module): held at the centre this high, the pairs reeled in by this much per step.
STRETCH_HEIGHT_M = 0.5
STRETCH_STEPS = 8
STRETCH_STEP_M = 0.004
TENSION_GAIN_ERROR = 0.01
TENSION_NOISE_N = 2.0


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
    rest_error_identified_m: float  # compensated with the rope the stretch test identified
    move_rms_identified_m: float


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
    """The plant's RMS distance from the planned path along a move planned with ``robot``'s cable model (or its
    chords: ``compensate`` False), the plant's cables of ``true_rope``."""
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


def identified_rope(robot: Robot, true_rope: Rope, seed: int = 0) -> Rope:
    """The rope a stretch test on the plant's ``true_rope`` finds (see the module)."""
    rng = np.random.default_rng(seed)
    held_m = robot.workspace_centre_m()
    held_m[2] = STRETCH_HEIGHT_M
    plant = DynamicPlant.for_robot(robot, true_rope, held_m)
    plant.hold()
    nominal_m = drum_lengths_m(robot, held_m)[0]
    readings = []
    for step in range(STRETCH_STEPS + 1):
        lengths_m = nominal_m - step * STRETCH_STEP_M
        plant.set_lengths(lengths_m)
        plant.relax()
        tensions_n = plant.state().pair_tension_n * (1.0 + TENSION_GAIN_ERROR) + rng.normal(0.0, TENSION_NOISE_N,
                                                                                               robot.pair_count)
        readings.append(StretchReading(dict(zip(robot.keys, lengths_m.tolist(), strict=True)),
                                       dict(zip(robot.keys, tensions_n.tolist(), strict=True))))
    return fit_stretch_test(robot, held_m, readings, TENSION_NOISE_N).rope


def run_case(robot: Robot, rope: str, pose: str, position: np.ndarray, stiffness: float, mass: float,
             centre: np.ndarray) -> Case:
    """The three ways of commanding one pose with one true rope: the nominal rope's model, the chords, the
    identified rope's model."""
    assert robot.cable is not None
    true_rope = robot.cable.scaled(stiffness, mass)
    identified = dataclasses.replace(robot, cable=identified_rope(robot, true_rope))
    rest = _at_rest_m(robot, true_rope, position, drum_lengths_m(robot, position)[0])
    rest_straight = _at_rest_m(robot, true_rope, position, inverse_kinematics(robot, position)[0])
    rest_identified = _at_rest_m(identified, true_rope, position, drum_lengths_m(identified, position)[0])
    towards = centre - position
    towards = towards / max(np.linalg.norm(towards), 1e-9) if pose != "centre" else np.array([1.0, 0.0, 0.0])
    start, end = position - towards * MOVE_LENGTH_M / 2.0, position + towards * MOVE_LENGTH_M / 2.0
    return Case(rope, pose, tuple(float(v) for v in position), stiffness, mass, rest, rest_straight,
                _move_rms_m(robot, true_rope, start, end, True), _move_rms_m(robot, true_rope, start, end, False),
                rest_identified, _move_rms_m(identified, true_rope, start, end, True))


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
                  f" (straight {case.rest_error_straight_m * 1e3:6.1f}, identified "
                  f"{case.rest_error_identified_m * 1e3:5.2f})  move RMS {case.move_rms_m * 1e3:6.2f} mm"
                  f" (straight {case.move_rms_straight_m * 1e3:6.1f}, identified "
                  f"{case.move_rms_identified_m * 1e3:5.2f})",
                  flush=True)
    worst_rest = max(case.rest_error_m for case in cases)
    worst_move = max(case.move_rms_m for case in cases)
    met = worst_rest < GOAL_REST_M and worst_move < GOAL_MOVE_RMS_M
    worst_identified = (max(case.rest_error_identified_m for case in cases),
                        max(case.move_rms_identified_m for case in cases))
    print(f"\nworst with compensation: at rest {worst_rest * 1e3:.2f} mm (goal < {GOAL_REST_M * 1e3:g}), along the "
          f"move RMS {worst_move * 1e3:.2f} mm (goal < {GOAL_MOVE_RMS_M * 1e3:g}): {'met' if met else 'NOT MET'}")
    print(f"worst without: at rest {max(c.rest_error_straight_m for c in cases) * 1e3:.1f} mm, along the move "
          f"RMS {max(c.move_rms_straight_m for c in cases) * 1e3:.1f} mm")
    print(f"worst with the identified rope: at rest {worst_identified[0] * 1e3:.2f} mm, along the move RMS "
          f"{worst_identified[1] * 1e3:.2f} mm")
    path = write_results("cables", [], extra={
        "goal_rest_m": GOAL_REST_M, "goal_move_rms_m": GOAL_MOVE_RMS_M, "goals_met": met,
        "worst_rest_m": worst_rest, "worst_move_rms_m": worst_move,
        "worst_identified_rest_m": worst_identified[0], "worst_identified_move_rms_m": worst_identified[1],
        "cases": [case.__dict__ for case in cases]})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
