"""The coordinator's coverage recorder: what a scan's camera saw goes into the site map, frame by frame along the
estimated path, and a capture that names no camera of the robot, or would put it underground, is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from coordinator.errors import InputError, Refusal
from coordinator.model.robot import load_robot
from coordinator.model.site import load_site
from coordinator.service.coverage_recorder import CoverageRecorder, check_capture
from coordinator.service.estimator import FusedState
from coordinator.sitemap.store import SiteMap, seen_ground
from firmware_host import wire as p

ROOT = Path(__file__).resolve().parent.parent
ROBOT = load_robot(ROOT / "examples" / "paper-triangle.toml")
SITE = load_site(ROOT / "examples" / "site-paper.toml")
CAMERA = ROBOT.cameras[0]
Z_M = 7.5


class Flight:
    """A platform flying a straight line at 0.5 m/s, stopping at its end; the move runs until ``land()``."""

    def __init__(self, start_m: tuple[float, float], end_m: tuple[float, float]) -> None:
        self.start_m, self.end_m = np.array(start_m), np.array(end_m)
        self.time_s = 0.0
        self.move_id: str | None = "m1"
        self.state: FusedState | None = None

    def at(self, fraction: float, speed_mps: float) -> None:
        xy = self.start_m + fraction * (self.end_m - self.start_m)
        direction = (self.end_m - self.start_m) / np.linalg.norm(self.end_m - self.start_m)
        self.time_s += 0.1
        self.state = FusedState(self.time_s, np.array([*xy, Z_M]), np.array([*(speed_mps * direction), 0.0]), 0.0,
                                tuple(ROBOT.keys), np.zeros(3), np.zeros(3))


@pytest.fixture
def site_map(tmp_path: Path) -> SiteMap:
    with SiteMap(tmp_path / "map.sqlite", SITE) as opened:
        yield opened


def test_a_capture_records_footprints_along_the_path_until_its_move_ends(site_map: SiteMap):
    flight = Flight((-10.0, 0.0), (10.0, 0.0))
    recorder = CoverageRecorder(site_map, lambda: flight.state, lambda: flight.move_id)
    capture = p.ScanCapture(CAMERA.name, frame_spacing_m=4.0)
    recorder.begin("m1", check_capture(capture, ROBOT.cameras, np.array([[0.0, 0.0, Z_M]])), capture)
    for fraction in np.linspace(0.0, 1.0, 201):
        flight.at(float(fraction), 0.5 if fraction < 1.0 else 0.0)
        recorder.tick()
    flight.move_id = None  # the move is done: the capture ends, and records nothing more
    recorder.tick()
    flight.at(1.0, 0.0)
    recorder.tick()
    records = site_map.coverage()
    assert recorder.status() == {"capture": None, "frames_recorded": len(records), "error": ""}
    # 20 m at one frame per 4 m: frames at 0, 4, ..., 20 m (the last where it came to rest).
    assert len(records) == 6
    height_m = CAMERA.optical_centre_height_m(Z_M)
    assert all(record.camera == CAMERA.name for record in records)
    assert records[0].ground_sample_distance_m == pytest.approx(CAMERA.ground_sample_distance_m(height_m))
    width_m, _ = CAMERA.footprint_size_m(height_m)
    first = shapely.Polygon(CAMERA.footprint_m(height_m) + np.array([-10.0, 0.0]))
    assert records[0].footprint.equals_exact(shapely.normalize(first), 1e-3)
    # Together the frames see the whole strip the camera swept, and nothing beyond its footprint's reach.
    strip = shapely.box(-10.0, -1.0, 10.0, 1.0)
    assert seen_ground(records).contains(strip)
    assert seen_ground(records).bounds[2] <= 10.0 + width_m  # the footprint is about the camera, not beyond


def test_a_frame_is_recorded_where_the_platform_rests_at_a_corner(site_map: SiteMap):
    flight = Flight((0.0, 0.0), (5.0, 0.0))
    recorder = CoverageRecorder(site_map, lambda: flight.state, lambda: flight.move_id)
    capture = p.ScanCapture(CAMERA.name, frame_spacing_m=4.0)
    recorder.begin("m1", CAMERA, capture)
    flight.at(0.0, 0.5)
    recorder.tick()
    flight.at(0.5, 0.0)  # 2.5 m on, at rest: short of the spacing, but a corner's frame is due
    recorder.tick()
    assert len(site_map.coverage()) == 2


def test_a_capture_of_another_move_records_nothing(site_map: SiteMap):
    flight = Flight((0.0, 0.0), (5.0, 0.0))
    flight.move_id = "m2"
    recorder = CoverageRecorder(site_map, lambda: flight.state, lambda: flight.move_id)
    recorder.begin("m1", CAMERA, p.ScanCapture(CAMERA.name, frame_spacing_m=1.0))
    flight.at(0.0, 0.5)
    recorder.tick()  # move m1 is not running (m2 is): its capture ends without a frame
    assert site_map.coverage() == [] and recorder.status()["capture"] is None


def test_a_capture_naming_no_camera_of_the_robot_or_putting_it_underground_is_refused():
    with pytest.raises(InputError, match=r"capture camera 'thermal9' is not a camera of the robot file.*nadir"):
        check_capture(p.ScanCapture("thermal9", 1.0), ROBOT.cameras, np.array([[0.0, 0.0, Z_M]]))
    with pytest.raises(Refusal, match="must be above it"):
        check_capture(p.ScanCapture(CAMERA.name, 1.0, ground_z_m=8.0), ROBOT.cameras, np.array([[0.0, 0.0, Z_M]]))
    with pytest.raises(ValueError, match="not a finite number"):
        p.ScanCapture(CAMERA.name, 1.0, ground_z_m=float("nan"))
