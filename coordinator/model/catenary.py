"""The cables as elastic catenaries: the unstrained length that holds the platform at a pose, and the sag.

A real cable stretches under its tension and sags under its own weight, so the drum's length (the
cable's unstrained length, which is what the drum model counts) is not the straight distance of
``inverse_kinematics``. Each cable is an elastic catenary (Irvine, *Cable Structures*, 1981, eq. 2.26):
with s the unstrained arc length from the attachment A (s = 0) up to the pulley B (s = L0), w the
weight per unstrained metre, EA the axial stiffness, H the horizontal and V the vertical component of
the tension at A (the force the cable pulls A with),

    x(s) = H s / EA + H / w (asinh((V + w s) / H) - asinh(V / H))
    z(s) = (V s + w s^2 / 2) / EA + H / w (sqrt(1 + ((V + w s) / H)^2) - sqrt(1 + (V / H)^2)).

For a pose P the unknowns are the n pairs' drum lengths and the platform's rotation R (3): each REAL cable
(two per pair) is such a catenary between its own pulley exit B_ij and its own attachment P + R a_ij, with
its pair's unstrained length; its (H, V) close it there (x(L0) = horizontal span, z(L0) = height of B over A,
Newton per cable). The unknowns solve the platform's force and moment balance about P (6 equations: the
cables' pulls at the attachments, gravity at the rotated centre of mass) by Newton with the analytic
Jacobian (the closure's implicit derivative), backtracking where a step would not lower the residual.
Four pairs have one length more than equations: the pair tensions' component in the null space of the
pairs' straight force balance is kept at the statics distribution's (``statics.cable_tensions``), as the
distribution's least change keeps it. Both cables of a pair share one drum length but carry different
tensions near the workspace's edge (the moment balance), so they stretch and sag differently and the
platform tilts: ``rotation_rad`` is that tilt, which one drum per pair cannot remove; P is where asked.
This is the coordinator's static model with the robot file's nominal rope; the HIL's plant is a separate,
dynamic model with the true rope.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coordinator.errors import Refusal
from coordinator.model.kinematics import forward_kinematics, inverse_kinematics, jacobian
from coordinator.model.robot import Robot
from coordinator.model.rope import Rope
from coordinator.model.statics import cable_tensions

_EQUILIBRIUM_ITERATIONS = 30
_STEP_TOLERANCE = 1e-9  # metres of length, radians of rotation: the Newton step that ends the iteration
_SOLVED_STEP = 1e-6  # a pose whose last Newton step is larger than this (m, rad) is not solved
_TINY_STEP = 1e-7  # a step this small is taken without backtracking: the residual's float noise may not fall
_MAX_STEP = 0.2  # a Newton step is cut back to this change of a length (m) or of the rotation (rad)
_BACKTRACKS = 12  # halvings of a Newton step that would not lower the residual
_CLOSURE_ITERATIONS = 30
_CLOSURE_TOLERANCE_M = 1e-10
_FK_ITERATIONS = 20
_FK_TOLERANCE_M = 1e-9
_SAG_SAMPLES = 33
_MIN_GUESS_TENSION_N = 1.0  # a starting guess's least cable tension (the statics may give none)


class CableModelError(Refusal):
    """The cable model has no solution at a pose (a cable would have to push, or the solve diverged)."""


@dataclass(frozen=True)
class CableState:
    """Every pair's cables at each pose (N poses, n pairs). Both cables of a pair share the drum's length but
    not their tension or sag: the per-pair figures are the pair's worst cable where a limit is checked."""

    unstrained_length_m: np.ndarray  # (N, n) the drum's length: what holds the platform at the pose
    chord_m: np.ndarray  # (N, n) the straight distance (inverse kinematics)
    sag_m: np.ndarray  # (N, n) the larger of the pair's two cables' largest distance from its chord
    tension_at_platform_n: np.ndarray  # (N, n) the mean of the pair's two cables' tension at their attachments
    tension_at_pulley_n: np.ndarray  # (N, n) the greater of the pair's two cables' at their pulleys (the highest)
    lowest_tension_n: np.ndarray  # (N, n) the least anywhere along either of the pair's cables
    solved: np.ndarray  # (N,) False where a cable would have to push or hang slack (then lengths are chords)
    pair_tension_at_pulley_n: np.ndarray  # (N, n) the sum of the pair's two cables at their pulleys (the winch's)
    rotation_rad: np.ndarray  # (N, 3) the platform's rotation vector (world frame) at which it hangs at rest

    @property
    def sag_ratio(self) -> np.ndarray:
        """(N, n) sag over chord."""
        return self.sag_m / self.chord_m


def _closure(h_n: np.ndarray, v_n: np.ndarray, length_m: np.ndarray, w: float, ea: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, z) at s = L0 and the Jacobian d(x, z)/d(H, V, L0) (..., 2, 3) of the elastic catenary."""
    qa, qb = v_n / h_n, (v_n + w * length_m) / h_n
    ra, rb = np.sqrt(1.0 + qa * qa), np.sqrt(1.0 + qb * qb)
    asinh_difference = np.arcsinh(qb) - np.arcsinh(qa)
    x = h_n * length_m / ea + h_n / w * asinh_difference
    z = (v_n * length_m + 0.5 * w * length_m**2) / ea + h_n / w * (rb - ra)
    jac = np.empty((*x.shape, 2, 3))
    jac[..., 0, 0] = length_m / ea + (asinh_difference + qa / ra - qb / rb) / w
    jac[..., 0, 1] = jac[..., 1, 0] = (1.0 / rb - 1.0 / ra) / w  # the closure derives from a potential
    jac[..., 0, 2] = h_n / ea + 1.0 / rb
    jac[..., 1, 1] = length_m / ea + (qb / rb - qa / ra) / w
    jac[..., 1, 2] = (v_n + w * length_m) / ea + qb / rb
    return x, z, jac


def _solve_closure(h_n: np.ndarray, v_n: np.ndarray, length_m: np.ndarray, span_m: np.ndarray,
                   height_m: np.ndarray, rope: Rope) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(H, V) of the catenary of unstrained length L0 through (span, height), by Newton from a guess; where it
    closed (a cable with almost no tension hangs in a deep loop the solve may not reach); and the closure's
    Jacobian d(x, z)/d(H, V, L0) there."""
    w, ea = rope.weight_n_per_m, rope.axial_stiffness_n
    residual = np.full((*span_m.shape, 2), np.inf)
    for _ in range(_CLOSURE_ITERATIONS):
        x, z, jac = _closure(h_n, v_n, length_m, w, ea)
        residual = np.stack([x - span_m, z - height_m], axis=-1)
        if np.max(np.abs(np.nan_to_num(residual, nan=0.0))) < _CLOSURE_TOLERANCE_M:
            break
        step = np.linalg.solve(jac[..., :2], np.nan_to_num(residual)[..., None])[..., 0]
        h_n = np.maximum(h_n - step[..., 0], 0.5 * h_n)  # H stays positive: a cable only pulls
        v_n = v_n - step[..., 1]
    closed = np.all(np.abs(residual) < 1e-6, axis=-1)
    return h_n, v_n, closed, jac


def _sag_m(h_n: np.ndarray, v_n: np.ndarray, length_m: np.ndarray, span_m: np.ndarray, height_m: np.ndarray,
           rope: Rope) -> np.ndarray:
    """Largest distance of the catenary from its chord, sampled along the cable."""
    w, ea = rope.weight_n_per_m, rope.axial_stiffness_n
    s = length_m[..., None] * np.linspace(0.0, 1.0, _SAG_SAMPLES)
    h, v = h_n[..., None], v_n[..., None]
    qa, q = v / h, (v + w * s) / h
    x = h * s / ea + h / w * (np.arcsinh(q) - np.arcsinh(qa))
    z = (v * s + 0.5 * w * s * s) / ea + h / w * (np.sqrt(1.0 + q * q) - np.sqrt(1.0 + qa * qa))
    chord = np.sqrt(span_m**2 + height_m**2)[..., None]
    return np.max(np.abs(x * height_m[..., None] - z * span_m[..., None]) / chord, axis=-1)


def _skew(vector: np.ndarray) -> np.ndarray:
    """(..., 3, 3) the cross-product matrix: skew(a) @ b = a x b."""
    matrix = np.zeros((*vector.shape, 3))
    matrix[..., 0, 1], matrix[..., 0, 2] = -vector[..., 2], vector[..., 1]
    matrix[..., 1, 0], matrix[..., 1, 2] = vector[..., 2], -vector[..., 0]
    matrix[..., 2, 0], matrix[..., 2, 1] = -vector[..., 1], vector[..., 0]
    return matrix


def _rotation_matrix(rotation_rad: np.ndarray) -> np.ndarray:
    """(N, 3, 3) Rodrigues' rotation of each rotation vector (N, 3)."""
    angle_rad = np.linalg.norm(rotation_rad, axis=1)[:, None, None]
    k = _skew(rotation_rad)
    small = angle_rad < 1e-8
    safe = np.where(small, 1.0, angle_rad)
    sine = np.where(small, 1.0, np.sin(safe) / safe)
    versine = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + sine * k + versine * (k @ k)


def _rotation_vector_rad(rotation: np.ndarray) -> np.ndarray:
    """(N, 3) the rotation vector of each rotation matrix (N, 3, 3) turning less than a quarter turn."""
    half_skew = (rotation - rotation.transpose(0, 2, 1)) / 2.0
    vector = np.stack([half_skew[:, 2, 1], half_skew[:, 0, 2], half_skew[:, 1, 0]], axis=1)
    sine = np.linalg.norm(vector, axis=1, keepdims=True)
    scale = np.where(sine < 1e-12, 1.0, np.arcsin(np.minimum(sine, 1.0)) / np.maximum(sine, 1e-300))
    return vector * scale


@dataclass(frozen=True)
class _Balance:
    """The platform's balance at given lengths and rotation, each real cable's catenary (N, n, 2) closed."""

    residual: np.ndarray  # (N, n + 3): force (N), moment about P (N m), then the 4-pair null-space rows (N)
    matrix: np.ndarray  # (N, n + 3, n + 3): the residual's derivative by the lengths and the rotation increment
    h_n: np.ndarray
    v_n: np.ndarray
    span_m: np.ndarray
    height_m: np.ndarray
    closed: np.ndarray  # (N, n, 2)


@dataclass(frozen=True)
class _Problem:
    """What a pose's balance needs besides the unknowns."""

    robot: Robot
    rope: Rope
    points_m: np.ndarray  # (N, 3)
    load_n: np.ndarray  # (N, 3) on the centre of mass: the weight, and -m a while it accelerates (d'Alembert)
    null: np.ndarray  # (N, n - 3, n): the null space of the pairs' straight force balance
    null_target_n: np.ndarray  # (N, n - 3): the statics distribution's pair tensions in it


def _geometry(problem: _Problem, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, n, 2, 3) levers R a from P and chords from each attachment to its pulley."""
    levers = np.einsum("kab,ijb->kija", rotation, problem.robot.attachments_m)
    return levers, problem.robot.pulleys_m[None] - problem.points_m[:, None, None, :] - levers


def _balance(problem: _Problem, length_m: np.ndarray, rotation: np.ndarray, h_n: np.ndarray, v_n: np.ndarray
             ) -> _Balance:
    """Close every cable at the lengths (N, n) and rotation (N, 3, 3) from the guess (H, V), and the
    platform's residual with its analytic Jacobian. The rotation increment d turns a lever r to r + d x r, so
    the chord B - P - r changes by skew(r) d; (H, V) follow the closure's implicit derivative."""
    robot, pairs = problem.robot, problem.robot.pair_count
    levers, chords = _geometry(problem, rotation)
    span, height = np.linalg.norm(chords[..., :2], axis=-1), chords[..., 2]
    horizontal = chords[..., :2] / np.maximum(span, 1e-12)[..., None]
    h_n, v_n, closed, jac = _solve_closure(h_n, v_n, np.repeat(length_m[..., None], 2, axis=2), span, height,
                                           problem.rope)
    gravity = problem.load_n  # (N, 3)
    force = np.concatenate([h_n[..., None] * horizontal, v_n[..., None]], axis=-1)  # (N, n, 2, 3) on P
    magnitude = np.linalg.norm(force, axis=-1)
    weight_lever = np.einsum("kab,b->ka", rotation, robot.platform.com_m)
    residual = np.concatenate([
        force.sum(axis=(1, 2)) + gravity,
        np.cross(levers, force).sum(axis=(1, 2)) + np.cross(weight_lever, gravity),
        np.einsum("kei,ki->ke", problem.null, magnitude.sum(axis=2)) - problem.null_target_n], axis=1)
    lever_skew = _skew(levers)  # (N, n, 2, 3, 3)
    inverse = np.linalg.inv(jac[..., :2])  # (N, n, 2, 2, 2) d(H, V)/d(span, height)
    chord_rate = np.concatenate([np.einsum("...a,...ab->...b", horizontal, lever_skew[..., :2, :])[..., None, :],
                                 lever_skew[..., 2:, :]], axis=-2)  # (N, n, 2, 2, 3) d(span, height)/d(d)
    hv_length = -np.einsum("...ab,...b->...a", inverse, jac[..., 2])  # (N, n, 2, 2)
    hv_rotation = inverse @ chord_rate  # (N, n, 2, 2, 3)
    across = np.eye(2) - horizontal[..., :, None] * horizontal[..., None, :]
    horizontal_rate = across @ lever_skew[..., :2, :] / np.maximum(span, 1e-12)[..., None, None]
    force_length = np.concatenate([horizontal * hv_length[..., :1], hv_length[..., 1:]], axis=-1)
    force_rotation = np.concatenate([horizontal[..., :, None] * hv_rotation[..., :1, :]
                                     + h_n[..., None, None] * horizontal_rate, hv_rotation[..., 1:, :]], axis=-2)
    unit = force / np.maximum(magnitude, 1e-12)[..., None]
    matrix = np.zeros((len(length_m), 3 + pairs, 3 + pairs))
    matrix[:, :3, :pairs] = force_length.sum(axis=2).transpose(0, 2, 1)
    matrix[:, 3:6, :pairs] = np.einsum("...ab,...b->...a", lever_skew, force_length).sum(axis=2).transpose(0, 2, 1)
    matrix[:, :3, pairs:] = force_rotation.sum(axis=(1, 2))
    matrix[:, 3:6, pairs:] = ((_skew(force) @ lever_skew + lever_skew @ force_rotation).sum(axis=(1, 2))
                              + _skew(gravity) @ _skew(weight_lever))
    matrix[:, 6:, :pairs] = problem.null * np.einsum("...a,...a->...", unit, force_length).sum(axis=2)[:, None, :]
    matrix[:, 6:, pairs:] = np.einsum("kei,kijb->keb", problem.null, np.einsum("...a,...ab->...b", unit,
                                                                                force_rotation))
    return _Balance(residual, matrix, h_n, v_n, span, height, closed)


def _equilibrium(robot: Robot, points: np.ndarray, rope: Rope, load_n: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, _Balance, np.ndarray]:
    """Newton on the pairs' lengths and the platform's rotation until the platform's forces and moments
    balance, each real cable a catenary closing between its pulley and its attachment (see the module):
    the lengths (N, n), the rotation (N, 3, 3), the balance there and where it was solved (N,)."""
    pairs, w, ea = robot.pair_count, rope.weight_n_per_m, rope.axial_stiffness_n
    statics = np.nan_to_num(cable_tensions(robot, points).tension_n)  # (N, n, 2)
    # 4 pairs: the pair tensions' component in the null space of their straight force balance stays the
    # statics distribution's (as the distribution's least change would keep it), one equation per extra pair.
    straight = robot.virtual_pulleys_m[None] - points[:, None, :]
    null = np.linalg.svd(straight.transpose(0, 2, 1))[2][:, 3:, :]
    problem = _Problem(robot, rope, points, load_n, null, np.einsum("kei,ki->ke", null, statics.sum(axis=2)))
    rotation = np.broadcast_to(np.eye(3), (len(points), 3, 3)).copy()
    chords = _geometry(problem, rotation)[1]
    chord, span = np.linalg.norm(chords, axis=-1), np.linalg.norm(chords[..., :2], axis=-1)
    # Start: half the statics' pair tension along each chord at mid-span (a pair's cables may differ too much
    # for one length: it would leave the slacker one in a deep loop), each pair's length the mean of its
    # cables' stretched and sagging ones (a shallow parabola has w_perp^2 l^3 / (24 T^2) of extra length).
    tension = np.maximum(statics.mean(axis=2, keepdims=True), _MIN_GUESS_TENSION_N)
    cable_length = chord * (1.0 - tension / ea) + (w * span / chord) ** 2 * chord**3 / (24.0 * tension**2)
    length = cable_length.mean(axis=2)
    h_n, v_n = tension * span / chord, tension * chords[..., 2] / chord - 0.5 * w * cable_length
    balance = _balance(problem, length, rotation, h_n, v_n)
    for iteration in range(_EQUILIBRIUM_ITERATIONS + 1):
        matrix = np.where(np.isfinite(balance.matrix), balance.matrix, np.eye(3 + pairs))
        step = -np.linalg.solve(matrix, np.nan_to_num(balance.residual)[..., None])[..., 0]
        step *= np.minimum(1.0, _MAX_STEP / np.maximum(np.max(np.abs(step), axis=1), 1e-300))[:, None]
        if np.max(np.abs(step)) < _STEP_TOLERANCE or iteration == _EQUILIBRIUM_ITERATIONS:
            break
        # Backtracking: a full step from far off (the tilt's first guess) can throw a cable into a loop.
        old = np.linalg.norm(np.nan_to_num(balance.residual, nan=np.inf), axis=1)
        pending = np.ones(len(points), dtype=bool)
        for _ in range(_BACKTRACKS):
            trial_length, trial_rotation = length + step[:, :pairs], _rotation_matrix(step[:, pairs:]) @ rotation
            trial = _balance(problem, trial_length, trial_rotation, balance.h_n, balance.v_n)
            lower = np.linalg.norm(trial.residual, axis=1) < old
            better = pending & np.all(trial.closed, axis=(1, 2)) & (lower | (np.max(np.abs(step), axis=1) < _TINY_STEP))
            if not np.any(pending & ~better):
                break
            step[pending & ~better] *= 0.5
            pending &= ~better
        length, rotation, balance = trial_length, trial_rotation, trial
    # Solved: the cables closed and pull, and the last Newton step (the residual's worth of length and turn) is
    # negligible: a residual in newtons would mean little for stiff cables, whose closure is float noise.
    converged = np.max(np.abs(step), axis=1) < _SOLVED_STEP
    solved = converged & np.all(balance.closed & (balance.h_n > 0.0) & np.isfinite(balance.h_n), axis=(1, 2))
    return length, rotation, balance, solved


def cable_states(robot: Robot, positions_m: np.ndarray, accelerations_mps2: np.ndarray | None = None
                 ) -> CableState:
    """The cables holding the platform at each position (N, 3): unstrained lengths, sag, tensions, the tilt.
    With ``accelerations_mps2`` (N, 3) the platform is accelerating there: the cables carry its weight and
    the force m a that accelerates it (the planner's samples), not the weight alone.

    With ideal cables (no rope in the robot file) the lengths are the chords, nothing sags and nothing tilts."""
    points = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    chord_m = inverse_kinematics(robot, points) if len(points) else np.zeros((0, robot.pair_count))
    rotation_rad = np.zeros((len(points), 3))
    if not len(points):
        return CableState(chord_m, chord_m, chord_m, chord_m, chord_m, chord_m, np.zeros(0, dtype=bool), chord_m,
                          rotation_rad)
    rope = robot.cable
    if rope is None:
        tension = cable_tensions(robot, points).tension_n  # (N, n, 2)
        pair = tension.sum(axis=2)
        return CableState(chord_m, chord_m, np.zeros_like(chord_m), pair / 2.0, tension.max(axis=2),
                          tension.min(axis=2), np.all(tension >= 0.0, axis=(1, 2)), pair, rotation_rad)
    load_n = np.broadcast_to(np.array([0.0, 0.0, -robot.weight_n]), points.shape).copy()
    if accelerations_mps2 is not None:
        load_n -= robot.platform.mass_kg * np.asarray(accelerations_mps2, dtype=float).reshape(-1, 3)
    length, rotation, balance, solved = _equilibrium(robot, points, rope, load_n)
    h_n, v_n = balance.h_n, balance.v_n
    cable_length = np.repeat(length[..., None], 2, axis=2)
    at_platform = np.hypot(h_n, v_n)
    at_pulley = np.hypot(h_n, v_n + rope.weight_n_per_m * cable_length)
    lowest = np.where(v_n >= 0.0, at_platform, h_n)  # below A's level the cable's vertex carries only H
    sag = _sag_m(h_n, v_n, cable_length, balance.span_m, balance.height_m, rope)
    length_m = np.where(solved[:, None], length, chord_m)
    return CableState(length_m, chord_m, sag.max(axis=2), at_platform.mean(axis=2), at_pulley.max(axis=2),
                      lowest.min(axis=2), solved, at_pulley.sum(axis=2),
                      _rotation_vector_rad(rotation))


def drum_lengths_m(robot: Robot, positions_m: np.ndarray) -> np.ndarray:
    """(N, n) the pairs' drum (unstrained) lengths that hold the platform at each position: the chords
    corrected for stretch and sag; the chords themselves with ideal cables."""
    if robot.cable is None:
        return inverse_kinematics(robot, positions_m)
    state = cable_states(robot, positions_m)
    if not np.all(state.solved):
        index = int(np.flatnonzero(~state.solved)[0])
        raise CableModelError(f"pose {np.asarray(positions_m).reshape(-1, 3)[index].round(3).tolist()}: a cable "
                              "would have to push (no tension holds the platform there)")
    return state.unstrained_length_m


def position_from_drum_lengths_m(robot: Robot, lengths_m: np.ndarray) -> np.ndarray:
    """(N, 3) where the platform hangs for the pairs' drum (unstrained) lengths (N, n): forward kinematics
    of the chords, refined by Newton on ``drum_lengths_m`` (its Jacobian: the straight one)."""
    lengths = np.asarray(lengths_m, dtype=float).reshape(-1, robot.pair_count)
    position = forward_kinematics(robot, lengths).position_m
    if robot.cable is None:
        return position
    for _ in range(_FK_ITERATIONS):
        error = lengths - drum_lengths_m(robot, position)
        step = np.linalg.lstsq if robot.pair_count != 3 else None
        jac = jacobian(robot, position)  # (N, n, 3)
        if step is None:
            move = np.linalg.solve(jac, error[..., None])[..., 0]
        else:
            move = np.stack([np.linalg.lstsq(j, e, rcond=None)[0] for j, e in zip(jac, error, strict=True)])
        position = position + move
        if np.max(np.abs(move)) < _FK_TOLERANCE_M:
            break
    return position


def held_pair_tensions_n(robot: Robot, position_m: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """(N, n) each pair's tension at its pulleys (the sum of its two cables': what the winch carries) with the
    platform held level at ``position_m`` (3,) (resting on the ground, say) and the pairs' drum lengths (N, n):
    each real cable an elastic catenary of that unstrained length between its pulley and its attachment. A pair
    too long to be taut between them pulls (almost) nothing: CableModelError, naming it."""
    rope = robot.cable
    if rope is None:
        raise CableModelError("held tensions need a rope: ideal cables are inextensible")
    lengths = np.asarray(lengths_m, dtype=float).reshape(-1, robot.pair_count)
    chords = robot.pulleys_m - (np.asarray(position_m, dtype=float) + robot.attachments_m)  # (n, 2, 3)
    span = np.broadcast_to(np.linalg.norm(chords[..., :2], axis=-1), (len(lengths), robot.pair_count, 2))
    height = np.broadcast_to(chords[..., 2], span.shape)
    chord = np.hypot(span, height)
    cable_length = np.repeat(lengths[..., None], 2, axis=2)
    # Start from the straight cable's strain (at least a newton's worth) along its chord.
    tension = np.maximum(rope.axial_stiffness_n * (chord / cable_length - 1.0), _MIN_GUESS_TENSION_N)
    h_n, v_n = tension * span / chord, tension * height / chord - 0.5 * rope.weight_n_per_m * cable_length
    h_n, v_n, closed, _ = _solve_closure(h_n, v_n, cable_length, span, height, rope)
    if not np.all(closed & (h_n > 0.0)):
        index = np.argwhere(~(closed & (h_n > 0.0)))[0]
        raise CableModelError(f"pair {robot.keys[index[1]]} at {lengths[index[0], index[1]]:.4f} m is not taut "
                              f"between its pulley and the held platform at {np.round(position_m, 3).tolist()}")
    return np.hypot(h_n, v_n + rope.weight_n_per_m * cable_length).sum(axis=2)
