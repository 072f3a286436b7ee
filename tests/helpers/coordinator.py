"""Test helpers for the coordinator: the service as a subprocess, a client, and a minimal truck peer.

``TruckPeer`` is a test-only stand-in for a truck agent's fleet link (the real one needs the HIL world):
its own Zenoh session and skewed clock, a liveliness token, Presence and Telemetry of a platform held at
rest at one position (lengths by inverse kinematics, tensions by statics), the protocol's own clock
responder, and a command subscriber that checks every command with the real ``CommandVerifier`` and
records it. With ``follow=True`` its winches follow what they are sent through the truck's own
``TrajectoryPlayback`` (authority, stop ramp): the reported length is the playback's setpoint, as if the
drive tracked it perfectly (no drives, no plant; tensions stay those of the start pose).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.robot import Robot
from coordinator.model.statics import cable_tensions
from coordinator.zenoh_session import open_session
from firmware_host import wire as p
from firmware_host.control.playback import PlaybackError, TrajectoryPlayback
from firmware_host.runtime.clock import Clock
from firmware_host.wire.key_file import Keyring

ROOT = Path(__file__).resolve().parents[2]
SITE_FILE = ROOT / "examples" / "site-paper.toml"
ROBOT_FILE = ROOT / "examples" / "paper-triangle.toml"
SITE_NAME = "paper-example"
READY_TIMEOUT_S = 30.0


class ServiceProcess:
    """``python -m coordinator.service`` in a subprocess; ``stop()``: SIGTERM, then the exit code."""

    def __init__(self, endpoint: str, keys: Path, state_dir: Path, *, robot: Path = ROBOT_FILE,
                 site: Path = SITE_FILE, audit_log: Path | None = None, max_clock_uncertainty_ms: float = 10.0,
                 env: dict[str, str] | None = None, options: list[str] | None = None) -> None:
        self.endpoint = endpoint
        self.keys = keys  # the site key file (it also signs operator requests)
        self.audit_log = audit_log or state_dir / "audit.jsonl"
        command = [sys.executable, "-m", "coordinator.service", "--site", str(site), "--robot", str(robot),
                   "--keys", str(keys), "--listen", endpoint, "--state-dir", str(state_dir),
                   "--audit-log", str(self.audit_log), "--log-level", "warning",
                   # A loaded 2-core machine: the clock-sync bound is ~1 ms, with spikes of several ms under load.
                   "--max-clock-uncertainty-ms", str(max_clock_uncertainty_ms), *(options or [])]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                        cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self._ready = threading.Event()
        self.stdout: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(READY_TIMEOUT_S):
            self.kill()
            raise AssertionError(f"coordinator did not become ready: {self.stdout} {self.process.stderr.read()}")

    def _read(self) -> None:
        for line in self.process.stdout:
            self.stdout.append(line)
            if "ready on" in line:
                self._ready.set()

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, wait, and the exit code (SIGKILL if it does not exit)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        """SIGKILL (idempotent)."""
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(5)


@dataclass(frozen=True)
class Received:
    """One command a peer accepted: the truck-clock time it arrived and the message."""

    time_s: float
    message: p.Message

    @property
    def body(self) -> object:
        return self.message.body


def generous_limits(winch: str, max_speed_mps: float = 3.0) -> p.WinchLimits:
    """Winch limits that do not bind in these tests (unless ``max_speed_mps`` is lowered)."""
    return p.WinchLimits(winch, min_length_m=0.5, max_length_m=90.0, max_speed_mps=max_speed_mps, max_accel_mps2=3.0,
                         min_tension_n=0.0, max_tension_n=4000.0)


class TruckPeer:
    """A test-only truck on its own Zenoh session: presence, telemetry at rest, clock replies, command log."""

    def __init__(self, endpoint: str, truck: str, robot: Robot, position_m: tuple[float, float, float],
                 keyring: Keyring, *, offset_s: float = 0.0, homed: bool = True, heartbeat_period_s: float = 0.2,
                 telemetry_period_s: float = 0.04, site: str = SITE_NAME, follow: bool = False) -> None:
        self.truck = truck
        self.site = site
        self.clock = Clock(offset_s=offset_s)
        self.heartbeat_period_s = heartbeat_period_s
        self.telemetry_period_s = telemetry_period_s
        self.homed = homed
        self.tension_scale: dict[str, float] = {}
        self.max_speed_mps = 3.0  # advertised in Presence
        self.frozen = threading.Event()  # set: publish nothing (a hung agent whose session stays up)
        self.reported_authority_s: float | None = None  # truck clock, in the latest telemetry published
        self._granted: tuple[str, float] | None = None  # (move_id, until_s) of the last Authority, not following
        self.confirming = True  # False: telemetry keeps showing the authority held until then (not following)
        pairs = [index for index, pair in enumerate(robot.pairs) if pair.truck == truck]
        lengths = inverse_kinematics(robot, np.array(position_m))[0]
        tensions = cable_tensions(robot, np.array(position_m)).pair_tension_n[0]
        self.winches = {robot.pairs[i].winch: (float(lengths[i]), float(tensions[i])) for i in pairs}
        self.robot_hash = ""
        self.follow = follow
        self.playbacks: dict[str, TrajectoryPlayback] = {}
        self.playback_errors: list[str] = []
        self.received: list[Received] = []
        self.verifier = p.CommandVerifier(keyring, clock=self.clock.now)
        self.outbox = p.Outbox(truck, clock=self.clock.now)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.session = open_session(connect=[endpoint])
        self._entities = [
            p.declare_clock_responder(self.session, p.truck_key(site, truck, "clock"), self.clock.now, self.outbox),
            self.session.declare_subscriber(p.truck_key(site, truck, "command"), self._on_command),
            self.session.liveliness().declare_token(p.truck_key(site, truck, "presence")),
        ]
        self._thread = threading.Thread(target=self._report, daemon=True)
        self._thread.start()

    def _on_command(self, sample: object) -> None:
        arrived_s = self.clock.now()
        verdict = self.verifier.verify(sample.payload, str(sample.key_expr))
        if verdict.accepted:
            body = verdict.message.body
            if isinstance(body, p.SetModel):
                self.robot_hash = body.robot_hash
            with self._lock:
                self.received.append(Received(arrived_s, verdict.message))
                if self.follow:
                    self._play(body, arrived_s)
                elif isinstance(body, p.Authority) and self.confirming:  # reported as a truck reports it
                    self._granted = (body.move_id, body.until_s)

    def _play(self, body: object, now_s: float) -> None:
        try:
            if isinstance(body, p.TrajectoryChunk):
                playback = self.playbacks.get(body.winch)
                if playback is None or playback.move_id != body.move_id:
                    if playback is not None and not playback.finished(now_s):  # the truck's own rule
                        raise PlaybackError(f"move {body.move_id}: winch {body.winch} is still running move "
                                            f"{playback.move_id}")
                    playback = self.playbacks[body.winch] = TrajectoryPlayback(body.move_id, body.winch,
                                                                               body.robot_hash)
                playback.add_chunk(body.t0_s, body.step_s, body.lengths_m, body.rates_mps, body.final)
            elif isinstance(body, p.Authority):
                for playback in self.playbacks.values():
                    if playback.move_id == body.move_id:
                        playback.grant(body.until_s, body.ramp_s, now_s)
        except (PlaybackError, ValueError) as error:
            self.playback_errors.append(str(error))

    def _winch_state(self, name: str) -> tuple[float, float, float | None]:
        """(length, rate, authority T_a) now: the playback's setpoint and authority when following, else the
        held length and no authority."""
        length, _ = self.winches[name]
        with self._lock:
            playback = self.playbacks.get(name)
            setpoint = playback.sample(self.clock.now()) if playback is not None else None
            authority_s = playback.authority_until_s if playback is not None else None
            if not self.follow and self._granted is not None:
                authority_s = self._granted[1]
        if setpoint is None:
            return length, 0.0, authority_s
        self.winches[name] = (setpoint.length_m, self.winches[name][1])
        return setpoint.length_m, setpoint.rate_mps, authority_s

    def commands(self, kind: type = object, move_id: str | None = None) -> list[Received]:
        """The accepted commands of one type (of one move, if given), in arrival order."""
        with self._lock:
            return [r for r in self.received if isinstance(r.body, kind)
                    and (move_id is None or getattr(r.body, "move_id", None) == move_id)]

    def offset_now_s(self) -> float:
        """This peer's clock minus the coordinator's (CLOCK_MONOTONIC is shared by every process)."""
        return self.clock.now() - time.monotonic()

    def _put(self, leaf: str, body: object) -> None:
        key = p.truck_key(self.site, self.truck, leaf)
        self.session.put(key, self.outbox.pack(key, body))

    def _report(self) -> None:
        next_presence_s = self.clock.now()
        while not self._stop.wait(self.telemetry_period_s):
            if self.frozen.is_set():
                continue
            winches = []
            for name, (_, tension) in self.winches.items():
                length_m, rate_mps, authority_s = self._winch_state(name)
                winches.append(p.WinchTelemetry(name, length_m, rate_mps, tension * self.tension_scale.get(name, 1.0),
                                                "operation_enabled", p.RUNNING_MODE, self.homed,
                                                authority_until_s=authority_s))
            with self._lock:
                move_id = next((playback.move_id for playback in self.playbacks.values()), "")
                if not self.follow and self._granted is not None:
                    move_id = self._granted[0]
            self._put("telemetry", p.Telemetry(self.truck, winches, move_id, robot_hash=self.robot_hash))
            self.reported_authority_s = winches[0].authority_until_s if winches else None
            if self.clock.now() >= next_presence_s:
                next_presence_s = self.clock.now() + self.heartbeat_period_s
                limits = [generous_limits(winch, self.max_speed_mps) for winch in self.winches]
                self._put("presence", p.Presence(self.truck, limits, self.heartbeat_period_s, self.robot_hash,
                                                 "test-peer"))

    def close(self) -> None:
        """Stop reporting and close the session (the token vanishes at once, as for a closed agent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(2.0)
        self.session.close()
