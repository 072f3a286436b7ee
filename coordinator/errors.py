"""Error types shared by every rdcr component and mapped to CLI exit codes.

``InputError`` (exit 2): the command line or an input file is invalid.
``Refusal`` (exit 3): the request is valid but cannot be done (out of reach, refused move, ...).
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
