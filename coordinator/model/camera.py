"""The end-effector's downward cameras: the robot file's ``[[camera]]`` tables, footprint, pixel size, blur.

A robot file may carry zero or more cameras looking straight down from the end-effector (which never
rotates, so a camera's footprint keeps its orientation in the site frame)::

    [[camera]]
    name = "nadir"                        # unique among the robot's cameras
    kind = "visible"                      # or "thermal"
    resolution_px = [4096, 3000]          # width, height
    focal_length_mm = 8.0                 # with sensor_size_mm (the active area, square pixels) ...
    sensor_size_mm = [14.13, 10.35]
    # horizontal_fov_deg = 32.0           # ... or the image's horizontal field of view instead of both
    radial_distortion = [-0.05, 0.0]      # optional: Brown's k1, k2 (k3), on normalised coordinates
    mounting_offset_m = [0.0, 0.0, -0.3]  # optical centre from the control point, platform frame
    yaw_deg = 0.0                         # optional: the image's width axis from the platform's x, CCW
    frame_rate_hz = 10.0
    exposure_s = 0.002                    # a microbolometer's: its thermal time constant

The model is a pinhole with radial distortion: a ray of slope (x_u, y_u) (undistorted normalised
coordinates) lands on the image at f (x_u, y_u) (1 + k1 r^2 + k2 r^4 + k3 r^6), r = |(x_u, y_u)|, f the
focal length in pixels. The *usable* footprint is the largest centred rectangle, axis-parallel in the image,
whose every point the sensor sees: without distortion the sensor's own rectangle, with barrel distortion
(k1 < 0) bounded by the middles of the sensor's edges, with pincushion by its corners. On flat ground at
height H below the optical centre it is H (2 x_u, 2 y_u) wide, and a pixel covers H / f at the centre (less
or more towards the edges as the distortion stretches the image: ``ground_sample_distance_m`` is the
smallest over the usable rectangle, which bounds the motion blur).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from coordinator.errors import InputError, Refusal
from coordinator.model import limits, validate
from coordinator.model.limits import Range

KINDS = ("visible", "thermal")
RESOLUTION_PX = Range(16.0, 100_000.0, "px")
FOCAL_LENGTH_MM = Range(0.0, 2000.0, "mm", low_open=True)
SENSOR_SIDE_MM = Range(0.0, 200.0, "mm", low_open=True)
HORIZONTAL_FOV_DEG = Range(0.0, 170.0, "deg", low_open=True)
DISTORTION_COEFFICIENT = Range(-10.0, 10.0, "")
FRAME_RATE_HZ = Range(0.0, 10_000.0, "Hz", low_open=True)
EXPOSURE_S = Range(0.0, 10.0, "s", low_open=True)
BLUR_PX = Range(0.0, 1000.0, "px", low_open=True)
OVERLAP = Range(0.0, 0.95, "")
# The motion blur a scan allows by default: one pixel in one exposure.
DEFAULT_BLUR_PX = 1.0
# Pixels this much wider than high (or the other way round) are not square: the model assumes square pixels.
_PIXEL_ASPECT_TOLERANCE = 0.02
# Samples along each sensor edge when the usable rectangle is found, and of the radial distortion's table.
_EDGE_SAMPLES = 401
_RADIAL_SAMPLES = 4001
# A ray steeper than this (normalised slope, about 89.4 degrees off the axis) is not a downward camera's.
_MAX_SLOPE = 100.0
_FIELDS = {"name", "kind", "resolution_px", "focal_length_mm", "sensor_size_mm", "horizontal_fov_deg",
           "radial_distortion", "mounting_offset_m", "yaw_deg", "frame_rate_hz", "exposure_s", "references"}


@dataclass(frozen=True)
class Camera:
    """One downward camera on the end-effector, as its robot file's ``[[camera]]`` table gives it."""

    name: str
    kind: str  # "visible" or "thermal"
    resolution_px: tuple[int, int]  # width, height
    mounting_offset_m: tuple[float, float, float]  # optical centre from the control point, platform frame
    frame_rate_hz: float
    exposure_s: float
    focal_length_mm: float | None = None  # with sensor_size_mm, or None when horizontal_fov_deg is given
    sensor_size_mm: tuple[float, float] | None = None
    horizontal_fov_deg: float | None = None
    radial_distortion: tuple[float, ...] = ()  # k1, k2, k3 (as many as given)
    yaw_deg: float = 0.0  # the image's width axis from the platform's x axis, counter-clockwise seen from above
    references: tuple[str, ...] = ()

    # -------------------------------------------------------------------------------- the lens

    def _scale(self, radius: np.ndarray) -> np.ndarray:
        """1 + k1 r^2 + k2 r^4 + ...: distorted over undistorted radius at undistorted radius ``radius``."""
        squared = np.asarray(radius, dtype=float) ** 2
        return np.ones_like(squared) + sum(k * squared ** (power + 1) for power, k in enumerate(self.radial_distortion))

    def _scale_slope(self, radius: np.ndarray) -> np.ndarray:
        """d(r * scale(r)) / dr: how much the image stretches radially at undistorted radius ``radius``."""
        radius = np.asarray(radius, dtype=float)
        squared = radius**2
        return np.ones_like(squared) + sum((2 * power + 3) * k * squared ** (power + 1)
                                           for power, k in enumerate(self.radial_distortion))

    @property
    def focal_length_px(self) -> float:
        """The focal length in pixels (from the lens and the pixel pitch, or from the horizontal field of view)."""
        width_px = self.resolution_px[0]
        if self.horizontal_fov_deg is not None:
            edge_slope = math.tan(math.radians(self.horizontal_fov_deg) / 2.0)
            return 0.5 * width_px / (edge_slope * float(self._scale(edge_slope)))
        assert self.focal_length_mm is not None and self.sensor_size_mm is not None
        return self.focal_length_mm * width_px / self.sensor_size_mm[0]

    def _sensor_half_extent(self) -> tuple[float, float]:
        """Half the sensor's width and height in distorted normalised coordinates (pixels over f)."""
        focal_px = self.focal_length_px
        return 0.5 * self.resolution_px[0] / focal_px, 0.5 * self.resolution_px[1] / focal_px

    def _radial_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted and distorted radii (both increasing) out to the sensor's corner; InputError when the
        distortion folds the image back on itself before the corner (not a lens)."""
        corner = math.hypot(*self._sensor_half_extent())
        upper = corner
        while float(upper * self._scale(upper)) < corner and upper < _MAX_SLOPE:
            upper *= 1.5
        undistorted = np.linspace(0.0, upper, _RADIAL_SAMPLES)
        distorted = undistorted * self._scale(undistorted)
        reach = np.flatnonzero(distorted >= corner)
        if not len(reach) or not np.all(self._scale_slope(undistorted[: reach[0] + 1]) > 0):
            raise InputError(f"camera {self.name}: radial_distortion {list(self.radial_distortion)} folds the image "
                             "back on itself before the sensor's corner (the distorted radius must grow with the "
                             "ray's angle out to the corner)")
        return undistorted[: reach[0] + 1], distorted[: reach[0] + 1]

    def _undistort(self, points: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (N, 2) of distorted ones (N, 2) within the sensor."""
        undistorted, distorted = self._radial_table()
        radius_d = np.hypot(points[:, 0], points[:, 1])
        radius_u = np.interp(radius_d, distorted, undistorted)
        ratio = np.divide(radius_u, radius_d, out=np.ones_like(radius_d), where=radius_d > 0)
        return points * ratio[:, None]

    def usable_half_slopes(self) -> tuple[float, float]:
        """Half the usable rectangle's width and height as ray slopes (undistorted normalised coordinates).

        The half-width is the smallest undistorted x along the sensor's side edges, the half-height the smallest
        y along its top and bottom. The sensor's undistorted outline is star-shaped about the centre (the
        distortion is radial and its radius grows), so every point of that rectangle lies within it.
        """
        half_x, half_y = self._sensor_half_extent()
        along = np.linspace(-1.0, 1.0, _EDGE_SAMPLES)
        sides = self._undistort(np.column_stack([np.full_like(along, half_x), along * half_y]))
        tops = self._undistort(np.column_stack([along * half_x, np.full_like(along, half_y)]))
        return float(np.min(sides[:, 0])), float(np.min(tops[:, 1]))

    # -------------------------------------------------------------------------------- projection

    @property
    def principal_point_px(self) -> np.ndarray:
        """The image centre in pixel coordinates (u along the width, v down the rows, the first pixel's centre at
        0, 0)."""
        return 0.5 * (np.asarray(self.resolution_px, dtype=float) - 1.0)

    def image_axes(self, attitude: np.ndarray | None = None) -> np.ndarray:
        """Rows: the image's width axis (u), its row axis (v, down the image) and the optical axis, unit vectors in
        the site frame with the platform turned by the rotation matrix ``attitude`` (platform to site; level, its
        axes the site's, when None). On a level platform the optical axis points straight down and u is the
        platform's x turned by ``yaw_deg``: at no yaw the image is a map (east to the right, north up)."""
        yaw = math.radians(self.yaw_deg)
        width = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        optical = np.array([0.0, 0.0, -1.0])
        axes = np.array([width, np.cross(optical, width), optical])
        return axes if attitude is None else axes @ np.asarray(attitude, dtype=float).T

    def pixels_of_slopes(self, slopes: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) of rays given as undistorted normalised slopes (..., 2) along the image axes:
        the pinhole with the lens's radial distortion."""
        slopes = np.asarray(slopes, dtype=float)
        scale = self._scale(np.hypot(slopes[..., 0], slopes[..., 1]))
        return self.focal_length_px * slopes * scale[..., None] + self.principal_point_px

    def slopes_of_pixels(self, pixels_px: np.ndarray) -> np.ndarray:
        """The undistorted normalised slopes (..., 2) of pixel coordinates (..., 2) on the sensor (the inverse of
        ``pixels_of_slopes``)."""
        distorted = (np.asarray(pixels_px, dtype=float) - self.principal_point_px) / self.focal_length_px
        return self._undistort(distorted.reshape(-1, 2)).reshape(distorted.shape)

    def optical_centre_m(self, control_point_m: np.ndarray, attitude: np.ndarray | None = None) -> np.ndarray:
        """The optical centre (3,) in the site frame with the control point at ``control_point_m`` and the
        platform turned by the rotation matrix ``attitude`` (platform to site; level when None)."""
        offset = np.asarray(self.mounting_offset_m, dtype=float)
        return np.asarray(control_point_m, dtype=float) + (offset if attitude is None else attitude @ offset)

    def project_m(self, points_m: np.ndarray, control_point_m: np.ndarray,
                  attitude: np.ndarray | None = None) -> np.ndarray:
        """Pixel coordinates (..., 2) where site-frame points (..., 3) land on the image, NaN for points not in
        front of the camera (the sensor's bounds are not checked)."""
        axes = self.image_axes(attitude)
        relative = np.asarray(points_m, dtype=float) - self.optical_centre_m(control_point_m, attitude)
        in_camera = relative @ axes.T
        depth = in_camera[..., 2]
        depth = np.where(depth > 0.0, depth, np.nan)
        return self.pixels_of_slopes(in_camera[..., :2] / depth[..., None])

    def rays_m(self, pixels_px: np.ndarray, attitude: np.ndarray | None = None) -> np.ndarray:
        """The directions (..., 3) in the site frame of the rays through pixel coordinates (..., 2), scaled to a
        unit distance along the optical axis."""
        return self.rays_of_slopes(self.slopes_of_pixels(pixels_px), attitude)

    def rays_of_slopes(self, slopes: np.ndarray, attitude: np.ndarray | None = None) -> np.ndarray:
        """The directions (..., 3) in the site frame of rays of undistorted normalised slopes (..., 2), scaled to a
        unit distance along the optical axis."""
        axes = self.image_axes(attitude)
        return slopes[..., :1] * axes[0] + slopes[..., 1:] * axes[1] + axes[2]

    # -------------------------------------------------------------------------------- on the ground

    def optical_centre_height_m(self, control_point_z_m: float, ground_z_m: float = 0.0) -> float:
        """The optical centre's height above flat ground at ``ground_z_m`` with the control point at
        ``control_point_z_m`` (site frame); Refusal when the camera is at or below the ground."""
        height_m = control_point_z_m + self.mounting_offset_m[2] - ground_z_m
        if not height_m > 0.0:
            raise Refusal(f"camera {self.name}: with the control point at z = {control_point_z_m:g} m the camera "
                          f"(mounted {self.mounting_offset_m[2]:+g} m from it) is {height_m:.3g} m above the ground "
                          f"at z = {ground_z_m:g} m: it must be above it")
        return height_m

    def footprint_size_m(self, height_above_ground_m: float) -> tuple[float, float]:
        """Width (along the image's width axis) and height (along its height axis) of the usable footprint on flat
        ground ``height_above_ground_m`` below the optical centre."""
        _check_height(height_above_ground_m)
        half_width, half_height = self.usable_half_slopes()
        return 2.0 * half_width * height_above_ground_m, 2.0 * half_height * height_above_ground_m

    def footprint_m(self, height_above_ground_m: float) -> np.ndarray:
        """The usable footprint's corners (4, 2) on the ground, counter-clockwise, relative to the control point
        (site axes: the platform never rotates), the camera's mounting offset and yaw included."""
        width_m, height_m = self.footprint_size_m(height_above_ground_m)
        corners = 0.5 * np.array([[-width_m, -height_m], [width_m, -height_m], [width_m, height_m],
                                  [-width_m, height_m]])
        yaw = math.radians(self.yaw_deg)
        rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        return corners @ rotation.T + np.asarray(self.mounting_offset_m[:2])

    def ground_sample_distance_m(self, height_above_ground_m: float) -> float:
        """The smallest ground size of one pixel within the usable footprint (metres per pixel): H / f at the
        image centre, scaled by how the distortion stretches the image radially and around."""
        _check_height(height_above_ground_m)
        radius = np.linspace(0.0, math.hypot(*self.usable_half_slopes()), _RADIAL_SAMPLES)
        stretch = np.maximum(self._scale_slope(radius), self._scale(radius))  # pixels per unit slope, over f
        return float(height_above_ground_m / (self.focal_length_px * np.max(stretch)))

    def max_speed_mps(self, height_above_ground_m: float, blur_px: float = DEFAULT_BLUR_PX) -> float:
        """The motion-blur bound: the speed at which the ground moves ``blur_px`` pixels during one exposure,
        speed * exposure_s = blur_px * ground_sample_distance_m."""
        blur = validate.finite(blur_px, "allowed motion blur (pixels)", BLUR_PX)
        return blur * self.ground_sample_distance_m(height_above_ground_m) / self.exposure_s

    def overlap_speed_mps(self, along_track_m: float, overlap: float) -> float:
        """The frame-rate bound: the speed at which consecutive frames, a footprint ``along_track_m`` long in the
        direction of travel, still overlap by the fraction ``overlap``."""
        fraction = validate.finite(overlap, "overlap", OVERLAP)
        return self.frame_rate_hz * along_track_m * (1.0 - fraction)

    def binned(self, factor: int) -> Camera:
        """The same camera streaming ``factor`` x ``factor`` binned pixels (a preview stream): the same lens,
        sensor and footprint, ``factor`` times fewer pixels each way (the resolution rounded down)."""
        if not isinstance(factor, int) or factor < 1:
            raise InputError(f"camera {self.name}: binning must be a whole number of pixels >= 1, got {factor!r}")
        width_px, height_px = (size // factor for size in self.resolution_px)
        table = self.to_dict()
        table["resolution_px"] = [width_px, height_px]
        if self.sensor_size_mm is not None:  # the active area the binned pixels cover
            table["sensor_size_mm"] = [self.sensor_size_mm[0] * width_px * factor / self.resolution_px[0],
                                       self.sensor_size_mm[1] * height_px * factor / self.resolution_px[1]]
        return parse_camera(table, f"camera {self.name}", f"binned {factor}x{factor}")

    def to_dict(self) -> dict[str, Any]:
        """The camera as a robot file's ``[[camera]]`` table."""
        data: dict[str, Any] = {"name": self.name, "kind": self.kind, "resolution_px": list(self.resolution_px)}
        if self.horizontal_fov_deg is not None:
            data["horizontal_fov_deg"] = self.horizontal_fov_deg
        else:
            data["focal_length_mm"] = self.focal_length_mm
            data["sensor_size_mm"] = list(self.sensor_size_mm or ())
        if self.radial_distortion:
            data["radial_distortion"] = list(self.radial_distortion)
        data["mounting_offset_m"] = list(self.mounting_offset_m)
        if self.yaw_deg:
            data["yaw_deg"] = self.yaw_deg
        data["frame_rate_hz"] = self.frame_rate_hz
        data["exposure_s"] = self.exposure_s
        if self.references:
            data["references"] = list(self.references)
        return data


def _check_height(height_above_ground_m: float) -> None:
    if not (math.isfinite(height_above_ground_m) and height_above_ground_m > 0):
        raise InputError(f"the camera's height above the ground must be a finite number > 0 m, "
                         f"got {height_above_ground_m}")


# ----------------------------------------------------------------------------------------- parsing


def _numbers(value: Any, count: range, source: str, context: str, within: Range) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) not in count:
        sizes = f"{count.start}" if len(count) == 1 else f"{count.start} to {count.stop - 1}"
        raise InputError(f"{validate.where(source, context)}: expected a list of {sizes} numbers, got {value!r}")
    return [validate.number(v, source, f"{context}[{k}]", within) for k, v in enumerate(value)]


def _resolution(value: Any, source: str, context: str) -> tuple[int, int]:
    width, height = _numbers(value, range(2, 3), source, context, RESOLUTION_PX)
    if width != int(width) or height != int(height):
        raise InputError(f"{validate.where(source, context)}: expected whole pixel counts, got {value!r}")
    return int(width), int(height)


def parse_camera(table: Any, source: str, context: str) -> Camera:
    """One ``[[camera]]`` table; InputError naming the file, the camera and the field for anything wrong."""
    where = validate.where(source, context)
    if not isinstance(table, Mapping):
        raise InputError(f"{where}: expected a [[camera]] table")
    name = validate.name(validate.require(table, "name", source, context), source, f"{context}.name")
    context = f"{context} ({name})"
    where = validate.where(source, context)
    unknown = set(table) - _FIELDS
    if unknown:
        raise InputError(f"{where}: unknown field(s) {sorted(unknown)}")
    kind = validate.require(table, "kind", source, context)
    if kind not in KINDS:
        raise InputError(f"{where}.kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    resolution = _resolution(validate.require(table, "resolution_px", source, context), source,
                             f"{context}.resolution_px")
    lens = {"focal_length_mm", "sensor_size_mm"} & set(table)
    if ("horizontal_fov_deg" in table) == bool(lens):
        raise InputError(f"{where}: give either focal_length_mm with sensor_size_mm, or horizontal_fov_deg")
    focal_mm = sensor_mm = fov_deg = None
    if lens:
        focal_mm = validate.number(validate.require(table, "focal_length_mm", source, context), source,
                                   f"{context}.focal_length_mm", FOCAL_LENGTH_MM)
        width_mm, height_mm = _numbers(validate.require(table, "sensor_size_mm", source, context), range(2, 3),
                                       source, f"{context}.sensor_size_mm", SENSOR_SIDE_MM)
        pitch_x_um, pitch_y_um = 1e3 * width_mm / resolution[0], 1e3 * height_mm / resolution[1]
        if abs(pitch_x_um - pitch_y_um) > _PIXEL_ASPECT_TOLERANCE * pitch_x_um:
            raise InputError(f"{where}.sensor_size_mm: {width_mm:g} x {height_mm:g} mm over {resolution[0]} x "
                             f"{resolution[1]} px gives {pitch_x_um:.3g} x {pitch_y_um:.3g} um pixels; the model needs "
                             "square pixels (give the active area of the sensor)")
        sensor_mm = (width_mm, height_mm)
    else:
        fov_deg = validate.number(table["horizontal_fov_deg"], source, f"{context}.horizontal_fov_deg",
                                  HORIZONTAL_FOV_DEG)
    distortion = tuple(_numbers(table.get("radial_distortion", []), range(0, 4), source,
                                f"{context}.radial_distortion", DISTORTION_COEFFICIENT))
    offset = validate.vector(validate.require(table, "mounting_offset_m", source, context), source,
                             f"{context}.mounting_offset_m", limits.OFFSET_M)
    yaw = validate.number(table.get("yaw_deg", 0.0), source, f"{context}.yaw_deg", limits.ANGLE_DEG)
    rate = validate.number(validate.require(table, "frame_rate_hz", source, context), source,
                           f"{context}.frame_rate_hz", FRAME_RATE_HZ)
    exposure = validate.number(validate.require(table, "exposure_s", source, context), source,
                               f"{context}.exposure_s", EXPOSURE_S)
    if exposure > 1.0 / rate:
        raise InputError(f"{where}.exposure_s: {exposure:g} s is longer than the frame period 1 / frame_rate_hz = "
                         f"{1.0 / rate:g} s")
    references = table.get("references", [])
    if not isinstance(references, list) or not all(isinstance(r, str) for r in references):
        raise InputError(f"{where}.references: expected a list of sources")
    camera = Camera(name, kind, resolution, tuple(float(v) for v in offset), rate, exposure, focal_mm, sensor_mm,
                    fov_deg, distortion, yaw, tuple(references))
    try:
        camera.usable_half_slopes()  # the distortion must be a lens's out to the sensor's corner
    except InputError as error:
        raise InputError(f"{where}: {error}") from None
    return camera


def parse_cameras(tables: Any, source: str) -> tuple[Camera, ...]:
    """The robot file's ``[[camera]]`` tables (an array of tables); names must be unique."""
    if not isinstance(tables, list):
        raise InputError(f"{source}: camera: expected [[camera]] tables")
    cameras = tuple(parse_camera(table, source, f"camera {index + 1}") for index, table in enumerate(tables))
    names = [camera.name for camera in cameras]
    for index, name in enumerate(names):
        if name in names[:index]:
            raise InputError(f"{source}: camera {index + 1}: duplicate camera name '{name}'")
    return cameras


def find_camera(cameras: tuple[Camera, ...], name: str | None, source: str) -> Camera:
    """The camera called ``name`` (the first one when None); InputError naming the cameras there are."""
    if not cameras:
        raise InputError(f"{source}: the robot file has no [[camera]] table (a scan plans from a camera's footprint)")
    if name is None:
        return cameras[0]
    for camera in cameras:
        if camera.name == name:
            return camera
    raise InputError(f"{source}: no camera {name!r} (cameras: {', '.join(c.name for c in cameras)})")


__all__ = [
    "BLUR_PX",
    "DEFAULT_BLUR_PX",
    "KINDS",
    "OVERLAP",
    "Camera",
    "find_camera",
    "parse_camera",
    "parse_cameras",
]
