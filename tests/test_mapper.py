"""The live map: a rendered scan's mosaic matches the ground image, registration takes out an injected pose error,
bad frames are dropped and counted without touching the mosaic, a SIGKILL leaves consistent tiles, and the
GeoTIFF and the XYZ tiles agree with the mosaic where they say they are."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from helpers.mapping import HEIGHT_M, example_site, mapper, nadir, two_pass_scan
from pyproj import Transformer

from coordinator.errors import Refusal
from coordinator.mapper.export import utm_crs, write_geotiff, write_xyz_tiles
from coordinator.mapper.mapper import DROP_REASONS, Dropped, Frame, Placement
from coordinator.mapper.mosaic import MANIFEST, TiledMosaic
from coordinator.mapper.quality import checkpoint_offsets_px, rms_px, seam_offsets_px

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> tuple:
    """A two-pass scan of the example site mapped from its estimated poses: the mapper, frames, placements."""
    camera = nadir()
    frames = two_pass_scan(camera, spacing_m=2.0)
    mapped = mapper(tmp_path_factory.mktemp("scan"), camera)
    placements = [mapped.add_frame(Frame(camera.name, f.time_s, f.image), f.estimated_position_m) for f in frames]
    mapped.commit()
    return mapped, camera, frames, placements


@pytest.mark.timeout(60)
def test_a_scans_mosaic_matches_the_ground_image_and_its_seams(scan: tuple) -> None:
    mapped, camera, frames, placements = scan
    assert all(isinstance(p, Placement) for p in placements)
    assert sum(p.registered for p in placements) >= len(placements) - 1  # all but the first
    _, ground = example_site()
    offsets = checkpoint_offsets_px(mapped, ground)
    measured = offsets[np.all(np.isfinite(offsets), axis=1)]
    assert len(measured) >= 100
    assert rms_px(offsets) <= 2.0
    seams = [seam_offsets_px(mapped, camera, (a.image, pa.position_m), (b.image, pb.position_m))
             for a, b, pa, pb in zip(frames, frames[1:], placements, placements[1:], strict=False)]
    seam = np.concatenate([s for s in seams if len(s)])
    assert np.isfinite(seam).all(axis=1).sum() >= 40
    assert rms_px(seam) <= 2.0
    # placed where the truth is, not where the estimate was: the correction moves towards the true position
    true_error = [np.linalg.norm(np.asarray(p.position_m[:2]) - f.true_position_m[:2])
                  for p, f in zip(placements[1:], frames[1:], strict=True)]
    assert np.mean(true_error) < 2 * mapped.mosaic.grid.resolution_m


@pytest.mark.timeout(60)
def test_registration_takes_out_an_injected_pose_error(tmp_path: Path) -> None:
    camera = nadir(480, 270)
    frames = two_pass_scan(camera, spacing_m=2.0)[:2]
    error = np.array([0.04, -0.03, 0.0])
    results = {}
    for name, options in {"registered": {}, "bounded": {"max_correction_m": 0.02}}.items():
        mapped = mapper(tmp_path / name, camera, **options)
        first = mapped.add_frame(Frame(camera.name, frames[0].time_s, frames[0].image), frames[0].true_position_m)
        assert first.fallback == "no_overlap"
        results[name] = mapped.add_frame(Frame(camera.name, frames[1].time_s, frames[1].image),
                                         frames[1].true_position_m + error)
    placed = results["registered"]
    assert placed.registered
    assert np.allclose(placed.correction_m, -error[:2], atol=0.004)
    assert np.allclose(placed.position_m, frames[1].true_position_m, atol=0.004)
    bounded = results["bounded"]  # a correction beyond the bound: placed from the pose, the reason given
    assert not bounded.registered and bounded.fallback == "too_large" and bounded.correction_m == (0.0, 0.0)


@pytest.mark.timeout(60)
def test_a_featureless_ground_falls_back_to_the_pose(tmp_path: Path) -> None:
    camera = nadir(480, 270)
    mapped = mapper(tmp_path, camera)
    flat = np.full((270, 480, 3), 120, np.uint8)
    mapped.add_frame(Frame(camera.name, 1.0e9, flat), [0.0, 0.0, HEIGHT_M])
    second = mapped.add_frame(Frame(camera.name, 1.0e9 + 1.0, flat), [1.0, 0.0, HEIGHT_M])
    assert not second.registered and second.fallback in ("not_converged", "low_correlation")
    assert mapped.stats.fallbacks[second.fallback] == 1


@pytest.mark.timeout(60)
def test_bad_frames_are_dropped_counted_and_leave_the_mosaic(tmp_path: Path) -> None:
    camera = nadir(480, 270)
    frame = two_pass_scan(camera, spacing_m=20.0)[0]
    mapped = mapper(tmp_path, camera)
    mapped.add_frame(Frame(camera.name, frame.time_s, frame.image), frame.true_position_m)
    mapped.commit()
    before = mapped.mosaic.raster()
    jpeg = cv2.imencode(".jpg", frame.image[..., ::-1])[1].tobytes()
    good, t0 = frame.true_position_m, frame.time_s
    cases = [
        (Frame("thermal", t0 + 1, frame.image), good, None, "unknown_camera"),
        (Frame(camera.name, math.nan, frame.image), good, None, "bad_time"),
        (Frame(camera.name, -5.0, frame.image), good, None, "bad_time"),
        (Frame(camera.name, t0 + 60, frame.image), good, t0, "future_time"),
        (Frame(camera.name, t0, frame.image), good, None, "out_of_order"),
        (Frame(camera.name, t0 + 1, frame.image), [math.nan, 0.0, HEIGHT_M], None, "bad_position"),
        (Frame(camera.name, t0 + 1, frame.image), [0.0, 0.0], None, "bad_position"),
        (Frame(camera.name, t0 + 1, frame.image), [0.0, 0.0, 0.35], None, "bad_position"),
        (Frame(camera.name, t0 + 1, jpeg[: len(jpeg) // 2]), good, None, "corrupt_frame"),
        (Frame(camera.name, t0 + 1, os.urandom(5000)), good, None, "corrupt_frame"),
        (Frame(camera.name, t0 + 1, frame.image.astype(np.float32)), good, None, "corrupt_frame"),
        (Frame(camera.name, t0 + 1, frame.image[:100]), good, None, "wrong_size"),
        (Frame(camera.name, t0 + 1, frame.image), [900.0, 900.0, HEIGHT_M], None, "outside_map"),
    ]
    for bad, position, now_s, reason in cases:
        result = mapped.add_frame(bad, position, now_s=now_s)
        assert isinstance(result, Dropped) and result.reason == reason, (reason, result)
        assert result.detail
    assert {reason for *_, reason in cases} <= set(DROP_REASONS)
    mapped.commit()
    after = mapped.mosaic.raster()
    assert np.array_equal(before[0].pixels, after[0].pixels) and np.array_equal(before[1], after[1])
    expected = {reason: sum(case[-1] == reason for case in cases) for *_, reason in cases}
    assert dict(mapped.stats.dropped) == expected
    assert dict(mapper(tmp_path, camera).stats.dropped) == expected  # kept in the manifest
    whole = mapped.add_frame(Frame(camera.name, t0 + 1, jpeg), good)  # the same frame, whole, as a JPEG
    assert isinstance(whole, Placement)


_CHILD = """
import sys
from pathlib import Path
from helpers.mapping import mapper, nadir, two_pass_scan
from coordinator.mapper.mapper import Frame
camera = nadir(320, 180)
mapped = mapper(Path(sys.argv[1]), camera, checkpoint_s=1e-6)
for index, frame in enumerate(two_pass_scan(camera, spacing_m=0.5) * 50):
    mapped.add_frame(Frame(camera.name, 1.0e9 + index, frame.image), frame.estimated_position_m)
"""


@pytest.mark.timeout(90)
def test_a_sigkill_leaves_a_whole_mosaic_of_the_frames_committed(tmp_path: Path) -> None:
    directory = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'tests'}"}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(directory)], env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if TiledMosaic(directory).state.get("placed", 0) >= 8:
                    break
            except Exception:
                pass
            time.sleep(0.05)
        time.sleep(0.137)  # somewhere in the middle of a frame or a commit
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(10)
    reopened = TiledMosaic(directory)
    placed = reopened.state["placed"]
    assert placed >= 8
    named = json.loads((directory / MANIFEST).read_text())["tiles"].values()
    assert sorted(named) == sorted(p.name for p in (directory / "tiles").iterdir())  # no file of a lost commit
    value, weight = reopened.raster()
    # the same frames again, uninterrupted: the same mosaic (a whole one: no frame half in)
    camera = nadir(320, 180)
    replay = mapper(tmp_path / "replay", camera, checkpoint_s=3600.0)
    for index, frame in enumerate((two_pass_scan(camera, spacing_m=0.5) * 50)[:placed]):
        replay.add_frame(Frame(camera.name, 1.0e9 + index, frame.image), frame.estimated_position_m)
    replay_value, replay_weight = replay.mosaic.raster()
    assert np.array_equal(weight, replay_weight)
    assert np.array_equal(value.pixels, replay_value.pixels)


@pytest.mark.timeout(60)
def test_the_geotiff_and_the_tiles_agree_with_the_mosaic(scan: tuple, tmp_path: Path) -> None:
    mapped, *_ = scan
    site, _ = example_site()
    raster, weight = mapped.mosaic.raster()
    path = write_geotiff(mapped.mosaic, site.frame, tmp_path / "map.tif")
    count = write_xyz_tiles(mapped.mosaic, site.frame, tmp_path / "tiles")
    assert count > 10
    rng = np.random.default_rng(1)
    column, row = np.nonzero(weight.T > 0.5)
    pick = rng.choice(len(column), 200, replace=False)
    x_m, y_m = mapped.mosaic.grid.site_of(column[pick], row[pick])
    expected = raster.sample(x_m[:, None].astype(np.float32), y_m[:, None].astype(np.float32))[:, 0].astype(float)
    latitude, longitude, _ = site.frame.to_geodetic(np.column_stack([x_m, y_m, np.zeros_like(x_m)]))
    with rasterio.open(path) as dataset:
        assert dataset.crs.to_epsg() == utm_crs(site.frame).to_epsg() == 32632  # Bern: UTM zone 32 north
        assert dataset.count == 4
        easting, northing = Transformer.from_crs("EPSG:4326", dataset.crs, always_xy=True).transform(longitude,
                                                                                                      latitude)
        bands = dataset.read()
        rows_cols = [dataset.index(e, n) for e, n in zip(easting, northing, strict=True)]
    in_tiff = np.array([bands[:, r, c] for r, c in rows_cols], dtype=float)
    assert np.all(in_tiff[:, 3] == 255)
    assert np.median(np.abs(in_tiff[:, :3] - expected)) < 6.0
    zoom = max(int(p.name) for p in (tmp_path / "tiles").iterdir())
    scale = 256 * 2**zoom
    tile_x = (longitude + 180.0) / 360.0 * scale
    tile_y = (1.0 - np.log(np.tan(np.radians(latitude)) + 1.0 / np.cos(np.radians(latitude))) / math.pi) / 2 * scale
    in_tiles = []
    for u, v in zip(tile_x, tile_y, strict=True):
        png = cv2.imread(str(tmp_path / "tiles" / str(zoom) / str(int(u // 256)) / f"{int(v // 256)}.png"),
                         cv2.IMREAD_UNCHANGED)
        in_tiles.append(png[int(v % 256), int(u % 256)][[2, 1, 0, 3]])
    in_tiles = np.array(in_tiles, dtype=float)
    assert np.all(in_tiles[:, 3] == 255)
    assert np.median(np.abs(in_tiles[:, :3] - expected)) < 12.0  # a coarser pixel than the mosaic's


@pytest.mark.timeout(30)
def test_an_empty_mosaic_is_not_exported(tmp_path: Path) -> None:
    site, _ = example_site()
    empty = mapper(tmp_path, nadir(480, 270))
    with pytest.raises(Refusal, match="nothing has been mapped"):
        write_geotiff(empty.mosaic, site.frame, tmp_path / "map.tif")
