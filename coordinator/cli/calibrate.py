"""`rdcr calibrate ...`: pole tops from ground points or GNSS, where to put ground points, crossbar alignment.

    rdcr calibrate ground ROBOT.toml MEASUREMENTS.toml -o CALIBRATED.toml [--drop NAME] [--no-priors]
    rdcr calibrate gps ROBOT.toml SITE.toml --port URL --pair TRUCK/WINCH -o CALIBRATED.toml [--fixes N]
    rdcr calibrate suggest ROBOT.toml [MEASUREMENTS.toml] [--count N] [--site SITE.toml]
    rdcr calibrate align ROBOT.toml --heading TRUCK/WINCH=DEG ... [--at X Y Z]
    rdcr calibrate guided ROBOT.toml MEASUREMENTS.toml [--site SITE.toml] ...   (coordinator/cli/guided.py)
    rdcr calibrate stretch ROBOT.toml READINGS.toml -o CALIBRATED.toml

Outputs never replace an existing file (the input included). ``ground`` refuses to write when a point
fails the outlier test, unless it is dropped (``--drop``) or accepted (``--accept-outliers``). This is
the one coordinator module that imports ``firmware_host.gnss`` (the CLI may import every package).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.calibration.alignment import align_crossbars, misalignment_sensitivity, pair_index, platform_rotation
from coordinator.calibration.design import DEFAULT_CANDIDATE_SPACING_M, candidate_points
from coordinator.calibration.gps import (
    DEFAULT_MAX_MISALIGNMENT_DEG,
    calibrate_pair_from_gps,
    gps_report,
    gps_report_text,
)
from coordinator.calibration.measurements import load_measurements
from coordinator.calibration.workflow import (
    calibrate_from_ground,
    ground_report,
    ground_report_text,
    suggest_ground_points,
    suggestion_report,
    suggestion_text,
)
from coordinator.cli.guided import add_guided_parser
from coordinator.cli.main import CommandResult, Quantity, WholeNumber
from coordinator.cli.reports import utc_stamp, write_reports
from coordinator.errors import InputError, Refusal
from coordinator.model import limits
from coordinator.model.robot import load_robot, save_robot
from coordinator.model.site import load_site

DEFAULT_FIXES = 20
DEFAULT_GNSS_TIMEOUT_S = 30.0


def _check_output(output: str, *inputs: str) -> tuple[Path, Path, Path]:
    """The output robot path and its report paths; InputError if any exists or equals an input."""
    path = Path(output)
    for source in inputs:
        if path.resolve() == Path(source).resolve():
            raise InputError(f"-o {output}: is an input file; calibration never overwrites its input")
    reports = (path.with_suffix(".report.json"), path.with_suffix(".report.txt"))
    for candidate in (path, *reports):
        if candidate.exists():
            raise InputError(f"{candidate} exists; refusing to overwrite it (choose another output)")
    return path, reports[0], reports[1]


def _ground(args: argparse.Namespace) -> CommandResult:
    robot = load_robot(args.robot)
    measurements = load_measurements(args.measurements)
    output, json_path, text_path = _check_output(args.output, args.robot, args.measurements)
    result = calibrate_from_ground(robot, measurements, use_priors=not args.no_priors, drop=args.drop or [],
                                   fit_length_offsets=args.fit_length_offsets, fit_rope=args.fit_rope)
    payload = ground_report(result)
    text = ground_report_text(result)
    if result.outliers and not args.accept_outliers:
        raise Refusal(
            f"point '{result.outliers[0]}' fails the outlier test; nothing written. Re-measure it, or run again "
            f"with --drop {result.outliers[0]} (or --accept-outliers).\n{text}"
        )
    worst = result.worst
    header = (
        f"Calibrated by `rdcr calibrate ground` at {utc_stamp()} from {args.measurements} ({result.method}, "
        f"{len(result.points)} points)\nworst pole-top uncertainty {worst.sigma_3d_m * 1e3:.1f} mm (1 sigma, "
        f"{worst.key}); report: {json_path.name}"
    )
    save_robot(result.robot, output, header=header)
    write_reports(json_path, text_path, payload, text)
    payload["output"] = str(output)
    payload["report_files"] = [str(json_path), str(text_path)]
    return CommandResult(payload, f"{text}\nwrote {output} and {json_path.name}, {text_path.name}",
                         files=[str(output), str(json_path), str(text_path)])


def _stretch(args: argparse.Namespace) -> CommandResult:
    from coordinator.calibration.stretch_test import (
        fit_stretch_test,
        load_stretch_test,
        stretch_report,
        stretch_report_text,
    )

    robot = load_robot(args.robot)
    test = load_stretch_test(args.readings)
    if test.robot_name is not None and test.robot_name != robot.name:
        raise InputError(f"{test.source}: taken with robot '{test.robot_name}', but the robot file {robot.source} "
                         f"is '{robot.name}'")
    output, json_path, text_path = _check_output(args.output, args.robot, args.readings)
    fit = fit_stretch_test(robot, test.held_at_m, test.readings, test.tension_sigma_n)
    assert robot.cable is not None
    payload = stretch_report(fit)
    text = stretch_report_text(fit, robot.cable)
    header = (f"Rope from `rdcr calibrate stretch` at {utc_stamp()} from {args.readings} ({len(test.readings)} "
              f"steps); report: {json_path.name}")
    save_robot(dataclasses.replace(robot, cable=fit.rope), output, header=header)
    write_reports(json_path, text_path, payload, text)
    payload["output"] = str(output)
    payload["report_files"] = [str(json_path), str(text_path)]
    return CommandResult(payload, f"{text}\nwrote {output} and {json_path.name}, {text_path.name}",
                         files=[str(output), str(json_path), str(text_path)])


def _receiver_fix(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any], str]:
    """``--port``: one averaged fix read from the receiver; ({pair: fix}, reader report, source text)."""
    from firmware_host.gnss import GnssError, GnssPortError, measure_position, quality_name

    if args.fixes < 1:
        raise InputError(f"--fixes: must be >= 1, got {args.fixes}")
    qualities = args.quality or [4]
    try:
        fix, stats = measure_position(
            args.port, args.fixes, qualities=frozenset(qualities), timeout_s=args.timeout_s,
            max_differential_age_s=args.max_correction_age_s, baudrate=args.baudrate,
        )
    except GnssPortError as error:
        raise InputError(str(error)) from None
    except GnssError as error:  # the receiver did not deliver: a valid request that cannot be done
        raise Refusal(str(error)) from None
    reader = {"port": args.port, "seen": stats.summary(), "bad_checksums": stats.bad_checksums,
              "stale": stats.stale, "accepted_quality": [quality_name(q) for q in qualities]}
    return {args.pair: fix}, reader, f"{fix.count} GNSS fixes on {args.port}"


def _fleet_fixes(args: argparse.Namespace, robot: Any, site: Any) -> tuple[dict[str, Any], dict[str, Any], str]:
    """``--fleet``: the latest fix each truck agent publishes; pairs of trucks that sent none are left out."""
    from coordinator.zenoh_session import open_session
    from firmware_host import wire as p

    trucks = [pair.truck for pair in robot.pairs]
    shared = sorted({truck for truck in trucks if trucks.count(truck) > 1})
    if shared:
        raise InputError(f"--fleet assumes one pole (one pair) per truck; {', '.join(shared)} carry several")
    fixes: dict[str, p.GnssFix] = {}

    def on_fix(sample: Any) -> None:
        try:
            body = p.unpack(sample.payload, str(sample.key_expr), p.GnssFix).body
        except p.ProtocolError:
            return
        if body.truck in trucks and min(body.qualities, default=0) in (args.quality or [4]):
            fixes[body.truck] = body

    session = open_session(connect=[args.connect], mode="client")
    try:
        subscriber = session.declare_subscriber(p.truck_key(site.name, "*", "gnss"), on_fix)
        deadline = time.monotonic() + args.timeout_s
        while len(fixes) < len(trucks) and time.monotonic() < deadline:
            time.sleep(0.05)
        subscriber.undeclare()
    finally:
        session.close()
    if not fixes:
        raise Refusal(f"no truck of site {site.name!r} published a GNSS fix at {args.connect} within "
                      f"{args.timeout_s:g} s (do the truck files have a [gnss] receiver?)")
    missing = [truck for truck in trucks if truck not in fixes]
    reader = {"connect": args.connect, "trucks": sorted(fixes), "missing": missing}
    by_pair = {pair.key: fixes[pair.truck] for pair in robot.pairs if pair.truck in fixes}
    return by_pair, reader, f"the GNSS fixes published by {', '.join(sorted(fixes))}"


def _gps(args: argparse.Namespace) -> CommandResult:
    robot = load_robot(args.robot)
    site = load_site(args.site)
    if args.fleet == (args.port is not None):
        raise InputError("calibrate gps: give either --port URL --pair TRUCK/WINCH (one receiver) or --fleet")
    if args.port is not None:
        if args.pair is None:
            raise InputError("calibrate gps: --port needs --pair TRUCK/WINCH (the pole carrying the receiver)")
        pair_index(robot, args.pair)
    output, json_path, text_path = _check_output(args.output, args.robot, args.site)
    fixes, reader, source = _fleet_fixes(args, robot, site) if args.fleet else _receiver_fix(args)
    reports, texts = [], []
    for key, fix in fixes.items():
        result = calibrate_pair_from_gps(
            robot, site, key, fix, antenna_height_m=args.antenna_height_m, heading_deg=args.heading_deg,
            crossbar_length_m=args.crossbar_length_m, max_misalignment_deg=args.max_misalignment_deg,
        )
        robot = result.robot
        reports.append(gps_report(result))
        texts.append(gps_report_text(result))
    payload = reports[0] if len(reports) == 1 else {"pairs": reports}
    payload["reader"] = reader
    text = "\n".join(texts) + f"\n  source: {source}"
    if reader.get("missing"):
        text += f"\n  no fix from: {', '.join(reader['missing'])} (their pulleys are unchanged)"
    header = f"Calibrated by `rdcr calibrate gps` at {utc_stamp()}: {', '.join(fixes)} from {source}"
    save_robot(robot, output, header=header)
    write_reports(json_path, text_path, payload, text)
    payload["output"] = str(output)
    return CommandResult(payload, f"{text}\nwrote {output}", files=[str(output), str(json_path), str(text_path)])


def _suggest(args: argparse.Namespace) -> CommandResult:
    robot = load_robot(args.robot)
    measurements = load_measurements(args.measurements) if args.measurements else None
    region = None if args.site is None else load_site(args.site).search_area_m
    ground_z = 0.0
    if measurements is not None and measurements.surveyed:
        ground_z = float(np.median([p.position_m[2] for p in measurements.surveyed]))
    if args.spacing_m <= 0:
        raise InputError(f"--spacing-m: must be > 0, got {args.spacing_m}")
    candidates = candidate_points(robot, region, ground_z, args.spacing_m)
    suggestion = suggest_ground_points(
        robot, measurements, count=args.count, use_priors=not args.no_priors, candidates_m=candidates
    )
    payload = suggestion_report(suggestion)
    payload["candidates"] = len(candidates)
    return CommandResult(payload, suggestion_text(suggestion))


def _parse_heading(text: str) -> tuple[str, float]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected TRUCK/WINCH=DEGREES, got {text!r}")
    return key, Quantity(limits.ANGLE_DEG)(value)


def _align(args: argparse.Namespace) -> CommandResult:
    robot = load_robot(args.robot)
    headings = dict(args.heading or [])
    if not headings:
        headings = {pair.key: pair.pole.heading_deg for pair in robot.pairs
                    if pair.pole is not None and pair.pole.heading_deg is not None}
    if not headings:
        raise InputError("no crossbar heading: give --heading TRUCK/WINCH=DEG (or heading_deg in the pole priors)")
    for key in headings:
        pair_index(robot, key)
    position = np.array(args.at if args.at is not None else [*robot.virtual_pulleys_m[:, :2].mean(axis=0), 3.0])
    turns = align_crossbars(robot, headings, args.platform_yaw_deg)
    misalignment = np.zeros(robot.pair_count)
    for turn in turns:
        misalignment[robot.keys.index(turn.key)] = -turn.rotation_deg  # misaligned by minus the needed turn
    pose = platform_rotation(robot, misalignment, position)
    sensitivity = misalignment_sensitivity(robot, position)
    payload = {
        "position_m": position.tolist(),
        "crossbars": [
            {"pair": t.key, "heading_deg": t.heading_deg, "side_bearing_deg": t.side_bearing_deg,
             "rotate_deg": t.rotation_deg}
            for t in turns
        ],
        "platform_rotation_now": {"roll_deg": pose.roll_deg, "pitch_deg": pose.pitch_deg, "yaw_deg": pose.yaw_deg,
                                  "rotation_deg": pose.rotation_deg,
                                  "offset_mm": ((pose.position_m - position) * 1e3).tolist()},
        "rotation_per_degree": {key: {"rotation_deg": float(s[0]), "yaw_deg": float(s[1])}
                                for key, s in zip(robot.keys, sensitivity, strict=True)},
    }
    lines = [f"crossbar alignment (platform yaw {args.platform_yaw_deg:g} deg), quoted at "
             f"({position[0]:.1f}, {position[1]:.1f}, {position[2]:.1f}) m:"]
    for turn in turns:
        per = sensitivity[robot.keys.index(turn.key)]
        lines.append(
            f"  {turn.key:<10} heading {turn.heading_deg:6.1f} deg, side {turn.side_bearing_deg:6.1f} deg: turn "
            f"{turn.rotation_deg:+6.2f} deg (clockwise positive); 1 deg off rotates the platform {per[0]:.2f} deg "
            f"({per[1]:+.2f} deg yaw)"
        )
    lines.append(
        f"  as they stand the platform would turn {pose.rotation_deg:.2f} deg (roll {pose.roll_deg:+.2f}, pitch "
        f"{pose.pitch_deg:+.2f}, yaw {pose.yaw_deg:+.2f}) and move "
        f"{np.linalg.norm(pose.position_m - position) * 1e3:.0f} mm"
    )
    return CommandResult(payload, "\n".join(lines))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `rdcr calibrate` and its subcommands."""
    group = subparsers.add_parser("calibrate", help="calibrate the pole tops (ground points, GNSS), align crossbars")
    commands = group.add_subparsers(dest="calibrate_command", metavar="SUBCOMMAND", parser_class=type(group))

    ground = commands.add_parser("ground", help="pole tops from pair lengths read at surveyed ground points")
    ground.add_argument("robot", help="robot file (its pole tables are the crew's priors)")
    ground.add_argument("measurements", help="measurement file (MEASUREMENTS.toml)")
    ground.add_argument("-o", "--output", required=True, help="calibrated robot file to write (must not exist)")
    ground.add_argument("--drop", action="append", metavar="NAME", help="leave out a point (repeatable)")
    ground.add_argument("--no-priors", action="store_true", help="ignore the pole priors of the robot file")
    ground.add_argument("--accept-outliers", action="store_true", help="write even if a point fails the test")
    ground.add_argument("--fit-length-offsets", action="store_true",
                        help="also fit a constant offset per pair's readings (encoder initialisation error)")
    ground.add_argument("--fit-rope", action="store_true",
                        help="also fit the rope's axial stiffness and linear mass (robot file with a [cable]; points "
                             "at several heights across the workspace)")
    ground.set_defaults(handler=_ground)

    stretch = commands.add_parser("stretch", help="the rope's EA and linear mass from a stretch test's readings")
    stretch.add_argument("robot", help="robot file (its [cable] is the rope to fit)")
    stretch.add_argument("readings", help="stretch-test readings (READINGS.toml: docs/calibration.md)")
    stretch.add_argument("-o", "--output", required=True, help="robot file with the fitted rope (must not exist)")
    stretch.set_defaults(handler=_stretch)

    gps = commands.add_parser("gps", help="pole tops from GNSS receivers: one on a port, or every truck's (--fleet)")
    gps.add_argument("robot")
    gps.add_argument("site", help="site file (its frame converts WGS-84 to local)")
    gps.add_argument("--port", help="pyserial URL of the receiver, e.g. /dev/ttyUSB0")
    gps.add_argument("--pair", help="which pair's pole carries the receiver on --port: TRUCK/WINCH")
    gps.add_argument("--fleet", action="store_true", help="take the fixes the truck agents publish")
    gps.add_argument("--connect", default=os.environ.get("RDCR_CONNECT", "tcp/127.0.0.1:7447"),
                     help="with --fleet: a Zenoh endpoint of the site network (env RDCR_CONNECT)")
    gps.add_argument("-o", "--output", required=True)
    gps.add_argument("--fixes", type=WholeNumber(1, 100_000), default=DEFAULT_FIXES,
                     help=f"fixes to average (default {DEFAULT_FIXES})")
    gps.add_argument("--quality", type=WholeNumber(0, 9), action="append",
                     help="accepted GGA fix quality (default 4, RTK fixed)")
    gps.add_argument("--timeout-s", type=Quantity(limits.DURATION_S), default=DEFAULT_GNSS_TIMEOUT_S,
                     help="to read the fixes (--port) or to hear from every truck (--fleet)")
    gps.add_argument("--baudrate", type=WholeNumber(300, 4_000_000), default=115200)
    gps.add_argument("--max-correction-age-s", type=Quantity(limits.DURATION_S), default=30.0,
                     help="reject RTK/DGPS fixes with older corrections")
    gps.add_argument("--antenna-height-m", type=Quantity(limits.OFFSET_M), default=0.0,
                     help="antenna phase centre above the pulleys' exit height")
    gps.add_argument("--heading-deg", type=Quantity(limits.ANGLE_DEG), default=None,
                     help="crossbar bearing, pulley 1 -> 2, clockwise from north (default: pole prior)")
    gps.add_argument("--crossbar-length-m", type=Quantity(limits.POSITIVE_DISTANCE_M), default=None)
    gps.add_argument("--max-misalignment-deg", type=Quantity(limits.SIGMA_DEG), default=DEFAULT_MAX_MISALIGNMENT_DEG)
    gps.set_defaults(handler=_gps)

    suggest = commands.add_parser("suggest", help="where to put the next ground points")
    suggest.add_argument("robot")
    suggest.add_argument("measurements", nargs="?", help="the points measured so far (optional)")
    suggest.add_argument("--count", type=WholeNumber(1, 100), default=3)
    suggest.add_argument("--site", help="site file: candidates inside its search area")
    suggest.add_argument("--spacing-m", type=Quantity(limits.STEP_M), default=DEFAULT_CANDIDATE_SPACING_M)
    suggest.add_argument("--no-priors", action="store_true")
    suggest.set_defaults(handler=_suggest)

    align = commands.add_parser("align", help="how far to turn each crossbar; what misalignment does")
    align.add_argument("robot")
    align.add_argument("--heading", type=_parse_heading, action="append", metavar="TRUCK/WINCH=DEG",
                       help="measured crossbar bearing (repeatable; default: the pole priors)")
    align.add_argument("--platform-yaw-deg", type=Quantity(limits.ANGLE_DEG), default=0.0)
    align.add_argument("--at", type=Quantity(limits.COORDINATE_M), nargs=3, metavar=("X", "Y", "Z"),
                       help="where to quote the platform rotation (default: centre, 3 m up)")
    align.set_defaults(handler=_align)

    add_guided_parser(commands)

    def _missing(_: argparse.Namespace) -> CommandResult:
        raise InputError("rdcr calibrate: choose a subcommand: ground, gps, suggest, align, guided")

    group.set_defaults(handler=_missing)
