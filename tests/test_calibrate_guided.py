"""`rdcr calibrate guided` end to end on the HIL fleet, driven by a scripted operator.

The HIL plant runs the true robot (the paper's example); the crew's robot file has every pole top a
few centimetres off, and is installed on the running coordinator first (``InstallRobotRequest``), so
the coordinator moves and estimates with the wrong model as it would before a calibration. The
operator answers the session's prompts through its stdin: goes to each suggested point, fine-tunes,
records, and types as the mark's surveyed position the plant's true position of the control point
(minus the control point height): the mark is where the platform truly is. The calibration the
session installs must be much closer to the truth than the crew's file.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from helpers.fleet import EXAMPLES, ROBOT_FILE, SITE_FILE, TRUCK_FILES, FleetRun

from coordinator.calibration.guided import LengthReadingRefused, calibrated_robot_path, pair_lengths, read_pair_lengths
from coordinator.calibration.measurements import load_measurements
from coordinator.cli.main import run as run_rdcr
from coordinator.client import CoordinatorClient
from coordinator.model.robot import load_robot, save_robot
from firmware_host import wire as p
from firmware_host.wire.key_file import load_keyring
from hil.fleet import HilFleet, all_homed, all_present, home_all, start_move, wait_move_end, wait_status

HEIGHT_M = 2.0
REGION = "-1.5,-1.5 1.5,-1.5 1.5,1.5 -1.5,1.5"
START_M = (0.0, 0.0, HEIGHT_M)  # over the middle of the region
SPEED_MPS = 0.5
# On a loaded 2-core machine the world process stalls and the emulated drives lag up to ~0.35 s behind
# their setpoints; the HIL's following-error allowance (30 mm + 0.2 s x speed) then trips above ~0.2 m/s.
# This test is about calibration: its trucks allow a lag of 0.6 s at speed.
FOLLOWING_ERROR = {"base_m": 0.05, "per_speed_s": 0.6, "drive_window_m": 0.5}
# Pole-top errors of the crew's robot file (per pair, metres).
POLE_ERRORS_M = np.array([[0.06, -0.04, 0.05], [-0.05, 0.03, -0.06], [0.04, 0.06, 0.05]])
TIMING = ("clock", "telemetry", "moving at", "jog of", "first chunks took", "authority lapsed")
RDCR = [sys.executable, "-c", "from coordinator.cli.main import main; main()"]


class Session:
    """The `rdcr calibrate guided` process and its prompts."""

    def __init__(self, argv: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self.stderr = log_path.open("w")
        self.process = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.stderr,
                                        start_new_session=True)
        self.transcript = ""

    def read(self, until: str | None = "\n> ", timeout_s: float = 40.0) -> str:
        """Output up to the next prompt (or, ``until=None``, to the end); AssertionError after the timeout."""
        assert self.process.stdout is not None
        text = ""
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as selector:
            selector.register(self.process.stdout, selectors.EVENT_READ)
            while until is None or not text.endswith(until):
                left = deadline - time.monotonic()
                if left <= 0 or not selector.select(left):
                    raise AssertionError(f"no {until!r} within {timeout_s} s; got:\n{text}\nstderr:\n"
                                         f"{self.log_path.read_text()[-2000:]}")
                chunk = os.read(self.process.stdout.fileno(), 65536).decode()
                if not chunk:
                    break
                text += chunk
        self.transcript += text
        return text

    def answer(self, line: str, **kwargs: float) -> str:
        """Send one answer; the output up to the next prompt."""
        assert self.process.stdin is not None
        self.transcript += line + "\n"
        self.process.stdin.write((line + "\n").encode())
        self.process.stdin.flush()
        return self.read(**kwargs)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(timeout=10)
        self.stderr.close()


@contextlib.contextmanager
def _homed_fleet(workdir: Path, on_started: Callable[[HilFleet], None]) -> Iterator[FleetRun]:
    """The paper example's HIL fleet, every pair homed at START_M; every process ends on the way out.
    ``on_started(fleet)`` runs once every process is up, before the homing.

    A loaded 2-core machine can make an emulated drive miss its master's heartbeat while the fleet comes
    up (a fault of the HIL, not of what is tested here): then reset and home again, as the crew would.
    The clock bound to start a move is 5 ms for the same reason (the field's 1 ms is tested elsewhere).
    """
    trucks = []
    for source in TRUCK_FILES:
        data = tomllib.loads(source.read_text())
        for winch in data["winches"].values():
            winch["eds"] = str((source.parent / winch["eds"]).resolve())
            winch["following_error"].update(FOLLOWING_ERROR)
        trucks.append(workdir.parent / f"loaded-{source.name}")
        trucks[-1].write_text(tomli_w.dumps(data))
    fleet = HilFleet(ROBOT_FILE, trucks, SITE_FILE, workdir, START_M, max_clock_uncertainty_ms=5.0)
    client = None
    try:
        fleet.start()
        on_started(fleet)
        client = CoordinatorClient(fleet.endpoint, fleet.site_name, timeout_s=20.0, sender="guided-test",
                                   keyring=load_keyring(fleet.key_path))
        robot = load_robot(ROBOT_FILE)
        wait_status(client, lambda data: all_present(data, 5e-3), 60.0, "every truck present")
        for attempt in range(3):
            if attempt:
                assert client.request(p.ResetRequest()).ok
                wait_status(client, lambda data: not data["faults"], 10.0, "the reset to clear the faults")
            home_all(client, robot, START_M)
            data = wait_status(client, lambda data: all_homed(data) or data["faults"], 30.0, "homing")
            if all_homed(data) and not data["faults"]:
                break
        else:
            raise AssertionError(f"homing failed three times: {data['faults']}")
        yield FleetRun(fleet, client, robot)
    finally:
        if client is not None:
            client.close()
        fleet.stop()


def _ready(run: FleetRun, timeout_s: float = 90.0) -> dict:
    """Wait until the fleet is ready to move; reset (as the crew would) when a stall of the loaded machine's
    world process made the drives miss their heartbeats."""
    deadline = time.monotonic() + timeout_s
    while True:
        left_s = max(1.0, deadline - time.monotonic())
        data = wait_status(run.client, lambda data: data["ready"] or data["faults"], left_s, "the fleet ready to move")
        if data["ready"]:
            return data
        assert time.monotonic() < deadline, f"the fleet never became ready: {data['not_ready']}"
        assert run.client.request(p.ResetRequest()).ok
        time.sleep(0.5)


def _goto(session: Session, command: str = "goto") -> str:
    """Move until the move is done. On the loaded machine a start may be refused or a move stopped for timing
    (clock, stale telemetry) or fail (a stalled truck did not play it), or an emulated drive may fall behind
    or miss a heartbeat (a fault stops the move, and its winch reads no tension until re-enabled): then reset
    if needed, as the crew would, and go again."""
    for _ in range(12):
        text = session.answer(command)
        if " done" in text:
            return text
        if "fault" in text or "measured tension" in text:
            assert "Reset sent" in session.answer("reset")
        elif " failed: " not in text:  # a move the trucks did not play (a truck stalled): go again
            assert ("refused" in text or " stopped: " in text) and any(word in text for word in TIMING), text
        time.sleep(0.5)
    raise AssertionError(f"{command} never completed:\n{text}")


def _record(session: Session, run: FleetRun) -> str:
    """Record a point: the mark is where the plant truly holds the control point, minus its height."""
    for _ in range(5):
        text = session.answer("record")
        if "surveyed position of the mark" in text:
            break
        # A loaded machine may delay telemetry, or the platform may still settle: wait, record again.
        assert "cannot read the pair lengths" in text and ("telemetry" in text or "changed by" in text), text
        time.sleep(0.5)
    assert "surveyed position of the mark" in text, text
    mark = run.fleet.plant_position_m() - np.array([0.0, 0.0, HEIGHT_M])
    text = session.answer(" ".join(f"{v:.5f}" for v in mark))
    assert "1-sigma" in text, text
    return session.answer("0.001")


def _pole_errors_m(robot_path: Path, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(load_robot(robot_path).pulleys_m.mean(axis=1) - truth, axis=1)


@pytest.mark.hil
@pytest.mark.timeout(170)
def test_guided_calibration_on_the_hil_installs_a_model_closer_to_the_truth(tmp_path: Path, capsys) -> None:
    true_robot = load_robot(ROBOT_FILE)
    truth = true_robot.pulleys_m.mean(axis=1)
    crew_robot = true_robot.with_pulleys(true_robot.pulleys_m + POLE_ERRORS_M[:, None, :])
    robot_path = save_robot(crew_robot, tmp_path / "robot.toml")
    measurements_path = tmp_path / "measurements.toml"
    expected_output = calibrated_robot_path(robot_path)
    argv: list[str] = []
    sessions: list[Session] = []

    def start_session(fleet: HilFleet) -> None:  # the CLI's start-up (15-40 s under load) overlaps the homing
        argv.extend([*RDCR, "calibrate", "guided", str(robot_path), str(measurements_path), "--connect",
                     fleet.endpoint, "--site-name", fleet.site_name, "--keys", str(fleet.key_path), "--timeout", "30",
                     "--control-point-height-m", str(HEIGHT_M)])
        sessions.append(Session([*argv, "--region", REGION, "--spacing-m", "1", "--speed", str(SPEED_MPS)],
                                tmp_path / "guided.stderr"))

    try:
        with _homed_fleet(tmp_path / "fleet", start_session) as run:
            session = sessions[0]
            # The crew's (wrong) model runs on the coordinator, as it would before calibration.
            reply = run.client.request(p.InstallRobotRequest(robot_path.read_text()))
            assert reply.ok, reply.message
            ready = _ready(run)
            assert ready["robot_hash"] == crew_robot.model_hash()
            # A file of another pair layout or broken TOML is invalid input, and changes nothing.
            for text in ("pair = [", (EXAMPLES / "square-4pair.toml").read_text()):
                refused = run.client.request(p.InstallRobotRequest(text))
                assert not refused.ok and refused.code == "invalid_input", refused.message

            text = session.read(timeout_s=90.0)
            assert "next point g1: put a mark near" in text, text
            # Lengths are refused while a winch jogs (the operator jogs, then records too early).
            assert "jog t1/w1" in session.answer("jog t1/w1 -0.02 1.0")
            text = session.answer("record")
            assert "refused: cannot read the pair lengths now" in text and "jog of t1/w1 running" in text, text
            assert not measurements_path.exists()
            for number in range(1, 5):
                _goto(session)
                if number == 2:
                    _goto(session, "nudge 0.03 -0.02 0.0")  # a fine correction over the mark
                text = _record(session, run)
                assert f"point g{number} saved" in text, text
                assert len(load_measurements(measurements_path).points) == number  # written after every point
                if number < 3:
                    assert f"next point g{number + 1}" in text, text
                    continue
                assert "pole tops (crossbar centre)" in text and "install this calibration" in text, text
                if number == 3:
                    assert "no redundancy" in text, text  # three points: the paper's three spheres
                    text = session.answer("no")
                    assert "next point g4" in text, text
            assert "residuals: RMS" in text, text
            text = session.answer("yes", until=None)
            assert session.process.wait(timeout=30) == 0, session.transcript + session.log_path.read_text()
            assert f"wrote {expected_output}" in text and "every truck runs model" in text, text
            installed = load_robot(expected_output)
            assert run.status()["robot_hash"] == installed.model_hash()
            before, after = _pole_errors_m(robot_path, truth), _pole_errors_m(expected_output, truth)
            assert np.all(after < 0.25 * before), (before, after)

            # Every truck confirmed the calibrated model: moves start; no model is installed while one runs.
            here = np.array(_ready(run)["estimate"]["position_m"])
            target = tuple(np.add(here, (0.2, 0.0, 0.0)).tolist())
            move = start_move(run.client, p.MoveRequest(target, speed_mps=SPEED_MPS))
            assert move.ok, move.message
            refused = run.client.request(p.InstallRobotRequest(robot_path.read_text()))
            assert not refused.ok and f"install refused: move {move.move_id} is" in refused.message, refused.message
            assert wait_move_end(run.client, move.move_id, 30.0)["state"] == "done"
            assert run.status()["robot_hash"] == installed.model_hash()
            audit = [json.loads(line) for line in (run.fleet.workdir / "audit.jsonl").read_text().splitlines()]
            installs = [entry for entry in audit if entry["request"]["type"] == "install_robot"]
            assert [entry["accepted"] for entry in installs] == [True, False, False, True, False]

            # A scripted session (in this process: the CLI's start-up is slow on a loaded machine) resumes
            # the file, solves, declines, and ends when its script does (exit 3).
            script = tmp_path / "script.txt"
            script.write_text("# resume and look\nwhere\nsolve\nno\n")
            capsys.readouterr()
            assert run_rdcr([*argv[len(RDCR):], "--script", str(script)]) == 3
            output = capsys.readouterr()
            assert "resuming" in output.out and "4 point(s)" in output.out, output.out
            assert "install this calibration" in output.out and "input ended" in output.err, output.err
    finally:
        for session in sessions:
            session.close()
    with capsys.disabled():
        print(f"pole-top errors before {np.round(before * 1e3, 1)} mm, after {np.round(after * 1e3, 1)} mm")


def test_calibrated_robot_path_never_names_an_existing_file(tmp_path: Path) -> None:
    robot = tmp_path / "site-robot.toml"
    robot.write_text("")
    first = calibrated_robot_path(robot)
    assert first == tmp_path / "site-robot-calibrated.toml"
    first.with_suffix(".report.txt").write_text("")  # a report alone is enough to move on
    second = calibrated_robot_path(robot)
    assert second == tmp_path / "site-robot-calibrated-2.toml"


def _status(**winch: object) -> dict:
    """A coordinator status with three trucks at rest, homed and fresh; ``winch`` overrides t2/w1's fields."""
    trucks = []
    for number, name in enumerate(("t1", "t2", "t3")):
        reading = {"winch": "w1", "length_m": 28.0 + number, "rate_mps": 0.0, "homed": True, "fault": ""}
        if name == "t2":
            reading.update(winch)
        trucks.append({"name": name, "present": True, "absent_reason": "", "telemetry_age_s": 0.05,
                       "winches": [reading]})
    return {"move": None, "jogs": [], "trucks": trucks}


def test_pair_lengths_are_read_in_file_order_only_from_homed_resting_fresh_winches() -> None:
    robot = load_robot(ROBOT_FILE)
    lengths, problems = pair_lengths(_status(), robot)
    assert problems == [] and list(lengths) == robot.keys and lengths["t3/w1"] == 30.0
    for fields, expected in (({"homed": False}, "t2/w1: winch not homed"),
                             ({"rate_mps": 0.01}, "t2/w1: winch moving at +0.010 m/s"),
                             ({"fault": "following_error"}, "t2/w1: fault following_error")):
        assert any(expected in text for text in pair_lengths(_status(**fields), robot)[1]), (fields, expected)
    stale = _status()
    stale["trucks"][0]["telemetry_age_s"] = 2.0
    stale["move"] = {"move_id": "m1", "state": "stopping"}
    assert pair_lengths(stale, robot)[1] == ["move m1 is stopping",
                                             "pair t1/w1: telemetry of t1 is 2.00 s old (limit 0.4 s)"]


def test_read_pair_lengths_averages_and_refuses_a_swinging_platform() -> None:
    robot = load_robot(ROBOT_FILE)
    readings = iter([_status(length_m=29.0 + 0.0002 * k) for k in range(5)])
    lengths = read_pair_lengths(lambda: next(readings), robot, period_s=0.0)
    assert lengths["t2/w1"] == pytest.approx(29.0004)
    swinging = iter([_status(length_m=29.0 + 0.001 * k) for k in range(5)])
    with pytest.raises(LengthReadingRefused, match=r"t2/w1: its length changed by 4\.0 mm"):
        read_pair_lengths(lambda: next(swinging), robot, period_s=0.0)
    with pytest.raises(LengthReadingRefused, match="winch not homed"):
        read_pair_lengths(lambda: _status(homed=False), robot, period_s=0.0)
