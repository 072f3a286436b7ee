"""An emulated CiA 402 winch drive on any python-can bus.

``EmulatedDrive`` is the drive: NMT (boot-up, heartbeat producer and consumer), an SDO server
(expedited and segmented) over an object dictionary read from an EDS file, PDOs mapped over
SDO, TPDOs by transmission type, the CiA 402 power state machine, cyclic synchronous position with a motor
model (speed and acceleration limits, following-error fault; the shaft moves linearly from one SYNC's
target to the next over the interpolation period 0x60C2, so it lags the targets by one period and is
never a staircase), homing (methods 35/37 and 17), quick stop, a holding brake, warnings (statusword
bit 7) and EMCY on every fault.

The drive is the one a *drive profile* (``firmware_host.drive_profile``) describes, on the EDS it is given:
the profile says who holds the brake (the master through 0x60FE:01, or the drive itself), what 0x60FE:01 is
at power-on, where the position after homing comes from (0x607C or a manufacturer's home position, and its
sign), which object bounds the speed and which keeps the homing token. Without a profile it is the
``rdcr-emulated`` drive.

Units: the shaft is kept in encoder increments. Every object in position units (positions, velocities,
accelerations, PDO values) is converted by position units per increment, (0x6092:01/0x6092:02) /
(0x6091:01/0x6091:02) / (0x608F:01/0x608F:02), each ratio 1 where the EDS lacks it. The attributes the
plant and the world use (``motor_counts``, ``position_counts``, ``shaft_counts``, ``velocity_counts_s`` and
``MotorParams``) are in position units, which the agent checks at boot to be the truck file's counts (its
``counts_per_rev``); ``motor_increments`` is the shaft in increments. With the shipped EDS files' default
scaling a position unit is one increment. Torque is per mille of the rated torque (0x6076): the drive knows
nothing of cables. The torque it reports is the load torque that a plant or a test sets with
``set_load_torque``.

``DriveHost`` owns one bus and runs the drives on it in one thread (receive, dispatch, tick).
Outgoing frames pass through the host's ``hil.drives.faults.FrameFaults`` (drops, delays, silence).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import canopen

from firmware_host.can import cia402 as od
from firmware_host.can.cia402 import State
from firmware_host.drive_profile import DriveProfile, load_profile
from hil.drives.faults import FrameFaults
from hil.links.slcan_pty import SlcanPtyBus

log = logging.getLogger(__name__)

EDS_PATH = Path(__file__).with_name("rdcr_drive.eds")
DEFAULT_PROFILE = "rdcr-emulated"

NMT_PRE_OPERATIONAL = 0x7F
NMT_OPERATIONAL = 0x05
NMT_STOPPED = 0x04
NMT_BOOTUP = 0x00

SDO_ABORT_UNKNOWN_COMMAND = 0x05040001
SDO_ABORT_READ_ONLY = 0x06010002
SDO_ABORT_NO_OBJECT = 0x06020000
SDO_ABORT_NOT_MAPPABLE = 0x06040041
SDO_ABORT_PDO_TOO_LONG = 0x06040042
SDO_ABORT_LENGTH = 0x06070010
SDO_ABORT_NO_SUBINDEX = 0x06090011
SDO_ABORT_RANGE = 0x06090030
SDO_ABORT_TOO_HIGH = 0x06090031
SDO_ABORT_TOO_LOW = 0x06090032
SDO_ABORT_STATE = 0x08000022

# The CiA 402 default of 0x6007 (abort connection option code): a drive without the object faults when its
# heartbeat consumer times out.
DEFAULT_ABORT_CONNECTION_OPTION = od.ABORT_CONNECTION_FAULT
# The objects of the position scaling: numerator and denominator of each ratio.
_SCALING_INDICES = (od.POSITION_ENCODER_RESOLUTION, od.GEAR_RATIO, od.FEED_CONSTANT)
# CiA 301, 7.5.2.2 (object 0x1001, error register): bit 0 "generic error" is set whenever an error is present;
# bit 1 current, bit 2 voltage, bit 3 temperature (EMCY codes 0x2xxx, 0x3xxx, 0x4xxx of CiA 301's table
# 21) and bit 4 communication (0x81xx) name its kind as well.
_ERROR_REGISTER_GENERIC = 1 << 0
_ERROR_REGISTER_KIND = {0x2: 1 << 1, 0x3: 1 << 2, 0x4: 1 << 3}
_ERROR_REGISTER_COMMUNICATION = 1 << 4
# CiA 402 statusword bit 7, warning: a condition the drive reports and keeps working through.
SW_WARNING = 1 << 7

Send = Callable[[can.Message], None]


@functools.cache
def default_profile() -> DriveProfile:
    """The profile of a drive created without one: the HIL's own emulated drive."""
    return load_profile(DEFAULT_PROFILE, Path.cwd())


def error_register(fault_code: int) -> int:
    """The error register (0x1001) while ``fault_code`` is the drive's error (0: none)."""
    if not fault_code:
        return 0
    register = _ERROR_REGISTER_GENERIC | _ERROR_REGISTER_KIND.get(fault_code >> 12, 0)
    if fault_code >> 8 == 0x81:
        register |= _ERROR_REGISTER_COMMUNICATION
    return register


@dataclasses.dataclass
class MotorParams:
    """Physical limits of the emulated motor and the world around it, in the drive's position units (the truck
    file's counts) except the encoder's own step."""

    max_accel_counts_s2: float = 2.0e7
    encoder_step_increments: int = 1  # the encoder's resolution: the reported position moves by this many
    payout_sign: int = -1  # sign of the count change when the load pulls cable off an unbraked drum
    drop_speed_counts_s: float = 20000.0
    negative_switch_counts: float | None = None  # motor position at or below which 0x60FD bit 0 is on
    homing_max_travel_counts: float = 5.0e6
    serial_number: int = 1


@dataclasses.dataclass
class _SdoTransfer:
    index: int
    subindex: int
    upload: bool
    data: bytearray
    toggle: int = 0


class EmulatedDrive:
    """One CiA 402 drive: feed it frames with ``on_frame`` and time with ``tick``."""

    def __init__(self, node_id: int, send: Send, params: MotorParams | None = None,
                 eds_path: Path = EDS_PATH, now_s: float | None = None,
                 profile: DriveProfile | None = None) -> None:
        self.node_id = node_id
        self.params = params or MotorParams()
        self.profile = profile or default_profile()
        self._send = send
        self._od = canopen.import_od(str(eds_path), node_id)
        self._lock = threading.RLock()
        self._depth = 0  # nesting of ``_locked``
        self._outbox: list[can.Message] = []  # frames emitted under the lock, sent once it is released
        self._values: dict[tuple[int, int], int | str] = {}
        self._vars: dict[tuple[int, int], canopen.objectdictionary.ODVariable] = {}  # the OD's, looked up once
        self._shaft_inc = 0.0  # true shaft position, encoder increments
        self._offset_inc = 0.0  # reported position = quantized shaft + offset (encoder reference), increments
        self._velocity_inc_s = 0.0
        self._units = 1.0  # position units per encoder increment (0x608F, 0x6091, 0x6092)
        self.load_torque_permille = 0
        self.sto_active = False
        self.jammed = False  # shaft mechanically stuck (fault injection)
        self.fault_code = od.EMCY_NO_ERROR
        self.warning_code: int | None = None  # a warning present (statusword bit 7), its EMCY code
        self._power_on(time.monotonic() if now_s is None else now_s)
        self._flush()

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """The drive's lock; the frames emitted meanwhile go out after the outermost release, so that no
        other thread (the plant reading the shaft) waits on this drive while a frame is being written."""
        with self._lock:
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1
                outermost = self._depth == 0
                frames, self._outbox = (self._outbox, []) if outermost else ([], self._outbox)
        for frame in frames:
            self._send(frame)

    def _flush(self) -> None:
        frames, self._outbox = self._outbox, []
        for frame in frames:
            self._send(frame)

    # --- power and NMT ------------------------------------------------------------------------
    def _power_on(self, now_s: float) -> None:
        self._reset_values(lambda index: True)
        self._update_units()
        self._offset_inc = -self._quantized_shaft_inc()  # incremental encoder: 0 at power-on
        self._values[(od.IDENTITY, 4)] = self.params.serial_number
        if (od.DIGITAL_OUTPUTS, 1) in self._values:  # bit 0 at power-on as the profile says, whatever the EDS
            outputs = int(self._values[(od.DIGITAL_OUTPUTS, 1)]) & ~od.DO_BRAKE_ENGAGED
            self._values[(od.DIGITAL_OUTPUTS, 1)] = outputs | (
                od.DO_BRAKE_ENGAGED if self.profile.brake_engaged_at_power_on else 0)
        self._state = State.SWITCH_ON_DISABLED
        self._last_controlword = 0
        self._homing: _Homing | None = None
        self.homed = False  # homed since power-on: software limits apply
        self._limited = False  # the last CSP target was clamped at 0x607D (statusword bit 11)
        self._fe_since_s: float | None = None
        self._demand_inc = self._position_inc()
        self._moved_s = self._segment_end_s = now_s  # CSP interpolation: shaft moved up to, segment ends at
        self._boot(now_s)
        if self.warning_code is not None:  # the condition outlasts the power cycle: the drive reports it again
            self._emcy(self.warning_code)

    def _reset_values(self, selected: Callable[[int], bool]) -> None:
        for index, obj in self._od.items():
            if not isinstance(index, int) or not selected(index):
                continue
            variables = obj.values() if hasattr(obj, "subindices") else [obj]
            for var in variables:
                default = var.default if var.default is not None else 0
                self._values[(index, var.subindex)] = default

    def _boot(self, now_s: float) -> None:
        self.nmt_state = NMT_PRE_OPERATIONAL
        self._sdo: _SdoTransfer | None = None
        self._last_tick_s = now_s
        self._next_heartbeat_s = now_s
        self._consumer_last_s: float | None = None
        self._sync_count = 0
        self._tpdo_sent: dict[int, tuple[bytes, float]] = {}  # per TPDO: the last data sent, and when
        self._emit(0x700 + self.node_id, bytes([NMT_BOOTUP]))

    def power_cycle(self, now_s: float | None = None) -> None:
        """Switch the drive off and on: the encoder reference is lost, the shaft stays where it is."""
        with self._locked():
            self._velocity_inc_s = 0.0
            self.fault_code = od.EMCY_NO_ERROR
            self._power_on(time.monotonic() if now_s is None else now_s)

    def _nmt_command(self, command: int, now_s: float) -> None:
        if command == 0x01:
            self.nmt_state = NMT_OPERATIONAL
        elif command == 0x02:
            self.nmt_state = NMT_STOPPED
        elif command == 0x80:
            self.nmt_state = NMT_PRE_OPERATIONAL
        elif command == 0x81:
            self.power_cycle(now_s)
        elif command == 0x82:  # reset communication: application (position, token) is kept
            self._reset_values(lambda index: 0x1000 <= index < 0x2000)
            self._values[(od.IDENTITY, 4)] = self.params.serial_number
            self._boot(now_s)

    # --- object access ------------------------------------------------------------------------
    def _var(self, index: int, subindex: int) -> canopen.objectdictionary.ODVariable:
        var = self._vars.get((index, subindex))
        if var is None:
            var = self._vars[(index, subindex)] = self._lookup_var(index, subindex)
        return var

    def _lookup_var(self, index: int, subindex: int) -> canopen.objectdictionary.ODVariable:
        if index not in self._od:
            raise _SdoAbort(SDO_ABORT_NO_OBJECT)
        obj = self._od[index]
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            if subindex != 0:
                raise _SdoAbort(SDO_ABORT_NO_SUBINDEX)
            return obj
        if subindex not in obj:
            raise _SdoAbort(SDO_ABORT_NO_SUBINDEX)
        return obj[subindex]

    def has(self, index: int, subindex: int = 0) -> bool:
        """Whether the drive's EDS has the object."""
        return (index, subindex) in self._values

    def read(self, index: int, subindex: int = 0) -> int | str:
        """Current value of an object (the drive's own view, for tests and the world)."""
        with self._locked():
            self._refresh_actuals()
            return self._values[(index, subindex)]

    def _value(self, index: int, subindex: int, default: int) -> int:
        """An object's value as an integer, ``default`` where the EDS lacks it."""
        return int(self._values.get((index, subindex), default))

    def _read_bytes(self, index: int, subindex: int, refresh: bool = True) -> bytes:
        var = self._var(index, subindex)
        if refresh:
            self._refresh_actuals()
        return var.encode_raw(self._values[(index, subindex)])

    def _write_bytes(self, index: int, subindex: int, data: bytes, now_s: float) -> None:
        var = self._var(index, subindex)
        if not var.writable:
            raise _SdoAbort(SDO_ABORT_READ_ONLY)
        if var.data_type in var.STRUCT_TYPES and len(data) != len(var) // 8:
            raise _SdoAbort(SDO_ABORT_LENGTH)
        value = var.decode_raw(bytes(data))
        if var.max is not None and isinstance(value, int) and value > var.max:  # the EDS's HighLimit
            raise _SdoAbort(SDO_ABORT_TOO_HIGH)
        if var.min is not None and isinstance(value, int) and value < var.min:  # its LowLimit
            raise _SdoAbort(SDO_ABORT_TOO_LOW)
        self._write_value(index, subindex, value, now_s)

    def _write_value(self, index: int, subindex: int, value: int | str, now_s: float) -> None:
        if od.RPDO_MAP <= index < od.RPDO_MAP + 0x200 or od.TPDO_MAP <= index < od.TPDO_MAP + 0x200:
            self._check_mapping(index, subindex, int(value))
        if index == od.INTERPOLATION_PERIOD and subindex == 1 and int(value) == 0:
            raise _SdoAbort(SDO_ABORT_RANGE)
        if index in _SCALING_INDICES and subindex in (1, 2) and int(value) == 0:
            raise _SdoAbort(SDO_ABORT_RANGE)  # a ratio with a zero has no meaning
        self._values[(index, subindex)] = value
        if index == od.CONTROLWORD:
            self._on_controlword(int(value), now_s)
        elif index == od.MODES_OF_OPERATION:
            self._values[(od.MODES_DISPLAY, 0)] = value
        elif index == self.profile.position_token_index and self.fault_code == od.EMCY_ENCODER:
            self._values[(index, 0)] = 0  # no reference while the encoder has lost position
        elif index in _SCALING_INDICES:
            self._update_units()

    def _check_mapping(self, index: int, subindex: int, value: int) -> None:
        if subindex == 0:
            total_bits = sum(self._values[(index, s)] & 0xFF for s in range(1, value + 1))
            if value > 8 or total_bits > 64:
                raise _SdoAbort(SDO_ABORT_PDO_TOO_LONG)
            return
        if value == 0:
            return
        mapped = self._var(value >> 16, (value >> 8) & 0xFF)
        if not mapped.pdo_mappable or len(mapped) != value & 0xFF:
            raise _SdoAbort(SDO_ABORT_NOT_MAPPABLE)

    # --- units --------------------------------------------------------------------------------
    def _ratio(self, index: int) -> float:
        numerator, denominator = self._value(index, 1, 1), self._value(index, 2, 1)
        return numerator / denominator if numerator and denominator else 1.0

    def _update_units(self) -> None:
        feed, gear, encoder = (self._ratio(index) for index in
                               (od.FEED_CONSTANT, od.GEAR_RATIO, od.POSITION_ENCODER_RESOLUTION))
        self._units = feed / gear / encoder

    @property
    def units_per_increment(self) -> float:
        """Position units per encoder increment: (feed / shaft rev) / (motor revs / shaft rev) / (increments /
        motor rev)."""
        return self._units

    def _quantized_shaft_inc(self) -> float:
        step = self.params.encoder_step_increments
        return round(self._shaft_inc / step) * step

    def _position_inc(self) -> float:
        """The position the encoder reports, in increments: the shaft to the encoder's step, plus its reference."""
        return self._quantized_shaft_inc() + self._offset_inc

    @property
    def motor_increments(self) -> float:
        """The true shaft position in encoder increments."""
        return self._shaft_inc

    @property
    def motor_counts(self) -> float:
        """The true shaft position in position units (what the plant moves and reads)."""
        return self._shaft_inc * self._units

    @motor_counts.setter
    def motor_counts(self, counts: float) -> None:
        self._shaft_inc = counts / self._units

    @property
    def velocity_counts_s(self) -> float:
        """The shaft's speed in position units per second."""
        return self._velocity_inc_s * self._units

    @property
    def position_counts(self) -> int:
        """Reported (quantized) position, position units (0x6064)."""
        return round(self._position_inc() * self._units)

    @property
    def state(self) -> State:
        return self._state

    @property
    def token(self) -> int:
        """The homing token the profile keeps in a manufacturer object (0: none, or no such object)."""
        index = self.profile.position_token_index
        return 0 if index is None else self._value(index, 0, 0)

    def _clear_token(self) -> None:
        index = self.profile.position_token_index
        if index is not None and (index, 0) in self._values:
            self._values[(index, 0)] = 0

    @property
    def drive_holds_brake(self) -> bool:
        """Whether the drive manages its brake (profile ``brake.control = "drive"``, or a 0x60FE:02 mask that
        leaves the brake output to the drive, as CiA 402 says) rather than following 0x60FE:01 bit 0."""
        if self.profile.brake_control == "drive" or (od.DIGITAL_OUTPUTS, 1) not in self._values:
            return True
        return not self._value(od.DIGITAL_OUTPUTS, 2, od.DO_BRAKE_ENGAGED) & od.DO_BRAKE_ENGAGED

    @property
    def brake_engaged(self) -> bool:
        """Whether the holding brake holds. A drive that manages its brake applies it whenever torque is off and
        releases it with torque on. Otherwise 0x60FE:01 bit 0 sets it (a released brake with torque off lets
        the load pay the cable out), and a drive in FAULT at standstill holds it whatever the master says."""
        if self.drive_holds_brake:
            return not self._torque_on()
        set_by_master = bool(self._value(od.DIGITAL_OUTPUTS, 1, od.DO_BRAKE_ENGAGED) & od.DO_BRAKE_ENGAGED)
        return set_by_master or (
            self._state in (State.FAULT, State.FAULT_REACTION_ACTIVE) and self._velocity_inc_s == 0.0
        )

    def _torque_on(self) -> bool:
        return self._state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE)

    def _refresh_actuals(self) -> None:
        v = self._values
        units = self._units
        word = od.STATUSWORD_BITS[self._state] | (1 << 9)  # bit 9: remote
        if self._state is not State.SWITCH_ON_DISABLED and self._state is not State.FAULT:
            word |= 1 << 4  # voltage enabled
        if self.warning_code is not None:
            word |= SW_WARNING
        word |= self._mode_status_bits()
        v[(od.STATUSWORD, 0)] = word
        position_inc = self._position_inc()
        v[(od.POSITION_ACTUAL, 0)] = round(position_inc * units)
        v[(od.VELOCITY_ACTUAL, 0)] = int(self._velocity_inc_s * units)
        torque = self.load_torque_permille if self._torque_on() else 0
        v[(od.TORQUE_ACTUAL, 0)] = max(-32768, min(32767, int(torque)))
        v[(od.FOLLOWING_ERROR_ACTUAL, 0)] = round((self._demand_inc - position_inc) * units)
        v[(od.ERROR_CODE, 0)] = self.fault_code
        v[(od.ERROR_REGISTER, 0)] = error_register(self.fault_code)
        inputs = od.DI_INTERLOCK if self.sto_active else 0
        switch = self.params.negative_switch_counts
        if switch is not None and self.motor_counts <= switch:
            inputs |= od.DI_NEGATIVE_LIMIT
        v[(od.DIGITAL_INPUTS, 0)] = inputs

    def _mode_status_bits(self) -> int:
        mode = int(self._values[(od.MODES_DISPLAY, 0)])
        if mode == od.MODE_HOMING and self._homing is not None:
            return self._homing.status_bits
        if mode == od.MODE_CSP and self._state is State.OPERATION_ENABLED:
            follows = not (self.brake_engaged or self.jammed)  # bit 12: follows the target (0: ignored)
            return (od.SW_CSP_FOLLOWING if follows else 0) | (od.SW_INTERNAL_LIMIT if self._limited else 0)
        return 0

    # --- CiA 402 state machine ----------------------------------------------------------------
    def _on_controlword(self, word: int, now_s: float) -> None:
        rising = word & ~self._last_controlword
        self._last_controlword = word
        s = self._state
        if s is State.FAULT:
            if rising & od.CW_FAULT_RESET and not self.sto_active:
                self.fault_code = od.EMCY_NO_ERROR
                self._state = State.SWITCH_ON_DISABLED
                self._emcy(od.EMCY_NO_ERROR)
            return
        if s is State.FAULT_REACTION_ACTIVE:
            return
        disable_voltage = not word & 0x02
        quick_stop = not disable_voltage and not word & 0x04
        command = word & 0x8F
        if disable_voltage:
            self._state = State.SWITCH_ON_DISABLED
        elif s is State.OPERATION_ENABLED and quick_stop:
            # 0x605A = 0 (or a manufacturer's negative code): disable the drive function, the shaft coasts
            self._state = State.QUICK_STOP_ACTIVE if self._quick_stop_option() > 0 else State.SWITCH_ON_DISABLED
        elif quick_stop:
            self._state = State.SWITCH_ON_DISABLED
        elif s is State.QUICK_STOP_ACTIVE:
            if command == od.CW_ENABLE_OPERATION and self._quick_stop_option() >= 5 \
                    and self._velocity_inc_s == 0.0:
                self._enter_enabled()
        elif command == od.CW_SHUTDOWN:
            if s in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED):
                self._state = State.READY_TO_SWITCH_ON
        elif command == od.CW_SWITCH_ON:
            if s in (State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED):
                self._state = State.SWITCHED_ON
        elif command == od.CW_ENABLE_OPERATION and s in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
            self._enter_enabled()
        if self._state is State.OPERATION_ENABLED and rising & od.CW_HOMING_START \
                and int(self._values[(od.MODES_DISPLAY, 0)]) == od.MODE_HOMING:
            self._homing = _Homing(int(self._values[(od.HOMING_METHOD, 0)]), self._shaft_inc)

    @property
    def _sto_code(self) -> int:
        """The EMCY code this drive's family sends for safe torque off (the profile's first)."""
        return self.profile.sto_emcy[0][0] if self.profile.sto_emcy else od.EMCY_STO

    def _enter_enabled(self) -> None:
        if self.sto_active:
            self._fault(self._sto_code)
            return
        self._state = State.OPERATION_ENABLED
        self._demand_inc = self._position_inc()
        self._values[(od.TARGET_POSITION, 0)] = self.position_counts
        self._fe_since_s = None

    def _fault(self, code: int) -> None:
        """Enter fault reaction (quick-stop ramp, then FAULT with the brake forced on) and send EMCY."""
        if self._state in (State.FAULT, State.FAULT_REACTION_ACTIVE) and self.fault_code:
            return
        self.fault_code = code
        torque_available = code not in (self._sto_code, od.EMCY_ENCODER) and self._torque_on()
        self._state = State.FAULT_REACTION_ACTIVE if torque_available else State.FAULT
        if not torque_available:
            self._velocity_inc_s = 0.0
        self._homing = None
        self._emcy(code)
        log.info("drive %d: fault 0x%04X", self.node_id, code)

    def inject_fault(self, code: int = od.EMCY_GENERIC) -> None:
        """An internal drive fault (over-temperature, overcurrent...)."""
        with self._locked():
            self._fault(code)

    def set_warning(self, code: int | None) -> None:
        """Raise a warning with EMCY ``code`` (the drive keeps working; statusword bit 7 is set while it lasts),
        or clear it (None). Raising sends the EMCY, clearing sends EMCY 0x0000, error reset. CiA 301 (7.2.7.1)
        has every EMCY carry the error register 0x1001, whose bit 0 (7.5.2.2) says an *error* is present; a
        warning is no error, so both EMCYs carry the register as the faults alone make it (0 with none)."""
        with self._locked():
            if code == self.warning_code:
                return
            self.warning_code = code
            self._emcy(od.EMCY_NO_ERROR if code is None else code)
            log.info("drive %d: warning %s", self.node_id, "cleared" if code is None else f"0x{code:04X}")

    def lose_position(self) -> None:
        """Encoder loses its reference: fault, position jumps to an arbitrary value, token cleared."""
        with self._locked():
            self._offset_inc += 123457.0
            self.homed = False
            self._homing = None  # homing attained (statusword bit 12 in homing mode) no more
            self._clear_token()
            self._fault(od.EMCY_ENCODER)

    def jump_encoder(self, delta_counts: int) -> None:
        """The reported position jumps by ``delta_counts`` position units (a glitch the drive does not notice)."""
        with self._locked():
            self._offset_inc += delta_counts / self._units

    def set_jammed(self, jammed: bool) -> None:
        """Jam (True) or free the shaft: a jammed shaft does not move whatever the motor does."""
        with self._locked():
            self.jammed = jammed

    def set_sto(self, active: bool) -> None:
        """Open (True) or close the safe-torque-off chain."""
        with self._locked():
            self.sto_active = active
            if active and self._state not in (State.SWITCH_ON_DISABLED, State.FAULT):
                self._fault(self._sto_code)

    def set_load_torque(self, torque_permille: float) -> None:
        """The torque the cable load puts on the motor, reported as torque actual while enabled (one attribute
        write: the plant sets it every step without taking the drive's lock)."""
        self.load_torque_permille = round(torque_permille)

    # --- frames -------------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, now_s: float) -> None:
        """Handle one received frame."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        cob = msg.arbitration_id
        data = bytes(msg.data)
        with self._locked():
            self._advance(now_s)
            if cob == 0x000 and len(data) >= 2 and data[1] in (0, self.node_id):
                self._nmt_command(data[0], now_s)
            elif self.nmt_state == NMT_STOPPED:
                return
            elif cob == 0x600 + self.node_id and len(data) == 8:
                self._on_sdo(data, now_s)
            elif cob == int(self._values[(od.COB_ID_SYNC, 0)]) & 0x7FF:
                if self.nmt_state == NMT_OPERATIONAL:
                    self._on_sync(now_s)
            elif (cob & 0x780) == 0x700 and len(data) == 1:
                self._on_heartbeat(cob & 0x7F, now_s)
            elif self.nmt_state == NMT_OPERATIONAL:
                self._on_rpdo(cob, data, now_s)

    def _emit(self, cob: int, data: bytes) -> None:
        self._outbox.append(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def _emcy(self, code: int) -> None:
        """EMCY ``code`` with the error register as it is now (CiA 301, 7.2.7.1), unless 0x1014 is invalid."""
        cob_id = self._value(od.COB_ID_EMCY, 0, 0x80 + self.node_id)
        if not cob_id & 0x80000000:
            self._emit(cob_id & 0x7FF, struct.pack("<HB5x", code, error_register(self.fault_code)))

    def _on_heartbeat(self, producer: int, now_s: float) -> None:
        if producer == self._consumer_node():
            self._consumer_last_s = now_s

    def _consumer_node(self) -> int:
        return (self._value(od.CONSUMER_HEARTBEAT, 1, 0) >> 16) & 0x7F

    def _on_rpdo(self, cob: int, data: bytes, now_s: float) -> None:
        for n in range(512):
            if (od.RPDO_COMM + n, 1) not in self._values:
                break
            cob_id = int(self._values[(od.RPDO_COMM + n, 1)])
            if cob_id & 0x80000000 or cob_id & 0x7FF != cob:
                continue
            offset = 0
            for sub in range(1, int(self._values[(od.RPDO_MAP + n, 0)]) + 1):
                entry = int(self._values[(od.RPDO_MAP + n, sub)])
                index, subindex, size = entry >> 16, (entry >> 8) & 0xFF, (entry & 0xFF) // 8
                chunk = data[offset:offset + size]
                if len(chunk) < size:
                    return
                self._write_value(index, subindex, self._var(index, subindex).decode_raw(chunk), now_s)
                offset += size

    def _on_sync(self, now_s: float) -> None:
        self._sync_count += 1
        if self._state is State.OPERATION_ENABLED and int(self._values[(od.MODES_DISPLAY, 0)]) == od.MODE_CSP:
            self._csp_step(self.interpolation_period_s, now_s)
        self._refresh_actuals()
        for n, cob_id, transmission in self._tpdos():
            if transmission == 0:  # acyclic synchronous: at a SYNC, when the mapped data changed
                payload = self._tpdo_payload(n)
                if payload != self._tpdo_sent.get(n, (None, 0.0))[0]:
                    self._send_tpdo(n, cob_id, payload, now_s)
            elif transmission <= 240 and self._sync_count % transmission == 0:
                self._send_tpdo(n, cob_id, self._tpdo_payload(n), now_s)

    def _tpdos(self) -> list[tuple[int, int, int]]:
        """(number, COB-ID, transmission type) of each valid TPDO; none outside NMT OPERATIONAL (CiA 301)."""
        if self.nmt_state != NMT_OPERATIONAL:
            return []
        found = []
        for n in range(512):
            if od.TPDO_COMM + n not in self._od:
                break
            cob_id = int(self._values[(od.TPDO_COMM + n, 1)])
            if not cob_id & 0x80000000:
                found.append((n, cob_id, int(self._values[(od.TPDO_COMM + n, 2)])))
        return found

    def _tpdo_payload(self, n: int) -> bytes:
        payload = b""
        for sub in range(1, int(self._values[(od.TPDO_MAP + n, 0)]) + 1):
            entry = int(self._values[(od.TPDO_MAP + n, sub)])
            payload += self._read_bytes(entry >> 16, (entry >> 8) & 0xFF, refresh=False)  # refreshed by the caller
        return payload

    def _send_tpdo(self, n: int, cob_id: int, payload: bytes, now_s: float) -> None:
        self._tpdo_sent[n] = (payload, now_s)
        self._emit(cob_id & 0x7FF, payload)

    def _event_tpdos(self, now_s: float) -> None:
        """Event-driven TPDOs (transmission type 254/255): on a change of their data once the inhibit time
        (sub 3, 100 us) has passed, and when the event timer (sub 5, ms) expires."""
        events = [(n, cob_id) for n, cob_id, transmission in self._tpdos() if transmission >= 254]
        if not events:
            return
        self._refresh_actuals()
        for n, cob_id in events:
            payload = self._tpdo_payload(n)
            last_payload, last_s = self._tpdo_sent.get(n, (None, -math.inf))
            inhibit_s = self._tpdo_param(n, 3) * 1e-4
            timer_s = self._tpdo_param(n, 5) * 1e-3
            changed = payload != last_payload and now_s - last_s >= inhibit_s
            if changed or (timer_s and now_s - last_s >= timer_s):
                self._send_tpdo(n, cob_id, payload, now_s)

    def _tpdo_param(self, n: int, subindex: int) -> int:
        return int(self._values.get((od.TPDO_COMM + n, subindex), 0))

    @property
    def interpolation_period_s(self) -> float:
        value = int(self._values[(od.INTERPOLATION_PERIOD, 1)])
        return value * 10.0 ** int(self._values[(od.INTERPOLATION_PERIOD, 2)])

    # --- SDO server ---------------------------------------------------------------------------
    def _on_sdo(self, data: bytes, now_s: float) -> None:
        command = data[0] >> 5
        index, subindex = struct.unpack_from("<HB", data, 1)
        try:
            if command == 4:  # abort from the client
                self._sdo = None
            elif command == 1:
                self._sdo_initiate_download(data, index, subindex, now_s)
            elif command == 2:
                self._sdo_initiate_upload(index, subindex)
            elif command == 0 and self._sdo is not None and not self._sdo.upload:
                self._sdo_download_segment(data, now_s)
            elif command == 3 and self._sdo is not None and self._sdo.upload:
                self._sdo_upload_segment(data)
            else:
                raise _SdoAbort(SDO_ABORT_UNKNOWN_COMMAND)
        except _SdoAbort as abort:
            if self._sdo is not None:
                index, subindex = self._sdo.index, self._sdo.subindex
            self._sdo = None
            self._emit(0x580 + self.node_id, struct.pack("<BHBI", 0x80, index, subindex, abort.code))

    def _sdo_initiate_download(self, data: bytes, index: int, subindex: int, now_s: float) -> None:
        self._sdo = None
        expedited, size_set = data[0] & 0x02, data[0] & 0x01
        if expedited:
            size = 4 - ((data[0] >> 2) & 0x03) if size_set else 4
            self._write_bytes(index, subindex, data[4:4 + size], now_s)
        else:
            self._var(index, subindex)
            self._sdo = _SdoTransfer(index, subindex, upload=False, data=bytearray())
        self._emit(0x580 + self.node_id, struct.pack("<BHB4x", 0x60, index, subindex))

    def _sdo_download_segment(self, data: bytes, now_s: float) -> None:
        transfer = self._sdo
        assert transfer is not None
        toggle = (data[0] >> 4) & 1
        size = 7 - ((data[0] >> 1) & 0x07)
        transfer.data += data[1:1 + size]
        self._emit(0x580 + self.node_id, bytes([0x20 | (toggle << 4)]) + bytes(7))
        if data[0] & 0x01:
            self._sdo = None
            self._write_bytes(transfer.index, transfer.subindex, bytes(transfer.data), now_s)

    def _sdo_initiate_upload(self, index: int, subindex: int) -> None:
        self._sdo = None
        var = self._var(index, subindex)
        if not var.readable:
            raise _SdoAbort(SDO_ABORT_READ_ONLY)
        raw = self._read_bytes(index, subindex)
        if len(raw) <= 4:
            header = 0x43 | ((4 - len(raw)) << 2)
            self._emit(0x580 + self.node_id, struct.pack("<BHB", header, index, subindex) + raw.ljust(4, b"\0"))
        else:
            self._sdo = _SdoTransfer(index, subindex, upload=True, data=bytearray(raw))
            self._emit(0x580 + self.node_id, struct.pack("<BHBI", 0x41, index, subindex, len(raw)))

    def _sdo_upload_segment(self, data: bytes) -> None:
        transfer = self._sdo
        assert transfer is not None
        toggle = (data[0] >> 4) & 1
        chunk, transfer.data = bytes(transfer.data[:7]), transfer.data[7:]
        last = not transfer.data
        header = (toggle << 4) | ((7 - len(chunk)) << 1) | (1 if last else 0)
        self._emit(0x580 + self.node_id, bytes([header]) + chunk.ljust(7, b"\0"))
        if last:
            self._sdo = None

    # --- time ---------------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        """Advance time: heartbeat, consumer timeout, motion outside CSP (homing, stops, load drop)."""
        with self._locked():
            self._advance(now_s)
            dt = min(max(now_s - self._last_tick_s, 0.0), 0.05)
            self._last_tick_s = now_s
            self._heartbeat(now_s)
            self._event_tpdos(now_s)
            if not self._csp_active() and dt > 0.0:
                self._free_motion(dt)

    @property
    def moving_freely(self) -> bool:
        """The shaft may move outside CSP (homing, a stop ramp, a load on a released brake): it needs fine ticks.
        Read without the lock by the host thread that alone changes the state."""
        s = self._state
        if s in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            return True
        if s is State.OPERATION_ENABLED:
            homing = self._homing
            return homing is not None and not homing.done
        return self.load_torque_permille != 0 and not self.brake_engaged

    def _heartbeat(self, now_s: float) -> None:
        period_ms = self._value(od.PRODUCER_HEARTBEAT, 0, 0)
        if period_ms and now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + period_ms / 1000.0
            self._emit(0x700 + self.node_id, bytes([self.nmt_state]))
        consumer = self._value(od.CONSUMER_HEARTBEAT, 1, 0)
        timeout_s = (consumer & 0xFFFF) / 1000.0
        if timeout_s and self._consumer_last_s is not None and now_s - self._consumer_last_s > timeout_s:
            self._consumer_last_s = None  # re-armed by the next heartbeat
            self._abort_connection()

    def _abort_connection(self) -> None:
        option = self._value(od.ABORT_CONNECTION_OPTION, 0, DEFAULT_ABORT_CONNECTION_OPTION)
        if option == 1:
            self._fault(od.EMCY_HEARTBEAT)
        elif option == 2 and self._state is not State.FAULT:
            self._state = State.SWITCH_ON_DISABLED
        elif option == 3 and self._state is State.OPERATION_ENABLED:
            self._state = State.QUICK_STOP_ACTIVE

    def _quick_stop_option(self) -> int:
        return self._value(od.QUICK_STOP_OPTION, 0, 2)  # a drive without 0x605A: the quick-stop ramp

    def stop_deceleration_counts_s2(self, option: int | None = None) -> float:
        """The deceleration (position units/s²) of a quick stop with 0x605A ``option`` (default: the drive's; a
        fault reaction always takes the quick-stop ramp): 1/5 the slow-down ramp (0x6084, the quick-stop ramp
        where the EDS lacks it), 2/6 the quick-stop ramp (0x6085), 3/7 and 4/8 the current or voltage limit
        (the motor's own limit here)."""
        if option is None:
            option = self._quick_stop_option() if self._state is State.QUICK_STOP_ACTIVE else 2
        quick = float(self._value(od.QUICK_STOP_DECELERATION, 0, round(self.params.max_accel_counts_s2)))
        if option in (1, 5):
            return float(self._value(od.PROFILE_DECELERATION, 0, round(quick)))
        if option in (3, 4, 7, 8):
            return self.params.max_accel_counts_s2
        return quick

    def _ramp_to_stop(self, dt: float) -> None:
        decel_inc = self.stop_deceleration_counts_s2() / self._units
        v = self._velocity_inc_s
        v = math.copysign(max(abs(v) - decel_inc * dt, 0.0), v)
        self._velocity_inc_s = v
        self._shaft_inc += v * dt

    def _free_motion(self, dt: float) -> None:
        s = self._state
        if s in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self._ramp_to_stop(dt)
            if s is State.FAULT_REACTION_ACTIVE and self._velocity_inc_s == 0.0:
                self._state = State.FAULT
            elif s is State.QUICK_STOP_ACTIVE and self._velocity_inc_s == 0.0 and self._quick_stop_option() < 5:
                self._state = State.SWITCH_ON_DISABLED
        elif s is State.OPERATION_ENABLED and self._homing is not None:
            self._homing_step(dt)
        elif s is State.OPERATION_ENABLED:
            self._velocity_inc_s = 0.0
        elif not self.brake_engaged and self.load_torque_permille != 0:
            self._velocity_inc_s = self.params.payout_sign * self.params.drop_speed_counts_s / self._units
            self._shaft_inc += self._velocity_inc_s * dt
        else:
            self._velocity_inc_s = 0.0
        self._demand_inc = self._position_inc()

    def _csp_active(self) -> bool:
        return self._state is State.OPERATION_ENABLED and int(self._values[(od.MODES_DISPLAY, 0)]) == od.MODE_CSP

    def _advance(self, now_s: float) -> None:
        """Move the shaft along the current interpolation segment up to ``now_s`` (it holds at its end)."""
        if now_s <= self._moved_s:
            return
        until_s = min(now_s, self._segment_end_s)
        if until_s > self._moved_s and self._csp_active():
            self._shaft_inc += self._velocity_inc_s * (until_s - self._moved_s)
        self._moved_s = now_s

    def shaft_counts(self, now_s: float) -> float:
        """The true shaft position (``motor_counts``, position units) at ``now_s``, part way along an
        interpolation segment."""
        with self._lock:  # emits nothing: no outbox to flush
            until_s = min(now_s, self._segment_end_s)
            shaft_inc = self._shaft_inc
            if until_s > self._moved_s and self._csp_active():
                shaft_inc += self._velocity_inc_s * (until_s - self._moved_s)
            return shaft_inc * self._units

    def _speed_limit_counts_s(self) -> float:
        """The speed bound of CSP: the profile's object (0x607F or 0x6080), position units/s; none without it."""
        index = self.profile.speed_limit_index or od.MAX_PROFILE_VELOCITY
        return float(self._values.get((index, 0), math.inf))

    def _csp_step(self, dt: float, now_s: float) -> None:
        # The drive's interpolation is paced by SYNC: an early SYNC (or a backlog of frames handled at once)
        # first completes the previous segment, then the shaft heads for the new target over ``dt``.
        if self._segment_end_s > self._moved_s:
            self._shaft_inc += self._velocity_inc_s * (self._segment_end_s - self._moved_s)
        self._moved_s = self._segment_end_s = now_s
        self._check_following_error(now_s)
        if not self._csp_active():  # faulted
            return
        if self.brake_engaged or self.jammed:
            self._velocity_inc_s = 0.0
            return
        units = self._units
        self._limited = False
        if self._last_controlword & od.CW_HALT:
            self._demand_inc = self._position_inc()
        else:
            target = float(int(self._values[(od.TARGET_POSITION, 0)]))  # position units
            if self.homed:  # software limits (0x607D) mean nothing before the position is referenced
                low = self._value(od.SOFTWARE_POSITION_LIMIT, 1, -(2 ** 31))
                high = self._value(od.SOFTWARE_POSITION_LIMIT, 2, 2 ** 31 - 1)
                self._limited = not low <= target <= high  # bit 11, internal limit active: clamped
                target = min(max(target, low), high)
            self._demand_inc = target / units
        vmax = self._speed_limit_counts_s() / units
        amax = self.params.max_accel_counts_s2 / units
        wanted = (self._demand_inc - self._position_inc()) / dt
        v = min(max(wanted, self._velocity_inc_s - amax * dt), self._velocity_inc_s + amax * dt)
        self._velocity_inc_s = min(max(v, -vmax), vmax)
        self._segment_end_s = now_s + dt

    def _check_following_error(self, now_s: float) -> None:
        """At a SYNC: fault when the shaft has been farther than the window (0x6065, position units) from the
        demand for the timeout (0x6066); no monitoring on a drive without the window."""
        window = self._values.get((od.FOLLOWING_ERROR_WINDOW, 0))
        if window is None:
            return
        error = abs(self._demand_inc - self._position_inc()) * self._units
        if error > int(window):
            if self._fe_since_s is None:
                self._fe_since_s = now_s
            if now_s - self._fe_since_s >= self._value(od.FOLLOWING_ERROR_TIMEOUT, 0, 0) / 1000.0:
                self._fault(od.EMCY_FOLLOWING_ERROR)
        else:
            self._fe_since_s = None

    def _homing_step(self, dt: float) -> None:
        homing = self._homing
        assert homing is not None
        if homing.done:
            self._velocity_inc_s = 0.0
            return
        if homing.method in od.HOMING_ON_CURRENT_POSITION:
            self._set_home()
            return
        if homing.method != od.HOMING_ON_NEGATIVE_LIMIT_SWITCH:
            homing.fail()
            return
        units = self._units
        switch = self.params.negative_switch_counts
        search_speed, zero_speed = (self._value(od.HOMING_SPEEDS, s, 0) / units for s in (1, 2))
        if switch is None or abs(self._shaft_inc - homing.start_inc) * units > self.params.homing_max_travel_counts:
            self._velocity_inc_s = 0.0
            homing.fail()
            return
        switch_inc = switch / units
        on_switch = self._shaft_inc <= switch_inc
        if not homing.found_switch:
            if on_switch:
                homing.found_switch = True
            else:
                self._velocity_inc_s = -search_speed
        if homing.found_switch:
            if on_switch:
                self._velocity_inc_s = zero_speed
            else:
                self._shaft_inc = switch_inc + 1e-6  # the edge, where the switch releases
                self._set_home()
                return
        self._shaft_inc += self._velocity_inc_s * dt

    def _set_home(self) -> None:
        """Homing attained: the position is the profile's home position (0x607C or a manufacturer's object,
        times the profile's sign)."""
        assert self._homing is not None
        self._velocity_inc_s = 0.0
        profile = self.profile
        home_counts = profile.home_offset_sign * self._value(profile.home_offset_index, 0, 0)
        self._offset_inc = home_counts / self._units - self._quantized_shaft_inc()
        self._demand_inc = self._position_inc()
        self._values[(od.TARGET_POSITION, 0)] = self.position_counts
        self.homed = True
        self._homing.succeed()

class _Homing:
    """Progress of one homing run, reported in statusword bits 10, 12 and 13."""

    def __init__(self, method: int, start_inc: float) -> None:
        self.method = method
        self.start_inc = start_inc  # where the shaft was at the start, increments
        self.found_switch = False
        self.done = False
        self.status_bits = 0

    def succeed(self) -> None:
        self.done = True
        self.status_bits = od.SW_HOMING_ATTAINED | od.SW_TARGET_REACHED

    def fail(self) -> None:
        self.done = True
        self.status_bits = od.SW_HOMING_ERROR | od.SW_TARGET_REACHED


class _SdoAbort(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class DriveHost:
    """Runs emulated drives on one python-can bus in a background thread."""

    TICK_S = 0.0005  # while a drive moves outside CSP or frames wait to be delayed
    IDLE_TICK_S = 0.005  # otherwise (heartbeats and their timeouts are 50 ms and more)

    def __init__(self, bus: can.BusABC, faults: FrameFaults | None = None) -> None:
        self.bus = bus
        self.faults = faults or FrameFaults()
        self.drives: dict[int, EmulatedDrive] = {}
        # What the drives answer to one frame (a SYNC's TPDOs) goes out in one write where the bus can.
        self._batch = bus.batch if isinstance(bus, SlcanPtyBus) else contextlib.nullcontext
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def add_drive(self, node_id: int, params: MotorParams | None = None, eds_path: Path = EDS_PATH,
                  profile: DriveProfile | None = None) -> EmulatedDrive:
        """Create and power on a drive with this node id on the host's bus: the drive ``profile`` describes
        (the emulated RDCR drive by default) on the EDS ``eds_path``."""
        if node_id in self.drives:
            raise ValueError(f"node id {node_id} already on this bus")
        drive = EmulatedDrive(node_id, self._send, params, eds_path, profile=profile)
        self.drives[node_id] = drive
        return drive

    def _send(self, msg: can.Message) -> None:
        for frame in self.faults.outgoing(msg, time.monotonic()):
            try:
                self.bus.send(frame)
            except can.CanError as error:
                log.debug("drive host send failed: %s", error)

    def start(self) -> DriveHost:
        """Start the host thread (returns self)."""
        self._thread = threading.Thread(target=self._run, name="hil-drive-host", daemon=True)
        self._thread.start()
        return self

    def _tick_s(self) -> float:
        fine = self.faults.delay_s > 0.0 or any(drive.moving_freely for drive in self.drives.values())
        return self.TICK_S if fine else self.IDLE_TICK_S

    def _run(self) -> None:
        next_tick_s = time.monotonic()
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=max(0.0, next_tick_s - time.monotonic()))
            except can.CanError as error:
                log.debug("drive host recv failed: %s", error)
                time.sleep(self.TICK_S)
                continue
            now_s = time.monotonic()
            with self._batch():
                if msg is not None and not self.faults.deaf:
                    for drive in list(self.drives.values()):
                        drive.on_frame(msg, now_s)
                    next_tick_s = min(next_tick_s, now_s + self._tick_s())  # a frame may start a free motion
                for frame in self.faults.due(now_s):
                    self.bus.send(frame)
                if msg is None or now_s >= next_tick_s:
                    for drive in list(self.drives.values()):
                        drive.tick(now_s)
                    next_tick_s = now_s + self._tick_s()

    def stop(self) -> None:
        """Stop the thread and shut the bus down."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.bus.shutdown()
