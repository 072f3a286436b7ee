"""Opening the truck's CAN bus with python-can: the one bus factory of agent, CLI and HIL harness."""

from __future__ import annotations

import socket

import can

from firmware_host.config import BusConfig


class BusUnavailable(RuntimeError):
    """The configured CAN interface cannot be used on this machine; the message says why."""


def socketcan_unavailable_reason() -> str | None:
    """None when the kernel offers SocketCAN, else the reason it does not."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "no SocketCAN: this Python has no AF_CAN"
    try:
        socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as error:
        return f"no SocketCAN in this kernel: socket(AF_CAN) failed with errno {error.errno}"
    return None


def open_bus(config: BusConfig) -> can.BusABC:
    """Open the bus the config names; interface and channel are always explicit (no can.conf)."""
    if config.interface == "virtual":
        return can.Bus(interface="virtual", channel=config.channel, receive_own_messages=False)
    if config.interface == "slcan":
        try:
            return can.Bus(interface="slcan", channel=config.channel, bitrate=config.bitrate,
                           sleep_after_open=config.sleep_after_open_s)
        except can.CanError as error:
            raise BusUnavailable(f"cannot open slcan adapter {config.channel}: {error}") from None
    if config.interface == "socketcan":
        reason = socketcan_unavailable_reason()
        if reason is not None:
            raise BusUnavailable(reason)
        return can.Bus(interface="socketcan", channel=config.channel)
    raise BusUnavailable(f"unknown CAN interface {config.interface!r}")
