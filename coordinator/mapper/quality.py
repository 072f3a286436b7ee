"""How well a mosaic fits: offsets between two rasters on one grid, measured at patches by phase correlation.

The registration error of a mosaic is its offset from the ground truth (in the HIL, the ground image resampled on
the mosaic's grid) at checkpoints; the seam offset is the offset between two overlapping frames, each
orthorectified where the mapper placed it, in their common part. A patch is measured only where both rasters have
seen all of it and the correlation peak is clear (``min_response``); the others are left out.
"""

from __future__ import annotations

import cv2
import numpy as np

from coordinator.mapper.mapper import Mapper, grey_levels
from coordinator.model.camera import Camera
from coordinator.model.ground_image import GroundRaster

# A phase-correlation peak below this is no measurement (a featureless or ambiguous patch).
MIN_RESPONSE = 0.2
PATCH_PX = 64
# Blend weight both frames must reach over a seam patch (their middles, not their feathered edges).
SEAM_WEIGHT = 0.2


def _offset_px(first: np.ndarray, second: np.ndarray, min_response: float) -> tuple[float, float]:
    """The shift (columns, rows) of ``second``'s content from ``first``'s (two equal square patches), NaN when the
    correlation peak is not clear."""
    size = first.shape[0]
    window = cv2.createHanningWindow((size, size), cv2.CV_32F)
    (du, dv), response = cv2.phaseCorrelate(grey_levels(first), grey_levels(second), window)
    return (du, dv) if response >= min_response else (np.nan, np.nan)


def patch_offsets_px(first: np.ndarray, second: np.ndarray, seen: np.ndarray, centres_px: np.ndarray,
                     patch_px: int = PATCH_PX, min_response: float = MIN_RESPONSE) -> np.ndarray:
    """The shift (K, 2) (columns, rows) of ``second``'s content from ``first``'s at each patch centre (column,
    row) whose whole patch ``seen`` (a boolean image) covers and whose correlation is clear; NaN rows elsewhere."""
    offsets = np.full((len(centres_px), 2), np.nan)
    for index, (column0, row0) in enumerate(np.rint(np.asarray(centres_px)).astype(int) - patch_px // 2):
        rows, cols = slice(row0, row0 + patch_px), slice(column0, column0 + patch_px)
        inside = min(row0, column0) >= 0 and row0 + patch_px <= seen.shape[0] and column0 + patch_px <= seen.shape[1]
        if inside and np.all(seen[rows, cols]):
            offsets[index] = _offset_px(first[rows, cols], second[rows, cols], min_response)
    return offsets


def _centres(shape: tuple[int, ...], spacing_px: int) -> np.ndarray:
    rows, cols = shape[:2]
    start = spacing_px // 2
    column, row = np.meshgrid(np.arange(start, cols, spacing_px), np.arange(start, rows, spacing_px))
    return np.column_stack([column.ravel(), row.ravel()])


def checkpoint_offsets_px(mapper: Mapper, truth: GroundRaster, spacing_px: int = PATCH_PX,
                          patch_px: int = PATCH_PX, min_response: float = MIN_RESPONSE) -> np.ndarray:
    """The mosaic's offset (K, 2) from ``truth`` (a site-frame raster of the real ground) at checkpoints every
    ``spacing_px`` mosaic pixels, one patch at a time, where the mosaic has seen the whole patch (NaN rows for the
    rest)."""
    grid = mapper.mosaic.grid
    centres = _centres((grid.rows - patch_px, grid.cols - patch_px), spacing_px) + patch_px // 2
    offsets = np.full((len(centres), 2), np.nan)
    steps = np.arange(patch_px, dtype=float)
    for index, (column0, row0) in enumerate(centres - patch_px // 2):
        value, weight = mapper.mosaic.read(int(column0), int(row0), patch_px, patch_px)
        if np.all(weight > 0.0):
            column, row = np.meshgrid(column0 + steps, row0 + steps)
            reference = truth.sample(*(np.asarray(v, np.float32) for v in grid.site_of(column, row)))
            offsets[index] = _offset_px(reference, value, min_response)
    return offsets


def seam_offsets_px(mapper: Mapper, camera: Camera, first: tuple[np.ndarray, np.ndarray],
                    second: tuple[np.ndarray, np.ndarray], patch_px: int = PATCH_PX) -> np.ndarray:
    """The offset (K, 2) between two frames, (pixels, position placed from) each, orthorectified on the mosaic's
    grid, at patches every ``patch_px`` of their overlap (NaN rows where a patch is not in both)."""
    windows = [mapper.footprint_window(camera, np.asarray(position)) for _, position in (first, second)]
    if windows[0] is None or windows[1] is None:
        return np.full((0, 2), np.nan)
    column0, row0 = max(windows[0][0], windows[1][0]), max(windows[0][1], windows[1][1])
    column1 = min(windows[0][0] + windows[0][2], windows[1][0] + windows[1][2])
    row1 = min(windows[0][1] + windows[0][3], windows[1][1] + windows[1][3])
    if column1 - column0 < patch_px or row1 - row0 < patch_px:
        return np.full((0, 2), np.nan)
    window = (column0, row0, column1 - column0, row1 - row0)
    (value_a, weight_a), (value_b, weight_b) = (mapper.orthorectify(camera, pixels, np.asarray(position), window)
                                                for pixels, position in (first, second))
    seen = (weight_a > SEAM_WEIGHT) & (weight_b > SEAM_WEIGHT)
    return patch_offsets_px(value_a, value_b, seen, _centres(seen.shape, patch_px), patch_px)


def rms_px(offsets: np.ndarray) -> float:
    """The root mean square length of the measured offsets (NaN rows left out); NaN when none was measured."""
    measured = offsets[np.all(np.isfinite(offsets), axis=1)]
    return float(np.sqrt(np.mean(np.sum(measured**2, axis=1)))) if len(measured) else float("nan")


__all__ = ["MIN_RESPONSE", "PATCH_PX", "checkpoint_offsets_px", "patch_offsets_px", "rms_px", "seam_offsets_px"]
