"""Going to a marker and deploying the daughter robot, on the multi-process HIL.

One fleet (world with the daughter's load model, coordinator with --tether-agent ee, three truck agents, the tether
agent, and the daughter robot's emulator ``hil.daughter`` reporting over Zenoh once on the ground) serves the tests
of this module, in order: a marker made with `rdcr mark`, `rdcr goto` refusing an unknown marker and a target out
of the workspace and then moving the platform there; the tether lowering the daughter to the ground, its reports
stored as a track in the coordinator's site map (a survivor it finds as a marker), drawn and exported; reports
of an unregistered robot or from the future dropped and counted.
"""

from __future__ import annotations

import itertools
import json
import re
import time

import numpy as np
import pytest
from helpers.tether import SITE_FILE, home_tether, tether_fleet
from helpers.waiting import wait_for

from coordinator.cli.main import run
from coordinator.sitemap.store import DROP_REASONS, SiteMap
from coordinator.zenoh_session import open_session
from firmware_host import wire as p
from firmware_host.wire.key_file import load_keyring
from hil.daughter import DaughterConfig, DaughterPath
from hil.fleet import TIMING_REFUSALS, HilFleet, wait_status

pytestmark = pytest.mark.hil

MARKER_XY_M = (1.5, 1.0)
HEIGHT_M = 2.0  # the marker is on the ground: goto's default clearance
LOWER_M = 1.7  # 0.5 m docked + 1.7 m > 2 m: the daughter reaches the ground
PATH = DaughterPath(seed=7, speed_mps=0.25, legs=3, leg_m=(0.4, 0.8))
# The survivor at the path's second corner: the daughter passes through it.
SURVIVOR_M = tuple(float(v) for v in np.asarray(MARKER_XY_M) + PATH.waypoints_m()[2])
# The coordinator's estimate against the plant's truth, and the touchdown point against the marker.
PLACED_WITHIN_M = 0.01


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    daughter = DaughterConfig(robot="d1", path=PATH, survivor_m=SURVIVOR_M)
    with tether_fleet(tmp_path_factory.mktemp("daughter"), "daughter-test", daughter=daughter) as (fleet, client):
        yield fleet, client


def _rdcr(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = run(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def _fleet_flags(fleet: HilFleet) -> list[str]:
    return ["--site-name", fleet.site_name, "--connect", fleet.endpoint, "--keys", str(fleet.key_path),
            "--map", str(fleet.site_map_path)]


def _without_numbers(text: str) -> str:
    return re.sub(r"-?\d+(\.\d+)?", "#", text)


@pytest.mark.timeout(240)
def test_goto_moves_the_platform_above_a_marker_made_with_rdcr_mark(fleet, capsys, monkeypatch):
    fleet, client = fleet
    for name in ("RDCR_MAP", "RDCR_SITE", "RDCR_CONNECT", "RDCR_KEYS"):
        monkeypatch.delenv(name, raising=False)
    site_map = str(fleet.site_map_path)
    code, out, err = _rdcr(capsys, "mark", *map(str, MARKER_XY_M), "--kind", "void", "--note", "open void",
                           "--site", str(SITE_FILE), "--map", site_map, "--json")
    assert code == 0, err
    assert json.loads(out)["marker"]["name"] == "M1"
    assert _rdcr(capsys, "map", "robot", "d1", "--map", site_map)[0] == 0

    code, _, err = _rdcr(capsys, "goto", "M7", *_fleet_flags(fleet))
    assert code == 2 and "unknown marker 'M7'" in err and "(markers: M1)" in err, err
    wait_status(client, lambda data: data["ready"], 60.0, "the fleet ready to move")
    # Above the poles: the coordinator refuses it as it refuses the same `rdcr move`.
    code, out, err = _rdcr(capsys, "goto", "M1", "--height", "12", *_fleet_flags(fleet), "--json")
    assert code == 3, err
    moved = _rdcr(capsys, "move", *map(str, MARKER_XY_M), "12", *_fleet_flags(fleet)[:-2], "--json")
    assert moved[0] == 3
    goto_error, move_error = json.loads(out)["error"], json.loads(moved[1])["error"]
    assert goto_error["code"] == move_error["code"] == "refused_path"
    assert _without_numbers(goto_error["message"]) == _without_numbers(move_error["message"])

    for _ in range(3):  # a start a loaded machine refuses for timing alone is tried again
        wait_status(client, lambda data: data["ready"], 60.0, "the fleet ready to move")
        code, out, err = _rdcr(capsys, "goto", "m1", *_fleet_flags(fleet), "--speed", "0.5", "--wait", "--json")
        if code == 0 or not any(kind in err for kind in TIMING_REFUSALS):
            break
    assert code == 0, err
    result = json.loads(out)
    assert result["marker"]["name"] == "M1" and result["move"]["state"] == "done"
    target_m = np.array([*MARKER_XY_M, HEIGHT_M])
    assert result["target_m"] == pytest.approx(target_m.tolist())
    wait_for(lambda: np.linalg.norm(fleet.plant_position_m() - target_m) < 0.005, 5.0,
             "the plant within 5 mm of the marker at the height")


@pytest.mark.timeout(240)
def test_the_deployed_daughters_reports_are_its_track_and_a_survivor_marker(fleet, capsys, tmp_path):
    fleet, client = fleet
    emulator = fleet.daughter_emulator
    assert emulator is not None and emulator.reports() == []  # hanging: nothing reported
    home_tether(client)
    code, _, err = _rdcr(capsys, "tether", "lower", str(LOWER_M), "--speed", "0.3", "--wait",
                         *_fleet_flags(fleet)[:-2])
    assert code == 0, err
    wait_for(emulator.finished, PATH.duration_s + 30.0, "the daughter at the end of its path", period_s=0.1)
    emulator.stop()
    sent = emulator.reports()
    with SiteMap(fleet.site_map_path) as site_map:
        wait_for(lambda: len(site_map.tracks()["d1"]) == len(sent), 5.0, "every report stored")
        track = site_map.tracks()["d1"]
        markers = site_map.markers()
        reports = site_map.survivor_reports()
        assert site_map.drop_counts() == dict.fromkeys(DROP_REASONS, 0)

    # Every report stored, in the site frame: where the daughter truly was, on its planned path from the marker.
    assert len(sent) >= PATH.duration_s * 4 * 0.8
    touchdown_m = np.asarray(emulator.touchdown_m)
    assert np.linalg.norm(touchdown_m - MARKER_XY_M) < PLACED_WITHIN_M
    planned_m = np.asarray(MARKER_XY_M) + PATH.waypoints_m()
    for point, report in zip(track, sent, strict=True):
        assert point.time_s == report.report.time_utc_s and point.heading_rad == report.report.heading_rad
        xy_m = np.array([point.x_m, point.y_m])
        assert np.linalg.norm(xy_m - report.true_position_m) < PLACED_WITHIN_M
        assert _distance_to_polyline_m(xy_m, planned_m) < 2 * PLACED_WITHIN_M
    assert np.linalg.norm(np.array([track[-1].x_m, track[-1].y_m]) - planned_m[-1]) < 2 * PLACED_WITHIN_M

    # The survivor it found is a marker linked to its report.
    (sighted,) = [report for report in sent if report.report.survivor is not None]
    assert [marker.name for marker in markers] == ["M1", "M2"]
    survivor = markers[1]
    assert survivor.kind == "survivor" and survivor.note == "thermal 0.80: warm body under debris"
    assert np.linalg.norm(np.array(survivor.position_m[:2]) - SURVIVOR_M) < 0.15 + PLACED_WITHIN_M
    assert np.linalg.norm(np.array(survivor.position_m[:2]) - sighted.true_position_m) < PLACED_WITHIN_M
    assert [(report.marker, report.robot_id) for report in reports] == [("M2", "d1")]

    # Drawn and exported: the PNG written, the track a layer of the export with every point.
    site_map_flags = ["--site", str(SITE_FILE), "--map", str(fleet.site_map_path)]
    code, _, err = _rdcr(capsys, "map", "show", "--png", str(tmp_path / "map.png"), *site_map_flags)
    assert code == 0, err
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, _, err = _rdcr(capsys, "map", "export", "--geojson", str(tmp_path / "map.geojson"), *site_map_flags)
    assert code == 0, err
    features = json.loads((tmp_path / "map.geojson").read_text())["features"]
    (line,) = [feature for feature in features if feature["properties"]["layer"] == "track"]
    assert line["properties"]["robot"] == "d1" and len(line["geometry"]["coordinates"]) == len(track)


@pytest.mark.timeout(120)
def test_reports_of_an_unregistered_robot_or_from_the_future_are_dropped_and_counted(fleet, capsys):
    fleet, _ = fleet
    session = open_session(connect=[fleet.endpoint], mode="client")
    try:
        outbox = p.Outbox("tester", keyring=load_keyring(fleet.key_path))
        stranger_key = p.daughter_report_key(fleet.site_name, "d7")
        d1_key = p.daughter_report_key(fleet.site_name, "d1")
        stranger = p.DaughterReport(robot="d7", time_utc_s=time.time(), x_m=0.1, y_m=0.0, heading_rad=0.0)
        future = p.DaughterReport(robot="d1", time_utc_s=time.time() + 60.0, x_m=0.1, y_m=0.0, heading_rad=0.0)

        def counted() -> dict | None:
            # Sent again until counted: the client's routes to the coordinator may take a moment to settle.
            session.put(stranger_key, outbox.pack(stranger_key, stranger))
            session.put(d1_key, outbox.pack(d1_key, future))
            code, out, err = _rdcr(capsys, "map", "info", "--map", str(fleet.site_map_path), "--json")
            assert code == 0, err
            info = json.loads(out)
            return info if info["dropped"]["unknown_robot"] and info["dropped"]["future_time"] else None

        with SiteMap(fleet.site_map_path) as site_map:
            points = len(site_map.tracks()["d1"])
        info = wait_for(counted, 10.0, "both reports dropped and counted", period_s=0.2)
    finally:
        session.close()
    assert "robot 'd7' is not registered (registered: d1)" in info["last_dropped"]["unknown_robot"]["detail"]
    assert "s ahead of this laptop's clock" in info["last_dropped"]["future_time"]["detail"]
    assert info["robots"] == {"d1": points}  # nothing stored
    assert info["markers"]["by_kind"]["survivor"] == 1


def _distance_to_polyline_m(point_m: np.ndarray, corners_m: np.ndarray) -> float:
    """The distance from a point to a polyline of (k, 2) corners."""
    distances = []
    for start, end in itertools.pairwise(corners_m):
        leg = end - start
        along = np.clip(np.dot(point_m - start, leg) / np.dot(leg, leg), 0.0, 1.0)
        distances.append(float(np.linalg.norm(point_m - (start + along * leg))))
    return min(distances)
