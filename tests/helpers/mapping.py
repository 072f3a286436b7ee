"""The live map's tests: the example site's ground, a small nadir camera, and a scan rendered over it."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from coordinator.mapper.mapper import Mapper
from coordinator.model.camera import Camera, parse_camera
from coordinator.model.ground_image import GroundRaster
from coordinator.model.site import Site, load_site
from hil.camera.render import Renderer
from hil.camera.scan import ScanFrame, scan_frames

EXAMPLES = Path(__file__).resolve().parent.parent.parent / "examples"
HEIGHT_M = 7.5  # the control point's; the camera hangs 0.3 m below it
POSE_SIGMA_M = 0.003


def nadir(width_px: int = 960, height_px: int = 540) -> Camera:
    """The example robot's nadir camera's lens (its field of view and distortion) at another resolution."""
    return parse_camera({"name": "nadir", "kind": "visible", "resolution_px": [width_px, height_px],
                         "horizontal_fov_deg": 82.9, "radial_distortion": [-0.05, 0.01],
                         "mounting_offset_m": [0.0, 0.0, -0.3], "frame_rate_hz": 10.0, "exposure_s": 0.002},
                        "test", "camera")


@functools.cache
def example_site() -> tuple[Site, GroundRaster]:
    """The example site and its ground image."""
    site = load_site(EXAMPLES / "site-paper.toml")
    return site, site.ground_image.load(site.frame)


def mapper(directory: Path, camera: Camera, **options: object) -> Mapper:
    """A mapper over the middle of the example site at about the camera's ground pixel."""
    resolution_m = round(camera.ground_sample_distance_m(HEIGHT_M - 0.3), 4)
    return Mapper(directory, (camera,), (-12.0, -10.0, 12.0, 12.0), resolution_m, **options)


def two_pass_scan(camera: Camera, spacing_m: float = 1.5, seed: int = 5) -> list[ScanFrame]:
    """Two passes along x, 5 m apart, frames every ``spacing_m``, the estimate off by POSE_SIGMA_M."""
    _, ground = example_site()
    waypoints = np.array([[-5.0, 0.0, HEIGHT_M], [5.0, 0.0, HEIGHT_M], [5.0, 5.0, HEIGHT_M], [-5.0, 5.0, HEIGHT_M]])
    passes = [waypoints[:2], waypoints[2:]]
    renderer = Renderer(camera, ground, seed=seed)
    frames: list[ScanFrame] = []
    for index, points in enumerate(passes):
        frames += scan_frames(renderer, points, spacing_m, 0.5, POSE_SIGMA_M, seed=seed + index,
                              start_time_s=1.0e9 + 100.0 * index)
    return frames
