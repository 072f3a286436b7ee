"""What a console page may send over its WebSocket: ``watch``, ``stop`` and ``estop``, nothing else.

A message is a JSON object with exactly one field, ``type``. Anything else (not text, too long, not JSON, another
type, extra fields) is refused with a message saying why; a connection sending faster than ``RateLimit`` allows
has its surplus refused, and one that keeps flooding is closed. Nothing a page sends can move the robot: stop
and e-stop only halt it, as ``rdcr stop`` and ``rdcr estop`` do without a key.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field

ACCEPTED = ("watch", "stop", "estop")
MAX_MESSAGE_CHARS = 256
# A person presses a few buttons a second; a page sends one watch at start.
BURST_MESSAGES = 20
MESSAGES_PER_S = 10.0
# Refused for the rate this many times in a row: the connection is closed (the server keeps serving others).
FLOOD_CLOSE_MESSAGES = 200


class Refused(ValueError):
    """A message the console does not accept; ``str()`` says why, for the page and the log."""


def parse_request(text: str | bytes) -> str:
    """The request type of one WebSocket message (one of ``ACCEPTED``); Refused otherwise."""
    if not isinstance(text, str):
        raise Refused("binary messages are not accepted: send JSON text such as {\"type\": \"estop\"}")
    if len(text) > MAX_MESSAGE_CHARS:
        raise Refused(f"message of {len(text)} characters refused: at most {MAX_MESSAGE_CHARS}")
    try:
        message = json.loads(text)
    except ValueError as error:
        raise Refused(f"message is not JSON ({error})") from None
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise Refused("message refused: expected a JSON object with a \"type\"")
    kind = message["type"]
    if kind not in ACCEPTED:
        raise Refused(f"unknown request {kind[:40]!r} refused: this console accepts only {', '.join(ACCEPTED)}")
    if len(message) != 1:
        extra = sorted(key for key in message if key != "type")
        raise Refused(f"{kind} refused: unexpected field(s) {', '.join(map(repr, extra))[:80]}")
    return kind


@dataclass
class RateLimit:
    """A token bucket: ``BURST_MESSAGES`` at once, ``MESSAGES_PER_S`` sustained; counts refusals in a row."""

    burst: float = BURST_MESSAGES
    per_s: float = MESSAGES_PER_S
    clock: Callable[[], float] = time.monotonic
    tokens: float = field(init=False)
    refused_in_row: int = field(init=False, default=0)
    _last_s: float = field(init=False)

    def __post_init__(self) -> None:
        self.tokens = self.burst
        self._last_s = self.clock()

    def allow(self) -> bool:
        """Take one message: True if within the rate."""
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self._last_s) * self.per_s)
        self._last_s = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            self.refused_in_row = 0
            return True
        self.refused_in_row += 1
        return False

    @property
    def flooding(self) -> bool:
        """True once ``FLOOD_CLOSE_MESSAGES`` were refused in a row: time to close the connection."""
        return self.refused_in_row >= FLOOD_CLOSE_MESSAGES
