"""The mosaic on disk: square tiles of a north-up site-frame grid, committed together so a crash leaves a whole map.

The grid covers ``extent_m`` (x_min, y_min, x_max, y_max, site metres) at ``resolution_m`` per pixel; row 0 is
its north edge. Each pixel holds a colour (uint8, ``channels`` of them) and the blend weight accumulated there
(0: nothing seen). A tile is a ``.npz`` file named by its row, column and the generation it was written in; the
manifest (``mosaic.json``, written atomically) names the file of every tile and the mapper's counters. A commit
writes the changed tiles as new files, then the manifest, then removes the files it superseded: a process killed
at any point leaves the previous manifest and its files, or the new ones, and the files no manifest names are
removed when the mosaic is opened again.
"""

from __future__ import annotations

import json
import math
import os
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.errors import InputError
from coordinator.model.ground_image import GroundRaster
from firmware_host.runtime.atomic_write import write_text_atomically

TILE_PX = 256
MANIFEST = "mosaic.json"
SCHEMA_VERSION = 1
# The accumulated weight stops growing here: later frames keep a share of at least 1 / (1 + this) of a pixel.
MAX_WEIGHT = 8.0
# Tiles kept in memory beyond those changed since the last commit.
CACHED_TILES = 256


@dataclass(frozen=True)
class MosaicGrid:
    """A north-up pixel grid of the site frame."""

    x_min_m: float
    y_max_m: float
    resolution_m: float
    cols: int
    rows: int

    @classmethod
    def covering(cls, extent_m: tuple[float, float, float, float], resolution_m: float) -> MosaicGrid:
        """The grid of whole pixels covering ``extent_m``."""
        x_min, y_min, x_max, y_max = extent_m
        return cls(x_min, y_max, resolution_m, math.ceil((x_max - x_min) / resolution_m),
                   math.ceil((y_max - y_min) / resolution_m))

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """x_min, y_min, x_max, y_max of the pixels' outer edges."""
        width_m, height_m = self.cols * self.resolution_m, self.rows * self.resolution_m
        return self.x_min_m, self.y_max_m - height_m, self.x_min_m + width_m, self.y_max_m

    def site_of(self, column: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site x and y of pixel coordinates (a pixel's centre at whole numbers)."""
        return (self.x_min_m + (np.asarray(column) + 0.5) * self.resolution_m,
                self.y_max_m - (np.asarray(row) + 0.5) * self.resolution_m)

    def pixel_of(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates of site points."""
        return ((np.asarray(x_m) - self.x_min_m) / self.resolution_m - 0.5,
                (self.y_max_m - np.asarray(y_m)) / self.resolution_m - 0.5)


@dataclass
class _Tile:
    value: np.ndarray  # (TILE_PX, TILE_PX, channels) uint8
    weight: np.ndarray  # (TILE_PX, TILE_PX) float32


class TiledMosaic:
    """The tiles of one mosaic directory: created with a grid and channel count, or opened as it was left."""

    def __init__(self, directory: Path, grid: MosaicGrid | None = None, channels: int = 3) -> None:
        self.directory = Path(directory)
        self._tiles_dir = self.directory / "tiles"
        manifest_path = self.directory / MANIFEST
        if manifest_path.exists():
            manifest = self._read_manifest(manifest_path)
            stored = MosaicGrid(**manifest["grid"])
            if grid is not None and (stored != grid or manifest["channels"] != channels):
                raise InputError(f"mosaic {self.directory}: made with grid {stored} and {manifest['channels']} "
                                 f"channel(s), not {grid} and {channels}: start another mosaic directory")
            self.grid, self.channels = stored, int(manifest["channels"])
            self._files: dict[tuple[int, int], str] = {tuple(map(int, key.split("_"))): name
                                                       for key, name in manifest["tiles"].items()}
            self.generation = int(manifest["generation"])
            self.state: dict[str, Any] = manifest["state"]
        else:
            if grid is None:
                raise InputError(f"mosaic {self.directory}: no {MANIFEST} there, and no grid to make one")
            self.grid, self.channels, self._files, self.generation, self.state = grid, channels, {}, 0, {}
            self._tiles_dir.mkdir(parents=True, exist_ok=True)
            self._write_manifest()
        self._remove_unnamed_files()
        self._cache: OrderedDict[tuple[int, int], _Tile] = OrderedDict()
        self._dirty: set[tuple[int, int]] = set()

    # ------------------------------------------------------------------------------------ files

    def _read_manifest(self, path: Path) -> dict[str, Any]:
        try:
            manifest = json.loads(path.read_text(encoding="utf-8"))
            if manifest["schema_version"] != SCHEMA_VERSION:
                raise InputError(f"mosaic {self.directory}: schema version {manifest['schema_version']}, this RDCR "
                                 f"reads {SCHEMA_VERSION}")
            return manifest
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise InputError(f"mosaic {self.directory}: {MANIFEST} cannot be read ({error})") from None

    def _write_manifest(self) -> None:
        manifest = {"schema_version": SCHEMA_VERSION, "grid": asdict(self.grid), "channels": self.channels,
                    "tile_px": TILE_PX, "generation": self.generation, "state": self.state,
                    "tiles": {f"{row}_{column}": name for (row, column), name in sorted(self._files.items())}}
        write_text_atomically(self.directory / MANIFEST, json.dumps(manifest, indent=1))

    def _remove_unnamed_files(self) -> None:
        """Tile files of a commit that never finished (no manifest names them)."""
        named = set(self._files.values())
        for path in self._tiles_dir.iterdir():
            if path.name not in named:
                path.unlink()

    def _load(self, key: tuple[int, int]) -> _Tile:
        tile = self._cache.get(key)
        if tile is not None:
            self._cache.move_to_end(key)
            return tile
        name = self._files.get(key)
        if name is None:
            tile = _Tile(np.zeros((TILE_PX, TILE_PX, self.channels), np.uint8),
                         np.zeros((TILE_PX, TILE_PX), np.float32))
        else:
            with np.load(self._tiles_dir / name) as data:
                tile = _Tile(data["value"], data["weight"])
        self._cache[key] = tile
        return tile

    def commit(self, state: dict[str, Any]) -> None:
        """Write the tiles changed since the last commit and the manifest with ``state`` (the caller's counters)."""
        self.generation += 1
        superseded = []
        for key in sorted(self._dirty):
            tile = self._cache[key]
            name = f"{key[0]}_{key[1]}.{self.generation}.npz"
            with (self._tiles_dir / name).open("wb") as handle:
                np.savez(handle, value=tile.value, weight=tile.weight)
                handle.flush()
                os.fsync(handle.fileno())
            if key in self._files:
                superseded.append(self._files[key])
            self._files[key] = name
        self.state = state
        self._write_manifest()
        for name in superseded:
            (self._tiles_dir / name).unlink(missing_ok=True)
        self._dirty.clear()
        while len(self._cache) > CACHED_TILES:
            self._cache.popitem(last=False)

    # ------------------------------------------------------------------------------------ pixels

    def _spans(self, column0: int, row0: int, cols: int, rows: int) -> Iterator[tuple[tuple[int, int], Any, Any]]:
        """(tile key, slice in the tile, slice in the window) for every tile a window touches."""
        for tile_row in range(row0 // TILE_PX, (row0 + rows - 1) // TILE_PX + 1):
            for tile_column in range(column0 // TILE_PX, (column0 + cols - 1) // TILE_PX + 1):
                top, left = tile_row * TILE_PX, tile_column * TILE_PX
                r0, r1 = max(row0, top), min(row0 + rows, top + TILE_PX)
                c0, c1 = max(column0, left), min(column0 + cols, left + TILE_PX)
                yield ((tile_row, tile_column), (slice(r0 - top, r1 - top), slice(c0 - left, c1 - left)),
                       (slice(r0 - row0, r1 - row0), slice(c0 - column0, c1 - column0)))

    def read(self, column0: int, row0: int, cols: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
        """Colour (rows, cols, channels) uint8 and weight (rows, cols) float32 of a window inside the grid."""
        value = np.zeros((rows, cols, self.channels), np.uint8)
        weight = np.zeros((rows, cols), np.float32)
        for key, in_tile, in_window in self._spans(column0, row0, cols, rows):
            if key in self._files or key in self._cache:
                tile = self._load(key)
                value[in_window] = tile.value[in_tile]
                weight[in_window] = tile.weight[in_tile]
        return value, weight

    def blend(self, column0: int, row0: int, value: np.ndarray, weight: np.ndarray) -> None:
        """Blend a window's colour (rows, cols, channels) in by its weights (rows, cols; 0 leaves a pixel)."""
        rows, cols = weight.shape
        for key, in_tile, in_window in self._spans(column0, row0, cols, rows):
            new_weight = weight[in_window]
            if not np.any(new_weight > 0.0):
                continue
            tile = self._load(key)
            old_weight = tile.weight[in_tile]
            total = old_weight + new_weight
            share = np.divide(new_weight, total, out=np.zeros_like(total), where=total > 0.0)[..., None]
            old_value = tile.value[in_tile].astype(np.float32)
            tile.value[in_tile] = np.rint(old_value + share * (value[in_window] - old_value)).astype(np.uint8)
            tile.weight[in_tile] = np.minimum(total, MAX_WEIGHT)
            self._dirty.add(key)

    def raster(self) -> tuple[GroundRaster, np.ndarray]:
        """The whole mosaic as a site-frame raster, and its weight (0 where nothing was seen)."""
        value, weight = self.read(0, 0, self.grid.cols, self.grid.rows)
        return GroundRaster(value if self.channels > 1 else value[..., 0], self.grid.extent_m,
                            str(self.directory)), weight


__all__ = ["MANIFEST", "MAX_WEIGHT", "TILE_PX", "MosaicGrid", "TiledMosaic"]
