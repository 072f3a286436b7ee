"""``rdcr console``: the crew's console, a live view of the site in the browser with stop and e-stop.

    rdcr console --site SITE.toml --robot ROBOT.toml [--map FILE] [--listen HOST:PORT] [--connect ENDPOINT]

Serves ``coordinator.console`` on ``--listen`` (default 127.0.0.1:8447; an explicit address of the site network
to open it from a tablet) until Ctrl-C. It talks to the coordinator as ``rdcr status``, ``rdcr stop`` and
``rdcr estop`` do, and needs no key: nothing on the page acts but stop and e-stop.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from coordinator.cli.fleet import connection_flags
from coordinator.cli.main import CommandResult
from coordinator.cli.sitemap import add_map_flag, default_map_path, site_from_args
from coordinator.errors import InputError

DEFAULT_LISTEN = "127.0.0.1:8447"


def listen_address(text: str) -> tuple[str, int]:
    """argparse type of ``--listen``: HOST:PORT, a literal IP address."""
    from coordinator.console.server import parse_listen

    try:
        return parse_listen(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_listen_flag(parser: argparse.ArgumentParser, flag: str = "--listen") -> None:
    """The console's HTTP address flag (``rdcr console --listen``, ``rdcr demo --console-listen``)."""
    parser.add_argument(flag, dest="listen", type=listen_address, default=DEFAULT_LISTEN, metavar="HOST:PORT",
                        help="where the console serves the page (default %(default)s; a literal IP address)")


def log_to_stderr() -> None:
    """The console's log lines (pages connecting, requests, refusals) on stderr."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s rdcr console: %(message)s")


def _console(args: argparse.Namespace) -> CommandResult:
    from coordinator.console.server import Console, serve
    from coordinator.model.robot import load_robot

    site = site_from_args(args)
    if site is None:
        raise InputError("rdcr console needs the site file for its drawing: give --site SITE.toml (or set RDCR_SITE "
                         "to the file)")
    robot = load_robot(args.robot)
    map_path = args.map_path or default_map_path(site.name)
    console = Console(robot, site, Path(map_path), args.connect, args.listen)
    log_to_stderr()
    serve(console, on_ready=lambda url: print(f"console for site {site.name} at {url} (Ctrl-C ends it)",
                                              flush=True))
    return CommandResult({"url": console.url, "site": site.name}, "console stopped")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``rdcr console``."""
    console = subparsers.add_parser("console", parents=[connection_flags()],
                                    help="the crew's console: the live site in the browser, with stop and e-stop")
    console.add_argument("--robot", type=Path, required=True, help="robot file: trucks, pulleys, the platform")
    add_map_flag(console)
    add_listen_flag(console)
    console.set_defaults(handler=_console)
