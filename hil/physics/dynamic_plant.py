"""Dynamic plant: the platform as a rigid body on elastic, damped, massive lumped-mass cables.

The model (docs/geometry.md, "The dynamic plant"):

- the platform is a 6-DOF rigid body (mass, inertia about its centre of mass, the centre of mass offset from
  the control point P) under gravity, the tether's load at P, air drag and wind, and ground contact;
- every real cable (two per pair) is a chain of ``segments`` straight segments from its pulley's exit point
  (fixed) to its attachment on the platform (moving with the body), its ``segments - 1`` free nodes each
  carrying one segment's mass (the rope's linear mass times the unstrained segment length; of the half
  segments at the ends, the pulley carries one and the platform the other's weight). Both cables of a pair
  share the pair's free unstrained length, which its drum pays out or reels in: each segment's unstrained
  length is that length over ``segments``, and the nodes' masses follow it;
- a segment pulls with ``EA (strain + tau strain_rate)`` while stretched and nothing while slack (tension
  only). The Kelvin-Voigt retardation time ``tau`` gives the rope's damping ratio to the platform's slowest
  mode on straight, stretching cables at the pose the plant is built at; faster modes (a cable's own axial
  waves) are damped in proportion to their frequency;
- air: drag on the platform (``drag_area_m2``: its drag coefficient times its area) and across the cables
  (the rope's diameter), against a mean wind plus gusts (an Ornstein-Uhlenbeck process per component,
  seeded: deterministic), or still air;
- ground: penalty springs and dampers with regularised Coulomb friction at the platform's contact points and
  the cables' nodes below ``ground_z_m``.

The scheme (``step``, ``step_s`` = 1 ms): semi-implicit in the cables' axis, explicit across it. The segments'
tensions at the end of the step are the unknowns: with ``v*`` the velocities after the explicit forces
(gravity, drag, the gyroscopic torque, the ground's springs) and ``J`` the segments' elongation rates per
velocity along their present directions,

    lambda = k (stretch + theta h J v+) + c J v+,      v+ = v* - h M^-1 J^T lambda,      x+ = x + h v+,

one linear system ``(1 / (theta h k + c) + h J M^-1 J^T) lambda = ...`` per step: tridiagonal per cable (each
segment shares a node with the next), the platform's 6x6 inverse mass coupling every cable's last segment
(Woodbury: one LAPACK tridiagonal solve of all cables with 7 right-hand sides, then a 6x6 solve). Slack
segments (a negative tension) are taken out and the system solved again. With ``theta = 1/2`` the axial
part is unconditionally stable (a spring's amplification matrix has determinant ``1 / (1 + theta (w h)^2)``):
the axial waves (3 km/s in steel, 7.6 km/s in Dyneema, ``c h`` = 3 m and 7.6 m per step) need no sub-steps
and segments may be short; its numerical damping ratio is about ``w h / 4`` (0.5 % at 3 Hz, 1.6 % at 10 Hz).
The transverse (string) waves are explicit (symplectic Euler): stable while ``h sqrt(T / mu) < l`` (a
segment's length over the transverse wave speed): a step whose previous tensions break that (with margin)
is split into sub-steps. The platform's ground springs are implicit (in its 6x6 matrix), the nodes' explicit
(far inside their limit). The static equilibrium (``relax``) is Newton's method on the same forces in node
space.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.linalg import lapack

from coordinator.model.robot import GRAVITY_MPS2, Robot
from coordinator.model.rope import Rope

DEFAULT_STEP_S = 1e-3
DEFAULT_SEGMENTS = 10
THETA = 0.5  # the implicit weight of the axial stiffness (>= 1/2: unconditionally stable)
TRANSVERSE_MARGIN = 0.8  # a step at most this fraction of the transverse stability limit, else sub-steps
AIR_DENSITY_KGPM3 = 1.225
CABLE_DRAG_COEFFICIENT = 1.2  # a cylinder across the flow
# Ground: per contact point a spring that holds the platform's weight within a few millimetres, critically
# damped, with Coulomb friction (a viscous drag below the slip speed); a node's weight presses it 2 mm deep.
GROUND_STIFFNESS_NPM = 2.0e5
GROUND_DAMPING_RATIO = 1.0
GROUND_FRICTION = 0.6
GROUND_SLIP_MPS = 0.01
NODE_GROUND_DEPTH_M = 2e-3
# Static equilibrium (``relax``): Newton steps regularised by the masses over (RELAX_STEP_S)^2, a long one cut
# back until it lowers the potential energy, until the largest move is below the tolerance.
RELAX_STEP_S = 1.0
RELAX_LINE_SEARCH_M = 1e-3
RELAX_TOLERANCE_M = 1e-9
RELAX_ITERATIONS = 300
HANG_TOLERANCE_M = 1e-6
HANG_ITERATIONS = 20

_I3 = np.eye(3)
_SKEW_INDEX = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])
_NEXT, _AFTER = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis (np.cross costs ten times more on small arrays)."""
    return a[..., _NEXT] * b[..., _AFTER] - a[..., _AFTER] * b[..., _NEXT]


def _skew(vectors: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices of (..., 3) vectors: ``_skew(a) @ b == a x b``."""
    return (vectors[..., _SKEW_INDEX] * _SKEW_SIGN).reshape(*vectors.shape[:-1], 3, 3)


def _rotation(rotation_vector_rad: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector (axis times angle): Rodrigues' formula, in floats."""
    x, y, z = rotation_vector_rad.tolist()
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.array([[1.0, -z, y], [z, 1.0, -x], [-y, x, 1.0]])
    s, c = math.sin(angle) / angle, (1.0 - math.cos(angle)) / (angle * angle)
    return np.array([[1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y],
                     [c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x],
                     [c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y)]])


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """The rotation vector (axis times angle, radians) of a rotation matrix (angles below pi)."""
    angle = math.acos(max(-1.0, min(1.0, (float(np.trace(rotation)) - 1.0) / 2.0)))
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return axis / 2.0 if angle < 1e-9 else axis * angle / (2.0 * math.sin(angle))


@dataclass(frozen=True)
class Wind:
    """A mean wind and its gusts (each component an Ornstein-Uhlenbeck process, seeded: deterministic)."""

    mean_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_mps: float = 0.0  # standard deviation of each gust component
    gust_time_s: float = 3.0  # correlation time of the gusts
    seed: int = 0


class _Air:
    """The air's velocity step by step."""

    def __init__(self, wind: Wind, step_s: float) -> None:
        self._mean = np.asarray(wind.mean_mps, dtype=float)
        self._rng = np.random.default_rng(wind.seed)
        self._decay = math.exp(-step_s / wind.gust_time_s)
        self._kick = wind.gust_mps * math.sqrt(1.0 - self._decay**2)
        self._gust = self._rng.normal(0.0, wind.gust_mps, 3) if wind.gust_mps > 0 else np.zeros(3)

    def next(self) -> np.ndarray:
        """The air's velocity (m/s) during the next step."""
        if self._kick > 0:
            self._gust = self._gust * self._decay + self._rng.normal(0.0, self._kick, 3)
        return self._mean + self._gust


class DynamicState:
    """A snapshot of the plant after a step: the platform's pose and velocities, every cable's tensions
    and shape (the per-cable values are worked out when first read)."""

    def __init__(self, plant: DynamicPlant) -> None:
        self.time_s = plant.time_s
        self.position_m = plant.position_m  # (3,) the control point P
        self.rotation = plant._rotation.copy()  # (3, 3) platform frame -> world
        self.angular_velocity_rps = plant._omega.copy()  # (3,) world frame
        wx, wy, wz = plant._omega.tolist()
        lx, ly, lz = (self.position_m - plant._com).tolist()
        self.velocity_mps = plant._com_velocity + np.array([wy * lz - wz * ly, wz * lx - wx * lz, wx * ly - wy * lx])
        self._plant = plant  # for its rope and its node and segment numbering, which never change
        self._x = plant._x.copy()  # (3, nodes)
        self._tension = plant._tension.copy()  # (segments of every cable,)
        self._segment_m = plant._segment_m.copy()  # (c,)

    def _end_load_n(self, segments: np.ndarray, sign: float) -> np.ndarray:
        """(c,) the load at one end of every cable: its end segment's pull plus the end half segment's weight."""
        plant = self._plant
        d = self._x[:, segments + 1] - self._x[:, segments]
        force = d * (sign * self._tension[segments] / np.sqrt((d * d).sum(axis=0)))
        force[2] -= 0.5 * plant.rope.weight_n_per_m * self._segment_m
        return np.sqrt((force * force).sum(axis=0))

    @cached_property
    def tension_pulley_n(self) -> np.ndarray:
        """(c,) each cable's tension where it leaves its pulley."""
        return self._end_load_n(self._plant._first_segments, 1.0)

    @cached_property
    def tension_platform_n(self) -> np.ndarray:
        """(c,) each cable's tension at its attachment."""
        return self._end_load_n(self._plant._last_segments, -1.0)

    @cached_property
    def pair_tension_n(self) -> np.ndarray:
        """(n,) each pair's summed tension at its pulleys: the drum's load."""
        plant = self._plant
        return np.bincount(plant._pair_of_cable, self.tension_pulley_n, plant.pair_count)

    @cached_property
    def cable_slack(self) -> np.ndarray:
        """(c,) bool: the cable pulls less at the platform than its own weight (it hangs rather than holds)."""
        return self.tension_platform_n < self._plant.rope.weight_n_per_m * self._segment_m * self._plant.segments

    @cached_property
    def slack(self) -> np.ndarray:
        """(n,) bool: every cable of the pair is slack."""
        plant = self._plant
        return np.bincount(plant._pair_of_cable, ~self.cable_slack, plant.pair_count) == 0

    @cached_property
    def sag_m(self) -> np.ndarray:
        """(c,) each chain's largest distance from its chord."""
        points = self._x.reshape(3, len(self._segment_m), -1)
        chord = points[:, :, -1:] - points[:, :, :1]
        offsets = points - points[:, :, :1]
        across = _cross(offsets.transpose(1, 2, 0), chord.transpose(1, 2, 0))  # |offset x chord| / |chord|
        return np.sqrt((across * across).sum(axis=2)).max(axis=1) / np.sqrt((chord * chord).sum(axis=0))[:, 0]

    @property
    def rotation_vector_rad(self) -> np.ndarray:
        """The platform's orientation as a rotation vector (for small angles: roll, pitch, yaw)."""
        return rotation_vector(self.rotation)


class DynamicPlant:
    """The platform and its cables, stepped in time."""

    def __init__(self, pulleys_m: np.ndarray, attachments_m: np.ndarray, pair_of_cable: Sequence[int], rope: Rope,
                 mass_kg: float, com_m: np.ndarray, inertia_kgm2: np.ndarray, position_m: np.ndarray,
                 contact_points_m: np.ndarray | None = None, segments: int = DEFAULT_SEGMENTS,
                 step_s: float = DEFAULT_STEP_S, wind: Wind | None = None, drag_area_m2: float = 1.0,
                 air_density_kgpm3: float = AIR_DENSITY_KGPM3, ground_z_m: float = 0.0) -> None:
        """Cables (c,) from ``pulleys_m`` (c, 3; world) to ``attachments_m`` (c, 3; platform frame, relative to
        P), cable k reeled by pair ``pair_of_cable[k]``; contact points (k, 3) like attachments (default:
        the attachments). The platform starts level and at rest at ``position_m``, every cable straight and
        unstretched (``hang_at`` or ``relax`` make that an equilibrium)."""
        if segments < 2:
            raise ValueError("a cable needs at least 2 segments (one free node)")
        self.rope = rope
        self.segments = segments
        self.step_s = step_s
        self.ground_z_m = ground_z_m
        self.drag_area_m2 = drag_area_m2
        self.air_density_kgpm3 = air_density_kgpm3
        self.payload_n = 0.0  # a downward load at P beside the weight (the tether's tension)
        self.held = False  # the platform held where it is (a test stand): only the cables move
        self.time_s = 0.0
        self.substeps = 0  # steps split for the transverse stability limit, so far
        self._pulleys = np.asarray(pulleys_m, dtype=float).reshape(-1, 3)
        self._pair_of_cable = np.asarray(pair_of_cable, dtype=int)
        self.pair_count = int(self._pair_of_cable.max()) + 1
        self._cables_per_pair = np.bincount(self._pair_of_cable)
        self._mass_kg = float(mass_kg)
        self._com_b = np.asarray(com_m, dtype=float)
        self._inertia_b = np.asarray(inertia_kgm2, dtype=float)
        self._inverse_inertia_b = np.linalg.inv(self._inertia_b)
        self._levers_b = np.asarray(attachments_m, dtype=float).reshape(-1, 3) - self._com_b  # COM -> attachment
        contacts = attachments_m if contact_points_m is None else contact_points_m
        self._contacts_bt = (np.asarray(contacts, dtype=float).reshape(-1, 3) - self._com_b).T.copy()
        self._ground_damping = GROUND_DAMPING_RATIO * 2.0 * math.sqrt(
            GROUND_STIFFNESS_NPM * self._mass_kg / self._contacts_bt.shape[1])
        self._air = _Air(wind or Wind(), step_s)
        drag_per_mass = 0.5 * air_density_kgpm3 * CABLE_DRAG_COEFFICIENT * rope.diameter_m / rope.linear_mass_kg_per_m
        # Every cable's nodes in a row: node k (segments + 1) + i, i = 0 at the pulley, ``segments`` at the
        # attachment; segment j from node j to node j + 1 (the one from an attachment to the next pulley is not).
        cables, per_cable = len(self._pulleys), segments + 1
        nodes = cables * per_cable
        self._cable_of_node = np.arange(nodes) // per_cable
        self._free_node = (np.arange(nodes) % per_cable % segments != 0).astype(float)
        self._attachment_nodes = np.arange(cables) * per_cable + segments
        self._cable_of_segment = self._cable_of_node[:-1]
        self._real_segment = np.arange(nodes - 1) % per_cable != segments
        self._real_count = cables * segments
        self._first_segments = np.arange(cables) * per_cable
        self._last_segments = self._attachment_nodes - 1
        self._drag_per_free_mass = drag_per_mass * self._free_node[:-1]  # per node but the last (no drag at ends)
        self._free_per_mass = self._free_node / rope.linear_mass_kg_per_m  # a node's inverse mass per segment length
        self._gravity = np.zeros((3, nodes))
        self._gravity[2] = -GRAVITY_MPS2 * self._free_node
        self._right = np.zeros((nodes - 1, 7))  # the elongation right-hand side and the body's six columns
        self._pulls = np.zeros((3, nodes + 1))  # each segment's pull, between a zero column either side
        self._levers_bt = self._levers_b.T.copy()
        self._mass_template = np.zeros((6, 6))
        self._mass_template[:3, :3] = self._mass_kg * _I3
        self.place(position_m)
        chords_m = np.linalg.norm(self._points[:, -1] - self._pulleys, axis=1)
        self.set_lengths(np.bincount(self._pair_of_cable, chords_m) / self._cables_per_pair)
        self.damping_time_s = self._damping_time_s()

    @classmethod
    def for_robot(cls, robot: Robot, rope: Rope | None = None, position_m: np.ndarray | None = None,
                  **options: object) -> DynamicPlant:
        """The plant of a robot file (its rope, unless ``rope`` gives the true one), built at ``position_m``
        (default: the workspace centre)."""
        rope = rope or robot.cable
        if rope is None:
            raise ValueError(f"robot {robot.name} has ideal cables (no [cable] table): give the plant a rope")
        platform = robot.platform
        position = robot.workspace_centre_m() if position_m is None else np.asarray(position_m, dtype=float)
        return cls(robot.pulleys_m.reshape(-1, 3), robot.attachments_m.reshape(-1, 3),
                   np.repeat(np.arange(robot.pair_count), 2), rope, platform.mass_kg, platform.com_m,
                   platform.inertia_or_estimate_kgm2(robot.attachments_m), position, platform.contact_points_m,
                   **options)  # type: ignore[arg-type]

    # --- state -----------------------------------------------------------------------------------
    def place(self, position_m: np.ndarray, rotation: np.ndarray | None = None) -> None:
        """Put the platform at rest with P at ``position_m`` (level, or turned by ``rotation``) and every cable
        straight along its chord (the unstrained lengths stay: ``relax`` to an equilibrium)."""
        self._rotation = _I3.copy() if rotation is None else np.array(rotation, dtype=float)
        self._com = np.asarray(position_m, dtype=float) + self._rotation @ self._com_b
        self._com_velocity, self._omega = np.zeros(3), np.zeros(3)
        attachments = self._com + self._levers_b @ self._rotation.T
        fractions = np.linspace(0.0, 1.0, self.segments + 1)[None, :, None]
        points = self._pulleys[:, None, :] + fractions * (attachments - self._pulleys)[:, None, :]
        self._x = np.ascontiguousarray(points.transpose(2, 0, 1).reshape(3, -1))
        self._x_attachments = self._x.reshape(3, len(self._pulleys), -1)[:, :, -1]  # a view
        self._v = np.zeros_like(self._x)
        self._length_m = self._segment_length_m()
        self._tension = np.zeros_like(self._length_m)

    @property
    def _points(self) -> np.ndarray:
        """(c, segments + 1, 3) a view of every cable's points, pulley to attachment."""
        return self._x.reshape(3, len(self._pulleys), self.segments + 1).transpose(1, 2, 0)

    def _segment_length_m(self) -> np.ndarray:
        d = np.diff(self._x, axis=1)
        return np.sqrt((d * d).sum(axis=0))

    def set_lengths(self, lengths_m: np.ndarray) -> None:
        """Set the pairs' free unstrained lengths (n,) at once, no drum rate (for statics and starts)."""
        self.lengths_m = np.array(lengths_m, dtype=float)
        self._segment_m = self.lengths_m[self._pair_of_cable] / self.segments

    def hold(self) -> None:
        """Hold the platform where it is, at rest; the cables keep moving."""
        self.held = True
        self._com_velocity, self._omega = np.zeros(3), np.zeros(3)

    def release(self) -> None:
        """Let the platform go."""
        self.held = False

    @property
    def position_m(self) -> np.ndarray:
        """The control point P (world)."""
        return self._com - self._rotation @ self._com_b

    def _damping_time_s(self) -> float:
        """The retardation time that gives the rope's damping ratio to the platform's slowest mode on
        straight, stretching cables in the present pose (0 without damping)."""
        if self.rope.damping_ratio == 0.0:
            return 0.0
        towards = self._pulleys - self._points[:, -1]
        lengths = np.linalg.norm(towards, axis=1)
        units = towards / lengths[:, None]
        wrenches = np.hstack([units, np.cross(self._points[:, -1] - self._com, units)])  # (c, 6)
        stiffness = (wrenches.T * (self.rope.axial_stiffness_n / lengths)) @ wrenches
        mass = np.zeros((6, 6))
        mass[:3, :3] = self._mass_kg * _I3
        mass[3:, 3:] = self._rotation @ self._inertia_b @ self._rotation.T
        scale = np.linalg.inv(np.linalg.cholesky(mass))
        eigenvalues = np.linalg.eigvalsh(scale @ stiffness @ scale.T)
        omega = math.sqrt(float(eigenvalues[eigenvalues > 1e-9 * eigenvalues.max()].min()))
        return 2.0 * self.rope.damping_ratio / omega

    # --- dynamics --------------------------------------------------------------------------------
    def step(self, lengths_m: np.ndarray | None = None) -> None:
        """Advance ``step_s`` with the drums moving the pairs' free unstrained lengths (n,) to ``lengths_m``
        at its end (default: unchanged), in sub-steps if the transverse stability limit demands."""
        h = self.step_s
        start_m = self._segment_m
        end_m = start_m if lengths_m is None else \
            np.asarray(lengths_m, dtype=float)[self._pair_of_cable] / self.segments
        # The transverse limit: h^2 T / (l m) < 1 for every segment, its tension T, length l, node mass m.
        limit = float((self._tension / self._length_m).max()) / (self.rope.linear_mass_kg_per_m * float(start_m.min()))
        parts = max(1, math.ceil(h * math.sqrt(limit) / TRANSVERSE_MARGIN))
        air = self._air.next()
        rate = (end_m - start_m) / h
        for part in range(1, parts + 1):
            self._segment_m = end_m if part == parts else start_m + (end_m - start_m) * (part / parts)
            self._step(h / parts, rate, air)
        self.substeps += parts - 1
        if lengths_m is not None:
            self.lengths_m = np.array(lengths_m, dtype=float)
        self.time_s += h

    def _step(self, h: float, segment_rate: np.ndarray, air_mps: np.ndarray) -> None:
        """One step of the module's scheme: explicit forces, the segments' tensions, the motion. Arrays are
        (3, nodes) over every cable's nodes in a row; the "segment" from a cable's attachment to the next
        cable's pulley is never active."""
        x, v, held = self._x, self._v, self.held
        rotation = self._rotation
        levers = rotation @ self._levers_bt  # (3, c)
        self._x_attachments[...] = self._com[:, None] + levers
        d = x[:, 1:] - x[:, :-1]
        length = np.sqrt((d * d).sum(axis=0))
        e = d / length
        segment_m = self._segment_m[self._cable_of_segment]
        weights = (1.0 / self._segment_m)[self._cable_of_node] * self._free_per_mass
        # Velocities after the explicit forces: gravity, air drag across the segment above each node, the ground.
        star = v + h * self._gravity
        if self.air_density_kgpm3 > 0.0:
            relative = air_mps[:, None] - v[:, :-1]
            across = relative - (relative * e).sum(axis=0) * e
            speed = np.sqrt((across * across).sum(axis=0))
            star[:, :-1] += (speed * (h * self._drag_per_free_mass)) * across
        if float(x[2].min()) < self.ground_z_m:
            self._node_ground(star, h)
        attachment_star = star.reshape(3, len(levers[0]), -1)[:, :, -1]
        if held:
            attachment_star[...] = 0.0
        else:
            body_star, matrix = self._body_free(h, levers, air_mps)
            wx, wy, wz = body_star[3:].tolist()
            turn = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])  # omega x lever
            attachment_star[...] = body_star[:3, None] + turn @ levers
        # The segments' tensions: (1 / (theta h k + c) + h J M^-1 J^T) lambda = k stretch / (theta h k + c) + J v*.
        tau, th = self.damping_time_s, THETA * h
        gain = 1.0 / (th + tau)
        dv = star[:, 1:] - star[:, :-1]
        right = (length - segment_m) * gain + (e * dv).sum(axis=0)
        if tau > 0.0 and segment_rate.any():
            right -= (tau * gain) * (segment_rate / self._segment_m)[self._cable_of_segment] * length
        diagonal = segment_m * (gain / self.rope.axial_stiffness_n) + h * (weights[:-1] + weights[1:])
        off = (-h * weights[1:-1]) * (e[:, :-1] * e[:, 1:]).sum(axis=0)
        if held:
            rows, matrix = None, None
        else:  # each cable's last segment: its elongation rate per body velocity
            last_e = e[:, self._last_segments]
            rows = np.concatenate([last_e, levers[_NEXT] * last_e[_AFTER] - levers[_AFTER] * last_e[_NEXT]])
        active = self._real_segment & (right > 0.0)
        tension, body_change = self._solve_tensions(diagonal, off, right, rows, active, matrix, h)
        for _ in range(2):  # a segment that would push: slack, and the others again without it
            if float(tension.min()) >= 0.0:
                break
            active &= tension > 0.0
            tension, body_change = self._solve_tensions(diagonal, off, right, rows, active, matrix, h)
        else:  # still pushing: those segments pull nothing, and the body changes by the pulls left
            tension = np.maximum(tension, 0.0)
            if rows is not None:
                body_change = h * np.linalg.solve(matrix, rows @ tension[self._last_segments])
        # The motion.
        pulls = self._pulls  # (3, nodes + 1): each segment's pull, a zero column either side
        np.multiply(tension, e, out=pulls[:, 1:-1])
        v[...] = star + (h * weights) * (pulls[:, 1:] - pulls[:, :-1])
        x += h * v
        if not held:
            body = body_star - body_change
            self._com_velocity, self._omega = body[:3], body[3:]
            self._com = self._com + h * self._com_velocity
            self._rotation = _rotation(h * self._omega) @ rotation
        self._tension, self._length_m = tension, length

    def _solve_tensions(self, diagonal: np.ndarray, off: np.ndarray, right: np.ndarray, rows: np.ndarray | None,
                        active: np.ndarray, matrix: np.ndarray | None, h: float) -> tuple[np.ndarray, np.ndarray]:
        """The active segments' tensions (0 elsewhere) and the change of the body's velocity they make: the
        tridiagonal system of every cable in a row (one LAPACK call with the body's six columns) and the
        platform's Woodbury correction (``rows``: the last segments' rows of J per body velocity, (6, c);
        ``matrix``: the body's effective mass; None: held). With S = rows T^-1 rows^T, the correction
        y = (M / h + S)^-1 rows T^-1 right is the body's change itself: h M^-1 rows lambda = y."""
        stacked = self._right
        stacked[:, 0] = right * active
        if np.count_nonzero(active) < self._real_count:  # a slack segment: decoupled from its neighbours
            diagonal = np.where(active, diagonal, 1.0)
            off = off * (active[:-1] & active[1:])
            if rows is not None:
                rows = rows * active[self._last_segments]
        if rows is None:
            return lapack.dptsv(diagonal, off, stacked[:, :1])[2][:, 0], np.zeros(6)
        stacked[self._last_segments, 1:] = rows.T  # the other rows of the body's columns stay 0
        solution = lapack.dptsv(diagonal, off, stacked)[2]
        last = solution[self._last_segments]
        assert matrix is not None
        correction = lapack.dposv(matrix / h + rows @ last[:, 1:], rows @ last[:, 0])[1]
        return solution[:, 0] - solution[:, 1:] @ correction, correction

    def _node_ground(self, star: np.ndarray, h: float) -> None:
        """Free nodes below the ground: an explicit spring up that their weight presses NODE_GROUND_DEPTH_M
        deep (70 rad/s whatever the node's mass: far inside the explicit limit), critically damped, and a
        viscous friction of the same rate along the ground."""
        rate = math.sqrt(GRAVITY_MPS2 / NODE_GROUND_DEPTH_M)  # the spring's angular frequency
        below = (self._x[2] < self.ground_z_m) * self._free_node
        depth = (self.ground_z_m - self._x[2]) * below
        star[2] += h * (rate * rate * depth - 2.0 * rate * self._v[2] * below)
        star[:2] -= (h * 2.0 * rate) * self._v[:2] * below

    def _body_free(self, h: float, levers: np.ndarray, air_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The platform's velocity (v, omega) after the explicit forces (gravity, the cables' end half
        segments, the tether at P, air drag, the gyroscopic torque, the ground's springs) and its effective
        mass (6x6; the ground's springs at contact implicit in it). ``levers`` (3, c)."""
        rotation, omega, mass = self._rotation, self._omega, self._mass_kg
        inertia = rotation @ self._inertia_b @ rotation.T
        half_weight = (0.5 * self.rope.weight_n_per_m) * self._segment_m  # the cables' end half segments
        mx, my, _ = (levers @ half_weight).tolist()
        cx, cy, _ = (rotation @ self._com_b).tolist()  # P - COM is minus this
        wx, wy, wz = omega.tolist()
        lx, ly, lz = (inertia @ omega).tolist()
        vx, vy, vz = self._com_velocity.tolist()
        load = self.payload_n
        # Torques: the gyroscopic term, the half weights at the attachments, the tether at P (both down).
        torque = np.array([wz * ly - wy * lz - my + load * cy, wx * lz - wz * lx + mx - load * cx, wy * lx - wx * ly])
        fx, fy, fz = 0.0, 0.0, -(mass * GRAVITY_MPS2 + sum(half_weight.tolist()) + load)
        if self.air_density_kgpm3 > 0.0:
            ax, ay, az = air_mps.tolist()
            rx, ry, rz = ax - vx, ay - vy, az - vz
            drag = 0.5 * self.air_density_kgpm3 * self.drag_area_m2 * math.sqrt(rx * rx + ry * ry + rz * rz)
            fx, fy, fz = fx + drag * rx, fy + drag * ry, fz + drag * rz
        matrix = self._mass_template.copy()
        matrix[3:, 3:] = inertia
        heights = self._com[2] + rotation[2] @ self._contacts_bt
        if float(heights.min()) >= self.ground_z_m:
            turn = omega + h * (rotation @ (self._inverse_inertia_b @ (torque @ rotation)))
            return np.array([vx + h * fx / mass, vy + h * fy / mass, vz + h * fz / mass, *turn.tolist()]), matrix
        velocity = np.concatenate([self._com_velocity, omega])
        wrench = np.concatenate([[fx, fy, fz], torque])
        below = heights < self.ground_z_m
        contacts = rotation @ self._contacts_bt
        arms = contacts[:, below].T
        point_velocity = self._com_velocity - _cross(arms, omega)
        normal = GROUND_STIFFNESS_NPM * (self.ground_z_m - (self._com[2] + arms[:, 2]))
        wrench[2] += normal.sum()
        wrench[3] += float(normal @ arms[:, 1])
        wrench[4] -= float(normal @ arms[:, 0])
        slip = np.sqrt(point_velocity[:, 0] ** 2 + point_velocity[:, 1] ** 2)
        friction = GROUND_FRICTION * normal / np.maximum(slip, GROUND_SLIP_MPS)  # a viscous equivalent
        damping = np.where(point_velocity[:, 2] < 0.0, self._ground_damping, 0.0)  # no pull when lifting off
        blocks = np.zeros((len(arms), 3, 3))
        blocks[:, 0, 0] = blocks[:, 1, 1] = h * friction
        blocks[:, 2, 2] = h * (damping + THETA * h * GROUND_STIFFNESS_NPM)
        coupling = np.zeros((len(arms), 3, 6))
        coupling[:, :, :3] = _I3
        coupling[:, :, 3:] = -_skew(arms)
        implicit = np.einsum("kji,kjl,klm->im", coupling, blocks, coupling)
        matrix += implicit
        return velocity + np.linalg.solve(matrix, h * wrench - implicit @ velocity), matrix

    # --- statics ---------------------------------------------------------------------------------
    def relax(self, tolerance_m: float = RELAX_TOLERANCE_M, iterations: int = RELAX_ITERATIONS) -> int:
        """Move to the static equilibrium (gravity, the tether's load, the cables; no air, no ground) at the
        present unstrained lengths, platform free or held, and stop everything there; returns the Newton
        iterations taken (RuntimeError if they do not converge). A step longer than RELAX_LINE_SEARCH_M is
        halved until it lowers the potential energy (the equilibrium is its minimum)."""
        self._v[:] = 0.0
        self._com_velocity, self._omega = np.zeros(3), np.zeros(3)
        self._x_attachments[...] = self._com[:, None] + self._rotation @ self._levers_bt
        done = 0
        while done < iterations:
            done += 1
            moves, body, largest = self._newton_direction()
            if largest < tolerance_m:
                break
            scale, before = 1.0, (self._x.copy(), self._com, self._rotation)
            start_j = self.energy_j() if largest > RELAX_LINE_SEARCH_M else math.inf
            self._move(moves, body, scale)
            while self.energy_j() > start_j and scale > 1e-6:
                self._x[...], self._com, self._rotation = before[0], before[1], before[2]
                scale /= 2.0
                self._move(moves, body, scale)
        else:
            raise RuntimeError(f"the static equilibrium did not converge in {iterations} iterations")
        self._length_m = self._segment_length_m()
        strain = self._length_m / self._segment_m[self._cable_of_segment] - 1.0
        self._tension = self.rope.axial_stiffness_n * np.maximum(strain, 0.0) * self._real_segment
        return done

    def _move(self, moves: np.ndarray, body: np.ndarray, scale: float) -> None:
        """Move the free nodes by ``scale moves`` (c, segments - 1, 3) and the platform by ``scale body``
        (translation, rotation vector)."""
        self._points[:, 1:-1] += scale * moves
        if not self.held:
            self._com = self._com + scale * body[:3]
            self._rotation = _rotation(scale * body[3:]) @ self._rotation
        self._x_attachments[...] = self._com[:, None] + self._rotation @ self._levers_bt

    def _newton_direction(self) -> tuple[np.ndarray, np.ndarray, float]:
        """A Newton step of the static equilibrium in node space, regularised by the masses over
        (RELAX_STEP_S)^2: the free nodes' moves (c, segments - 1, 3), the platform's (translation, rotation
        vector) and the largest move of any point (m)."""
        rope, g = self.rope, GRAVITY_MPS2
        points = self._points
        cables, segments = len(points), self.segments
        rotation = self._rotation
        levers = self._levers_b @ rotation.T
        d = np.diff(points, axis=1)
        length = np.linalg.norm(d, axis=2)
        e = d / length[..., None]
        taut = length > self._segment_m[:, None]
        tension = np.where(taut, rope.axial_stiffness_n * (length / self._segment_m[:, None] - 1.0), 0.0)
        stiffness = np.where(taut, rope.axial_stiffness_n / self._segment_m[:, None], 0.0)
        geometric = tension / length
        blocks = ((stiffness - geometric)[..., None, None] * e[..., :, None]) * e[..., None, :] \
            + geometric[..., None, None] * _I3
        pull = tension[..., None] * e
        node_mass = rope.linear_mass_kg_per_m * self._segment_m
        force = pull[:, 1:] - pull[:, :-1]
        force[..., 2] -= (node_mass * g)[:, None]
        free = segments - 1
        system = np.zeros((cables, free, 3, free, 3))
        index = np.arange(free)
        regular = node_mass / RELAX_STEP_S**2
        system[:, index, :, index, :] = (blocks[:, :-1] + blocks[:, 1:] + regular[:, None, None, None] * _I3
                                         ).transpose(1, 0, 2, 3)
        system[:, index[:-1], :, index[1:], :] = -blocks[:, 1:-1].transpose(1, 0, 2, 3)
        system[:, index[1:], :, index[:-1], :] = -blocks[:, 1:-1].transpose(1, 0, 2, 3)
        matrix = system.reshape(cables, 3 * free, 3 * free)
        right = np.zeros((cables, 3 * free, 7))
        right[:, :, 6] = force.reshape(cables, 3 * free)
        coupling = np.zeros((cables, 3, 6))  # the attachment's displacement per body move (translation, rotation)
        coupling[:, :, :3] = _I3
        coupling[:, :, 3:] = -_skew(levers)
        last = blocks[:, -1] @ coupling
        right[:, -3:, :6] = last
        solution = np.linalg.solve(matrix, right)
        body = np.zeros(6)
        if not self.held:
            inertia = rotation @ self._inertia_b @ rotation.T
            body_matrix = np.zeros((6, 6))
            body_matrix[:3, :3] = self._mass_kg / RELAX_STEP_S**2 * _I3
            body_matrix[3:, 3:] = inertia / RELAX_STEP_S**2
            transposed = last.transpose(0, 2, 1)
            body_matrix += np.einsum("cij,cjk->ik", transposed, coupling - solution[:, -3:, :6])
            # Forces at points of the platform (the cables' pulls and end half weights at the attachments, the
            # tether at P) and their torques; rotating turns their levers: a stiffness (f.r) I - r f^T each.
            to_p = -(rotation @ self._com_b)
            forces = np.vstack([-pull[:, -1] - np.outer(0.5 * rope.weight_n_per_m * self._segment_m, [0, 0, 1.0]),
                                [[0.0, 0.0, -self.payload_n]]])
            arms = np.vstack([levers, to_p])
            body_force = forces.sum(axis=0)
            body_force[2] -= self._mass_kg * g
            body_torque = _cross(arms, forces).sum(axis=0)
            body_matrix[3:, 3:] += np.einsum("ki,ki->", forces, arms) * _I3 - arms.T @ forces
            body_right = np.concatenate([body_force, body_torque]) + np.einsum("cij,cj->i", transposed,
                                                                               solution[:, -3:, 6])
            body = np.linalg.solve(body_matrix, body_right)
        moves = (solution[:, :, 6] + solution[:, :, :6] @ body).reshape(cables, free, 3)
        arm = float(np.linalg.norm(levers, axis=1).max())
        largest = max(float(np.abs(moves).max()), float(np.abs(body[:3]).max()), float(np.abs(body[3:]).max()) * arm)
        return moves, body, largest

    def hang_at(self, position_m: np.ndarray, tension_guess_n: np.ndarray | None = None) -> np.ndarray:
        """The pairs' free unstrained lengths (n,) with which the platform hangs at rest with P at
        ``position_m``, sag and stretch included; leaves the plant there. ``tension_guess_n`` (c,) is a first
        guess of the cables' tensions (default: the straight cables' least-norm balance)."""
        target = np.asarray(position_m, dtype=float)
        self.place(target)
        attachments = self._points[:, -1]
        chords = attachments - self._pulleys
        chord_m = np.linalg.norm(chords, axis=1)
        towards = -chords / chord_m[:, None]
        if tension_guess_n is None:
            wrenches = np.vstack([towards.T, np.cross(attachments - self._com, towards).T])
            load = np.zeros(6)
            load[2] = self._mass_kg * GRAVITY_MPS2 + self.payload_n
            load[3:] = self.payload_n * _skew(-(self._rotation @ self._com_b))[:, 2]
            tension_guess_n = np.linalg.lstsq(wrenches, load, rcond=None)[0]
        tension = np.maximum(np.asarray(tension_guess_n, dtype=float), 1.0)
        across = self.rope.weight_n_per_m * np.sqrt(1.0 - towards[:, 2] ** 2)  # the weight across the chord
        unstrained = chord_m / (1.0 + tension / self.rope.axial_stiffness_n) - across**2 * chord_m**3 / (
            24.0 * tension**2)
        lengths = np.bincount(self._pair_of_cable, unstrained) / self._cables_per_pair
        for _ in range(HANG_ITERATIONS):
            self.set_lengths(lengths)
            self.relax()
            error = target - self.position_m
            if np.abs(error).max() < HANG_TOLERANCE_M:
                return lengths
            # Each pair as one virtual cable to P: its length changes by its direction times P's move.
            virtual = self._pulleys - self._points[:, -1] + self.position_m
            away = self.position_m - np.array([virtual[self._pair_of_cable == i].mean(axis=0)
                                               for i in range(self.pair_count)])
            lengths = lengths + (away / np.linalg.norm(away, axis=1, keepdims=True)) @ error
        raise RuntimeError(f"the platform does not hang at {target.tolist()} (off by {error.tolist()} m)")

    # --- outputs ---------------------------------------------------------------------------------
    def state(self) -> DynamicState:
        """The plant now (tensions: the last step's, or the static ones after ``relax``)."""
        self._x_attachments[...] = self._com[:, None] + self._rotation @ self._levers_bt
        return DynamicState(self)

    def energy_j(self) -> float:
        """Kinetic, gravitational (platform, nodes, the end half segments at the attachments, the tether's
        constant load) and elastic energy (J): conserved without damping, drums, air and ground."""
        g = GRAVITY_MPS2
        self._x[:, self._attachment_nodes] = self._com[:, None] + self._rotation @ self._levers_bt
        node_mass = self.rope.linear_mass_kg_per_m * self._segment_m[self._cable_of_node] * self._free_node
        inertia = self._rotation @ self._inertia_b @ self._rotation.T
        kinetic = 0.5 * (float(node_mass @ (self._v * self._v).sum(axis=0))
                         + self._mass_kg * float(self._com_velocity @ self._com_velocity)
                         + float(self._omega @ inertia @ self._omega))
        half_mass = 0.5 * self.rope.linear_mass_kg_per_m * self._segment_m
        potential = g * (float(node_mass @ self._x[2]) + float(half_mass @ self._x[2, self._attachment_nodes])
                         + self._mass_kg * self._com[2]) + self.payload_n * self.position_m[2]
        segment_m = self._segment_m[self._cable_of_segment]
        stretch = np.maximum(self._segment_length_m() - segment_m, 0.0) * self._real_segment
        elastic = 0.5 * float((self.rope.axial_stiffness_n / segment_m * stretch**2).sum())
        return kinetic + potential + elastic
