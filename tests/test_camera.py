"""The robot file's cameras: footprint, pixel size, the blur and frame-rate bounds, and every bad table refused."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from helpers.geometry import EXAMPLES, example_data

from coordinator.errors import InputError, Refusal
from coordinator.model.camera import Camera, find_camera, parse_camera
from coordinator.model.robot import Robot, load_robot, parse_robot, robot_to_dict, save_robot

PINHOLE = {"name": "pinhole", "kind": "visible", "resolution_px": [4000, 3000], "focal_length_mm": 10.0,
           "sensor_size_mm": [12.0, 9.0], "mounting_offset_m": [0.0, 0.0, -0.5], "frame_rate_hz": 5.0,
           "exposure_s": 0.001}


def _camera(**fields: object) -> Camera:
    """The pinhole camera with fields changed (None: left out)."""
    table = {key: value for key, value in {**PINHOLE, **fields}.items() if value is not None}
    return parse_camera(table, "robot.toml", "camera 1")


def _distorted(camera: Camera, slopes: np.ndarray) -> np.ndarray:
    """Brown's radial model written out here: where rays of these slopes (N, 2) land on the image, in pixels
    from its centre."""
    k = [*camera.radial_distortion, 0.0, 0.0, 0.0][:3]
    squared = np.sum(slopes**2, axis=1, keepdims=True)
    return camera.focal_length_px * slopes * (1 + k[0] * squared + k[1] * squared**2 + k[2] * squared**3)


def _rectangle_outline(half_width: float, half_height: float, count: int = 400) -> np.ndarray:
    along = np.linspace(-1.0, 1.0, count)
    ones = np.ones_like(along)
    return np.concatenate([np.column_stack([ones, along]), np.column_stack([along, ones]),
                           np.column_stack([-ones, along]), np.column_stack([along, -ones])]) * [half_width,
                                                                                                  half_height]


def test_a_pinhole_camera_sees_height_times_sensor_over_focal_length() -> None:
    camera = _camera()
    width_m, height_m = camera.footprint_size_m(6.0)
    assert width_m == pytest.approx(6.0 * 12.0 / 10.0) and height_m == pytest.approx(6.0 * 9.0 / 10.0)
    assert camera.ground_sample_distance_m(6.0) == pytest.approx(6.0 * 0.003 / 10.0)  # 3 um pixels
    corners = camera.footprint_m(6.0)
    np.testing.assert_allclose(corners, [[-3.6, -2.7], [3.6, -2.7], [3.6, 2.7], [-3.6, 2.7]])


def test_mounting_offset_and_yaw_move_and_turn_the_footprint() -> None:
    camera = _camera(mounting_offset_m=[1.0, -2.0, -0.5], yaw_deg=90.0)
    corners = camera.footprint_m(6.0)
    np.testing.assert_allclose(corners.mean(axis=0), [1.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(np.ptp(corners, axis=0), [5.4, 7.2], atol=1e-12)  # the width now along y
    assert camera.optical_centre_height_m(7.0, ground_z_m=1.0) == pytest.approx(5.5)
    with pytest.raises(Refusal, match=r"camera pinhole: .* -0.5 m above the ground at z = 0 m"):
        camera.optical_centre_height_m(0.0)


def test_a_field_of_view_is_the_image_edge_ray_whatever_the_distortion() -> None:
    for distortion in ([], [-0.1, 0.02], [0.05]):
        camera = _camera(focal_length_mm=None, sensor_size_mm=None, horizontal_fov_deg=40.0,
                         radial_distortion=distortion)
        edge = _distorted(camera, np.array([[math.tan(math.radians(20.0)), 0.0]]))
        assert edge[0, 0] == pytest.approx(2000.0)  # the edge ray lands on the image's edge
    barrel = _camera(focal_length_mm=None, sensor_size_mm=None, horizontal_fov_deg=40.0, radial_distortion=[-0.1])
    assert barrel.footprint_size_m(5.0)[0] == pytest.approx(10.0 * math.tan(math.radians(20.0)), rel=1e-6)


@pytest.mark.parametrize("distortion", [[], [-0.08, 0.01], [-0.2], [0.1, 0.05], [-0.3, 0.3], [0.2, -0.15, 0.02]])
def test_the_usable_footprint_is_the_largest_rectangle_the_sensor_sees(distortion: list[float]) -> None:
    camera = _camera(radial_distortion=distortion)
    half_width, half_height = camera.usable_half_slopes()
    sensor = np.array([2000.0, 1500.0])
    landed = np.abs(_distorted(camera, _rectangle_outline(half_width, half_height)))
    assert np.all(landed <= sensor * (1 + 1e-6))  # every ray of the rectangle reaches the sensor
    wider = np.abs(_distorted(camera, _rectangle_outline(1.01 * half_width, 1.01 * half_height)))
    assert np.any(wider > sensor)  # and no larger one (of this shape) does
    width_m, height_m = camera.footprint_size_m(8.0)
    assert (width_m, height_m) == pytest.approx((16.0 * half_width, 16.0 * half_height))


def test_barrel_distortion_widens_the_view_and_coarsens_the_edges() -> None:
    pinhole, barrel = _camera(), _camera(radial_distortion=[-0.1])
    assert barrel.footprint_size_m(5.0)[0] > pinhole.footprint_size_m(5.0)[0]
    # The centre pixel is the finest: H / f with barrel distortion; pincushion makes the edges finer.
    assert barrel.ground_sample_distance_m(5.0) == pytest.approx(pinhole.ground_sample_distance_m(5.0))
    assert _camera(radial_distortion=[0.1]).ground_sample_distance_m(5.0) < pinhole.ground_sample_distance_m(5.0)


def test_motion_blur_bounds_the_speed() -> None:
    camera = _camera()
    speed = camera.max_speed_mps(6.0, blur_px=1.0)
    assert speed * camera.exposure_s == pytest.approx(camera.ground_sample_distance_m(6.0))  # one pixel of blur
    assert camera.max_speed_mps(6.0, blur_px=2.0) == pytest.approx(2 * speed)
    assert _camera(exposure_s=0.002).max_speed_mps(6.0) == pytest.approx(speed / 2)  # twice the exposure, half
    assert camera.max_speed_mps(12.0) == pytest.approx(2 * speed)  # twice as high, pixels twice as large
    with pytest.raises(InputError, match="allowed motion blur"):
        camera.max_speed_mps(6.0, blur_px=0.0)


def test_the_frame_rate_bounds_the_speed_for_the_overlap() -> None:
    camera = _camera()
    speed = camera.overlap_speed_mps(5.4, 0.6)
    travelled_m = speed / camera.frame_rate_hz  # between two frames
    assert (5.4 - travelled_m) / 5.4 == pytest.approx(0.6)  # consecutive frames share 60 % of their length
    with pytest.raises(InputError, match=r"overlap: 1 is outside \[0, 0.95\]"):
        camera.overlap_speed_mps(5.4, 1.0)


def test_the_example_cameras_load_and_round_trip(tmp_path: Path, paper_robot: Robot) -> None:
    assert [(c.name, c.kind) for c in paper_robot.cameras] == [("nadir", "visible"), ("thermal", "thermal")]
    nadir = find_camera(paper_robot.cameras, None, "robot.toml")
    assert nadir.name == "nadir" and find_camera(paper_robot.cameras, "thermal", "r").kind == "thermal"
    assert nadir.ground_sample_distance_m(7.2) == pytest.approx(7.2 * 3.45e-6 / 8e-3, rel=1e-3)
    again = parse_robot(robot_to_dict(paper_robot))
    assert again.cameras == paper_robot.cameras and again.model_hash() == paper_robot.model_hash()
    saved = save_robot(paper_robot, tmp_path / "saved.toml")
    assert load_robot(saved).cameras == paper_robot.cameras
    data = robot_to_dict(paper_robot)
    data["camera"][0]["exposure_s"] = 0.004
    assert parse_robot(data).model_hash() != paper_robot.model_hash()  # the cameras are part of the model
    del data["camera"]
    assert parse_robot(data).cameras == ()
    with pytest.raises(InputError, match=r"no camera 'zoom' \(cameras: nadir, thermal\)"):
        find_camera(paper_robot.cameras, "zoom", "robot.toml")
    with pytest.raises(InputError, match="has no \\[\\[camera\\]\\] table"):
        find_camera((), None, "robot.toml")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"kind": "infrared"}, "camera 1 (pinhole).kind: expected one of visible, thermal, got 'infrared'"),
        ({"resolution_px": [4000.5, 3000]}, "resolution_px: expected whole pixel counts"),
        ({"resolution_px": [4000]}, "resolution_px: expected a list of 2 numbers"),
        ({"resolution_px": [8, 3000]}, "resolution_px[0]: 8 is outside [16, 100000] px"),
        ({"horizontal_fov_deg": 40.0}, "give either focal_length_mm with sensor_size_mm, or horizontal_fov_deg"),
        ({"focal_length_mm": None}, "missing field 'focal_length_mm'"),
        ({"sensor_size_mm": [12.0, 12.0]}, "the model needs square pixels"),
        ({"focal_length_mm": -8.0}, "focal_length_mm: -8 is outside (0, 2000] mm"),
        ({"radial_distortion": [0.1, 0.2, 0.3, 0.4]}, "radial_distortion: expected a list of 0 to 3 numbers"),
        ({"radial_distortion": [-0.4]}, "radial_distortion [-0.4] folds the image back on itself"),
        ({"exposure_s": 0.5}, "exposure_s: 0.5 s is longer than the frame period 1 / frame_rate_hz = 0.2 s"),
        ({"frame_rate_hz": 0.0}, "frame_rate_hz: 0 is outside (0, 10000] Hz"),
        ({"mounting_offset_m": [0.0, 0.0]}, "mounting_offset_m: expected [x, y, z]"),
        ({"zoom": 2.0}, "unknown field(s) ['zoom']"),
    ],
)
def test_a_bad_camera_table_names_the_camera_and_the_field(change: dict[str, object], message: str) -> None:
    with pytest.raises(InputError, match=re.escape(message)) as caught:
        _camera(**change)
    assert str(caught.value).startswith("robot.toml: camera 1")


def test_the_robot_file_refuses_duplicate_or_malformed_camera_tables() -> None:
    data = example_data("paper-triangle")
    data["camera"] = [PINHOLE, PINHOLE]
    with pytest.raises(InputError, match="camera 2: duplicate camera name 'pinhole'"):
        parse_robot(data, source="robot.toml")
    data["camera"] = {"name": "pinhole"}
    with pytest.raises(InputError, match=r"robot.toml: camera: expected \[\[camera\]\] tables"):
        parse_robot(data, source="robot.toml")
    assert load_robot(EXAMPLES / "square-4pair.toml").cameras == ()  # a robot file without cameras


@pytest.mark.timeout(30)
def test_projection_is_browns_model_and_rays_invert_it() -> None:
    camera = _camera(radial_distortion=[-0.08, 0.01], yaw_deg=30.0, mounting_offset_m=[0.2, -0.1, -0.5])
    slopes = np.array([[0.0, 0.0], [0.3, -0.2], [-0.5, 0.35]])
    assert np.allclose(camera.pixels_of_slopes(slopes), _distorted(camera, slopes) + camera.principal_point_px)
    assert np.allclose(camera.principal_point_px, [1999.5, 1499.5])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(0.02), -math.sin(0.02)], [0.0, math.sin(0.02), math.cos(0.02)]])
    pixels = np.array([[0.0, 0.0], [1234.5, 2100.25], [3999.0, 2999.0]])
    control_point = np.array([1.0, 2.0, 7.5])
    for attitude in (None, tilt):
        centre = camera.optical_centre_m(control_point, attitude)
        rays = camera.rays_m(pixels, attitude)
        ground = centre + rays * (-centre[2] / rays[:, 2])[:, None]
        assert np.allclose(camera.project_m(ground, control_point, attitude), pixels, atol=1e-4)
    # at no yaw the image is a map: east to the right, north up
    level = _camera()
    east, north = level.project_m(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), np.array([0.0, 0.0, 5.5]))
    assert east[0] > level.principal_point_px[0] and north[1] < level.principal_point_px[1]
    assert np.isnan(level.project_m(np.array([[0.0, 0.0, 9.0]]), np.array([0.0, 0.0, 5.5]))).all()


def test_a_binned_stream_sees_the_same_footprint_with_coarser_pixels() -> None:
    camera = load_robot(EXAMPLES / "paper-triangle.toml").cameras[0]  # 4096 x 3000
    binned = camera.binned(4)
    assert binned.resolution_px == (1024, 750)
    assert binned.footprint_size_m(7.2) == pytest.approx(camera.footprint_size_m(7.2))
    assert binned.ground_sample_distance_m(7.2) == pytest.approx(4 * camera.ground_sample_distance_m(7.2))
    odd = _camera(resolution_px=[1001, 750], focal_length_mm=8.0, sensor_size_mm=[10.01, 7.5]).binned(2)
    assert odd.resolution_px == (500, 375) and odd.sensor_size_mm == pytest.approx((10.0, 7.5))  # what 500 bins see
    for factor in (0, -2, 1.5):
        with pytest.raises(InputError, match="binning must be a whole number"):
            camera.binned(factor)  # type: ignore[arg-type]
