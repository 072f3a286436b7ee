"""Every guard and every injected drive fault, with the reaction the truck file assigns to it."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers.truck import PROFILE_EDS, CosineMove, hil_truck, make_config
from helpers.waiting import wait_for

from firmware_host.can import cia402 as od
from firmware_host.can.drive import DriveError
from firmware_host.control.executor import MotionRefused, WinchExecutor
from firmware_host.control.setpoints import Setpoint
from hil.drives.drive import EmulatedDrive
from hil.world import World

pytestmark = pytest.mark.hil  # emulated drives and the truck agent on a CAN bus


@dataclasses.dataclass
class Ramp:
    """length = start + rate * (t - t0) from t0 on, at a constant rate (a fleet-like source)."""

    start_m: float
    rate_mps: float
    t0_s: float
    needs_homing: bool = True

    def sample(self, t_s: float) -> Setpoint:
        return Setpoint(self.start_m + self.rate_mps * max(t_s - self.t0_s, 0.0), self.rate_mps)


@contextlib.contextmanager
def homed(tmp_path: Path, mutate: Callable[[dict], None] | None = None
          ) -> Iterator[tuple[World, Any, WinchExecutor, EmulatedDrive]]:
    with hil_truck(make_config(tmp_path, mutate=mutate)) as (world, agent):
        executor = agent.executor("w1")
        executor.home()
        yield world, agent, executor, world.drive("t1", "w1")


def fault_of(executor: WinchExecutor, timeout_s: float = 3.0):
    return wait_for(lambda: executor.status().fault, timeout_s, "a latched fault")


def assert_held(executor: WinchExecutor, drive: EmulatedDrive) -> None:
    """Reaction hold: stop ramp on the path, still enabled, motion refused until reset."""
    wait_for(executor.settled, 3.0, "stop ramp")
    assert executor.status().mode == "running" and drive.state is od.State.OPERATION_ENABLED
    with pytest.raises(MotionRefused, match="fault latched"):
        executor.jog(0.1)
    executor.fault_reset()
    executor.jog_by(0.01)


def assert_braked_off(executor: WinchExecutor, drive: EmulatedDrive, timeout_s: float = 3.0) -> None:
    """Reactions quick_stop / brake_disable: brake engaged, then torque off."""
    wait_for(lambda: executor.status().mode == "off", timeout_s, "winch off")
    assert drive.brake_engaged  # engaged before the disabling controlword went out
    wait_for(lambda: drive.state in (od.State.SWITCH_ON_DISABLED, od.State.FAULT), 1.0, "torque off")
    position = drive.position_counts
    wait_for(lambda: executor.status().drive_state in ("SWITCH ON DISABLED", "FAULT"), 1.0, "drive disabled")
    assert drive.position_counts == position  # braked: the load does not pay cable out
    with pytest.raises(MotionRefused, match="fault latched"):
        executor.enable()


def jog_out(executor: WinchExecutor) -> None:
    executor.jog_by(1.0, speed_mps=0.5)


def test_length_limit_quick_stops(tmp_path: Path) -> None:
    with homed(tmp_path, lambda d: d["winches"]["w1"]["limits"].update(max_length_m=10.3)) as (_, agent, ex, drive):
        ex.set_source(CosineMove(10.0, 0.6, agent.clock.now(), 2.0))
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("length_limit", "quick_stop")
        assert "outside [2.0, 10.3] m" in fault.reason
        assert_braked_off(ex, drive)
        assert ex.status().length_m < 10.32


def test_speed_limit_holds(tmp_path: Path) -> None:
    with homed(tmp_path) as (_, agent, ex, drive):
        ex.set_source(Ramp(10.0, 1.5, agent.clock.now()))
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("speed_limit", "hold")
        assert_held(ex, drive)


def test_acceleration_limit_holds(tmp_path: Path) -> None:
    with homed(tmp_path) as (_, agent, ex, drive):
        ex.set_source(Ramp(10.0, 0.8, agent.clock.now() + 0.05))  # rate steps from 0 to 0.8 m/s
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("accel_limit", "hold")
        assert_held(ex, drive)


def test_following_error_of_a_jammed_drum_quick_stops(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "jam")
        jog_out(ex)
        fault = fault_of(ex)
        assert fault.guard == "following_error" and fault.reaction == "quick_stop"
        assert_braked_off(ex, drive)


def test_slack_cable_holds(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        jog_out(ex)
        world.inject("t1", "w1", "load_torque", torque_permille=0)
        fault = fault_of(ex)
        assert fault.guard == "slack" and "below 50.0 N" in fault.reason
        world.inject("t1", "w1", "load_torque", torque_permille=drive.load_torque_permille or 40)
        assert_held(ex, drive)


def test_overload_quick_stops(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        jog_out(ex)
        world.inject("t1", "w1", "load_torque", torque_permille=20000)
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("overload", "quick_stop")
        assert_braked_off(ex, drive)


def test_reaction_is_a_choice_of_the_truck_file(tmp_path: Path) -> None:
    with homed(tmp_path, lambda d: d["winches"]["w1"].setdefault("reactions", {}).update(slack="brake_disable")) as (
            world, _, ex, drive):
        jog_out(ex)
        world.inject("t1", "w1", "load_torque", torque_permille=0)
        assert fault_of(ex).reaction == "brake_disable"
        assert_braked_off(ex, drive)


def test_lost_drive_heartbeat_brakes_and_disables(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "drop_frames", count=10_000, cob_ids=[0x701])
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("heartbeat", "brake_disable")
        assert "heartbeat lost" in fault.reason
        assert_braked_off(ex, drive)


def test_missing_tpdos_brake_and_disable(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "drop_frames", count=50, cob_ids=[0x181])
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("missing_tpdo", "brake_disable")
        assert_braked_off(ex, drive)


def test_a_few_dropped_tpdos_are_tolerated(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, _drive):
        world.inject("t1", "w1", "drop_frames", count=2, cob_ids=[0x181])
        ex.jog_by(0.1)
        wait_for(ex.settled, 3.0, "jog")
        assert ex.status().fault is None


def test_delayed_frames_count_as_missing(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "delay_frames", delay_s=0.3)
        assert fault_of(ex).guard == "missing_tpdo"
        world.inject("t1", "w1", "clear")
        assert_braked_off(ex, drive)


def test_silent_drive_is_never_disabled_without_a_confirmed_brake(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "silence")
        assert fault_of(ex).guard == "missing_tpdo"
        with pytest.raises(DriveError, match="disable timed out"):
            ex.disable(timeout_s=0.8)
        assert drive.state is od.State.OPERATION_ENABLED  # still holding with torque
        world.inject("t1", "w1", "clear")
        assert_braked_off(ex, drive)


def test_drive_fault_emcy_brakes_and_needs_an_explicit_reset(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "drive_fault", code=0x4210)
        fault = fault_of(ex)
        assert fault.guard in ("emcy", "drive_fault") and fault.reaction == "brake_disable"
        assert_braked_off(ex, drive)
        assert drive.state is od.State.FAULT
        ex.fault_reset()
        wait_for(lambda: drive.state is od.State.SWITCH_ON_DISABLED, 1.0, "drive reset")
        ex.enable()
        assert ex.status().homed  # a drive fault keeps the position reference


def test_bus_off_trips_and_the_drive_protects_itself(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "bus_off")
        fault = fault_of(ex)
        assert fault.guard == "bus_error"
        # the deaf drive misses the truck computer's heartbeat and brakes itself
        wait_for(lambda: drive.state is od.State.FAULT and drive.brake_engaged, 2.0, "drive self-protection")
        assert drive.fault_code == od.EMCY_HEARTBEAT


def test_encoder_jump_brakes_and_unhomes(tmp_path: Path) -> None:
    with homed(tmp_path) as (world, _, ex, drive):
        world.inject("t1", "w1", "encoder_jump", delta_counts=100_000)
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("encoder_jump", "brake_disable")
        assert_braked_off(ex, drive)
        status = ex.status()
        assert not status.homed and "jumped" in status.unhomed_reason


def test_position_loss_unhomes_across_restart(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    world = World("virtual")
    try:
        with hil_truck(config, world) as (_, agent):
            ex = agent.executor("w1")
            ex.home()
            world.inject("t1", "w1", "position_loss")
            fault = fault_of(ex)
            assert fault.guard == "encoder_jump" and "EMCY 0x7305" in fault.reason
            assert_braked_off(ex, world.drive("t1", "w1"))
            assert not ex.status().homed
        with hil_truck(config, world, enable=False) as (_, agent):
            reason = agent.executor("w1").status().unhomed_reason
            assert "homing invalidated: winch w1: drive sent EMCY 0x7305" in reason
    finally:
        world.stop()


@pytest.mark.parametrize("profile", ["rdcr-emulated", "elmo-gold", "maxon-epos4"])
def test_safe_torque_off_is_reported_and_blocks_reset(tmp_path: Path, profile: str) -> None:
    """Reported by 0x60FD bit 3 and its EMCY (rdcr-emulated), or by the EMCY alone (elmo-gold's and
    maxon-epos4's profiles do not take 0x60FD bit 3 for the STO chain; maxon's code is 0x8A88)."""
    def use_profile(data: dict) -> None:
        data["winches"]["w1"].update(profile=profile, eds=str(PROFILE_EDS[profile]))

    with homed(tmp_path, use_profile) as (world, _, ex, drive):
        world.inject("t1", "w1", "sto")
        fault = fault_of(ex)
        assert (fault.guard, fault.reaction) == ("sto", "brake_disable")
        assert "safe-torque-off" in fault.reason
        assert ("EMCY 0x8A88" in fault.reason) == (profile == "maxon-epos4")
        assert_braked_off(ex, drive)
        assert ex.status().sto_open
        with pytest.raises(DriveError, match="stays in FAULT"):
            ex.fault_reset()
        world.inject("t1", "w1", "sto", on=False)
        ex.fault_reset()
        ex.enable()


def test_agent_death_faults_the_drive_which_keeps_its_reference(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    world = World("virtual")
    try:
        with hil_truck(config, world) as (_, agent):
            agent.executor("w1").home()
            agent.close(disable=False)  # the truck computer stops talking, drive still enabled
            drive = world.drive("t1", "w1")
            wait_for(lambda: drive.state is od.State.FAULT, 2.0, "heartbeat-consumer fault")
            assert drive.brake_engaged and drive.fault_code == od.EMCY_HEARTBEAT
        with hil_truck(config, world, enable=False) as (_, agent):
            ex = agent.executor("w1")
            assert ex.status().homed
            assert fault_of(ex).guard == "drive_fault"
            ex.fault_reset()
            ex.enable()
    finally:
        world.stop()
