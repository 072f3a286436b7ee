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
contract (``timescale``). The clock service (``declare_clock_responder``) answers the coordinator's
clock-sync queries. The site key file (``key_file``) and the transport rules (``transport``: explicit
endpoints, no multicast) complete what both sides share.

Modules: ``errors`` (ProtocolError, Reason), ``key_expressions``, ``messages``, ``codec`` (envelope,
header sequence, MAC), ``verifier`` (CommandVerifier), ``clock_responder``, ``timescale``, ``key_file``,
``transport``. This package re-exports the names of the first six and of ``timescale`` that a client
uses (``from firmware_host import wire as p``); it imports nothing of the coordinator: both sides
import it.
"""


from firmware_host.wire.clock_responder import clock_reply as clock_reply
from firmware_host.wire.clock_responder import declare_clock_responder as declare_clock_responder
from firmware_host.wire.codec import MAC_DOMAIN as MAC_DOMAIN
from firmware_host.wire.codec import EpochStore as EpochStore
from firmware_host.wire.codec import Message as Message
from firmware_host.wire.codec import Outbox as Outbox
from firmware_host.wire.codec import compute_mac as compute_mac
from firmware_host.wire.codec import mac_input as mac_input
from firmware_host.wire.codec import new_epoch as new_epoch
from firmware_host.wire.codec import next_epoch as next_epoch
from firmware_host.wire.codec import unpack as unpack
from firmware_host.wire.errors import ProtocolError as ProtocolError
from firmware_host.wire.errors import Reason as Reason
from firmware_host.wire.key_expressions import NAME as NAME
from firmware_host.wire.key_expressions import TRUCK_LEAVES as TRUCK_LEAVES
from firmware_host.wire.key_expressions import TruckLeaf as TruckLeaf
from firmware_host.wire.key_expressions import check_name as check_name
from firmware_host.wire.key_expressions import coordinator_presence_key as coordinator_presence_key
from firmware_host.wire.key_expressions import coordinator_request_key as coordinator_request_key
from firmware_host.wire.key_expressions import daughter_report_key as daughter_report_key
from firmware_host.wire.key_expressions import estimate_key as estimate_key
from firmware_host.wire.key_expressions import parse_daughter_report_key as parse_daughter_report_key
from firmware_host.wire.key_expressions import parse_truck_key as parse_truck_key
from firmware_host.wire.key_expressions import truck_key as truck_key
from firmware_host.wire.messages import DEFAULT_HEARTBEAT_PERIOD_S as DEFAULT_HEARTBEAT_PERIOD_S
from firmware_host.wire.messages import DEFAULT_TELEMETRY_MAX_AGE_S as DEFAULT_TELEMETRY_MAX_AGE_S
from firmware_host.wire.messages import MAX_AUTHORITY_AHEAD_S as MAX_AUTHORITY_AHEAD_S
from firmware_host.wire.messages import MAX_CHUNK_SAMPLES as MAX_CHUNK_SAMPLES
from firmware_host.wire.messages import MAX_PAYLOAD_BYTES as MAX_PAYLOAD_BYTES
from firmware_host.wire.messages import OPERATOR_WINDOW_S as OPERATOR_WINDOW_S
from firmware_host.wire.messages import PROTOCOL_VERSION as PROTOCOL_VERSION
from firmware_host.wire.messages import QUICK_STOP_LEAD_S as QUICK_STOP_LEAD_S
from firmware_host.wire.messages import RUNNING_MODE as RUNNING_MODE
from firmware_host.wire.messages import STOP_LEAD_S as STOP_LEAD_S
from firmware_host.wire.messages import AnyMessage as AnyMessage
from firmware_host.wire.messages import Auth as Auth
from firmware_host.wire.messages import Authority as Authority
from firmware_host.wire.messages import CartesianJogRequest as CartesianJogRequest
from firmware_host.wire.messages import ClockReply as ClockReply
from firmware_host.wire.messages import ClockRequest as ClockRequest
from firmware_host.wire.messages import Command as Command
from firmware_host.wire.messages import DaughterReport as DaughterReport
from firmware_host.wire.messages import Envelope as Envelope
from firmware_host.wire.messages import Estimate as Estimate
from firmware_host.wire.messages import EStop as EStop
from firmware_host.wire.messages import EStopRequest as EStopRequest
from firmware_host.wire.messages import Fault as Fault
from firmware_host.wire.messages import GnssFix as GnssFix
from firmware_host.wire.messages import Header as Header
from firmware_host.wire.messages import Hold as Hold
from firmware_host.wire.messages import Home as Home
from firmware_host.wire.messages import HomeRequest as HomeRequest
from firmware_host.wire.messages import InstallRobotRequest as InstallRobotRequest
from firmware_host.wire.messages import Jog as Jog
from firmware_host.wire.messages import JogBy as JogBy
from firmware_host.wire.messages import JogRequest as JogRequest
from firmware_host.wire.messages import ModelHash as ModelHash
from firmware_host.wire.messages import MoveRequest as MoveRequest
from firmware_host.wire.messages import Name as Name
from firmware_host.wire.messages import NonNegative as NonNegative
from firmware_host.wire.messages import OperatorReply as OperatorReply
from firmware_host.wire.messages import OperatorRequest as OperatorRequest
from firmware_host.wire.messages import PathRequest as PathRequest
from firmware_host.wire.messages import Positive as Positive
from firmware_host.wire.messages import Presence as Presence
from firmware_host.wire.messages import Reset as Reset
from firmware_host.wire.messages import ResetRequest as ResetRequest
from firmware_host.wire.messages import ScanCapture as ScanCapture
from firmware_host.wire.messages import SetModel as SetModel
from firmware_host.wire.messages import StatusRequest as StatusRequest
from firmware_host.wire.messages import Stop as Stop
from firmware_host.wire.messages import StopRequest as StopRequest
from firmware_host.wire.messages import SurvivorSighting as SurvivorSighting
from firmware_host.wire.messages import Telemetry as Telemetry
from firmware_host.wire.messages import TetherRequest as TetherRequest
from firmware_host.wire.messages import TrajectoryChunk as TrajectoryChunk
from firmware_host.wire.messages import TruckReport as TruckReport
from firmware_host.wire.messages import Vector3 as Vector3
from firmware_host.wire.messages import WinchLimits as WinchLimits
from firmware_host.wire.messages import WinchTelemetry as WinchTelemetry
from firmware_host.wire.messages import to_builtins as to_builtins
from firmware_host.wire.timescale import MAX_CATCH_UP_S as MAX_CATCH_UP_S
from firmware_host.wire.timescale import RAMP_PEAK_SLOWDOWN as RAMP_PEAK_SLOWDOWN
from firmware_host.wire.timescale import latest_authority_s as latest_authority_s
from firmware_host.wire.timescale import path_time as path_time
from firmware_host.wire.timescale import ramp_duration_s as ramp_duration_s
from firmware_host.wire.timescale import ramp_extent_s as ramp_extent_s
from firmware_host.wire.timescale import shortest_ramp_s as shortest_ramp_s
from firmware_host.wire.verifier import DEFAULT_WINDOW_S as DEFAULT_WINDOW_S
from firmware_host.wire.verifier import CommandVerifier as CommandVerifier
from firmware_host.wire.verifier import Verdict as Verdict
