"""The deterministic stop ramp every truck applies when its movement authority lapses.

A truck plays its cable-space trajectory L(tau) at path time tau. Up to the authority time T_a,
tau = t (wall time in the truck's clock). Past it, tau advances ever more slowly and stops after the
ramp duration R: with u = (t - T_a) / R,

    tau'(t)  = 1 - 3u^2 + 2u^3          (1 -> 0, smooth: tau'' = 0 at both ends)
    tau(t)   = T_a + R (u - u^3 + u^4 / 2)
    tau''(t) = -6 u (1 - u) / R,        |tau''| <= 1.5 / R  (at u = 1/2)

so the trajectory is needed up to tau = T_a + R / 2. Every truck maps the same T_a and R the same way
on its own part of one trajectory, so the end-effector slows to rest *on its path*, with no message
exchanged. During the ramp a cable's rate is L'(tau) tau' (never above the planned rate) and its
acceleration L''(tau) tau'^2 + L'(tau) tau'': at most the planned acceleration plus |L'| 1.5 / R. The
end-effector's added deceleration is at most v 1.5 / R for path speed v, hence the ramp duration

    R = max(min_ramp_s, 1.5 v_peak / a_stop)

keeps that added deceleration within a_stop (``ramp_duration_s``).

A truck that hears a pull-in only after its instant T_a has passed, by d, cannot ramp from T_a; ramped
from its own "now" with R it would come to rest d (path time) further along than the others, off the
path. It *catches up* instead: it ramps from now with R - 2d (``catch_up_ramp_s``), which ends at the
same path time T_a + R/2 as every other truck, and its path time departs from theirs by at most 3d/16
on the way. d counts up to ``MAX_CATCH_UP_S``; the planner keeps every winch within its limits with the
shortest such ramp (``shortest_ramp_s``). Pure functions, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

RAMP_PEAK_SLOWDOWN = 1.5  # max |tau''| * R
RAMP_PATH_FRACTION = 0.5  # (tau at the end of the ramp - T_a) / R
MAX_CATCH_UP_S = 0.025  # how late a pull-in may be heard and still be caught up in full


def ramp_duration_s(peak_speed_mps: float, stop_decel_mps2: float, min_ramp_s: float = 0.1) -> float:
    """The ramp duration R that decelerates a path moving at ``peak_speed_mps`` within ``stop_decel_mps2``."""
    if not (math.isfinite(peak_speed_mps) and peak_speed_mps >= 0):
        raise ValueError(f"peak speed must be finite and >= 0, got {peak_speed_mps}")
    if not (math.isfinite(stop_decel_mps2) and stop_decel_mps2 > 0):
        raise ValueError(f"stop deceleration must be finite and > 0, got {stop_decel_mps2}")
    return max(min_ramp_s, RAMP_PEAK_SLOWDOWN * peak_speed_mps / stop_decel_mps2)


def shortest_ramp_s(ramp_s: float) -> float:
    """The shortest ramp a truck may run for a granted ramp ``ramp_s`` (one caught up ``MAX_CATCH_UP_S`` late)."""
    return ramp_s - 2.0 * MAX_CATCH_UP_S


def catch_up_ramp_s(ramp_s: float, late_s: float) -> float:
    """The ramp that, begun ``late_s`` after the authority time, ends where ``ramp_s`` begun on time does
    (``late_s`` counted up to ``MAX_CATCH_UP_S``, and never so far that the ramp would halve)."""
    return ramp_s - 2.0 * min(max(late_s, 0.0), MAX_CATCH_UP_S, ramp_s / 4.0)


def ramp_extent_s(ramp_s: float) -> float:
    """How far past the authority time (in path time) the ramp plays the trajectory: R / 2."""
    return RAMP_PATH_FRACTION * ramp_s


def latest_authority_s(last_sample_s: float, ramp_s: float) -> float:
    """The latest authority time that a trajectory streamed up to ``last_sample_s`` can cover, ramp included."""
    return last_sample_s - ramp_extent_s(ramp_s)


def path_time(t_s: float | np.ndarray, authority_s: float, ramp_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Path time tau and its rate tau' at wall time(s) ``t_s`` for authority time T_a and ramp R.

    tau = t and tau' = 1 up to T_a; the ramp after it; tau = T_a + R/2 and tau' = 0 once it is over.
    Scalars in, 0-d arrays out (use ``float()``).
    """
    if not ramp_s > 0:
        raise ValueError(f"ramp duration must be > 0, got {ramp_s}")
    t = np.asarray(t_s, dtype=float)
    u = np.clip((t - authority_s) / ramp_s, 0.0, 1.0)
    ramped = authority_s + ramp_s * (u - u**3 + u**4 / 2)
    tau = np.where(t <= authority_s, t, ramped)
    rate = np.where(t <= authority_s, 1.0, 1.0 - 3 * u**2 + 2 * u**3)
    return tau, rate


def path_time_acceleration(t_s: float | np.ndarray, authority_s: float, ramp_s: float) -> np.ndarray:
    """tau'' at wall time(s) ``t_s`` (0 outside the ramp)."""
    t = np.asarray(t_s, dtype=float)
    u = (t - authority_s) / ramp_s
    inside = (u > 0) & (u < 1)
    return np.where(inside, -6.0 * u * (1.0 - u) / ramp_s, 0.0)
