"""The non-interactive parts of a guided ground-point calibration on the live system.

``rdcr calibrate guided`` (``coordinator/cli/guided.py``) walks the crew through it; this module holds
what it decides from data:

* ``pair_lengths(status, robot)``: the robot's pair lengths (file order) from one coordinator status,
  or every reason they cannot be trusted now (no move or jog running; every pair's truck present with
  fresh telemetry, its winch homed, at rest and without a fault);
* ``read_pair_lengths(sample, robot)``: several such readings averaged, refused if any reading is
  refused or the lengths changed between them (a platform still swinging);
* ``calibrated_robot_path(robot_path)``: a new file next to the input for the calibrated robot;
* ``next_point_name`` and ``pole_top_shifts_m`` for the prompts.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.calibration.measurements import Measurements
from coordinator.errors import Refusal
from coordinator.model.robot import Robot
from firmware_host.wire import DEFAULT_TELEMETRY_MAX_AGE_S

# A winch reporting more than this rate is moving: its length is not the one at the mark.
MAX_REST_RATE_MPS = 0.002
# Readings taken for one point, and the time between them.
READINGS = 5
READING_PERIOD_S = 0.1
# Readings of one pair that differ by more than this: the platform is still moving or swinging.
MAX_READING_SPREAD_M = 1e-3


class LengthReadingRefused(Refusal):
    """The pair lengths cannot be read now (named reasons: unhomed, moving, stale, absent, faulted)."""

    code = "lengths_refused"


def pair_lengths(status: dict[str, Any], robot: Robot, *,
                 max_age_s: float = DEFAULT_TELEMETRY_MAX_AGE_S,
                 max_rate_mps: float = MAX_REST_RATE_MPS) -> tuple[dict[str, float], list[str]]:
    """The robot's pair lengths by key (file order) from one coordinator status, and the problems found.

    The lengths are only usable when the problem list is empty.
    """
    problems = []
    move = status.get("move")
    if move is not None and move.get("state") in ("running", "stopping"):
        problems.append(f"move {move['move_id']} is {move['state']}")
    problems += [f"jog of {jog['pair']} running" for jog in status.get("jogs", [])]
    trucks = {truck["name"]: truck for truck in status["trucks"]}
    lengths = {}
    for pair in robot.pairs:
        truck = trucks.get(pair.truck)
        if truck is None:
            problems.append(f"pair {pair.key}: the coordinator does not track truck {pair.truck}")
            continue
        if not truck["present"]:
            problems.append(f"pair {pair.key}: truck {pair.truck} not present ({truck['absent_reason']})")
            continue
        age_s = truck["telemetry_age_s"]
        if age_s is None or age_s > max_age_s:
            problems.append(f"pair {pair.key}: telemetry of {pair.truck} is "
                            f"{'missing' if age_s is None else f'{age_s:.2f} s old'} (limit {max_age_s} s)")
            continue
        winch = next((w for w in truck["winches"] if w["winch"] == pair.winch), None)
        if winch is None:
            problems.append(f"pair {pair.key}: truck {pair.truck} reports no winch {pair.winch}")
            continue
        if not winch["homed"]:
            problems.append(f"pair {pair.key}: winch not homed (home it first: rdcr home {pair.key} LENGTH)")
        if abs(winch["rate_mps"]) > max_rate_mps:
            problems.append(f"pair {pair.key}: winch moving at {winch['rate_mps']:+.3f} m/s")
        if winch["fault"]:
            problems.append(f"pair {pair.key}: fault {winch['fault']}")
        lengths[pair.key] = float(winch["length_m"])
    return lengths, problems


def read_pair_lengths(sample: Callable[[], dict[str, Any]], robot: Robot, *, readings: int = READINGS,
                      period_s: float = READING_PERIOD_S,
                      max_spread_m: float = MAX_READING_SPREAD_M) -> dict[str, float]:
    """The mean of ``readings`` status readings ``period_s`` apart (``sample()`` returns one status).

    LengthReadingRefused naming every problem of the first refused reading, or the pair whose lengths
    spread by more than ``max_spread_m``.
    """
    taken = []
    for index in range(readings):
        if index:
            time.sleep(period_s)
        lengths, problems = pair_lengths(sample(), robot)
        if problems:
            raise LengthReadingRefused("cannot read the pair lengths now: " + "; ".join(problems))
        taken.append([lengths[key] for key in robot.keys])
    values = np.array(taken)
    spread = values.max(axis=0) - values.min(axis=0)
    worst = int(np.argmax(spread))
    if spread[worst] > max_spread_m:
        raise LengthReadingRefused(
            f"pair {robot.keys[worst]}: its length changed by {spread[worst] * 1e3:.1f} mm over "
            f"{(readings - 1) * period_s:.1f} s (limit {max_spread_m * 1e3:.1f} mm): the platform is still moving "
            "or swinging; wait for it to settle and record again")
    return {key: float(value) for key, value in zip(robot.keys, values.mean(axis=0), strict=True)}


def next_point_name(measurements: Measurements | None) -> str:
    """The first free name g1, g2, ... of the measurement set."""
    names = set() if measurements is None else set(measurements.names)
    number = 1
    while f"g{number}" in names:
        number += 1
    return f"g{number}"


def calibrated_robot_path(robot_path: str | Path) -> Path:
    """A file next to the robot file that does not exist yet: NAME-calibrated.toml, NAME-calibrated-2.toml, ...

    Its report files (``.report.json``/``.report.txt``) do not exist either.
    """
    robot_path = Path(robot_path)
    number = 1
    while True:
        suffix = "-calibrated" if number == 1 else f"-calibrated-{number}"
        candidate = robot_path.with_name(f"{robot_path.stem}{suffix}.toml")
        if not any(path.exists() for path in (candidate, candidate.with_suffix(".report.json"),
                                              candidate.with_suffix(".report.txt"))):
            return candidate
        number += 1


def pole_top_shifts_m(before: Robot, after: Robot) -> dict[str, float]:
    """How far each pair's pole top (mean of its pulleys) moved between two models of the same pairs."""
    shift = np.linalg.norm(after.pulleys_m.mean(axis=1) - before.pulleys_m.mean(axis=1), axis=1)
    return {key: float(value) for key, value in zip(before.keys, shift, strict=True)}
