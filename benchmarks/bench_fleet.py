"""Benchmark of the whole fleet on the multi-process HIL: tracking, stops, latencies, clocks and stalls.

    python -m benchmarks.bench_fleet [--seconds 180] [--cycle-hz 250] [--plant-hz 250] [--agent-priority 20]
                                     [--coordinator-priority 10] [--clock-bound-ms 1]
                                     [--plant quasi_static|dynamic] [--rope-stiffness-factor 1] [--rope-mass-factor 1]

Three truck agents, the coordinator and the world (drives + plant) run as their own processes on real
Zenoh over loopback (the world SCHED_FIFO 30, the agents' cycles 20, the coordinator 10, as on a site
whose computers run them as real-time services; here five machines share two cores), the trucks' clocks
skewed (t2 +50 ms/+80 ppm, t3 -50 ms/-60 ppm). Everything about where the platform went is read from the
plant's log (the physical truth), never from the estimate:

- plan latency: the move request's round trip at the client (planning, chunking and the first chunks and
  authority sent before the reply) and the service's own planning time (``plan_s`` of the reply);
- path deviation (RMS / p99 / max) from the straight segment, during moves at 0.5 and 1 m/s and during
  each kind of stop at 1 m/s: operator stop, e-stop, drive fault, link cut, coordinator SIGKILL (from the
  move's start until the platform rests); pooled over every plant step of a set of trials, with the worst
  single trial's p99 and the stalls behind it;
- stop latency: request / injection -> every truck's winch decelerating. E-stop: each truck ramps from the
  coordinator's pull-in instant (its log line + ``quick_stop_lead_s``) or, if it hears later, from the
  instant it latches the e-stop (its agent's log line, 1 ms resolution); its next control cycle samples the
  ramp: latency = the latest truck's ramp start - request + one cycle. A stop the coordinator decides
  (operator stop, fault, lost truck) pulls authority in to the same instant for every truck, ``stop_lead_s``
  (a fault: ``quick_stop_lead_s``) after it acts: latency = its log line - request / injection + the lead.
  (The plant log, sampled asynchronously to three 100-250 Hz cycles, sees each winch move in steps of a
  cycle: too coarse to time a smooth ramp's onset to a few ms.);
- clock-offset error: the coordinator's estimate against a direct exchange of the benchmark with each
  truck's clock (over loopback, lowest of 30 round trips, which brackets the truth within half its delay);
- stalls: the worst gap between plant steps (the world process stalled) and the longest freeze of a moving
  cable while the plant stepped on (its drive got no setpoint: an agent or slcan pty stall), for every
  phase, and the p99 gap;
  each agent's control cycle since its start (cycles, missed, worst stall: its last status line);
- cost: the CPU time of the world process per plant step (its drive hosts included) and of each agent
  per control cycle, over the trials, with each process's share of one core;
- tensions: the lowest and the peak pair tension at the pulleys over each trial (the plant's truth);
- residual motion: how far the platform still strays from where it comes to rest, from 2 s after its drums
  stopped (``PlantRecords.residual_motion_m``): the swing a stop leaves.

The plant is the quasi-static one unless ``--plant dynamic`` (``hil.physics.dynamic_plant``, its true rope
the robot file's with EA and linear mass scaled by ``--rope-stiffness-factor`` and ``--rope-mass-factor``),
whose sag and stretch the coordinator does not compensate yet.

Goals: path deviation < 2 mm RMS and < 5 mm p99 at 1 m/s including the fleet's stops (operator stop,
e-stop, coordinator loss, link cut; a drive fault, whose winch stops alone, is reported apart); clock-offset
error < 1 ms; e-stop to every winch decelerating p99 < 20 ms. The trials of e-stop and fault repeat while
``--seconds`` lasts (at least ``--min-trials`` each; the fixed phases come first whatever the budget,
2-4 minutes); a latency p99 of fewer than 100 trials is their maximum.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import math
import os
import signal
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import write_results
from coordinator.client import CoordinatorClient
from coordinator.model.robot import load_robot, parse_robot, robot_to_dict, save_robot
from coordinator.model.rope import shipped_ropes
from coordinator.motion.path_runner import MotionConfig, MoveState
from coordinator.service.clocks import request_clock_sample
from coordinator.zenoh_session import open_session
from firmware_host import wire as p
from firmware_host.wire.key_file import load_keyring
from hil.fleet import (
    STALL_FAULTS,
    HilFleet,
    all_present,
    bring_up,
    start_move,
    status,
    wait_move_end,
    wait_ready,
    wait_status,
)
from hil.physics.measure import Deviation, PlantLog, distance_to_polyline

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
START_M = (0.0, 0.0, 3.0)
ENDS_M = (np.array([-1.6, -0.6, 2.9]), np.array([1.6, 0.6, 3.2]))  # 3.4 m: cruises ~1.4 s at 1 m/s
CLOCK_OFFSETS_S = {"t1": 0.0, "t2": 0.050, "t3": -0.050}
CLOCK_DRIFTS_PPM = {"t1": 0.0, "t2": 80.0, "t3": -60.0}
STOP_AT_PROGRESS = 0.5  # mid-cruise
STOP_LEAD_S = MotionConfig().stop_lead_s  # a pulled-in authority ends this long after the coordinator acts
QUICK_STOP_LEAD_S = MotionConfig().quick_stop_lead_s  # ... of an e-stop or a fault
GOALS = {"deviation_rms_mm": 2.0, "deviation_p99_mm": 5.0, "clock_error_ms": 1.0, "estop_p99_ms": 20.0}


def log_times_s(path: Path, text: str) -> list[float]:
    """Wall-clock times (s) of the log lines containing ``text`` (Python logging's local asctime, 1 ms)."""
    times = []
    for line in path.read_text().splitlines():
        if text in line:
            with contextlib.suppress(ValueError):
                stamp = datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
                times.append(stamp.timestamp())
    return times


def first_after_s(times_s: list[float], event_s: float) -> float | None:
    """The first time at or after ``event_s`` (1 ms of log resolution allowed), or None."""
    later = [t for t in times_s if t >= event_s - 1e-3]
    return min(later) if later else None


def reference_offsets_s(fleet: HilFleet, exchanges: int = 30) -> dict[str, tuple[float, float]]:
    """Per truck: (offset truck - monotonic, half the delay) of the lowest-delay direct exchange."""
    outbox = p.Outbox("bench-fleet-clock")
    session = open_session(connect=[fleet.endpoint], mode="client")
    try:
        result = {}
        for truck in CLOCK_OFFSETS_S:
            key = p.truck_key(fleet.site_name, truck, "clock")
            samples = [s for s in (request_clock_sample(session, key, outbox, time.monotonic)
                                   for _ in range(exchanges)) if s is not None]
            best = min(samples, key=lambda s: s.delay_s)
            result[truck] = (best.offset_s, best.delay_s / 2)
        return result
    finally:
        session.close()


@dataclass
class Trial:
    """One measured move (and its stop, if any)."""

    kind: str
    speed_mps: float
    deviation: Deviation
    plan_round_trip_s: float
    plan_s: float
    worst_plant_gap_s: float
    worst_freeze_s: float  # the longest a moving cable stood still (its drive got no setpoint)
    tension_range_n: tuple[float, float]  # the lowest and the peak pair tension at the pulleys
    residual_motion_m: float | None  # the platform's motion 2 s after the drums stopped (PlantRecords)
    deviation_m: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # every plant step's
    latency_s: float | None = None  # event -> every truck's winch decelerating
    truck_latency_s: list[float | None] = field(default_factory=list)
    state: str = ""
    reason: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "speed_mps": self.speed_mps, **self.deviation.as_mm(),
                "plan_round_trip_ms": self.plan_round_trip_s * 1e3, "plan_ms": self.plan_s * 1e3,
                "worst_plant_gap_ms": self.worst_plant_gap_s * 1e3, "worst_freeze_ms": self.worst_freeze_s * 1e3,
                "lowest_tension_n": self.tension_range_n[0], "peak_tension_n": self.tension_range_n[1],
                "residual_motion_mm": None if self.residual_motion_m is None else self.residual_motion_m * 1e3,
                "latency_ms": None if self.latency_s is None else self.latency_s * 1e3,
                "truck_latency_ms": [None if v is None else v * 1e3 for v in self.truck_latency_s],
                "state": self.state, "reason": self.reason}


class FleetBench:
    """Runs the trials on one fleet."""

    def __init__(self, fleet: HilFleet, client: CoordinatorClient) -> None:
        self.fleet = fleet
        self.client = client
        # On the dynamic plant a jerk of a drive (a late SYNC on the loaded machine) or a stop can ring a pair
        # slack: its guard's fault is reset and noted like a stall's.
        self.resettable = STALL_FAULTS + (("slack",) if fleet.plant == "dynamic" else ())
        # ... and the platform rings for a long time after a stop (steel's sag-dominated cables are barely
        # damped): it rests when its position averaged over a few of those periods stays put.
        self.rest_window_s, self.rest_timeout_s = (2.0, 60.0) if fleet.plant == "dynamic" else (0.3, 20.0)
        self.log = PlantLog(fleet.plant_log_path)
        self.trials: list[Trial] = []
        self.notes: list[str] = []
        self.stall_resets = 0

    def wait_rest(self) -> np.ndarray:
        """The platform's position once its mean over ``rest_window_s`` moves less than 2 mm/s."""
        def window_mean_m() -> np.ndarray:
            samples, until = [], time.monotonic() + self.rest_window_s
            while time.monotonic() < until:
                samples.append(self.fleet.plant_position_m())
                time.sleep(self.rest_window_s / 10)
            return np.mean(samples, axis=0)

        deadline = time.monotonic() + self.rest_timeout_s
        previous = window_mean_m()
        while time.monotonic() < deadline:
            here = window_mean_m()
            if np.linalg.norm(here - previous) < 0.002 * self.rest_window_s:
                return here
            previous = here
        raise TimeoutError("the platform did not come to rest")

    def ensure_ready(self) -> None:
        """Wait until the fleet is ready; faults a stall of the loaded machine tripped (on the dynamic plant, a
        slack pair's too) are reset (noted)."""
        _, resets = wait_ready(self.client, 120.0, resettable=self.resettable)
        if resets:
            self.notes.append(f"{time.strftime('%H:%M:%S')}: {resets} reset(s) of stall-tripped or slack faults")
            self.stall_resets += resets

    def _start(self, target_m: np.ndarray, speed_mps: float) -> tuple[p.OperatorReply, float]:
        self.ensure_ready()
        began = time.perf_counter()  # the round trip includes one status request (start_move checks ready)
        reply = start_move(self.client, p.MoveRequest(tuple(target_m.tolist()), speed_mps=speed_mps),
                           on_refusal=lambda attempt, refused: self.notes.append(f"start retried: {refused.message}"))
        round_trip_s = time.perf_counter() - began
        if not reply.ok:
            raise RuntimeError(f"move refused: {reply.message}")
        return reply, round_trip_s

    def to_nearer_end(self, speed_mps: float) -> None:
        """Reposition (not measured) so that the next move runs the whole segment."""
        here = self.fleet.plant_position_m()
        near = min(ENDS_M, key=lambda end: float(np.linalg.norm(end - here)))
        if np.linalg.norm(near - here) > 0.02:
            reply, _ = self._start(near, speed_mps)
            wait_move_end(self.client, reply.move_id, 60.0)
            self.wait_rest()

    def trial(self, kind: str, speed_mps: float, event: Callable[[], None] | None = None,
              latency: Callable[[float], tuple[float | None, list[float | None]]] | None = None,
              recover: Callable[[], None] | None = None) -> Trial | None:
        """A full-segment move at ``speed_mps``; ``event`` (at mid-cruise) stops it, ``latency(event_s)``
        times the stop, ``recover`` makes the fleet ready again. A move that a guard stopped before the event
        is noted and tried again, up to 3 times; then the trial is noted and skipped (None)."""
        for _ in range(3):
            self.to_nearer_end(speed_mps)
            here = self.fleet.plant_position_m()
            target = max(ENDS_M, key=lambda end: float(np.linalg.norm(end - here)))
            mark = self.log.mark()
            reply, round_trip_s = self._start(target, speed_mps)
            if event is None:
                break
            data = wait_status(self.client, lambda d: d["move"]["state"] != MoveState.RUNNING
                               or d["move"]["progress"] >= STOP_AT_PROGRESS, 30.0, "mid-cruise", period_s=0.01)
            if data["move"]["state"] == MoveState.RUNNING:
                break
            self.notes.append(f"{kind}: move stopped before the event ({data['move']['reason']}); tried again")
            wait_move_end(self.client, reply.move_id, 60.0)
            self.wait_rest()
        else:
            self.notes.append(f"{kind}: no move reached mid-cruise in 3 attempts: skipped")
            return None
        event_s, state, reason = None, "", ""
        if event is not None:
            event_s = time.time()
            event()
        if kind != "coordinator SIGKILL":
            end = wait_move_end(self.client, reply.move_id, 60.0)
            state, reason = end["state"], end["reason"]
        self.wait_rest()
        records = self.log.since(mark)
        segment = np.vstack([np.array(reply.data["start_m"]), target])
        distances_m = distance_to_polyline(records.position_m, segment)
        tensions = (float(records.tension_n.min()), float(records.tension_n.max()))
        result = Trial(kind, speed_mps, Deviation.of(distances_m), round_trip_s, reply.data["plan_s"],
                       records.worst_gap_s(), records.worst_freeze_s(), tensions, records.residual_motion_m(),
                       distances_m, state=state, reason=reason)
        if event_s is not None and latency is not None:
            result.latency_s, result.truck_latency_s = latency(event_s)
        if recover is not None:
            recover()
        self.trials.append(result)
        return result

    # --- events and recoveries -------------------------------------------------------------------
    def reset(self) -> None:
        reply = self.client.request(p.ResetRequest())
        if not reply.ok:
            raise RuntimeError(f"reset refused: {reply.message}")
        self.ensure_ready()

    def operator_stop(self) -> None:
        self.client.request(p.StopRequest(reason="bench"))

    def estop(self) -> None:
        self.client.request(p.EStopRequest(reason="bench"))

    def drive_fault(self) -> None:
        self.fleet.world_request({"truck": "t3", "winch": "w1", "fault": "drive_fault", "params": {"code": 0x2310}})

    def link_cut(self) -> None:
        self.fleet.proxies["t2"].cut()

    def latch_latency(self, event_s: float) -> tuple[float | None, list[float | None]]:
        """Request -> every truck on its e-stop ramp: each ramps from the coordinator's pull-in (its log line +
        the quick lead) or, heard later, from its latch (its log line), plus one control cycle."""
        pulled_s, _ = self.pull_in_latency(event_s, QUICK_STOP_LEAD_S)
        per_truck = []
        for truck in CLOCK_OFFSETS_S:
            log_path = self.fleet.processes[f"agent-{truck}"].log_path
            latched_s = first_after_s(log_times_s(log_path, "e-stop latched"), event_s)
            per_truck.append(None if latched_s is None or pulled_s is None
                             else max(latched_s - event_s, pulled_s) + 1.0 / self.fleet.cycle_hz)
        return (None if None in per_truck else max(per_truck)), per_truck  # type: ignore[type-var]

    def pull_in_latency(self, event_s: float, lead_s: float = STOP_LEAD_S) -> tuple[float | None, list[float | None]]:
        """Event -> the pulled-in authority every truck ramps from: the coordinator's log line + its lead."""
        log_path = self.fleet.processes["coordinator"].log_path
        pulled_s = first_after_s(log_times_s(log_path, "stopping on its path"), event_s)
        return (None if pulled_s is None else pulled_s - event_s + lead_s), []

    def fault_latency(self, event_s: float) -> tuple[float | None, list[float | None]]:
        """Fault injected -> the quick pull-in every other truck ramps from."""
        return self.pull_in_latency(event_s, QUICK_STOP_LEAD_S)

    def restore_link(self) -> None:
        self.fleet.proxies["t2"].restore()
        wait_status(self.client, lambda data: all_present(data, self.fleet.max_clock_uncertainty_ms * 1e-3), 60.0,
                    "t2 back")
        if status(self.client)["faults"]:
            self.reset()

    def kill_coordinator(self) -> None:
        self.fleet.kill("coordinator", signal.SIGKILL)

    def restart_coordinator(self) -> None:
        self.client.close()
        self.fleet.restart("coordinator")
        self.client = CoordinatorClient(self.fleet.endpoint, self.fleet.site_name, timeout_s=20.0, sender="bench",
                                        keyring=load_keyring(self.fleet.key_path))
        self.ensure_ready()


def process_cpu_s(pid: int) -> float:
    """User plus system CPU time (s) a running process has used so far (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CostMeter:
    """CPU of the world and the agents between ``__init__`` and ``report`` (neither is restarted by the trials)."""

    def __init__(self, fleet: HilFleet) -> None:
        self.fleet = fleet
        self.names = ["world"] + [name for name in fleet.processes if name.startswith("agent-")]
        self.pids = {name: fleet.processes[name].process.pid for name in self.names}
        self.cpu_s = {name: process_cpu_s(pid) for name, pid in self.pids.items()}
        self.began_s = time.monotonic()
        self.log_mark = PlantLog(fleet.plant_log_path).mark()

    def report(self) -> dict[str, Any]:
        wall_s = time.monotonic() - self.began_s
        used_s = {name: process_cpu_s(pid) - self.cpu_s[name] for name, pid in self.pids.items()}
        records = PlantLog(self.fleet.plant_log_path).since(self.log_mark)
        gaps_ms = np.diff(records.t_s) * 1e3 if len(records) > 1 else np.zeros(1)
        cycles = wall_s * self.fleet.cycle_hz
        return {"core share": {name: used / wall_s for name, used in used_s.items()},
                "world ms per plant step": used_s["world"] / max(len(records), 1) * 1e3,
                "agent ms per cycle": {name: used_s[name] / cycles * 1e3 for name in self.names[1:]},
                "plant step gap p50/p99/max ms": [float(np.percentile(gaps_ms, 50)),
                                                  float(np.percentile(gaps_ms, 99)), float(gaps_ms.max())]}


def agent_cycles(fleet: HilFleet) -> dict[str, dict[str, float]]:
    """Each agent's control-cycle timing since its start, from the last status line it printed."""
    cycles = {}
    for name, process in fleet.processes.items():
        if name.startswith("agent-"):
            lines = [line for line in process.log_path.read_text().splitlines() if line.startswith('{"truck"')]
            if lines:
                cycle = json.loads(lines[-1])["cycle"]
                cycles[name] = {"cycles": cycle["cycles"], "missed": cycle["missed"],
                                "worst_stall_ms": cycle["worst_stall_s"] * 1e3}
    return cycles


def _stats_ms(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    array = np.array(values) * 1e3
    return {"n": len(values), "p50_ms": float(np.percentile(array, 50)), "p99_ms": float(np.percentile(array, 99)),
            "max_ms": float(array.max())}


def _pooled_deviation(trials: list[Trial]) -> dict[str, Any]:
    """RMS and p99 over every plant step of the trials, the worst trial's p99, the max and the stalls
    behind the worst trial (its longest plant-step gap and cable freeze); NaN for no trials."""
    if not trials:
        return {"rms_mm": math.nan, "p99_mm": math.nan, "trials": 0}
    every_m = np.concatenate([t.deviation_m for t in trials])
    worst = max(trials, key=lambda t: t.deviation.p99_m)
    return {"rms_mm": float(np.sqrt(np.mean(every_m**2)) * 1e3), "p99_mm": float(np.percentile(every_m, 99) * 1e3),
            "worst trial p99_mm": worst.deviation.p99_m * 1e3, "max_mm": float(every_m.max() * 1e3),
            "worst trial": f"{worst.kind}: plant gap {worst.worst_plant_gap_s * 1e3:.1f} ms, "
                           f"cable freeze {worst.worst_freeze_s * 1e3:.1f} ms",
            "trials": len(trials), "samples": len(every_m)}


def format_report(report: dict[str, Any]) -> str:
    """The benchmark's table."""
    lines = [f"fleet HIL: 3 trucks, control cycle {report['cycle_hz']:g} Hz, {report['plant']} plant "
             f"{report['plant_hz']:g} Hz, {report['wall_s']:.0f} s", "",
             f"{'phase':<28}{'n':>3}{'RMS mm':>9}{'p99 mm':>9}{'max mm':>9}{'latency ms p50/max':>22}"
             f"{'plant gap ms':>14}{'freeze ms':>11}{'pair N low/peak':>17}{'residual mm':>13}  state"]
    for trial in report["trials"]:
        latency = "-" if trial["latency_ms"] is None else f"{trial['latency_ms']:.1f}"
        tensions = f"{trial['lowest_tension_n']:.0f}/{trial['peak_tension_n']:.0f}"
        residual = "-" if trial["residual_motion_mm"] is None else f"{trial['residual_motion_mm']:.1f}"
        lines.append(f"{trial['kind'] + ' @' + format(trial['speed_mps'], 'g') + ' m/s':<28}{1:>3}"
                     f"{trial['rms_mm']:>9.2f}{trial['p99_mm']:>9.2f}{trial['max_mm']:>9.2f}{latency:>22}"
                     f"{trial['worst_plant_gap_ms']:>14.1f}{trial['worst_freeze_ms']:>11.1f}{tensions:>17}"
                     f"{residual:>13}  {trial['state']}")
    lines.append("")
    for name, value in report["summary"].items():
        lines.append(f"{name}: {json.dumps(value)}")
    return "\n".join(lines)


def run(seconds: float, cycle_hz: float, plant_hz: float, min_trials: int, clock_bound_ms: float,
        workdir: Path, agent_priority: int | None = None, coordinator_priority: int | None = None,
        plant: str = "quasi_static", rope_factors: tuple[float, float] = (1.0, 1.0),
        rope: str | None = None) -> dict[str, Any]:
    """Run the benchmark on a new fleet; every process ends before it returns. ``rope``: every cable's rope
    (None: ideal cables); ``rope_factors``: the dynamic plant's true EA and linear mass over the rope's."""
    began = time.monotonic()
    robot_file = EXAMPLES / "paper-triangle.toml"
    if rope is not None:  # the example's cables are ideal: the same robot with every cable of this rope
        data = robot_to_dict(load_robot(robot_file))
        data["cable"] = {"rope": rope}
        workdir.mkdir(parents=True, exist_ok=True)
        robot_file = save_robot(parse_robot(data, str(robot_file)), workdir / f"paper-triangle-{rope}.toml",
                                overwrite=True)
    fleet = HilFleet(robot_file, [EXAMPLES / f"truck-t{i}.toml" for i in (1, 2, 3)],
                     EXAMPLES / "site-paper.toml", workdir, START_M, CLOCK_OFFSETS_S, CLOCK_DRIFTS_PPM,
                     cycle_hz=cycle_hz, plant_hz=plant_hz, max_clock_uncertainty_ms=clock_bound_ms, max_speed_mps=1.0,
                     agent_realtime_priority=agent_priority, coordinator_realtime_priority=coordinator_priority,
                     plant=plant, rope_stiffness_factor=rope_factors[0], rope_mass_factor=rope_factors[1])
    with fleet:
        client = CoordinatorClient(fleet.endpoint, fleet.site_name, timeout_s=20.0, sender="bench",
                                      keyring=load_keyring(fleet.key_path))
        bench = FleetBench(fleet, client)
        try:
            bring_up(client, load_robot(fleet.robot_path), START_M, max_uncertainty_s=clock_bound_ms * 1e-3)
            up_s = time.monotonic() - began
            cost = CostMeter(fleet)
            for speed in (0.5, 1.0):
                for _ in range(2):
                    bench.trial("move", speed)
            references = reference_offsets_s(fleet)
            estimates = {t["name"]: (t["clock_offset_s"], t["clock_uncertainty_s"]) for t in status(client)["trucks"]}
            clock = {truck: {"error_ms": abs(estimates[truck][0] - ref) * 1e3, "reference_half_delay_ms": half * 1e3,
                             "claimed_uncertainty_ms": estimates[truck][1] * 1e3}
                     for truck, (ref, half) in references.items()}
            repeated = {"e-stop": (bench.estop, bench.latch_latency),
                        "drive fault": (bench.drive_fault, bench.fault_latency)}
            bench.trial("operator stop", 1.0, bench.operator_stop, bench.pull_in_latency)
            for kind, (event, latency) in repeated.items():
                bench.trial(kind, 1.0, event, latency, bench.reset)
            bench.trial("link cut", 1.0, bench.link_cut, bench.pull_in_latency, bench.restore_link)
            bench.trial("coordinator SIGKILL", 1.0, bench.kill_coordinator, None, bench.restart_coordinator)
            count = dict.fromkeys(repeated, 1)
            while (time.monotonic() - began < seconds - 15.0) or min(count.values()) < min_trials:
                kind = min(count, key=count.__getitem__)
                bench.trial(kind, 1.0, *repeated[kind], bench.reset)
                count[kind] += 1
            costs = cost.report()
        finally:
            bench.client.close()
    trials = bench.trials
    at_1 = [t for t in trials if t.speed_mps == 1.0]
    estops = [t.latency_s for t in trials if t.kind == "e-stop" and t.latency_s is not None]
    faults = [t.latency_s for t in trials if t.kind == "drive fault" and t.latency_s is not None]
    plan_trips = [t.plan_round_trip_s for t in trials]
    # The goal: moves and the stops the fleet makes together (operator stop, e-stop, coordinator
    # loss, link cut). A drive fault stops its own winch alone (its drive cannot follow): reported apart.
    deviation_1 = _pooled_deviation([t for t in at_1 if t.kind != "drive fault"])
    summary = {
        "plan latency (client round trip)": _stats_ms(plan_trips),
        "plan latency (service planning)": _stats_ms([t.plan_s for t in trials]),
        "deviation moves @0.5 m/s": _pooled_deviation([t for t in trials if t.kind == "move" and t.speed_mps == 0.5]),
        "deviation moves @1 m/s": _pooled_deviation([t for t in at_1 if t.kind == "move"]),
        "deviation @1 m/s incl. stops": deviation_1,
        "deviation @1 m/s drive faults": _pooled_deviation([t for t in at_1 if t.kind == "drive fault"]),
        "e-stop -> every winch decelerating": _stats_ms(estops),
        "drive fault -> every winch on the pulled-in ramp": _stats_ms(faults),
        "operator stop -> every winch on the pulled-in ramp": _stats_ms(
            [t.latency_s for t in trials if t.kind == "operator stop" and t.latency_s is not None]),
        "clock offset error": clock,
        "worst plant step gap ms": max(t.worst_plant_gap_s for t in trials) * 1e3,
        "worst cable freeze ms": max(t.worst_freeze_s for t in trials) * 1e3,
        "pair tension lowest/peak N": [min(t.tension_range_n[0] for t in trials),
                                       max(t.tension_range_n[1] for t in trials)],
        "cost": costs,
        "agent cycles since start": agent_cycles(bench.fleet),
        "goals": {
            "deviation RMS < 2 mm @1 m/s incl. stops": deviation_1["rms_mm"] < GOALS["deviation_rms_mm"],
            "deviation p99 < 5 mm @1 m/s incl. stops": deviation_1["p99_mm"] < GOALS["deviation_p99_mm"],
            "clock offset error < 1 ms": all(c["error_ms"] < GOALS["clock_error_ms"] for c in clock.values()),
            "e-stop p99 < 20 ms": bool(estops) and _stats_ms(estops)["p99_ms"] < GOALS["estop_p99_ms"],
        },
        "startup_s": up_s,
        "stall resets": bench.stall_resets,
        "notes": bench.notes,
    }
    return {"cycle_hz": cycle_hz, "plant_hz": plant_hz, "plant": plant, "rope_factors": list(rope_factors),
            "clock_bound_ms": clock_bound_ms,
            "agent_priority": agent_priority, "coordinator_priority": coordinator_priority,
            "wall_s": time.monotonic() - began, "trials": [t.as_dict() for t in trials], "summary": summary,
            "workdir": str(workdir)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_fleet", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=180.0, help="run time budget (default %(default)s s)")
    # The field's 250 Hz, the agents' cycles at real-time priority below the world's (as on a truck).
    parser.add_argument("--cycle-hz", type=float, default=250.0, help="agents' control cycle (default %(default)s)")
    parser.add_argument("--plant-hz", type=float, default=250.0, help="plant step rate (default %(default)s)")
    parser.add_argument("--agent-priority", type=int, default=20,
                        help="SCHED_FIFO priority of the agents' control cycles, 0 for none (default %(default)s)")
    parser.add_argument("--coordinator-priority", type=int, default=10,
                        help="SCHED_FIFO priority of the coordinator, 0 for none (default %(default)s)")
    parser.add_argument("--min-trials", type=int, default=3, help="e-stop and fault trials at least (default 3)")
    parser.add_argument("--clock-bound-ms", type=float, default=1.0,
                        help="the coordinator's clock bound to start a move (default the field's %(default)s ms)")
    parser.add_argument("--plant", choices=("quasi_static", "dynamic"), default="quasi_static",
                        help="the world's plant (default %(default)s; dynamic needs --rope)")
    parser.add_argument("--rope", choices=shipped_ropes(), default=None,
                        help="every cable's rope, in the coordinator's model and the plant (default: ideal cables; "
                             "dynamic: steel-6x19-6.4mm)")
    parser.add_argument("--rope-stiffness-factor", type=float, default=1.0,
                        help="the dynamic plant's true EA over the robot file's (default %(default)s)")
    parser.add_argument("--rope-mass-factor", type=float, default=1.0,
                        help="the dynamic plant's true linear mass over the robot file's (default %(default)s)")
    parser.add_argument("--workdir", type=Path, default=None, help="logs (default: a new temp folder)")
    args = parser.parse_args(argv)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="rdcr-bench-fleet-"))
    rope = args.rope or ("steel-6x19-6.4mm" if args.plant == "dynamic" else None)
    report = run(args.seconds, args.cycle_hz, args.plant_hz, args.min_trials, args.clock_bound_ms, workdir,
                 args.agent_priority or None, args.coordinator_priority or None, args.plant,
                 (args.rope_stiffness_factor, args.rope_mass_factor), rope)
    print(format_report(report))
    print(f"results: {write_results('fleet', [], extra=report)}")

if __name__ == "__main__":
    main()
