"""The live map: each camera frame georeferenced from the platform's estimated position, orthorectified, registered
against the mosaic so far and blended into it (docs/mapping.md).

A frame is placed from the position the caller gives for its capture time (the estimator's, interpolated: the
mapper never sees the truth) with the platform level (it hangs level; a small tilt shows as an offset that
registration takes out). Orthorectification maps every mosaic pixel of the frame's ground footprint to the frame
(``Camera.project_m`` of its ground point: flat ground at ``ground_z_m`` or the height map) and samples it
bilinearly; the blend weight falls from 1 in the frame's middle to 0 at its edges (feathered seams). Registration
aligns the new frame to the mosaic where both have seen the ground: ECC (OpenCV's enhanced correlation
coefficient, translation only) at half, then full resolution on the overlap's grey levels. Its correction is
kept only when the correlation reaches ``min_correlation`` and the shift is at most ``max_correction_m``; else the
frame is placed from its pose alone, the reason counted. Bad input is dropped with a counted reason and never
touches the mosaic.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from coordinator.errors import InputError
from coordinator.mapper.mosaic import MosaicGrid, TiledMosaic
from coordinator.model import limits
from coordinator.model.camera import Camera
from coordinator.model.ground_image import MAP_STEP_PX, GroundRaster, interpolated_map
from coordinator.model.limits import Range

RESOLUTION_M = Range(0.0005, 1.0, "m")
MAX_CORRECTION_M = Range(0.0, 5.0, "m")
CORRELATION = Range(0.0, 1.0, "")
MAP_STEP = Range(1.0, 256.0, "px")
# A frame timed more than this ahead of the caller's clock is dropped (as the site map's track points).
FUTURE_SKEW_S = 5.0
# The optical centre must be at least this high above the ground for a frame to be placed.
MIN_HEIGHT_M = 0.2
# Registration needs the mosaic to have seen at least this share of the new frame's footprint.
MIN_OVERLAP = 0.1
# The registration window: at most this many mosaic pixels along each side (the overlap's middle).
MAX_REGISTRATION_PX = 512
# Samples along each image edge when the footprint's bounding box is found.
_EDGE_SAMPLES = 17
# Orthorectification maps are exact this many pixels apart over a height map (else MAP_STEP_PX), by default.
_RELIEF_MAP_STEP_PX = 2
_ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
DROP_REASONS = ("unknown_camera", "bad_time", "future_time", "out_of_order", "bad_position", "corrupt_frame",
                "wrong_size", "outside_map")


@dataclass(frozen=True)
class Frame:
    """One camera frame: its camera's name, capture time (UNIX seconds, mid-exposure) and image: encoded bytes
    (JPEG or PNG, decoded to RGB) or pixels (rows, cols) or (rows, cols, 3) uint8, RGB."""

    camera: str
    capture_time_s: float
    image: bytes | np.ndarray


@dataclass(frozen=True)
class Placement:
    """Where a frame went: the position it was placed from, the registration's correction (site metres, added to
    the position) and whether it was applied, with the reason when not."""

    position_m: tuple[float, float, float]
    correction_m: tuple[float, float]
    registered: bool
    correlation: float | None
    fallback: str = ""  # no_overlap, not_converged, low_correlation, too_large
    window_px: tuple[int, int, int, int] = (0, 0, 0, 0)  # column, row, cols, rows in the mosaic


@dataclass(frozen=True)
class Dropped:
    """A frame not placed: the reason (one of DROP_REASONS) and what was wrong."""

    reason: str
    detail: str


@dataclass
class MapperStats:
    """What the mapper did: frames placed, registered, fallbacks and drops by reason."""

    placed: int = 0
    registered: int = 0
    fallbacks: Counter = field(default_factory=Counter)
    dropped: Counter = field(default_factory=Counter)
    last_time_s: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The counters as JSON data."""
        return {"placed": self.placed, "registered": self.registered, "fallbacks": dict(self.fallbacks),
                "dropped": dict(self.dropped), "last_time_s": self.last_time_s}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MapperStats:
        """The counters a mosaic's manifest kept."""
        return cls(int(data.get("placed", 0)), int(data.get("registered", 0)), Counter(data.get("fallbacks", {})),
                   Counter(data.get("dropped", {})), dict(data.get("last_time_s", {})))


def grey_levels(pixels: np.ndarray) -> np.ndarray:
    """Grey levels (rows, cols) float32 of an image (rows, cols) or (rows, cols, 1 or 3 channels, RGB)."""
    pixels = pixels.astype(np.float32)
    if pixels.ndim == 2:
        return pixels
    return cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY) if pixels.shape[2] == 3 else pixels[..., 0]


def decode_image(image: bytes | np.ndarray) -> np.ndarray | None:
    """The frame's pixels (RGB or grey, uint8), None when the bytes are not a whole JPEG or PNG."""
    if isinstance(image, np.ndarray):
        return image if image.dtype == np.uint8 and image.ndim in (2, 3) else None
    data = bytes(image)
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return None  # a JPEG cut short: OpenCV would fill its missing rows with grey
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if decoded is None or decoded.dtype != np.uint8:
        return None
    if decoded.ndim == 3:
        return cv2.cvtColor(decoded, cv2.COLOR_BGRA2RGB if decoded.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return decoded


class Mapper:
    """Frames of the robot's cameras into the tiled mosaic in ``directory`` (made, or continued where it was)."""

    def __init__(self, directory: Path, cameras: tuple[Camera, ...], extent_m: tuple[float, float, float, float],
                 resolution_m: float, *, heights: GroundRaster | None = None, ground_z_m: float = 0.0,
                 channels: int = 3, max_correction_m: float = 0.05, min_correlation: float = 0.7,
                 checkpoint_s: float = 2.0, map_step_px: int | None = None) -> None:
        resolution = RESOLUTION_M.check(float(resolution_m), "mosaic resolution_m")
        for value in extent_m:
            limits.COORDINATE_M.check(float(value), "mosaic extent_m")
        if channels not in (1, 3):
            raise InputError(f"mosaic channels: expected 1 or 3, got {channels}")
        self.cameras = {camera.name: camera for camera in cameras}
        self.mosaic = TiledMosaic(Path(directory), MosaicGrid.covering(extent_m, resolution), channels)
        self.heights, self.ground_z_m = heights, float(ground_z_m)
        self.max_correction_m = MAX_CORRECTION_M.check(float(max_correction_m), "max_correction_m")
        self.min_correlation = CORRELATION.check(float(min_correlation), "min_correlation")
        self.checkpoint_s = limits.DURATION_S.check(float(checkpoint_s), "checkpoint_s")
        default_step = MAP_STEP_PX if heights is None else _RELIEF_MAP_STEP_PX
        self.map_step_px = int(MAP_STEP.check(float(map_step_px or default_step), "map_step_px"))
        self.stats = MapperStats.from_dict(self.mosaic.state)
        self._last_commit = time.monotonic()

    # ------------------------------------------------------------------------------------ input

    def _drop(self, reason: str, detail: str) -> Dropped:
        self.stats.dropped[reason] += 1
        return Dropped(reason, detail)

    def _check(self, frame: Frame, position_m: np.ndarray, now_s: float | None) -> Dropped | np.ndarray:
        """The frame's pixels, or why it is dropped."""
        camera = self.cameras.get(frame.camera)
        if camera is None:
            return self._drop("unknown_camera", f"no camera {frame.camera!r} (cameras: {', '.join(self.cameras)})")
        time_s = frame.capture_time_s
        if not (isinstance(time_s, int | float) and math.isfinite(time_s) and time_s > 0.0):
            return self._drop("bad_time", f"capture time {time_s!r} is not a finite, positive UNIX time")
        if now_s is not None and time_s > now_s + FUTURE_SKEW_S:
            return self._drop("future_time", f"capture time {time_s:.3f} s is {time_s - now_s:.1f} s ahead of the "
                                             f"clock (at most {FUTURE_SKEW_S:g} s)")
        last_s = self.stats.last_time_s.get(camera.name)
        if last_s is not None and time_s <= last_s:
            return self._drop("out_of_order", f"capture time {time_s:.3f} s is not after the camera's last frame "
                                              f"({last_s:.3f} s)")
        if position_m.shape != (3,) or not all(limits.COORDINATE_M.contains(float(v)) for v in position_m):
            return self._drop("bad_position", f"position {position_m.tolist()} is not three coordinates within "
                                              f"{limits.COORDINATE_M}")
        height_m = camera.optical_centre_m(position_m)[2] - self._ground_z(position_m)
        if height_m < MIN_HEIGHT_M:
            return self._drop("bad_position", f"the camera is {height_m:.3f} m above the ground (at least "
                                              f"{MIN_HEIGHT_M:g} m)")
        pixels = decode_image(frame.image)
        if pixels is None:
            return self._drop("corrupt_frame", "the image is not a whole JPEG or PNG, nor uint8 pixels")
        width, height = camera.resolution_px
        if pixels.shape[:2] != (height, width) or (pixels.ndim == 3 and pixels.shape[2] != 3):
            return self._drop("wrong_size", f"image {'x'.join(map(str, pixels.shape))}, camera {camera.name} gives "
                                            f"{height}x{width} (x3 for colour)")
        return pixels

    def _ground_z(self, position_m: np.ndarray) -> float:
        if self.heights is None:
            return self.ground_z_m
        return float(self.heights.height_m(np.array([[position_m[0]]]), np.array([[position_m[1]]]))[0, 0])

    # ------------------------------------------------------------------------------------ geometry

    def footprint_outline_px(self, camera: Camera, position_m: np.ndarray) -> np.ndarray:
        """The image's outline on the ground (K, 2) in mosaic pixel coordinates (column, row), the control point at
        ``position_m`` (level)."""
        width, height = camera.resolution_px
        along = np.linspace(0.0, 1.0, _EDGE_SAMPLES)
        edge_u = np.concatenate([along, np.ones_like(along), along[::-1], np.zeros_like(along)]) * (width - 1)
        edge_v = np.concatenate([np.zeros_like(along), along, np.ones_like(along), along[::-1]]) * (height - 1)
        rays = camera.rays_m(np.column_stack([edge_u, edge_v]))
        centre = camera.optical_centre_m(position_m)
        depth = (self._ground_z(position_m) - centre[2]) / rays[:, 2]
        return np.column_stack(self.mosaic.grid.pixel_of(centre[0] + depth * rays[:, 0],
                                                         centre[1] + depth * rays[:, 1]))

    def footprint_window(self, camera: Camera, position_m: np.ndarray) -> tuple[int, int, int, int] | None:
        """The mosaic window (column, row, cols, rows) around the frame's footprint, clipped to the grid, with
        room for the largest correction; None when it misses the grid."""
        outline = self.footprint_outline_px(camera, position_m)
        margin = self.max_correction_m / self.mosaic.grid.resolution_m + 2.0
        c0, r0 = (max(0, math.floor(v - margin)) for v in outline.min(axis=0))
        c1 = min(self.mosaic.grid.cols, math.ceil(outline[:, 0].max() + margin))
        r1 = min(self.mosaic.grid.rows, math.ceil(outline[:, 1].max() + margin))
        return (c0, r0, c1 - c0, r1 - r0) if c1 - c0 >= 2 and r1 - r0 >= 2 else None

    def orthorectify(self, camera: Camera, pixels: np.ndarray, position_m: np.ndarray,
                     window: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The frame on the mosaic window's pixels from the control point at ``position_m`` (level): colour
        (rows, cols, channels) uint8 and blend weight (rows, cols) float32, 0 outside the frame."""
        column0, row0, cols, rows = window
        width, height = camera.resolution_px
        feather_px = 0.25 * min(width, height)

        def frame_pixel(column: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            x_m, y_m = self.mosaic.grid.site_of(column0 + column, row0 + row)
            z_m = np.full_like(x_m, self.ground_z_m) if self.heights is None else self.heights.height_m(x_m, y_m)
            uv = camera.project_m(np.stack([x_m, y_m, z_m], axis=-1), position_m)
            u, v = uv[..., 0], uv[..., 1]
            inside = np.minimum(np.minimum(u, (width - 1) - u), np.minimum(v, (height - 1) - v)) / feather_px
            return u, v, np.nan_to_num(inside, nan=-1.0)

        dense = interpolated_map(frame_pixel, cols, rows, self.map_step_px)
        value = cv2.remap(pixels, np.ascontiguousarray(dense[..., :2]), None, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        if value.ndim == 3 and self.mosaic.channels == 1:
            value = cv2.cvtColor(value, cv2.COLOR_RGB2GRAY)
        if value.ndim == 2:
            value = np.repeat(value[..., None], self.mosaic.channels, axis=2)
        return value, np.clip(dense[..., 2], 0.0, 1.0)

    # ------------------------------------------------------------------------------------ registration

    def _registration_window(self, camera: Camera, position_m: np.ndarray, window: tuple[int, int, int, int]
                             ) -> tuple[int, int, int, int] | None:
        """Up to MAX_REGISTRATION_PX square of the footprint the mosaic has seen, about the overlap's middle (found
        at a quarter of the resolution); None when the overlap is less than MIN_OVERLAP of the footprint."""
        column0, row0, cols, rows = window
        _, old_weight = self.mosaic.read(*window)
        seen = old_weight[::4, ::4] > 0.0
        footprint = np.zeros(seen.shape, np.uint8)
        outline = (self.footprint_outline_px(camera, position_m) - (column0, row0)) / 4.0
        cv2.fillPoly(footprint, [np.rint(outline * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
        overlap = seen & (footprint > 0)
        if overlap.sum() < MIN_OVERLAP * max(1, int(footprint.sum())):
            return None
        rows_in, cols_in = np.nonzero(overlap)
        half = MAX_REGISTRATION_PX // 8
        centre_row, centre_col = int(np.median(rows_in)), int(np.median(cols_in))
        r0, r1 = max(rows_in.min(), centre_row - half), min(rows_in.max() + 1, centre_row + half)
        c0, c1 = max(cols_in.min(), centre_col - half), min(cols_in.max() + 1, centre_col + half)
        c1, r1 = min(4 * c1, cols) // 4, min(4 * r1, rows) // 4
        return column0 + 4 * c0, row0 + 4 * r0, 4 * (c1 - c0), 4 * (r1 - r0)

    def _register(self, camera: Camera, pixels: np.ndarray, position_m: np.ndarray,
                  window: tuple[int, int, int, int]) -> tuple[np.ndarray | None, float | None, str]:
        """The shift (columns, rows) by which the new frame's content lies off the mosaic's, its correlation, and
        the reason it is not to be used (empty when it is)."""
        part = self._registration_window(camera, position_m, window)
        if part is None or part[2] < 32 or part[3] < 32:
            return None, None, "no_overlap"
        value, weight = self.orthorectify(camera, pixels, position_m, part)
        old_value, old_weight = self.mosaic.read(*part)
        mask = ((old_weight > 0.0) & (weight > 0.05)).astype(np.uint8)
        reference, moving = grey_levels(old_value), grey_levels(value)
        shift = np.zeros(2, np.float32)
        correlation = 0.0
        try:
            for scale in (0.5, 1.0):
                size = (round(mask.shape[1] * scale), round(mask.shape[0] * scale))
                warp = np.array([[1, 0, shift[0] * scale], [0, 1, shift[1] * scale]], np.float32)
                correlation, warp = cv2.findTransformECC(
                    cv2.resize(reference, size, interpolation=cv2.INTER_AREA),
                    cv2.resize(moving, size, interpolation=cv2.INTER_AREA), warp, cv2.MOTION_TRANSLATION,
                    _ECC_CRITERIA, cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST), 5)
                shift = warp[:, 2] / scale
        except cv2.error:
            return None, None, "not_converged"
        if correlation < self.min_correlation:
            return shift, float(correlation), "low_correlation"
        if float(np.hypot(*shift)) * self.mosaic.grid.resolution_m > self.max_correction_m:
            return shift, float(correlation), "too_large"
        return shift, float(correlation), ""

    # ------------------------------------------------------------------------------------ frames

    def add_frame(self, frame: Frame, position_m: np.ndarray, now_s: float | None = None) -> Placement | Dropped:
        """Place ``frame`` from the control point's estimated position at its capture time (site metres); the
        frame is dropped (counted, the mosaic untouched) when anything about it is wrong. ``now_s``: the
        caller's clock (UNIX seconds), to drop frames timed in the future."""
        position = np.asarray(position_m, dtype=float).reshape(-1)
        checked = self._check(frame, position, now_s)
        if isinstance(checked, Dropped):
            return checked
        camera = self.cameras[frame.camera]
        window = self.footprint_window(camera, position)
        if window is None:
            return self._drop("outside_map", f"the footprint at {position[:2].tolist()} m misses the mosaic's extent "
                                             f"{self.mosaic.grid.extent_m}")
        shift, correlation, fallback = self._register(camera, checked, position, window)
        correction = np.zeros(2)
        if not fallback:
            resolution = self.mosaic.grid.resolution_m
            correction = np.array([-shift[0] * resolution, shift[1] * resolution])  # columns east, rows south
            position = position + np.array([*correction, 0.0])
            self.stats.registered += 1
        else:
            self.stats.fallbacks[fallback] += 1
        value, weight = self.orthorectify(camera, checked, position, window)
        self.mosaic.blend(window[0], window[1], value, weight)
        self.stats.placed += 1
        self.stats.last_time_s[camera.name] = float(frame.capture_time_s)
        if time.monotonic() - self._last_commit >= self.checkpoint_s:
            self.commit()
        return Placement(tuple(float(v) for v in position), (float(correction[0]), float(correction[1])),
                         not fallback, correlation, fallback, window)

    def commit(self) -> None:
        """Write the changed tiles and the counters (also done every ``checkpoint_s`` as frames come)."""
        self.mosaic.commit(self.stats.to_dict())
        self._last_commit = time.monotonic()


__all__ = ["DROP_REASONS", "FUTURE_SKEW_S", "Dropped", "Frame", "Mapper", "MapperStats", "Placement", "decode_image",
           "grey_levels"]
