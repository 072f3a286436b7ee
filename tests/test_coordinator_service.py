"""The coordinator service as a separate process: status, refusals, bad requests, audit log, clean exit."""

from __future__ import annotations

import math
import os
import resource
import socket
from pathlib import Path

import msgspec
import numpy as np
import pytest
from helpers.coordinator import ROBOT_FILE, SITE_FILE, SITE_NAME, ServiceProcess
from helpers.geometry import example_site_text

from coordinator.client import CoordinatorClient
from coordinator.errors import InputError
from coordinator.model.robot import load_robot, save_robot
from coordinator.model.site import load_site
from coordinator.motion.path_runner import AUTHORITY_CLOCK_MARGIN_S, MotionConfig
from coordinator.service.audit import read_audit_log
from coordinator.service.coordinator import Coordinator
from coordinator.service.main import main
from coordinator.zenoh_session import free_tcp_endpoint
from firmware_host import wire as p
from firmware_host.wire.key_file import generate_key_file, load_keyring

pytestmark = pytest.mark.hil


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory):
    directory = tmp_path_factory.mktemp("service")
    generate_key_file(directory / "keys.toml", "k1")
    process = ServiceProcess(free_tcp_endpoint(), directory / "keys.toml", directory / "state")
    try:
        yield process
    finally:
        process.kill()


@pytest.fixture
def client(service: ServiceProcess):
    with CoordinatorClient(service.endpoint, SITE_NAME, timeout_s=10.0, sender="tester",
                           keyring=load_keyring(service.keys)) as connection:
        yield connection


def raw_request(client: CoordinatorClient, body_bytes: bytes) -> p.OperatorReply:
    """Send a hand-made body (header and envelope built like the protocol does) and return the reply."""
    header = msgspec.msgpack.encode(p.Header(p.PROTOCOL_VERSION, "tester", 7, 1, 0.0))
    payload = msgspec.msgpack.encode(p.Envelope(msgspec.Raw(header), msgspec.Raw(body_bytes)))
    key = p.coordinator_request_key(SITE_NAME)
    replies = list(client.session.get(key, payload=payload, timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    return p.unpack(replies[0].ok.payload, key, p.OperatorReply).body


@pytest.mark.timeout(60)
def test_status_names_missing_trucks_and_move_is_refused(service: ServiceProcess, client: CoordinatorClient):
    logged = len(read_audit_log(service.audit_log))
    status = client.request(p.StatusRequest())
    assert status.ok
    assert status.data["site"] == SITE_NAME and status.data["robot"] == "paper-triangle"
    assert [truck["present"] for truck in status.data["trucks"]] == [False, False, False]
    assert not status.data["ready"]

    reply = client.request(p.MoveRequest(target_m=(1.0, 0.0, 3.0)))
    assert not reply.ok and reply.code == "refused"
    for truck in ("t1", "t2", "t3"):
        assert f"truck {truck} not present" in reply.message
    assert "no position estimate" in reply.message

    entries = read_audit_log(service.audit_log)[logged:]
    assert [entry["request"]["type"] for entry in entries] == ["move"]  # status is not a command
    assert entries[0]["requester"] == "tester" and entries[0]["accepted"] is False
    assert "truck t1 not present" in entries[0]["reason"]


@pytest.mark.timeout(60)
def test_bad_requests_get_clear_codes(service: ServiceProcess, client: CoordinatorClient):
    logged = len(read_audit_log(service.audit_log))
    nan_move = msgspec.msgpack.encode({"type": "move", "target_m": [math.nan, 0.0, 3.0]})
    reply = raw_request(client, nan_move)
    assert not reply.ok and reply.code == "invalid_input"
    assert "target_m" in reply.message and "finite" in reply.message

    unknown = raw_request(client, msgspec.msgpack.encode({"type": "teleport", "where": 1}))
    assert not unknown.ok and unknown.code == "invalid_input"

    key = p.coordinator_request_key(SITE_NAME)
    garbage = list(client.session.get(key, payload=b"\x93not msgpack at all", timeout=10.0))
    garbage_reply = p.unpack(garbage[0].ok.payload, key, p.OperatorReply).body
    assert not garbage_reply.ok and garbage_reply.code == "invalid_input"

    # A truck the site does not have: invalid input naming the site's trucks.
    jog = client.request(p.JogRequest(truck="t9", winch="w1", rate_mps=0.1, duration_s=1.0))
    assert not jog.ok and jog.code == "invalid_input" and "t9" in jog.message and "t1" in jog.message
    # A scan's capture naming a camera the robot does not have: refused before any precondition, naming both.
    scan = client.request(p.PathRequest([(0.0, 0.0, 5.0)], capture=p.ScanCapture("thermal9", 1.0)))
    assert not scan.ok and scan.code == "invalid_input" and "thermal9" in scan.message and "nadir" in scan.message

    assert client.request(p.StatusRequest()).ok  # still serving
    entries = read_audit_log(service.audit_log)[logged:]
    assert [entry["accepted"] for entry in entries] == [False, False, False, False, False]
    assert entries[0]["requester"] == "tester" and entries[0]["request"]["type"] == "malformed"
    assert entries[2]["requester"] == "?"  # not even a header
    assert entries[3]["request"] == p.to_builtins(p.JogRequest("t9", "w1", 0.1, 1.0))


def signed_request(client: CoordinatorClient, payload: bytes) -> p.OperatorReply:
    """Send a ready-made payload on the request key and return the reply."""
    key = p.coordinator_request_key(SITE_NAME)
    replies = list(client.session.get(key, payload=payload, timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    return p.unpack(replies[0].ok.payload, key, p.OperatorReply).body


@pytest.mark.timeout(60)
def test_requests_that_act_must_be_signed_fresh_and_new(service: ServiceProcess, client: CoordinatorClient,
                                                        tmp_path: Path):
    logged = len(read_audit_log(service.audit_log))
    key = p.coordinator_request_key(SITE_NAME)
    home = p.HomeRequest("t1", "w1", 20.0)
    site_keys = load_keyring(service.keys)
    signed = p.Outbox("operator", keyring=site_keys).pack(key, home)
    envelope = msgspec.msgpack.decode(signed, type=p.Envelope)
    unsigned = msgspec.msgpack.encode(p.Envelope(envelope.header, envelope.body))
    forged = p.Outbox("operator", keyring=generate_key_file(tmp_path / "other.toml", "k1")).pack(key, home)
    stale = p.Outbox("operator", keyring=site_keys, clock=lambda: 0.0).pack(key, home)
    for payload, reason in ((unsigned, "unsigned"), (forged, "bad_mac"), (stale, "stale")):
        reply = signed_request(client, payload)
        assert not reply.ok and reply.code == "unauthenticated", reply
        assert reply.message.startswith(f"HomeRequest refused: {reason}: ") and "--keys" in reply.message
    first = signed_request(client, signed)  # accepted, and answered: no truck t1 to home here
    assert first.code != "unauthenticated" and "truck t1 not present" in first.message, first
    replayed = signed_request(client, signed)
    assert replayed.code == "unauthenticated" and "replayed" in replayed.message, replayed
    with CoordinatorClient(service.endpoint, SITE_NAME, timeout_s=10.0, sender="crew-phone") as keyless:
        assert keyless.request(p.StopRequest("anyone may stop")).ok  # stop, e-stop and status need no key
        with pytest.raises(InputError, match="MoveRequest must be signed with the site key: give --keys"):
            keyless.request(p.MoveRequest(target_m=(1.0, 0.0, 3.0)))  # refused before anything is sent
    entries = read_audit_log(service.audit_log)[logged:]
    assert [entry["code"] for entry in entries[:3]] == ["unauthenticated"] * 3
    assert [entry["accepted"] for entry in entries] == [False] * 5 + [True]  # the stop


@pytest.mark.timeout(60)
def test_estop_latches_across_restart_and_sigterm_exits_zero(tmp_path: Path):
    generate_key_file(tmp_path / "keys.toml", "k1")
    first = ServiceProcess(free_tcp_endpoint(), tmp_path / "keys.toml", tmp_path / "state")
    try:
        with CoordinatorClient(first.endpoint, SITE_NAME, timeout_s=10.0) as client:
            assert client.request(p.EStopRequest("drill")).ok
        assert first.stop() == 0
    finally:
        first.kill()
    second = ServiceProcess(free_tcp_endpoint(), tmp_path / "keys.toml", tmp_path / "state")
    try:
        with CoordinatorClient(second.endpoint, SITE_NAME, timeout_s=10.0,
                               keyring=load_keyring(tmp_path / "keys.toml")) as client:
            status = client.request(p.StatusRequest()).data
            assert status["estop_latched"] and status["estop_reason"] == "drill"
            refused = client.request(p.MoveRequest(target_m=(0.0, 0.0, 3.0)))
            assert not refused.ok and "e-stop latched" in refused.message
            assert client.request(p.ResetRequest()).ok is False  # no truck reachable to reset ...
            assert not client.request(p.StatusRequest()).data["estop_latched"]  # ... but the latch is cleared
        assert second.stop() == 0
    finally:
        second.kill()


def _may_take_realtime(priority: int) -> bool:
    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= priority


@pytest.mark.timeout(60)
@pytest.mark.skipif(not _may_take_realtime(3), reason="needs root or an RLIMIT_RTPRIO of at least 3")
def test_realtime_priority_covers_every_thread_zenoh_included(tmp_path: Path):
    generate_key_file(tmp_path / "keys.toml", "k1")
    service = ServiceProcess(free_tcp_endpoint(), tmp_path / "keys.toml", tmp_path / "state",
                             options=["--realtime-priority", "3"])
    try:
        with CoordinatorClient(service.endpoint, SITE_NAME, timeout_s=10.0) as client:
            assert client.request(p.StatusRequest()).ok  # serving, Zenoh's threads all started
        threads = [int(task.name) for task in Path(f"/proc/{service.process.pid}/task").iterdir()]
        assert len(threads) > 5
        policies = {thread: os.sched_getscheduler(thread) for thread in threads}
        assert set(policies.values()) == {os.SCHED_FIFO}, policies
        assert {os.sched_getparam(thread).sched_priority for thread in threads} == {3}
        assert service.stop() == 0
    finally:
        service.kill()


@pytest.mark.timeout(30)
def test_bad_files_exit_2_naming_what(tmp_path: Path, capsys):
    generate_key_file(tmp_path / "keys.toml", "k1")
    two_trucks = tmp_path / "site.toml"
    text = example_site_text()
    two_trucks.write_text(text[: text.rindex("[[truck]]")])  # t3 left out: the robot's pair t3/w1 has no truck
    common = ["--robot", str(ROBOT_FILE), "--listen", free_tcp_endpoint(), "--state-dir", str(tmp_path / "state")]
    for argv, expected in (
        (["--site", str(two_trucks), "--keys", str(tmp_path / "keys.toml")], "t3/w1"),
        (["--site", str(SITE_FILE), "--keys", str(tmp_path / "missing.toml")], "missing.toml"),
        (["--site", str(SITE_FILE), "--keys", str(tmp_path / "keys.toml"), "--max-clock-uncertainty-ms", "nan"],
         "clock uncertainty bound"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, *common])
        assert exit_info.value.code == 2
        error = capsys.readouterr().err
        assert expected in error and "Traceback" not in error


@pytest.mark.timeout(10)
def test_a_motion_config_granting_beyond_the_trucks_cap_is_refused():
    """Grants that reach further ahead than a truck takes (``MAX_AUTHORITY_AHEAD_S``, less room for the clock
    error) would be refused on every move: the configuration is, at load."""
    default = MotionConfig()
    assert default.lead_s + default.authority_horizon_s <= p.MAX_AUTHORITY_AHEAD_S - AUTHORITY_CLOCK_MARGIN_S
    with pytest.raises(InputError, match=r"lead_s \+ authority_horizon_s = 1.9 s exceeds 1.8 s: the trucks refuse"):
        MotionConfig(authority_horizon_s=1.6)
    with pytest.raises(InputError, match="more than 2 s ahead"):
        MotionConfig(lead_s=1.0, authority_horizon_s=1.5)


@pytest.mark.timeout(30)
def test_a_corrupt_epoch_file_is_an_input_error_naming_it(tmp_path: Path):
    """The operators' high-water epochs cannot be trusted: the coordinator refuses to start (exit 2 in main)."""
    path = tmp_path / "operator-epochs.json"
    path.write_text('{"epochs": {"ops.laptop": -3}}')
    with pytest.raises(InputError) as error:  # before the session is used
        Coordinator(None, load_site(SITE_FILE), load_robot(ROBOT_FILE), generate_key_file(tmp_path / "keys.toml", "k1"),
                    state_dir=tmp_path)
    assert str(error.value) == (f'{path}: not an epoch file ({{"epochs": {{sender: integer 0 <= e < 2**53}}}}); '
                                "check it, then delete it to start afresh")


@pytest.mark.timeout(60)
def test_systemd_ready_watchdog_and_stopping(tmp_path: Path):
    generate_key_file(tmp_path / "keys.toml", "k1")
    socket_path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as notify:
        notify.bind(str(socket_path))
        notify.settimeout(10.0)
        service = ServiceProcess(free_tcp_endpoint(), tmp_path / "keys.toml", tmp_path / "state",
                                 env={"NOTIFY_SOCKET": str(socket_path), "WATCHDOG_USEC": "400000"})
        try:
            assert notify.recv(4096).decode().startswith("READY=1\nSTATUS=serving")
            assert notify.recv(4096).decode() == "WATCHDOG=1"  # every 0.2 s while the supervisor cycles
            assert notify.recv(4096).decode() == "WATCHDOG=1"
            assert service.stop() == 0
            messages = []
            while not messages or messages[-1] == "WATCHDOG=1":
                messages.append(notify.recv(4096).decode())
            assert messages[-1].startswith("STOPPING=1")
        finally:
            service.kill()


@pytest.mark.timeout(60)
def test_an_installed_calibration_survives_a_restart_until_the_robot_file_changes(tmp_path: Path):
    keys = tmp_path / "keys.toml"
    generate_key_file(keys, "k1")
    robot_file = tmp_path / "robot.toml"
    robot_file.write_text(ROBOT_FILE.read_text())
    base = load_robot(robot_file)
    calibrated = base.with_pulleys(base.pulleys_m + np.array([0.0, 0.0, 0.05]), name="calibrated")  # 5 cm taller
    calibrated_text = save_robot(calibrated, tmp_path / "calibrated.toml").read_text()

    def running_hash() -> str:
        service = ServiceProcess(free_tcp_endpoint(), keys, tmp_path / "state", robot=robot_file)
        try:
            with CoordinatorClient(service.endpoint, SITE_NAME, timeout_s=10.0, keyring=load_keyring(keys)) as client:
                if not (tmp_path / "state" / "installed-robot.json").exists():
                    reply = client.request(p.InstallRobotRequest(calibrated_text))
                    assert reply.ok and "kept in" in reply.message, reply.message
                running = client.request(p.StatusRequest()).data["robot_hash"]
            assert service.stop() == 0
            return running
        finally:
            service.kill()

    assert running_hash() == calibrated.model_hash()  # installed
    assert running_hash() == calibrated.model_hash()  # restarted on the same robot file: still calibrated
    robot_file.write_text(robot_file.read_text() + "# re-surveyed\n")  # the operator's newer decision
    assert running_hash() == base.model_hash()
