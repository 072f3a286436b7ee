"""The coordinator's audit log: one JSON line per operator command accepted or refused, append-only.

Each line is ``{"time_utc", "time_s", "requester", "request", "accepted", "code", "reason", "move_id"}``:
``time_utc`` ISO 8601 wall time, ``requester`` the request header's sender (or ``"?"`` when the payload
could not be decoded), ``request`` the request as plain data (its ``type`` tag included; for an
undecodable payload ``{"type": "malformed", "bytes": N}``). Status requests are not commands and are not
logged. Every line is flushed and fsynced before the reply goes out, so a crash loses no decision.
"""

from __future__ import annotations

import datetime
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

from coordinator.errors import InputError


class AuditLog:
    """Append-only JSON-lines file of operator decisions; thread-safe."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (kept open for the service's life)
        except OSError as error:
            raise InputError(f"cannot open audit log {self.path}: {error.strerror or error}") from None
        self._lock = threading.Lock()

    def record(
        self,
        requester: str,
        request: dict[str, Any],
        accepted: bool,
        *,
        code: str = "ok",
        reason: str = "",
        move_id: str = "",
    ) -> None:
        """Append one decision and fsync it."""
        now = time.time()
        entry = {
            "time_utc": datetime.datetime.fromtimestamp(now, datetime.UTC).isoformat(timespec="milliseconds"),
            "time_s": now,
            "requester": requester,
            "request": request,
            "accepted": accepted,
            "code": code,
            "reason": reason,
            "move_id": move_id,
        }
        line = json.dumps(entry, allow_nan=False, default=str) + "\n"
        with self._lock:
            self._file.write(line)
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Close the file (further records raise)."""
        with self._lock:
            self._file.close()


def read_audit_log(path: str | Path) -> list[dict[str, Any]]:
    """Every entry of an audit log, oldest first (for tests and post-incident review)."""
    with open(path, encoding="utf-8") as file:
        return [json.loads(line) for line in file if line.strip()]
