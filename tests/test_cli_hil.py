"""The operator's command lines end to end against the HIL fleet: each `rdcr` call is its own process,
as on the crew's laptop, talking to the coordinator process that drives the truck agent processes."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
from helpers.coverage import seen_fraction
from helpers.fleet import CLOCK_BOUND_MS, ROBOT_FILE, SITE_FILE, START_M, TRUCK_FILES

from coordinator.client import CoordinatorClient
from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.polygons import polygon_contains
from coordinator.model.robot import Robot, load_robot
from coordinator.model.site import load_site
from coordinator.sitemap.store import SiteMap, seen_ground
from firmware_host.wire.key_file import load_keyring
from hil.fleet import STALL_FAULTS, HilFleet, all_present, status, wait_ready, wait_status
from hil.physics.measure import PlantLog, distance_to_polyline

pytestmark = pytest.mark.hil

RDCR = str(Path(sys.executable).parent / "rdcr")
SCAN_Z_M = 7.5
SCAN_SPEED_MPS = 0.7  # the coordinator's limit and the scan's speed (1 m/s: a stall trips more often)
SCAN_OVERLAP = 0.15  # three passes: the whole search area in about 95 s
SCAN_ATTEMPTS = 3
START_ATTEMPTS = 5
# The platform follows its plan within centimetres (path deviation): this far beyond the area's edge counts as
# on it (the plan's path runs along the edge where the workspace reaches it).
ON_AREA_M = 0.05


class Cli:
    """Runs `rdcr ... --json` against one fleet's coordinator."""

    def __init__(self, fleet: HilFleet, client: CoordinatorClient) -> None:
        self.connection = ["--connect", fleet.endpoint, "--site-name", fleet.site_name, "--keys", str(fleet.key_path)]
        self.client = client

    def __call__(self, *argv: str, timeout_s: float = 120.0) -> tuple[int, dict[str, Any]]:
        done = subprocess.run([RDCR, *argv, *self.connection, "--json"], capture_output=True, text=True,
                              timeout=timeout_s)
        lines = done.stdout.strip().splitlines()
        assert "Traceback" not in done.stderr, done.stderr
        return done.returncode, json.loads(lines[-1]) if lines else {}

    def until_accepted(self, *argv: str, attempts: int = 3, timeout_s: float = 120.0) -> dict[str, Any]:
        """A move-like command, tried again when the loaded machine refused it for timing (a fault a stall of the
        machine tripped, such as a drive heartbeat, reset first: ``hil.fleet.wait_ready``)."""
        for _ in range(attempts):
            wait_ready(self.client)
            code, payload = self(*argv, timeout_s=timeout_s)
            if code == 0:
                return payload
            assert code == 3, payload
        raise AssertionError(f"rdcr {' '.join(argv)} refused {attempts} times: {payload}")


def _t1_winch(data: dict[str, Any]) -> dict[str, Any]:
    return next(w for t in data["trucks"] if t["name"] == "t1" for w in t["winches"])


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory):
    fleet = HilFleet(ROBOT_FILE, TRUCK_FILES, SITE_FILE, tmp_path_factory.mktemp("cli") / "hil", START_M,
                     max_clock_uncertainty_ms=CLOCK_BOUND_MS, max_speed_mps=SCAN_SPEED_MPS)
    client = None
    try:
        fleet.start()
        client = CoordinatorClient(fleet.endpoint, fleet.site_name, timeout_s=20.0, sender="cli-hil-test",
                                   keyring=load_keyring(fleet.key_path))
        wait_status(client, lambda d: all_present(d, CLOCK_BOUND_MS * 1e-3), 60.0, "every truck present")
        yield fleet, client
    finally:
        if client is not None:
            client.close()
        fleet.stop()


@pytest.mark.timeout(400)
def test_the_site_workflow_from_the_command_line(fleet):
    fleet, client = fleet
    rdcr = Cli(fleet, client)
    robot = load_robot(ROBOT_FILE)

    # Bad arguments never reach the coordinator, and say what is wrong.
    assert rdcr("move", "1", "2")[0] == 2
    code, payload = rdcr("move", "nan", "0", "1")
    assert code == 2 and "finite" in payload["error"]["message"]

    # Home every winch at the known length of the start pose.
    for pair, length_m in zip(robot.pairs, inverse_kinematics(robot, np.array(START_M))[0], strict=True):
        code, payload = rdcr("home", pair.key, f"{length_m:.6f}")
        assert code == 0, payload
    wait_status(client, lambda d: all(w["homed"] for t in d["trucks"] for w in t["winches"]), 60.0, "homed")
    wait_ready(client)
    code, snapshot = rdcr("status", "--once")
    assert code == 0 and all(w["homed"] for t in snapshot["trucks"] for w in t["winches"])

    # A move, waited for; then one outside the workspace, refused with where and why.
    target = (1.0, 0.5, 2.5)
    result = rdcr.until_accepted("move", *map(str, target), "--speed", "0.4", "--wait")
    assert result["move"]["state"] == "done", result
    assert np.linalg.norm(np.array(fleet.plant_position_m()) - target) < 0.02
    code, payload = rdcr("move", "0", "0", "12")
    assert code == 3 and "refused" in payload["error"]["code"]

    # A move stopped from another command line stops on its path, short of its target.
    wait_ready(client)
    started = rdcr.until_accepted("move", "-1", "-1", "2.5", "--speed", "0.3")
    wait_status(client, lambda d: d["move"]["move_id"] == started["move_id"] and d["move"]["progress"] >= 0.2, 30.0,
                "the move a fifth of the way")
    assert rdcr("stop", "--reason", "operator test")[0] == 0
    wait_status(client, lambda d: d["move"] and d["move"]["state"] in ("stopped", "done"), 30.0, "the stop")
    assert status(client)["move"]["move_id"] == started["move_id"]
    assert status(client)["move"]["state"] == "stopped"

    # E-stop latches: a move is refused until reset.
    wait_status(client, lambda d: d["move"]["state"] == "stopped" and not d["jogs"], 30.0, "at rest")
    assert rdcr("estop", "--reason", "operator test")[0] == 0
    code, payload = rdcr("move", *map(str, target))
    assert code == 3 and "e-stop" in payload["error"]["message"]
    assert rdcr("reset")[0] == 0
    wait_ready(client)

    # A short scan over a small area (a few metres: the camera's footprint sees it in two passes), waited for.
    result = rdcr.until_accepted("scan", "0", "0", "3", "0", "3", "3", "0", "3", "--robot", str(ROBOT_FILE),
                                 "--height", "2.5", "--overlap", "0.3", "--speed", "0.4", "--wait")
    assert result["move"]["state"] == "done", result
    assert result["plan"]["coverage"] == 1.0

    # A timed jog of one winch ends by itself (its dead-man lease), and the winch rests.
    wait_ready(client)
    before = _t1_winch(status(client))["length_m"]
    code, payload = rdcr("jog", "t1/w1", "0.05", "--for", "0.6")
    assert code == 0, payload
    data = wait_status(client, lambda d: not d["jogs"] and abs(_t1_winch(d)["rate_mps"]) < 0.005, 10.0,
                       "the jog to end with the winch at rest")
    assert 0.0 < _t1_winch(data)["length_m"] - before < 0.1
    code, payload = rdcr("jog", "t9/w1", "0.05", "--for", "0.5")
    assert code in (2, 3) and "t9" in payload["error"]["message"]


@pytest.mark.timeout(900)
def test_a_footprint_planned_scan_covers_the_example_sites_search_area(fleet):
    """The issue's done-when: the example site's search area scanned on the HIL from the camera's footprint plan,
    with its coverage and time reported, the platform never outside the area, and the flown path seeing what the
    plan reported."""
    fleet, client = fleet
    rdcr = Cli(fleet, client)
    robot = load_robot(ROBOT_FILE)
    camera = robot.cameras[0]
    area = load_site(SITE_FILE).search_area_m
    _homed_where_it_is(rdcr, client, fleet, robot)
    log = PlantLog(fleet.plant_log_path)
    # A start the loaded machine refused for timing, or a scan a stall-tripped guard stopped, is tried again.
    flown = refused = 0
    while True:
        wait_ready(client)  # resets a stall-tripped fault
        mark, began_utc_s = log.mark(), time.time()
        code, result = rdcr("scan", "site", "--site", str(SITE_FILE), "--robot", str(ROBOT_FILE), "--height",
                            str(SCAN_Z_M), "--overlap", str(SCAN_OVERLAP), "--speed", str(SCAN_SPEED_MPS), "--wait",
                            timeout_s=400.0)
        if code == 0:
            break
        assert code == 3, result
        if "move" in result:
            assert any(kind in result["move"]["reason"] for kind in STALL_FAULTS), result
            flown += 1
        else:
            refused += 1
        assert flown < SCAN_ATTEMPTS and refused < START_ATTEMPTS, result
    assert result["move"]["state"] == "done", result
    plan = result["plan"]
    assert plan["camera"] == camera.name and 0.8 < plan["coverage"] < 1.0 and plan["reachable_coverage"] >= 0.99
    assert plan["uncovered"] and plan["duration_s"] == pytest.approx(result["data"]["duration_s"], rel=0.05)
    flown = log.since(mark)
    assert np.all(polygon_contains(area, flown.position_m, edge_tolerance_m=ON_AREA_M))  # none outside the area
    at_height = flown.position_m[np.abs(flown.position_m[:, 2] - SCAN_Z_M) < 0.05]
    assert len(at_height) and np.ptp(at_height[:, :2], axis=0).min() > 10.0  # the scan itself, not only the climb
    # Frames at the camera's rate along the true path see at least what the plan reported (its sure part).
    times = flown.t_s - flown.t_s[0]
    frame_times = np.arange(0.0, times[-1], 1.0 / camera.frame_rate_hz)
    frames = np.column_stack([np.interp(frame_times, times, flown.position_m[:, k]) for k in range(3)])
    frames = frames[np.abs(frames[:, 2] - SCAN_Z_M) < 0.05]  # frames taken at the scan's height
    seen = seen_fraction(frames[:, :2], camera, plan["camera_height_m"], shapely.Polygon(area))
    assert seen >= plan["coverage"] - 0.01, (seen, plan["coverage"])
    # The coordinator recorded what the camera saw in its site map as the scan flew: key frames whose footprints
    # cover what the plan reported, at the camera's ground resolution, and none far from the flown path.
    assert status(client)["coverage"]["error"] == ""
    with SiteMap(fleet.site_map_path) as site_map:
        records = [record for record in site_map.coverage() if record.time_s >= began_utc_s]  # this attempt's
    assert records and {record.camera for record in records} == {camera.name}
    recorded = shapely.intersection(seen_ground(records), shapely.Polygon(area)).area / shapely.Polygon(area).area
    assert recorded >= plan["coverage"] - 0.02, (recorded, plan["coverage"])
    gsd_m = np.array([record.ground_sample_distance_m for record in records])  # most frames at the scan's height
    assert np.median(gsd_m) == pytest.approx(plan["ground_sample_distance_mm"] * 1e-3, rel=0.01)
    centres_m = np.array([record.footprint.centroid.coords[0] for record in records]) - camera.mounting_offset_m[:2]
    ground_track_m = flown.position_m * [1.0, 1.0, 0.0]
    assert np.max(distance_to_polyline(np.column_stack([centres_m, np.zeros(len(centres_m))]), ground_track_m)) < 0.05


def _homed_where_it_is(rdcr: Cli, client: CoordinatorClient, fleet: HilFleet, robot: Robot) -> None:
    """Every winch homed: those that are not, at the length the plant's true pose gives (the test may run alone)."""
    data = status(client)
    unhomed = {(t["name"], w["winch"]) for t in data["trucks"] for w in t["winches"] if not w["homed"]}
    if not unhomed:
        return
    lengths = inverse_kinematics(robot, fleet.plant_position_m())[0]
    for pair, length_m in zip(robot.pairs, lengths, strict=True):
        if (pair.truck, pair.winch) in unhomed:
            code, payload = rdcr("home", pair.key, f"{length_m:.6f}")
            assert code == 0, payload
    wait_status(client, lambda d: all(w["homed"] for t in d["trucks"] for w in t["winches"]), 60.0, "homed")
