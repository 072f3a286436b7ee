"""Control-cycle timing of one truck agent with the emulated drive, in-process and over slcan.

For each transport and cycle rate: boot, enable and home one winch, follow a continuous sine trajectory
(1 m peak to peak, 4 s period, up to 0.79 m/s) for --duration seconds, and report the achieved rate, the p50/p99/max
period error (|measured period - nominal|), missed cycles, the worst stall, CAN frames per cycle and
the bus load they mean at 1 Mbit/s. virtual: agent and drive share one process (and its GIL); slcan:
the drive runs in the HIL world process behind a pseudo-terminal, as behind a USB-CAN adapter.
Goal: 250 Hz in-process with p99 period error < 1 ms and < 0.1 % missed cycles. With
--realtime-priority the whole benchmark (emulated drives and world process included) runs SCHED_FIFO;
without it only the slcan world process does (``hil.world``'s default, its drives stand for hardware).

    python -m benchmarks.bench_cycle [--duration S] [--rates 100 250 500] [--transports virtual slcan]
                                     [--realtime-priority N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import can

from benchmarks.common import write_results
from firmware_host.agent import TruckAgent
from firmware_host.config import load_truck_config
from firmware_host.control.setpoints import Setpoint
from firmware_host.runtime.scheduling import enter_realtime
from hil.world import World

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "truck-t1.toml"
BITRATE = 1_000_000


@dataclass
class Sine:
    """A never-ending trajectory start + A (1 - cos(w t)), starting at rest (a fleet-like setpoint source)."""

    start_m: float
    t0_s: float
    amplitude_m: float = 0.5
    period_s: float = 4.0
    needs_homing: bool = True

    def sample(self, t_s: float) -> Setpoint:
        w = 2 * math.pi / self.period_s
        phase = w * (t_s - self.t0_s)
        a = self.amplitude_m
        return Setpoint(self.start_m + a * (1.0 - math.cos(phase)), a * w * math.sin(phase))


class FrameCounter(can.Listener):
    """Counts received frames and their worst-case bit lengths (standard ids, with bit stuffing)."""

    def __init__(self) -> None:
        self.frames = 0
        self.bits = 0

    def count(self, msg: can.Message) -> None:
        self.frames += 1
        payload_bits = 34 + 8 * len(msg.data)  # stuffable part of a standard data frame
        self.bits += 47 + 8 * len(msg.data) + (payload_bits - 1) // 4

    def on_message_received(self, msg: can.Message) -> None:
        self.count(msg)


def _truck_file(folder: Path, cycle_hz: int, interface: str, channel: str, name: str,
                realtime_priority: int | None = None) -> Path:
    text = EXAMPLE.read_text()
    if realtime_priority is not None:
        text = f"realtime_priority = {realtime_priority}\n" + text
    replacements = {
        "cycle_hz = 250": f"cycle_hz = {cycle_hz}",
        'interface = "virtual"': f'interface = "{interface}"',
        'channel = "rdcr-t1"': f'channel = "{channel}"',
        'eds = "../hil/drives/rdcr_drive.eds"': f'eds = "{ROOT / "hil" / "drives" / "rdcr_drive.eds"}"',
        'state_dir = "state"': f'state_dir = "{folder / "state"}"',
        'blackbox_dir = "blackbox"\n': "",
    }
    for old, new in replacements.items():
        text = text.replace(old, new)
    path = folder / name
    path.write_text(text)
    return path


def _measure(agent: TruckAgent, duration_s: float) -> dict:
    executor = agent.executor("w1")
    executor.enable()
    executor.home()
    counter = FrameCounter()
    agent.network.notifier.add_listener(counter)
    agent.network.on_sent = counter.count
    executor.set_source(Sine(executor.status().length_m, agent.clock.now()))
    before = agent.loop.stats()
    time.sleep(duration_s)
    after = agent.loop.stats()
    agent.network.on_sent = None
    fault = executor.status().fault
    cycles = after.cycles - before.cycles
    missed = after.missed - before.missed
    return {
        "cycles": cycles, "missed": missed, "missed_pct": 100.0 * missed / max(cycles + missed, 1),
        "rate_hz": cycles / duration_s, "p50_error_ms": after.p50_error_s * 1e3,
        "p99_error_ms": after.p99_error_s * 1e3, "max_error_ms": after.max_error_s * 1e3,
        "worst_stall_ms": after.worst_stall_s * 1e3, "frames_per_cycle": counter.frames / max(cycles, 1),
        "bus_load_pct": 100.0 * counter.bits / duration_s / BITRATE,
        "fault": None if fault is None else f"{fault.guard}: {fault.reason}",
    }


def run_virtual(cycle_hz: int, duration_s: float, folder: Path, realtime_priority: int | None) -> dict:
    config = load_truck_config(_truck_file(folder, cycle_hz, "virtual", f"bench-{cycle_hz}", f"v{cycle_hz}.toml",
                                           realtime_priority))
    world = World("virtual")
    world.add_truck(config)
    agent = TruckAgent(config)
    try:
        agent.start()
        return _measure(agent, duration_s)
    finally:
        agent.close()
        world.stop()


def run_slcan(cycle_hz: int, duration_s: float, folder: Path, realtime_priority: int | None) -> dict:
    world_file = _truck_file(folder, cycle_hz, "slcan", "/dev/null", f"w{cycle_hz}.toml")
    world = subprocess.Popen([sys.executable, "-m", "hil.world", "--config", str(world_file)], cwd=ROOT,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        pty = json.loads(world.stdout.readline())["buses"]["t1"]["channel"]
        config = load_truck_config(_truck_file(folder, cycle_hz, "slcan", pty, f"s{cycle_hz}.toml",
                                               realtime_priority))
        agent = TruckAgent(config)
        try:
            agent.start()
            return _measure(agent, duration_s)
        finally:
            agent.close()
    finally:
        world.stdin.close()
        try:
            world.wait(timeout=5)
        except subprocess.TimeoutExpired:
            world.kill()
            world.wait()


def format_rows(rows: list[dict]) -> str:
    header = ["transport", "Hz", "rate", "p50 ms", "p99 ms", "max ms", "missed", "missed %", "stall ms",
              "frames/cyc", "bus load %", "fault"]
    lines = [[r["transport"], str(r["cycle_hz"]), f"{r['rate_hz']:.1f}", f"{r['p50_error_ms']:.3f}",
              f"{r['p99_error_ms']:.3f}", f"{r['max_error_ms']:.2f}", str(r["missed"]), f"{r['missed_pct']:.3f}",
              f"{r['worst_stall_ms']:.2f}", f"{r['frames_per_cycle']:.2f}", f"{r['bus_load_pct']:.1f}",
              r["fault"] or "-"] for r in rows]
    widths = [max(len(c) for c in column) for column in zip(header, *lines, strict=True)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True))
                     for line in [header, ["-" * w for w in widths], *lines])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per cell (the issue asks 60)")
    parser.add_argument("--rates", type=int, nargs="+", default=[100, 250, 500])
    parser.add_argument("--transports", nargs="+", default=["virtual", "slcan"], choices=["virtual", "slcan"])
    parser.add_argument("--realtime-priority", type=int, default=None,
                        help="SCHED_FIFO priority of the control thread (the truck file's realtime_priority)")
    args = parser.parse_args()
    if args.realtime_priority is not None:  # emulated drives too: a real drive is its own hardware
        enter_realtime(args.realtime_priority)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for transport in args.transports:
            for cycle_hz in args.rates:
                run = run_virtual if transport == "virtual" else run_slcan
                result = run(cycle_hz, args.duration, Path(tmp), args.realtime_priority)
                row = {"transport": transport, "cycle_hz": cycle_hz, **result}
                rows.append(row)
                print(format_rows([row]).splitlines()[-1], flush=True)
    print()
    print(format_rows(rows))
    goal = next((r for r in rows if r["transport"] == "virtual" and r["cycle_hz"] == 250), None)
    if goal is not None:
        met = goal["p99_error_ms"] < 1.0 and goal["missed_pct"] < 0.1
        print(f"\ngoal (virtual, 250 Hz: p99 < 1 ms, missed < 0.1 %): {'met' if met else 'NOT met'}")
    load = os.getloadavg()[0]
    print(f"machine load average at the end: {load:.1f} on {os.cpu_count()} CPUs; "
          f"real-time priority: {args.realtime_priority or 'none'}")
    path = write_results("cycle", [], extra={"duration_s": args.duration, "realtime_priority": args.realtime_priority,
                                             "load_average": load, "cells": rows})
    print(f"results: {path}")


if __name__ == "__main__":
    main()
