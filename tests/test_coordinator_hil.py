"""End to end on the HIL fleet: the coordinator, three real truck agents and the world (drives + plant),
each its own process: home through the coordinator, move with `rdcr move --wait`, stop mid-move, and
check the plant's true pose (not the coordinator's estimate).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers.coordinator import ROBOT_FILE, SITE_FILE, SITE_NAME
from helpers.waiting import wait_for

from coordinator.cli.main import run
from coordinator.client import CoordinatorClient
from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.robot import load_robot
from firmware_host import wire as p
from firmware_host.wire.key_file import load_keyring
from hil.fleet import HilFleet

pytestmark = pytest.mark.hil

EXAMPLES = ROBOT_FILE.parent
START_M = (0.0, 0.0, 3.0)


@pytest.fixture
def fleet(tmp_path: Path):
    hil = HilFleet(ROBOT_FILE, [EXAMPLES / f"truck-t{i}.toml" for i in (1, 2, 3)], SITE_FILE, tmp_path / "hil",
                   start_position_m=START_M, clock_offsets_s={"t1": 40.0, "t2": -7.5},
                   max_clock_uncertainty_ms=10.0)  # a loaded 2-core machine: ~1 ms with spikes
    try:
        yield hil.start()
    finally:
        hil.stop()


def plant_position_m(fleet: HilFleet) -> np.ndarray:
    return np.array(fleet.world_request({"query": "plant"})["plant"]["position_m"])


@pytest.mark.timeout(120)
def test_home_move_and_stop_on_the_hil_fleet(fleet: HilFleet, capsys, monkeypatch):
    robot = load_robot(ROBOT_FILE)
    monkeypatch.setenv("RDCR_CONNECT", fleet.endpoint)
    monkeypatch.setenv("RDCR_SITE", SITE_NAME)
    monkeypatch.setenv("RDCR_KEYS", str(fleet.key_path))
    with CoordinatorClient(fleet.endpoint, SITE_NAME, timeout_s=20.0, keyring=load_keyring(fleet.key_path)) as client:
        def status() -> dict:
            return client.request(p.StatusRequest()).data

        wait_for(lambda: all(t["present"] and t["clock_uncertainty_s"] for t in status()["trucks"]), 30.0,
                 "every agent to join")
        lengths = inverse_kinematics(robot, np.array(START_M))[0]
        last: dict = {}
        for attempt in range(2):
            # A loaded 2-core machine can make an emulated drive miss its master's heartbeat (a real fault
            # of the HIL, not of the coordinator): then reset and home again once, as an operator would.
            if attempt:
                assert run(["reset"]) == 0
                wait_for(lambda: not status()["faults"], 10.0, "the reset to clear the faults")
            for pair, length in zip(robot.pairs, lengths, strict=True):
                assert run(["home", pair.key, f"{length:.6f}"]) == 0
            wait_for(lambda: (last.update(status()) or last)["ready"] or last["faults"], 30.0, "homing")
            if last["ready"]:
                break
        assert last["ready"], last["not_ready"]

        target = np.array([1.0, 0.5, 3.2])
        assert run(["move", *map(str, target), "--wait"]) == 0
        assert "done: arrived" in capsys.readouterr().out
        assert plant_position_m(fleet) == pytest.approx(target, abs=0.01)  # the physical truth

        start, goal = target, np.array([-1.0, -0.5, 3.0])
        reply = client.request(p.MoveRequest(target_m=tuple(goal.tolist())))
        assert reply.ok, reply.message
        wait_for(lambda: (m := status()["move"])["state"] != "running" or m["progress"] > 0.4, 10.0,
                 "the second move to be under way")
        move = status()["move"]
        assert move["state"] == "running", move
        assert client.request(p.StopRequest(reason="hil")).ok
        wait_for(lambda: status()["move"]["state"] == "stopped", 10.0, "the stop")
        wait_for(lambda: status()["estimate"]["speed_mps"] < 1e-3, 5.0, "rest")
        position = plant_position_m(fleet)
        direction = (goal - start) / np.linalg.norm(goal - start)
        along_m = float((position - start) @ direction)
        off_path_m = float(np.linalg.norm(position - start - along_m * direction))
        assert off_path_m < 0.01 and 0.3 * np.linalg.norm(goal - start) < along_m < np.linalg.norm(goal - start)
