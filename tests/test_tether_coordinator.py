"""The coordinator's tether logic against a test-only tether agent peer (its own Zenoh session, real messages).

The peer advertises one winch with role "tether", publishes telemetry whose tension and rate the test sets,
answers clock queries and logs the signed commands it receives. The coordinator runs in-process (its
trucks absent: the tether needs none of them). Checks the payload's hysteresis and quantisation, stale
telemetry, the planning and estimator models, the JogBy/Hold commands sent, and the refusals.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from helpers.coordinator import ROBOT_FILE, SITE_FILE, SITE_NAME
from helpers.waiting import wait_for

from coordinator.cli.fleet import format_status
from coordinator.errors import InputError
from coordinator.model.robot import GRAVITY_MPS2, load_robot
from coordinator.model.site import load_site
from coordinator.service.coordinator import Coordinator
from coordinator.zenoh_session import free_tcp_endpoint, open_session
from firmware_host import wire as p
from firmware_host.runtime.clock import Clock
from firmware_host.wire.key_file import Keyring, generate_key_file

AGENT = "ee"
ROBOT_MASS_KG = 50.0


class TetherPeer:
    """A test-only tether agent: Presence with a tether winch, telemetry of ``tension_n``/``rate_mps``."""

    def __init__(self, endpoint: str, keyring: Keyring, *, role: str = "tether") -> None:
        self.clock = Clock()
        self.tension_n, self.rate_mps, self.length_m, self.homed, self.fault = 147.0, 0.0, 0.5, True, ""
        self.silent = threading.Event()
        self.role = role
        self.commands: list[object] = []
        self.verifier = p.CommandVerifier(keyring, clock=self.clock.now)
        self.outbox = p.Outbox(AGENT, clock=self.clock.now)
        self.session = open_session(connect=[endpoint])
        key = lambda leaf: p.truck_key(SITE_NAME, AGENT, leaf)  # noqa: E731
        self._keys = key
        self._entities = [
            p.declare_clock_responder(self.session, key("clock"), self.clock.now, self.outbox),
            self.session.declare_subscriber(key("command"), self._on_command),
            self.session.liveliness().declare_token(key("presence")),
        ]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._report, daemon=True)
        self._thread.start()

    def _on_command(self, sample: object) -> None:
        verdict = self.verifier.verify(sample.payload, str(sample.key_expr))
        if verdict.accepted:
            self.commands.append(verdict.message.body)

    def sent(self, kind: type) -> list:
        return [body for body in self.commands if isinstance(body, kind)]

    def _report(self) -> None:
        while not self._stop.wait(0.04):
            if self.silent.is_set():
                continue
            limits = p.WinchLimits("tether", 0.2, 25.0, 0.3, 0.5, 0.0, 600.0, self.role)
            self.session.put(self._keys("presence"), self.outbox.pack(self._keys("presence"),
                                                                      p.Presence(AGENT, [limits], 0.2)))
            telemetry = p.WinchTelemetry("tether", self.length_m, self.rate_mps, self.tension_n, "operation_enabled",
                                         p.RUNNING_MODE, self.homed, self.fault)
            self.session.put(self._keys("telemetry"), self.outbox.pack(self._keys("telemetry"),
                                                                       p.Telemetry(AGENT, [telemetry])))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.session.close()


@pytest.fixture
def rig(tmp_path: Path):
    keyring = generate_key_file(tmp_path / "keys.toml", "k1")
    endpoint = free_tcp_endpoint()
    session = open_session(listen=[endpoint])
    coordinator = Coordinator(session, load_site(SITE_FILE), load_robot(ROBOT_FILE), keyring,
                              state_dir=tmp_path / "state", tether_agent=AGENT)
    coordinator.start()
    peer = TetherPeer(endpoint, keyring)
    try:
        wait_for(lambda: coordinator.fleet.clock_estimate(AGENT) is not None, 10.0, "clock sync with the peer")
        yield coordinator, peer
    finally:
        peer.close()
        coordinator.close()
        session.close()


def _tether(coordinator: Coordinator) -> dict:
    return coordinator.status()["tether"]


def _payload_is(coordinator: Coordinator, kg: float, carrying: bool) -> None:
    wait_for(lambda: (t := _tether(coordinator))["payload_kg"] == kg and t["carrying"] is carrying, 5.0,
             f"payload {kg} kg, carrying {carrying}")


@pytest.mark.timeout(60)
def test_an_unhomed_tether_measures_no_payload(rig):
    """Before homing the drum's layer radius is unknown, so its torque is no tension: the 17.5 kg that a
    15 kg daughter reads at the wrong radius must never reach the planning model."""
    coordinator, peer = rig
    _payload_is(coordinator, 15.0, True)
    peer.tension_n, peer.homed = 172.0, False
    wait_for(lambda: _tether(coordinator)["payload_source"] == "last known (winch not homed)", 5.0, "unhomed seen")
    assert _tether(coordinator)["payload_kg"] == 15.0
    assert coordinator.tether.planning_robot().platform.mass_kg == ROBOT_MASS_KG + 15.0
    peer.homed = True
    _payload_is(coordinator, 17.5, True)  # homed: the tension is the tether's again


@pytest.mark.timeout(60)
def test_payload_follows_the_tension_with_hysteresis(rig):
    coordinator, peer = rig
    _payload_is(coordinator, 15.0, True)  # 147 N / g = 14.99 kg, in 0.5 kg steps
    table = format_status(coordinator.status())  # what `rdcr status` prints
    assert f"tether {AGENT}/" in table and "carrying 15.0 kg" in table
    assert f"platform mass {ROBOT_MASS_KG + 15.0:.1f} kg" in table
    assert coordinator.tether.planning_robot().platform.mass_kg == ROBOT_MASS_KG + 15.0
    assert coordinator.estimator.robot.platform.mass_kg == ROBOT_MASS_KG + 15.0
    assert coordinator.estimator.robot_hash == coordinator.robot_hash  # the published model stays the file's
    peer.tension_n = 40.0  # between the thresholds: still carrying, the payload follows
    _payload_is(coordinator, 4.0, True)
    peer.tension_n = 20.0  # below the release threshold: set down
    _payload_is(coordinator, 0.0, False)
    assert coordinator.tether.planning_robot() is coordinator.robot
    assert coordinator.estimator.robot is coordinator.robot
    peer.tension_n = 40.0  # not above the carry threshold: still resting
    wait_for(lambda: _tether(coordinator)["tension_n"] == 40.0, 5.0, "the new tension seen")
    assert _tether(coordinator)["payload_kg"] == 0.0
    peer.tension_n = 30.0 * GRAVITY_MPS2
    _payload_is(coordinator, 30.0, True)
    # A faulted drive (torque off, the load on its brake) reads ~0 N: that is no touchdown.
    peer.tension_n, peer.fault = 0.0, "heartbeat: winch tether: drive heartbeat lost"
    wait_for(lambda: "not holding the load" in _tether(coordinator)["payload_source"], 5.0, "the fault seen")
    assert _tether(coordinator)["payload_kg"] == 30.0 and _tether(coordinator)["carrying"]
    peer.tension_n, peer.fault = 30.0 * GRAVITY_MPS2, ""
    wait_for(lambda: _tether(coordinator)["payload_source"] == "tension", 5.0, "the fault cleared")
    peer.silent.set()  # stale telemetry: the last known payload stays
    wait_for(lambda: _tether(coordinator)["payload_source"].startswith("last known"), 5.0, "telemetry stale")
    assert _tether(coordinator)["payload_kg"] == 30.0
    assert coordinator.tether.planning_robot().platform.mass_kg == ROBOT_MASS_KG + 30.0


@pytest.mark.timeout(60)
def test_lower_raise_and_stop_send_jog_by_and_hold(rig):
    coordinator, peer = rig
    _payload_is(coordinator, 15.0, True)
    reply = coordinator.handle(_request(coordinator, p.TetherRequest("lower", 1.5, 0.2)))
    assert reply.ok and reply.data["target_m"] == pytest.approx(2.0)
    wait_for(lambda: peer.sent(p.JogBy), 5.0, "JogBy at the peer")
    assert peer.sent(p.JogBy) == [p.JogBy("tether", 1.5, 0.2)]
    # Sent and not yet seen moving: busy until it arrives (or stops, faults or times out); moves are refused.
    assert any("tether ee/tether is lowering to 2.000 m" in text for text in coordinator.status()["not_ready"])
    peer.rate_mps = 0.2
    wait_for(lambda: "moving at +0.200" in _tether(coordinator)["busy"], 5.0, "the tether seen moving")
    refused = coordinator.handle(_request(coordinator, p.TetherRequest("raise", 0.5)))
    assert not refused.ok and refused.code == "refused" and "moving at +0.200 m/s" in refused.message
    assert coordinator.handle(_request(coordinator, p.TetherRequest("stop"))).ok
    wait_for(lambda: peer.sent(p.Hold), 5.0, "Hold at the peer")
    assert peer.sent(p.Hold) == [p.Hold("tether")]
    peer.rate_mps, peer.length_m = 0.0, 1.3
    wait_for(lambda: not _tether(coordinator)["busy"], 5.0, "the tether at rest")
    assert not any("tether" in text for text in coordinator.status()["not_ready"])
    reply = coordinator.handle(_request(coordinator, p.TetherRequest("raise", 0.8)))  # default speed
    assert reply.ok, reply.message
    wait_for(lambda: len(peer.sent(p.JogBy)) == 2, 5.0, "the second JogBy")
    assert peer.sent(p.JogBy)[1] == p.JogBy("tether", -0.8, 0.1)


def _request(coordinator: Coordinator, body: object) -> bytes:
    """A request signed with the site keys (the coordinator's own key file), as `rdcr --keys` sends it."""
    return p.Outbox("tester", keyring=coordinator.fleet.outbox.keyring).pack(p.coordinator_request_key(SITE_NAME), body)


@pytest.mark.timeout(60)
def test_refusals_name_the_reason(rig):
    coordinator, peer = rig
    wait_for(lambda: _tether(coordinator)["length_m"] is not None, 5.0, "tether telemetry")

    def refused(body: p.TetherRequest) -> str:
        reply = coordinator.handle(_request(coordinator, body))
        assert not reply.ok, reply
        return f"{reply.code}: {reply.message}"

    assert refused(p.TetherRequest("lower", 0.0)).startswith("invalid_input: tether lower ee: the length must be > 0")
    assert "exceeds the winch's 0.3 m/s" in refused(p.TetherRequest("lower", 1.0, 0.5))
    assert "length limits [0.2, 25.0] m (now 0.500 m)" in refused(p.TetherRequest("raise", 0.4))
    peer.homed = False
    wait_for(lambda: _tether(coordinator)["homed"] is False, 5.0, "unhomed seen")
    assert "not homed, so it jogs 0.5 m at most (asked 0.6 m)" in refused(p.TetherRequest("lower", 0.6))
    peer.homed, peer.fault = True, "overload: winch tether: pair tension 700 N above 600 N"
    wait_for(lambda: _tether(coordinator)["fault"], 5.0, "the fault seen")
    assert "the winch is faulted (overload" in refused(p.TetherRequest("lower", 0.1))
    peer.fault = ""
    wait_for(lambda: not _tether(coordinator)["fault"], 5.0, "the fault cleared")
    assert coordinator.handle(_request(coordinator, p.EStopRequest("test"))).ok
    assert "e-stop latched" in refused(p.TetherRequest("lower", 0.1))
    assert coordinator.handle(_request(coordinator, p.TetherRequest("stop"))).ok  # a stop is always accepted
    assert not peer.sent(p.JogBy)


@pytest.mark.timeout(60)
def test_an_agent_without_one_tether_winch_is_refused(tmp_path: Path):
    keyring = generate_key_file(tmp_path / "keys.toml", "k1")
    endpoint = free_tcp_endpoint()
    session = open_session(listen=[endpoint])
    coordinator = Coordinator(session, load_site(SITE_FILE), load_robot(ROBOT_FILE), keyring,
                              state_dir=tmp_path / "state", tether_agent=AGENT)
    coordinator.start()
    peer = TetherPeer(endpoint, keyring, role="pair")
    try:
        wait_for(lambda: coordinator.fleet.view(AGENT).presence is not None, 10.0, "presence of the peer")
        reply = coordinator.handle(_request(coordinator, p.TetherRequest("stop")))
        assert not reply.ok and 'exactly one winch with role "tether" (it has tether=pair)' in reply.message
        assert _tether(coordinator)["payload_kg"] == 0.0  # no tether winch: no payload
    finally:
        peer.close()
        coordinator.close()
        session.close()


def test_no_tether_agent_and_a_tether_agent_named_like_a_truck(tmp_path: Path):
    keyring = generate_key_file(tmp_path / "keys.toml", "k1")
    site, robot = load_site(SITE_FILE), load_robot(ROBOT_FILE)
    with pytest.raises(InputError, match="tether agent 't1' is a truck of the site file"):
        Coordinator(None, site, robot, keyring, state_dir=tmp_path / "state", tether_agent="t1")
    session = open_session(listen=[free_tcp_endpoint()])
    try:
        coordinator = Coordinator(session, site, robot, keyring, state_dir=tmp_path / "state")
        reply = coordinator.handle(_request(coordinator, p.TetherRequest("lower", 1.0)))
        assert not reply.ok and "has no tether agent (start rdcr-coordinator with --tether-agent" in reply.message
        assert coordinator.status()["tether"]["agent"] is None
        assert coordinator.tether.planning_robot() is coordinator.robot
    finally:
        session.close()


@pytest.mark.timeout(60)
def test_shutdown_holds_a_moving_tether(rig):
    coordinator, peer = rig
    peer.rate_mps = 0.1
    wait_for(lambda: _tether(coordinator)["busy"], 5.0, "the tether seen moving")
    coordinator.close()  # the rig's own close afterwards does nothing
    wait_for(lambda: peer.sent(p.Hold), 5.0, "Hold at the peer")
