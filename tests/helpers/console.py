"""Helpers of the console tests: ``rdcr console`` as a process of its own, and headless Chromium.

``console_process(fleet, log_path)`` starts ``rdcr console`` against a HIL fleet's coordinator on a free
loopback port, waits (with a deadline) until it serves the page, yields it and ends it on the way out.
``chromium_page()`` yields a Playwright page of the system's Chromium (``/usr/bin/chromium``, headless; never
a downloaded browser) and skips the test with the reason when there is none.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from firmware_host.wire.transport import free_tcp_endpoint
from helpers.fleet import ROBOT_FILE, SITE_FILE
from helpers.waiting import wait_for
from hil.fleet import HilFleet

CHROMIUM = Path("/usr/bin/chromium")
RDCR = str(Path(sys.executable).parent / "rdcr")


@dataclass
class ConsoleProcess:
    """A running ``rdcr console``: its URL, process and log."""

    url: str
    process: subprocess.Popen
    log_path: Path

    @property
    def ws_url(self) -> str:
        return self.url.replace("http://", "ws://") + "ws"

    def log(self) -> str:
        return self.log_path.read_text()


def _serving(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1.0) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError):
        return False


@contextlib.contextmanager
def console_process(fleet: HilFleet, log_path: Path, timeout_s: float = 30.0) -> Iterator[ConsoleProcess]:
    """``rdcr console`` for ``fleet``'s coordinator on a free 127.0.0.1 port; ended (SIGTERM, then SIGKILL)
    when the block exits."""
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    argv = [RDCR, "console", "--connect", fleet.endpoint, "--site", str(SITE_FILE), "--robot", str(ROBOT_FILE),
            "--map", str(fleet.site_map_path), "--listen", f"127.0.0.1:{port}"]
    with log_path.open("w") as log:
        process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    console = ConsoleProcess(f"http://127.0.0.1:{port}/", process, log_path)
    try:
        wait_for(lambda: _serving(console.url) or process.poll() is not None, timeout_s, "rdcr console serving",
                 period_s=0.1)
        assert process.poll() is None, f"rdcr console exited {process.returncode}: {console.log()}"
        yield console
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10.0)


@contextlib.contextmanager
def chromium_page(viewport: tuple[int, int] = (1400, 900)) -> Iterator[Any]:
    """A page of headless Chromium (the system's, ``/usr/bin/chromium``); skip without it."""
    if not CHROMIUM.exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium): the console's browser tests need it")
    playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (the test extra)")
    with playwright_api.sync_playwright() as playwright:
        # Chromium's sandbox refuses to run as root (CI containers): only then without it.
        sandbox = ["--no-sandbox"] if os.geteuid() == 0 else []
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=sandbox)
        try:
            yield browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
        finally:
            browser.close()
