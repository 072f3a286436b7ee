"""Hold-to-jog on a terminal: the key-repeat lease, and `rdcr jog --hold` on a pseudo-terminal.

The lease is tested directly on real monotonic times. The terminal loop runs as the real command on
the follower side of ``os.openpty()``; the test types keys on the leader side like a keyboard with
auto-repeat, and checks on a truck peer (which verifies every signed command the coordinator process
sends) when the winch was told to move and to stop, and what dead-man time each jog carried.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import termios
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from helpers.coordinator import ROBOT_FILE, SITE_NAME, ServiceProcess, TruckPeer
from helpers.waiting import wait_for

from coordinator.cli.jog import REQUEST_S, decode_keys
from coordinator.client import CoordinatorClient
from coordinator.errors import InputError
from coordinator.model.kinematics import cable_rates
from coordinator.model.robot import load_robot
from coordinator.motion.jog_lease import KeyRepeatLease, LeaseTiming
from coordinator.zenoh_session import free_tcp_endpoint
from firmware_host import wire as p
from firmware_host.wire.key_file import generate_key_file, load_keyring

RDCR = [sys.executable, "-c", "from coordinator.cli.main import main; main()"]
RATE_MPS = 0.2
START_M = (0.0, 0.0, 3.0)
FIRST_S, REPEAT_S = 0.6, 0.2
REPEAT_PERIOD_S = 0.04  # a terminal's auto-repeat, 25 Hz
LATENCY_S = 0.5  # key -> CLI -> coordinator -> truck on a loaded 2-core machine, generously


# ------------------------------------------------------------------------------------ the lease


def test_a_press_holds_for_the_first_lease_and_repeats_renew_for_the_repeat_lease() -> None:
    lease = KeyRepeatLease(LeaseTiming(first_s=FIRST_S, repeat_s=REPEAT_S))
    start = time.monotonic()
    assert lease.held(start) is None
    assert lease.press("+", start) == "+"
    assert lease.held(start + FIRST_S - 1e-3) == "+"  # the terminal's first-repeat delay is covered
    assert lease.press("+", start + 0.5) == "+"  # the first repeat
    assert lease.deadline_s == pytest.approx(start + 0.5 + REPEAT_S)
    for k in range(1, 20):  # repeats keep it held, each renewing for the repeat lease only
        assert lease.press("+", start + 0.5 + k * REPEAT_PERIOD_S) == "+"
    last = start + 0.5 + 19 * REPEAT_PERIOD_S
    assert lease.held(last + REPEAT_S - 1e-3) == "+"
    assert lease.held(last + REPEAT_S) is None  # silence: released
    assert lease.key is None and lease.held(last + 10.0) is None


def test_another_key_stops_and_starts_only_on_its_own_repeat() -> None:
    lease = KeyRepeatLease()
    now = time.monotonic()
    lease.press("+", now)
    assert lease.press("-", now + 0.05) is None  # a reversal passes through a stop
    assert lease.held(now + 0.06) is None
    assert lease.press("-", now + 0.5) == "-"  # the held '-' repeats: now it moves
    lease.release()
    assert lease.held(now + 0.51) is None


@pytest.mark.parametrize(("first_s", "repeat_s"), [(0.2, 0.3), (0.6, 0.0), (math.nan, 0.2), (10.0, 0.2)])
def test_lease_timings_out_of_range_are_refused(first_s: float, repeat_s: float) -> None:
    with pytest.raises(InputError, match="key leases"):
        LeaseTiming(first_s, repeat_s)


def test_decode_keys() -> None:
    assert decode_keys(b"+-\x1b[A\x1b[B\x1bOC\x1b[D\x1b[5~\x1b[6~q") == [
        "+", "-", "up", "down", "right", "left", "pgup", "pgdn", "q"]
    assert decode_keys(b"\x1b[1;5Ax") == ["esc", "[", "1", ";", "5", "A", "x"]  # unknown: keys that stop


# ------------------------------------------------------------------------------------ the terminal


@dataclass
class Rig:
    service: ServiceProcess
    peers: dict[str, TruckPeer]
    leader: int
    follower: int

    @property
    def peer(self) -> TruckPeer:
        return self.peers["t1"]

    def jogs(self, after_s: float = -math.inf, truck: str = "t1") -> list[tuple[float, p.Jog]]:
        """(arrival in the truck's clock, Jog) the truck accepted since ``after_s``."""
        return [(r.time_s, r.body) for r in self.peers[truck].commands(p.Jog) if r.time_s >= after_s]

    def now_s(self) -> float:
        return self.peer.clock.now()

    def type(self, keys: bytes) -> float:
        os.write(self.leader, keys)
        return self.now_s()

    def hold(self, key: bytes, first_repeat_s: float, repeats: int) -> float:
        """Press and auto-repeat ``key``; the truck-clock time of the last repeat."""
        self.type(key)
        deadline = time.monotonic() + first_repeat_s
        last = self.now_s()
        for _ in range(repeats):
            while time.monotonic() < deadline:
                time.sleep(0.005)
            last = self.type(key)
            deadline += REPEAT_PERIOD_S
        return last

    def stop_after(self, after_s: float, timeout_s: float = 5.0, truck: str = "t1") -> float:
        """Arrival time of the first zero-rate jog after ``after_s``."""
        stops = wait_for(lambda: [t for t, jog in self.jogs(after_s, truck) if jog.rate_mps == 0.0], timeout_s,
                         "the zero-rate jog that ends the hold")
        return stops[0]

    def start(self, *flags: str) -> subprocess.Popen:
        """`rdcr jog ...` with the pseudo-terminal as its stdin, once its terminal is switched."""
        process = subprocess.Popen(
            [*RDCR, "jog", *flags, "--rate", str(RATE_MPS), "--first-lease", str(FIRST_S), "--repeat-lease",
             str(REPEAT_S), "--connect", self.service.endpoint, "--site-name", SITE_NAME, "--keys",
             str(self.service.keys), "--timeout", "20"],
            stdin=self.follower, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        _read_until(process, "hold-jog ")
        return process


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    with _rig(tmp_path, START_M) as setup:
        yield setup


@contextlib.contextmanager
def _rig(tmp_path: Path, position_m: tuple[float, float, float]) -> Iterator[Rig]:
    """A coordinator process, three truck peers holding the platform at ``position_m``, a pseudo-terminal."""
    keyring = generate_key_file(tmp_path / "keys.toml", "k1")
    service = ServiceProcess(free_tcp_endpoint(), tmp_path / "keys.toml", tmp_path / "state")
    peers: dict[str, TruckPeer] = {}
    leader, follower = os.openpty()
    try:
        for truck in ("t1", "t2", "t3"):
            peers[truck] = TruckPeer(service.endpoint, truck, load_robot(ROBOT_FILE), position_m, keyring)
        with CoordinatorClient(service.endpoint, SITE_NAME, timeout_s=10.0, sender="tester") as client:
            wait_for(lambda: client.request(p.StatusRequest()).data["ready"], 30.0, "the fleet ready")
        yield Rig(service, peers, leader, follower)
    finally:
        for peer in peers.values():
            peer.close()
        service.kill()
        os.close(leader)
        os.close(follower)


def _read_until(process: subprocess.Popen, text: str, timeout_s: float = 20.0) -> str:
    seen = ""
    deadline = time.monotonic() + timeout_s
    while text not in seen:
        assert time.monotonic() < deadline, f"no {text!r} within {timeout_s} s: {seen}"
        line = process.stdout.readline()
        assert line, f"the command exited before {text!r}: {seen}{process.stderr.read()}"
        seen += line
    return seen


@pytest.mark.hil
@pytest.mark.timeout(90)
def test_hold_to_jog_on_a_pseudo_terminal_moves_only_while_keys_repeat(rig: Rig) -> None:
    before = termios.tcgetattr(rig.follower)
    process = rig.start("t1/w1", "--hold")
    try:
        assert not termios.tcgetattr(rig.follower)[3] & termios.ECHO  # cbreak: keys unechoed, one by one

        # Held: a press, the terminal's first-repeat delay, then repeats for a second.
        pressed = rig.now_s()
        last = rig.hold(b"+", 0.45, 25)
        stopped = rig.stop_after(pressed)
        moving = [(t, jog) for t, jog in rig.jogs(pressed) if t < stopped]
        assert moving and all(jog.rate_mps == RATE_MPS for _, jog in moving)
        assert moving[0][0] - pressed < LATENCY_S  # it starts at the press
        assert len(moving) >= 10  # and is renewed all along (requests every 0.1 s, re-sent every 0.1 s)
        assert last + REPEAT_S - 0.01 <= stopped <= last + REPEAT_S + LATENCY_S  # it ends on silence
        # Every jog the truck was given dies by itself soon after the keys stopped (the dead-man bound).
        assert max(jog.until_s for _, jog in moving) <= last + REPEAT_S + REQUEST_S + LATENCY_S
        assert all(jog.rate_mps == 0.0 for _, jog in rig.jogs(stopped))

        # One press, no repeat: it moves for the first lease only; '-' reels in.
        pressed = rig.type(b"-")
        stopped = rig.stop_after(pressed)
        assert next(jog.rate_mps for t, jog in rig.jogs(pressed) if t < stopped) == -RATE_MPS
        assert pressed + FIRST_S - 0.01 <= stopped <= pressed + FIRST_S + LATENCY_S

        # Any other key stops at once, well before the lease would run out.
        pressed = rig.type(b"+")
        wait_for(lambda: [j for _, j in rig.jogs(pressed) if j.rate_mps == RATE_MPS], 5.0, "the jog to start")
        other = rig.type(b"x")
        assert rig.stop_after(pressed) < pressed + FIRST_S
        assert other < pressed + FIRST_S - 0.1  # (the key really came early enough to tell)

        # The coordinator dies while a key is held: the command says so, exits 4, restores the terminal,
        # and the last jog the truck got ends on its own within a request's lease.
        pressed = rig.type(b"+")
        wait_for(lambda: [j for _, j in rig.jogs(pressed) if j.rate_mps == RATE_MPS], 5.0, "the jog to start")
        rig.service.kill()
        killed = rig.now_s()
        rig.hold(b"+", 0.0, 10)
        assert process.wait(timeout=20) == 4, process.stderr.read()
        assert "dead-man" in process.stdout.read() + process.stderr.read()
        assert max(jog.until_s for _, jog in rig.jogs(pressed)) <= killed + REQUEST_S + 0.1
        assert termios.tcgetattr(rig.follower) == before
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)


@pytest.mark.hil
@pytest.mark.timeout(90)
def test_cartesian_hold_jog_drives_every_pair_at_its_cable_rate_and_stops_on_release(rig: Rig) -> None:
    robot = load_robot(ROBOT_FILE)
    process = rig.start("--cartesian")
    try:
        pressed = rig.now_s()
        last = rig.hold(b"\x1b[A", 0.45, 10)  # up arrow: +y (every pair's length changes)
        expected = cable_rates(robot, np.array(START_M), np.array([0.0, RATE_MPS, 0.0]))[0]
        for pair, rate in zip(robot.pairs, expected, strict=True):
            shift_s = rig.peers[pair.truck].clock.now() - rig.now_s()  # t1's clock -> this truck's (no drift)
            stopped = rig.stop_after(pressed + shift_s, truck=pair.truck)
            moving = [jog.rate_mps for t, jog in rig.jogs(pressed + shift_s, pair.truck) if t < stopped]
            assert moving and np.allclose(moving, rate, rtol=1e-6, atol=1e-9), (pair.key, moving, rate)
            assert last + shift_s + REPEAT_S - 0.01 <= stopped <= last + shift_s + REPEAT_S + LATENCY_S
        assert process.stdout.readline().startswith("moving +y at 0.2 m/s")
        rig.type(b"q")
        assert process.wait(timeout=20) == 0, process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)
    with CoordinatorClient(rig.service.endpoint, SITE_NAME, timeout_s=10.0, sender="tester",
                           keyring=load_keyring(rig.service.keys)) as client:
        refused = client.request(p.CartesianJogRequest((0.0, 0.0, 5.0), 0.3))
        assert not refused.ok and "exceeds the speed limit" in refused.message, refused.message
        audit = [json.loads(line) for line in rig.service.audit_log.read_text().splitlines()]
    jogs = [entry for entry in audit if entry["request"]["type"] == "cartesian_jog_request"]
    assert all(entry["accepted"] for entry in jogs[:-1]) and not jogs[-1]["accepted"]
    assert jogs[-2]["request"]["velocity_mps"] == [0.0, 0.0, 0.0]  # the release


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_cartesian_jog_is_refused_where_it_would_leave_the_workspace(tmp_path: Path) -> None:
    # 0.55 m inside the workspace's edge towards -y (t3's cables would go slack past it).
    with _rig(tmp_path, (0.0, -13.2, 3.0)) as setup, CoordinatorClient(
            setup.service.endpoint, SITE_NAME, timeout_s=10.0, sender="tester",
            keyring=load_keyring(setup.service.keys)) as client:
        outward = client.request(p.CartesianJogRequest((0.0, -0.5, 0.0), 1.0))  # 0.75 m ahead in 1.5 s
        assert not outward.ok and outward.code == "refused_path" and "pair t3/w1" in outward.message, outward.message
        assert not setup.jogs(truck="t3")
        inward = client.request(p.CartesianJogRequest((0.0, 0.5, 0.0), 0.2))
        assert inward.ok, inward.message
        assert client.request(p.CartesianJogRequest((0.0, 0.0, 0.0), 0.05)).ok
        for truck in ("t1", "t2", "t3"):
            wait_for(lambda truck=truck: [j for _, j in setup.jogs(truck=truck) if j.rate_mps == 0.0], 5.0,
                     f"the stop on {truck}")
