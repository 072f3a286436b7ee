"""The site file: the local frame, the search area and the trucks present; load, validate, save.

A site file (TOML) anchors every RDCR coordinate at a disaster site::

    name = "paper-example"

    [frame]                        # local frame: x east, y north, z up (WGS-84 ellipsoidal origin)
    origin_latitude_deg = 47.3769
    origin_longitude_deg = 8.5417
    origin_height_m = 460.0

    [search_area]                  # either polygon_m (local metres) or geojson (a file, lon/lat)
    polygon_m = [[-12.5, -7.2], [12.5, -7.2], [0.0, 14.4]]
    # geojson = "area.geojson"     # relative to the site file; its outer ring is converted to local

    [outline]                      # optional: the site's edge (polygon_m or geojson, as the search area);
    polygon_m = [[-30.0, -20.0], [30.0, -20.0], [0.0, 35.0]]   # it must contain the search area

    [ground_image]                 # optional: what the ground looks like (the HIL's camera renders it)
    path = "ground.jpg"            # relative to the site file: a PNG/JPEG, or a GeoTIFF (its own georeference)
    extent_m = [-25.0, -15.0, 25.0, 30.0]  # x_min, y_min, x_max, y_max of a PNG/JPEG (not of a GeoTIFF)
    # height_map = "heights.tif"   # optional: one band of heights in metres (site z), placed like the image

    [[truck]]
    name = "t1"
    position_m = [-25.0, -14.43, 0.0]   # optional: where it is parked (pole base)
    heading_deg = 90.0                  # optional: truck heading, degrees clockwise from north

Polygons are kept as arrays of [x, y] metres, counter-clockwise, without a repeated closing vertex.
Without an ``[outline]`` the site's outline is the convex hull of the search area and the parked trucks
(``Site.outline_m``): markers on the site map must lie inside it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.errors import InputError, Refusal
from coordinator.model import limits, validate
from coordinator.model.geodesy import LocalFrame
from coordinator.model.ground_image import GroundRaster, describe_raster, read_raster
from coordinator.model.polygons import (
    EDGE_TOLERANCE_M,
    as_polygon,
    convex_hull_m,
    crossing_edges,
    oriented_ring_m,
    polygon_area_m2,
    polygon_contains,
    polygon_diameter_m,
)

# A search area smaller than this is surely a unit or typing mistake.
MIN_AREA_M2 = 1.0
# Where a site's outline comes from when its file has no [outline].
DERIVED_OUTLINE = "the convex hull of the search area and the parked trucks"


@dataclass(frozen=True)
class Truck:
    """A truck present at the site, with where it is parked if known."""

    name: str
    position_m: tuple[float, float, float] | None = None
    heading_deg: float | None = None  # clockwise from north


@dataclass(frozen=True)
class GroundImage:
    """The site file's ``[ground_image]``: an image of the ground and, optionally, its height map."""

    path: Path
    extent_m: tuple[float, float, float, float] | None  # x_min, y_min, x_max, y_max; None for a GeoTIFF
    height_map: Path | None = None

    def load(self, frame: LocalFrame) -> GroundRaster:
        """The image on the site frame (InputError when it cannot be read)."""
        return read_raster(self.path, self.extent_m, frame, "ground_image.path")

    def load_heights(self, frame: LocalFrame) -> GroundRaster | None:
        """The height map on the site frame, None without one."""
        if self.height_map is None:
            return None
        heights = read_raster(self.height_map, self.extent_m, frame, "ground_image.height_map")
        return GroundRaster(heights.pixels.astype(np.float32), heights.extent_m, heights.source)


@dataclass(frozen=True)
class Site:
    """A validated site description."""

    name: str
    frame: LocalFrame
    search_area_m: np.ndarray  # (k, 2) counter-clockwise polygon, local metres
    trucks: tuple[Truck, ...]
    search_area_source: str = "polygon_m"  # or the GeoJSON file it was read from
    given_outline_m: np.ndarray | None = None  # (k, 2) CCW: the file's [outline], if it has one
    outline_source: str = DERIVED_OUTLINE  # or where the file gave it
    ground_image: GroundImage | None = None
    source: str = field(default="<memory>", compare=False)

    @property
    def truck_names(self) -> list[str]:
        """Truck names in file order."""
        return [truck.name for truck in self.trucks]

    def truck(self, name: str) -> Truck:
        """The truck of that name; InputError naming the trucks present otherwise."""
        for truck in self.trucks:
            if truck.name == name:
                return truck
        raise InputError(f"{self.source}: unknown truck '{name}' (trucks present: {', '.join(self.truck_names)})")

    @property
    def area_m2(self) -> float:
        """Area of the search polygon."""
        return polygon_area_m2(self.search_area_m)

    def contains(self, points_xy_m: np.ndarray) -> np.ndarray:
        """Whether each point (N, 2) or (N, 3) (z ignored) lies inside the search area (boundary counts)."""
        return polygon_contains(self.search_area_m, points_xy_m)

    @property
    def outline_m(self) -> np.ndarray:
        """The site's outline (k, 2), counter-clockwise: the file's ``[outline]``, else the convex hull of the
        search area and the positions of the parked trucks (``outline_source`` says which)."""
        if self.given_outline_m is not None:
            return self.given_outline_m
        parked = [truck.position_m[:2] for truck in self.trucks if truck.position_m is not None]
        return convex_hull_m(np.vstack([self.search_area_m, *parked]) if parked else self.search_area_m)

    def outline_contains(self, points_xy_m: np.ndarray) -> np.ndarray:
        """Whether each point (N, 2) or (N, 3) (z ignored) lies inside the site's outline (boundary counts)."""
        return polygon_contains(self.outline_m, points_xy_m)


# ----------------------------------------------------------------------------------------- polygons


def validate_polygon(points: Any, source: str, context: str) -> np.ndarray:
    """A search polygon from a list of [x, y]: finite, >= 3 vertices, simple, non-zero area; made CCW."""
    if not isinstance(points, list | tuple) or len(points) < 3:
        raise InputError(f"{validate.where(source, context)}: expected a list of at least 3 [x, y] vertices, "
                         f"got {points!r}")
    vertices = []
    for k, point in enumerate(points):
        if not isinstance(point, list | tuple) or len(point) != 2:
            raise InputError(f"{validate.where(source, context)}[{k}]: expected [x, y], got {point!r}")
        vertices.append([validate.number(v, source, f"{context}[{k}][{j}]", limits.POLYGON_VERTEX_M)
                         for j, v in enumerate(point)])
    polygon = np.array(vertices)
    if len(polygon) > 3 and np.allclose(polygon[0], polygon[-1]):
        polygon = polygon[:-1]  # a closed ring (GeoJSON style)
    for k in range(len(polygon)):
        if np.allclose(polygon[k], polygon[(k + 1) % len(polygon)]):
            raise InputError(f"{validate.where(source, context)}: vertices {k} and {(k + 1) % len(polygon)} coincide")
    count = len(polygon)
    crossing = crossing_edges(polygon)
    if crossing is not None:
        i, j = crossing
        raise InputError(
            f"{validate.where(source, context)}: the polygon crosses itself (edge {i}-{(i + 1) % count} "
            f"and edge {j}-{(j + 1) % count})"
        )
    area = polygon_area_m2(polygon)
    if area < MIN_AREA_M2:
        raise InputError(f"{validate.where(source, context)}: the polygon's area is {area:.3g} m^2 (degenerate)")
    return oriented_ring_m(polygon, counter_clockwise=True)


def validate_search_area(points: Any, source: str, context: str) -> np.ndarray:
    """A search polygon (``validate_polygon``) that a cable robot can span: Refusal (exit 3) naming its span
    when two of its vertices are more than ``limits.MAX_SPAN_M`` apart."""
    polygon = validate_polygon(points, source, context)
    span_m = polygon_diameter_m(polygon)
    if span_m > limits.MAX_SPAN_M:
        raise Refusal(f"{validate.where(source, context)}: the search area spans {span_m:,.0f} m; a cable robot "
                      f"spans at most {limits.MAX_SPAN_M:,.0f} m (split the site into areas of that size)")
    return polygon


def _geojson_ring(path: Path, source: str, section: str) -> list[list[float]]:
    """The outer ring [[lon, lat], ...] of the single polygon in a GeoJSON file."""
    try:
        data = validate.parse_json(validate.read_text(path, "GeoJSON file"), path)
    except InputError as error:
        raise InputError(f"{source}: {section}.geojson: {error}") from None
    geometry = data
    if isinstance(data, Mapping) and data.get("type") == "FeatureCollection":
        features = data.get("features")
        if not isinstance(features, list) or len(features) != 1:
            count = len(features) if isinstance(features, list) else "no"
            raise InputError(f"{source}: {path}: expected exactly one polygon feature, found {count}")
        geometry = features[0]
    if isinstance(geometry, Mapping) and geometry.get("type") == "Feature":
        geometry = geometry.get("geometry")
    if not isinstance(geometry, Mapping) or geometry.get("type") != "Polygon":
        kind = geometry.get("type") if isinstance(geometry, Mapping) else type(geometry).__name__
        raise InputError(f"{source}: {path}: expected a GeoJSON Polygon, got {kind!r}")
    rings = geometry.get("coordinates")
    if not isinstance(rings, list) or not rings:
        raise InputError(f"{source}: {path}: the polygon has no coordinates")
    if len(rings) > 1:
        raise InputError(f"{source}: {path}: polygons with holes are not supported (found {len(rings) - 1} hole(s))")
    ring = rings[0]
    if not isinstance(ring, list):
        raise InputError(f"{source}: {path}: expected the ring as [[lon, lat], ...]")
    return [list(validate.longitude_latitude(point, source, f"{path} vertex {k}")) for k, point in enumerate(ring)]


# ----------------------------------------------------------------------------------------- parsing


_FRAME_RANGES = {"origin_latitude_deg": limits.LATITUDE_DEG, "origin_longitude_deg": limits.LONGITUDE_DEG,
                 "origin_height_m": limits.ELLIPSOID_HEIGHT_M}


def _parse_frame(table: Any, source: str) -> LocalFrame:
    if not isinstance(table, Mapping):
        raise InputError(f"{source}: [frame] must be a table")
    allowed = {"origin_latitude_deg", "origin_longitude_deg", "origin_height_m"}
    unknown = set(table) - allowed
    if unknown:
        raise InputError(f"{source}: frame: unknown field(s) {sorted(unknown)} (axes are fixed: x east, y north, z up)")
    values = {}
    for key in sorted(allowed):
        if key not in table:
            raise InputError(f"{source}: frame: missing field '{key}'")
        values[key] = validate.number(table[key], source, f"frame.{key}", _FRAME_RANGES[key])
    return LocalFrame(values["origin_latitude_deg"], values["origin_longitude_deg"], values["origin_height_m"])


def _parse_area(table: Any, section: str, frame: LocalFrame, source: str, base_dir: Path | None,
                checked: Callable[[Any, str, str], np.ndarray]) -> tuple[np.ndarray, str]:
    """The polygon of the table ``[section]`` (its ``polygon_m`` or ``geojson`` file) passed through ``checked``,
    and where it came from (``polygon_m`` or the GeoJSON file)."""
    if not isinstance(table, Mapping):
        raise InputError(f"{source}: [{section}] must be a table")
    unknown = set(table) - {"polygon_m", "geojson"}
    if unknown:
        raise InputError(f"{source}: {section}: unknown field(s) {sorted(unknown)}")
    if ("polygon_m" in table) == ("geojson" in table):
        raise InputError(f"{source}: {section}: give exactly one of 'polygon_m' (local metres) or 'geojson' (a file)")
    if "polygon_m" in table:
        return checked(table["polygon_m"], source, f"{section}.polygon_m"), "polygon_m"
    reference = table["geojson"]
    if not isinstance(reference, str) or not reference:
        raise InputError(f"{source}: {section}.geojson: expected a file name, got {reference!r}")
    path = Path(reference)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    ring = np.array(_geojson_ring(path, source, section))
    local = frame.to_local(ring[:, 1], ring[:, 0], np.full(len(ring), frame.origin_height_m))
    return checked(local[:, :2].tolist(), source, f"{section}.geojson ({path})"), str(path)


def _check_outline(outline_m: np.ndarray, search_area_m: np.ndarray, source: str) -> None:
    """InputError naming the first search-area vertex outside the outline, or the crossing, if the outline does
    not contain the whole search area."""
    outside = np.flatnonzero(~polygon_contains(outline_m, search_area_m))
    if outside.size:
        x_m, y_m = search_area_m[outside[0]]
        raise InputError(f"{source}: outline: search-area vertex {outside[0]} ({x_m:g}, {y_m:g}) m lies outside "
                         "the outline (the outline must contain the search area)")
    if not as_polygon(outline_m).buffer(EDGE_TOLERANCE_M).covers(as_polygon(search_area_m)):
        raise InputError(f"{source}: outline: the search area's edges cross the outline (it must contain the "
                         "search area)")


# The smallest side of a ground image's extent (a typing mistake below it).
MIN_GROUND_IMAGE_SIDE_M = 0.1


def _raster_path(value: Any, source: str, context: str, base_dir: Path | None) -> Path:
    if not isinstance(value, str) or not value:
        raise InputError(f"{source}: {context}: expected a file name, got {value!r}")
    path = Path(value)
    return path if path.is_absolute() or base_dir is None else base_dir / path


def _parse_extent(value: Any, source: str, search_area_m: np.ndarray) -> tuple[float, float, float, float]:
    context = "ground_image.extent_m"
    if not isinstance(value, list | tuple) or len(value) != 4:
        raise InputError(f"{source}: {context}: expected [x_min, y_min, x_max, y_max] in site metres, got {value!r}")
    x_min, y_min, x_max, y_max = (validate.number(v, source, f"{context}[{k}]", limits.COORDINATE_M)
                                  for k, v in enumerate(value))
    if x_max - x_min < MIN_GROUND_IMAGE_SIDE_M or y_max - y_min < MIN_GROUND_IMAGE_SIDE_M:
        raise InputError(f"{source}: {context}: [{x_min:g}, {y_min:g}, {x_max:g}, {y_max:g}] must have x_max and "
                         f"y_max at least {MIN_GROUND_IMAGE_SIDE_M:g} m above x_min and y_min")
    corners = np.array([[x_min, y_min], [x_max, y_min], [x_max, y_max], [x_min, y_max]])
    if not as_polygon(corners).intersects(as_polygon(search_area_m)):
        raise InputError(f"{source}: {context}: [{x_min:g}, {y_min:g}, {x_max:g}, {y_max:g}] does not overlap the "
                         "search area")
    return x_min, y_min, x_max, y_max


def _checked_table(table: Any, source: str, context: str, not_a_table: str, allowed: set[str],
                   required: tuple[str, ...]) -> Mapping[str, Any]:
    """``table`` when it is a table of only ``allowed`` fields with every ``required`` one; InputError naming the
    first problem otherwise (``not_a_table``: what to say when it is no table)."""
    if not isinstance(table, Mapping):
        raise InputError(f"{source}: {not_a_table}")
    unknown = set(table) - allowed
    if unknown:
        raise InputError(f"{source}: {context}: unknown field(s) {sorted(unknown)}")
    for key in required:
        if key not in table:
            raise InputError(f"{source}: {context}: missing field '{key}'")
    return table


def _parse_ground_image(table: Any, source: str, base_dir: Path | None, search_area_m: np.ndarray) -> GroundImage:
    """The ``[ground_image]`` table: its files readable as rasters, an extent exactly where one is needed."""
    table = _checked_table(table, source, "ground_image", "[ground_image] must be a table",
                           {"path", "extent_m", "height_map"}, ("path",))
    extent = _parse_extent(table["extent_m"], source, search_area_m) if "extent_m" in table else None
    files = {"path": _raster_path(table["path"], source, "ground_image.path", base_dir)}
    if "height_map" in table:
        files["height_map"] = _raster_path(table["height_map"], source, "ground_image.height_map", base_dir)
    for key, path in files.items():
        try:
            _, _, bands, georeferenced = describe_raster(path, f"ground_image.{key}")
        except InputError as error:
            raise InputError(f"{source}: {error}") from None
        if georeferenced == (extent is not None):
            need = ("is georeferenced: leave extent_m out (it is for images without a georeference)" if georeferenced
                    else "has no georeference: give extent_m [x_min, y_min, x_max, y_max] in site metres")
            raise InputError(f"{source}: ground_image.{key} {path} {need}")
        if key == "height_map" and bands != 1:
            raise InputError(f"{source}: ground_image.height_map {path}: expected one band of heights, got {bands}")
    return GroundImage(files["path"], extent, files.get("height_map"))


def _parse_truck(index: int, table: Any, source: str) -> Truck:
    context = f"truck {index + 1}"
    table = _checked_table(table, source, context, f"{context}: expected a [[truck]] table",
                           {"name", "position_m", "heading_deg"}, ("name",))
    name = validate.name(table["name"], source, f"{context}.name")
    context = f"truck {index + 1} ({name})"
    position = None
    if "position_m" in table:
        position_m = validate.vector(table["position_m"], source, f"{context}.position_m", limits.COORDINATE_M)
        position = tuple(float(v) for v in position_m)
    heading = None
    if "heading_deg" in table:
        heading = validate.number(table["heading_deg"], source, f"{context}.heading_deg", limits.ANGLE_DEG) % 360.0
    return Truck(name, position, heading)


def parse_site(data: Mapping[str, Any], source: str = "<site>", base_dir: Path | None = None) -> Site:
    """Validate a site description given as parsed TOML; raise InputError naming the bad field."""
    unknown = set(data) - {"name", "frame", "search_area", "outline", "ground_image", "truck"}
    if unknown:
        raise InputError(f"{source}: unknown top-level field(s) {sorted(unknown)}")
    if "name" not in data:
        raise InputError(f"{source}: missing field 'name'")
    name = data["name"]
    if not isinstance(name, str) or not name:
        raise InputError(f"{source}: 'name' must be a non-empty string")
    if "frame" not in data:
        raise InputError(f"{source}: missing table [frame]")
    frame = _parse_frame(data["frame"], source)
    if "search_area" not in data:
        raise InputError(f"{source}: missing table [search_area]")
    polygon, area_source = _parse_area(data["search_area"], "search_area", frame, source, base_dir,
                                       validate_search_area)
    outline, outline_source = None, DERIVED_OUTLINE
    if "outline" in data:
        outline, outline_source = _parse_area(data["outline"], "outline", frame, source, base_dir, validate_polygon)
        _check_outline(outline, polygon, source)
        outline_source = f"the site file's [outline] ({outline_source})"
    ground_image = None
    if "ground_image" in data:
        ground_image = _parse_ground_image(data["ground_image"], source, base_dir, polygon)
    truck_tables = data.get("truck")
    if not isinstance(truck_tables, list) or not truck_tables:
        raise InputError(f"{source}: a site needs at least one [[truck]] table")
    trucks = tuple(_parse_truck(i, table, source) for i, table in enumerate(truck_tables))
    names = [truck.name for truck in trucks]
    for index, truck_name in enumerate(names):
        if truck_name in names[:index]:
            raise InputError(f"{source}: truck {index + 1}: duplicate truck name '{truck_name}'")
    return Site(name, frame, polygon, trucks, search_area_source=area_source, given_outline_m=outline,
                outline_source=outline_source, ground_image=ground_image, source=source)


def load_site(path: str | Path) -> Site:
    """Read and validate a site file; every problem is an InputError naming the file and field."""
    path = Path(path)
    return parse_site(validate.load_toml(path, "site file"), source=str(path), base_dir=path.parent)


def site_to_dict(site: Site) -> dict[str, Any]:
    """The site as plain data in the file's schema (the polygons always as local ``polygon_m``)."""
    trucks = []
    for truck in site.trucks:
        entry: dict[str, Any] = {"name": truck.name}
        if truck.position_m is not None:
            entry["position_m"] = list(truck.position_m)
        if truck.heading_deg is not None:
            entry["heading_deg"] = truck.heading_deg
        trucks.append(entry)
    data: dict[str, Any] = {
        "name": site.name,
        "frame": {
            "origin_latitude_deg": site.frame.origin_latitude_deg,
            "origin_longitude_deg": site.frame.origin_longitude_deg,
            "origin_height_m": site.frame.origin_height_m,
        },
        "search_area": {"polygon_m": site.search_area_m.tolist()},
    }
    if site.given_outline_m is not None:
        data["outline"] = {"polygon_m": site.given_outline_m.tolist()}
    if site.ground_image is not None:  # its files by absolute path: the copy may be written elsewhere
        image = site.ground_image
        data["ground_image"] = {"path": str(image.path.resolve())}
        if image.extent_m is not None:
            data["ground_image"]["extent_m"] = list(image.extent_m)
        if image.height_map is not None:
            data["ground_image"]["height_map"] = str(image.height_map.resolve())
    data["truck"] = trucks
    return data


def save_site(site: Site, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write a site file atomically; refuse to replace an existing file unless ``overwrite`` is set."""
    return validate.save_toml(path, site_to_dict(site), overwrite=overwrite)


__all__ = [
    "DERIVED_OUTLINE",
    "MIN_AREA_M2",
    "MIN_GROUND_IMAGE_SIDE_M",
    "GroundImage",
    "Site",
    "Truck",
    "load_site",
    "parse_site",
    "save_site",
    "site_to_dict",
    "validate_polygon",
    "validate_search_area",
]
