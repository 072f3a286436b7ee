"""Drive profiles (#12): a truck file names one per winch; it is checked against the drive's EDS, and a
profile that names no manufacturer object runs a drive whose EDS has none."""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
from collections.abc import Callable
from pathlib import Path

import can
import canopen
import pytest
import tomli_w
from helpers.truck import PROFILE_EDS, ROOT, hil_truck, make_config, truck_dict
from helpers.waiting import wait_for

from coordinator.cli.main import run
from firmware_host.agent import TruckAgent
from firmware_host.can import cia402 as od
from firmware_host.can.cia402 import State
from firmware_host.can.drive import DriveError
from firmware_host.can.probe import ProbeReport, probe_drive
from firmware_host.config import TruckConfig, TruckConfigError
from firmware_host.control.executor import MotionRefused
from firmware_host.control.homing_state import HomingRecord, HomingStore, check_held_homing
from firmware_host.drive_profile import (
    PROFILES_DIR,
    DriveProfileError,
    check_profile,
    load_profile,
    shipped_profiles,
)
from hil.drives.drive import DriveHost
from hil.world import World

STANDARD_EDS = PROFILE_EDS["cia402-standard"]
EMULATED_EDS = PROFILE_EDS["rdcr-emulated"]
ELMO_EDS = PROFILE_EDS["elmo-gold"]


def _winch_for(profile: str) -> Callable[[dict], None]:
    def mutate(data: dict) -> None:
        data["winches"]["w1"]["profile"] = profile
        data["winches"]["w1"]["eds"] = str(PROFILE_EDS[profile])
    return mutate


_standard_winch = _winch_for("cia402-standard")


def test_every_shipped_profile_has_an_eds_to_run_on() -> None:
    assert sorted(PROFILE_EDS) == shipped_profiles()


@pytest.mark.parametrize("name", shipped_profiles())
def test_every_shipped_profile_loads_and_names_its_sources(name: str) -> None:
    profile = load_profile(name, ROOT)
    assert profile.name == name and profile.references and profile.description


def test_each_profile_fits_its_emulated_eds_and_the_standard_eds_has_no_manufacturer_object() -> None:
    emulated, standard = canopen.import_od(str(EMULATED_EDS)), canopen.import_od(str(STANDARD_EDS))
    assert check_profile(load_profile("rdcr-emulated", ROOT), emulated) == []
    assert check_profile(load_profile("cia402-standard", ROOT), standard) == []
    assert not [index for index in standard if 0x2000 <= index <= 0x5FFF]
    assert check_profile(load_profile("rdcr-emulated", ROOT), standard) == [
        "0x1006:00 communication cycle period", "0x6007:00 abort connection option code",
        "0x2000:00 position reference token"]


def test_a_profile_naming_an_object_the_eds_lacks_is_one_error_naming_it(tmp_path: Path) -> None:
    text = (PROFILES_DIR / "rdcr-emulated.toml").read_text().replace("speed_limit_object = 0x607F",
                                                                      "speed_limit_object = 0x6080")
    (tmp_path / "vendor.toml").write_text(text.replace('name = "rdcr-emulated"', 'name = "vendor-x"'))
    with pytest.raises(TruckConfigError, match=r"winches\.w1\.eds: .* lacks what drive profile vendor-x needs: "
                                               r"0x6080:00 speed limit$"):
        make_config(tmp_path, mutate=lambda d: d["winches"]["w1"].update(profile=str(tmp_path / "vendor.toml")))


def test_a_profile_value_the_eds_refuses_is_named_with_the_eds_limits(tmp_path: Path) -> None:
    """Elmo's 0x6098 stops at 35: the rdcr-emulated profile's method 37 is refused before anything boots."""
    problems = check_profile(load_profile("rdcr-emulated", ROOT), canopen.import_od(str(ELMO_EDS)))
    assert "0x6098:00 homing method (current position) 37 (the EDS accepts -128 to 35)" in problems


@pytest.mark.parametrize(("text", "message"), [
    ("offset_object = 0x6040", "homing.offset_object: expected 0x607C or a manufacturer object"),
    ("offset_sign = 2", "homing.offset_sign: expected 1 or -1"),
])
def test_a_bad_homing_field_is_named(tmp_path: Path, text: str, message: str) -> None:
    base = (PROFILES_DIR / "rdcr-emulated.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(base.replace("[homing]\n", f"[homing]\n{text}\n"))
    with pytest.raises(DriveProfileError, match=message):
        load_profile(str(path), tmp_path)


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_a_drive_scaling_positions_unlike_the_truck_file_does_not_boot(tmp_path: Path) -> None:
    """A feed constant of 2048 units per revolution against the truck file's 4096 counts: every length would
    be off by 2, so the winch stays off with one line naming both."""
    eds = tmp_path / "half-feed.eds"
    eds.write_text(EMULATED_EDS.read_text().replace(
        "[6092sub1]\nParameterName=Feed\nObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=4096",
        "[6092sub1]\nParameterName=Feed\nObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=2048"))
    assert "DefaultValue=2048" in eds.read_text()
    config = make_config(tmp_path, mutate=lambda d: d["winches"]["w1"].update(eds=str(eds)))
    with pytest.raises(DriveError, match=r"winch w1: the drive counts 2048 position units per motor revolution "
                                         r"\(0x6092 feed 2048/1, 0x6091 gear 1/1\), the truck file's "
                                         r"drum.counts_per_rev is 4096"), hil_truck(config):
        pass


@pytest.mark.parametrize(("change", "message"), [
    ({"profile": "no-such-drive"},
     "no drive profile 'no-such-drive' (shipped: cia402-standard, elmo-gold, maxon-epos4, rdcr-emulated"),
    ({"profile": 5}, "winches.w1.profile: "),
])
def test_an_unknown_profile_is_named_with_the_shipped_ones(tmp_path: Path, change: dict, message: str) -> None:
    with pytest.raises(TruckConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        make_config(tmp_path, mutate=lambda d: d["winches"]["w1"].update(change))


@pytest.mark.parametrize(("text", "message"), [
    ("speed_limit_object = 0x6081", "speed_limit_object: expected 0x607F, 0x6080 or 0"),
    ("position_token = 0x6040", "position_token: must be a manufacturer object"),
    ("optional_objects = [0x6040]", "optional_objects: 24640 is not one the agent can do without"),
    ("warning_emcy = [[0xFF10, 0xFF00]]", "warning_emcy: expected [[low, high], ...]"),
    ("extra = 1", "unknown field(s) ['extra']"),
    ("quick_stop_option = 2", "quick_stop_option 2 ends with torque off before the agent can engage"),
    ("quick_stop_option = 9", "quick_stop_option: expected a 0x605A option code 0-8"),
    ('position_scaling = "gear"', "position_scaling: expected one of ('cia402', 'none')"),
])
def test_a_bad_profile_field_is_named(tmp_path: Path, text: str, message: str) -> None:
    base = (PROFILES_DIR / "rdcr-emulated.toml").read_text()
    key = text.split(" = ")[0]
    lines = [line for line in base.splitlines() if not line.startswith(f"{key} =")]
    lines.insert(lines.index("[homing]"), text)
    path = tmp_path / "bad.toml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DriveProfileError) as error:
        load_profile(str(path), tmp_path)
    assert message in str(error.value) and str(path) in str(error.value)


# After a drive power cycle with the agent down: why each profile's evidence says the homing is gone.
POWER_CYCLE_REASON = {"rdcr-emulated": "rebooted or its encoder lost position",
                      "cia402-standard": "the drive reports no homing since its power-up",
                      "elmo-gold": "the drive reports no homing since its power-up",
                      "maxon-epos4": "the drive reports no homing since its power-up"}


@pytest.mark.hil
@pytest.mark.timeout(60)
@pytest.mark.parametrize("profile", sorted(PROFILE_EDS))
def test_each_profile_boots_homes_runs_and_keeps_its_homing_but_not_across_a_power_cycle(
        tmp_path: Path, profile: str) -> None:
    """The emulator aborts any SDO to an object its EDS lacks, so an object outside the profile read or
    written fails the boot; the homing survives an agent restart on the profile's evidence and not a
    power cycle of the drive while the agent was down."""
    config = make_config(tmp_path, mutate=_winch_for(profile))
    world = World("virtual")
    try:
        with hil_truck(config, world) as (_, agent):
            executor = agent.executor("w1")
            executor.home()
            assert executor.status().homed
            target = executor.jog_by(0.05)
            _wait_settled_at(executor, target)
        with hil_truck(config, world) as (_, agent):
            status = agent.executor("w1").status()
            assert status.homed, status.unhomed_reason
            assert status.length_m == pytest.approx(target, abs=2e-3)
        world.inject("t1", "w1", "power_cycle")
        with hil_truck(config, world, enable=False) as (_, agent):
            status = agent.executor("w1").status()
            assert not status.homed
            assert POWER_CYCLE_REASON[profile] in status.unhomed_reason
    finally:
        world.stop()


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_optional_objects_a_drive_lacks_are_skipped_with_a_line(tmp_path: Path,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO), hil_truck(make_config(tmp_path, mutate=_standard_winch)):
        pass
    assert "has no 0x1006:00 (optional in drive profile cia402-standard): not set" in caplog.text
    assert "has no 0x6007:00" in caplog.text


@pytest.mark.hil
def test_the_elmo_model_keeps_its_brake_until_the_mask_gives_the_output_to_the_master() -> None:
    """0x60FE:02 defaults to 0 on an Elmo Gold: clearing 0x60FE:01 alone leaves the brake holding."""
    channel = f"elmo-{id(object())}"
    host = DriveHost(can.Bus(interface="virtual", channel=channel))
    drive = host.add_drive(1, None, ELMO_EDS, load_profile("elmo-gold", ROOT))
    host.start()
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        node = network.add_node(1, str(ELMO_EDS))
        node.sdo[od.DIGITAL_OUTPUTS][1].raw = 0
        assert drive.brake_engaged
        node.sdo[od.DIGITAL_OUTPUTS][2].raw = od.DO_BRAKE_ENGAGED
        assert not drive.brake_engaged
        node.sdo[od.DIGITAL_OUTPUTS][1].raw = od.DO_BRAKE_ENGAGED
        assert drive.brake_engaged
    finally:
        network.disconnect()
        host.stop()


@pytest.mark.hil
@pytest.mark.timeout(60)
@pytest.mark.parametrize("profile", sorted(PROFILE_EDS))
def test_the_brake_holds_the_load_while_the_agent_boots_the_drive(tmp_path: Path, profile: str) -> None:
    """From power-on (each drive's brake as its profile says) through the agent's boot, the loaded shaft does
    not move: the agent never releases a brake it takes over (on an Elmo, 0x60FE:01 is set before the 0x60FE:02
    mask gives the output to the master)."""
    config = make_config(tmp_path, mutate=_winch_for(profile))
    world = World("virtual")
    try:
        world.add_truck(config)
        drive = world.drive("t1", "w1")
        assert drive.load_torque_permille != 0 and drive.brake_engaged
        shaft = drive.motor_counts
        with hil_truck(config, world, enable=False) as (_, agent):
            assert agent.executor("w1").status().fault is None
            assert drive.brake_engaged and drive.motor_counts == shaft
    finally:
        world.stop()


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_a_warning_emcy_of_the_profile_is_logged_and_the_winch_keeps_running(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A drive warning (statusword bit 7, EMCY 0x4210) that the profile lists as one is logged and trips
    nothing; the same drive's EMCY outside the profile's warnings trips the winch."""
    profile = dataclasses.replace(load_profile("rdcr-emulated", ROOT), warning_emcy=((0x4200, 0x42FF),))
    config = make_config(tmp_path)
    config = dataclasses.replace(config, winches={"w1": dataclasses.replace(config.winches["w1"], profile=profile)})
    with caplog.at_level(logging.WARNING), hil_truck(config) as (world, agent):
        executor = agent.executor("w1")
        executor.home()
        world.inject("t1", "w1", "warning", code=0x4210)
        wait_for(lambda: "drive warning EMCY 0x4210 (error register 0x00)" in caplog.text, 3.0, "the warning logged")
        wait_for(lambda: agent.links["w1"].feedback().statusword & 0x80, 1.0, "statusword bit 7 in the TPDO")
        _wait_settled_at(executor, executor.jog_by(0.05))
        assert executor.status().fault is None
        world.inject("t1", "w1", "warning", on=False)
        wait_for(lambda: not agent.links["w1"].feedback().statusword & 0x80, 1.0, "statusword bit 7 clear")
        world.inject("t1", "w1", "warning", code=0x4310)  # not one of the profile's warnings
        fault = wait_for(lambda: executor.status().fault, 3.0, "a fault on an EMCY the profile does not list")
        assert fault.guard == "emcy" and "EMCY 0x4310" in fault.reason


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_a_drive_scaling_its_positions_runs_the_winch_in_the_truck_files_counts(tmp_path: Path) -> None:
    """The drive's position unit is 1/1000 of a motor revolution (0x6092 feed 1000, encoder 4096 increments per
    revolution) and so is the truck file's count: the agent boots, homes and moves the winch; the shaft turns by
    4.096 increments a count."""
    eds = tmp_path / "feed_1000.eds"
    text = EMULATED_EDS.read_text()
    feed = text[text.index("[6092sub1]"):]
    feed = feed[:feed.index("\n\n")]
    eds.write_text(text.replace(feed, feed.replace("DefaultValue=4096", "DefaultValue=1000")))

    def mutate(data: dict) -> None:
        data["winches"]["w1"]["eds"] = str(eds)
        data["winches"]["w1"]["drum"]["counts_per_rev"] = 1000

    config = make_config(tmp_path, mutate=mutate)
    with hil_truck(config) as (world, agent):
        executor = agent.executor("w1")
        executor.home()
        target = executor.jog_by(0.05)
        _wait_settled_at(executor, target)
        drive = world.drive("t1", "w1")
        counts = agent.links["w1"].feedback().position_counts
        assert drive.units_per_increment == pytest.approx(1000 / 4096)
        assert drive.position_counts == counts
        assert agent.links["w1"].model.length_m(drive.motor_counts) == pytest.approx(target, abs=2e-3)


def test_held_homing_needs_the_brake_engaged_at_the_last_stop_and_the_same_position(tmp_path: Path) -> None:
    store = HomingStore(tmp_path, "t1")
    identity = (0x524, 1, 1, 7)
    store.save(HomingRecord("w1", identity, 0, 1000, 10.0, "set_position", 0.0))
    assert "brake was released" in check_held_homing(store.load("w1"), identity, True, 1000, 5)
    store.mark_held("w1", 1200)
    assert check_held_homing(store.load("w1"), identity, True, 1203, 5) is None
    assert "moved by 50 counts" in check_held_homing(store.load("w1"), identity, True, 1250, 5)
    assert "no homing since its power-up" in check_held_homing(store.load("w1"), identity, False, 1200, 5)
    assert "different drive" in check_held_homing(store.load("w1"), (0x524, 1, 1, 8), True, 1200, 5)
    store.mark_held("w1", None)  # released again: a crash now leaves no evidence
    assert "brake was released" in check_held_homing(store.load("w1"), identity, True, 1200, 5)


def _wait_settled_at(executor, target_m: float) -> None:
    wait_for(lambda: executor.settled() and abs(executor.status().length_m - target_m) < 2e-3, 10.0,
             f"the winch settled at {target_m:.3f} m")


@pytest.mark.hil
@pytest.mark.timeout(60)
@pytest.mark.parametrize("profile", sorted(PROFILE_EDS))
def test_a_power_cycle_while_the_agent_runs_unhomes_and_stops_the_winch(tmp_path: Path, profile: str) -> None:
    """Before, the winch stayed homed (in memory) after its drive lost power under a running agent."""
    config = make_config(tmp_path, mutate=_winch_for(profile))
    world = World("virtual")
    try:
        with hil_truck(config, world) as (_, agent):
            executor = agent.executor("w1")
            executor.home()
            world.inject("t1", "w1", "power_cycle")
            wait_for(lambda: executor.status().fault is not None, 5.0, "a fault after the power cycle")
            status = executor.status()
            assert status.fault.guard == "drive_reboot" and not status.homed
            assert "booted again while the agent ran" in status.unhomed_reason
            executor.fault_reset()  # boots and configures the drive again: the winch works, unhomed
            assert executor.status().fault is None and not executor.status().homed
            executor.enable()
            executor.home()
            assert executor.status().homed
            _wait_settled_at(executor, executor.jog_by(0.05))
        with hil_truck(config, world, enable=False) as (_, agent):
            assert agent.executor("w1").status().homed  # homed again after the reset
    finally:
        world.stop()


# What `rdcr winch probe` reads from each profile's drive: vendor id, homing methods listed, modes (0x6502).
RDCR_MODES = ["homing", "cyclic synchronous position"]
ELMO_MODES = ["profile position", "profile velocity", "profile torque", "homing", "interpolated position",
              "cyclic synchronous position", "cyclic synchronous velocity", "cyclic synchronous torque"]
EPOS4_MODES = ["profile position", "profile velocity", "homing", "cyclic synchronous position",
               "cyclic synchronous velocity", "cyclic synchronous torque"]
PROBED = {"rdcr-emulated": (0x524, [35, 37, 17], RDCR_MODES), "cia402-standard": (0x524, [35, 37, 17], RDCR_MODES),
          "elmo-gold": (0x9A, [35, 17], ELMO_MODES), "maxon-epos4": (0xFB, [37, 17], EPOS4_MODES)}


@pytest.mark.hil
@pytest.mark.timeout(60)
@pytest.mark.parametrize("profile", sorted(PROFILE_EDS))
def test_rdcr_winch_probe_reports_a_drive_that_fits_its_profile(tmp_path: Path, profile: str,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    data = truck_dict()
    _winch_for(profile)(data)
    path = tmp_path / "truck.toml"
    path.write_text(tomli_w.dumps({**data, "state_dir": str(tmp_path / "state"),
                                   "blackbox_dir": str(tmp_path / "blackbox")}))
    assert run(["winch", "probe", "--config", str(path), "--hil", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["profile"] == profile and report["problems"] == []
    assert (report["identity"]["vendor_id"], report["homing_methods"], report["modes"]) == PROBED[profile]
    scaled = load_profile(profile, ROOT).position_scaling == "cia402"
    assert report["units_per_motor_rev"] == (data["winches"]["w1"]["drum"]["counts_per_rev"] if scaled else None)
    assert report["sto_open"] is (False if load_profile(profile, ROOT).sto_interlock_input else None)


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_rdcr_winch_probe_names_what_the_drive_lacks_though_its_eds_claims_it(tmp_path: Path) -> None:
    """The truck file's EDS says 0x2000, 0x1006 and 0x6007 exist; the drive on the bus is the standard one."""
    config = make_config(tmp_path)
    drive = dataclasses.replace(config, winches={"w1": dataclasses.replace(config.winches["w1"],
                                                                             eds_path=STANDARD_EDS)})
    report = _probe(config, drive)
    assert not report.ok
    assert report.missing == ["0x1006:00 communication cycle period", "0x6007:00 abort connection option code",
                              "0x2000:00 position reference token"]
    assert "PROBLEM: the drive does not answer 0x2000:00 position reference token" in report.text()


@pytest.mark.hil
def test_a_homing_method_the_drive_does_not_list_is_a_problem(tmp_path: Path) -> None:
    profile = dataclasses.replace(load_profile("rdcr-emulated", ROOT), switch_method=18)
    config = make_config(tmp_path)
    config = dataclasses.replace(config, winches={"w1": dataclasses.replace(config.winches["w1"], profile=profile)})
    report = _probe(config, config)
    assert report.problems == ["homing method 18 (switch) of profile rdcr-emulated is not in the drive's list "
                               "0x60E3 [35, 37, 17]"]


def _probe(config: TruckConfig, drive: TruckConfig) -> ProbeReport:
    """``rdcr winch probe``'s report of an agent with ``config`` on an emulated drive made from ``drive``."""
    world = World("virtual")
    try:
        world.add_truck(drive)
        agent = TruckAgent(config)
        try:
            return probe_drive(agent.links["w1"], 2.0)
        finally:
            agent.close()
    finally:
        world.stop()


def _two_winch_truck(eds: Path, data: dict | None = None) -> dict:
    """The example truck (or ``data``'s) with a second winch, w2 (node 2), on drive description ``eds``."""
    data = copy.deepcopy(data or truck_dict())
    data["winches"]["w2"] = {**copy.deepcopy(data["winches"]["w1"]), "node_id": 2, "eds": str(eds)}
    return data


@pytest.mark.hil
@pytest.mark.timeout(60)
@pytest.mark.parametrize("declared", [True, False], ids=["limit-in-eds", "limit-only-in-firmware"])
def test_a_drive_refusing_a_value_leaves_its_winch_disabled_and_the_other_running(tmp_path: Path,
                                                                                  declared: bool) -> None:
    """w2's drive accepts only 0 in 0x6066 (as an EPOS4 does: its following-error timeout is fixed). Declared
    in its EDS, the agent refuses before writing; only in its firmware (an EDS older than the drive), the drive
    answers the write with an abort. Either way one line names the winch and the object."""
    fixed = tmp_path / "fixed-fe-timeout.eds"
    fixed.write_text(EMULATED_EDS.read_text().replace(
        "[6066]\nParameterName=Following error time out\n",
        "[6066]\nParameterName=Following error time out\nLowLimit=0\nHighLimit=0\n", 1))
    data = truck_dict()  # one CAN channel for both: the drives' description and the agent's
    config = make_config(tmp_path, _two_winch_truck(fixed if declared else EMULATED_EDS, data))
    world = World("virtual")
    try:
        world.add_truck(make_config(tmp_path / "drives", _two_winch_truck(fixed, data)))
        with hil_truck(config, world, enable=False) as (world, agent):
            w1, w2 = agent.executor("w1"), agent.executor("w2")
            status = w2.status()
            assert status.fault is not None and status.fault.guard == "boot" and not status.homed
            expected = ("winch w2: 0x6066:00 needs 20, but the drive's EDS accepts 0 to 0" if declared
                        else "winch w2: writing 20 to 0x6066:00 failed")
            assert expected in status.fault.reason
            with pytest.raises(MotionRefused, match="winch w2"):
                w2.enable()
            w1.enable()
            w1.home()
            target = w1.jog_by(0.05)
            _wait_settled_at(w1, target)  # the other winch of the truck works
            drive = world.drive("t1", "w2")
            assert drive.state is State.SWITCH_ON_DISABLED and drive.brake_engaged  # never enabled, braked
            with pytest.raises(DriveError, match="0x6066"):
                w2.fault_reset()  # boots it again: still refused, still named
            assert w2.status().fault.guard == "boot"
    finally:
        world.stop()
