"""The `rdcr` operator command: argument parsing, output (text or --json) and exit codes.

Each command group lives in its own module under ``coordinator.cli`` and exposes
``register(subparsers)``; a command's handler takes the parsed arguments and returns a
``CommandResult``. Exit codes: 0 done, 2 invalid command line or input file, 3 valid but
cannot be done. With ``--json`` an error is ``{"error": {"code", "message"}}`` on stdout;
there is always one clear line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from coordinator.errors import InputError, RdcrError
from coordinator.model.limits import Range

# Command-group modules, imported lazily so that `rdcr ik` never loads Zenoh or CAN.
COMMAND_MODULES: tuple[str, ...] = (
    "coordinator.cli.geometry",
    "coordinator.cli.calibrate",
    "coordinator.cli.workspace",
    "coordinator.cli.deploy",
    "coordinator.cli.fleet",
    "coordinator.cli.scan",
    "coordinator.cli.goto",
    "coordinator.cli.winch",
    "coordinator.cli.demo",
    "coordinator.cli.tether",
    "coordinator.cli.sitemap",
    "coordinator.cli.console",
)
# Where the known commands live: a run imports only its command's module (scipy alone takes seconds to
# import on a truck laptop); help, or a command not listed here, imports every module.
COMMAND_HOMES: dict[str, str] = {
    "ik": "coordinator.cli.geometry",
    "fk": "coordinator.cli.geometry",
    "calibrate": "coordinator.cli.calibrate",
    "workspace": "coordinator.cli.workspace",
    "plan-deployment": "coordinator.cli.deploy",
    **dict.fromkeys(("status", "move", "stop", "estop", "reset", "home", "jog"), "coordinator.cli.fleet"),
    "scan": "coordinator.cli.scan",
    "goto": "coordinator.cli.goto",
    "winch": "coordinator.cli.winch",
    "demo": "coordinator.cli.demo",
    "tether": "coordinator.cli.tether",
    **dict.fromkeys(("mark", "marks", "map"), "coordinator.cli.sitemap"),
    "console": "coordinator.cli.console",
}


@dataclass
class CommandResult:
    """What a command produced: a JSON-able payload and the text shown to a person."""

    payload: dict[str, Any]
    text: str = ""
    exit_code: int = 0
    files: list[str] = field(default_factory=list)
    problem: str = ""  # with a non-zero exit code: the one line on stderr saying why

    def __post_init__(self) -> None:
        if self.exit_code and not self.problem:
            raise ValueError("a CommandResult with a non-zero exit code needs the problem line for stderr")


Handler = Callable[[argparse.Namespace], CommandResult]


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors become InputError (exit 2, JSON-aware) instead of SystemExit, and which
    takes a negative number in exponent form (``--margin -1e3``) as a value, not an option."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # argparse's own pattern knows only -12 and -1.5 (Python 3.13 widened it the same way).
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^-inf$")

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError(f"{self.prog}: {message}")


@dataclass(frozen=True)
class Quantity:
    """argparse type: a finite number within the physical range ``within``, with a message naming it."""

    within: Range

    def __call__(self, text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
        if not self.within.contains(value):
            raise argparse.ArgumentTypeError(f"{value:g} is outside {self.within}")
        return value


@dataclass(frozen=True)
class WholeNumber:
    """argparse type: a whole number in [low, high]."""

    low: int
    high: int

    def __call__(self, text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if not self.low <= value <= self.high:
            raise argparse.ArgumentTypeError(f"{value} is outside [{self.low}, {self.high}]")
        return value


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `rdcr` parser: every command group, or only the one that registers ``command``."""
    parser = _Parser(
        prog="rdcr",
        description="RDCR: rapidly-deployable cable robot control. "
        "Every command takes --json (anywhere on the line) for machine-readable output.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    home = COMMAND_HOMES.get(command or "")
    for module_name in [home] if home in COMMAND_MODULES else COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def _emit_error(error: RdcrError, as_json: bool) -> int:
    print(f"rdcr: error: {error}", file=sys.stderr)
    if as_json:
        print(json.dumps({"error": {"code": error.code, "message": str(error)}}))
    return error.exit_code


def run(argv: Sequence[str] | None = None) -> int:
    """Run one `rdcr` command line and return its exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    as_json = "--json" in argv
    argv = [word for word in argv if word != "--json"]
    try:
        parser = build_parser(next((word for word in argv if not word.startswith("-")), None))
        args = parser.parse_args(argv)
        args.json = as_json
        handler: Handler | None = getattr(args, "handler", None)
        if handler is None:
            parser.print_help(sys.stderr)
            return 2
        result = handler(args)
    except RdcrError as error:
        return _emit_error(error, as_json)
    except KeyboardInterrupt:
        print("rdcr: interrupted", file=sys.stderr)
        return 130
    if as_json:
        print(json.dumps(result.payload, default=_json_default, allow_nan=False))
    elif result.text:
        print(result.text)
    if result.exit_code:
        print(f"rdcr: {result.problem}", file=sys.stderr)
    return result.exit_code


def main() -> None:
    """Console-script entry point."""
    try:
        code = run()
        sys.stdout.flush()
    except BrokenPipeError:  # output piped into `head` and the like: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 0
    sys.exit(code)
