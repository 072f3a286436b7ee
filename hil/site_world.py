"""The HIL world of a whole site: every truck's emulated drives plus the plant that couples them.

``SiteWorld(robot, truck_configs)`` powers on each truck's drives (``hil.world.World``) with the shaft at
the length that holds the platform at ``start_position_m``, then runs the plant at ``plant_hz``: it reads
every drive's shaft position, converts it to the pair's free cable length (the drum's physical truth,
``firmware_host.can.winch.CableModel``), settles the platform (``hil.physics.plant.CablePlant``) and feeds
each pair's tension back to its drive as load torque. The platform's true position is logged for
path-deviation measurement. A truck file whose winch has ``role = "tether"`` (the end-effector's tether)
gets the daughter robot's load model (``hil.physics.tether.TetherLoad``):
its tension loads the tether drive and the platform.

As a process (``python -m hil.site_world --robot R.toml --config T1.toml ...``) every truck's bus is its
own slcan pseudo-terminal; it prints ``{"buses": {...}}`` and answers JSON lines on stdin like
``hil.world`` plus ``{"query": "plant"}``; ``--plant-log FILE`` writes one JSON line per plant step. Like
``hil.world`` it runs SCHED_FIFO (``--realtime-priority``), the plant never stepping back to back.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from coordinator.model.robot import Robot, load_robot
from firmware_host.can.winch import CableModel
from firmware_host.config import TruckConfig, load_truck_config
from hil import world as single_world
from hil.hardware_process import add_realtime_argument, enter_world_process
from hil.json_lines import serve_requests
from hil.physics.plant import CablePlant, PlantState
from hil.physics.tether import DEFAULT_DAUGHTER_MASS_KG, TetherLoad

DEFAULT_PLANT_HZ = 250.0


class SiteWorld:
    """Drives of every truck of a robot and the plant between them."""

    def __init__(self, robot: Robot, configs: list[TruckConfig], transport: str = "slcan",
                 start_position_m: tuple[float, float, float] = (0.0, 0.0, 1.0),
                 plant_hz: float = DEFAULT_PLANT_HZ, plant_log: TextIO | None = None,
                 daughter_mass_kg: float = DEFAULT_DAUGHTER_MASS_KG) -> None:
        self.robot = robot
        self.plant = CablePlant(robot)
        self.world = single_world.World(transport)
        self.plant_period_s = 1.0 / plant_hz
        self._plant_log = plant_log
        by_truck = {config.truck_id: config for config in configs}
        missing = [pair.key for pair in robot.pairs if pair.truck not in by_truck
                   or pair.winch not in by_truck[pair.truck].winches]
        if missing:
            raise ValueError(f"no truck file for pair(s) {', '.join(missing)}")
        self.buses = {config.truck_id: self.world.add_truck(config) for config in configs}
        self._pairs = [(self.world.drive(pair.truck, pair.winch),
                        CableModel(by_truck[pair.truck].winches[pair.winch].drum)) for pair in robot.pairs]
        # Each shaft starts where its pair holds the platform at the start position.
        start_lengths = self.plant.lengths_for(np.asarray(start_position_m, dtype=float))
        for (drive, model), length_m in zip(self._pairs, start_lengths, strict=True):
            drive.motor_counts = model.counts(float(length_m))
        self._rated_nm = [int(drive.read(0x6076)) / 1000.0 for drive, _ in self._pairs]
        self.tethers = [TetherLoad(self.world.drive(config.truck_id, name), CableModel(winch.drum), daughter_mass_kg)
                        for config in configs for name, winch in config.winches.items() if winch.role == "tether"]
        self.plant.payload_n = sum(tether.apply(float(start_position_m[2])) for tether in self.tethers)
        self.state: PlantState = self.plant.settle(start_lengths)
        self._tether_reports = [tether.report() for tether in self.tethers]  # of the same step as ``state``
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="hil-plant", daemon=True)
        self._thread.start()

    def step(self) -> PlantState:
        """One plant step: settle on the pairs' free lengths now (each shaft part way along its drive's
        interpolation) and load every drive with its pair's tension."""
        wall_s, now_s = time.time(), time.monotonic()
        counts = [drive.shaft_counts(now_s) for drive, _ in self._pairs]
        lengths = np.array([model.length_m(c) for (_, model), c in zip(self._pairs, counts, strict=True)])
        self.plant.payload_n = sum(tether.apply(float(self.state.position_m[2])) for tether in self.tethers)
        state = self.plant.settle(lengths)
        for (drive, model), c, tension_n, rated_nm in zip(self._pairs, counts, state.pair_tension_n.tolist(),
                                                          self._rated_nm, strict=True):
            drive.set_load_torque(model.torque_nm(tension_n, c) / rated_nm * 1000.0)
        reports = [tether.report() for tether in self.tethers]
        with self._lock:
            self.state, self._tether_reports = state, reports
        if self._plant_log is not None:
            self._plant_log.write(json.dumps({"t_s": wall_s, "position_m": state.position_m.tolist(),
                                              "tension_n": state.pair_tension_n.tolist(),
                                              "lengths_m": lengths.tolist()}) + "\n")
        return state

    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            self.step()
            next_s += self.plant_period_s
            delay = next_s - time.monotonic()
            if delay <= 0:  # late (this step was the catch-up): a full period to the next, never back to back
                next_s, delay = time.monotonic() + self.plant_period_s, self.plant_period_s
            self._stop.wait(delay)

    def plant_report(self) -> dict[str, Any]:
        """The platform's true state, for tests and benchmarks."""
        with self._lock:
            state, tethers = self.state, self._tether_reports
        return {"position_m": state.position_m.tolist(), "pair_tension_n": state.pair_tension_n.tolist(),
                "slack": state.slack.tolist(), "tethers": tethers}

    def stop(self) -> None:
        """Stop the plant and power off every drive."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.world.stop()


def handle_request(site: SiteWorld, request: dict[str, Any]) -> dict[str, Any]:
    """``{"query": "plant"}`` answered here, drive queries and faults by ``hil.world.handle_request``."""
    if request.get("query") == "plant":
        return {"ok": True, "plant": site.plant_report()}
    return single_world.handle_request(site.world, request)


def main(argv: list[str] | None = None) -> None:
    """Run the site's world as its own process until stdin closes."""
    parser = argparse.ArgumentParser(prog="python -m hil.site_world", description="HIL world of a site")
    parser.add_argument("--robot", required=True, help="robot file (the pairs and the platform)")
    parser.add_argument("--config", action="append", required=True, help="truck file (repeatable)")
    parser.add_argument("--transport", default="slcan", choices=("slcan", "virtual"))
    parser.add_argument("--start", type=float, nargs=3, default=(0.0, 0.0, 1.0), metavar=("X", "Y", "Z"))
    parser.add_argument("--plant-hz", type=float, default=DEFAULT_PLANT_HZ)
    parser.add_argument("--plant-log", type=Path, default=None, help="JSON lines of the plant's true state")
    parser.add_argument("--daughter-mass-kg", type=float, default=DEFAULT_DAUGHTER_MASS_KG,
                        help="the daughter robot on a tether winch (default %(default)s kg)")
    add_realtime_argument(parser)
    args = parser.parse_args(argv)
    enter_world_process(args.realtime_priority)
    log_file = args.plant_log.open("w", buffering=1) if args.plant_log else None
    site = SiteWorld(load_robot(args.robot), [load_truck_config(path) for path in args.config], args.transport,
                     tuple(args.start), args.plant_hz, log_file, args.daughter_mass_kg)
    buses = {truck: {"interface": bus.interface, "channel": bus.channel} for truck, bus in site.buses.items()}
    print(json.dumps({"buses": buses}), flush=True)
    try:
        serve_requests(lambda request: handle_request(site, request))
    finally:
        site.stop()
        if log_file is not None:
            log_file.close()


if __name__ == "__main__":
    main()
