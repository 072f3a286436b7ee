"""Drum model: encoder counts <-> free cable length, count rates <-> cable speed, motor torque <-> tension.

Counts measure wound drum turns: counts = direction * gear_ratio * counts_per_rev * turns, counts 0
meaning the whole cable is paid out. With a layer build-up h and N turns per layer, the effective
radius after n wound turns is r(n) = r0 + h * n / N and the wound length is 2*pi*(r0*n + h*n^2/(2N)).
Paid-out length = cable_length - wound length; free length = paid-out length - routing offset.
One motor reels both cables of a pair, so the torque gives the pair's summed tension.
"""

from __future__ import annotations

import math

from firmware_host.config import DrumConfig


class CableModel:
    """Conversions between the drive's units (counts, counts/s, torque) and cable SI units."""

    def __init__(self, drum: DrumConfig) -> None:
        self.drum = drum
        self._counts_per_turn = drum.direction * drum.gear_ratio * drum.counts_per_rev
        self._growth_m = drum.layer_buildup_m / drum.turns_per_layer  # radius increase per turn

    def _turns(self, free_length_m: float) -> float:
        wound_m = self.drum.cable_length_m - free_length_m - self.drum.routing_offset_m
        r0, g = self.drum.radius_m, self._growth_m
        if g == 0.0:
            return wound_m / (2.0 * math.pi * r0)
        # g/2 * n^2 + r0 * n - wound/(2 pi) = 0, the non-negative root
        c = wound_m / (2.0 * math.pi)
        return (-r0 + math.sqrt(max(r0 * r0 + 2.0 * g * c, 0.0))) / g

    def radius_m(self, counts: float) -> float:
        """Effective drum radius at this position."""
        return self.drum.radius_m + self._growth_m * max(counts / self._counts_per_turn, 0.0)

    def counts(self, free_length_m: float) -> float:
        """Encoder counts at which the free cable length is ``free_length_m``."""
        return self._turns(free_length_m) * self._counts_per_turn

    def length_m(self, counts: float) -> float:
        """Free cable length at encoder position ``counts``."""
        n = counts / self._counts_per_turn
        wound_m = 2.0 * math.pi * (self.drum.radius_m * n + self._growth_m * n * n / 2.0)
        return self.drum.cable_length_m - wound_m - self.drum.routing_offset_m

    def counts_per_s(self, rate_mps: float, counts: float) -> float:
        """Count rate for a free-length rate (positive = paying out) at this position."""
        return -rate_mps / (2.0 * math.pi * self.radius_m(counts)) * self._counts_per_turn

    def rate_mps(self, counts_per_s: float, counts: float) -> float:
        """Free-length rate (positive = paying out) for a count rate at this position."""
        return -counts_per_s / self._counts_per_turn * 2.0 * math.pi * self.radius_m(counts)

    def metres_to_counts(self, distance_m: float, counts: float) -> float:
        """Count span of a small length span (sign ignored) at this position."""
        return abs(self.counts_per_s(distance_m, counts))

    def tension_n(self, torque_nm: float, counts: float) -> float:
        """Summed pair tension held by a motor torque (positive torque reels in for direction +1)."""
        return self.drum.direction * torque_nm * self.drum.gear_ratio / self.radius_m(counts)

    def torque_nm(self, tension_n: float, counts: float) -> float:
        """Motor torque that holds a summed pair tension (inverse of ``tension_n``)."""
        return self.drum.direction * tension_n * self.radius_m(counts) / self.drum.gear_ratio
