"""A robot-file camera's frames rendered from a georeferenced ground image, at a platform pose.

Each pixel's ray (``Camera.rays_m``: the pinhole with the lens's radial distortion) is followed from the optical
centre to the ground, flat at ``ground_z_m`` or the height map (the ray's height fixed-point iterated onto the
relief, which converges for slopes below the ray's steepness), and the ground image sampled there (bilinear,
smoothed first where the camera's pixel is coarser than the image's). The pose is the platform's at mid-exposure;
its motion over the exposure smears the image along the ground's apparent motion (a line kernel as long as the
ground moves, in pixels at the image centre), then seeded Gaussian sensor noise is added. The platform's attitude
(a rotation matrix, platform to site) may tilt the camera; relief hides nothing (no occlusion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from coordinator.errors import InputError
from coordinator.model.camera import Camera
from coordinator.model.ground_image import GroundRaster

# Iterations of a ray's intersection with the height map.
_RELIEF_ITERATIONS = 6
# Motion shorter than this (pixels over the exposure) leaves the frame unblurred.
_MIN_BLUR_PX = 0.05
# Samples per pixel of motion along the blur kernel's line.
_BLUR_SAMPLES_PER_PX = 4


def blur_kernel(shift_px: tuple[float, float]) -> np.ndarray:
    """A normalised line kernel for a uniform image motion of ``shift_px`` (du, dv) during the exposure."""
    length_px = math.hypot(*shift_px)
    size = 2 * math.ceil(length_px / 2.0) + 3
    kernel = np.zeros((size, size), np.float32)
    centre = size // 2
    samples = max(2, math.ceil(_BLUR_SAMPLES_PER_PX * length_px))
    for fraction in (np.arange(samples) + 0.5) / samples - 0.5:  # the exposure's equal parts' middles
        u, v = centre + fraction * shift_px[0], centre + fraction * shift_px[1]
        column, row = math.floor(u), math.floor(v)
        du, dv = u - column, v - row
        kernel[row, column] += (1 - du) * (1 - dv)
        kernel[row, column + 1] += du * (1 - dv)
        kernel[row + 1, column] += (1 - du) * dv
        kernel[row + 1, column + 1] += du * dv
    return kernel / kernel.sum()


@dataclass
class Renderer:
    """Frames of ``camera`` over ``ground`` (and ``heights``, else flat ground at ``ground_z_m``)."""

    camera: Camera
    ground: GroundRaster
    heights: GroundRaster | None = None
    ground_z_m: float = 0.0
    noise_dn: float = 2.0  # the sensor noise's standard deviation, in 8-bit levels
    seed: int = 0
    _slopes: np.ndarray = field(init=False, repr=False)
    _rng: np.random.Generator = field(init=False, repr=False)
    _smoothed: dict[float, np.ndarray] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        if self.ground.pixels.dtype != np.uint8:  # 16-bit or float images: their range onto 8 bits
            levels = cv2.normalize(self.ground.pixels.astype(np.float32), None, 0.0, 255.0, cv2.NORM_MINMAX)
            self.ground = GroundRaster(levels.astype(np.uint8), self.ground.extent_m, self.ground.source)
        width, height = self.camera.resolution_px
        column, row = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        self._slopes = self.camera.slopes_of_pixels(np.dstack([column, row]))
        self._rng = np.random.default_rng(self.seed)

    def _ground_points(self, centre_m: np.ndarray, attitude: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Where each pixel's ray meets the ground: x and y (rows, cols)."""
        rays = self.camera.rays_of_slopes(self._slopes, attitude)
        if not np.all(rays[..., 2] < 0.0):
            raise InputError(f"camera {self.camera.name}: some rays do not point down (tilted too far)")
        ground_z = np.full(rays.shape[:2], self.ground_z_m)
        if self.heights is not None:
            ground_z = np.full(rays.shape[:2], float(self.heights.height_m(*centre_m[:2].reshape(2, 1, 1))[0, 0]))
        for _ in range(_RELIEF_ITERATIONS if self.heights is not None else 1):
            depth = (ground_z - centre_m[2]) / rays[..., 2]
            if not np.all(depth > 0.0):
                raise InputError(f"camera {self.camera.name}: the optical centre at z = {centre_m[2]:.3f} m is not "
                                 "above the ground")
            x_m, y_m = centre_m[0] + depth * rays[..., 0], centre_m[1] + depth * rays[..., 1]
            if self.heights is not None:
                ground_z = self.heights.height_m(x_m, y_m)
        return x_m, y_m

    def _source(self, gsd_m: float) -> np.ndarray:
        """The ground image, smoothed when the camera's pixel is coarser than the image's (no aliasing)."""
        ratio = round(gsd_m / min(self.ground.pixel_size_m), 1)
        if ratio <= 1.0:
            return self.ground.pixels
        if ratio not in self._smoothed:
            self._smoothed[ratio] = cv2.GaussianBlur(self.ground.pixels, (0, 0), 0.5 * ratio)
        return self._smoothed[ratio]

    def render(self, position_m: np.ndarray, velocity_mps: np.ndarray = (0.0, 0.0, 0.0),
               attitude: np.ndarray | None = None) -> np.ndarray:
        """The frame (rows, cols[, channels]) uint8 with the control point at ``position_m`` at mid-exposure, moving
        at ``velocity_mps``, the platform turned by ``attitude`` (level when None)."""
        position = np.asarray(position_m, dtype=float)
        centre = self.camera.optical_centre_m(position, attitude)
        x_m, y_m = self._ground_points(centre, attitude)
        height_m = centre[2] - float(np.median(self.heights.height_m(x_m[::64, ::64], y_m[::64, ::64]))
                                     if self.heights is not None else self.ground_z_m)
        focal_px = self.camera.focal_length_px
        column, row = self.ground.pixel_of(x_m, y_m)
        frame = cv2.remap(self._source(height_m / focal_px), column, row, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32)
        axes = self.camera.image_axes(attitude)
        travel_m = np.asarray(velocity_mps, dtype=float) * self.camera.exposure_s
        shift_px = (-float(travel_m @ axes[0]) * focal_px / height_m, -float(travel_m @ axes[1]) * focal_px / height_m)
        if math.hypot(*shift_px) >= _MIN_BLUR_PX:
            frame = cv2.filter2D(frame, -1, blur_kernel(shift_px), borderType=cv2.BORDER_REPLICATE)
        if self.noise_dn > 0.0:
            frame += self._rng.normal(0.0, self.noise_dn, frame.shape).astype(np.float32)
        return np.clip(np.rint(frame), 0, 255).astype(np.uint8)


__all__ = ["Renderer", "blur_kernel"]
