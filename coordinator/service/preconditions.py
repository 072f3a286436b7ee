"""What forbids a move, a jog or a manual command now: every problem named, for the refusal and the status."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from coordinator.errors import Refusal
from coordinator.model.robot import Robot
from coordinator.motion.path_runner import JogLeases, MoveRunner
from coordinator.service.config import ServiceConfig
from coordinator.service.estimator import Estimator
from coordinator.service.fleet_link import FleetLink
from coordinator.service.tether import TetherControl
from firmware_host import wire as p
from firmware_host.runtime.estop_latch import EStopLatch


@dataclass
class Preconditions:
    """The coordinator's checks of the fleet, the estimate and its own state; ``model()`` gives the running
    robot model and its hash (an installed calibration replaces them)."""

    model: Callable[[], tuple[Robot, str]]
    fleet: FleetLink
    estimator: Estimator
    estop: EStopLatch
    runner: MoveRunner
    jogs: JogLeases
    tether: TetherControl
    config: ServiceConfig

    @property
    def robot(self) -> Robot:
        """The running robot model."""
        return self.model()[0]

    @property
    def robot_hash(self) -> str:
        """The running model's hash, which every truck must confirm."""
        return self.model()[1]

    def faults(self, views: dict[str, Any]) -> list[str]:
        """Active faults of the robot's trucks: reported faults, winch faults in telemetry, snagged pairs."""
        faults = [f"fault {record.describe()}" for truck in dict.fromkeys(pair.truck for pair in self.robot.pairs)
                  for record in views[truck].faults]
        for pair in self.robot.pairs:
            view = views[pair.truck]
            winch = view.winch(pair.winch)
            reported = any(record.winch == pair.winch for record in view.faults)
            if view.present and winch is not None and winch.fault and not reported:
                faults.append(f"pair {pair.key}: fault {winch.fault}")
        state = self.estimator.latest()
        if state is not None:
            faults.extend(state.snags)
        return faults

    def fleet_problems(self, *, running: bool = False) -> list[str]:
        """Why a move could not start (or, ``running``, go on) now; empty when every truck is ready."""
        bound_s = self.config.max_clock_uncertainty_s * (self.config.running_uncertainty_factor if running else 1.0)
        problems = []
        views = {view.name: view for view in self.fleet.views()}
        for truck in dict.fromkeys(pair.truck for pair in self.robot.pairs):
            view = views[truck]
            if not view.present:
                problems.append(f"truck {truck} not present: {view.absent_reason}")
                continue
            if view.presence is None:
                problems.append(f"truck {truck}: no Presence heartbeat yet (its winch limits are unknown)")
            elif view.presence.robot_hash != self.robot_hash:
                problems.append(f"truck {truck} has not confirmed robot model {self.robot_hash[:12]} (it reports "
                                f"{view.presence.robot_hash[:12] or 'none'}; a truck that never does may hold "
                                "another site key)")
            if view.clock_uncertainty_s is None:
                problems.append(f"truck {truck}: clock not synchronised yet")
            elif view.clock_uncertainty_s > bound_s:
                problems.append(f"truck {truck}: clock uncertainty {view.clock_uncertainty_s * 1e3:.2f} ms exceeds "
                                f"{bound_s * 1e3:.2f} ms")
            if view.telemetry_age_s is None:
                problems.append(f"truck {truck}: no telemetry yet")
            elif view.telemetry_age_s > self.config.fleet.telemetry_max_age_s:
                problems.append(f"truck {truck}: telemetry {view.telemetry_age_s:.2f} s old "
                                f"(limit {self.config.fleet.telemetry_max_age_s} s)")
        for pair in self.robot.pairs:
            view = views[pair.truck]
            if view.present and view.telemetry is not None and view.winch(pair.winch) is None:
                problems.append(f"pair {pair.key}: truck {pair.truck} reports no winch {pair.winch}")
        return problems + self.faults(views)

    def move_problems(self) -> list[str]:
        """Everything that forbids starting a move now."""
        problems = []
        if self.estop.latched:
            problems.append(f"e-stop latched ({self.estop.reason or 'no reason given'}); reset first")
        move = self.runner.active()
        if move is not None:
            problems.append(f"move {move.move_id} is still {move.state}; stop it first")
        problems.extend(f"jog of {jog['pair']} running" for jog in self.jogs.active())
        problems.extend(self.tether.move_problems())
        problems.extend(self.fleet_problems())
        views = {view.name: view for view in self.fleet.views()}
        for pair in self.robot.pairs:
            winch = views[pair.truck].winch(pair.winch)
            if views[pair.truck].present and winch is not None and not winch.homed:
                problems.append(f"pair {pair.key}: winch not homed")
            elif views[pair.truck].present and winch is not None and winch.mode != p.RUNNING_MODE:
                # E.g. "releasing brake" while it re-enables after a reset: its trajectories would be refused.
                problems.append(f"pair {pair.key}: winch not running ({winch.mode}, drive {winch.drive_state})")
        if self.estimator.latest() is None:
            problems.append(f"no position estimate: {self.estimator.error}")
        return problems

    def manual(self, truck: str, what: str) -> None:
        """Refusal naming every problem that forbids a manual command (jog, home, tether) on ``truck`` now."""
        problems = []
        if self.estop.latched:
            problems.append(f"e-stop latched ({self.estop.reason}); reset first")
        if (move := self.runner.active()) is not None:
            problems.append(f"move {move.move_id} is {move.state}")
        view = self.fleet.view(truck)
        if not view.present:
            problems.append(f"truck {truck} not present: {view.absent_reason}")
        elif view.clock_uncertainty_s is None:
            problems.append(f"truck {truck}: clock not synchronised yet")
        if problems:
            raise Refusal(f"{what} refused: " + "; ".join(problems))
