"""Error types shared by every rdcr component and mapped to CLI exit codes.

``InputError`` (exit 2): the command line or an input file is invalid.
``Refusal`` (exit 3): the request is valid but cannot be done (out of reach, refused move, ...).
``ClockNotSynchronised`` (exit 3) and ``UnknownTruck`` (exit 2): what the fleet link raises when a command
cannot be sent to a truck.
"""

from __future__ import annotations


class RdcrError(Exception):
    """Base class of errors that carry a clear, operator-facing message."""

    exit_code = 1
    code = "error"


class InputError(RdcrError, ValueError):
    """An input (argument, file, field, message) is invalid; the message names what and where."""

    exit_code = 2
    code = "invalid_input"


class Refusal(RdcrError):
    """A valid request that cannot be carried out (no solution, outside the workspace, refused)."""

    exit_code = 3
    code = "refused"


class ClockNotSynchronised(RdcrError):
    """A truck's clock is not (or no longer) estimated, so no time can be put in a command to it; the message
    names the truck."""

    exit_code = 3
    code = "refused"


class UnknownTruck(RdcrError):
    """A truck name the fleet link does not track; the message names it and the trucks it knows."""

    exit_code = 2
    code = "invalid_input"
