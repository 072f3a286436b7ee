"""systemd notifications from the truck service: READY, STATUS, WATCHDOG while healthy, STOPPING."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w
from helpers.truck import hil_truck, make_config, truck_dict

from firmware_host.runtime.sdnotify import ServiceNotifier

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.1)
    yield path, sock
    sock.close()


def _messages_until(sock: socket.socket, wanted: str, timeout_s: float) -> list[str]:
    """Every notification received until one contains ``wanted`` (AssertionError after timeout_s)."""
    received: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            received.append(sock.recv(4096).decode())
        except TimeoutError:
            continue
        if wanted in received[-1]:
            return received
    raise AssertionError(f"no {wanted!r} within {timeout_s} s; got {received}")


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_agent_service_notifies_ready_watchdog_and_stopping(notify_socket, tmp_path):
    path, sock = notify_socket
    data = truck_dict()
    data["state_dir"] = str(tmp_path / "state")
    data.pop("blackbox_dir")
    truck_file = tmp_path / "truck.toml"
    truck_file.write_text(tomli_w.dumps(data))
    env = {**os.environ, "NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000"}
    agent = subprocess.Popen([sys.executable, "-m", "hil.agent", "--config", str(truck_file),
                              "--report-period", "0.2"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        ready = _messages_until(sock, "READY=1", 30.0)[-1]
        assert "STATUS=truck t1: w1 running" in ready
        _messages_until(sock, "WATCHDOG=1", 5.0)
        agent.send_signal(signal.SIGTERM)
        stopping = _messages_until(sock, "STOPPING=1", 10.0)[-1]
        assert "brakes on" in stopping
        assert agent.wait(timeout=15) == 0
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait(timeout=5)


@pytest.mark.timeout(60)
def test_a_stalled_control_loop_stops_the_watchdog_pings(notify_socket, tmp_path):
    path, sock = notify_socket
    with hil_truck(make_config(tmp_path)) as (_, agent):
        notifier = ServiceNotifier({"NOTIFY_SOCKET": str(path)})
        try:
            notifier.start_watchdog(agent.healthy, period_s=0.05)
            _messages_until(sock, "WATCHDOG=1", 5.0)
            executor = agent.executor("w1")
            with executor._cond:  # the cycle needs this lock: the control loop stalls here
                time.sleep(0.6)  # past the 0.5 s stall allowance
                while True:  # drain pings sent before the stall was noticed
                    try:
                        sock.recv(4096)
                    except TimeoutError:
                        break
                stalled = time.monotonic()
                pings_during_stall = []
                while time.monotonic() - stalled < 0.5:
                    with contextlib.suppress(TimeoutError):
                        pings_during_stall.append(sock.recv(4096))
            assert pings_during_stall == []
            _messages_until(sock, "WATCHDOG=1", 5.0)  # the cycle resumed: pings resume
        finally:
            notifier.close()


def test_without_a_notify_socket_nothing_is_sent():
    notifier = ServiceNotifier({})
    assert not notifier.enabled
    notifier.ready("x")
    notifier.start_watchdog(lambda: True, period_s=0.01)
    notifier.close()
