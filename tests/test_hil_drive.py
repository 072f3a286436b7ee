"""The emulated drive against canopen's own master (RemoteNode, BaseNode402, PDO API) on a virtual bus."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import itertools
import os
import select
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402
from helpers.truck import EDS, PROFILE_EDS, ROOT
from helpers.waiting import wait_for

from firmware_host.can import cia402 as od
from firmware_host.can.bus import open_bus
from firmware_host.can.drive import SDO_RESPONSE_TIMEOUT_S
from firmware_host.drive_profile import DriveProfile, has_object, load_profile
from hil.drives.drive import SW_WARNING, DriveHost, EmulatedDrive, MotorParams
from hil.drives.injection import inject
from hil.links.slcan_pty import SlcanPtyBus
from hil.links.transport import make_link

NODE = 5
MASTER = 0x7F  # the heartbeat id the tests' master beats with
NMT_PRE_OPERATIONAL, NMT_OPERATIONAL = 0x7F, 0x05
_names = itertools.count()


# canopen's own master runs the emulator as each shipped drive profile's drive, on its EDS (indirect parameter).
EACH_EDS = pytest.mark.parametrize("bench", sorted(PROFILE_EDS), indirect=True)


@pytest.fixture
def bench(request) -> Iterator[tuple[DriveHost, EmulatedDrive, canopen.Network, BaseNode402]]:
    name = getattr(request, "param", "rdcr-emulated")
    eds = PROFILE_EDS[name]
    channel = f"hil-drive-{os.getpid()}-{next(_names)}"
    host = DriveHost(can.Bus(interface="virtual", channel=channel, receive_own_messages=False))
    drive = host.add_drive(NODE, MotorParams(negative_switch_counts=-5000.0), eds, load_profile(name, ROOT))
    host.start()
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.NOTIFIER_CYCLE = 0.05  # its reader thread ends within this at disconnect (1 s by default)
    network.connect()
    node = BaseNode402(NODE, str(eds))
    node.sdo.RESPONSE_TIMEOUT = SDO_RESPONSE_TIMEOUT_S  # the truck's, not the library's 0.3 s: a loaded machine
    network.add_node(node)
    try:
        yield host, drive, network, node
    finally:
        network.disconnect()  # also shuts its bus down
        host.stop()


def test_sdo_expedited_segmented_and_aborts(bench) -> None:
    _, drive, _, node = bench
    assert node.sdo[0x1008].raw == "RDCR emulated winch drive"  # segmented upload
    assert node.sdo[0x1018][1].raw == 0x524
    node.sdo.download(od.HOME_OFFSET, 0, (123456).to_bytes(4, "little", signed=True), force_segment=True)
    assert drive.read(od.HOME_OFFSET) == 123456  # segmented download
    with pytest.raises(canopen.SdoAbortedError) as missing:
        node.sdo.upload(0x5555, 0)
    assert missing.value.code == 0x06020000
    with pytest.raises(canopen.SdoAbortedError) as read_only:
        node.sdo[od.STATUSWORD].raw = 0
    assert read_only.value.code == 0x06010002
    with pytest.raises(canopen.SdoAbortedError) as unmappable:
        node.sdo[od.TPDO_MAP][1].raw = od.pdo_map_entry(od.HOME_OFFSET, 0, 32)
    assert unmappable.value.code == 0x06040041


def _master_owns_the_brake(profile: DriveProfile, dictionary: canopen.ObjectDictionary) -> bool:
    """Whether the brake follows 0x60FE:01 bit 0 at power-on: the profile leaves it to the master's digital output,
    and the EDS has no 0x60FE:02 mask or its default gives bit 0 to the master (CiA 402); otherwise the drive
    manages it (applied with torque off)."""
    if profile.brake_control == "drive":
        return False
    outputs = dictionary[od.DIGITAL_OUTPUTS]
    return 2 not in outputs.subindices or bool(outputs[2].default & od.DO_BRAKE_ENGAGED)


def _release_a_brake_the_master_holds(node: BaseNode402, profile: DriveProfile) -> None:
    """BaseNode402 never writes 0x60FE: a drive that manages its brake releases it with torque on by itself;
    where the master owns the brake and the profile powers it up engaged, 0x60FE:01 = 0 releases it."""
    if _master_owns_the_brake(profile, node.object_dictionary) and profile.brake_engaged_at_power_on:
        node.sdo[od.DIGITAL_OUTPUTS][1].raw = 0


def _current_position_method(node: BaseNode402) -> int:
    """The "current position" homing method the drive lists in 0x60E3 (37 on the RDCR drive, 35 on Elmo)."""
    listed = [node.sdo[0x60E3][sub].raw for sub in range(1, node.sdo[0x60E3][0].raw + 1)]
    return next(method for method in (37, 35) if method in listed)


@EACH_EDS
def test_base_node_402_runs_it_through_the_state_machine(bench) -> None:
    """With its brake as its profile says: the drive's own brake holds with torque off and lets go with torque
    on; the master's follows 0x60FE:01 whatever the state."""
    _, drive, _, node = bench
    master_owns = _master_owns_the_brake(drive.profile, node.object_dictionary)
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine()
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    assert node.sdo[od.MODES_DISPLAY].raw == od.MODE_CSP  # the op_mode setter only logs a failure
    _release_a_brake_the_master_holds(node, drive.profile)
    assert drive.brake_engaged is not master_owns
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED" and drive.state is od.State.OPERATION_ENABLED
    assert not drive.brake_engaged
    node.state = "SWITCH ON DISABLED"
    assert drive.state is od.State.SWITCH_ON_DISABLED and drive.brake_engaged is not master_owns


@EACH_EDS
def test_base_node_402_homing_methods(bench) -> None:
    _, drive, _, node = bench
    home = drive.profile.home_offset_index  # 0x607C, or the profile's home-position object
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine()
    _release_a_brake_the_master_holds(node, drive.profile)
    node.sdo[od.HOMING_METHOD].raw = _current_position_method(node)
    node.sdo[home].raw = 4242
    assert node.homing(timeout=3)
    assert node.sdo[od.POSITION_ACTUAL].raw == drive.profile.home_offset_sign * 4242
    node.sdo[od.HOMING_METHOD].raw = od.HOMING_ON_NEGATIVE_LIMIT_SWITCH
    node.sdo[home].raw = 100
    node.sdo[od.HOMING_SPEEDS][1].raw = 200_000
    node.sdo[od.HOMING_SPEEDS][2].raw = 50_000
    node.state = "SWITCHED ON"
    assert node.homing(timeout=5)  # moves down onto the switch at -5000, back to its edge
    assert abs(drive.motor_counts - (-5000.0)) < 1.0
    assert node.sdo[od.POSITION_ACTUAL].raw == drive.profile.home_offset_sign * 100


@EACH_EDS
def test_pdos_configured_by_the_library_and_sent_on_sync(bench) -> None:
    _, drive, network, node = bench
    node.tpdo.read()
    node.rpdo.read()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(od.STATUSWORD)
    node.tpdo[1].add_variable(od.POSITION_ACTUAL)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo.save()
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(od.CONTROLWORD)
    node.rpdo[1].add_variable(od.TARGET_POSITION)
    node.rpdo[1].enabled = True
    node.rpdo.save()
    node.nmt.state = "OPERATIONAL"
    node.sdo[od.MODES_OF_OPERATION].raw = od.MODE_CSP
    _release_a_brake_the_master_holds(node, drive.profile)
    for word in (od.CW_SHUTDOWN, od.CW_SWITCH_ON, od.CW_ENABLE_OPERATION):
        node.sdo[od.CONTROLWORD].raw = word
    for step in range(1, 21):
        node.rpdo[1]["Controlword"].raw = od.CW_ENABLE_OPERATION
        node.rpdo[1]["Target position"].raw = 100 * step
        node.rpdo[1].transmit()
        network.sync.transmit()
        node.tpdo[1].wait_for_reception(timeout=1.0)
    # Each SYNC's TPDO samples the shaft where the previous target took it: one interpolation period behind.
    wait_for(lambda: node.tpdo[1]["Position actual value"].raw == 1900, what="TPDO with the last-but-one target")
    network.sync.transmit()
    wait_for(lambda: node.tpdo[1]["Position actual value"].raw == 2000, what="TPDO with the last target")
    assert od.decode_state(node.tpdo[1]["Statusword"].raw) is od.State.OPERATION_ENABLED


def _tpdo1_counting(node: BaseNode402, transmission: int, event_timer_ms: int = 0) -> list[bytes]:
    """TPDO1 (statusword, position) with ``transmission`` type and event timer; the frames received."""
    received: list[bytes] = []
    node.tpdo.read()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(od.STATUSWORD)
    node.tpdo[1].add_variable(od.POSITION_ACTUAL)
    node.tpdo[1].trans_type = transmission
    node.tpdo[1].event_timer = event_timer_ms
    node.tpdo[1].enabled = True
    node.tpdo.save()
    node.tpdo[1].add_callback(lambda pdo: received.append(bytes(pdo.data)))
    return received


def test_tpdo_event_timer_and_event_driven_transmission(bench) -> None:
    """Types 254/255 send on their event timer (sub 5) without any SYNC; before, only 1-240 ever sent."""
    _, _, _, node = bench
    received = _tpdo1_counting(node, 255, event_timer_ms=30)
    node.nmt.state = "OPERATIONAL"
    wait_for(lambda: len(received) >= 3, 2.0, "three TPDOs from the event timer alone")
    node.nmt.state = "PRE-OPERATIONAL"  # no PDO outside OPERATIONAL (CiA 301)
    assert node.sdo[od.DEVICE_TYPE].raw  # answered after the NMT command: an earlier TPDO has arrived by now
    count = len(received)
    with pytest.raises(AssertionError, match="timed out"):
        wait_for(lambda: len(received) > count, 0.3, "a TPDO in PRE-OPERATIONAL")


def test_tpdo_acyclic_synchronous_sends_at_a_sync_only_on_a_change(bench) -> None:
    _, _, network, node = bench
    received = _tpdo1_counting(node, 0)
    node.nmt.state = "OPERATIONAL"
    network.sync.transmit()
    wait_for(lambda: len(received) == 1, 1.0, "the first TPDO at a SYNC")
    for _ in range(3):
        network.sync.transmit()  # nothing changed: nothing sent
    node.sdo[od.CONTROLWORD].raw = od.CW_SHUTDOWN  # the statusword changes
    network.sync.transmit()
    wait_for(lambda: len(received) == 2, 1.0, "a TPDO at the SYNC after the statusword changed")
    assert received[0] != received[1]


def _enabled_by_base_node_402(node: BaseNode402, profile: DriveProfile) -> None:
    """NMT OPERATIONAL, BaseNode402's state machine set up, OPERATION ENABLED (with the brake let go)."""
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine()
    _release_a_brake_the_master_holds(node, profile)
    node.state = "OPERATION ENABLED"


def _eds_default(node: BaseNode402, index: int, subindex: int, absent: int) -> int:
    """The EDS's default of an object, ``absent`` where the EDS lacks it."""
    dictionary = node.object_dictionary
    if not has_object(dictionary, index, subindex):
        return absent
    entry = dictionary[index]
    return int((entry[subindex] if hasattr(entry, "subindices") else entry).default)


# 0x605A after a quick stop: 0 disables the drive function at once, 1-4 stop then disable, 5-8 stop and stay.
QUICK_STOP_ENDS = {code: "SWITCH ON DISABLED" if code < 5 else "QUICK STOP ACTIVE" for code in range(9)}


@EACH_EDS
@pytest.mark.parametrize("option", [None, 0, 2, 6], ids=["eds-default", "0", "2", "6"])
def test_quick_stop_option_codes(bench, option: int | None) -> None:
    """0x605A: 0 disables the drive function at once, 1-4 stop then disable, 5-8 stop and stay in QUICK STOP
    ACTIVE (and go back to OPERATION ENABLED on enable operation); 1/5 on the slow-down ramp (0x6084, or 0x6085
    without it), 2/6 on the quick-stop ramp 0x6085. Unwritten, the EDS's default applies (2 without 0x605A)."""
    _, drive, _, node = bench
    if option is None:
        option = _eds_default(node, od.QUICK_STOP_OPTION, 0, 2)
    elif not has_object(node.object_dictionary, od.QUICK_STOP_OPTION, 0):
        pytest.skip("the EDS has no 0x605A")
    else:
        node.sdo[od.QUICK_STOP_OPTION].raw = option
    after = QUICK_STOP_ENDS[option]
    _enabled_by_base_node_402(node, drive.profile)
    assert drive.state is od.State.OPERATION_ENABLED
    node.controlword = od.CW_QUICK_STOP
    wait_for(lambda: node.state == after, 2.0, f"{after} after a quick stop with 0x605A = {option}")
    if after == "QUICK STOP ACTIVE":
        node.state = "OPERATION ENABLED"  # transition 16
        assert drive.state is od.State.OPERATION_ENABLED


@EACH_EDS
def test_the_quick_stop_deceleration_follows_the_option_code(bench) -> None:
    _, drive, _, node = bench
    node.sdo[od.QUICK_STOP_DECELERATION].raw = 12345
    slow_down = _eds_default(node, od.PROFILE_DECELERATION, 0, 12345)  # 1/5 take 0x6085 without 0x6084
    motor_limit = drive.params.max_accel_counts_s2
    for code, decel in ((1, slow_down), (5, slow_down), (2, 12345.0), (6, 12345.0), (3, motor_limit),
                        (8, motor_limit)):
        assert drive.stop_deceleration_counts_s2(code) == decel, code


def _sdo_write(drive: EmulatedDrive, index: int, subindex: int, value: int, size: int, now_s: float) -> None:
    command = 0x23 | ((4 - size) << 2)  # expedited download with the size indicated
    data = bytes([command, index & 0xFF, index >> 8, subindex]) + value.to_bytes(size, "little", signed=value < 0)
    drive.on_frame(can.Message(arbitration_id=0x600 + NODE, data=data.ljust(8, b"\0"), is_extended_id=False), now_s)


def test_csp_shaft_moves_linearly_between_syncs_and_holds_at_the_target() -> None:
    sent: list[can.Message] = []
    drive = EmulatedDrive(NODE, sent.append, MotorParams(max_accel_counts_s2=1e9), now_s=0.0)
    drive.on_frame(can.Message(arbitration_id=0, data=bytes([0x01, NODE]), is_extended_id=False), 0.0)
    _sdo_write(drive, od.MODES_OF_OPERATION, 0, od.MODE_CSP, 1, 0.0)
    _sdo_write(drive, od.DIGITAL_OUTPUTS, 1, 0, 4, 0.0)  # brake released
    for word in (od.CW_SHUTDOWN, od.CW_SWITCH_ON, od.CW_ENABLE_OPERATION):
        _sdo_write(drive, od.CONTROLWORD, 0, word, 2, 0.0)
    assert drive.state is od.State.OPERATION_ENABLED and drive.interpolation_period_s == pytest.approx(0.004)
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
    _sdo_write(drive, od.TARGET_POSITION, 0, 1000, 4, 1.0)
    drive.on_frame(sync, 1.0)
    assert drive.shaft_counts(1.0) == pytest.approx(0.0)
    assert drive.shaft_counts(1.002) == pytest.approx(500.0)
    assert drive.shaft_counts(1.010) == pytest.approx(1000.0)  # no SYNC yet: holds at the target
    # An early SYNC completes the previous segment first, then heads for the next target.
    _sdo_write(drive, od.TARGET_POSITION, 0, 2000, 4, 1.003)
    drive.on_frame(sync, 1.003)
    assert drive.position_counts == 1000
    assert drive.shaft_counts(1.005) == pytest.approx(1500.0)
    drive.tick(1.020)
    assert drive.motor_counts == pytest.approx(2000.0) and drive.read(od.POSITION_ACTUAL) == 2000


def test_csp_statusword_says_whether_the_target_is_followed_or_clamped() -> None:
    """Bit 12 in CSP: the drive follows the target (0 while the brake holds it); bit 11: the target was
    clamped at a software position limit (0x607D). Before, bit 12 stayed set with the brake on and bit 11
    never set."""
    drive = EmulatedDrive(NODE, [].append, MotorParams(max_accel_counts_s2=1e9), now_s=0.0)
    drive.on_frame(can.Message(arbitration_id=0, data=bytes([0x01, NODE]), is_extended_id=False), 0.0)
    _sdo_write(drive, od.MODES_OF_OPERATION, 0, od.MODE_CSP, 1, 0.0)
    for word in (od.CW_SHUTDOWN, od.CW_SWITCH_ON, od.CW_ENABLE_OPERATION):
        _sdo_write(drive, od.CONTROLWORD, 0, word, 2, 0.0)
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
    assert drive.brake_engaged and not drive.read(od.STATUSWORD) & od.SW_CSP_FOLLOWING
    _sdo_write(drive, od.DIGITAL_OUTPUTS, 1, 0, 4, 0.0)  # brake released
    assert drive.read(od.STATUSWORD) & od.SW_CSP_FOLLOWING
    _sdo_write(drive, od.HOMING_METHOD, 0, 37, 1, 0.0)  # homed here, so 0x607D applies
    _sdo_write(drive, od.MODES_OF_OPERATION, 0, od.MODE_HOMING, 1, 0.0)
    _sdo_write(drive, od.CONTROLWORD, 0, od.CW_ENABLE_OPERATION | od.CW_HOMING_START, 2, 0.0)
    drive.tick(0.01)
    _sdo_write(drive, od.MODES_OF_OPERATION, 0, od.MODE_CSP, 1, 0.02)
    _sdo_write(drive, od.SOFTWARE_POSITION_LIMIT, 2, 500, 4, 0.02)
    _sdo_write(drive, od.TARGET_POSITION, 0, 400, 4, 0.02)
    drive.on_frame(sync, 0.02)
    assert not drive.read(od.STATUSWORD) & od.SW_INTERNAL_LIMIT
    _sdo_write(drive, od.TARGET_POSITION, 0, 900, 4, 0.03)
    drive.on_frame(sync, 0.03)
    assert drive.read(od.STATUSWORD) & od.SW_INTERNAL_LIMIT
    drive.tick(0.05)
    assert drive.read(od.POSITION_ACTUAL) == 500


def _nmt_start(drive: EmulatedDrive, now_s: float) -> None:
    drive.on_frame(can.Message(arbitration_id=0, data=bytes([0x01, NODE]), is_extended_id=False), now_s)


def _enable(drive: EmulatedDrive, now_s: float) -> None:
    for word in (od.CW_SHUTDOWN, od.CW_SWITCH_ON, od.CW_ENABLE_OPERATION):
        _sdo_write(drive, od.CONTROLWORD, 0, word, 2, now_s)


@pytest.mark.parametrize("name", sorted(PROFILE_EDS))
def test_the_brake_is_the_one_the_profile_describes(name: str) -> None:
    """0x60FE:01 bit 0 powers up as the profile says. A brake the master owns follows it alone (released with
    torque off, the load pays the cable out); a brake the drive manages (profile control "drive", or a 0x60FE:02
    mask leaving bit 0 to the drive) is applied whenever torque is off and released with torque on, whatever
    0x60FE:01 says."""
    profile = load_profile(name, ROOT)
    drive = EmulatedDrive(NODE, [].append, MotorParams(), PROFILE_EDS[name], now_s=0.0, profile=profile)
    master_owns = _master_owns_the_brake(profile, canopen.import_od(str(PROFILE_EDS[name]), NODE))
    assert bool(drive.read(od.DIGITAL_OUTPUTS, 1) & od.DO_BRAKE_ENGAGED) is profile.brake_engaged_at_power_on
    assert drive.brake_engaged is (profile.brake_engaged_at_power_on or not master_owns)
    drive.set_load_torque(300.0)
    _sdo_write(drive, od.DIGITAL_OUTPUTS, 1, 0, 4, 0.0)  # the master lets go, torque off
    assert drive.brake_engaged is not master_owns
    drive.tick(0.01)
    assert drive.position_counts == (-200 if master_owns else 0)  # 20000 counts/s for 10 ms, or held
    _enable(drive, 0.01)
    assert not drive.brake_engaged  # torque on: released either way
    _sdo_write(drive, od.DIGITAL_OUTPUTS, 1, od.DO_BRAKE_ENGAGED, 4, 0.02)
    assert drive.brake_engaged is master_owns
    _sdo_write(drive, od.DIGITAL_OUTPUTS, 1, 0, 4, 0.02)
    _sdo_write(drive, od.CONTROLWORD, 0, od.CW_SHUTDOWN, 2, 0.02)  # torque off
    assert drive.brake_engaged is not master_owns
    drive.inject_fault(0x2310)
    drive.tick(0.03)
    assert drive.state is od.State.FAULT and drive.brake_engaged  # a fault at standstill holds either way


def _eds_with_home_position(tmp_path: Path) -> Path:
    """The emulator's EDS with a manufacturer home-position object 0x30B0 (INTEGER32 rw), as maxon EPOS4 has."""
    text = EDS.read_text()
    listed = "[ManufacturerObjects]\nSupportedObjects=1\n1=0x2000\n"
    assert listed in text
    text = text.replace(listed, "[ManufacturerObjects]\nSupportedObjects=2\n1=0x2000\n2=0x30B0\n")
    text = text.rstrip("\n") + ("\n\n[30B0]\nParameterName=Home position\nObjectType=0x7\nDataType=0x0004\n"
                               "AccessType=rw\nDefaultValue=0\nPDOMapping=0\n")
    path = tmp_path / "home_position.eds"
    path.write_text(text)
    return path


@pytest.mark.parametrize("sign", [1, -1])
def test_homing_puts_the_position_where_the_profile_says(tmp_path: Path, sign: int) -> None:
    """After homing on the current position the position actual value is the profile's sign times its home
    object (here a manufacturer's 0x30B0, 0x607C being ignored); the shaft does not move."""
    profile = dataclasses.replace(load_profile("rdcr-emulated", ROOT), home_offset_index=0x30B0,
                                  home_offset_sign=sign)
    drive = EmulatedDrive(NODE, [].append, MotorParams(), _eds_with_home_position(tmp_path), now_s=0.0,
                          profile=profile)
    drive.motor_counts = 777.0
    _nmt_start(drive, 0.0)
    _sdo_write(drive, 0x30B0, 0, 4242, 4, 0.0)
    _sdo_write(drive, od.HOME_OFFSET, 0, 17, 4, 0.0)
    _sdo_write(drive, od.HOMING_METHOD, 0, 37, 1, 0.0)
    _sdo_write(drive, od.MODES_OF_OPERATION, 0, od.MODE_HOMING, 1, 0.0)
    _enable(drive, 0.0)
    _sdo_write(drive, od.CONTROLWORD, 0, od.CW_ENABLE_OPERATION | od.CW_HOMING_START, 2, 0.0)
    drive.tick(0.01)
    assert drive.read(od.STATUSWORD) & od.SW_HOMING_ATTAINED
    assert drive.read(od.POSITION_ACTUAL) == sign * 4242 and drive.motor_counts == 777.0


def test_positions_are_in_position_units_and_the_shaft_in_encoder_increments() -> None:
    """0x6092 feed 1000 units per shaft revolution, 0x608F 4096 increments per motor revolution, gear 1/1: a unit
    is 4.096 increments. A CSP target of 500 units moves the shaft 2048 increments; position, velocity, following
    error, the speed limit 0x607F, the home offset and the TPDO are in units. Before, the drive ignored them."""
    sent: list[can.Message] = []
    drive = EmulatedDrive(NODE, sent.append, MotorParams(max_accel_counts_s2=1e12), now_s=0.0)
    _nmt_start(drive, 0.0)
    _sdo_write(drive, od.FEED_CONSTANT, 1, 1000, 4, 0.0)
    assert drive.units_per_increment == pytest.approx(1000 / 4096)
    for sub, value in ((0, 0), (1, od.pdo_map_entry(od.POSITION_ACTUAL, 0, 32)),
                       (2, od.pdo_map_entry(od.VELOCITY_ACTUAL, 0, 32)), (0, 2)):
        _sdo_write(drive, od.TPDO_MAP, sub, value, 4 if sub else 1, 0.0)
    _sdo_write(drive, od.TPDO_COMM, 2, 1, 1, 0.0)  # every SYNC
    _sdo_write(drive, od.MODES_OF_OPERATION, 0, od.MODE_CSP, 1, 0.0)
    _sdo_write(drive, od.DIGITAL_OUTPUTS, 1, 0, 4, 0.0)
    _enable(drive, 0.0)
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)

    def tpdo_at_sync(now_s: float) -> tuple[int, int]:
        drive.on_frame(sync, now_s)
        frame = sent[-1]
        assert frame.arbitration_id == 0x180 + NODE
        return struct.unpack("<ii", bytes(frame.data))

    _sdo_write(drive, od.TARGET_POSITION, 0, 500, 4, 1.0)
    assert tpdo_at_sync(1.0) == (0, 125000)  # 2048 increments in 4 ms: 512000 increments/s
    drive.tick(1.01)
    assert drive.motor_increments == pytest.approx(2048.0) and drive.motor_counts == pytest.approx(500.0)
    assert drive.read(od.POSITION_ACTUAL) == 500 and tpdo_at_sync(1.02) == (500, 0)
    _sdo_write(drive, od.MAX_PROFILE_VELOCITY, 0, 50000, 4, 1.03)
    _sdo_write(drive, od.TARGET_POSITION, 0, 1500, 4, 1.03)
    assert tpdo_at_sync(1.03) == (500, 50000)
    assert drive.read(od.FOLLOWING_ERROR_ACTUAL) == 1000
    _sdo_write(drive, od.HOME_OFFSET, 0, 100, 4, 1.04)
    _sdo_write(drive, od.HOMING_METHOD, 0, 37, 1, 1.04)
    _sdo_write(drive, od.MODES_OF_OPERATION, 0, od.MODE_HOMING, 1, 1.04)
    _sdo_write(drive, od.CONTROLWORD, 0, od.CW_ENABLE_OPERATION | od.CW_HOMING_START, 2, 1.04)
    drive.tick(1.05)
    shaft = drive.motor_increments
    assert drive.read(od.POSITION_ACTUAL) == 100
    drive.jump_encoder(10)  # position units
    assert drive.read(od.POSITION_ACTUAL) == 110 and drive.motor_increments == shaft


def test_a_zero_in_a_scaling_ratio_is_refused_where_the_eds_sets_no_limit(tmp_path: Path) -> None:
    eds = tmp_path / "no_limit.eds"
    text = EDS.read_text()
    block = text[text.index("[6091sub2]"):]
    block = block[:block.index("\n\n")]
    assert "LowLimit=1" in block
    eds.write_text(text.replace(block, block.replace("LowLimit=1\n", "")))
    sent: list[can.Message] = []
    drive = EmulatedDrive(NODE, sent.append, eds_path=eds, now_s=0.0)
    _sdo_write(drive, od.GEAR_RATIO, 2, 0, 4, 0.0)
    assert struct.unpack_from("<BHBI", bytes(sent[-1].data)) == (0x80, od.GEAR_RATIO, 2, 0x06090030)
    _sdo_write(drive, od.GEAR_RATIO, 2, 4, 4, 0.0)
    assert drive.units_per_increment == pytest.approx(4.0)


# What a drive does when its heartbeat consumer times out in OPERATION ENABLED, by 0x6007 (CiA 402); 3, a quick
# stop, ends as 0x605A says.
ABORT_CONNECTION_ENDS = {0: "OPERATION ENABLED", 1: "FAULT", 2: "SWITCH ON DISABLED", 3: "quick stop"}


@EACH_EDS
def test_heartbeat_producer_and_consumer(bench) -> None:
    """The drive beats at 0x1017 in its NMT state; with 0x1016:01 watching the master it stays enabled while
    the master beats, and does what 0x6007 says (the EDS's default; a fault without the object, as CiA 402's
    default) once the master falls silent: a fault sends EMCY 0x8130 with error register bits 0 (generic) and
    4 (communication)."""
    _, drive, network, node = bench
    beats: list[tuple[float, int]] = []
    node.nmt.add_heartbeat_callback(lambda state: beats.append((time.monotonic(), state)))
    node.sdo[od.PRODUCER_HEARTBEAT].raw = 20
    wait_for(lambda: len(beats) >= 6, 2.0, "six heartbeats")
    period_s = (beats[-1][0] - beats[0][0]) / (len(beats) - 1)
    assert 0.015 < period_s < 0.1 and {state for _, state in beats} == {NMT_PRE_OPERATIONAL}
    _enabled_by_base_node_402(node, drive.profile)
    wait_for(lambda: beats[-1][1] == NMT_OPERATIONAL, 1.0, "a heartbeat in OPERATIONAL")
    option = _eds_default(node, od.ABORT_CONNECTION_OPTION, 0, od.ABORT_CONNECTION_FAULT)
    master = network.send_periodic(0x700 + MASTER, b"\x05", 0.01)
    try:
        node.sdo[od.CONSUMER_HEARTBEAT][1].raw = (MASTER << 16) | 50
        with pytest.raises(AssertionError, match="timed out"):
            wait_for(lambda: node.state != "OPERATION ENABLED", 0.2, "a reaction while the master beats")
    finally:
        master.stop()
    after = ABORT_CONNECTION_ENDS[option]
    if after == "quick stop":
        after = QUICK_STOP_ENDS[_eds_default(node, od.QUICK_STOP_OPTION, 0, 2)]
    wait_for(lambda: node.state == after, 2.0, f"{after} once the master is silent (0x6007 = {option})")
    if after == "FAULT":
        emcy = wait_for(lambda: next((e for e in node.emcy.log if e.code == od.EMCY_HEARTBEAT), None), 1.0,
                        "EMCY 0x8130")
        assert emcy.register == 0x11 and node.sdo[od.ERROR_REGISTER].raw == 0x11
        assert drive.brake_engaged


@EACH_EDS
def test_a_fault_sends_emcy_and_a_rising_edge_of_bit_7_resets_it(bench) -> None:
    """A fault: EMCY with its code and the error register (bit 0 generic, bit 1 current for 0x2310), FAULT with
    the brake holding. Only a rising edge of controlword bit 7 resets it (EMCY 0x0000): the bit held high does
    not; BaseNode402's own reset_from_fault goes back to OPERATION ENABLED."""
    host, drive, _, node = bench
    _enabled_by_base_node_402(node, drive.profile)
    inject(host, NODE, "drive_fault", code=0x2310)  # CiA 301: continuous over-current
    emcy = wait_for(lambda: next((e for e in node.emcy.log if e.code == 0x2310), None), 1.0, "EMCY 0x2310")
    assert emcy.register == 0x03
    wait_for(lambda: node.state == "FAULT", 1.0, "FAULT after the fault reaction")
    assert (node.sdo[od.ERROR_CODE].raw, node.sdo[od.ERROR_REGISTER].raw) == (0x2310, 0x03) and drive.brake_engaged
    node.controlword = od.CW_FAULT_RESET  # from 0x0F: a rising edge of bit 7
    assert node.state == "SWITCH ON DISABLED" and node.sdo[od.ERROR_REGISTER].raw == 0
    wait_for(lambda: node.emcy.log[-1].code == od.EMCY_NO_ERROR and not node.emcy.active, 1.0, "EMCY 0x0000")
    inject(host, NODE, "drive_fault", code=0x4210)  # bit 7 still high
    wait_for(lambda: node.emcy.log[-1].code == 0x4210, 1.0, "EMCY 0x4210")
    assert node.emcy.log[-1].register == 0x09  # generic, temperature
    node.controlword = od.CW_FAULT_RESET  # the level again: no edge
    assert node.state == "FAULT"
    node.TIMEOUT_RESET_FAULT = 0.05  # it waits this out in FAULT before the edge it then makes (its FIXME)
    node.reset_from_fault()  # 0x00, then 0x80 on its way to OPERATION ENABLED
    assert node.state == "OPERATION ENABLED" and drive.state is od.State.OPERATION_ENABLED


@EACH_EDS
def test_a_warning_sets_statusword_bit_7_and_sends_emcy_without_an_error(bench) -> None:
    """A warning: statusword bit 7 and an EMCY with its code, error register 0 (CiA 301: 0x1001 flags errors, a
    warning is none); the drive stays enabled. Its end: bit 7 clear and EMCY 0x0000."""
    host, drive, _, node = bench
    _enabled_by_base_node_402(node, drive.profile)
    assert not node.sdo[od.STATUSWORD].raw & SW_WARNING
    inject(host, NODE, "warning", code=0x4210)
    warning = wait_for(lambda: next((e for e in node.emcy.log if e.code == 0x4210), None), 1.0, "EMCY 0x4210")
    assert warning.register == 0 and node.sdo[od.ERROR_REGISTER].raw == 0
    assert node.sdo[od.STATUSWORD].raw & SW_WARNING and node.state == "OPERATION ENABLED"
    assert node.sdo[od.ERROR_CODE].raw == 0
    inject(host, NODE, "warning", on=False)
    wait_for(lambda: node.emcy.log[-1].code == od.EMCY_NO_ERROR, 1.0, "EMCY 0x0000 at the warning's end")
    assert not node.sdo[od.STATUSWORD].raw & SW_WARNING and node.state == "OPERATION ENABLED"
    assert drive.state is od.State.OPERATION_ENABLED


def test_reset_communication_keeps_position_reset_node_does_not(bench) -> None:
    _, drive, _, node = bench
    node.sdo[od.POSITION_REFERENCE_TOKEN].raw = 77
    drive.motor_counts += 1000
    node.nmt.send_command(0x82)
    wait_for(lambda: node.nmt.state == "PRE-OPERATIONAL", 1.0, "boot-up")
    assert node.sdo[od.POSITION_ACTUAL].raw == 1000 and node.sdo[od.POSITION_REFERENCE_TOKEN].raw == 77
    node.nmt.send_command(0x81)
    wait_for(lambda: drive.position_counts == 0, 1.0, "power-on position")
    assert node.sdo[od.POSITION_REFERENCE_TOKEN].raw == 0


def test_slcan_adapter_on_a_pty_speaks_to_python_can() -> None:
    link = make_link("slcan", "adapter-test", sleep_after_open_s=0.0)
    agent = open_bus(link.agent_bus)
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as pool:  # the adapter answers while it is read
            version = pool.submit(agent.get_version, 2.0)
            while not version.done():
                link.drive_bus.recv(0.01)
            assert version.result() == (10, 13)
        frames = [can.Message(arbitration_id=0x601, data=b"\x40\x41\x60\x00\x00\x00\x00\x00", is_extended_id=False),
                  can.Message(arbitration_id=0x1ABCDE0, data=b"\x01", is_extended_id=True),
                  can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False)]
        for frame in frames:
            agent.send(frame)
            got = wait_for(lambda: link.drive_bus.recv(0.1), 2.0, "frame at the adapter")
            assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame, bytes(got.data)) == (
                frame.arbitration_id, frame.is_extended_id, frame.is_remote_frame, bytes(frame.data))
            link.drive_bus.send(frame)
            back = wait_for(lambda: agent.recv(0.1), 2.0, "frame at the agent")
            assert (back.arbitration_id, bytes(back.data), back.is_remote_frame) == (
                frame.arbitration_id, bytes(frame.data), frame.is_remote_frame)
    finally:
        agent.shutdown()
        link.drive_bus.shutdown()


def test_slcan_adapter_parses_a_burst_and_rings_on_malformed_frames() -> None:
    bus = SlcanPtyBus()
    port = os.open(bus.port_path, os.O_RDWR | os.O_NOCTTY)
    try:
        # One write: open, two good frames, a short data field, a bad dlc, a bad hex digit, a good remote frame.
        os.write(port, b"O\rt1232AABB\rT1ABCDE0F0\r\rt12320A\rt1239\rt1231ZZ\rr7011\r")
        frames = [bus.recv(1.0) for _ in range(3)]
        assert [(f.arbitration_id, f.is_extended_id, f.is_remote_frame, bytes(f.data)) for f in frames] == [
            (0x123, False, False, b"\xaa\xbb"), (0x1ABCDE0F, True, False, b""), (0x701, False, True, b"")]
        assert bus.recv(0.05) is None
        replies = b""
        while replies.count(b"\a") < 3 and (more := _read_port(port, 2.0)):
            replies += more
        assert replies == b"\r\a\a\a"  # O acknowledged, three malformed frames refused
    finally:
        os.close(port)
        bus.shutdown()


def _read_port(port: int, timeout_s: float) -> bytes:
    """What the adapter wrote to the agent's end within ``timeout_s`` (b"" for nothing)."""
    readable, _, _ = select.select([port], [], [], timeout_s)
    return os.read(port, 256) if readable else b""


def test_slcan_adapter_writes_a_batch_at_once() -> None:
    bus = SlcanPtyBus()
    port = os.open(bus.port_path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(port, b"O\r")
        wait_for(lambda: bus.recv(0.05) is None and bus.is_open, 2.0, "channel open")
        assert _read_port(port, 2.0) == b"\r"
        frames = [can.Message(arbitration_id=0x181 + n, data=bytes([n] * 8), is_extended_id=False) for n in range(2)]
        with bus.batch():
            for frame in frames:
                bus.send(frame)
            assert _read_port(port, 0.1) == b""  # held back until the batch ends
        assert _read_port(port, 2.0) == b"t18180000000000000000\rt18280101010101010101\r"  # one read: both
    finally:
        os.close(port)
        bus.shutdown()
