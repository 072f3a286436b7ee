"""Dynamic plant speed: one 1 kHz step for 6 and 8 cables, and the HIL world process's share of a core.

    python -m benchmarks.bench_plant [--repeats 5] [--steps 1000] [--seconds 10] [--fleet-seconds 30] [--no-fleet]

- step: ``DynamicPlant.step`` (10 segments per cable, the drums moving) for the paper's triangle (3 pairs, 6
  cables) and the four-pair square (8 cables), both given the shipped steel rope (their files' cables are
  ideal), each against the 1 kHz real-time
  budget (goal: the step alone within half a core, 2x) and, for its cost over the old plant, against the
  quasi-static plant's ``settle`` at the same pose (interleaved, best of ``--repeats``); and the 8-cable step
  at 6 and 16 segments (the cost of the segment count);
- world: ``SiteWorld`` in this process (every truck's emulated drives on slcan pseudo-terminals, the plant
  thread, the drives idle: no agent), its CPU (``time.process_time``) over wall time for ``--seconds``,
  dynamic waking at 1 kHz (and, for 8 cables, at 250 Hz with 4 steps a wake) and quasi-static at 250 Hz,
  against the issue's goal of at most 50 % of a core for the dynamic one; the plant's steps, catch-up steps
  and overruns meanwhile;
- fleet: the whole HIL fleet (``hil.fleet.HilFleet``: world, coordinator and three agents as processes) on the
  dynamic plant stepping at 1 kHz (waking at 1 kHz, and at the agents' 250 Hz with 4 steps a wake), moving
  back and forth at 0.5 m/s for ``--fleet-seconds`` each: the world process's share of a core (from /proc)
  while the drives follow the agents' setpoints. Without sag compensation the
  coordinator's snag check stops most moves and refuses starts while a stop rings (counted); a pair that a
  stop rings slack trips its agent's guard (reset and counted).

The plant's true rope is the robot file's with EA -10 % and linear mass +5 % (the mismatch the compensator
will be benchmarked with); the speed does not depend on it.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_fleet import process_cpu_s
from benchmarks.common import Row, format_table, interleaved_best_s, write_results
from coordinator.client import CoordinatorClient
from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.robot import Robot, load_robot, parse_robot, robot_to_dict, save_robot
from coordinator.model.rope import Rope
from firmware_host import wire as p
from firmware_host.config import TruckConfig, load_truck_config
from firmware_host.wire.key_file import load_keyring
from hil.fleet import STALL_FAULTS, HilFleet, bring_up, start_move, wait_move_end, wait_ready, wait_status
from hil.hardware_process import enter_world_process
from hil.physics.dynamic_plant import DynamicPlant
from hil.physics.plant import CablePlant
from hil.site_world import SiteWorld

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
TRUE_ROPE_FACTORS = (0.9, 1.05)  # EA, linear mass: the plant's rope against the robot file's
CORE_SHARE_GOAL = 0.5
ROPE = "steel-6x19-6.4mm"  # the examples' cables are ideal: every cable of this rope
DRUM_SPEED_MPS = 0.5  # the drums pay out and reel in at this speed while steps are timed
FLEET_START_M = (0.0, 0.0, 3.0)
FLEET_ENDS_M = ((-1.5, -0.5, 3.0), (1.5, 0.5, 3.0))


def with_rope(name: str) -> Robot:
    """The example robot file ``name`` with every cable of ROPE."""
    data = robot_to_dict(load_robot(EXAMPLES / f"{name}.toml"))
    return parse_robot(data | {"cable": {"rope": ROPE}}, f"{name} + {ROPE}")


def examples() -> dict[str, tuple[Robot, list[TruckConfig]]]:
    """The paper's triangle and the four-pair square (given ROPE), with truck files (the fourth truck a copy
    of the third)."""
    triangle, square = with_rope("paper-triangle"), with_rope("square-4pair")
    trucks = [load_truck_config(EXAMPLES / f"truck-t{i}.toml") for i in (1, 2, 3)]
    trucks.append(dataclasses.replace(trucks[2], truck_id="t4"))
    return {"6 cables": (triangle, trucks[:3]), "8 cables": (square, trucks)}


def true_rope(robot: Robot) -> Rope:
    """The plant's rope: the robot file's off by TRUE_ROPE_FACTORS."""
    assert robot.cable is not None
    return robot.cable.scaled(*TRUE_ROPE_FACTORS)


def step_rows(repeats: int, steps: int) -> list[Row]:
    """The step's rate against real time and against the quasi-static settle, per example and segment count."""
    rows = []
    for name, (robot, _) in examples().items():
        centre = robot.workspace_centre_m()
        for segments in (10, 6, 16) if name == "8 cables" else (10,):
            plant = DynamicPlant.for_robot(robot, true_rope(robot), centre, segments=segments)
            start_m = plant.hang_at(centre)
            swing_m = DRUM_SPEED_MPS * plant.step_s * np.sin(np.arange(robot.pair_count))  # each drum its own way
            quasi = CablePlant(robot)
            rigid = inverse_kinematics(robot, centre)[0]
            quasi.settle(rigid)

            def dynamic(plant=plant, start_m=start_m, swing_m=swing_m) -> None:
                for step in range(steps):
                    plant.step(start_m + swing_m * (step % 200 - 100))

            def settle(quasi=quasi, rigid=rigid) -> None:
                for step in range(steps):
                    quasi.settle(rigid + 1e-4 * (step % 2))

            best = interleaved_best_s({"dynamic": dynamic, "settle": settle}, repeats)
            rate = steps / best["dynamic"]
            note = f"{1e6 / rate:.0f} us a step, {plant.substeps} sub-steps"
            rows.append(Row(f"step, {name}, {segments} segments", "DynamicPlant.step", rate,
                            baseline="1 kHz real time", baseline_rate_per_s=1000.0,
                            goal_ratio=2.0 if segments == 10 else None, note=note))
            if segments == 10:
                rows.append(Row(f"step, {name}, {segments} segments", "DynamicPlant.step", rate,
                                baseline="quasi-static settle", baseline_rate_per_s=steps / best["settle"]))
    return rows


def world_share(robot: Robot, trucks: list[TruckConfig], plant: str, seconds: float,
                plant_hz: float | None = None) -> dict[str, Any]:
    """The world (drives idle, the plant in real time, waking at ``plant_hz``: default its kind's) in this
    process: its core share over ``seconds``."""
    state = Path(tempfile.mkdtemp(prefix="rdcr-bench-plant-"))
    configs = [dataclasses.replace(truck, state_dir=state / truck.truck_id) for truck in trucks]
    site = SiteWorld(robot, configs, "slcan", tuple(robot.workspace_centre_m()), plant_hz, plant=plant,
                     true_rope=true_rope(robot))
    try:
        time.sleep(1.0)  # the threads settle
        before, cpu, wall = site.plant_report(), time.process_time(), time.monotonic()
        time.sleep(seconds)
        cpu, wall = time.process_time() - cpu, time.monotonic() - wall
        after = site.plant_report()
    finally:
        site.stop()
    return {"plant": plant, "plant_hz": 1.0 / site.plant_period_s, "core share": cpu / wall,
            "steps per s": (after["steps"] - before["steps"]) / wall,
            "catch-up steps": after["catch_up_steps"] - before["catch_up_steps"],
            "overruns": after["overruns"] - before["overruns"], "dropped s": after["dropped_s"] - before["dropped_s"]}


def fleet_share(seconds: float, workdir: Path, plant_hz: float) -> dict[str, Any]:
    """The whole fleet on the dynamic plant (waking at ``plant_hz``), moving: the world process's core share
    over the moves."""
    robot_path = save_robot(with_rope("paper-triangle"), workdir / "paper-triangle-rope.toml")
    fleet = HilFleet(robot_path, [EXAMPLES / f"truck-t{i}.toml" for i in (1, 2, 3)], EXAMPLES / "site-paper.toml",
                     workdir, FLEET_START_M, max_clock_uncertainty_ms=10.0, cycle_hz=250.0, plant_hz=plant_hz,
                     plant="dynamic", rope_stiffness_factor=TRUE_ROPE_FACTORS[0],
                     rope_mass_factor=TRUE_ROPE_FACTORS[1])
    with fleet, CoordinatorClient(fleet.endpoint, fleet.site_name, timeout_s=20.0,
                                  keyring=load_keyring(fleet.key_path)) as client:
        bring_up(client, load_robot(robot_path), FLEET_START_M, max_uncertainty_s=10e-3)
        world = fleet.processes["world"].process.pid
        before, cpu, wall = fleet.world_request({"query": "plant"})["plant"], process_cpu_s(world), time.monotonic()
        ends: list[str] = []
        resets = 0
        while time.monotonic() - wall < seconds:
            resets += wait_ready(client, resettable=(*STALL_FAULTS, "slack"))[1]  # a ringing stop's slack pair
            reply = start_move(client, p.MoveRequest(FLEET_ENDS_M[len(ends) % 2], speed_mps=0.5))
            if not reply.ok:  # the snag check refuses a start while a stop still rings: wait until it passes
                ends.append("refused (snag check)" if "snagged" in reply.message else f"refused ({reply.message})")
                wait_status(client, lambda data: not (data["estimate"] or {}).get("snags"), 60.0, "no snag")
                continue
            end = wait_move_end(client, reply.move_id, 60.0)
            ends.append(end["state"] + ("" if end["state"] == "done" else f" ({end['reason'].split(':')[0]})"))
        cpu, wall = process_cpu_s(world) - cpu, time.monotonic() - wall
        after = fleet.world_request({"query": "plant"})["plant"]
    return {"plant": "dynamic", "plant_hz": plant_hz, "moves": {end: ends.count(end) for end in set(ends)},
            "fault resets": resets, "core share": cpu / wall,
            "steps per s": (after["steps"] - before["steps"]) / wall,
            "catch-up steps": after["catch_up_steps"] - before["catch_up_steps"],
            "overruns": after["overruns"] - before["overruns"], "dropped s": after["dropped_s"] - before["dropped_s"]}


def share_table(shares: dict[str, dict[str, Any]]) -> str:
    """The world's core shares against the goal."""
    lines = [f"{'world process':<48}{'plant':>14}{'Hz':>6}{'core':>8}{'goal':>7}{'met':>5}{'steps/s':>9}"
             f"{'catch-up':>10}{'overruns':>10}{'dropped s':>11}"]
    for name, share in shares.items():
        dynamic = share["plant"] == "dynamic"
        met = ("yes" if share["core share"] <= CORE_SHARE_GOAL else "NO") if dynamic else "-"
        lines.append(f"{name:<48}{share['plant']:>14}{share['plant_hz']:>6.0f}{share['core share']:>8.1%}"
                     f"{'<= 50%' if dynamic else '-':>7}{met:>5}{share['steps per s']:>9.0f}"
                     f"{share['catch-up steps']:>10}{share['overruns']:>10}{share['dropped s']:>11.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_plant", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of each step loop (default %(default)s)")
    parser.add_argument("--steps", type=int, default=1000, help="steps per timed run (default %(default)s)")
    parser.add_argument("--seconds", type=float, default=10.0, help="each idle world's measured time (default 10)")
    parser.add_argument("--fleet-seconds", type=float, default=30.0, help="the moving fleet's measured time")
    parser.add_argument("--no-fleet", action="store_true", help="skip the moving fleet (a minute with its start)")
    args = parser.parse_args(argv)
    enter_world_process(0)  # the world process's GIL switch interval (no real-time priority here)
    rows = step_rows(args.repeats, args.steps)
    print(format_table(rows, "steps/s"))
    shares = {f"drives idle, {name}, {plant}": world_share(robot, trucks, plant, args.seconds)
              for name, (robot, trucks) in examples().items() for plant in ("dynamic", "quasi_static")}
    square, square_trucks = examples()["8 cables"]
    shares["drives idle, 8 cables, dynamic, 4 steps a wake"] = world_share(square, square_trucks, "dynamic",
                                                                           args.seconds, 250.0)
    if not args.no_fleet:
        for plant_hz, wake in ((1000.0, ""), (250.0, ", 4 steps a wake")):
            shares[f"fleet moving at 0.5 m/s, 6 cables{wake}"] = fleet_share(
                args.fleet_seconds, Path(tempfile.mkdtemp(prefix="rdcr-bench-plant-fleet-")), plant_hz)
    print()
    print(share_table(shares))
    for name, share in shares.items():
        if "moves" in share:
            print(f"{name}: moves ended {share['moves']}, faults reset {share['fault resets']}")
    print(f"\nresults: {write_results('plant', rows, extra={'world': shares, 'true_rope_factors': TRUE_ROPE_FACTORS})}")


if __name__ == "__main__":
    main()
