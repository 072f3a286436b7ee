"""The HIL's helper processes answer JSON requests on stdin, one reply line each on stdout."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any


def serve_requests(handle: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
    """Answer JSON requests on stdin, one reply line each on stdout, until stdin closes."""
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            reply = handle(json.loads(line))
        except (KeyError, ValueError, TypeError) as error:
            reply = {"ok": False, "error": str(error)}
        print(json.dumps(reply), flush=True)
