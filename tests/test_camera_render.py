"""The HIL's camera: a known ground pattern lands where the camera model says, motion blur grows with speed, any
image (PNG, JPEG, 16-bit, RGBA, GeoTIFF) renders, and a site file's bad [ground_image] is refused naming why."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
import tomli_w
from pyproj import CRS, Transformer
from rasterio.transform import Affine

from coordinator.errors import InputError
from coordinator.model.camera import Camera, parse_camera
from coordinator.model.geodesy import LocalFrame
from coordinator.model.ground_image import GroundRaster
from coordinator.model.site import load_site, save_site
from hil.camera.render import Renderer
from hil.camera.scan import flight_frames

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PIXEL_M = 0.01
EXTENT_M = (-4.0, -4.0, 4.0, 4.0)
SITE = {"name": "test", "frame": {"origin_latitude_deg": 46.948, "origin_longitude_deg": 7.4474,
                                  "origin_height_m": 590.0},
        "search_area": {"polygon_m": [[-3.0, -3.0], [3.0, -3.0], [3.0, 3.0], [-3.0, 3.0]]}, "truck": [{"name": "t1"}]}


def _camera(exposure_s: float = 0.002, distortion: list[float] | None = None) -> Camera:
    return parse_camera({"name": "cam", "kind": "visible", "resolution_px": [320, 240], "horizontal_fov_deg": 60.0,
                         "radial_distortion": [-0.1, 0.02] if distortion is None else distortion,
                         "mounting_offset_m": [0.05, -0.02, -0.3], "frame_rate_hz": 10.0, "exposure_s": exposure_s},
                        "test", "camera")


def _dots(points_m: np.ndarray, sigma_px: float = 1.5) -> GroundRaster:
    """A black ground with a bright Gaussian dot at each site point."""
    cols = round((EXTENT_M[2] - EXTENT_M[0]) / PIXEL_M)
    image = np.zeros((cols, cols))
    offsets = np.arange(-8, 9)
    for x_m, y_m in points_m:
        centre_column, centre_row = (x_m - EXTENT_M[0]) / PIXEL_M - 0.5, (EXTENT_M[3] - y_m) / PIXEL_M - 0.5
        column, row = round(centre_column), round(centre_row)
        du, dv = np.meshgrid(column + offsets - centre_column, row + offsets - centre_row)
        image[row - 8:row + 9, column - 8:column + 9] += np.exp(-(du**2 + dv**2) / (2 * sigma_px**2))
    return GroundRaster(np.clip(220 * image, 0, 255).astype(np.uint8), EXTENT_M)


def _centroid(frame: np.ndarray, near_px: np.ndarray, half: int = 5) -> np.ndarray:
    column, row = np.rint(near_px).astype(int)
    patch = frame[row - half:row + half + 1, column - half:column + half + 1].astype(float)
    patch = np.clip(patch - np.median(frame), 0.0, None)
    offsets = np.arange(-half, half + 1)
    return np.array([column + np.sum(patch.sum(axis=0) * offsets) / patch.sum(),
                     row + np.sum(patch.sum(axis=1) * offsets) / patch.sum()])


def _tilt(degrees_x: float, degrees_y: float) -> np.ndarray:
    a, b = math.radians(degrees_x), math.radians(degrees_y)
    about_x = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    about_y = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    return about_y @ about_x


def _sloped_heights() -> GroundRaster:
    """A plane rising 0.1 m per metre eastwards, 0.3 m high at x = 0."""
    cols = round((EXTENT_M[2] - EXTENT_M[0]) / PIXEL_M)
    x_m = EXTENT_M[0] + (np.arange(cols) + 0.5) * PIXEL_M
    return GroundRaster(np.tile(0.3 + 0.1 * x_m, (cols, 1)).astype(np.float32), EXTENT_M)


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("attitude", "relief"), [(None, False), (_tilt(1.5, -1.0), False), (None, True)],
                         ids=["level", "tilted", "relief"])
def test_a_ground_pattern_lands_where_the_camera_model_says(attitude: np.ndarray | None, relief: bool) -> None:
    grid = np.arange(-2.0, 2.01, 0.4)
    points = np.array([[x, y] for x in grid for y in grid])
    heights = 0.3 + 0.1 * points[:, 0] if relief else np.zeros(len(points))
    camera = _camera()
    position = np.array([0.13, -0.07, 3.3])
    renderer = Renderer(camera, _dots(points), heights=_sloped_heights() if relief else None, noise_dn=0.0)
    frame = renderer.render(position, attitude=attitude)
    predicted = camera.project_m(np.column_stack([points, heights]), position, attitude)
    inside = np.all((predicted > 8) & (predicted < np.array(camera.resolution_px) - 9), axis=1)
    assert inside.sum() >= 30
    errors = [np.linalg.norm(_centroid(frame, p) - p) for p in predicted[inside]]
    assert max(errors) < 0.25, max(errors)
    # the distortion matters here: a pinhole model alone would put the corner dots pixels away
    pinhole = _camera(distortion=[])
    off = np.linalg.norm(pinhole.project_m(np.column_stack([points, heights]), position, attitude)
                         - predicted, axis=1)[inside]
    assert off.max() > 1.0


@pytest.mark.timeout(30)
def test_motion_blur_grows_with_speed_along_the_motion() -> None:
    camera = _camera(exposure_s=0.02, distortion=[])
    position = np.array([0.0, 0.0, 3.3])
    renderer = Renderer(camera, _dots(np.array([[0.0, 0.0]]), sigma_px=1.0), noise_dn=0.0)
    centre = camera.project_m(np.zeros((1, 3)), position)[0]

    def spread_px(speed_mps: float) -> np.ndarray:
        frame = renderer.render(position, velocity_mps=(speed_mps, 0.0, 0.0)).astype(float)
        column, row = np.rint(centre).astype(int)
        patch = frame[row - 15:row + 16, column - 15:column + 16]
        offsets = np.arange(-15, 16)
        weights_u, weights_v = patch.sum(axis=0), patch.sum(axis=1)
        mean_u, mean_v = (np.sum(w * offsets) / w.sum() for w in (weights_u, weights_v))
        return np.array([np.sum(weights_u * (offsets - mean_u) ** 2) / weights_u.sum(),
                         np.sum(weights_v * (offsets - mean_v) ** 2) / weights_v.sum()])

    still, slow, fast = spread_px(0.0), spread_px(2.0), spread_px(4.0)
    pixels_per_m = camera.focal_length_px / 3.0
    for variance, speed in ((slow, 2.0), (fast, 4.0)):
        length_px = math.sqrt(12.0 * (variance[0] - still[0]))  # a box of length L adds L^2 / 12
        assert length_px == pytest.approx(speed * camera.exposure_s * pixels_per_m, rel=0.1)
        assert variance[1] == pytest.approx(still[1], abs=0.1)  # nothing across the motion
    assert fast[0] > slow[0] > still[0]


@pytest.mark.timeout(30)
def test_a_flown_paths_frames_are_rendered_at_the_true_pose_and_carry_the_estimate() -> None:
    """One frame per metre of a flight logged at 100 Hz, each at its true position and velocity, with the
    estimate of its time; a frame whose time has no estimate is left out."""
    camera = _camera(distortion=[])
    renderer = Renderer(camera, _dots(np.array([[0.0, 0.0], [2.0, 0.5]])), noise_dn=0.0)
    times_s = 1000.0 + np.arange(0.0, 6.0, 0.01)
    positions_m = np.column_stack([0.5 * (times_s - 1000.0), np.zeros_like(times_s), np.full_like(times_s, 3.3)])

    def estimate_m(time_s: float) -> np.ndarray | None:
        return None if time_s < 1001.0 else np.array([0.5 * (time_s - 1000.0) + 0.004, 0.0, 3.3])

    frames = flight_frames(renderer, times_s, positions_m, 1.0, estimate_m)
    assert [round(frame.true_position_m[0], 6) for frame in frames] == [1.0, 2.0]  # 0 m: no estimate; 3 m: beyond
    for frame in frames:
        assert frame.estimated_position_m[0] - frame.true_position_m[0] == pytest.approx(0.004)
        assert frame.velocity_mps == pytest.approx([0.5, 0.0, 0.0])
        assert np.array_equal(frame.image, renderer.render(frame.true_position_m, frame.velocity_mps))


def _site_with(tmp_path: Path, table: dict) -> Path:
    path = tmp_path / "site.toml"
    path.write_text(tomli_w.dumps({**SITE, "ground_image": table}))
    return path


@pytest.mark.timeout(30)
@pytest.mark.parametrize("kind", ["grey.png", "colour.jpg", "rgba.png", "deep.png", "geo.tif"])
def test_any_image_renders(tmp_path: Path, kind: str) -> None:
    rng = np.random.default_rng(3)
    texture = np.clip(cv2.resize(rng.integers(0, 200, (80, 80)).astype(np.float32), (400, 400),
                                 interpolation=cv2.INTER_CUBIC), 0, 200).astype(np.uint8)
    table: dict = {"path": kind, "extent_m": list(EXTENT_M)}
    if kind == "geo.tif":  # 2 cm pixels of the site's UTM zone from site (-4, 4), a dot at site (1, 2)
        frame = LocalFrame(**{key: float(value) for key, value in SITE["frame"].items()})
        crs = CRS.from_epsg(32632)  # UTM zone 32 north: Bern
        latitude, longitude, _ = frame.to_geodetic(np.array([[1.0, 2.0, 0.0], [-4.0, 4.0, 0.0]]))
        easting, northing = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(longitude, latitude)
        image = texture.copy()
        dot_column, dot_row = int((easting[0] - easting[1]) / 0.02), int((northing[1] - northing[0]) / 0.02)
        image[dot_row - 1:dot_row + 2, dot_column - 1:dot_column + 2] = 255
        with rasterio.open(tmp_path / kind, "w", driver="GTiff", width=400, height=400, count=1, dtype="uint8",
                           crs=crs, transform=Affine(0.02, 0.0, easting[1], 0.0, -0.02, northing[1])) as dataset:
            dataset.write(image[None])
        del table["extent_m"]
    elif kind == "colour.jpg":
        cv2.imwrite(str(tmp_path / kind), np.dstack([texture, 255 - texture, texture // 2]))
    elif kind == "rgba.png":
        cv2.imwrite(str(tmp_path / kind), np.dstack([texture, texture, texture, np.full_like(texture, 200)]))
    elif kind == "deep.png":
        cv2.imwrite(str(tmp_path / kind), texture.astype(np.uint16) * 200)
    else:
        cv2.imwrite(str(tmp_path / kind), texture)
    site = load_site(_site_with(tmp_path, table))
    ground = site.ground_image.load(site.frame)
    frame = Renderer(_camera(), ground, seed=1).render([0.0, 0.0, 3.3])
    assert frame.shape[:2] == (240, 320)
    assert frame.std() > 10.0
    if kind == "geo.tif":  # the dot is where its georeference says, on the site frame
        row, column = np.unravel_index(np.argmax(ground.pixels), ground.pixels.shape)
        x_m = ground.extent_m[0] + (column + 0.5) * ground.pixel_size_m[0]
        y_m = ground.extent_m[3] - (row + 0.5) * ground.pixel_size_m[1]
        assert math.hypot(x_m - 1.0, y_m - 2.0) < 0.03


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("table", "message"), [
    ({"path": "missing.png", "extent_m": [-4, -4, 4, 4]}, "no such file"),
    ({"path": "text.png", "extent_m": [-4, -4, 4, 4]}, "not an image GDAL can read"),
    ({"path": "good.png"}, "has no georeference: give extent_m"),
    ({"path": "good.png", "extent_m": [4, -4, -4, 4]}, "must have x_max and y_max at least"),
    ({"path": "good.png", "extent_m": [-4, -4, 4]}, r"expected \[x_min, y_min, x_max, y_max\]"),
    ({"path": "good.png", "extent_m": [-4, -4, 4, 1e9]}, r"extent_m\[3\]: 1e\+09 is outside"),
    ({"path": "good.png", "extent_m": [10, 10, 20, 20]}, "does not overlap the search area"),
    ({"path": "good.png", "extent_m": [-4, -4, 4, "4"]}, "expected a number"),
    ({"path": "", "extent_m": [-4, -4, 4, 4]}, "expected a file name"),
    ({"extent_m": [-4, -4, 4, 4]}, "missing field 'path'"),
    ({"path": "good.png", "extent_m": [-4, -4, 4, 4], "scale": 2}, r"unknown field\(s\) \['scale'\]"),
    ({"path": "good.png", "extent_m": [-4, -4, 4, 4], "height_map": "good.png"}, "expected one band of heights"),
])
def test_a_bad_ground_image_is_refused_naming_why(tmp_path: Path, table: dict, message: str) -> None:
    (tmp_path / "text.png").write_text("not an image")
    cv2.imwrite(str(tmp_path / "good.png"), np.full((20, 20, 3), 128, np.uint8))
    with pytest.raises(InputError, match=re.compile(f"ground_image.*{message}")):
        load_site(_site_with(tmp_path, table))


@pytest.mark.timeout(30)
def test_the_example_site_ground_image_covers_the_search_area() -> None:
    site = load_site(EXAMPLES / "site-paper.toml")
    ground = site.ground_image.load(site.frame)
    x_min, y_min, x_max, y_max = ground.extent_m
    area = site.search_area_m
    assert x_min <= area[:, 0].min() and area[:, 0].max() <= x_max
    assert y_min <= area[:, 1].min() and area[:, 1].max() <= y_max
    assert (EXAMPLES / "ground-paper.jpg").stat().st_size < 2_000_000


@pytest.mark.timeout(30)
def test_a_saved_site_keeps_its_ground_image(tmp_path: Path) -> None:
    site = load_site(EXAMPLES / "site-paper.toml")
    (tmp_path / "elsewhere").mkdir()
    copy = load_site(save_site(site, tmp_path / "elsewhere" / "site.toml"))
    assert copy.ground_image.path.resolve() == (EXAMPLES / "ground-paper.jpg").resolve()
    assert copy.ground_image.extent_m == site.ground_image.extent_m == (-28.0, -17.0, 28.0, 31.0)
