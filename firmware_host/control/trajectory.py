"""One winch's received trajectory: cubic Hermite interpolation of (time, length, rate) samples.

Chunks of samples (``protocol.TrajectoryChunk``: t0_s, step_s, lengths_m, rates_mps) arrive in order;
``sample(t_s)`` gives the free length and rate at any truck-clock time between the first and the last
received sample, and None outside (the control cycle then holds instead of running on stale data).
Between two samples (t_k, L_k, R_k) and (t_k+1, L_k+1, R_k+1), h = t_k+1 - t_k and x = (t - t_k) / h:

    L(t) = h00 L_k + h10 h R_k + h01 L_k+1 + h11 h R_k+1
    h00 = 2x^3 - 3x^2 + 1, h10 = x^3 - 2x^2 + x, h01 = -2x^3 + 3x^2, h11 = x^3 - x^2

and L'(t) its derivative: C1 (lengths and rates match every sample), error O(h^4) in length.
Successive chunks may have slightly different steps (the coordinator maps each to the truck's clock
with its latest drift estimate); a chunk must start after the previous one's last sample and within
``max_gap_steps`` steps of it. ``firmware_host.control.playback`` plays it within a movement authority (the
fleet's setpoint source). Pure Python, no coordinator imports.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

from firmware_host.control.setpoints import Setpoint
from firmware_host.errors import TruckError

DEFAULT_MAX_GAP_STEPS = 2.0


class TrajectoryError(TruckError, ValueError):
    """A chunk that does not continue the trajectory (overlap, gap, bad samples)."""


class HermiteTrajectory:
    """The samples of one winch's move received so far; ``sample(t_s) -> Setpoint | None``."""

    def __init__(self, move_id: str = "", max_gap_steps: float = DEFAULT_MAX_GAP_STEPS) -> None:
        self.move_id = move_id
        self.max_gap_steps = max_gap_steps
        self.final = False
        self.chunks = 0
        self._times: list[float] = []
        self._lengths: list[float] = []
        self._rates: list[float] = []

    @property
    def start_s(self) -> float | None:
        """Time of the first sample (None before any)."""
        return self._times[0] if self._times else None

    @property
    def end_s(self) -> float | None:
        """Time of the last received sample (None before any)."""
        return self._times[-1] if self._times else None

    def __len__(self) -> int:
        return len(self._times)

    def add(
        self, t0_s: float, step_s: float, lengths_m: Sequence[float], rates_mps: Sequence[float], final: bool = False
    ) -> None:
        """Append one chunk; TrajectoryError (the trajectory unchanged) if it does not continue the last one."""
        count = len(lengths_m)
        if self.final:
            raise TrajectoryError(f"move {self.move_id!r}: a chunk after the final one")
        if count == 0 or len(rates_mps) != count:
            raise TrajectoryError(f"chunk needs as many rates as lengths (>= 1), got {len(rates_mps)} and {count}")
        if not (math.isfinite(t0_s) and math.isfinite(step_s) and step_s > 0):
            raise TrajectoryError(f"chunk t0_s={t0_s} step_s={step_s}: need finite t0 and step > 0")
        if not all(math.isfinite(v) for v in (*lengths_m, *rates_mps)):
            raise TrajectoryError("chunk holds a non-finite length or rate")
        if self._times:
            gap_s = t0_s - self._times[-1]
            if gap_s <= 0:
                last_s = self._times[-1]
                raise TrajectoryError(f"chunk starts at {t0_s:.6f} s, not after the last sample {last_s:.6f} s")
            if gap_s > self.max_gap_steps * step_s:
                raise TrajectoryError(
                    f"chunk starts {gap_s * 1e3:.1f} ms after the last sample (more than {self.max_gap_steps:g} steps)"
                )
        self._times.extend(t0_s + k * step_s for k in range(count))
        self._lengths.extend(float(v) for v in lengths_m)
        self._rates.extend(float(v) for v in rates_mps)
        self.final = bool(final)
        self.chunks += 1

    def sample(self, t_s: float) -> Setpoint | None:
        """Length and rate at truck time ``t_s``, or None outside the received samples."""
        times = self._times
        if not times or not times[0] <= t_s <= times[-1]:
            return None
        k = bisect.bisect_right(times, t_s) - 1
        if k >= len(times) - 1:
            return Setpoint(self._lengths[-1], self._rates[-1])
        h = times[k + 1] - times[k]
        x = (t_s - times[k]) / h
        l0, l1 = self._lengths[k], self._lengths[k + 1]
        m0, m1 = self._rates[k] * h, self._rates[k + 1] * h
        x2, x3 = x * x, x * x * x
        length = (2 * x3 - 3 * x2 + 1) * l0 + (x3 - 2 * x2 + x) * m0 + (-2 * x3 + 3 * x2) * l1 + (x3 - x2) * m1
        slope = (6 * x2 - 6 * x) * l0 + (3 * x2 - 4 * x + 1) * m0 + (-6 * x2 + 6 * x) * l1 + (3 * x2 - 2 * x) * m1
        return Setpoint(length, slope / h)
