"""Black-box recorder: every CAN frame of the session to rotated ``.blf`` logs (python-can)."""

from __future__ import annotations

import time
from pathlib import Path

import can


class BlackBox(can.Listener):
    """A python-can listener writing every frame to ``<dir>/<prefix>-<start>_NN.blf``, rotated by size."""

    def __init__(self, directory: Path, prefix: str, max_bytes: int) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.base_path = directory / f"{prefix}-{stamp}.blf"
        self._logger = can.SizedRotatingLogger(str(self.base_path), max_bytes=max_bytes)

    def on_message_received(self, msg: can.Message) -> None:
        self._logger.on_message_received(msg)

    def record_sent(self, msg: can.Message) -> None:
        """Log a frame this agent sent (the bus does not echo own frames)."""
        msg.timestamp = time.time()
        msg.is_rx = False
        self._logger.on_message_received(msg)

    def stop(self) -> None:
        self._logger.stop()
