"""The versioned messages of the fleet wire protocol (msgspec structs), every float checked finite.

Times in a command to a truck (``Header.time_s``, ``TrajectoryChunk.t0_s``, ``Authority.until_s``,
``Jog.until_s``) are in *that truck's clock*: the coordinator converts with its clock-offset estimate.
Every other message carries its sender's own clock. Units are SI and in the field names.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, ClassVar, Literal

import msgspec

from firmware_host.wire.key_expressions import NAME

# 5: PathRequest.capture (a scan's camera frames recorded in the site map); 4: DaughterReport; 3: epochs only
# grow per sender (a lower one is refused); 2: WinchTelemetry.mode
PROTOCOL_VERSION = 5
# ``WinchTelemetry.mode`` of a winch that follows trajectories and jogs (the truck executor's ``Mode.RUNNING``);
# any other mode (off, enabling, releasing brake, homing, ...) is a winch that is not running.
RUNNING_MODE = "running"
# A pull-in ends authority this long after it is decided: the coordinator's of the trucks it can reach, and
# a truck's own when its link to the coordinator closes (the coordinator pulls the others in at the same
# moment, seeing that truck's token vanish), so both sides ramp from about the same instant.
STOP_LEAD_S = 0.05
# The shorter lead of an e-stop or a fault (with the quick ramp): the coordinator's pull-in and a truck's
# own on ``EStop`` (a no-op when the pull-in came first). Every truck that hears within it ramps from one
# instant; one that hears later catches up (``timescale.catch_up_ramp_s``: it stops where the others do).
QUICK_STOP_LEAD_S = 0.005
# A truck refuses (fault ``authority_refused``) an ``Authority`` ending more than this ahead of its clock:
# nothing moves or extends. The coordinator's grants reach its horizon ahead (0.5 s; its start lead and
# horizon together 0.8 s), so this leaves room for the clock-sync error, and a truck cut off from the
# coordinator can never play on for longer, whatever a coordinator granted.
MAX_AUTHORITY_AHEAD_S = 2.0
DEFAULT_HEARTBEAT_PERIOD_S = 0.5
# Telemetry older than this is stale (10 periods of a truck's 25 Hz telemetry): a coordinator holds no move
# on it, a guided calibration reads no mark from it.
DEFAULT_TELEMETRY_MAX_AGE_S = 0.4
MAX_CHUNK_SAMPLES = 10_000
# No payload is larger (the largest chunk, MAX_CHUNK_SAMPLES samples, packs to about 180 kB): a larger one is
# refused before it is decoded or its MAC computed.
MAX_PAYLOAD_BYTES = 256 * 1024
EPOCH_LIMIT = 2**53  # every epoch is below: exact in every language's doubles
_HASH = re.compile(r"^[0-9a-f]{64}\Z")  # \Z, not $: "$" also matches before a final newline

Name = Annotated[str, msgspec.Meta(pattern=NAME.pattern)]
ModelHash = Annotated[str, msgspec.Meta(pattern=_HASH.pattern)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Positive = Annotated[float, msgspec.Meta(gt=0)]
Vector3 = tuple[float, float, float]


def _first_non_finite(value: Any, path: str) -> str | None:
    """The path of the first NaN/infinite float in ``value`` (a float, list, tuple or dict), or None.

    Nested structs are not entered: each checks itself when built or decoded.
    """
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, list | tuple):
        if value and all(type(item) is float for item in value):
            if math.isfinite(sum(value)):  # fast path: any NaN/inf makes the sum non-finite (so may huge ones)
                return None
            return next((f"{path}[{i}]" for i, item in enumerate(value) if not math.isfinite(item)), None)
        for index, item in enumerate(value):
            found = _first_non_finite(item, f"{path}[{index}]")
            if found:
                return found
    elif isinstance(value, dict):
        for key, item in value.items():
            found = _first_non_finite(item, f"{path}.{key}")
            if found:
                return found
    return None


class _Finite(msgspec.Struct, frozen=True):
    """Base of every wire struct: refuses NaN and infinities in any float field, on build and on decode."""

    def __post_init__(self) -> None:
        for name in self.__struct_fields__:
            path = _first_non_finite(getattr(self, name), name)
            if path:
                raise ValueError(f"{path} is not a finite number")


class Header(_Finite):
    """Who sent a message, when, and its place in the sender's sequence."""

    version: int
    sender: Name
    epoch: Annotated[int, msgspec.Meta(ge=0, lt=EPOCH_LIMIT)]  # per sender, only ever growing (codec.new_epoch)
    seq: Annotated[int, msgspec.Meta(ge=1, le=2**63 - 1)]  # 1, 2, ... within one epoch
    time_s: float  # sender's clock; for a command: the receiving truck's clock


class Auth(msgspec.Struct, frozen=True):
    """Signature of a message: HMAC-SHA256 (32 bytes) with the key ``key_id``."""

    key_id: str
    mac: bytes


class Envelope(msgspec.Struct, frozen=True):
    """What is on the wire: header and body kept as their exact msgpack bytes (the MAC covers them)."""

    header: msgspec.Raw
    body: msgspec.Raw
    auth: Auth | None = None


class _Body(_Finite, tag_field="type"):
    """Base of message bodies, tagged by ``type``."""

    signed: ClassVar[bool] = False  # True: must be signed (a command to a truck, an operator command that acts)


# --- commands to a truck (signed) -------------------------------------------------------------------


class TrajectoryChunk(_Body, tag="trajectory"):
    """Samples of one winch's cable-space trajectory: free length and rate at t0_s + k * step_s."""

    signed: ClassVar[bool] = True
    move_id: Name
    winch: Name
    robot_hash: ModelHash  # Robot.model_hash() of the model the plan was computed from
    index: Annotated[int, msgspec.Meta(ge=0)]  # chunk number within the move, 0, 1, ...
    t0_s: float  # truck clock time of the first sample
    step_s: Annotated[float, msgspec.Meta(gt=0, le=1.0)]
    lengths_m: list[float]
    rates_mps: list[float]
    final: bool = False  # the last chunk of the move

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= len(self.lengths_m) <= MAX_CHUNK_SAMPLES:
            raise ValueError(f"lengths_m must hold 1..{MAX_CHUNK_SAMPLES} samples, got {len(self.lengths_m)}")
        if len(self.rates_mps) != len(self.lengths_m):
            raise ValueError(f"rates_mps has {len(self.rates_mps)} samples, lengths_m {len(self.lengths_m)}")

    @property
    def end_s(self) -> float:
        """Truck clock time of the last sample."""
        return self.t0_s + (len(self.lengths_m) - 1) * self.step_s


class Authority(_Body, tag="authority"):
    """Permission to run move_id until until_s (truck clock); past it the truck ramps to a stop over ramp_s."""

    signed: ClassVar[bool] = True
    move_id: Name
    until_s: float
    ramp_s: Annotated[float, msgspec.Meta(gt=0, le=60.0)]


class Stop(_Body, tag="stop"):
    """Controlled stop now: authority ends at once and the move ramps to rest on its path."""

    signed: ClassVar[bool] = True
    move_id: str = ""  # empty: whatever move is running
    reason: str = ""


class EStop(_Body, tag="estop"):
    """Emergency stop: every drive of the truck performs its quick stop and holds; needs a Reset."""

    signed: ClassVar[bool] = True
    reason: str = ""


class Reset(_Body, tag="reset"):
    """Clear an emergency stop and drive faults (winch empty: every winch of the truck)."""

    signed: ClassVar[bool] = True
    winch: str = ""


class Jog(_Body, tag="jog"):
    """Reel one winch at rate_mps (positive pays out) until until_s (truck clock), a dead-man timeout."""

    signed: ClassVar[bool] = True
    winch: Name
    rate_mps: float
    until_s: float


class Home(_Body, tag="home"):
    """Declare the winch's current free length to be length_m (the drum reference is set there)."""

    signed: ClassVar[bool] = True
    winch: Name
    length_m: NonNegative


class JogBy(_Body, tag="jog_by"):
    """Incremental jog: move one winch by distance_m (positive pays out) at up to speed_mps (0: its limit)."""

    signed: ClassVar[bool] = True
    winch: Name
    distance_m: float
    speed_mps: NonNegative = 0.0


class Hold(_Body, tag="hold"):
    """Ramp one winch to a standstill and hold (ends a jog)."""

    signed: ClassVar[bool] = True
    winch: Name


class SetModel(_Body, tag="set_model"):
    """The robot model (its hash) the truck must run: trajectories computed from another are refused."""

    signed: ClassVar[bool] = True
    robot_hash: ModelHash


Command = TrajectoryChunk | Authority | Stop | EStop | Reset | Jog | JogBy | Hold | Home | SetModel

# --- truck reports --------------------------------------------------------------------------------


class WinchLimits(_Finite):
    """One winch's limits as the truck enforces them (the planner plans to the tighter of these and the model's)."""

    winch: Name
    min_length_m: NonNegative
    max_length_m: Positive
    max_speed_mps: Positive
    max_accel_mps2: Positive
    min_tension_n: NonNegative  # per pair (both cables)
    max_tension_n: Positive
    role: Name = "pair"  # "pair": a cable pair of the robot; "tether": the end-effector's tether winch


class Presence(_Body, tag="presence"):
    """Heartbeat of a truck agent, every heartbeat_period_s, with its winches' limits."""

    truck: Name
    winches: list[WinchLimits]
    heartbeat_period_s: Positive = DEFAULT_HEARTBEAT_PERIOD_S
    robot_hash: str = ""  # the model it runs ("" none yet)
    software: str = ""


class WinchTelemetry(_Finite):
    """One winch's measured state."""

    winch: Name
    length_m: float  # free length
    rate_mps: float
    tension_n: float  # pair tension (both cables)
    drive_state: str  # CiA 402 state name, e.g. "operation_enabled"
    mode: str  # the truck executor's mode, e.g. "running" (RUNNING_MODE), "off", "releasing brake", "homing"
    homed: bool
    fault: str = ""  # "" when none
    authority_until_s: float | None = None  # truck clock; None without authority


class Telemetry(_Body, tag="telemetry"):
    """Periodic state of every winch of a truck; time is the sampling time in the truck's clock (header)."""

    truck: Name
    winches: list[WinchTelemetry]
    move_id: str = ""
    robot_hash: str = ""


class Fault(_Body, tag="fault"):
    """A fault raised (active) or cleared on a truck; published on change."""

    truck: Name
    winch: str  # "" for the truck itself
    code: str
    message: str
    active: bool = True


class GnssFix(_Body, tag="gnss_fix"):
    """An averaged WGS-84 fix of the receiver on the truck's pole top (ellipsoidal height, not sea level)."""

    truck: Name
    latitude_deg: Annotated[float, msgspec.Meta(ge=-90, le=90)]
    longitude_deg: Annotated[float, msgspec.Meta(ge=-180, le=180)]
    ellipsoidal_height_m: float
    count: Annotated[int, msgspec.Meta(ge=1)]  # fixes averaged
    horizontal_spread_m: NonNegative  # RMS distance of the fixes from their mean
    vertical_spread_m: NonNegative
    horizontal_sigma_m: NonNegative  # standard error of the mean, per axis
    vertical_sigma_m: NonNegative
    qualities: list[int]  # GGA fix quality of each fix (4 RTK fixed, 5 RTK float)
    port: str = ""


# --- clock synchronisation ---------------------------------------------------------------------


class ClockRequest(_Body, tag="clock_request"):
    """NTP-style probe: t1_s is the requester's clock when sent."""

    t1_s: float


class ClockReply(_Body, tag="clock_reply"):
    """The truck's answer: t1_s echoed, t2_s received and t3_s replied, both in the truck's clock."""

    t1_s: float
    t2_s: float
    t3_s: float


# --- coordinator ------------------------------------------------------------------------------------


class Estimate(_Body, tag="estimate"):
    """The fused end-effector state (forward kinematics of telemetry), coordinator clock in the header."""

    position_m: Vector3
    velocity_mps: Vector3
    residual_m: NonNegative  # RMS disagreement of the lengths with the model
    pairs: list[str]  # TRUCK/WINCH in the robot's order
    pair_tension_n: list[float]
    robot_hash: str = ""


# Operator requests to the coordinator. Those that act (move, jog, home, reset, tether, install) must be
# signed with a key of the site key file, like commands to a truck (``OPERATOR_WINDOW_S`` of wall clock);
# status, stop and e-stop are accepted unsigned: anyone on the site network may stop the robot.
OPERATOR_WINDOW_S = 5.0


class MoveRequest(_Body, tag="move"):
    """Move the control point in a straight line to target_m (world frame); 0 limits mean the defaults."""

    signed: ClassVar[bool] = True

    target_m: Vector3
    speed_mps: NonNegative = 0.0
    accel_mps2: NonNegative = 0.0
    jerk_mps3: NonNegative = 0.0


class ScanCapture(_Finite):
    """A scan's camera frames: the coordinator records the footprint of the robot file's ``camera`` on flat
    ground at ``ground_z_m`` in the site map every ``frame_spacing_m`` of travel while the path runs."""

    camera: Name
    frame_spacing_m: Annotated[float, msgspec.Meta(gt=0, le=1000)]
    ground_z_m: float = 0.0


class PathRequest(_Body, tag="path"):
    """Move through waypoints_m in order (each a straight segment); ``capture``: record the camera's coverage."""

    signed: ClassVar[bool] = True

    waypoints_m: list[Vector3]
    speed_mps: NonNegative = 0.0
    accel_mps2: NonNegative = 0.0
    jerk_mps3: NonNegative = 0.0
    capture: ScanCapture | None = None


class StopRequest(_Body, tag="stop_request"):
    """Controlled stop of the running move on its path."""

    reason: str = ""


class EStopRequest(_Body, tag="estop_request"):
    """Emergency stop of every truck."""

    reason: str = ""


class ResetRequest(_Body, tag="reset_request"):
    """Reset an emergency stop / faults (truck and winch empty: all)."""

    signed: ClassVar[bool] = True

    truck: str = ""
    winch: str = ""


class StatusRequest(_Body, tag="status"):
    """The coordinator's state: trucks, clocks, move, estimate."""


class JogRequest(_Body, tag="jog_request"):
    """Jog one winch at rate_mps for duration_s."""

    signed: ClassVar[bool] = True

    truck: Name
    winch: Name
    rate_mps: float
    duration_s: Annotated[float, msgspec.Meta(gt=0, le=10.0)]


class HomeRequest(_Body, tag="home_request"):
    """Declare a winch's current free length."""

    signed: ClassVar[bool] = True

    truck: Name
    winch: Name
    length_m: NonNegative


class CartesianJogRequest(_Body, tag="cartesian_jog_request"):
    """Jog the control point at velocity_mps (world frame) for duration_s: renewed while held, like a winch jog."""

    signed: ClassVar[bool] = True

    velocity_mps: Vector3
    duration_s: Annotated[float, msgspec.Meta(gt=0, le=1.0)]


class InstallRobotRequest(_Body, tag="install_robot"):
    """Switch the running coordinator to another robot model with the same pairs (a calibrated robot file)."""

    signed: ClassVar[bool] = True

    robot_toml: Annotated[str, msgspec.Meta(max_length=1_000_000)]  # the robot file's text


class TetherRequest(_Body, tag="tether_request"):
    """Lower (pay out) or raise (reel in) the end-effector's tether by length_m at up to speed_mps, or stop it."""

    signed: ClassVar[bool] = True

    action: Literal["lower", "raise", "stop"]
    length_m: NonNegative = 0.0  # > 0 for lower and raise
    speed_mps: NonNegative = 0.0  # 0: the coordinator's default tether speed


OperatorRequest = (
    MoveRequest | PathRequest | StopRequest | EStopRequest | ResetRequest | StatusRequest | JogRequest | HomeRequest
    | TetherRequest
    | InstallRobotRequest | CartesianJogRequest
)


class OperatorReply(_Body, tag="reply"):
    """The coordinator's answer: ok, or code (invalid_input, refused, ...) and a message naming what and where."""

    ok: bool
    code: str = "ok"
    message: str = ""
    move_id: str = ""
    data: dict[str, Any] = msgspec.field(default_factory=dict)


# --- daughter robots -------------------------------------------------------------------------------

# A daughter robot's survivor note: at most this many characters (as a site map note).
MAX_SIGHTING_NOTE_CHARS = 1000


class SurvivorSighting(_Finite):
    """A survivor a daughter robot senses where it is (the report's position)."""

    kind: Name  # what sensed it: "voice", "thermal", "visual", "co2", ...
    confidence: Annotated[float, msgspec.Meta(ge=0, le=1)]  # 0..1, the robot's own
    note: Annotated[str, msgspec.Meta(max_length=MAX_SIGHTING_NOTE_CHARS)] = ""


class DaughterReport(_Body, tag="daughter_report"):
    """A daughter robot's odometry on the ground, relative to the end-effector's tether point, and what it found.

    ``x_m``, ``y_m``: its position from the point on the ground below the tether point, along the site frame's
    axes (x east, y north); ``heading_rad`` counter-clockwise from east. ``time_utc_s``: when it was there, UNIX
    seconds (UTC) of the robot's clock. Signed with the site key: a report becomes a track point, a sighting a
    survivor marker on the site map.
    """

    signed: ClassVar[bool] = True

    robot: Name  # the robot's id, as registered in the site map (rdcr map robot NAME)
    time_utc_s: float
    x_m: float
    y_m: float
    heading_rad: float
    survivor: SurvivorSighting | None = None


TruckReport = Presence | Telemetry | Fault | GnssFix
AnyMessage = (Command | TruckReport | ClockRequest | ClockReply | Estimate | OperatorRequest | OperatorReply
              | DaughterReport)


def to_builtins(message: msgspec.Struct) -> dict[str, Any]:
    """A message as plain JSON-able data (for logs and ``--json`` output), ``type`` tag included."""
    return msgspec.to_builtins(message)
