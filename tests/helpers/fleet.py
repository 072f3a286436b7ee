"""Helpers of the multi-process fleet tests: a homed HIL fleet with its client, moves, and the plant's truth.

``homed_fleet(workdir, **HilFleet kwargs)`` starts the paper example's fleet (world, coordinator, three
agents behind their link proxies), waits until every truck is present and synchronised, homes every
pair at the start pose and yields a ``FleetRun``; every process ends when the block exits, failing or not.
``FleetRun`` starts moves (a start refused for timing alone is retried), waits on the move and on the
plant, and measures from the plant log where the platform really went. ``command_sender`` publishes
raw payloads on a truck's command key from the test process, as an attacker on the radio link would.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.client import CoordinatorClient
from coordinator.model.robot import Robot, load_robot
from coordinator.motion.path_runner import MoveState
from coordinator.zenoh_session import open_session
from firmware_host import wire as p
from firmware_host.wire.key_file import Keyring, load_keyring
from hil.fleet import (
    STALL_FAULTS,
    HilFleet,
    all_present,
    bring_up,
    start_move,
    status,
    wait_move_end,
    wait_ready,
    wait_status,
)
from hil.physics.measure import Deviation, PlantLog, deviation_stats

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
ROBOT_FILE = EXAMPLES / "paper-triangle.toml"
SITE_FILE = EXAMPLES / "site-paper.toml"
TRUCK_FILES = [EXAMPLES / f"truck-t{i}.toml" for i in (1, 2, 3)]
START_M = (0.0, 0.0, 3.0)
# Two targets near the start; each move goes to the one farther from where the platform is.
TARGETS_M = (np.array([0.6, 0.3, 3.15]), np.array([-0.6, -0.3, 2.9]))
SPEED_MPS = 0.5
# A fleet stop (every truck on the same ramp) ends on the planned line within millimetres: this bound
# leaves room for a world stall on the loaded machine, and is far below what one truck stopping alone
# (or not at all) does to the platform.
ON_PATH_M = 0.05
# A truck cut off keeps its last authority (<= 0.5 s ahead) while the others are pulled in at once
# (docs/coordinator.md, "a truck that disappears"): the platform leaves the line by what that truck's
# winch plays meanwhile, bounded by the horizon; a truck that did not stop at all goes far beyond.
LOST_TRUCK_PATH_M = 0.3
REST_SPEED_MPS = 0.002
# The coordinator's clock bound to start a move in these tests: the field's 1 ms (the interval bound of
# coordinator.service.clocks stays near 0.3 ms even on a loaded 2-core machine).
CLOCK_BOUND_MS = 1.0


# A move the coordinator stopped because a truck stalled past its authority (a loaded machine): tried again.
STALL_STOP = "authority lapsed before it could be extended"


@dataclass
class MoveRun:
    """A started move: its reply, the straight segment it follows, and the plant log's mark at its start."""

    move_id: str
    start_m: np.ndarray
    target_m: np.ndarray
    mark: int
    reply: p.OperatorReply


@dataclass
class FleetRun:
    """A homed fleet and a client of its coordinator."""

    fleet: HilFleet
    client: CoordinatorClient
    robot: Robot

    @property
    def log(self) -> PlantLog:
        return PlantLog(self.fleet.plant_log_path)

    def status(self) -> dict[str, Any]:
        return status(self.client)

    def next_target_m(self) -> np.ndarray:
        """The target farther from the platform's true position."""
        here = self.fleet.plant_position_m()
        return max(TARGETS_M, key=lambda target: float(np.linalg.norm(target - here)))

    def move(self, target_m: np.ndarray | None = None, speed_mps: float = SPEED_MPS) -> MoveRun:
        """Start a straight move (retrying a start refused for timing); AssertionError if refused."""
        target = self.next_target_m() if target_m is None else np.asarray(target_m, dtype=float)
        mark = self.log.mark()
        reply = start_move(self.client, p.MoveRequest(tuple(target.tolist()), speed_mps=speed_mps))
        assert reply.ok, f"move refused: {reply.message}"
        return MoveRun(reply.move_id, np.array(reply.data["start_m"]), target, mark, reply)

    def wait_progress(self, move: MoveRun, fraction: float, timeout_s: float = 20.0) -> None:
        """Wait until the move is running and ``fraction`` of its planned time is over."""
        def under_way(data: dict[str, Any]) -> bool:
            current = data["move"]
            assert current is not None and current["move_id"] == move.move_id
            assert current["state"] in (MoveState.RUNNING, MoveState.DONE), (
                f"move {current['state']}: {current['reason']}")
            return current["progress"] >= fraction

        wait_status(self.client, under_way, timeout_s, f"{fraction:.0%} of move {move.move_id}", period_s=0.02)

    def wait_end(self, move: MoveRun, timeout_s: float = 30.0) -> dict[str, Any]:
        return wait_move_end(self.client, move.move_id, timeout_s)

    def wait_rest(self, timeout_s: float = 15.0, window_s: float = 0.4) -> np.ndarray:
        """Wait until the true platform has moved less than REST_SPEED_MPS * window over ``window_s``."""
        deadline = time.monotonic() + timeout_s
        previous = self.fleet.plant_position_m()
        while True:
            time.sleep(window_s)
            here = self.fleet.plant_position_m()
            if np.linalg.norm(here - previous) < REST_SPEED_MPS * window_s:
                return here
            if time.monotonic() > deadline:
                raise AssertionError(f"the platform did not come to rest within {timeout_s} s (at {here})")
            previous = here

    def deviation(self, move: MoveRun) -> Deviation:
        """The true platform's distance from the move's straight segment since the move started."""
        records = self.log.since(move.mark)
        return deviation_stats(records.position_m, np.vstack([move.start_m, move.target_m]))

    def along_fraction(self, move: MoveRun, position_m: np.ndarray) -> float:
        """How far along the move's segment ``position_m`` is (0 at the start, 1 at the target)."""
        direction = move.target_m - move.start_m
        return float((position_m - move.start_m) @ direction / (direction @ direction))

    def truck_now_s(self, truck: str) -> float:
        """The truck's clock now, from the coordinator's estimate of its offset (good to a millisecond)."""
        view = next(t for t in self.status()["trucks"] if t["name"] == truck)
        return time.monotonic() + view["clock_offset_s"]

    def wait_ready(self, timeout_s: float = 90.0) -> dict[str, Any]:
        """Wait until the fleet may move, resetting faults a stall of the loaded machine tripped."""
        try:
            return wait_ready(self.client, timeout_s)[0]
        except TimeoutError as error:
            raise AssertionError(str(error)) from None

    def move_under_way(self, fraction: float = 0.3, attempts: int = 3) -> MoveRun:
        """A move that has run ``fraction`` of its time; one a stall-tripped guard stopped first is retried."""
        for _ in range(attempts):
            self.wait_ready()
            move = self.move()
            try:
                self.wait_progress(move, fraction)
                return move
            except AssertionError as error:
                if not any(kind in str(error) for kind in (*STALL_FAULTS, STALL_STOP)):
                    raise
                self.wait_end(move)
                self.wait_rest()
        raise AssertionError(f"no move got {fraction:.0%} under way in {attempts} attempts")

    def present(self, data: dict[str, Any]) -> bool:
        """Every truck present and synchronised within the fleet's clock bound."""
        return all_present(data, self.fleet.max_clock_uncertainty_ms * 1e-3)

    def move_done(self, target_m: np.ndarray | None = None, attempts: int = 3) -> MoveRun:
        """A move that completes; one stopped by a stall-tripped guard is retried after a reset."""
        for _ in range(attempts):
            self.wait_ready()
            move = self.move(target_m)
            end = self.wait_end(move)
            if end["state"] == MoveState.DONE:
                return move
            if not any(kind in end["reason"] for kind in STALL_FAULTS):
                raise AssertionError(f"move {move.move_id} ended {end['state']}: {end['reason']}")
        raise AssertionError(f"no move completed in {attempts} attempts: {end['reason']}")


@contextlib.contextmanager
def homed_fleet(workdir: Path, **fleet_kwargs: Any) -> Iterator[FleetRun]:
    """Start the fleet, home every pair at START_M, yield it; stop every process on the way out."""
    fleet = HilFleet(ROBOT_FILE, TRUCK_FILES, SITE_FILE, workdir, START_M,
                     **{"max_clock_uncertainty_ms": CLOCK_BOUND_MS, **fleet_kwargs})
    client = None
    try:
        fleet.start()
        client = CoordinatorClient(fleet.endpoint, fleet.site_name, timeout_s=20.0, sender="fleet-e2e",
                                   keyring=load_keyring(fleet.key_path))
        robot = load_robot(ROBOT_FILE)
        bring_up(client, robot, START_M, max_uncertainty_s=fleet.max_clock_uncertainty_ms * 1e-3)
        yield FleetRun(fleet, client, robot)
    finally:
        if client is not None:
            client.close()
        fleet.stop()


@contextlib.contextmanager
def command_sender(fleet: HilFleet) -> Iterator[Any]:
    """A Zenoh client session of the test process, routed by the coordinator to the trucks' keys."""
    session = open_session(connect=[fleet.endpoint], mode="client")
    try:
        yield session
    finally:
        session.close()


def site_keyring(fleet: HilFleet) -> Keyring:
    """The site key the fleet's coordinator signs with (a test holding it can sign valid commands)."""
    return load_keyring(fleet.key_path)


def wait_log(path: Path, text: str, count: int = 1, timeout_s: float = 10.0) -> str:
    """Wait until ``text`` appears ``count`` times in the log at ``path``; its content."""
    deadline = time.monotonic() + timeout_s
    while True:
        content = path.read_text()
        if content.count(text) >= count:
            return content
        if time.monotonic() > deadline:
            raise AssertionError(f"{path.name}: {text!r} seen {content.count(text)} of {count} times "
                                 f"within {timeout_s} s; log tail: {content[-1500:]}")
        time.sleep(0.05)
