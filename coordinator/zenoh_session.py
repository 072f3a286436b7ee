"""The coordinator's Zenoh sessions: ``firmware_host.wire.transport``'s rules, its errors as InputError (exit 2).

The transport rules (explicit ``PROTO/ADDRESS:PORT`` endpoints with literal, non-wildcard addresses,
multicast scouting off, a 1 s lease) are part of the wire contract (docs/protocol.md, Transport), so
both sides use the one implementation in ``firmware_host.wire.transport``; this module only maps its
``ZenohConfigError`` to the coordinator's ``InputError``::

    coordinator = open_session(listen=["tcp/127.0.0.1:7447"])
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import wraps
from typing import ParamSpec, TypeVar

import zenoh

from coordinator.errors import InputError
from firmware_host.wire import transport as _transport
from firmware_host.wire.transport import DEFAULT_CONNECT_TIMEOUT_S, DEFAULT_LEASE_S
from firmware_host.wire.transport import free_tcp_endpoint as free_tcp_endpoint

_P = ParamSpec("_P")
_T = TypeVar("_T")


def _input_errors(function: Callable[_P, _T]) -> Callable[_P, _T]:
    @wraps(function)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _T:
        try:
            return function(*args, **kwargs)
        except _transport.ZenohConfigError as error:
            raise InputError(str(error)) from None

    return wrapper


@_input_errors
def check_endpoint(endpoint: str, *, role: str = "endpoint") -> str:
    """``endpoint`` if it is ``PROTO/ADDRESS:PORT`` with a literal, non-wildcard address; else InputError."""
    return _transport.check_endpoint(endpoint, role=role)


@_input_errors
def session_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    mode: str = "peer",
    lease_s: float = DEFAULT_LEASE_S,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
) -> zenoh.Config:
    """A Zenoh config listening and connecting only where told, multicast scouting off."""
    return _transport.session_config(listen, connect, mode=mode, lease_s=lease_s,
                                     connect_timeout_s=connect_timeout_s)


@_input_errors
def open_session(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    mode: str = "peer",
    lease_s: float = DEFAULT_LEASE_S,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
) -> zenoh.Session:
    """Open a session with ``session_config``; a bad endpoint or a listen port in use is an InputError."""
    return _transport.open_session(listen, connect, mode=mode, lease_s=lease_s, connect_timeout_s=connect_timeout_s)
