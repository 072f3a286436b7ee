"""The daughter robot on the end-effector's tether: the HIL's load model of the tether winch.

A daughter robot of ``mass_kg`` hangs from the platform's control point on the tether's free length. While
that length is shorter than the platform's height above the ground (``ground_z_m``), the daughter hangs
and the tether carries its weight; once the paid-out tether reaches the ground the daughter rests on the
rubble and the tether keeps only the winch's slack take-up tension. ``TetherLoad.apply(platform_z_m)``
loads the tether drive with that tension (as load torque, through the drum's physical truth) and returns
it: the site world adds it to the platform's weight in the plant, so the pairs carry the hanging daughter.
"""

from __future__ import annotations

from dataclasses import dataclass

from coordinator.model.robot import GRAVITY_MPS2
from firmware_host.can.winch import CableModel
from hil.drives.drive import EmulatedDrive

DEFAULT_DAUGHTER_MASS_KG = 15.0
DEFAULT_SLACK_TENSION_N = 5.0  # the winch's constant-tension take-up on a slack tether


@dataclass
class TetherLoad:
    """One tether drive and the daughter robot on it."""

    drive: EmulatedDrive
    model: CableModel
    mass_kg: float = DEFAULT_DAUGHTER_MASS_KG
    ground_z_m: float = 0.0
    slack_tension_n: float = DEFAULT_SLACK_TENSION_N
    hanging: bool = True
    tension_n: float = 0.0

    def __post_init__(self) -> None:
        self._rated_nm = int(self.drive.read(0x6076)) / 1000.0

    def length_m(self) -> float:
        """The tether's free length from the drive's shaft position."""
        return self.model.length_m(self.drive.motor_counts)

    def apply(self, platform_z_m: float) -> float:
        """Load the drive for the platform at height ``platform_z_m``; the tether's tension (N) on the platform."""
        counts = self.drive.motor_counts
        self.hanging = self.model.length_m(counts) < platform_z_m - self.ground_z_m
        self.tension_n = self.mass_kg * GRAVITY_MPS2 if self.hanging else self.slack_tension_n
        self.drive.set_load_torque(self.model.torque_nm(self.tension_n, counts) / self._rated_nm * 1000.0)
        return self.tension_n

    def report(self) -> dict[str, float | bool]:
        """The tether's true state, for tests."""
        return {"length_m": self.length_m(), "tension_n": self.tension_n, "hanging": self.hanging,
                "mass_kg": self.mass_kg}
