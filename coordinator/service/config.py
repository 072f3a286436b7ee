"""The coordinator service's tunables (``ServiceConfig``) and where it keeps its state."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from coordinator.errors import InputError
from coordinator.motion.path_runner import MotionConfig
from coordinator.motion.planner import PlannerConfig
from coordinator.service.estimator import EstimatorConfig
from coordinator.service.fleet_link import FleetConfig
from coordinator.service.tether import TetherConfig


@dataclass(frozen=True)
class ServiceConfig:
    """Everything tunable of the coordinator service (SI units, coordinator clock)."""

    max_clock_uncertainty_s: float = 1e-3  # to start a move
    # While a move runs its chunks are already mapped; a worse estimate only skews where each truck's ramp
    # starts (path speed x the error), so a running move stops only beyond this many times the bound.
    running_uncertainty_factor: float = 5.0
    max_start_speed_mps: float = 0.02  # a move starts only from (near) rest
    supervise_period_s: float = 0.02
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    fleet: FleetConfig = field(default_factory=FleetConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    tether: TetherConfig = field(default_factory=TetherConfig)

    def __post_init__(self) -> None:
        if not (0 < self.max_clock_uncertainty_s < 1.0 and self.running_uncertainty_factor >= 1):  # NaN fails too
            raise InputError(f"clock uncertainty bound {self.max_clock_uncertainty_s * 1e3} ms must be within "
                             f"0..1000 ms, and its running factor {self.running_uncertainty_factor} >= 1")


def default_state_dir() -> Path:
    """systemd's StateDirectory (``$STATE_DIRECTORY``) when run as a unit, else ``$XDG_STATE_HOME/rdcr``."""
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "rdcr"
