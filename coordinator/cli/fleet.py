"""Operator fleet commands: requests to the running coordinator over Zenoh.

    rdcr status [--once]                       live table of trucks, clocks, winches, move, estimate
    rdcr move X Y Z [--speed V] [--accel A] [--wait]    (Ctrl-C while waiting stops the move)
    rdcr scan ...                              a camera-footprint scan (coordinator/cli/scan.py)
    rdcr stop [--reason TEXT]
    rdcr estop [--reason TEXT]
    rdcr reset [TRUCK[/WINCH]]
    rdcr home TRUCK/WINCH LENGTH
    rdcr jog TRUCK/WINCH RATE --for S
    rdcr jog TRUCK/WINCH --hold [--rate R]     hold + / - on the terminal (coordinator/cli/jog.py)
    rdcr jog --cartesian [--rate R]            hold arrows / PgUp / PgDn: the control point

Connection (every command): ``--connect ENDPOINT`` (env RDCR_CONNECT, default tcp/127.0.0.1:7447),
``--site SITE.toml`` or ``--site-name NAME`` (env RDCR_SITE: a site file or a site name) and ``--keys FILE``
(env RDCR_KEYS, default /etc/rdcr/site-keys.toml when readable): the site key file that signs every request
that acts (move, jog, home, reset, tether, install; status, stop and e-stop need no key). Each command
waits for the coordinator's liveliness token (``--timeout``), then sends one ``OperatorRequest`` with
``session.get`` and prints the ``OperatorReply``. Exit codes: 0 accepted, 2 bad arguments or input
(also a request the coordinator found invalid), 3 refused by the coordinator (or a waited-for move that
stopped or failed), 4 no coordinator answered.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from coordinator.cli.jog import add_hold_flags, hold_jog
from coordinator.cli.main import CommandResult, Quantity
from coordinator.client import (
    DEFAULT_CONNECT,
    DEFAULT_KEYS,
    DEFAULT_TIMEOUT_S,
    CoordinatorClient,
    CoordinatorRefused,
    clock_health,
    not_ready_besides_move,
)
from coordinator.errors import InputError, Refusal
from coordinator.model import limits
from firmware_host import wire as p
from firmware_host.wire.key_file import KeyFileError, Keyring, load_keyring

_WAIT_POLL_S = 0.2


# ------------------------------------------------------------------------------------ arguments


def connection_flags() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_argument_group("connection")
    group.add_argument("--connect", default=os.environ.get("RDCR_CONNECT", DEFAULT_CONNECT),
                       help="coordinator endpoint (env RDCR_CONNECT; default %(default)s)")
    group.add_argument("--site", help="site file: its name selects the coordinator (env RDCR_SITE)")
    group.add_argument("--site-name", help="site name instead of a site file")
    group.add_argument("--timeout", type=Quantity(limits.DURATION_S), default=DEFAULT_TIMEOUT_S,
                       help="seconds to wait for the coordinator (default %(default)s)")
    group.add_argument("--keys", default=os.environ.get("RDCR_KEYS"),
                       help=f"site key file signing requests that act (env RDCR_KEYS; default {DEFAULT_KEYS})")
    return common


def _keyring(args: argparse.Namespace) -> Keyring | None:
    """The site keys from --keys / RDCR_KEYS (InputError if unreadable), else the default file if readable."""
    path = args.keys or (DEFAULT_KEYS if os.access(DEFAULT_KEYS, os.R_OK) else None)
    if path is None:
        return None
    try:
        return load_keyring(path)
    except KeyFileError as error:
        raise InputError(str(error)) from None


def site_name_from_args(args: argparse.Namespace) -> str:
    """The site name from --site-name, --site, or RDCR_SITE (a file path or a name)."""
    if args.site_name:
        return args.site_name
    source = args.site or os.environ.get("RDCR_SITE", "")
    if not source:
        raise InputError("which site? give --site SITE.toml or --site-name NAME (or set RDCR_SITE)")
    if source.endswith(".toml") or Path(source).is_file():
        from coordinator.model.site import load_site

        return load_site(source).name
    return source


def _pair(text: str) -> tuple[str, str]:
    truck, _, winch = text.partition("/")
    if not truck or not winch:
        raise argparse.ArgumentTypeError(f"expected TRUCK/WINCH, got {text!r}")
    return truck, winch


def vertex(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    if not (np.isfinite(x) and np.isfinite(y)):
        raise argparse.ArgumentTypeError(f"not finite: {text!r}")
    return x, y


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add status, move, stop, estop, reset, home and jog."""
    common = connection_flags()
    status = subparsers.add_parser("status", parents=[common], help="coordinator and fleet state")
    status.add_argument("--once", action="store_true", help="one snapshot instead of a live table")
    status.add_argument("--interval", type=Quantity(limits.DURATION_S), default=0.5, help="live refresh period, s")
    status.set_defaults(handler=_status)
    move = subparsers.add_parser("move", parents=[common], help="move the end-effector in a straight line")
    move.add_argument("target", metavar="X Y Z", nargs=3, type=Quantity(limits.COORDINATE_M),
                      help="target, metres (site frame)")
    motion_flags(move)
    move.set_defaults(handler=_move)
    for name, help_text in (("stop", "controlled stop on the path"), ("estop", "emergency stop of every truck")):
        command = subparsers.add_parser(name, parents=[common], help=help_text)
        command.add_argument("--reason", default="", help="recorded in the audit log")
        command.set_defaults(handler=_stop if name == "stop" else _estop)
    reset = subparsers.add_parser("reset", parents=[common], help="clear an e-stop and faults")
    reset.add_argument("target", nargs="?", default="", metavar="TRUCK[/WINCH]", help="default: every truck")
    reset.set_defaults(handler=_reset)
    home = subparsers.add_parser("home", parents=[common], help="declare a winch's current free length")
    home.add_argument("pair", metavar="TRUCK/WINCH", type=_pair)
    home.add_argument("length", metavar="LENGTH", type=Quantity(limits.DISTANCE_M), help="free length, metres")
    home.set_defaults(handler=_home)
    jog = subparsers.add_parser("jog", parents=[common], help="reel one winch for a while (dead-man lease)")
    jog.add_argument("pair", metavar="TRUCK/WINCH", type=_pair, nargs="?")
    jog.add_argument("rate", metavar="RATE", type=Quantity(limits.SIGNED_SPEED_MPS), nargs="?",
                     help="m/s, positive pays out")
    jog.add_argument("--for", dest="duration", type=Quantity(limits.DURATION_S), help="seconds (<= 10)")
    add_hold_flags(jog)
    jog.set_defaults(handler=_jog)


def motion_flags(parser: argparse.ArgumentParser) -> None:
    """--speed, --accel and --wait of a command that moves the end-effector."""
    parser.add_argument("--speed", type=Quantity(limits.SPEED_MPS), default=0.0, help="path speed limit, m/s")
    parser.add_argument("--accel", type=Quantity(limits.ACCELERATION_MPS2), default=0.0,
                        help="path acceleration limit, m/s^2")
    parser.add_argument("--wait", action="store_true", help="wait until the move has ended")


# ------------------------------------------------------------------------------------ handlers


def client_from_args(args: argparse.Namespace) -> CoordinatorClient:
    return CoordinatorClient(args.connect, site_name_from_args(args), timeout_s=args.timeout, keyring=_keyring(args))


def request_body(build: Any, **fields: Any) -> msgspec.Struct:
    """Build a request; a field the protocol refuses (range, NaN) is an InputError naming it.

    Field constraints are checked the way the coordinator will: by decoding the encoded request.
    """
    try:
        body = build(**fields)
        return msgspec.msgpack.decode(msgspec.msgpack.encode(body), type=build)
    except (ValueError, TypeError, msgspec.ValidationError) as error:
        raise InputError(f"invalid request: {error}") from None


def checked(reply: p.OperatorReply) -> p.OperatorReply:
    if not reply.ok:
        raise CoordinatorRefused(reply)
    return reply


def _simple(args: argparse.Namespace, body: msgspec.Struct) -> CommandResult:
    with client_from_args(args) as client:
        reply = checked(client.request(body))
    return CommandResult(p.to_builtins(reply), reply.message)


def _stop(args: argparse.Namespace) -> CommandResult:
    return _simple(args, p.StopRequest(args.reason))


def _estop(args: argparse.Namespace) -> CommandResult:
    return _simple(args, p.EStopRequest(args.reason))


def _reset(args: argparse.Namespace) -> CommandResult:
    truck, _, winch = args.target.partition("/")
    return _simple(args, request_body(p.ResetRequest, truck=truck, winch=winch))


def _home(args: argparse.Namespace) -> CommandResult:
    truck, winch = args.pair
    return _simple(args, request_body(p.HomeRequest, truck=truck, winch=winch, length_m=args.length))


def _jog(args: argparse.Namespace) -> CommandResult:
    if args.hold or args.cartesian:
        with client_from_args(args) as client:
            return hold_jog(args, client)
    if args.pair is None or args.rate is None or args.duration is None:
        raise InputError("jog: give TRUCK/WINCH RATE --for SECONDS (or --hold / --cartesian to jog while a key "
                         "is held)")
    truck, winch = args.pair
    return _simple(args, request_body(p.JogRequest, truck=truck, winch=winch, rate_mps=args.rate,
                                      duration_s=args.duration))


def send_move(args: argparse.Namespace, body: msgspec.Struct, client: CoordinatorClient | None = None) -> CommandResult:
    """Send a move or path request (on ``client``, else a connection of its own); with --wait, wait for its end
    (exit 3 unless it is done)."""
    from coordinator.motion.path_runner import MoveState  # here: the planner's import slows every other command

    if client is None:
        with client_from_args(args) as own:
            return send_move(args, body, own)
    reply = checked(client.request(body))
    if not args.wait:
        return CommandResult(p.to_builtins(reply), reply.message)
    move = wait_for_move(client, reply.move_id)
    payload = {**p.to_builtins(reply), "move": move}
    text = f"{reply.message}\nmove {reply.move_id} {move['state']}: {move['reason']}"
    if move["state"] == MoveState.DONE:
        return CommandResult(payload, text)
    return CommandResult(payload, text, exit_code=Refusal.exit_code,
                         problem=f"move {reply.move_id} {move['state']}: {move['reason']}")


def wait_for_move(client: CoordinatorClient, move_id: str) -> dict[str, Any]:
    """Poll status until move ``move_id`` has ended; its final status. Ctrl-C stops the move, then exits."""
    from coordinator.motion.path_runner import ACTIVE_STATES  # here: the planner's import slows other commands

    try:
        while True:
            status = checked(client.request(p.StatusRequest())).data
            move = status.get("move") or {}
            if move.get("move_id") != move_id:
                return {"move_id": move_id, "state": "unknown", "reason": "the coordinator no longer reports it"}
            if move["state"] not in ACTIVE_STATES:
                return move
            time.sleep(_WAIT_POLL_S)
    except KeyboardInterrupt:
        reply = client.request(p.StopRequest("operator interrupted rdcr move --wait (Ctrl-C)"))
        print(f"rdcr: {reply.message}", file=sys.stderr)
        raise


def _move(args: argparse.Namespace) -> CommandResult:
    return send_move(args, request_body(p.MoveRequest, target_m=tuple(args.target), speed_mps=args.speed,
                                   accel_mps2=args.accel))


def _status(args: argparse.Namespace) -> CommandResult:
    with client_from_args(args) as client:
        if args.once or args.json:
            status = checked(client.request(p.StatusRequest())).data
            return CommandResult(status, format_status(status))
        status: dict[str, Any] = {}
        try:
            while True:
                status = checked(client.request(p.StatusRequest())).data
                sys.stdout.write("\x1b[H\x1b[2J" + format_status(status) + "\n")
                sys.stdout.flush()
                time.sleep(args.interval)
        except KeyboardInterrupt:
            return CommandResult(status, "")


def _number(value: float | None, fmt: str, scale: float = 1.0) -> str:
    return "-" if value is None else format(value * scale, fmt)


def format_status(status: dict[str, Any]) -> str:
    """The status reply as a table for a terminal."""
    lines = [f"site {status['site']}  robot {status['robot']} ({status['robot_hash'][:12]})  "
             f"e-stop {'LATCHED: ' + status['estop_reason'] if status['estop_latched'] else 'clear'}  "
             f"ready {'yes' if status['ready'] else 'no'}"]
    header = (f"{'truck':<8}{'present':<9}{'clock':<29}{'age ms':>8}  {'winch':<6}{'length m':>10}"
              f"{'rate m/s':>10}{'tension N':>11}  {'mode':<16}{'drive':<20}{'homed':<6}{'auth s':>7}  fault")
    lines += ["", header]
    for truck in status["trucks"]:
        base = (f"{truck['name']:<8}{'yes' if truck['present'] else 'NO':<9}"
                f"{clock_health(truck['clock_uncertainty_s']):<29}"
                f"{_number(truck['telemetry_age_s'], '.0f', 1e3):>8}  ")
        if not truck["winches"]:
            lines.append(base + (truck["absent_reason"] or "no telemetry"))
        for winch in truck["winches"]:
            # An unhomed winch's length has no reference yet: not shown as if it were one.
            length = f"{winch['length_m']:>10.3f}" if winch["homed"] else f"{'-':>10}"
            lines.append(base + f"{winch['winch']:<6}{length}{winch['rate_mps']:>10.3f}"
                                f"{winch['tension_n']:>11.1f}  {winch['mode'][:15]:<16}{winch['drive_state'][:19]:<20}"
                                f"{'yes' if winch['homed'] else 'NO':<6}{_number(winch['authority_left_s'], '.2f'):>7}"
                                f"  {winch['fault']}")
            base = " " * len(base)
    estimate = status.get("estimate")
    lines.append("")
    if estimate:
        x, y, z = estimate["position_m"]
        lines.append(f"end-effector ({x:.3f}, {y:.3f}, {z:.3f}) m  speed {estimate['speed_mps']:.3f} m/s  "
                     f"residual {estimate['residual_m'] * 1e3:.1f} mm")
    else:
        lines.append(f"end-effector unknown: {status.get('estimate_error', '')}")
    tether = status.get("tether")
    if tether and tether.get("agent"):
        if not tether["present"]:
            lines.append(f"tether {tether['agent']}: not present")
        else:
            length = "-" if tether["length_m"] is None or not tether["homed"] else f"{tether['length_m']:.3f} m"
            payload = f"carrying {tether['payload_kg']:.1f} kg" if tether["carrying"] else "no payload"
            lines.append(f"tether {tether['agent']}/{tether['winch']}: {length}, {payload}, platform mass "
                         f"{tether['platform_mass_kg']:.1f} kg{'  busy: ' + tether['busy'] if tether['busy'] else ''}"
                         f"{'  FAULT ' + tether['fault'] if tether['fault'] else ''}")
    move = status.get("move")
    if move:
        lines.append(f"move {move['move_id']} {move['state']} {move['progress'] * 100:.0f} % of "
                     f"{move['duration_s']:.1f} s{': ' + move['reason'] if move['reason'] else ''}")
    for fault in status.get("faults", []):
        lines.append(f"FAULT {fault}")
    problems = not_ready_besides_move(status)
    if problems:
        lines.append("not ready to move: " + "; ".join(problems))
    return "\n".join(lines)
