"""The HIL fleet: the site's world, each truck agent and the coordinator as separate processes.

``HilFleet(robot_path, truck_paths, site_path, workdir)`` prepares a working directory (a site key file,
one HIL truck file per truck whose homing length is the pair's length at the start pose) and starts

- the world process (``hil.site_world``: every emulated drive and the plant, one slcan pseudo-terminal
  per truck bus),
- the coordinator (``rdcr-coordinator``) listening on a free loopback port,
- one ``rdcr-agent`` per truck on its pseudo-terminal, joining the coordinator through its own
  ``LinkProxy`` (so a test can cut or freeze one truck's radio link while every process stays alive),
  each with its own clock offset and drift.

Everything is on 127.0.0.1 with multicast scouting off. ``stop()`` ends every process (SIGTERM, then
SIGKILL after a grace period), also when a start fails half way.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import selectors
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from coordinator.kinematics import inverse_kinematics
from coordinator.robot import load_robot
from firmware_host.keys import generate_key_file
from firmware_host.zenoh_session import free_tcp_endpoint
from hil.link_proxy import LinkProxy

_GRACE_S = 5.0
TPDO_SILENCE_S = 0.5


@dataclass
class FleetProcess:
    """One process of the fleet and where its output goes."""

    name: str
    process: subprocess.Popen
    log_path: Path

    def alive(self) -> bool:
        """True while the process runs."""
        return self.process.poll() is None


@dataclass
class HilFleet:
    """Starts and stops the HIL fleet of one site."""

    robot_path: Path
    truck_paths: list[Path]
    site_path: Path
    workdir: Path
    start_position_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    clock_offsets_s: dict[str, float] = field(default_factory=dict)
    clock_drifts_ppm: dict[str, float] = field(default_factory=dict)
    cycle_hz: float = 100.0
    plant_hz: float = 100.0
    processes: dict[str, FleetProcess] = field(default_factory=dict)
    proxies: dict[str, LinkProxy] = field(default_factory=dict)
    endpoint: str = ""
    key_path: Path = Path()
    plant_log_path: Path = Path()

    # --- preparation ---------------------------------------------------------------------------
    def _hil_truck_files(self) -> dict[str, Path]:
        """Truck files for the HIL: absolute EDS and state paths, homing length = start-pose length."""
        robot = load_robot(self.robot_path)
        start_lengths = inverse_kinematics(robot, np.asarray(self.start_position_m))[0]
        lengths = {pair.key: float(length) for pair, length in zip(robot.pairs, start_lengths, strict=True)}
        files = {}
        for path in self.truck_paths:
            data = tomllib.loads(path.read_text())
            truck = data["truck_id"]
            data["state_dir"] = str(self.workdir / f"state-{truck}")
            data.pop("blackbox_dir", None)
            for name, winch in data["winches"].items():
                winch["eds"] = str((path.parent / winch["eds"]).resolve())
                # One world process serves every truck's drives on a shared machine: allow it
                # TPDO_SILENCE_S of silence before the agent calls the drive lost.
                winch["cycle_hz"] = self.cycle_hz
                winch["missing_tpdo_cycles"] = max(winch.get("missing_tpdo_cycles", 5),
                                                   math.ceil(TPDO_SILENCE_S * self.cycle_hz))
                # ... and a following-error allowance for a world that stalls up to ~0.2 s at speed.
                following = winch.setdefault("following_error", {})
                following["base_m"] = max(following.get("base_m", 0.0), 0.03)
                following["per_speed_s"] = max(following.get("per_speed_s", 0.0), 0.2)
                if f"{truck}/{name}" in lengths:
                    winch["homing"]["known_length_m"] = lengths[f"{truck}/{name}"]
            out = self.workdir / f"truck-{truck}.toml"
            out.write_text(tomli_w.dumps(data))
            files[truck] = out
        return files

    def _spawn(self, name: str, argv: list[str], stdin: int | None = None, stdout: Any = None) -> FleetProcess:
        log_path = self.workdir / f"{name}.log"
        log_file = log_path.open("w")
        process = subprocess.Popen(argv, stdin=stdin, stdout=stdout or log_file, stderr=log_file, text=True,
                                   cwd=self.workdir, start_new_session=True)
        log_file.close()
        entry = FleetProcess(name, process, log_path)
        self.processes[name] = entry
        return entry

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self, timeout_s: float = 30.0) -> HilFleet:
        """Start world, coordinator and agents; raise RuntimeError (after stopping all) if one fails."""
        try:
            self._start(timeout_s)
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self, timeout_s: float) -> None:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.key_path = self.workdir / "site-keys.toml"
        if not self.key_path.exists():
            generate_key_file(self.key_path, "hil-1")
        trucks = self._hil_truck_files()
        self.plant_log_path = self.workdir / "plant.jsonl"
        world_args = [sys.executable, "-m", "hil.site_world", "--robot", str(self.robot_path.resolve()),
                      "--start", *map(str, self.start_position_m), "--plant-log", str(self.plant_log_path),
                      "--plant-hz", str(self.plant_hz)]
        for path in trucks.values():
            world_args += ["--config", str(path)]
        world = self._spawn("world", world_args, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        buses = json.loads(_read_line(world, timeout_s))["buses"]
        self.endpoint = free_tcp_endpoint()
        self._spawn("coordinator", [
            sys.executable, "-m", "coordinator.service", "--site", str(self.site_path.resolve()),
            "--robot", str(self.robot_path.resolve()), "--keys", str(self.key_path),
            "--listen", self.endpoint, "--audit-log", str(self.workdir / "audit.jsonl"),
        ])
        coordinator_port = int(self.endpoint.rsplit(":", 1)[1])
        site_name = tomllib.loads(self.site_path.read_text())["name"]
        for truck, path in trucks.items():
            data = tomllib.loads(path.read_text())
            data["bus"] = {"interface": buses[truck]["interface"], "channel": buses[truck]["channel"],
                           "bitrate": data["bus"].get("bitrate", 1_000_000), "sleep_after_open_s": 0.05}
            path.write_text(tomli_w.dumps(data))
            proxy = LinkProxy(coordinator_port)
            self.proxies[truck] = proxy
            agent = self._spawn(f"agent-{truck}", [
                sys.executable, "-m", "firmware_host.agent", "--config", str(path), "--connect", proxy.endpoint,
                "--site", site_name, "--keys", str(self.key_path), "--report-period", "5",
                "--clock-offset", str(self.clock_offsets_s.get(truck, 0.0)),
                "--clock-drift-ppm", str(self.clock_drifts_ppm.get(truck, 0.0)),
            ])
            # One truck at a time, as crews power them up: boots don't pile onto the shared machine.
            self._wait_for_log(agent, "joined site", timeout_s)

    def _wait_for_log(self, entry: FleetProcess, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in entry.log_path.read_text():
            dead = [p for p in self.processes.values() if not p.alive()]
            if dead:
                raise RuntimeError(f"{dead[0].name} exited at start: {dead[0].log_path.read_text()[-2000:]}")
            if time.monotonic() > deadline:
                log = entry.log_path.read_text()[-2000:]
                raise RuntimeError(f"{entry.name}: no {text!r} within {timeout_s} s: {log}")
            time.sleep(0.05)

    def world_request(self, request: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """Send one JSON request to the world process (fault injection, drive or plant query)."""
        world = self.processes["world"].process
        assert world.stdin is not None
        world.stdin.write(json.dumps(request) + "\n")
        world.stdin.flush()
        return json.loads(_read_line(self.processes["world"], timeout_s))

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to one process (e.g. ``agent-t2`` or ``coordinator``)."""
        entry = self.processes[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(entry.process.pid, sig)

    def stop(self) -> None:
        """End every process, agents first (they brake and disable while their drives still run), then
        the coordinator, then the world: SIGTERM, SIGKILL past the grace period. Close the proxies."""
        agents = [name for name in self.processes if name.startswith("agent-")]
        for stage in (agents, ["coordinator"], ["world"]):
            entries = [self.processes[name] for name in stage if name in self.processes]
            for entry in entries:
                if entry.alive():
                    self.kill(entry.name, signal.SIGTERM)
            deadline = time.monotonic() + _GRACE_S
            for entry in entries:
                try:
                    entry.process.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.kill(entry.name, signal.SIGKILL)
                    entry.process.wait(timeout=5.0)
                for stream in (entry.process.stdin, entry.process.stdout):
                    if stream is not None:
                        with contextlib.suppress(OSError):
                            stream.close()
        for proxy in self.proxies.values():
            proxy.close()
        self.proxies.clear()

    def __enter__(self) -> HilFleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _read_line(entry: FleetProcess, timeout_s: float) -> str:
    """One line of a process's stdout within ``timeout_s`` (RuntimeError with its log otherwise)."""

    stream = entry.process.stdout
    assert stream is not None
    selector = selectors.DefaultSelector()
    selector.register(stream, selectors.EVENT_READ)
    try:
        if not selector.select(timeout_s):
            raise RuntimeError(f"{entry.name}: no answer within {timeout_s} s; log: "
                               f"{entry.log_path.read_text()[-2000:]}")
        line = stream.readline()
    finally:
        selector.close()
    if not line:
        raise RuntimeError(f"{entry.name} exited: {entry.log_path.read_text()[-2000:]}")
    return line
