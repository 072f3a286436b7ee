"""Across processes, as on a truck: the HIL world process hosts the drive behind an slcan pseudo-terminal
that the agent opens like a USB-CAN adapter; agents come and go while the drive stays powered."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest
from helpers.truck import ROOT, WorldProcess, write_truck_file
from helpers.waiting import wait_for

from firmware_host.agent import TruckAgent
from firmware_host.can.bus import BulkSlcanBus, open_bus
from firmware_host.config import BusConfig, load_truck_config
from hil.links.slcan_pty import SlcanPtyBus

pytestmark = pytest.mark.hil


@pytest.fixture
def world(tmp_path: Path):
    world = WorldProcess([write_truck_file(tmp_path, "slcan", "/dev/null", "world.toml")])
    try:
        yield world
    finally:
        world.close()


def _agent_file(tmp_path: Path, world: WorldProcess) -> Path:
    return write_truck_file(tmp_path, "slcan", world.buses["t1"]["channel"], "agent.toml")


def _drive(world: WorldProcess) -> dict:
    return world.command(truck="t1", winch="w1", query="drive")["drive"]


@pytest.mark.timeout(60)
def test_homing_survives_an_agent_restart_over_slcan(tmp_path: Path, world: WorldProcess) -> None:
    config = load_truck_config(_agent_file(tmp_path, world))
    agent = TruckAgent(config)
    try:
        agent.start()
        executor = agent.executor("w1")
        executor.enable()
        assert _drive(world)["state"] == "OPERATION ENABLED"
        executor.home()
        executor.jog_by(0.2)
        wait_for(executor.settled, 5.0, "jog over slcan")
    finally:
        agent.close()
    drive = _drive(world)
    assert drive["state"] == "SWITCH ON DISABLED" and drive["brake_engaged"] and drive["token"] != 0
    agent = TruckAgent(config)
    try:
        agent.start()
        status = agent.executor("w1").status()
        assert status.homed, status.unhomed_reason
        wait_for(lambda: abs(agent.executor("w1").status().length_m - 10.2) < 1e-3, 2.0, "length kept")
    finally:
        agent.close()
    world.command(truck="t1", winch="w1", fault="power_cycle")
    agent = TruckAgent(config)
    try:
        agent.start()
        assert "rebooted" in agent.executor("w1").status().unhomed_reason
    finally:
        agent.close()


@pytest.mark.timeout(60)
def test_killed_agent_process_leaves_a_braked_drive(tmp_path: Path, world: WorldProcess) -> None:
    path = _agent_file(tmp_path, world)
    agent = subprocess.Popen([sys.executable, "-c", "from firmware_host.service import main; main()",
                              "--config", str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True)
    try:
        line = agent.stdout.readline()  # first status line: enabled and holding
        assert '"mode": "running"' in line, line
        assert _drive(world)["state"] == "OPERATION ENABLED"
        agent.send_signal(signal.SIGKILL)
        agent.wait(timeout=5)
        drive = wait_for(lambda: (d := _drive(world))["state"] == "FAULT" and d, 3.0, "drive fault after silence")
        assert drive["brake_engaged"] and drive["fault_code"] == 0x8130
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait(timeout=5)


@pytest.mark.timeout(30)
def test_the_agent_side_slcan_bus_reads_batched_frames_in_order() -> None:
    """The adapter writes a SYNC's answers in one go: the agent's bus (one read per batch, not per byte)
    hands them over whole and in order, then a frame split across two writes, and sends its own."""
    adapter = SlcanPtyBus()
    bus = open_bus(BusConfig("slcan", adapter.port_path, sleep_after_open_s=0.0))
    try:
        assert isinstance(bus, BulkSlcanBus)
        wait_for(lambda: adapter.recv(0.05) is None and adapter.is_open, 5.0, "the adapter opened by the bus")
        frames = [can.Message(arbitration_id=0x180 + i, is_extended_id=False, data=bytes([i, 0xA5, i]))
                  for i in range(1, 4)]
        with adapter.batch():
            for frame in frames:
                adapter.send(frame)
        received = [bus.recv(2.0) for _ in frames]
        assert [(m.arbitration_id, bytes(m.data)) for m in received] == [(f.arbitration_id, bytes(f.data))
                                                                        for f in frames]
        os.write(adapter._leader, b"t2812DE")  # the first half of a frame ...
        assert bus.recv(0.05) is None
        os.write(adapter._leader, b"AD\r")  # ... and the rest
        split = bus.recv(2.0)
        assert (split.arbitration_id, bytes(split.data)) == (0x281, b"\xde\xad")
        bus.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=b"\x01\x02"))
        echoed = wait_for(lambda: adapter.recv(0.05), 5.0, "the agent's frame at the adapter")
        assert (echoed.arbitration_id, bytes(echoed.data)) == (0x201, b"\x01\x02")
    finally:
        bus.shutdown()
        adapter.shutdown()
