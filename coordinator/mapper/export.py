"""The mosaic for GIS tools: a GeoTIFF in the site's UTM zone, and XYZ web-Mercator PNG tiles (z/x/y.png).

Both are resampled from the site-frame mosaic: every output pixel's coordinates are taken to WGS-84 (pyproj) and
into the site frame on the ground (``LocalFrame.to_local`` at the origin's height), exactly every
``MAP_STEP_PX`` pixels and bilinearly in between, and the mosaic sampled there (bilinear). Only what the mosaic
has seen is written: an alpha band (0 where nothing was seen) and, for the tiles, no file where a tile is empty.
Files are written under a temporary name and renamed into place, so a reader never sees half a file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from pyproj import CRS, Transformer

from coordinator.errors import Refusal
from coordinator.mapper.mosaic import TiledMosaic
from coordinator.model.geodesy import WGS84_A_M, LocalFrame
from coordinator.model.ground_image import GroundRaster, interpolated_map

TILE_PX = 256
_WEB_MERCATOR_HALF_M = math.pi * WGS84_A_M


def utm_crs(frame: LocalFrame) -> CRS:
    """The UTM zone (WGS-84, north or south) of the site's origin."""
    zone = int((frame.origin_longitude_deg + 180.0) // 6.0) % 60 + 1
    return CRS.from_epsg((32600 if frame.origin_latitude_deg >= 0.0 else 32700) + zone)


def _seen(mosaic: TiledMosaic) -> tuple[GroundRaster, tuple[float, float, float, float]]:
    """The mosaic with an alpha band (255 where seen), and the site extent of what it has seen."""
    raster, weight = mosaic.raster()
    if not np.any(weight > 0.0):
        raise Refusal(f"mosaic {mosaic.directory}: nothing has been mapped yet")
    pixels = raster.pixels if raster.pixels.ndim == 3 else raster.pixels[..., None]
    alpha = np.where(weight > 0.0, 255, 0).astype(np.uint8)[..., None]
    rows, cols = np.nonzero(weight > 0.0)
    x_min, y_max = mosaic.grid.site_of(cols.min() - 0.5, rows.min() - 0.5)
    x_max, y_min = mosaic.grid.site_of(cols.max() + 0.5, rows.max() + 0.5)
    return GroundRaster(np.concatenate([pixels, alpha], axis=2), raster.extent_m, raster.source), (
        float(x_min), float(y_min), float(x_max), float(y_max))


def _lon_lat_of_extent(frame: LocalFrame, extent_m: tuple[float, float, float, float]) -> np.ndarray:
    """Longitude and latitude (k, 2) along the outline of a site-frame extent on the ground."""
    x_min, y_min, x_max, y_max = extent_m
    along = np.linspace(0.0, 1.0, 9)
    xs = np.concatenate([x_min + along * (x_max - x_min), np.full(9, x_max), x_max - along * (x_max - x_min),
                         np.full(9, x_min)])
    ys = np.concatenate([np.full(9, y_min), y_min + along * (y_max - y_min), np.full(9, y_max),
                         y_max - along * (y_max - y_min)])
    latitude, longitude, _ = frame.to_geodetic(np.column_stack([xs, ys, np.zeros_like(xs)]))
    return np.column_stack([longitude, latitude])


def _resample(source: GroundRaster, frame: LocalFrame, cols: int, rows: int,
              lon_lat_of: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """An output grid's pixels, sampled from the site-frame raster through ``lon_lat_of(column, row)``."""

    def source_pixel(column: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        longitude, latitude = lon_lat_of(column, row)
        local = frame.to_local(latitude, longitude, np.full_like(latitude, frame.origin_height_m))
        return source.pixel_of(local[..., 0], local[..., 1])

    source_map = np.ascontiguousarray(interpolated_map(source_pixel, cols, rows))
    return cv2.remap(source.pixels, source_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def write_geotiff(mosaic: TiledMosaic, frame: LocalFrame, path: Path, crs: CRS | None = None) -> Path:
    """The seen part of the mosaic as a GeoTIFF in ``crs`` (default the site's UTM zone) at the mosaic's
    resolution: its colour bands and an alpha band."""
    import rasterio
    from rasterio.enums import ColorInterp
    from rasterio.transform import Affine

    crs = crs or utm_crs(frame)
    source, extent = _seen(mosaic)
    outline = _lon_lat_of_extent(frame, extent)
    eastings, northings = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(outline[:, 0],
                                                                                            outline[:, 1])
    resolution = mosaic.grid.resolution_m
    west, north = float(np.min(eastings)), float(np.max(northings))
    cols = math.ceil((float(np.max(eastings)) - west) / resolution)
    rows = math.ceil((north - float(np.min(northings))) / resolution)
    to_wgs84 = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    pixels = _resample(source, frame, cols, rows, lambda column, row: to_wgs84.transform(
        west + (column + 0.5) * resolution, north - (row + 0.5) * resolution))
    bands = pixels.shape[2]
    path = Path(path)
    temporary = path.with_name(path.name + ".tmp")
    with rasterio.open(temporary, "w", driver="GTiff", width=cols, height=rows, count=bands, dtype="uint8",
                       crs=crs, transform=Affine(resolution, 0.0, west, 0.0, -resolution, north), compress="deflate",
                       tiled=True, photometric="RGB" if bands == 4 else "MINISBLACK") as dataset:
        dataset.write(np.moveaxis(pixels, -1, 0))
        colours = [ColorInterp.red, ColorInterp.green, ColorInterp.blue] if bands == 4 else [ColorInterp.gray]
        dataset.colorinterp = [*colours, ColorInterp.alpha]
    os.replace(temporary, path)
    return path


def tile_pixel_m(zoom: int, latitude_deg: float) -> float:
    """The ground size of a web-Mercator tile pixel at ``zoom`` and ``latitude_deg``."""
    return 2.0 * _WEB_MERCATOR_HALF_M * math.cos(math.radians(latitude_deg)) / (TILE_PX * 2**zoom)


def _write_bytes_atomically(path: Path, data: bytes) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)


def write_xyz_tiles(mosaic: TiledMosaic, frame: LocalFrame, directory: Path, zooms: range | None = None) -> int:
    """The seen part of the mosaic as web-Mercator PNG tiles ``directory/z/x/y.png`` (RGBA, as Leaflet,
    OpenLayers and QGIS read XYZ tiles); by default from the finest zoom whose pixel is no finer than the mosaic's
    down to the one where it fits one tile. Returns the number of tiles written."""
    source, extent = _seen(mosaic)
    latitude = frame.origin_latitude_deg
    resolution = mosaic.grid.resolution_m
    if zooms is None:
        finest = math.floor(math.log2(tile_pixel_m(0, latitude) / resolution))
        span_px = max(extent[2] - extent[0], extent[3] - extent[1]) / resolution
        zooms = range(max(0, finest - math.ceil(math.log2(max(span_px / TILE_PX, 1.0)))), finest + 1)
    outline = _lon_lat_of_extent(frame, extent)
    x_mercator, y_mercator = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True).transform(
        outline[:, 0], outline[:, 1])
    to_wgs84 = Transformer.from_crs("EPSG:3857", "EPSG:4326", always_xy=True)
    written = 0
    for zoom in zooms:
        factor = 2 ** max(0, math.floor(math.log2(tile_pixel_m(zoom, latitude) / resolution)))
        size = (max(1, source.pixels.shape[1] // factor), max(1, source.pixels.shape[0] // factor))
        level = source if factor == 1 else GroundRaster(
            cv2.resize(source.pixels, size, interpolation=cv2.INTER_AREA), source.extent_m, source.source)
        tile_m = 2.0 * _WEB_MERCATOR_HALF_M / 2**zoom
        first_x, last_x = (int((np.min(x_mercator) + _WEB_MERCATOR_HALF_M) // tile_m),
                           int((np.max(x_mercator) + _WEB_MERCATOR_HALF_M) // tile_m))
        first_y, last_y = (int((_WEB_MERCATOR_HALF_M - np.max(y_mercator)) // tile_m),
                           int((_WEB_MERCATOR_HALF_M - np.min(y_mercator)) // tile_m))
        for tile_x in range(first_x, last_x + 1):
            for tile_y in range(first_y, last_y + 1):
                west, north = -_WEB_MERCATOR_HALF_M + tile_x * tile_m, _WEB_MERCATOR_HALF_M - tile_y * tile_m
                pixel_m = tile_m / TILE_PX
                pixels = _resample(level, frame, TILE_PX, TILE_PX, lambda column, row, west=west, north=north,
                                   pixel_m=pixel_m: to_wgs84.transform(west + (column + 0.5) * pixel_m,
                                                                       north - (row + 0.5) * pixel_m))
                if not np.any(pixels[..., -1]):
                    continue
                rgba = pixels if pixels.shape[2] == 4 else np.dstack([pixels[..., 0]] * 3 + [pixels[..., 1]])
                _, encoded = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
                tile_dir = Path(directory) / str(zoom) / str(tile_x)
                tile_dir.mkdir(parents=True, exist_ok=True)
                _write_bytes_atomically(tile_dir / f"{tile_y}.png", encoded.tobytes())
                written += 1
    return written


__all__ = ["tile_pixel_m", "utm_crs", "write_geotiff", "write_xyz_tiles"]
