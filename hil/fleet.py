"""The HIL fleet: the site's world, each truck agent and the coordinator as separate processes.

``HilFleet(robot_path, truck_paths, site_path, workdir)`` prepares a working directory (a site key file,
one HIL truck file per truck whose homing length is the pair's length at the start pose) and starts

- the world process (``hil.site_world``: every emulated drive and the plant, one slcan pseudo-terminal
  per truck bus),
- the coordinator (``rdcr-coordinator``) listening on a free loopback port,
- the link proxies (``python -m hil.links.link_proxy``, a process of their own), one per truck;
- one ``rdcr-agent`` per truck on its pseudo-terminal, joining the coordinator through its own link
  (``proxies[truck]``: a test can cut or freeze one truck's radio link while every process stays alive),
  each with its own clock offset and drift;
- with ``daughter``, the daughter robot's emulator (``hil.daughter``, a thread of this process with its own Zenoh
  session) on the tether agent's winch.

Everything is on 127.0.0.1 with multicast scouting off. ``stop()`` ends every process (SIGTERM, then
SIGKILL after a grace period), also when a start fails half way; if this process dies without ``stop()``
(SIGKILLed by a timeout), the kernel sends every one SIGTERM (``hil.orphan_guard``). ``kill`` and
``restart`` play a crash and a reboot of one process (an agent restarts on the same truck file and state
directory, so its homing survives; the coordinator on the same port and state directory, so its e-stop
latch survives).

The operator's side of a run (wait for a status condition, home every pair at the start pose, start a
move and retry a start refused for timing, wait for a move to end) is in the functions below the class,
shared by the tests, the benchmark and ``rdcr demo``.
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
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import tomli_w

from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.robot import Robot, load_robot
from coordinator.motion.path_runner import MoveState
from coordinator.sitemap.store import map_file_name
from firmware_host import wire as p
from firmware_host.wire.key_file import generate_key_file, load_keyring
from firmware_host.wire.transport import free_tcp_endpoint
from hil.daughter import DaughterConfig, DaughterEmulator
from hil.links.link_proxy import RemoteLink
from hil.orphan_guard import guarded_popen

if TYPE_CHECKING:
    from coordinator.client import CoordinatorClient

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
    # The agents' control cycle and the plant's step: the field's 250 Hz and real-time agents make the HIL
    # track best (benchmarks/bench_fleet.py runs so), but a shared 2-core machine running other suites
    # starves the normal-priority processes (coordinator, Zenoh, tests) then: tests and the demo run 100 Hz.
    cycle_hz: float = 100.0
    plant_hz: float = 100.0
    agent_realtime_priority: int | None = None  # SCHED_FIFO of the agents' control cycles (the world's is 30)
    coordinator_realtime_priority: int | None = None  # SCHED_FIFO of the coordinator (rdcr-coordinator's option)
    max_clock_uncertainty_ms: float = 1.0  # the coordinator's bound to start a move (the field's 1 ms)
    tether_agent: str | None = None  # the end-effector's tether agent (its truck file among truck_paths)
    max_speed_mps: float | None = None  # the coordinator's speed limit (None: its default)
    # The world's plant (hil.site_world): quasi-static until the coordinator compensates the cables' sag and
    # stretch; "dynamic" for the lumped-mass cables, whose true rope is the robot file's with its EA and
    # linear mass scaled by these factors.
    plant: str = "quasi_static"
    rope_stiffness_factor: float = 1.0
    rope_mass_factor: float = 1.0
    daughter: DaughterConfig | None = None  # a daughter robot on the tether (hil.daughter), started after the agents
    daughter_emulator: DaughterEmulator | None = None
    processes: dict[str, FleetProcess] = field(default_factory=dict)
    proxies: dict[str, RemoteLink] = field(default_factory=dict)  # truck -> its link to the coordinator
    endpoint: str = ""
    key_path: Path = Path()
    plant_log_path: Path = Path()
    _argv: dict[str, list[str]] = field(default_factory=dict, repr=False)
    _starts: dict[str, int] = field(default_factory=dict, repr=False)
    _request_locks: dict[str, threading.Lock] = field(default_factory=dict, repr=False)

    @property
    def site_name(self) -> str:
        """The site's name (the Zenoh key prefix)."""
        return tomllib.loads(self.site_path.read_text())["name"]

    @property
    def coordinator_state_dir(self) -> Path:
        """The coordinator's state directory (its e-stop latch, epochs, site map)."""
        return self.workdir / "coordinator-state"

    @property
    def site_map_path(self) -> Path:
        """The coordinator's site map file (``coordinator.sitemap.store.map_file_name``)."""
        return self.coordinator_state_dir / map_file_name(self.site_name)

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
            if self.agent_realtime_priority is not None:  # below the world's, which stands for the hardware
                data["realtime_priority"] = self.agent_realtime_priority
            # Heartbeats both ways get the same TPDO_SILENCE_S allowance for a stalled world or agent.
            data["drive_heartbeat_consumer_s"] = max(data.get("drive_heartbeat_consumer_s", 0.0), TPDO_SILENCE_S)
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
                winch["heartbeat_timeout_s"] = max(winch.get("heartbeat_timeout_s", 0.0), TPDO_SILENCE_S)
                if f"{truck}/{name}" in lengths:
                    winch["homing"]["known_length_m"] = lengths[f"{truck}/{name}"]
            out = self.workdir / f"truck-{truck}.toml"
            out.write_text(tomli_w.dumps(data))
            files[truck] = out
        return files

    def _spawn(self, name: str, argv: list[str], stdin: int | None = None, stdout: Any = None) -> FleetProcess:
        """Start one process in its own session, to die with this one (``hil.orphan_guard``); a restarted
        one logs to ``NAME-2.log``, ``NAME-3.log``, ..."""
        self._argv[name] = argv
        self._starts[name] = self._starts.get(name, 0) + 1
        suffix = "" if self._starts[name] == 1 else f"-{self._starts[name]}"
        log_path = self.workdir / f"{name}{suffix}.log"
        log_file = log_path.open("w")
        process = guarded_popen(argv, stdin=stdin, stdout=stdout or log_file, stderr=log_file, text=True,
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
                      "--plant-hz", str(self.plant_hz), "--plant", self.plant,
                      "--rope-stiffness-factor", str(self.rope_stiffness_factor),
                      "--rope-mass-factor", str(self.rope_mass_factor)]
        for path in trucks.values():
            world_args += ["--config", str(path)]
        world = self._spawn("world", world_args, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        buses = json.loads(_read_line(world, timeout_s))["buses"]
        self.endpoint = free_tcp_endpoint()
        coordinator = self._spawn("coordinator", [
            sys.executable, "-m", "coordinator.service", "--site", str(self.site_path.resolve()),
            "--robot", str(self.robot_path.resolve()), "--keys", str(self.key_path),
            "--listen", self.endpoint, "--audit-log", str(self.workdir / "audit.jsonl"),
            "--state-dir", str(self.coordinator_state_dir),
            "--max-clock-uncertainty-ms", str(self.max_clock_uncertainty_ms),
            *([] if self.tether_agent is None else ["--tether-agent", self.tether_agent]),
            *([] if self.max_speed_mps is None else ["--max-speed-mps", str(self.max_speed_mps)]),
            *([] if self.coordinator_realtime_priority is None
              else ["--realtime-priority", str(self.coordinator_realtime_priority)]),
        ])
        self._wait_for_log(coordinator, "ready on", timeout_s)
        coordinator_port = int(self.endpoint.rsplit(":", 1)[1])
        links = self._spawn("links", [sys.executable, "-m", "hil.links.link_proxy", "--target", str(coordinator_port),
                                      *[arg for truck in trucks for arg in ("--link", truck)]],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        endpoints = json.loads(_read_line(links, timeout_s))["endpoints"]
        site_name = self.site_name
        for truck, path in trucks.items():
            data = tomllib.loads(path.read_text())
            data["bus"] = {"interface": buses[truck]["interface"], "channel": buses[truck]["channel"],
                           "bitrate": data["bus"].get("bitrate", 1_000_000), "sleep_after_open_s": 0.05}
            path.write_text(tomli_w.dumps(data))
            proxy = RemoteLink(truck, endpoints[truck], lambda request: self._request("links", request))
            self.proxies[truck] = proxy
            agent = self._spawn(f"agent-{truck}", [
                sys.executable, "-m", "firmware_host.service", "--config", str(path), "--connect", proxy.endpoint,
                "--site", site_name, "--keys", str(self.key_path), "--report-period", "5",
                "--clock-offset", str(self.clock_offsets_s.get(truck, 0.0)),
                "--clock-drift-ppm", str(self.clock_drifts_ppm.get(truck, 0.0)),
            ])
            # One truck at a time, as crews power them up: boots don't pile onto the shared machine.
            self._wait_for_log(agent, "joined site", timeout_s)
        if self.daughter is not None:
            self.daughter_emulator = DaughterEmulator(lambda: self.world_request({"query": "plant"})["plant"],
                                                      self.endpoint, site_name, load_keyring(self.key_path),
                                                      self.daughter).start()

    def _wait_for_log(self, entry: FleetProcess, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in entry.log_path.read_text():
            dead = [process for process in (entry, self.processes["world"]) if not process.alive()]
            if dead:
                raise RuntimeError(f"{dead[0].name} exited: {dead[0].log_path.read_text()[-2000:]}")
            if time.monotonic() > deadline:
                log = entry.log_path.read_text()[-2000:]
                raise RuntimeError(f"{entry.name}: no {text!r} within {timeout_s} s: {log}")
            time.sleep(0.05)

    def world_request(self, request: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """Send one JSON request to the world process (fault injection, drive or plant query); thread-safe."""
        return self._request("world", request, timeout_s)

    def _request(self, name: str, request: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """One JSON request line to a helper process (``world``, ``links``) and its reply; thread-safe."""
        entry = self.processes[name]
        assert entry.process.stdin is not None
        with self._request_locks.setdefault(name, threading.Lock()):
            entry.process.stdin.write(json.dumps(request) + "\n")
            entry.process.stdin.flush()
            return json.loads(_read_line(entry, timeout_s))

    def plant_position_m(self) -> np.ndarray:
        """The platform's true position now (from the plant, not the coordinator's estimate)."""
        return np.array(self.world_request({"query": "plant"})["plant"]["position_m"])

    def drive_report(self, truck: str, winch: str) -> dict[str, Any]:
        """What the world knows of one drive (state, position_counts, brake_engaged, fault_code, ...)."""
        reply = self.world_request({"truck": truck, "winch": winch, "query": "drive"})
        if not reply["ok"]:
            raise RuntimeError(f"world: {reply['error']}")
        return reply["drive"]

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to one process (e.g. ``agent-t2`` or ``coordinator``)."""
        entry = self.processes[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(entry.process.pid, sig)

    def restart(self, name: str, timeout_s: float = 30.0) -> FleetProcess:
        """Start ``agent-T`` or ``coordinator`` again with its first command line (after ``kill``), once
        the old process has exited; returns when the agent has joined / the coordinator is listening."""
        if name not in self._argv or name in ("world", "links"):
            raise ValueError(f"{name!r} cannot be restarted (known: agents and coordinator)")
        old = self.processes[name]
        if old.alive():
            self.kill(name)
        old.process.wait(timeout=_GRACE_S)
        entry = self._spawn(name, self._argv[name])
        self._wait_for_log(entry, "joined site" if name.startswith("agent-") else "ready on", timeout_s)
        return entry

    def stop(self) -> None:
        """End every process, agents first (they brake and disable while their drives still run), then
        the coordinator, then the world and the link proxies: SIGTERM, SIGKILL past the grace period. The
        daughter robot's emulator (a thread of this process) stops first."""
        if self.daughter_emulator is not None:
            self.daughter_emulator.stop()
            self.daughter_emulator = None
        agents = [name for name in self.processes if name.startswith("agent-")]
        for stage in (agents, ["coordinator"], ["world", "links"]):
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


# ------------------------------------------------------------------------------------ operating the fleet

StatusCondition = Callable[[dict[str, Any]], Any]
# Refusals a loaded machine causes now and then; a later attempt may pass (anything else is final).
TIMING_REFUSALS = ("clock uncertainty", "clock not synchronised", "first chunks took", "telemetry",
                   "is moving at", "no position estimate")
MOVE_END_STATES = (MoveState.STOPPED, MoveState.DONE, MoveState.FAILED)
# Guards that a stall of a loaded machine (the world process or an agent starved for a few tenths of a
# second) trips: right to trip, but not what a test or benchmark of something else is about.
STALL_FAULTS = ("heartbeat", "following_error", "clock uncertainty", "telemetry", "missing_tpdo", "reset_failed")
_HOMING_ATTEMPTS = 3


def status(client: CoordinatorClient) -> dict[str, Any]:
    """The coordinator's status dict (``Coordinator.status()``)."""
    return client.request(p.StatusRequest()).data


def wait_status(client: CoordinatorClient, condition: StatusCondition, timeout_s: float, what: str,
                show: Callable[[dict[str, Any]], None] | None = None, period_s: float = 0.1) -> dict[str, Any]:
    """Poll the status until ``condition(status)`` is truthy; TimeoutError naming ``what`` and the
    coordinator's not-ready reasons after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        data = status(client)
        if show is not None:
            show(data)
        if condition(data):
            return data
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} did not happen within {timeout_s:.0f} s: "
                               f"{'; '.join(data.get('not_ready') or []) or 'see the status'}")
        time.sleep(period_s)


def all_present(data: dict[str, Any], max_uncertainty_s: float = 1e-3) -> bool:
    """Every truck present, on the coordinator's robot model, its clock synchronised within the bound."""
    trucks = data["trucks"]
    return bool(trucks) and all(t["present"] and t["clock_uncertainty_s"] is not None
                                and t["clock_uncertainty_s"] < max_uncertainty_s and t["model_ok"] for t in trucks)


def all_homed(data: dict[str, Any]) -> bool:
    """Every winch homed and a position estimate available."""
    return all(w["homed"] for t in data["trucks"] for w in t["winches"]) and data["estimate"] is not None


def home_all(client: CoordinatorClient, robot: Robot, position_m: tuple[float, float, float]) -> None:
    """Home every pair at its length at ``position_m`` (RuntimeError naming a refused pair)."""
    lengths_m = inverse_kinematics(robot, np.asarray(position_m, dtype=float))[0]
    for pair, length_m in zip(robot.pairs, lengths_m, strict=True):
        reply = client.request(p.HomeRequest(pair.truck, pair.winch, float(length_m)))
        if not reply.ok:
            raise RuntimeError(f"homing {pair.key} refused: {reply.message}")


def bring_up(client: CoordinatorClient, robot: Robot, position_m: tuple[float, float, float],
             timeout_s: float = 60.0, show: Callable[[dict[str, Any]], None] | None = None,
             max_uncertainty_s: float = 1e-3) -> dict[str, Any]:
    """Wait for every truck (clock within ``max_uncertainty_s``), home every pair at ``position_m``, wait
    until homed; the status then."""
    wait_status(client, lambda data: all_present(data, max_uncertainty_s), timeout_s,
                "every truck present with its clock synchronised", show)
    attempt = 1
    while True:
        if _stall_faults(status(client)):  # a homing would be refused while a guard's fault is latched
            client.request(p.ResetRequest())
            wait_status(client, lambda data: not _stall_faults(data), timeout_s, "the reset of a stall's fault", show)
        home_all(client, robot, position_m)
        try:
            return wait_status(client, all_homed, timeout_s / _HOMING_ATTEMPTS, "homing of every winch", show)
        except TimeoutError:
            if attempt == _HOMING_ATTEMPTS or not _stall_faults(status(client)):
                raise
        attempt += 1


def _stall_faults(data: dict[str, Any], kinds: tuple[str, ...] = STALL_FAULTS) -> list[str]:
    return [fault for fault in data["faults"] if any(kind in fault for kind in kinds)]


def wait_ready(client: CoordinatorClient, timeout_s: float = 90.0, max_resets: int = 3,
               resettable: tuple[str, ...] = STALL_FAULTS) -> tuple[dict[str, Any], int]:
    """Wait until the fleet may move; a fault of a kind in ``resettable`` (default: those a stall of a loaded
    machine trips) is reset, at most ``max_resets`` times. The status and the number of resets; TimeoutError
    after the time."""
    deadline = time.monotonic() + timeout_s
    resets = 0
    while True:
        data = status(client)
        if data["ready"]:
            return data, resets
        if _stall_faults(data, resettable) and resets < max_resets and client.request(p.ResetRequest()).ok:
            resets += 1
        if time.monotonic() > deadline:
            raise TimeoutError(f"the fleet not ready within {timeout_s:.0f} s: {'; '.join(data['not_ready'])}")
        time.sleep(0.1)


def timing_refusal(reply: p.OperatorReply) -> bool:
    """True when a refused move's every reason is one a loaded machine causes (worth another attempt)."""
    if reply.ok or reply.code != "refused":
        return False
    reasons = reply.message.removeprefix("move refused: ").split("; ")
    return all(any(kind in reason for kind in TIMING_REFUSALS) for reason in reasons)


def start_move(client: CoordinatorClient, request: p.MoveRequest | p.PathRequest, attempts: int = 5,
               ready_timeout_s: float = 60.0, show: Callable[[dict[str, Any]], None] | None = None,
               on_refusal: Callable[[int, p.OperatorReply], None] | None = None) -> p.OperatorReply:
    """Wait until the fleet is ready, send ``request``; retry a start refused for timing alone.

    Returns the last reply: ok, or a refusal that is not about timing, or the last of ``attempts``.
    """
    reply = p.OperatorReply(ok=False, code="refused", message="not sent")
    for attempt in range(1, attempts + 1):
        wait_status(client, lambda data: data["ready"], ready_timeout_s, "the fleet ready to move", show)
        reply = client.request(request)
        if reply.ok or not timing_refusal(reply):
            return reply
        if on_refusal is not None:
            on_refusal(attempt, reply)
    return reply


def wait_move_end(client: CoordinatorClient, move_id: str, timeout_s: float,
                  show: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Wait until move ``move_id`` is stopped, done or failed; its status dict."""
    def ended(data: dict[str, Any]) -> bool:
        move = data["move"]
        return move is not None and move["move_id"] == move_id and move["state"] in MOVE_END_STATES

    return wait_status(client, ended, timeout_s, f"the end of move {move_id}", show)["move"]
