"""``rdcr scan``: plan a camera-footprint scan of an area and fly it (docs/search.md).

    rdcr scan [AREA...] --robot ROBOT.toml --height H --overlap F [--camera NAME] [--no-go X1 Y1 X2 Y2 ... | FILE]
              [--ground-z Z] [--blur-px B] [--min-coverage C] [--dry-run] [--speed V] [--accel A] [--wait]

AREA is the polygon X1 Y1 X2 Y2 X3 Y3 ... (local metres; X,Y pairs are taken too), or ``site`` (also when no
vertex is given): the search area of the site file (``--site SITE.toml`` or RDCR_SITE). ``--no-go`` (repeatable)
is one zone's vertices the same way, or a zone file (``coordinator.model.zones``: TOML in local metres, or
GeoJSON with the site file). The plan (``coordinator.search.coverage.plan_coverage``) is printed before
anything moves (with --json: one JSON line, then the reply's); ``--dry-run`` stops there, with no coordinator
needed. Otherwise the command asks the coordinator where the platform is and the trucks' winch limits, plans
from there (the approach included), prints the plan, and sends it as one path request (``fleet.send_move``)
whose capture has the coordinator record the camera's coverage in the site map as it flies.
Exit codes: 2 bad input, 3 refused (the plan, its coverage below --min-coverage, or the coordinator), 4 no
coordinator answered.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from coordinator.cli.fleet import checked, client_from_args, connection_flags, motion_flags, request_body, send_move
from coordinator.cli.main import CommandResult, Quantity
from coordinator.cli.sitemap import site_from_args
from coordinator.errors import InputError, Refusal
from coordinator.model import limits
from coordinator.model.camera import BLUR_PX, DEFAULT_BLUR_PX, OVERLAP
from firmware_host import wire as p

if TYPE_CHECKING:
    from coordinator.model.site import Site
    from coordinator.search.coverage import CoveragePlan

_FRACTION = limits.Range(0.0, 1.0, "")
# Frames the coordinator records per footprint advance (scan_capture).
KEY_FRAMES_PER_ADVANCE = 4
# How many uncovered parts the text lists (the JSON has them all).
_LISTED_PARTS = 8


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``rdcr scan``."""
    scan = subparsers.add_parser("scan", parents=[connection_flags()],
                                 help="plan a camera-footprint scan of an area and fly it")
    scan.add_argument("area", metavar="AREA", nargs="*",
                      help="vertices X1 Y1 X2 Y2 X3 Y3 ... (metres, site frame; X,Y pairs too), or 'site' (the "
                           "default): the site file's search area")
    scan.add_argument("--robot", type=Path, help="robot file: its cameras and its workspace (required)")
    scan.add_argument("--height", type=Quantity(limits.COORDINATE_M), required=True,
                      help="z of the control point along the scan, metres")
    scan.add_argument("--overlap", type=Quantity(OVERLAP), required=True,
                      help="overlap of neighbouring images, across and along the passes (fraction, 0 to 0.95)")
    scan.add_argument("--camera", help="the robot file's camera to plan for (default: its first)")
    scan.add_argument("--no-go", dest="no_go", action="append", nargs="+", default=[], metavar="X Y",
                      help="a no-go zone: vertices X1 Y1 X2 Y2 X3 Y3 ..., or a zone file (.toml, .geojson); repeatable")
    scan.add_argument("--ground-z", type=Quantity(limits.COORDINATE_M), default=0.0,
                      help="z of the highest ground to image (the rubble's top), metres (default 0)")
    scan.add_argument("--blur-px", type=Quantity(BLUR_PX), default=DEFAULT_BLUR_PX,
                      help="motion blur allowed in one exposure, pixels (default %(default)s)")
    scan.add_argument("--min-coverage", type=Quantity(_FRACTION), default=0.0,
                      help="refuse a plan that sees less of the area than this fraction (default 0)")
    scan.add_argument("--dry-run", action="store_true", help="plan and print only: nothing is sent")
    motion_flags(scan)
    scan.set_defaults(handler=_scan)


# ----------------------------------------------------------------------------------------- inputs


def _numbers(words: list[str], what: str) -> np.ndarray:
    """Vertices (k, 2) from words X Y ... or X,Y ...; InputError naming the word or the count."""
    values = []
    for word in words:
        for part in word.split(","):
            try:
                value = float(part)
            except ValueError:
                raise InputError(f"scan: {what}: expected X Y coordinates in metres, got {word!r}") from None
            if not np.isfinite(value):
                raise InputError(f"scan: {what}: not a finite number: {word!r}")
            values.append(value)
    if len(values) % 2 or len(values) < 6:
        raise InputError(f"scan: {what}: expected at least 3 vertices X Y (an even count of numbers), got "
                         f"{len(values)} number(s)")
    return np.array(values).reshape(-1, 2)


def _area(args: argparse.Namespace, site: Site | None) -> np.ndarray:
    from coordinator.model.site import validate_search_area

    if args.area in ([], ["site"]):
        if site is None:
            raise InputError("scan site: needs --site SITE.toml (the search area comes from the site file), or give "
                             "the area's vertices X1 Y1 X2 Y2 X3 Y3 ...")
        return site.search_area_m
    polygon = _numbers(args.area, "AREA")
    return validate_search_area(polygon.tolist(), "the command line", "AREA")


def _no_go(args: argparse.Namespace, site: Site | None) -> list[np.ndarray]:
    from coordinator.model.site import validate_polygon
    from coordinator.model.zones import load_zones

    zones = []
    for number, words in enumerate(args.no_go, start=1):
        if len(words) == 1 and Path(words[0]).suffix.lower() in (".toml", ".geojson", ".json"):
            zones += [zone.polygon_m for zone in load_zones(words[0], site.frame if site else None, "no-go file")]
        else:
            polygon = _numbers(words, f"--no-go {number}")
            zones.append(validate_polygon(polygon.tolist(), "the command line", f"--no-go {number}"))
    return zones


# ----------------------------------------------------------------------------------------- output


def format_plan(plan: CoveragePlan, camera_kind: str) -> str:
    """The plan as text for the crew: camera, passes, speed and its bound, coverage, duration, what is not seen."""
    bounds = ", ".join(f"{name} {value:.2f} m/s" for name, value in plan.speed_bounds_mps.items()
                       if name != plan.speed_bound)
    reachable = plan.reachable_covered_m2 / plan.reachable_m2
    lines = [
        f"scan plan: camera {plan.camera} ({camera_kind}) {plan.camera_height_m:.2f} m above the ground "
        f"(z = {plan.height_m:g} m), footprint {plan.footprint_m[0]:.2f} x {plan.footprint_m[1]:.2f} m, "
        f"{plan.ground_sample_distance_m * 1e3:.2f} mm per pixel",
        f"passes along {plan.direction_deg:.1f} deg (from +x), swath {plan.swath_m:.2f} m, spacing "
        f"{plan.spacing_m:.2f} m (overlap {plan.overlap * 100:.0f} %): {plan.passes} passes in {plan.cells} "
        f"cell(s), {plan.path_length_m:.1f} m",
        f"speed {plan.speed_mps:.2f} m/s, bound by the {plan.speed_bound} ({bounds}); a frame every "
        f"{plan.frame_spacing_m:.2f} m",
        f"coverage {plan.coverage * 100:.1f} % of the area's {plan.area_m2:.1f} m^2 ({reachable * 100:.1f} % of the "
        f"{plan.reachable_m2:.1f} m^2 the path may fly over); duration {plan.duration_s:.1f} s"
        + (f" (the winches hold it to {plan.planned_speed_mps:.2f} m/s)"
           if plan.planned_speed_mps < plan.speed_mps - 1e-9 else ""),
    ]
    if len(plan.approach_m):
        start = plan.approach_m[0]
        lines.append(f"approach {plan.approach_length_m:.1f} m from ({start[0]:.2f}, {start[1]:.2f}, {start[2]:.2f}) m")
    if plan.unreached_m2 > 0:
        lines.append(f"not reached: {plan.unreached_m2:.1f} m^2 of the area that no path inside it joins to this one "
                     "(scan it separately)")
    if plan.uncovered_m2 > 0.005:
        lines.append(f"not seen: {plan.uncovered_m2:.1f} m^2 in {len(plan.uncovered)} part(s) (besides slivers):")
        for part in plan.uncovered[:_LISTED_PARTS]:
            x_low, y_low, x_high, y_high = part.polygon.bounds
            lines.append(f"  {part.area_m2:7.1f} m^2 around ({part.centroid_m[0]:.2f}, {part.centroid_m[1]:.2f}) m, "
                         f"x {x_low:.1f} to {x_high:.1f}, y {y_low:.1f} to {y_high:.1f}")
        if len(plan.uncovered) > _LISTED_PARTS:
            lines.append(f"  ... and {len(plan.uncovered) - _LISTED_PARTS} more (--json lists them all)")
    return "\n".join(lines)


def _show(plan_text: str, plan_data: dict[str, Any], as_json: bool) -> None:
    """Print the plan now, before anything is sent."""
    print(json.dumps({"plan": plan_data}) if as_json else plan_text, flush=True)


# ----------------------------------------------------------------------------------------- the command


def _scan(args: argparse.Namespace) -> CommandResult:
    from coordinator.model.camera import find_camera
    from coordinator.model.robot import load_robot
    from coordinator.motion.planner import MotionLimits, PlannerConfig
    from coordinator.search.coverage import plan_coverage

    if args.robot is None:
        raise InputError("scan: needs --robot ROBOT.toml (the cameras and the workspace come from the robot file)")
    site = site_from_args(args)
    area = _area(args, site)
    no_go = _no_go(args, site)
    robot = load_robot(args.robot)
    camera = find_camera(robot.cameras, args.camera, str(args.robot))
    defaults = MotionLimits()
    config = PlannerConfig(limits=MotionLimits(speed_mps=args.speed or defaults.speed_mps,
                                               accel_mps2=args.accel or defaults.accel_mps2))

    def plan_from(start_m: object | None, truck_limits: dict[str, p.WinchLimits] | None) -> CoveragePlan:
        return plan_coverage(robot, camera, area, height_m=args.height, overlap=args.overlap, no_go_m=no_go,
                             ground_z_m=args.ground_z, blur_px=args.blur_px, config=config,
                             truck_limits=truck_limits, start_m=start_m)

    if args.dry_run:
        plan = plan_from(None, None)
        return _dry_run(plan, format_plan(plan, camera.kind), args.min_coverage)
    with client_from_args(args) as client:
        status = checked(client.request(p.StatusRequest())).data
        estimate = status.get("estimate")
        plan = plan_from(estimate["position_m"] if estimate else None, _truck_limits(status))
        text = format_plan(plan, camera.kind)
        _show(text, plan.to_dict(), args.json)
        _check_coverage(plan, args.min_coverage)
        waypoints = np.vstack([plan.approach_m[1:-1], plan.waypoints_m]) if len(plan.approach_m) else plan.waypoints_m
        body = request_body(p.PathRequest, waypoints_m=[tuple(map(float, point)) for point in waypoints],
                            speed_mps=plan.speed_mps, accel_mps2=args.accel, capture=scan_capture(plan))
        sent = send_move(args, body, client)
    sent.payload = {"plan": plan.to_dict(), **sent.payload}
    return sent


def scan_capture(plan: CoveragePlan) -> p.ScanCapture:
    """The path request's capture for ``plan``: the coordinator records the camera's footprint in the site map
    while the scan flies, a frame each time the platform has moved a quarter of the footprint's shorter side
    less the overlap (the camera takes many more). Sparser frames' union is a sawtooth that misses strips of
    the band the footprint sweeps: at a quarter it covers what the plan counts, within 0.1 % of the area on
    the example site (one frame per side less overlap missed 2.5 %)."""
    return p.ScanCapture(plan.camera, min(plan.footprint_m) * (1.0 - plan.overlap) / KEY_FRAMES_PER_ADVANCE,
                         plan.ground_z_m)


def _truck_limits(status: dict[str, Any]) -> dict[str, p.WinchLimits]:
    """``TRUCK/WINCH`` -> the winch limits each present truck advertises (the status reply's)."""
    return {f"{truck['name']}/{winch}": p.WinchLimits(**limits_data) for truck in status["trucks"]
            for winch, limits_data in truck["limits"].items()}


def _check_coverage(plan: CoveragePlan, minimum: float) -> None:
    if plan.coverage < minimum:
        raise Refusal(f"scan refused: the plan sees {plan.coverage * 100:.1f} % of the area, below --min-coverage "
                      f"{minimum * 100:.1f} % ({plan.uncovered_m2:.1f} m^2 not seen; see the plan above)")


def _dry_run(plan: CoveragePlan, text: str, min_coverage: float) -> CommandResult:
    """A dry run's result: the plan, exit 3 when its coverage is below --min-coverage."""
    payload = {"plan": plan.to_dict(), "dry_run": True}
    try:
        _check_coverage(plan, min_coverage)
    except Refusal as refusal:
        return CommandResult(payload, text, exit_code=Refusal.exit_code, problem=str(refusal))
    return CommandResult(payload, f"{text}\ndry run: nothing sent")


__all__ = ["format_plan", "register", "scan_capture"]
