"""The fleet wire protocol: key expressions, versioned messages, signing and command verification.

The one contract between the coordinator and the truck agents (docs/protocol.md is its reference for
clients in any language). Every payload is a msgpack map ``{"header", "body", "auth"}``: ``header`` is a
``Header`` (version, sender, epoch, seq, time_s), ``body`` one message tagged by its ``type`` field,
``auth`` null or ``{"key_id", "mac"}``, an HMAC-SHA256 over the key expression, key id and the exact
header and body bytes (``mac_input``). Commands to a truck must be signed; a truck checks them with a
``CommandVerifier``, which never raises and counts every rejection by reason.

Times in a command to a truck (``Header.time_s``, ``TrajectoryChunk.t0_s``, ``Authority.until_s``,
``Jog.until_s``) are in *that truck's clock*: the coordinator converts with its clock-offset estimate.
Every other message carries its sender's own clock. Units are SI and in the field names.

The stop ramp that a truck applies when its authority lapses (``Authority.ramp_s``) is part of the
contract: its functions from ``firmware_host.wire.timescale`` are re-exported here for the coordinator.
The clock service (``declare_clock_responder``) answers the coordinator's clock-sync queries.

This module imports nothing of the coordinator: both sides import it.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import re
import secrets
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

import msgspec

from firmware_host.wire.key_file import Keyring
from firmware_host.wire.timescale import MAX_CATCH_UP_S as MAX_CATCH_UP_S
from firmware_host.wire.timescale import RAMP_PEAK_SLOWDOWN as RAMP_PEAK_SLOWDOWN
from firmware_host.wire.timescale import latest_authority_s as latest_authority_s
from firmware_host.wire.timescale import path_time as path_time
from firmware_host.wire.timescale import ramp_duration_s as ramp_duration_s
from firmware_host.wire.timescale import ramp_extent_s as ramp_extent_s
from firmware_host.wire.timescale import shortest_ramp_s as shortest_ramp_s

PROTOCOL_VERSION = 1
MAC_DOMAIN = b"RDCR-MAC-1\x00"
DEFAULT_WINDOW_S = 2.0
# A pull-in ends authority this long after it is decided: the coordinator's of the trucks it can reach, and
# a truck's own when its link to the coordinator closes (the coordinator pulls the others in at the same
# moment, seeing that truck's token vanish), so both sides ramp from about the same instant.
STOP_LEAD_S = 0.05
# The shorter lead of an e-stop or a fault (with the quick ramp): the coordinator's pull-in and a truck's
# own on ``EStop`` (a no-op when the pull-in came first). Every truck that hears within it ramps from one
# instant; one that hears later catches up (``timescale.catch_up_ramp_s``: it stops where the others do).
QUICK_STOP_LEAD_S = 0.005
DEFAULT_HEARTBEAT_PERIOD_S = 0.5
MAX_CHUNK_SAMPLES = 10_000
_RETIRED_EPOCHS_KEPT = 16
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_HASH = re.compile(r"^[0-9a-f]{64}$")


class ProtocolError(ValueError):
    """A payload or key expression that does not follow the protocol; ``reason`` is a ``Reason`` value."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class Reason:
    """Why a verifier rejected a payload (the keys of ``CommandVerifier.counts``)."""

    ACCEPTED = "accepted"
    MALFORMED = "malformed"  # not msgpack, wrong schema, bad field value (NaN, out of range, ...)
    WRONG_VERSION = "wrong_version"
    WRONG_TYPE = "wrong_type"  # a valid message that is not accepted on this key
    UNSIGNED = "unsigned"
    UNKNOWN_KEY = "unknown_key"
    BAD_MAC = "bad_mac"  # forged or altered (payload, header, key expression or key id)
    STALE = "stale"  # header time outside the acceptance window
    REPLAYED = "replayed"  # sequence number not above the last accepted one of that epoch
    OLD_EPOCH = "old_epoch"  # an epoch that a newer one of the same sender has superseded


# ------------------------------------------------------------------------------------ key expressions


def check_name(value: object, what: str) -> str:
    """Return ``value`` if it is a valid site/truck/winch name for a key expression (1-64 of [A-Za-z0-9_.-])."""
    if not isinstance(value, str) or not _NAME.match(value):
        raise ProtocolError(Reason.MALFORMED, f"{what} {value!r} must be 1-64 letters, digits, '_', '.' or '-'")
    return value


TruckLeaf = Literal["command", "telemetry", "presence", "clock", "fault", "gnss"]
TRUCK_LEAVES: tuple[str, ...] = ("command", "telemetry", "presence", "clock", "fault", "gnss")


def coordinator_request_key(site: str) -> str:
    """Queryable of the coordinator: OperatorRequest -> OperatorReply."""
    return f"rdcr/{check_name(site, 'site')}/coordinator/request"


def coordinator_presence_key(site: str) -> str:
    """Liveliness token of the running coordinator."""
    return f"rdcr/{check_name(site, 'site')}/coordinator/presence"


def estimate_key(site: str) -> str:
    """Where the coordinator publishes the fused end-effector state (Estimate)."""
    return f"rdcr/{check_name(site, 'site')}/estimate"


def truck_key(site: str, truck: str, leaf: TruckLeaf) -> str:
    """``rdcr/<site>/truck/<truck>/<leaf>``; ``truck="*"`` gives the wildcard over every truck."""
    if leaf not in TRUCK_LEAVES:
        raise ProtocolError(Reason.MALFORMED, f"unknown truck key leaf {leaf!r} (one of {', '.join(TRUCK_LEAVES)})")
    name = truck if truck == "*" else check_name(truck, "truck")
    return f"rdcr/{check_name(site, 'site')}/truck/{name}/{leaf}"


def parse_truck_key(key_expr: str) -> tuple[str, str, str]:
    """``(site, truck, leaf)`` of a truck key expression; ProtocolError if it is not one."""
    parts = str(key_expr).split("/")
    if len(parts) != 5 or parts[0] != "rdcr" or parts[2] != "truck" or parts[4] not in TRUCK_LEAVES:
        raise ProtocolError(Reason.MALFORMED, f"not a truck key expression: {key_expr!r}")
    return check_name(parts[1], "site"), check_name(parts[3], "truck"), parts[4]


# ------------------------------------------------------------------------------------------ messages

Name = Annotated[str, msgspec.Meta(pattern=_NAME.pattern)]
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
            if math.isfinite(sum(value)):  # fast path: any NaN/inf makes the sum non-finite
                return None
            return next(f"{path}[{i}]" for i, item in enumerate(value) if not math.isfinite(item))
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
    epoch: Annotated[int, msgspec.Meta(ge=0, lt=2**53)]  # random per process start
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


class PathRequest(_Body, tag="path"):
    """Move through waypoints_m in order (each a straight segment)."""

    signed: ClassVar[bool] = True

    waypoints_m: list[Vector3]
    speed_mps: NonNegative = 0.0
    accel_mps2: NonNegative = 0.0
    jerk_mps3: NonNegative = 0.0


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


TruckReport = Presence | Telemetry | Fault | GnssFix
AnyMessage = Command | TruckReport | ClockRequest | ClockReply | Estimate | OperatorRequest | OperatorReply

# ------------------------------------------------------------------------------------ encoding


def new_epoch() -> int:
    """A random 53-bit epoch (exact in every language's doubles), drawn once per process start."""
    return secrets.randbits(53)


def mac_input(key_expr: str, key_id: str, header: bytes, body: bytes) -> bytes:
    """The bytes the MAC covers: domain, then length-prefixed key expression, key id, header and body."""
    key_bytes, id_bytes = key_expr.encode(), key_id.encode()
    return b"".join(
        (
            MAC_DOMAIN,
            struct.pack(">H", len(key_bytes)),
            key_bytes,
            struct.pack(">H", len(id_bytes)),
            id_bytes,
            struct.pack(">I", len(header)),
            header,
            struct.pack(">I", len(body)),
            body,
        )
    )


def compute_mac(key: bytes, key_expr: str, key_id: str, header: bytes, body: bytes) -> bytes:
    """HMAC-SHA256 of ``mac_input``."""
    return hmac.new(key, mac_input(key_expr, key_id, header, body), hashlib.sha256).digest()


_ENCODER = msgspec.msgpack.Encoder()
_ENVELOPE_DECODER = msgspec.msgpack.Decoder(Envelope)
_HEADER_DECODER = msgspec.msgpack.Decoder(Header)
_ANY_DECODER = msgspec.msgpack.Decoder(AnyMessage)


class Outbox:
    """Packs a sender's messages: header (epoch, increasing seq, time), body, and the MAC when keyed.

    Thread-safe. ``clock`` gives the header time; pass ``time_s`` to override it (a command to a truck
    carries the truck's clock). Commands without a keyring raise ProtocolError: they would be refused.
    """

    def __init__(
        self,
        sender: str,
        *,
        keyring: Keyring | None = None,
        clock: Callable[[], float] = time.time,
        epoch: int | None = None,
    ) -> None:
        self.sender = check_name(sender, "sender")
        self.keyring = keyring
        self.clock = clock
        self.epoch = new_epoch() if epoch is None else epoch
        self._seq = 0
        self._lock = threading.Lock()

    def pack(self, key_expr: str, body: msgspec.Struct, *, time_s: float | None = None) -> bytes:
        """The wire bytes of ``body`` sent on ``key_expr``."""
        if body.signed and self.keyring is None:
            raise ProtocolError(Reason.UNSIGNED, f"{type(body).__name__} must be signed: this outbox has no keyring")
        body_bytes = _ENCODER.encode(body)
        with self._lock:
            self._seq += 1
            header = Header(PROTOCOL_VERSION, self.sender, self.epoch, self._seq,
                            self.clock() if time_s is None else time_s)
        header_bytes = _ENCODER.encode(header)
        auth = None
        if self.keyring is not None:
            key_id = self.keyring.active_id
            auth = Auth(key_id, compute_mac(self.keyring.active_key, key_expr, key_id, header_bytes, body_bytes))
        return _ENCODER.encode(Envelope(msgspec.Raw(header_bytes), msgspec.Raw(body_bytes), auth))


@dataclass(frozen=True)
class Message:
    """A decoded payload."""

    key_expr: str
    header: Header
    body: Any
    key_id: str | None  # None: unsigned (or the signature was not checked)


def _payload_bytes(payload: Any) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, bytearray | memoryview):
        return bytes(payload)
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes):
        return to_bytes()
    raise ProtocolError(Reason.MALFORMED, f"payload is {type(payload).__name__}, not bytes")


def _decode_envelope(payload: Any) -> tuple[Envelope, bytes, bytes]:
    try:
        envelope = _ENVELOPE_DECODER.decode(_payload_bytes(payload))
    except (msgspec.DecodeError, msgspec.ValidationError) as error:
        raise ProtocolError(Reason.MALFORMED, f"envelope: {error}") from None
    return envelope, bytes(envelope.header), bytes(envelope.body)


def _decode_header(header_bytes: bytes) -> Header:
    try:
        header = _HEADER_DECODER.decode(header_bytes)
    except (msgspec.DecodeError, msgspec.ValidationError) as error:
        raise ProtocolError(Reason.MALFORMED, f"header: {error}") from None
    if header.version != PROTOCOL_VERSION:
        raise ProtocolError(
            Reason.WRONG_VERSION, f"protocol version {header.version} from {header.sender}, expected {PROTOCOL_VERSION}"
        )
    return header


def _decode_body(body_bytes: bytes, expected: Any) -> Any:
    try:
        body = _ANY_DECODER.decode(body_bytes)
    except (msgspec.DecodeError, msgspec.ValidationError) as error:
        raise ProtocolError(Reason.MALFORMED, f"body: {error}") from None
    allowed = getattr(expected, "__args__", (expected,))
    if not isinstance(body, allowed):
        names = ", ".join(t.__struct_config__.tag for t in allowed)
        raise ProtocolError(Reason.WRONG_TYPE, f"a {body.__struct_config__.tag!r} message is not one of: {names}")
    return body


def unpack(payload: Any, key_expr: str, expected: Any = AnyMessage) -> Message:
    """Decode (without checking any signature) a payload received on ``key_expr``; ProtocolError if invalid.

    For reports, replies and estimates; commands go through ``CommandVerifier``.
    """
    _, header_bytes, body_bytes = _decode_envelope(payload)
    header = _decode_header(header_bytes)
    body = _decode_body(body_bytes, expected)
    return Message(str(key_expr), header, body, None)


# ------------------------------------------------------------------------------------ verification


@dataclass(frozen=True)
class Verdict:
    """The outcome of checking one payload: accepted with its message, or a Reason and a detail."""

    accepted: bool
    reason: str
    detail: str = ""
    message: Message | None = None


@dataclass
class _SenderState:
    epoch: int
    last_seq: int
    retired: deque[int]


class CommandVerifier:
    """The truck's gate for commands: signature, freshness, replay, schema; never raises, counts rejections.

    A command is accepted when its MAC checks with a key of the keyring, its header time is within
    ``window_s`` of ``clock()`` (the truck's clock), and its (epoch, seq) is new: a higher seq in the
    sender's current epoch, or an epoch never seen (a restarted sender), which retires the previous one.
    """

    def __init__(
        self,
        keyring: Keyring,
        *,
        clock: Callable[[], float] = time.time,
        window_s: float = DEFAULT_WINDOW_S,
        expected: Any = Command,
    ) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.keyring = keyring
        self.clock = clock
        self.window_s = window_s
        self.expected = expected
        self.counts: Counter[str] = Counter()
        self._senders: dict[str, _SenderState] = {}
        self._lock = threading.Lock()

    @property
    def rejected(self) -> int:
        """Total rejected payloads."""
        return sum(count for reason, count in self.counts.items() if reason != Reason.ACCEPTED)

    def verify(self, payload: Any, key_expr: str) -> Verdict:
        """Check one payload received on ``key_expr``; the verdict is counted under its reason."""
        try:
            message = self._check(payload, str(key_expr))
        except ProtocolError as error:
            verdict = Verdict(False, error.reason, error.detail)
        except Exception as error:  # a subscriber callback must never raise
            verdict = Verdict(False, Reason.MALFORMED, f"unexpected {type(error).__name__}: {error}")
        else:
            verdict = Verdict(True, Reason.ACCEPTED, "", message)
        with self._lock:
            self.counts[verdict.reason] += 1
        return verdict

    def _check(self, payload: Any, key_expr: str) -> Message:
        envelope, header_bytes, body_bytes = _decode_envelope(payload)
        if envelope.auth is None:
            raise ProtocolError(Reason.UNSIGNED, "command carries no signature")
        key = self.keyring.keys.get(envelope.auth.key_id)
        if key is None:
            raise ProtocolError(Reason.UNKNOWN_KEY, f"key id {envelope.auth.key_id!r} is not in {self.keyring.source}")
        expected_mac = compute_mac(key, key_expr, envelope.auth.key_id, header_bytes, body_bytes)
        if not hmac.compare_digest(expected_mac, envelope.auth.mac):
            raise ProtocolError(Reason.BAD_MAC, f"signature does not match (key id {envelope.auth.key_id!r})")
        header = _decode_header(header_bytes)
        body = _decode_body(body_bytes, self.expected)
        age_s = self.clock() - header.time_s
        if abs(age_s) > self.window_s:
            raise ProtocolError(
                Reason.STALE,
                f"header time is {age_s:+.3f} s from now (window +-{self.window_s} s), from {header.sender}",
            )
        self._accept_sequence(header)
        return Message(key_expr, header, body, envelope.auth.key_id)

    def _accept_sequence(self, header: Header) -> None:
        with self._lock:
            state = self._senders.get(header.sender)
            if state is None:
                retired: deque[int] = deque(maxlen=_RETIRED_EPOCHS_KEPT)
                self._senders[header.sender] = _SenderState(header.epoch, header.seq, retired)
                return
            if header.epoch == state.epoch:
                if header.seq <= state.last_seq:
                    raise ProtocolError(
                        Reason.REPLAYED, f"seq {header.seq} from {header.sender} is not above {state.last_seq}"
                    )
                state.last_seq = header.seq
                return
            if header.epoch in state.retired:
                raise ProtocolError(Reason.OLD_EPOCH, f"epoch {header.epoch} of {header.sender} was superseded")
            state.retired.append(state.epoch)
            state.epoch, state.last_seq = header.epoch, header.seq


def to_builtins(message: msgspec.Struct) -> dict[str, Any]:
    """A message as plain JSON-able data (for logs and ``--json`` output), ``type`` tag included."""
    return msgspec.to_builtins(message)


# ------------------------------------------------------------------------------------ clock service


def clock_reply(payload: Any, key_expr: str, outbox: Outbox, t2_s: float, clock: Callable[[], float]) -> bytes:
    """The ClockReply to a ClockRequest payload received at ``t2_s``; t3 is read from ``clock`` last.

    ProtocolError if the request is invalid.
    """
    request = unpack(payload, key_expr, ClockRequest).body
    body_t3 = clock()
    return outbox.pack(key_expr, ClockReply(t1_s=request.t1_s, t2_s=t2_s, t3_s=body_t3), time_s=body_t3)


def declare_clock_responder(session: Any, key_expr: str, clock: Callable[[], float], outbox: Outbox) -> Any:
    """Declare the truck's clock queryable on a Zenoh ``session``; returns the queryable (undeclare to stop).

    Invalid queries get an error reply naming the problem; the callback never raises.
    """
    def answer(query: Any) -> None:
        t2_s = clock()
        try:
            query.reply(key_expr, clock_reply(query.payload, key_expr, outbox, t2_s, clock))
        except ProtocolError as error:
            query.reply_err(str(error))

    return session.declare_queryable(key_expr, answer)
