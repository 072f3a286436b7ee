"""Open a Zenoh session from explicit endpoints only: no multicast scouting, no wildcard listen, short lease.

Every RDCR process (coordinator, truck agents, HIL, tests) opens its session here so that none of them
ever listens on ``tcp/[::]:0`` (Zenoh's peer default) or sends scouting multicast. Endpoints are
``tcp/HOST:PORT`` (also ``udp/``, ``tls/``, ``quic/``) with a literal address: in the field, the truck
network address; in tests, ``127.0.0.1`` with a free port (``free_tcp_endpoint``)::

    coordinator = open_session(listen=["tcp/127.0.0.1:7447"])
    truck = open_session(connect=["tcp/127.0.0.1:7447"])

The lease (default 1 s) bounds how long a frozen peer's liveliness tokens outlive it.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import re
import socket
from collections.abc import Sequence
from typing import Any

import zenoh

from firmware_host.errors import TruckError

log = logging.getLogger(__name__)

DEFAULT_LEASE_S = 1.0
DEFAULT_CONNECT_TIMEOUT_S = 5.0
_PROTOCOLS = ("tcp", "udp", "tls", "quic")


class ZenohConfigError(TruckError, ValueError):
    """An endpoint or session setting that would be unsafe or cannot work; the message names it."""


_ENDPOINT = re.compile(r"^(?P<proto>[a-z]+)/(?P<host>\[[0-9a-fA-F:.]+\]|[^:/\[\]]+):(?P<port>\d{1,5})$")


def check_endpoint(endpoint: str, *, role: str = "endpoint") -> str:
    """Return ``endpoint`` if it is ``PROTO/ADDRESS:PORT`` with a literal, non-wildcard address.

    Port 0 ("any free port") is refused: peers could not find a listener there.
    Raises ZenohConfigError naming the endpoint and what is wrong.
    """
    match = _ENDPOINT.match(endpoint.strip()) if isinstance(endpoint, str) else None
    if match is None:
        raise ZenohConfigError(f"zenoh {role} {endpoint!r}: expected PROTO/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447")
    if match["proto"] not in _PROTOCOLS:
        raise ZenohConfigError(f"zenoh {role} {endpoint!r}: protocol must be one of {', '.join(_PROTOCOLS)}")
    host = match["host"].strip("[]")
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        raise ZenohConfigError(
            f"zenoh {role} {endpoint!r}: the address must be a literal IP address, not {host!r}"
        ) from None
    if address.is_unspecified:
        raise ZenohConfigError(f"zenoh {role} {endpoint!r}: wildcard address {host} would listen on every interface")
    if address.is_multicast:
        raise ZenohConfigError(f"zenoh {role} {endpoint!r}: multicast addresses are not allowed")
    port = int(match["port"])
    if not 0 < port < 65536:
        raise ZenohConfigError(f"zenoh {role} {endpoint!r}: port must be in 1..65535")
    return endpoint.strip()


def session_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    mode: str = "peer",
    lease_s: float = DEFAULT_LEASE_S,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
) -> zenoh.Config:
    """A Zenoh config listening and connecting only where told, multicast scouting off."""
    if mode not in ("peer", "router", "client"):
        raise ZenohConfigError(f"zenoh mode must be peer, router or client, got {mode!r}")
    if not 0.1 <= lease_s <= 60.0:
        raise ZenohConfigError(f"zenoh lease must be within 0.1..60 s, got {lease_s}")
    listen_endpoints = [check_endpoint(e, role="listen endpoint") for e in listen]
    connect_endpoints = [check_endpoint(e, role="connect endpoint") for e in connect]
    if not listen_endpoints and not connect_endpoints:
        raise ZenohConfigError("zenoh session needs at least one listen or connect endpoint")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    # Always set listen explicitly: left unset, a peer listens on tcp/[::]:0.
    config.insert_json5("listen/endpoints", json.dumps(listen_endpoints))
    config.insert_json5("connect/endpoints", json.dumps(connect_endpoints))
    # Keep retrying a connect endpoint in the background instead of failing or blocking open().
    config.insert_json5("connect/exit_on_failure", "false")
    config.insert_json5("connect/timeout_ms", str(int(connect_timeout_s * 1000)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/multicast/listen", "false")
    config.insert_json5("transport/link/tx/lease", str(int(lease_s * 1000)))
    return config


def open_session(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    mode: str = "peer",
    lease_s: float = DEFAULT_LEASE_S,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
) -> zenoh.Session:
    """Open a session with ``session_config``; a listen endpoint already in use is an ZenohConfigError."""
    config = session_config(listen, connect, mode=mode, lease_s=lease_s, connect_timeout_s=connect_timeout_s)
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        where = f"listen {list(listen)}, connect {list(connect)}"
        raise ZenohConfigError(f"cannot open zenoh session ({where}): {error}") from None


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT`` with a port free right now (for tests and one-machine demos)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return f"tcp/{host}:{probe.getsockname()[1]}"


def undeclare_all(entities: list[Any]) -> None:
    """Undeclare Zenoh entities (publishers, subscribers, queryables, tokens) newest first, then forget them.

    An entity whose session already closed is skipped: closing must never fail half way.
    """
    for entity in reversed(entities):
        try:
            entity.undeclare()
        except zenoh.ZError as error:
            log.debug("undeclare: %s", error)
    entities.clear()
