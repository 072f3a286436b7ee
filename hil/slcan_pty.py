"""The adapter side of an slcan (Lawicel) USB-CAN adapter on a pseudo-terminal.

``SlcanPtyBus`` is a python-can bus for the emulated world: it owns a pty, the agent opens the pty's
follower path with python-can's ``slcan`` interface exactly like a USB adapter, and this class parses
and produces the ASCII protocol on the leader side: ``t``/``T``/``r``/``R`` frames, ``O``/``C``/``S<n>``
and version queries, each command answered with ``\\r`` (``\\a`` for an unknown one). Frames reach the
agent only while the channel is open (``O``); when nobody reads the pty, frames are dropped instead of
blocking the world.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import tty

import can

_OK = b"\r"
_ERROR = b"\a"


class SlcanPtyBus(can.BusABC):
    """A python-can bus speaking the adapter side of slcan on a fresh pseudo-terminal."""

    def __init__(self, channel: str = "slcan-pty", **kwargs: object) -> None:
        self._leader, self._follower = os.openpty()
        tty.setraw(self._follower)  # the world keeps the follower open: no EIO while the agent is away
        os.set_blocking(self._leader, False)
        self.port_path = os.ttyname(self._follower)
        self.channel_info = f"slcan adapter on {self.port_path}"
        self.is_open = False
        self._buffer = bytearray()
        self._pending: list[can.Message] = []
        self._write_lock = threading.Lock()
        super().__init__(channel=channel, **kwargs)

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            try:
                os.write(self._leader, data)
            except OSError as error:
                if error.errno not in (errno.EAGAIN, errno.EIO):
                    raise

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self.is_open or msg.is_error_frame:
            return
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        kind = ("R" if msg.is_extended_id else "r") if msg.is_remote_frame else ("T" if msg.is_extended_id else "t")
        data = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
        self._write(f"{kind}{ident}{msg.dlc}{data}\r".encode())

    def _handle(self, command: bytes) -> can.Message | None:
        text = command.decode("ascii", errors="replace")
        if not text:
            return None
        head = text[0]
        if head in "tTrR":
            id_len = 8 if head in "TR" else 3
            try:
                ident = int(text[1:1 + id_len], 16)
                dlc = int(text[1 + id_len])
                data = b"" if head in "rR" else bytes.fromhex(text[2 + id_len:2 + id_len + 2 * dlc])
            except ValueError:
                self._write(_ERROR)
                return None
            return can.Message(arbitration_id=ident, is_extended_id=head in "TR", is_remote_frame=head in "rR",
                               dlc=dlc, data=data, channel=self.channel_info)
        if head == "O":
            self.is_open = True
        elif head == "C":
            self.is_open = False
        elif head == "V":
            self._write(b"V1013")
        elif head == "N":
            self._write(b"NRDCR")
        elif head not in "SsFZML":
            self._write(_ERROR)
            return None
        self._write(_OK)
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:
            return self._pending.pop(0), False
        readable, _, _ = select.select([self._leader], [], [], timeout)
        if not readable:
            return None, False
        try:
            self._buffer += os.read(self._leader, 4096)
        except OSError as error:
            if error.errno in (errno.EAGAIN, errno.EIO):
                return None, False
            raise
        while True:
            end = self._buffer.find(b"\r")
            if end < 0:
                break
            command, self._buffer = bytes(self._buffer[:end]), self._buffer[end + 1:]
            msg = self._handle(command)
            if msg is not None:
                self._pending.append(msg)
        if self._pending:
            return self._pending.pop(0), False
        return None, False

    def shutdown(self) -> None:
        super().shutdown()
        for fd in (self._leader, self._follower):
            with contextlib.suppress(OSError):
                os.close(fd)
