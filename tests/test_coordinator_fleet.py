"""The coordinator process driving test-only truck peers (separate Zenoh sessions, skewed clocks).

Checks the move orchestration on the wire: signed chunks in each truck's clock, authority before t0,
streaming ahead of authority, and the pull-in on an operator stop, a lost truck and an e-stop.
"""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers.coordinator import ROBOT_FILE, SITE_NAME, ServiceProcess, TruckPeer
from helpers.waiting import wait_for

from coordinator.cli.main import run
from coordinator.client import CoordinatorClient
from coordinator.model.robot import load_robot
from coordinator.motion.path_runner import MotionConfig
from coordinator.service.audit import read_audit_log
from coordinator.zenoh_session import free_tcp_endpoint
from firmware_host import wire as p
from firmware_host.runtime.epoch_file import EpochFile
from firmware_host.wire.key_file import generate_key_file
from firmware_host.wire.timescale import ramp_extent_s

pytestmark = pytest.mark.hil

START_M = (0.0, 0.0, 3.0)
OFFSETS_S = {"t1": 1000.0, "t2": -50.0, "t3": 0.0}
SAME_INSTANT_S = 1e-3  # the coordinator's clock estimate is good to 1 ms


class Rig:
    """A coordinator process, a client and one peer per truck."""

    def __init__(self, tmp_path: Path, *, follow: bool = False) -> None:
        self.key_path = tmp_path / "keys.toml"
        self.keyring = generate_key_file(self.key_path, "k1")
        self.robot = load_robot(ROBOT_FILE)
        self.service = ServiceProcess(free_tcp_endpoint(), tmp_path / "keys.toml", tmp_path / "state")
        self.client = CoordinatorClient(self.service.endpoint, SITE_NAME, timeout_s=10.0, sender="tester",
                                        keyring=self.keyring)
        self.peers = {name: TruckPeer(self.service.endpoint, name, self.robot, START_M, self.keyring,
                                      offset_s=offset, follow=follow)
                      for name, offset in OFFSETS_S.items()}

    def status(self) -> dict:
        reply = self.client.request(p.StatusRequest())
        assert reply.ok
        return reply.data

    def wait_ready(self) -> dict:
        return wait_for(lambda: (status := self.status())["ready"] and status, 20.0, "the fleet to be ready")

    def start_move(self, target_m: tuple[float, float, float] = (1.0, 0.0, 3.0)) -> p.OperatorReply:
        """Start a move and wait for its third authority on every truck.

        A start refused for timing alone (a loaded machine missing the lead) is retried: that refusal is
        the coordinator's correct answer, not what these tests are about.
        """
        for _ in range(3):
            reply = self.client.request(p.MoveRequest(target_m=target_m))
            if reply.ok or "sending its first chunks took" not in reply.message:
                break
            self.wait_ready()
        assert reply.ok, reply.message
        for peer in self.peers.values():
            wait_for(lambda peer=peer: len(peer.commands(p.Authority, reply.move_id)) >= 3, 10.0,
                     f"authority on {peer.truck}")
        return reply

    def close(self) -> None:
        for peer in self.peers.values():
            peer.close()
        self.client.close()
        self.service.kill()


@pytest.fixture
def rig(tmp_path: Path):
    setup = Rig(tmp_path)
    try:
        yield setup
    finally:
        setup.close()


def coordinator_instant(peer: TruckPeer, truck_time_s: float) -> float:
    """A truck-clock time as coordinator-clock time, with the true offset (the test can read both clocks)."""
    return truck_time_s - peer.offset_now_s()


def pulled_in(peer: TruckPeer, move_id: str | None = None) -> p.Authority | None:
    """The first authority (of ``move_id``) that moved T_a earlier than the one before it, or None."""
    grants = [r.body for r in peer.commands(p.Authority) if move_id is None or r.body.move_id == move_id]
    return next((later for earlier, later in itertools.pairwise(grants) if later.until_s < earlier.until_s),
                None)


@pytest.mark.timeout(90)
def test_move_streams_signed_chunks_in_truck_clocks_and_stop_pulls_in(rig: Rig):
    rig.peers["t1"].max_speed_mps = 0.2  # t1's winch is slow: the whole move must slow down for it
    wait_for(lambda: rig.status()["trucks"][0]["limits"].get("w1", {}).get("max_speed_mps") == 0.2, 10.0,
             "t1's slow winch in its presence")
    status = rig.wait_ready()
    for truck in status["trucks"]:
        assert truck["model_ok"]
        true_offset = rig.peers[truck["name"]].offset_now_s()
        assert abs(truck["clock_offset_s"] - true_offset) < SAME_INSTANT_S, truck["name"]
    assert status["estimate"]["position_m"] == pytest.approx(START_M, abs=1e-6)
    estimates: list[p.Estimate] = []
    key = p.estimate_key(SITE_NAME)
    subscriber = rig.client.session.declare_subscriber(
        key, lambda sample: estimates.append(p.unpack(sample.payload, key, p.Estimate).body))
    wait_for(lambda: len(estimates) >= 10, 5.0, "published estimates")  # ~25 Hz
    subscriber.undeclare()
    assert estimates[-1].position_m == pytest.approx(START_M, abs=1e-6)
    assert estimates[-1].pairs == rig.robot.keys and estimates[-1].robot_hash == rig.robot.model_hash()

    outside = rig.client.request(p.MoveRequest(target_m=(0.0, 0.0, 20.0)))
    assert not outside.ok and outside.code == "refused_path"
    assert "target refused" in outside.message and "above the limit" in outside.message
    assert outside.data["cause"] == "above_pulleys" and outside.data["point_m"] == [0.0, 0.0, 20.0]

    reply = rig.start_move()
    robot_hash = rig.robot.model_hash()
    starts = {}
    for name, peer in rig.peers.items():
        assert peer.verifier.rejected == 0, peer.verifier.counts  # every command signed, fresh, in order
        kinds = [type(received.body) for received in peer.received]
        assert kinds[kinds.index(p.TrajectoryChunk) - 1] is p.SetModel  # the model again right before the move
        chunks = [received.body for received in peer.commands(p.TrajectoryChunk, reply.move_id)]
        assert [chunk.index for chunk in chunks] == list(range(len(chunks)))
        assert {chunk.move_id for chunk in chunks} == {reply.move_id}
        assert {chunk.robot_hash for chunk in chunks} == {robot_hash} and {c.winch for c in chunks} == {"w1"}
        for before, after in itertools.pairwise(chunks):
            assert after.t0_s - before.end_s == pytest.approx(before.step_s, rel=1e-3)
        first_authority = peer.commands(p.Authority, reply.move_id)[0]
        first_chunk = peer.commands(p.TrajectoryChunk, reply.move_id)[0]
        assert first_chunk.time_s <= first_authority.time_s < first_chunk.body.t0_s  # authority precedes t0
        assert first_authority.body.until_s > first_chunk.body.t0_s
        starts[name] = coordinator_instant(peer, first_chunk.body.t0_s)
        # Every grant is covered by samples streamed before it, ramp included.
        of_move = peer.commands(move_id=reply.move_id)
        for index, received in enumerate(of_move):
            if isinstance(received.body, p.Authority):
                streamed = [r.body.end_s for r in of_move[:index] if isinstance(r.body, p.TrajectoryChunk)]
                assert max(streamed) >= received.body.until_s + ramp_extent_s(received.body.ramp_s)
    t1_rates = [abs(rate) for r in rig.peers["t1"].commands(p.TrajectoryChunk, reply.move_id)
                for rate in r.body.rates_mps]
    assert 0.15 < max(t1_rates) <= 0.2 and reply.data["peak_speed_mps"] < 0.5  # planned to the truck's limit
    # One t0 for every truck, whatever its clock offset (1000 s apart).
    assert max(starts.values()) - min(starts.values()) < SAME_INSTANT_S
    ramps = {r.body.ramp_s for peer in rig.peers.values() for r in peer.commands(p.Authority, reply.move_id)}
    assert ramps == {reply.data["ramp_s"]}

    stop = rig.client.request(p.StopRequest(reason="test"))
    assert stop.ok and "stopping on its path" in stop.message
    instants = {}
    for name, peer in rig.peers.items():
        grant = wait_for(lambda peer=peer: pulled_in(peer), 5.0, f"pull-in on {name}")
        arrival = next(r.time_s for r in peer.commands(p.Authority) if r.body is grant)
        assert -0.01 < grant.until_s - arrival <= 0.05 + 1e-3
        instants[name] = coordinator_instant(peer, grant.until_s)
    assert max(instants.values()) - min(instants.values()) < SAME_INSTANT_S  # every truck ramps from one instant

    move = wait_for(lambda: (m := rig.status()["move"])["state"] == "stopped" and m, 10.0, "the move to stop")
    assert move["move_id"] == reply.move_id and move["reason"] == "operator stop: test"
    last = {name: peer.commands(p.Authority)[-1].body.until_s for name, peer in rig.peers.items()}
    assert all(pulled_in(peer).until_s == last[name] for name, peer in rig.peers.items())  # never extended again

    entries = read_audit_log(rig.service.audit_log)
    assert (entries[0]["request"]["type"], entries[0]["accepted"]) == ("move", False)  # out of the workspace
    assert [(e["request"]["type"], e["accepted"]) for e in entries[-2:]] == [("move", True), ("stop_request", True)]
    assert entries[-2]["move_id"] == reply.move_id and entries[-2]["requester"] == "tester"


@pytest.mark.timeout(90)
def test_silent_or_lost_truck_pulls_authority_in_for_the_others(rig: Rig):
    rig.wait_ready()
    first = rig.start_move()
    rig.peers["t2"].frozen.set()  # hung agent: its session (and token) stay up, its telemetry stops
    for name, peer in rig.peers.items():
        wait_for(lambda peer=peer: pulled_in(peer), 5.0, f"pull-in on {name}")
    move = rig.status()["move"]
    assert move["move_id"] == first.move_id and "truck t2: telemetry" in move["reason"]
    rig.peers["t2"].frozen.clear()
    wait_for(lambda: rig.status()["move"]["state"] == "stopped", 10.0, "the first move to stop")
    rig.wait_ready()

    second = rig.start_move((0.0, 1.0, 3.0))
    rig.peers["t3"].close()  # the agent's session closes: its liveliness token vanishes
    for name in ("t1", "t2"):
        wait_for(lambda name=name: pulled_in(rig.peers[name], second.move_id), 5.0, f"pull-in on {name}")
    move = rig.status()["move"]
    assert move["move_id"] == second.move_id and move["state"] in ("stopping", "stopped")
    assert "truck t3" in move["reason"]
    refused = rig.client.request(p.MoveRequest(target_m=(0.0, 0.0, 3.0)))
    assert not refused.ok and "truck t3 not present" in refused.message


@pytest.mark.timeout(90)
def test_unhomed_snag_jog_estop_and_reset(rig: Rig):
    rig.wait_ready()
    rig.peers["t3"].homed = False
    status = wait_for(lambda: (s := rig.status())["estimate"] is None and s, 5.0, "the estimate to go")
    assert "t3/w1" in status["estimate_error"] and "pair t3/w1: winch not homed" in status["not_ready"]
    refused = rig.client.request(p.MoveRequest(target_m=(1.0, 0.0, 3.0)))
    assert not refused.ok and "pair t3/w1: winch not homed" in refused.message
    rig.peers["t3"].homed = True
    rig.wait_ready()

    rig.peers["t2"].tension_scale["w1"] = 2.0  # t2's cable caught on something: twice the model's tension
    status = wait_for(lambda: (s := rig.status())["faults"] and s, 5.0, "the snag to show")
    assert any("pair t2/w1" in fault and "snagged" in fault for fault in status["faults"])
    refused = rig.client.request(p.MoveRequest(target_m=(1.0, 0.0, 3.0)))
    assert not refused.ok and "pair t2/w1" in refused.message
    rig.peers["t2"].tension_scale.clear()
    rig.wait_ready()

    jog = rig.client.request(p.JogRequest(truck="t1", winch="w1", rate_mps=0.2, duration_s=0.5))
    assert jog.ok, jog.message
    peer = rig.peers["t1"]
    wait_for(lambda: rig.status()["jogs"] == [], 5.0, "the jog to end")
    jogs = peer.commands(p.Jog)
    assert len(jogs) >= 3  # the truck's dead-man lease (0.3 s) is refreshed for the whole duration
    ends = [received.body.until_s for received in jogs]
    assert max(ends) - min(ends) < SAME_INSTANT_S  # one end (the clock estimate moves by microseconds)
    assert jogs[0].body.until_s - jogs[0].time_s == pytest.approx(0.5, abs=0.05)
    assert all(received.time_s < received.body.until_s for received in jogs)
    assert rig.client.request(p.JogRequest(truck="t1", winch="w1", rate_mps=-0.2, duration_s=5.0)).ok
    refused = rig.client.request(p.MoveRequest(target_m=(1.0, 0.0, 3.0)))
    assert not refused.ok and "jog of t1/w1 running" in refused.message
    stop = rig.client.request(p.StopRequest())
    assert stop.ok and "jog of t1/w1 stopped" in stop.message
    wait_for(lambda: peer.commands(p.Jog)[-1].body.rate_mps == 0.0, 5.0, "the zero-rate jog")

    move = rig.start_move()
    estop = rig.client.request(p.EStopRequest(reason="drill"))
    assert estop.ok and "e-stop latched" in estop.message
    assert move.data["quick_ramp_s"] < move.data["ramp_s"]
    for name, peer in rig.peers.items():
        wait_for(lambda peer=peer: peer.commands(p.EStop), 5.0, f"EStop on {name}")
        assert pulled_in(peer, move.move_id).ramp_s == move.data["quick_ramp_s"]  # the quick ramp, on every truck
    refused = rig.client.request(p.MoveRequest(target_m=(0.0, 0.0, 3.0)))
    assert not refused.ok and "e-stop latched" in refused.message
    wait_for(lambda: rig.status()["move"]["state"] == "stopped", 10.0, "the move to stop")

    reset = rig.client.request(p.ResetRequest())
    assert reset.ok and "e-stop latch cleared" in reset.message
    for name, peer in rig.peers.items():
        wait_for(lambda peer=peer: peer.commands(p.Reset), 5.0, f"Reset on {name}")
    assert not rig.status()["estop_latched"]


@pytest.mark.timeout(90)
def test_a_stalled_coordinator_never_extends_a_lapsed_authority(rig: Rig):
    rig.wait_ready()
    reply = rig.start_move()
    rig.service.process.send_signal(signal.SIGSTOP)  # longer than the horizon, shorter than the Zenoh lease
    try:
        stalled_at = {name: peer.clock.now() for name, peer in rig.peers.items()}
        wait_for(lambda: all(peer.clock.now() > stalled_at[name] + 0.7 for name, peer in rig.peers.items()),
                 5.0, "the stall")
        granted = {name: max(r.body.until_s for r in peer.commands(p.Authority)) for name, peer in rig.peers.items()}
        assert all(granted[name] < peer.clock.now() for name, peer in rig.peers.items())  # every T_a has passed
    finally:
        rig.service.process.send_signal(signal.SIGCONT)
    move = wait_for(lambda: (m := rig.status()["move"])["state"] != "running" and m, 5.0, "the move to end")
    assert move["move_id"] == reply.move_id and move["state"] in ("stopping", "stopped")
    for name, peer in rig.peers.items():  # the ramp already began on every truck: irrevocable, never extended
        assert max(r.body.until_s for r in peer.commands(p.Authority)) == granted[name]


@pytest.fixture
def following_rig(tmp_path: Path):
    setup = Rig(tmp_path, follow=True)
    try:
        yield setup
    finally:
        setup.close()


def distance_to_segment_m(point: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[float, float]:
    """Distance of ``point`` from the segment and the fraction along it of its projection."""
    direction = end - start
    fraction = float(np.dot(point - start, direction) / np.dot(direction, direction))
    return float(np.linalg.norm(point - (start + np.clip(fraction, 0, 1) * direction))), fraction


@pytest.mark.timeout(90)
def test_moves_complete_and_a_stop_ends_on_the_path(following_rig: Rig, capsys, monkeypatch):
    rig = following_rig
    rig.wait_ready()
    monkeypatch.setenv("RDCR_CONNECT", rig.service.endpoint)
    monkeypatch.setenv("RDCR_KEYS", str(rig.key_path))
    monkeypatch.setenv("RDCR_SITE", SITE_NAME)
    capsys.readouterr()
    assert run(["move", "0.6", "0.3", "3", "--wait"]) == 0  # the CLI waits for the coordinator's verdict
    assert "done: arrived within" in capsys.readouterr().out
    assert rig.status()["estimate"]["position_m"] == pytest.approx([0.6, 0.3, 3.0], abs=0.02)

    # The operator's Ctrl-C on a waiting `rdcr move` (its own process) stops the move.
    start, target = np.array([0.6, 0.3, 3.0]), np.array([-1.0, -0.3, 3.3])
    command = [str(Path(sys.executable).parent / "rdcr"), "move", *map(str, target), "--wait"]
    operator = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (m := rig.status()["move"])["state"] == "running" and m["progress"] > 0.4, 20.0,
                 "the move to be under way")
        operator.send_signal(signal.SIGINT)
        _, stderr = operator.communicate(timeout=10)
    finally:
        operator.kill()
    assert operator.returncode == 130 and "stopping on its path" in stderr
    move = wait_for(lambda: (m := rig.status()["move"])["state"] == "stopped" and m, 10.0, "the stop")
    assert "Ctrl-C" in move["reason"]
    estimate = wait_for(lambda: (e := rig.status()["estimate"])["speed_mps"] < 1e-3 and e, 5.0, "rest")
    off_path_m, fraction = distance_to_segment_m(np.array(estimate["position_m"]), start, target)
    assert off_path_m < 5e-3  # every truck ramped from the same instant: at rest on the path ...
    assert 0.4 < fraction < 1.0  # ... part of the way along it
    assert all(not peer.playback_errors for peer in rig.peers.values())


@pytest.mark.timeout(90)
def test_sigterm_pulls_authority_in_then_exits_zero(rig: Rig):
    rig.wait_ready()
    reply = rig.start_move()
    assert rig.service.stop() == 0
    for name, peer in rig.peers.items():
        grant = pulled_in(peer, reply.move_id)
        assert grant is not None, name
        assert grant == peer.commands(p.Authority)[-1].body  # the last word: authority ends


@pytest.mark.timeout(90)
def test_an_unheard_truck_ramps_from_its_own_authority_and_the_others_join_it(following_rig: Rig):
    """A truck whose telemetry stops (a frozen link) plays on to the T_a it last reported and ramps by itself:
    the others are pulled in to that same instant while it is ahead, else as soon as they can be."""
    rig = following_rig
    rig.wait_ready()
    move = rig.start_move((-1.0, 0.5, 3.2))
    frozen = rig.peers["t2"]
    frozen.frozen.set()
    for name in ("t1", "t3"):
        wait_for(lambda name=name: pulled_in(rig.peers[name], move.move_id), 5.0, f"pull-in on {name}")
    assert frozen.reported_authority_s is not None
    reported_s = coordinator_instant(frozen, frozen.reported_authority_s)
    stop_lead_s = 0.05  # MotionConfig.stop_lead_s
    for name in ("t1", "t3"):
        peer = rig.peers[name]
        pull = next(r for r in peer.commands(p.Authority, move.move_id) if r.body == pulled_in(peer, move.move_id))
        until_s, arrived_s = coordinator_instant(peer, pull.body.until_s), coordinator_instant(peer, pull.time_s)
        if reported_s > arrived_s + stop_lead_s + 0.01:  # still ahead when the coordinator acted: matched
            assert until_s == pytest.approx(reported_s, abs=3e-3), (name, until_s - reported_s)
        else:  # already (nearly) due: as soon as possible, never before it
            assert reported_s - 3e-3 <= until_s <= arrived_s + stop_lead_s + 3e-3, (name, until_s, reported_s)
    assert "truck t2: telemetry" in rig.status()["move"]["reason"]


@pytest.mark.timeout(90)
def test_authority_is_extended_only_once_every_truck_confirmed_it(rig: Rig):
    """A truck whose telemetry stops confirming its authority (a link dropping its reports) gets no further
    extension, nor does any other: they all ramp from the one T_a, at most one grant beyond its last report."""
    rig.wait_ready()
    move = rig.start_move((1.5, 0.0, 3.0))
    quiet = rig.peers["t2"]
    quiet.confirming = False
    confirmed_s = coordinator_instant(quiet, max(r.body.until_s for r in quiet.commands(p.Authority, move.move_id)))
    state = wait_for(lambda: (m := rig.status()["move"])["state"] in ("stopping", "stopped") and m, 10.0,
                     "the move to lapse")
    assert "authority lapsed" in state["reason"] and "truck t2 did not confirm it" in state["reason"], state
    last = {name: coordinator_instant(peer, max(r.body.until_s for r in peer.commands(p.Authority, move.move_id)))
            for name, peer in rig.peers.items()}
    assert max(last.values()) - min(last.values()) < SAME_INSTANT_S  # one T_a for every truck
    assert last["t2"] - confirmed_s <= MotionConfig.authority_period_s + 0.05  # at most one grant beyond


@pytest.mark.timeout(60)
def test_a_coordinator_whose_clock_stepped_back_still_signs_above_its_last_epoch(tmp_path: Path):
    """The command epoch is kept in the state folder: a run after the clock stepped back (the kept epoch is
    ahead of it) signs with the next epoch, which the trucks take, not with an older one they would refuse."""
    kept = EpochFile(tmp_path / "state" / "epoch.json")
    ahead = p.new_epoch() + 3600 * 10**6  # an hour ahead of the clock
    kept.save({"coordinator": ahead})
    setup = Rig(tmp_path)
    try:
        peer = setup.peers["t1"]
        told = wait_for(lambda: peer.commands(p.SetModel), 20.0, "SetModel to t1")
        assert told[0].message.header.epoch == ahead + 1
        assert kept.load() == {"coordinator": ahead + 1}
    finally:
        setup.close()
