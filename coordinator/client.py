"""The operator client: one Zenoh session to the running coordinator, signed requests, its replies.

The CLI, the HIL launcher, the benchmarks and the tests all talk to the coordinator through
``CoordinatorClient``; any other client (a GUI, a script) follows docs/protocol.md the same way.
"""

from __future__ import annotations

import getpass
import itertools
import math
import os
import re
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec

from coordinator.errors import InputError, RdcrError
from firmware_host import wire as p
from firmware_host.wire.key_file import Keyring

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_KEYS = Path("/etc/rdcr/site-keys.toml")
DEFAULT_TIMEOUT_S = 5.0


class NoCoordinator(RdcrError):
    """No coordinator answered at the endpoint within the timeout (exit 4)."""

    exit_code = 4
    code = "no_coordinator"


class CoordinatorRefused(RdcrError):
    """The coordinator answered with an error reply: exit 2 for invalid input, 3 otherwise."""

    def __init__(self, reply: p.OperatorReply) -> None:
        super().__init__(reply.message or reply.code)
        self.code = reply.code
        self.exit_code = 2 if reply.code == "invalid_input" else 3


_clients = itertools.count(1)


def clock_health(uncertainty_s: float | None) -> str:
    """A truck's clock in words from the coordinator's error bound on its offset: "synchronised within 0.3 ms"
    (the bound rounded up to 0.1 ms), or "not synchronised" while it has none. The offset itself (the truck's
    clock origin) means nothing to an operator."""
    if uncertainty_s is None:
        return "not synchronised"
    return f"synchronised within {math.ceil(uncertainty_s * 1e4 - 1e-9) / 10:.1f} ms"


def not_ready_besides_move(status: dict[str, Any]) -> list[str]:
    """What in a status reply forbids a new move, but the move in progress itself (shown as running)."""
    move = status.get("move")
    running = f"move {move['move_id']} is still " if move else None
    return [problem for problem in status["not_ready"] if running is None or not problem.startswith(running)]


def operator_name() -> str:
    """Who is at this terminal: ``USER.HOST`` (characters other than letters, digits, ``_.-`` as ``_``), as the
    audit log's requesters and the site map's history name the operator."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = "unknown"
    return re.sub(r"[^A-Za-z0-9_.-]", "_", f"{user}.{socket.gethostname()}")[:48]


def requester_name() -> str:
    """This client's name in request headers (the audit log's requester): ``USER.HOST.PID-N``, N counting the
    clients of this process. One name per client: the coordinator refuses a sender's older epoch, so two
    clients of one operator (`rdcr status` in one terminal, `rdcr move` in another) must not share one."""
    name = f"{operator_name()}.{os.getpid()}-{next(_clients)}"
    return "op-" + name if not name[0].isalnum() else name


class CoordinatorClient:
    """One Zenoh session to the coordinator of ``site``: ``request(body) -> OperatorReply``."""

    def __init__(self, connect: str, site: str, *, timeout_s: float = DEFAULT_TIMEOUT_S,
                 sender: str | None = None, keyring: Keyring | None = None) -> None:
        """``keyring``: the site keys that sign the requests that act (without it only status, stop and
        e-stop can be sent)."""
        from coordinator.zenoh_session import open_session  # Zenoh only for the commands that need it

        self.connect = connect
        self.site = p.check_name(site, "site")
        self.timeout_s = timeout_s
        self.outbox = p.Outbox(sender or requester_name(), keyring=keyring)
        self.session = open_session(connect=[connect])
        self._available = False

    def close(self) -> None:
        """Close the session."""
        self.session.close()

    def __enter__(self) -> CoordinatorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_available(self) -> None:
        """Wait for the coordinator's liveliness token; NoCoordinator after the timeout."""
        if self._available:
            return
        deadline = time.monotonic() + self.timeout_s
        key = p.coordinator_presence_key(self.site)
        while time.monotonic() < deadline:
            replies = self.session.liveliness().get(key, timeout=min(0.5, self.timeout_s))
            if any(reply.ok is not None for reply in replies):
                self._available = True
                return
            time.sleep(0.05)
        raise NoCoordinator(f"no coordinator of site {self.site!r} answered at {self.connect} within "
                            f"{self.timeout_s:g} s (is rdcr-coordinator running and listening there?)")

    def subscribe_estimate(self, on_estimate: Callable[[p.Estimate, float], None]) -> Any:
        """Call ``on_estimate(estimate, time_s)`` for every end-effector estimate the coordinator publishes (about
        25 Hz; ``time_s``: its wall clock, Unix s, when published), on a Zenoh thread; unreadable ones are
        skipped. Returns the subscriber (undeclared when the session closes)."""
        key = p.estimate_key(self.site)

        def on_sample(sample: Any) -> None:
            try:
                message = p.unpack(sample.payload, key, p.Estimate)
            except p.ProtocolError:
                return
            on_estimate(message.body, message.header.time_s)

        return self.session.declare_subscriber(key, on_sample)

    def request(self, body: msgspec.Struct) -> p.OperatorReply:
        """Send one request and return the coordinator's reply (NoCoordinator if none comes; InputError for
        a request that must be signed when this client has no keys)."""
        if body.signed and self.outbox.keyring is None:
            raise InputError(f"{type(body).__name__} must be signed with the site key: give --keys FILE or set "
                             f"RDCR_KEYS (default {DEFAULT_KEYS}, not readable here)")
        self.wait_available()
        key = p.coordinator_request_key(self.site)
        for reply in self.session.get(key, payload=self.outbox.pack(key, body), timeout=self.timeout_s):
            if reply.ok is None:
                raise NoCoordinator(f"coordinator error reply: {reply.err.payload.to_string()}")
            try:
                return p.unpack(reply.ok.payload, key, p.OperatorReply).body
            except p.ProtocolError as error:
                raise NoCoordinator(f"unreadable reply from the coordinator: {error}") from None
        raise NoCoordinator(f"the coordinator of site {self.site!r} at {self.connect} did not answer within "
                            f"{self.timeout_s:g} s")
