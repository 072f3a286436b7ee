"""The adapter side of an slcan (Lawicel) USB-CAN adapter on a pseudo-terminal.

``SlcanPtyBus`` is a python-can bus for the emulated world: it owns a pty, the agent opens the pty's
follower path with python-can's ``slcan`` interface exactly like a USB adapter, and this class parses
and produces the ASCII protocol on the leader side: ``t``/``T``/``r``/``R`` frames, ``O``/``C``/``S<n>``
and version queries, each command answered with ``\\r`` (``\\a`` for an unknown one). Frames reach the
agent only while the channel is open (``O``); when nobody reads the pty, frames are dropped instead of
blocking the world. Frames sent within ``batch()`` go out in one write, as an adapter's USB packet carries
several (the agent wakes once for a SYNC's TPDOs).
"""

from __future__ import annotations

import binascii
import contextlib
import errno
import os
import select
import threading
import tty
from collections import deque
from collections.abc import Iterator

import can

_OK = b"\r"
_ERROR = b"\a"
_FRAME_KINDS = {ord("t"): (3, False, False), ord("T"): (8, True, False),  # id digits, extended, remote
                ord("r"): (3, False, True), ord("R"): (8, True, True)}
_ZERO = ord("0")


class SlcanPtyBus(can.BusABC):
    """A python-can bus speaking the adapter side of slcan on a fresh pseudo-terminal."""

    def __init__(self, channel: str = "slcan-pty", **kwargs: object) -> None:
        self._leader, self._follower = os.openpty()
        tty.setraw(self._follower)  # the world keeps the follower open: no EIO while the agent is away
        os.set_blocking(self._leader, False)
        self.port_path = os.ttyname(self._follower)
        self.channel_info = f"slcan adapter on {self.port_path}"
        self.is_open = False
        self._buffer = b""
        self._pending: deque[can.Message] = deque()
        self._write_lock = threading.Lock()
        self._batched: list[bytes] | None = None  # frames held back by ``batch``
        super().__init__(channel=channel, **kwargs)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Hold back the frames sent meanwhile (from any thread) and write them at once at the end."""
        with self._write_lock:
            self._batched = []
        try:
            yield
        finally:
            with self._write_lock:
                data, self._batched = b"".join(self._batched or ()), None
            if data:
                self._write(data)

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
        line = f"{kind}{ident}{msg.dlc}{data}\r".encode()
        with self._write_lock:
            if self._batched is not None:
                self._batched.append(line)
                return
        self._write(line)

    def _handle(self, command: bytes) -> can.Message | None:
        if not command:
            return None
        kind = _FRAME_KINDS.get(command[0])
        if kind is not None:
            id_len, extended, remote = kind
            dlc = command[1 + id_len] - _ZERO if len(command) > 1 + id_len else -1
            hex_data = command[2 + id_len:]
            try:
                if not 0 <= dlc <= 8 or len(hex_data) != (0 if remote else 2 * dlc):
                    raise ValueError("bad length")
                ident = int(command[1:1 + id_len], 16)
                data = binascii.unhexlify(hex_data)
            except ValueError:  # binascii.Error is one
                self._write(_ERROR)
                return None
            return can.Message(arbitration_id=ident, is_extended_id=extended, is_remote_frame=remote,
                               dlc=dlc, data=data, channel=self.channel_info)
        head = chr(command[0])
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
            return self._pending.popleft(), False
        readable, _, _ = select.select([self._leader], [], [], timeout)
        if not readable:
            return None, False
        try:
            chunk = os.read(self._leader, 65536)  # everything the agent wrote since: one read, then parse
        except OSError as error:
            if error.errno in (errno.EAGAIN, errno.EIO):
                return None, False
            raise
        *commands, self._buffer = (self._buffer + chunk).split(b"\r")
        for command in commands:
            msg = self._handle(command)
            if msg is not None:
                self._pending.append(msg)
        if self._pending:
            return self._pending.popleft(), False
        return None, False

    def shutdown(self) -> None:
        super().shutdown()
        for fd in (self._leader, self._follower):
            with contextlib.suppress(OSError):
                os.close(fd)
