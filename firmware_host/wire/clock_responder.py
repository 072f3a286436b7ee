"""The truck's clock service: answers the coordinator's four-timestamp clock-sync queries."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from firmware_host.wire.codec import Outbox, unpack
from firmware_host.wire.errors import ProtocolError
from firmware_host.wire.messages import ClockReply, ClockRequest


def clock_reply(payload: Any, key_expr: str, outbox: Outbox, t2_s: float, clock: Callable[[], float]) -> bytes:
    """The ClockReply to a ClockRequest payload received at ``t2_s``; t3 is read from ``clock`` last.

    ProtocolError if the request is invalid.
    """
    request = unpack(payload, key_expr, ClockRequest).body
    body_t3 = clock()
    return outbox.pack(key_expr, ClockReply(t1_s=request.t1_s, t2_s=t2_s, t3_s=body_t3), time_s=body_t3)


def declare_clock_responder(session: Any, key_expr: str, clock: Callable[[], float], outbox: Outbox) -> Any:
    """Declare the truck's clock queryable on a Zenoh ``session``; returns the queryable (undeclare to stop).

    Invalid queries get an error reply naming the problem; the callback never raises.
    """
    def answer(query: Any) -> None:
        t2_s = clock()
        try:
            query.reply(key_expr, clock_reply(query.payload, key_expr, outbox, t2_s, clock))
        except ProtocolError as error:
            query.reply_err(str(error))

    return session.declare_queryable(key_expr, answer)
