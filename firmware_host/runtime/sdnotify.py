"""systemd service notifications (the sd_notify protocol), sent by the service itself.

systemd passes ``NOTIFY_SOCKET`` (a datagram socket path, ``@`` for the abstract namespace) to a
``Type=notify`` service and ``WATCHDOG_USEC`` when ``WatchdogSec`` is set. The service sends
``READY=1`` once it serves, ``STATUS=...`` lines for ``systemctl status``, ``WATCHDOG=1`` at least
every half watchdog period while it is healthy, and ``STOPPING=1`` when it shuts down. Without
``NOTIFY_SOCKET`` (a plain shell) every call is a no-op.

``ServiceNotifier.start_watchdog(healthy)`` pings only while ``healthy()`` is true, so a stalled
control loop stops the pings and systemd restarts the service.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class ServiceNotifier:
    """Sends sd_notify messages to the socket named by the environment (or does nothing)."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._address = "\0" + path[1:] if path.startswith("@") else path
        usec = env.get("WATCHDOG_USEC", "")
        self.watchdog_period_s: float | None = int(usec) / 1e6 / 2 if usec.isdigit() and int(usec) > 0 else None
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) if self._address else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def enabled(self) -> bool:
        """True when running under systemd (a notify socket is set)."""
        return self._socket is not None

    def send(self, message: str) -> None:
        """Send one notification (newline-separated assignments); errors are logged, never raised."""
        if self._socket is None:
            return
        try:
            self._socket.sendto(message.encode(), self._address)
        except OSError as error:
            log.warning("sd_notify %r failed: %s", message.split("=", 1)[0], error)

    def ready(self, status: str = "") -> None:
        """The service is up."""
        self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> None:
        """A one-line status for ``systemctl status``."""
        self.send(f"STATUS={text}")

    def stopping(self, status: str = "") -> None:
        """The service is shutting down."""
        self.send("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def start_watchdog(self, healthy: Callable[[], bool], period_s: float | None = None) -> None:
        """Ping ``WATCHDOG=1`` every ``period_s`` (default: half of WATCHDOG_USEC) while ``healthy()``."""
        period = period_s or self.watchdog_period_s
        if self._socket is None or period is None:
            return
        self._thread = threading.Thread(target=self._watchdog_loop, args=(healthy, period),
                                        name="rdcr-watchdog", daemon=True)
        self._thread.start()

    def _watchdog_loop(self, healthy: Callable[[], bool], period_s: float) -> None:
        while not self._stop.wait(period_s):
            if healthy():
                self.send("WATCHDOG=1")
            else:
                log.error("service unhealthy: withholding the systemd watchdog ping")

    def close(self) -> None:
        """Stop the watchdog thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._socket is not None:
            self._socket.close()
            self._socket = None
