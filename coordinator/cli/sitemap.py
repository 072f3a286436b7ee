"""Site map commands: markers, their history, the GIS exports and the map drawing.

    rdcr mark [add] X Y [--z Z] --kind survivor|hazard|void|landmark [--note TEXT]
    rdcr mark edit NAME [--kind K] [--note TEXT] [--x X --y Y] [--z Z]
    rdcr mark retire NAME [--note WHY]
    rdcr mark history NAME
    rdcr marks [--all]
    rdcr map export [--geojson FILE] [--kml FILE] [--all]
    rdcr map show --png FILE [--robot ROBOT.toml] [--height H]
    rdcr map info
    rdcr map robot NAME [--note TEXT]            register a daughter robot (its track and reports are kept)

Every command opens the site map store (``coordinator.sitemap.store``) on this laptop directly: ``--map FILE``
(env RDCR_MAP), by default ``sitemap-<site>.sqlite`` in the state directory (``rdcr-coordinator --state-dir``'s
default for the user running the command: ``$STATE_DIRECTORY``, else ``$XDG_STATE_HOME/rdcr``).
``--site SITE.toml`` (env RDCR_SITE, when it names a file) gives the site: its name picks the default map, its
outline bounds the markers, and the first marker made creates the map. History rows name the operator as
``USER.HOST``. Exit codes: 0 done, 2 bad input (a position outside the site, an unknown marker: the message
names the known ones), 3 refused (a retired marker, a map of another site or schema).
docs/sitemap.md.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from coordinator.cli.main import CommandResult, Quantity
from coordinator.errors import InputError
from coordinator.model import limits
from coordinator.model.site import Site, load_site
from coordinator.sitemap.georef import geo_positions
from coordinator.sitemap.store import (
    DROP_REASONS,
    MARKER_KINDS,
    HistoryEntry,
    Marker,
    SiteMap,
    map_file_name,
    seen_ground,
    utc_text,
)
from firmware_host.runtime.atomic_write import write_text_atomically


class _AnyWordPasses(Mapping[str, argparse.ArgumentParser]):
    """The subcommand table as argparse's choice check sees it: every word passes (``_DefaultSubcommand`` then
    routes a word that names no subcommand to the default one)."""

    def __init__(self, table: dict[str, argparse.ArgumentParser]) -> None:
        self._table = table

    def __getitem__(self, name: str) -> argparse.ArgumentParser:
        return self._table[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._table)

    def __len__(self) -> int:
        return len(self._table)

    def __contains__(self, word: object) -> bool:
        return True


class _DefaultSubcommand(argparse._SubParsersAction):
    """Subcommands with a default: a first word that names none of them starts ``default_command``
    (``rdcr mark 3 4 ...`` is ``rdcr mark add 3 4 ...``)."""

    def __init__(self, *args: Any, default_command: str, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.default_command = default_command
        self.choices = _AnyWordPasses(self._name_parser_map)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        if values and values[0] not in self._name_parser_map:
            try:
                float(values[0])
            except ValueError:
                parser.error(f"unknown subcommand {values[0]!r} (choose from {', '.join(self._name_parser_map)}, "
                             f"or give X Y for {self.default_command})")
            values = [self.default_command, *values]
        super().__call__(parser, namespace, values, option_string)


def add_map_flag(group: argparse._ArgumentGroup | argparse.ArgumentParser) -> None:
    """``--map FILE`` (env RDCR_MAP) as ``map_path``."""
    group.add_argument("--map", type=Path, dest="map_path", default=os.environ.get("RDCR_MAP") or None,
                       help="site map file (env RDCR_MAP; default: sitemap-<site>.sqlite in the state directory)")


def _store_flags() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_argument_group("site map")
    group.add_argument("--site", type=Path, help="site file (env RDCR_SITE): the map's site, outline and frame")
    add_map_flag(group)
    return common


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``mark``, ``marks`` and ``map``."""
    common = _store_flags()
    kinds = {"choices": MARKER_KINDS, "metavar": "|".join(MARKER_KINDS)}
    mark = subparsers.add_parser("mark", help="make, edit, retire a marker; its history",
                                 description="Markers on the site map. `rdcr mark X Y --kind K` makes one "
                                 "(the word `add` may be left out).")
    commands = mark.add_subparsers(dest="mark_command", metavar="SUBCOMMAND", parser_class=type(mark),
                                   action=_DefaultSubcommand, default_command="add")
    add = commands.add_parser("add", parents=[common], help="make a marker at X Y (site frame, m)")
    add.add_argument("position", metavar="X Y", nargs=2, type=Quantity(limits.COORDINATE_M),
                     help="site-frame position, m (x east, y north)")
    add.add_argument("--z", type=Quantity(limits.COORDINATE_M), default=0.0, help="height, m (default 0: ground)")
    add.add_argument("--kind", required=True, **kinds, help="what is there")
    add.add_argument("--note", default="", help="one line of text")
    add.set_defaults(handler=_add)
    edit = commands.add_parser("edit", parents=[common], help="change a marker's kind, note or position")
    edit.add_argument("name", metavar="NAME", help="marker name (M1, ...)")
    edit.add_argument("--kind", **kinds, help="new kind")
    edit.add_argument("--note", help="new note (replaces the old one)")
    edit.add_argument("--x", type=Quantity(limits.COORDINATE_M), dest="x_m", help="new x, m (with --y)")
    edit.add_argument("--y", type=Quantity(limits.COORDINATE_M), dest="y_m", help="new y, m (with --x)")
    edit.add_argument("--z", type=Quantity(limits.COORDINATE_M), dest="z_m", help="new height, m")
    edit.set_defaults(handler=_edit)
    retire = commands.add_parser("retire", parents=[common], help="retire a marker (kept in the history)")
    retire.add_argument("name", metavar="NAME", help="marker name")
    retire.add_argument("--note", default="", help="why (kept in the history)")
    retire.set_defaults(handler=_retire)
    history = commands.add_parser("history", parents=[common], help="a marker's creates, edits, retire and reports")
    history.add_argument("name", metavar="NAME", help="marker name")
    history.set_defaults(handler=_history)

    marks = subparsers.add_parser("marks", parents=[common], help="list the markers")
    marks.add_argument("--all", action="store_true", help="retired markers too")
    marks.set_defaults(handler=_marks)

    site_map = subparsers.add_parser("map", help="export, draw or describe the site map")
    map_commands = site_map.add_subparsers(dest="map_command", metavar="SUBCOMMAND", parser_class=type(site_map))
    export = map_commands.add_parser("export", parents=[common], help="GeoJSON (QGIS) and KML (Google Earth)")
    export.add_argument("--geojson", type=Path, help="GeoJSON file to write (RFC 7946, WGS-84)")
    export.add_argument("--kml", type=Path, help="KML 2.2 file to write")
    export.add_argument("--all", action="store_true", help="retired markers too")
    export.set_defaults(handler=_export)
    show = map_commands.add_parser("show", parents=[common], help="draw the site map to a PNG")
    show.add_argument("--png", type=Path, required=True, help="PNG file to write")
    show.add_argument("--robot", type=Path, help="robot file: draw its poles and its workspace at the scan height")
    show.add_argument("--height", type=Quantity(limits.COORDINATE_M), dest="height_m",
                      help="scan height of the workspace outline, m (default half the lowest pulley height)")
    show.set_defaults(handler=_show)
    info = map_commands.add_parser("info", parents=[common], help="what the map holds; dropped reports by reason")
    info.set_defaults(handler=_info)
    robot = map_commands.add_parser("robot", parents=[common], help="register a daughter robot")
    robot.add_argument("robot_id", metavar="NAME", help="the daughter robot's id in its reports")
    robot.add_argument("--note", default="", help="one line of text")
    robot.set_defaults(handler=_register_robot)


# ----------------------------------------------------------------------------------------- opening


def site_from_args(args: argparse.Namespace) -> Site | None:
    """The site file from --site, else RDCR_SITE when it names a file; None without one (RDCR_SITE a name)."""
    if args.site is not None:
        return load_site(args.site)
    source = os.environ.get("RDCR_SITE", "")
    return load_site(source) if source and (source.endswith(".toml") or Path(source).is_file()) else None


def default_map_path(site_name: str) -> Path:
    """``sitemap-<site>.sqlite`` (``map_file_name``) in this user's default state directory of the coordinator."""
    from coordinator.service.config import default_state_dir

    return default_state_dir() / map_file_name(site_name)


def _required_site(args: argparse.Namespace, why: str) -> Site:
    """The site file of ``site_from_args``; InputError saying ``why`` this command needs it when none is given."""
    site = site_from_args(args)
    if site is None:
        raise InputError(f"{why}: give the site file with --site SITE.toml (or RDCR_SITE)")
    return site


def _open(args: argparse.Namespace, site: Site | None) -> SiteMap:
    """The store that --map (or the site's default map) names, opened with ``site``."""
    path = args.map_path
    if path is None:
        if site is None:
            raise InputError("which site map? give --site SITE.toml or --map FILE (or set RDCR_SITE to a site file)")
        path = default_map_path(site.name)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise InputError(f"cannot make the state directory {path.parent}: {error.strerror or error}") from None
    return SiteMap(path, site)


def _operator() -> str:
    from coordinator.client import operator_name

    return operator_name()


# ----------------------------------------------------------------------------------------- markers


def _marker_payload(site_map: SiteMap, markers: list[Marker]) -> list[dict[str, Any]]:
    """Markers as plain data with where they are on the Earth."""
    positions = geo_positions(site_map.frame, np.array([marker.position_m for marker in markers]))
    return [{**marker.to_dict(), "latitude_deg": position.latitude_deg, "longitude_deg": position.longitude_deg,
             "height_m": position.height_m, "mgrs": position.mgrs, "usng": position.usng}
            for marker, position in zip(markers, positions, strict=True)]


def _describe(entry: dict[str, Any]) -> str:
    x_m, y_m, z_m = entry["position_m"]
    return (f"{entry['name']} {entry['kind']}{' (retired)' if entry['retired'] else ''} at x {x_m:.2f}, y {y_m:.2f}, "
            f"z {z_m:.2f} m: {entry['latitude_deg']:.7f} N, {entry['longitude_deg']:.7f} E, USNG {entry['usng']}"
            + (f", note {entry['note']!r}" if entry["note"] else ""))


def _one(site_map: SiteMap, marker: Marker, verb: str) -> CommandResult:
    (entry,) = _marker_payload(site_map, [marker])
    return CommandResult({"map": str(site_map.path), "site": site_map.site_name, "marker": entry},
                         f"{verb} {_describe(entry)}\n  (site map {site_map.path})")


def _add(args: argparse.Namespace) -> CommandResult:
    with _open(args, _required_site(args, "rdcr mark checks the position against the site's outline")) as site_map:
        marker = site_map.add_marker(args.kind, (*args.position, args.z), operator=_operator(), note=args.note)
        return _one(site_map, marker, "made")


def _edit(args: argparse.Namespace) -> CommandResult:
    if (args.x_m is None) != (args.y_m is None):
        raise InputError("rdcr mark edit: give --x and --y together (the new position in the site frame)")
    moves = args.x_m is not None or args.z_m is not None
    site = (_required_site(args, "rdcr mark edit --x/--y/--z checks the position against the site's outline")
            if moves else site_from_args(args))
    with _open(args, site) as site_map:
        position = None
        if moves:
            old_x_m, old_y_m, old_z_m = site_map.marker(args.name).position_m
            position = (old_x_m if args.x_m is None else args.x_m, old_y_m if args.y_m is None else args.y_m,
                        old_z_m if args.z_m is None else args.z_m)
        marker = site_map.edit_marker(args.name, operator=_operator(), kind=args.kind, note=args.note,
                                      position_m=position)
        return _one(site_map, marker, "edited")


def _retire(args: argparse.Namespace) -> CommandResult:
    with _open(args, site_from_args(args)) as site_map:
        return _one(site_map, site_map.retire_marker(args.name, operator=_operator(), comment=args.note), "retired")


def _change_text(entry: HistoryEntry) -> str:
    new = entry.new
    if entry.old is None:
        return (f"{new['kind']} at ({new['x_m']:.2f}, {new['y_m']:.2f}, {new['z_m']:.2f}) m"
                + (f", note {new['note']!r}" if new["note"] else ""))
    if entry.action == "retire":
        return "retired" + (f": {entry.comment}" if entry.comment else "")
    changes = [f"{key} {entry.old[key]!r} -> {new[key]!r}" for key in new if new[key] != entry.old[key]]
    return ", ".join(changes)


def _history(args: argparse.Namespace) -> CommandResult:
    with _open(args, site_from_args(args)) as site_map:
        marker = site_map.marker(args.name)
        entries = site_map.history(marker.name)
        reports = [report for report in site_map.survivor_reports() if report.marker == marker.name]
    lines = [f"{marker.name} (site map {site_map.path}):"]
    lines += [f"  {entry.time_utc}  {entry.action:<6}  by {entry.operator}: {_change_text(entry)}" for entry in entries]
    if reports:
        lines.append("  reports:")
        lines += [f"  {utc_text(report.time_s)}  {report.robot_id or '-'} ({report.operator}): {report.text}"
                  for report in reports]
    payload = {"map": str(site_map.path), "marker": marker.name,
               "history": [asdict(entry) for entry in entries], "reports": [asdict(report) for report in reports]}
    return CommandResult(payload, "\n".join(lines))


def _marks(args: argparse.Namespace) -> CommandResult:
    with _open(args, site_from_args(args)) as site_map:
        markers = site_map.markers(include_retired=args.all)
        hidden = 0 if args.all else len(site_map.markers(include_retired=True)) - len(markers)
        entries = _marker_payload(site_map, markers)
    header = (f"site map {site_map.path} (site {site_map.site_name}): {len(entries)} marker(s)"
              + (f", {hidden} retired not shown (--all)" if hidden else ""))
    lines = [header]
    if entries:
        lines.append(f"{'name':<5} {'kind':<9} {'x (m)':>8} {'y (m)':>8} {'z (m)':>6}  {'USNG / MGRS':<19} "
                     f"{'updated (UTC)':<19}  note")
        for entry in entries:
            x_m, y_m, z_m = entry["position_m"]
            kind = entry["kind"] + ("*" if entry["retired"] else "")
            lines.append(f"{entry['name']:<5} {kind:<9} {x_m:>8.2f} {y_m:>8.2f} {z_m:>6.2f}  {entry['usng']:<19} "
                         f"{entry['updated_utc'][:19].replace('T', ' '):<19}  {entry['note']}")
        if args.all and any(entry["retired"] for entry in entries):
            lines.append("* retired")
    return CommandResult({"map": str(site_map.path), "site": site_map.site_name, "markers": entries},
                         "\n".join(lines))


# ----------------------------------------------------------------------------------------- the map


def _write(path: Path, text: str) -> str:
    try:
        write_text_atomically(path, text)
    except OSError as error:
        raise InputError(f"cannot write {path}: {error.strerror or error}") from None
    return str(path)


def _export(args: argparse.Namespace) -> CommandResult:
    from coordinator.sitemap.export import feature_collection, geojson_text, kml_text

    if args.geojson is None and args.kml is None:
        raise InputError("rdcr map export: give --geojson FILE, --kml FILE or both")
    site = site_from_args(args)
    with _open(args, site) as site_map:
        collection = feature_collection(site_map, site, include_retired=args.all)
    files = []
    if args.geojson is not None:
        files.append(_write(args.geojson, geojson_text(collection)))
    if args.kml is not None:
        files.append(_write(args.kml, kml_text(collection)))
    layers: dict[str, int] = {}
    for feature in collection["features"]:
        layers[feature["properties"]["layer"]] = layers.get(feature["properties"]["layer"], 0) + 1
    counts = ", ".join(f"{count} {layer}" for layer, count in layers.items()) or "no features"
    return CommandResult({"map": str(site_map.path), "site": site_map.site_name, "features": layers, "files": files},
                         f"exported {counts} (WGS-84) from {site_map.path}\n  wrote " + ", ".join(files), files=files)


def _show(args: argparse.Namespace) -> CommandResult:
    from coordinator.sitemap.plot import plot_site_map  # matplotlib only when a figure is asked for

    robot = None
    if args.robot is not None:
        from coordinator.model.robot import load_robot
        from coordinator.model.workspace import default_heights_m, pairs_not_above

        robot = load_robot(args.robot)
    site = _required_site(args, "rdcr map show draws the site's outline, search area and trucks")
    height_m = args.height_m
    if robot is not None:
        height_m = default_heights_m(robot)[-1] if height_m is None else height_m
        low = pairs_not_above(robot, height_m)
        if low:
            raise InputError(f"--height {height_m:g} m is not below the (virtual) pulleys of {', '.join(low)}")
    with _open(args, site) as site_map:
        path = str(plot_site_map(args.png, site_map, site, robot=robot, scan_height_m=height_m))
        markers = len(site_map.markers())
    return CommandResult({"map": str(site_map.path), "png": path, "markers": markers, "scan_height_m": height_m},
                         f"drew site map {site_map.path} ({markers} markers) to {path}", files=[path])


def _info(args: argparse.Namespace) -> CommandResult:
    site = site_from_args(args)
    with _open(args, site) as site_map:
        markers = site_map.markers(include_retired=True)
        records = site_map.coverage()
        tracks = site_map.tracks()
        drops, last = site_map.drop_counts(), site_map.last_drops()
        reports = len(site_map.survivor_reports())
        version = site_map.schema_version
    active = [marker for marker in markers if not marker.retired]
    by_kind = {kind: sum(marker.kind == kind for marker in active) for kind in MARKER_KINDS}
    seen = seen_ground(records)
    covered_m2 = float(seen.area)
    area = shapely.Polygon(site.search_area_m) if site is not None else None
    area_fraction = float(shapely.intersection(seen, area).area / area.area) if area is not None else None
    payload = {"map": str(site_map.path), "site": site_map.site_name, "schema_version": version,
               "markers": {"active": len(active), "retired": len(markers) - len(active), "by_kind": by_kind},
               "coverage": {"records": len(records), "covered_m2": covered_m2, "search_area_fraction": area_fraction},
               "robots": {robot_id: len(points) for robot_id, points in tracks.items()},
               "survivor_reports": reports, "dropped": drops,
               "last_dropped": {reason: {"time_utc": when, "detail": detail}
                                for reason, (when, detail) in last.items()}}
    lines = [f"site map {site_map.path}: site {site_map.site_name}, schema version {version}",
             f"  markers: {len(active)} active ({', '.join(f'{n} {k}' for k, n in by_kind.items())}), "
             f"{len(markers) - len(active)} retired; {reports} survivor report(s)",
             f"  coverage: {len(records)} record(s), {covered_m2:.1f} m^2 seen"
             + (f", {area_fraction * 100:.1f} % of the search area" if area_fraction is not None else ""),
             "  daughter robots: " + (", ".join(f"{robot_id} ({len(points)} points)"
                                                for robot_id, points in tracks.items()) or "none registered"),
             "  dropped: " + ", ".join(f"{drops[reason]} {reason}" for reason in DROP_REASONS)]
    lines += [f"    last {reason} at {when}: {detail}" for reason, (when, detail) in last.items()]
    return CommandResult(payload, "\n".join(lines))


def _register_robot(args: argparse.Namespace) -> CommandResult:
    with _open(args, site_from_args(args)) as site_map:
        site_map.register_robot(args.robot_id, args.note)
        robots = site_map.robots()
    return CommandResult({"map": str(site_map.path), "robot": args.robot_id, "robots": robots},
                         f"registered daughter robot {args.robot_id} in {site_map.path} (robots: {', '.join(robots)})")
