"""Georeferenced rasters of the ground in the site frame: the ground image and the height map of a site file.

A raster is held north up on a grid of the site frame (x east, y north): row 0 is its north edge, column 0 its
west edge, and ``extent_m`` = (x_min, y_min, x_max, y_max) are the outer edges of its pixels. A PNG or JPEG
(anything GDAL reads without a georeference) is placed by the extent given beside it; a GeoTIFF (any raster
with a coordinate reference) by its own, resampled onto the site frame (pyproj, through WGS-84 and the site's
local frame, ``coordinator.model.geodesy``). Files are read with rasterio; every failure is an InputError
naming the file.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.errors import InputError
from coordinator.model.geodesy import LocalFrame

# The coordinates a raster's resampling evaluates exactly are this many pixels apart (bilinear in between:
# the maps between a projected CRS and the site frame are smooth far beyond this).
MAP_STEP_PX = 16
# A raster larger than this (pixels) is refused: a site's ground image is some tens of megapixels at most.
MAX_RASTER_PX = 400_000_000


@dataclass(frozen=True)
class GroundRaster:
    """A raster on a north-up grid of the site frame."""

    pixels: np.ndarray  # (rows, cols) or (rows, cols, channels); row 0 the north edge
    extent_m: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max (pixel edges)
    source: str = "<memory>"

    @property
    def pixel_size_m(self) -> tuple[float, float]:
        """The ground size of a pixel along x and along y."""
        rows, cols = self.pixels.shape[:2]
        x_min, y_min, x_max, y_max = self.extent_m
        return (x_max - x_min) / cols, (y_max - y_min) / rows

    def pixel_of(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Column and row coordinates (float32; a pixel's centre at whole numbers) of site points."""
        size_x, size_y = self.pixel_size_m
        column = (np.asarray(x_m) - self.extent_m[0]) / size_x - 0.5
        row = (self.extent_m[3] - np.asarray(y_m)) / size_y - 0.5
        return column.astype(np.float32), row.astype(np.float32)

    def sample(self, x_m: np.ndarray, y_m: np.ndarray, outside: float | None = 0.0) -> np.ndarray:
        """Bilinear values at site points (2-D arrays of equal shape): ``outside`` beyond the raster, or the value
        at its nearest edge when None."""
        import cv2

        column, row = self.pixel_of(x_m, y_m)
        if outside is None:
            return cv2.remap(self.pixels, column, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return cv2.remap(self.pixels, column, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=outside)

    def height_m(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Heights (float64) at site points (2-D arrays) of a one-band height raster, its edge's beyond it."""
        return self.sample(x_m, y_m, outside=None).astype(float)


def interpolated_map(function: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, ...]], cols: int, rows: int,
                     step_px: int = MAP_STEP_PX) -> np.ndarray:
    """``function(column, row) -> (a, b, ...)`` (two to four arrays) for every pixel of a cols x rows grid as one
    (rows, cols, N) float32 array, evaluated exactly every ``step_px`` pixels and bilinearly in between; its
    first two channels, contiguous, are a map for ``cv2.remap``."""
    import cv2

    # Samples at the middles of step x step blocks, one block beyond each edge: cv2.resize's bilinear scaling by
    # ``step_px`` then lands exactly on the pixels between them.
    coarse_cols, coarse_rows = math.ceil(cols / step_px) + 2, math.ceil(rows / step_px) + 2
    offset = (step_px - 1) / 2.0 - step_px
    column, row = np.meshgrid(np.arange(coarse_cols) * float(step_px) + offset,
                              np.arange(coarse_rows) * float(step_px) + offset)
    coarse = np.dstack(function(column, row)).astype(np.float32)
    dense = cv2.resize(coarse, (coarse_cols * step_px, coarse_rows * step_px), interpolation=cv2.INTER_LINEAR)
    return dense.reshape(dense.shape[0], dense.shape[1], -1)[step_px:step_px + rows, step_px:step_px + cols]


def _open(path: Path, what: str):
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    if not path.is_file():
        raise InputError(f"{what} {path}: no such file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            return rasterio.open(path)
    except RasterioIOError as error:
        raise InputError(f"{what} {path}: not an image GDAL can read ({str(error).splitlines()[0]})") from None


def describe_raster(path: Path, what: str) -> tuple[int, int, int, bool]:
    """Width, height, bands and whether the file carries its own georeference; InputError when the file cannot
    be opened as a raster or is empty or too large."""
    with _open(path, what) as dataset:
        width, height, bands = dataset.width, dataset.height, dataset.count
        georeferenced = dataset.crs is not None
    if width < 2 or height < 2 or bands < 1:
        raise InputError(f"{what} {path}: {width} x {height} px, {bands} band(s): not an image")
    if width * height > MAX_RASTER_PX:
        raise InputError(f"{what} {path}: {width} x {height} px is more than {MAX_RASTER_PX:,} px")
    return width, height, bands, georeferenced


def _read_bands(dataset, path: Path, what: str) -> np.ndarray:
    from rasterio.errors import RasterioIOError

    try:
        data = dataset.read()
    except RasterioIOError as error:
        raise InputError(f"{what} {path}: cannot be read ({str(error).splitlines()[0]})") from None
    return data[0] if len(data) < 3 else np.ascontiguousarray(np.moveaxis(data[:3], 0, -1))


def _affine(transform: Any, first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An affine transform (rasterio's) applied to coordinate arrays."""
    a, b, c, d, e, f = tuple(transform)[:6]
    return a * first + b * second + c, d * first + e * second + f


def _to_site(dataset, data: np.ndarray, frame: LocalFrame, source: str) -> GroundRaster:
    """A georeferenced raster resampled onto a north-up site-frame grid of about its own pixel size."""
    import cv2
    from pyproj import Transformer

    to_wgs84 = Transformer.from_crs(dataset.crs, "EPSG:4326", always_xy=True)
    from_wgs84 = Transformer.from_crs("EPSG:4326", dataset.crs, always_xy=True)
    edge = np.linspace(0.0, 1.0, 33)
    zeros, ones = np.zeros_like(edge), np.ones_like(edge)
    columns = np.concatenate([edge, edge, zeros, ones]) * dataset.width  # the raster's outline
    rows = np.concatenate([zeros, ones, edge, edge]) * dataset.height
    xs, ys = _affine(dataset.transform, columns, rows)
    longitude, latitude = to_wgs84.transform(np.asarray(xs), np.asarray(ys))
    local = frame.to_local(np.asarray(latitude), np.asarray(longitude), np.full(len(columns), frame.origin_height_m))
    x_min, y_min = local[:, :2].min(axis=0)
    x_max, y_max = local[:, :2].max(axis=0)
    pixel_m = math.sqrt((x_max - x_min) * (y_max - y_min) / (dataset.width * dataset.height))
    cols, rows_out = max(2, round((x_max - x_min) / pixel_m)), max(2, round((y_max - y_min) / pixel_m))
    inverse = ~dataset.transform

    def source_pixel(column: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x_m = x_min + (column + 0.5) * (x_max - x_min) / cols
        y_m = y_max - (row + 0.5) * (y_max - y_min) / rows_out
        latitude, longitude, _ = frame.to_geodetic(np.stack([x_m, y_m, np.zeros_like(x_m)], axis=-1))
        easting, northing = from_wgs84.transform(longitude, latitude)
        source_column, source_row = _affine(inverse, np.asarray(easting), np.asarray(northing))
        return np.asarray(source_column) - 0.5, np.asarray(source_row) - 0.5

    source_map = np.ascontiguousarray(interpolated_map(source_pixel, cols, rows_out))
    pixels = cv2.remap(data, source_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return GroundRaster(pixels, (float(x_min), float(y_min), float(x_max), float(y_max)), source)


def read_raster(path: Path, extent_m: tuple[float, float, float, float] | None, frame: LocalFrame,
                what: str) -> GroundRaster:
    """The raster at ``path`` on the site frame: placed by ``extent_m`` when the file has no georeference, by its
    own (resampled) when it has one; InputError when neither or both are there, or the file cannot be read."""
    describe_raster(path, what)
    with _open(path, what) as dataset:
        data = _read_bands(dataset, path, what)
        if dataset.crs is None:
            if extent_m is None:
                raise InputError(f"{what} {path}: the image has no georeference: give its extent_m "
                                 "[x_min, y_min, x_max, y_max] in site metres")
            return GroundRaster(data, extent_m, str(path))
        if extent_m is not None:
            raise InputError(f"{what} {path}: the image is georeferenced ({dataset.crs}); extent_m is only for "
                             "images without a georeference")
        return _to_site(dataset, data, frame, str(path))


__all__ = ["MAP_STEP_PX", "GroundRaster", "describe_raster", "interpolated_map", "read_raster"]
