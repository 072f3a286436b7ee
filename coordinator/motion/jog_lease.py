"""Hold-to-jog from a terminal: a key held down is a lease renewed by the terminal's key repeats.

A terminal reports presses and auto-repeats, never releases. So a held key is inferred: the first press
starts motion for ``first_s`` (a little longer than the terminal's delay before the first repeat, about
0.25-0.6 s), every repeat of the same key renews it for ``repeat_s`` (a few repeat intervals, about
30-40 ms each), and silence past the deadline, any other key, or an explicit release ends it. A
different motion key while one is held only stops; holding it on starts it at its first repeat, so a
reversal always passes through a stop.

``KeyRepeatLease`` is pure logic on times the caller passes in (``time.monotonic()`` seconds); the
terminal loop that reads keys and sends jog requests is ``coordinator.cli.jog``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from coordinator.errors import InputError

# Common first-repeat delays: Linux console 250 ms, X11 660 ms (often set to 500), macOS 225-2000 ms.
DEFAULT_FIRST_LEASE_S = 0.6
# Repeats come every 25-50 ms on common terminals (20-40 Hz); a few of them may be lost under load.
DEFAULT_REPEAT_LEASE_S = 0.2


@dataclass(frozen=True)
class LeaseTiming:
    """How long a press and a repeat keep a key held, in seconds."""

    first_s: float = DEFAULT_FIRST_LEASE_S
    repeat_s: float = DEFAULT_REPEAT_LEASE_S

    def __post_init__(self) -> None:
        if not (0 < self.repeat_s <= self.first_s <= 5.0):  # NaN fails too
            raise InputError(f"key leases must satisfy 0 < repeat ({self.repeat_s} s) <= first "
                             f"({self.first_s} s) <= 5 s")


class KeyRepeatLease:
    """Which motion key is held now, from presses and repeats (see the module docstring)."""

    def __init__(self, timing: LeaseTiming | None = None) -> None:
        self.timing = timing or LeaseTiming()
        self.key: str | None = None
        self.deadline_s = -math.inf

    def press(self, key: str, now_s: float) -> str | None:
        """A motion key arrived at ``now_s``; the key held afterwards (None: this press stopped another)."""
        held = self.held(now_s)
        if held == key:
            self.deadline_s = now_s + self.timing.repeat_s
        elif held is not None:
            self.release()
        else:
            self.key, self.deadline_s = key, now_s + self.timing.first_s
        return self.key

    def release(self) -> None:
        """End the hold now (any non-motion key, a refusal, a lost link)."""
        self.key, self.deadline_s = None, -math.inf

    def held(self, now_s: float) -> str | None:
        """The key held at ``now_s``, or None once its lease has run out (which also ends the hold)."""
        if self.key is not None and now_s >= self.deadline_s:
            self.release()
        return self.key
