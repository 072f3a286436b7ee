"""The wire protocol: message round trips, key files, signing and the command verifier's rejections."""

from __future__ import annotations

import logging
import math
import time

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator.client import requester_name
from firmware_host import wire as p
from firmware_host.runtime.epoch_file import EpochFile, EpochFileError
from firmware_host.wire.key_file import KeyFileError, Keyring, check_key_id, generate_key_file, load_keyring
from firmware_host.wire.verifier import FORGET_AFTER_WINDOWS

SITE = "site-a"
HASH = "0123456789abcdef" * 4
KEY = p.truck_key(SITE, "t1", "command")


class ManualClock:
    """A clock the test sets by hand."""

    def __init__(self, now_s: float = 1000.0) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


def keyring(*ids: str) -> Keyring:
    ids = ids or ("k1",)
    return Keyring({key_id: bytes([n + 1]) * 32 for n, key_id in enumerate(ids)}, ids[0])


def chunk(**changes) -> p.TrajectoryChunk:
    fields = dict(move_id="m1", winch="w1", robot_hash=HASH, index=0, t0_s=1000.0, step_s=0.01,
                  lengths_m=[10.0, 10.001, 10.002], rates_mps=[0.1, 0.1, 0.1])
    return p.TrajectoryChunk(**(fields | changes))


EVERY_MESSAGE = [
    chunk(final=True),
    p.Authority(move_id="m1", until_s=1001.5, ramp_s=0.8),
    p.Stop(move_id="m1", reason="operator"),
    p.EStop(reason="button"),
    p.Reset(winch="w1"),
    p.Jog(winch="w1", rate_mps=-0.05, until_s=1000.5),
    p.Home(winch="w1", length_m=12.5),
    p.JogBy(winch="tether", distance_m=-0.75, speed_mps=0.2),
    p.Hold(winch="tether"),
    p.SetModel(robot_hash=HASH),
    p.Presence(truck="t1", winches=[p.WinchLimits("w1", 1.0, 80.0, 0.5, 1.0, 20.0, 4000.0)], robot_hash=HASH),
    p.Telemetry(truck="t1", winches=[p.WinchTelemetry("w1", 10.0, 0.1, 350.0, "operation_enabled", "running", True, "",
                                                      1001.0)],
                move_id="m1"),
    p.Fault(truck="t1", winch="w1", code="following_error", message="following error 12 mm"),
    p.ClockRequest(t1_s=5.0),
    p.ClockReply(t1_s=5.0, t2_s=5.1, t3_s=5.2),
    p.Estimate(position_m=(1.0, 2.0, 3.0), velocity_mps=(0.0, 0.0, 0.1), residual_m=0.001,
               pairs=["t1/w1", "t2/w1", "t3/w1"], pair_tension_n=[200.0, 210.0, 190.0]),
    p.MoveRequest(target_m=(0.0, 0.0, 5.0), speed_mps=0.5),
    p.PathRequest(waypoints_m=[(0.0, 0.0, 5.0), (1.0, 0.0, 5.0)]),
    p.StopRequest(reason="operator"),
    p.EStopRequest(),
    p.ResetRequest(truck="t1"),
    p.StatusRequest(),
    p.JogRequest(truck="t1", winch="w1", rate_mps=0.02, duration_s=1.0),
    p.HomeRequest(truck="t1", winch="w1", length_m=12.0),
    p.TetherRequest(action="lower", length_m=1.5, speed_mps=0.1),
    p.OperatorReply(ok=False, code="refused", message="outside the workspace", data={"at_m": 1.25}),
    p.DaughterReport(robot="d1", time_utc_s=1.7e9, x_m=0.5, y_m=-1.25, heading_rad=0.3),
    p.DaughterReport(robot="d1", time_utc_s=1.7e9, x_m=0.5, y_m=-1.25, heading_rad=0.3,
                     survivor=p.SurvivorSighting(kind="thermal", confidence=0.8, note="warm spot under a slab")),
]


@pytest.mark.parametrize("body", EVERY_MESSAGE, ids=lambda body: type(body).__name__)
def test_every_message_round_trips(body):
    outbox = p.Outbox("coordinator", keyring=keyring(), clock=ManualClock(1000.0))
    message = p.unpack(outbox.pack(KEY, body), KEY)
    assert message.body == body
    assert message.header.version == p.PROTOCOL_VERSION
    assert message.header.sender == "coordinator"
    assert message.header.seq == 1
    assert message.header.time_s == 1000.0
    assert p.to_builtins(body)["type"] == body.__struct_config__.tag


def test_every_command_is_accepted_by_the_verifier():
    clock = ManualClock()
    outbox = p.Outbox("coordinator", keyring=keyring(), clock=clock)
    verifier = p.CommandVerifier(keyring(), clock=clock)
    commands = [body for body in EVERY_MESSAGE if isinstance(body, p.Command.__args__)]
    assert len(commands) == len(p.Command.__args__) and all(body.signed for body in commands)
    # Operator requests that act are signed too; status, stop and e-stop never need a key.
    requests = [body for body in EVERY_MESSAGE if isinstance(body, p.OperatorRequest.__args__)]
    unsigned = {type(body) for body in requests if not body.signed}
    assert unsigned == {p.StatusRequest, p.StopRequest, p.EStopRequest}
    for body in commands:
        verdict = verifier.verify(outbox.pack(KEY, body), KEY)
        assert verdict.accepted, verdict
        assert verdict.message.body == body and verdict.message.key_id == "k1"
    assert verifier.counts[p.Reason.ACCEPTED] == len(commands) and verifier.rejected == 0


def test_header_sequence_increases_and_epochs_grow_with_the_wall_clock():
    before_us = time.time() * 1e6
    first, second = p.Outbox("c"), p.Outbox("c")
    seqs = [p.unpack(first.pack(KEY, p.StatusRequest()), KEY).header.seq for _ in range(3)]
    assert seqs == [1, 2, 3]
    assert before_us - 1 <= first.epoch < second.epoch < 2**53


def test_a_new_epoch_is_above_the_last_one_when_the_clock_is_behind_it():
    """A sender whose clock stepped back (its last epoch is ahead of the clock) still moves forward."""
    ahead = p.new_epoch() + 10_000_000  # 10 s ahead of the clock
    assert p.new_epoch(ahead) == ahead + 1
    assert p.new_epoch() == ahead + 2  # and above every epoch this process drew
    with pytest.raises(p.ProtocolError, match="no epoch left"):
        p.new_epoch(2**53 - 1)


def test_commands_cannot_be_packed_unsigned():
    with pytest.raises(p.ProtocolError, match="must be signed"):
        p.Outbox("c").pack(KEY, p.EStop())


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused_when_building(bad):
    with pytest.raises(ValueError, match=r"rates_mps\[1\] is not a finite number"):
        chunk(rates_mps=[0.1, bad, 0.1])
    with pytest.raises(ValueError, match="tension_n is not a finite number"):
        p.Telemetry(truck="t1", winches=[p.WinchTelemetry("w1", 1.0, 0.0, bad, "x", "off", True)])


def test_chunk_shape_is_checked():
    with pytest.raises(ValueError, match="rates_mps has 2 samples"):
        chunk(rates_mps=[0.1, 0.1])
    with pytest.raises(ValueError, match=r"1\.\.10000 samples"):
        chunk(lengths_m=[], rates_mps=[])
    assert chunk().end_s == pytest.approx(1000.02)


def test_key_expressions():
    assert p.truck_key(SITE, "t1", "telemetry") == "rdcr/site-a/truck/t1/telemetry"
    assert p.truck_key(SITE, "*", "presence") == "rdcr/site-a/truck/*/presence"
    assert p.coordinator_request_key(SITE) == "rdcr/site-a/coordinator/request"
    assert p.estimate_key(SITE) == "rdcr/site-a/estimate"
    assert p.parse_truck_key("rdcr/site-a/truck/t2/clock") == ("site-a", "t2", "clock")
    for bad in ("rdcr/site-a/truck/t2/other", "rdcr/site-a/t2/clock", "x"):
        with pytest.raises(p.ProtocolError, match="not a truck key"):
            p.parse_truck_key(bad)
    with pytest.raises(p.ProtocolError, match="truck 'a/b'"):
        p.truck_key(SITE, "a/b", "command")
    with pytest.raises(p.ProtocolError, match="site"):
        p.coordinator_request_key("**")


# ------------------------------------------------------------------------------------ verifier


class Rig:
    """An outbox and a verifier sharing one manual clock and key."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.clock = ManualClock()
        self.ring = keyring("k1", "k0")
        self.outbox = p.Outbox("coordinator", keyring=self.ring, clock=self.clock)
        self.verifier = p.CommandVerifier(self.ring, clock=self.clock, window_s=window_s)

    def send(self, body=None, key=KEY, **kw) -> bytes:
        return self.outbox.pack(key, body if body is not None else p.EStop(), **kw)

    def check(self, payload, reason: str, key: str = KEY) -> p.Verdict:
        before = self.verifier.counts[reason]
        verdict = self.verifier.verify(payload, key)
        assert not verdict.accepted and verdict.reason == reason, verdict
        assert verdict.message is None and verdict.detail
        assert self.verifier.counts[reason] == before + 1
        return verdict


def envelope_of(payload: bytes) -> p.Envelope:
    return msgspec.msgpack.decode(payload, type=p.Envelope)


def repack(envelope: p.Envelope, **changes) -> bytes:
    fields = {"header": envelope.header, "body": envelope.body, "auth": envelope.auth} | changes
    return msgspec.msgpack.encode(p.Envelope(**fields))


def flip_bit(data: bytes, index: int) -> bytes:
    changed = bytearray(data)
    changed[index] ^= 0x01
    return bytes(changed)


def test_unsigned_command_rejected():
    rig = Rig()
    unsigned = p.Outbox("coordinator", clock=rig.clock).pack(KEY, p.StatusRequest())
    rig.check(unsigned, p.Reason.UNSIGNED)
    rig.check(repack(envelope_of(rig.send()), auth=None), p.Reason.UNSIGNED)


@pytest.mark.parametrize("part", ["body", "header"])
def test_bit_flip_in_payload_or_header_rejected(part):
    rig = Rig()
    envelope = envelope_of(rig.send(chunk()))
    raw = bytes(getattr(envelope, part))
    for index in (len(raw) // 2, len(raw) - 1):
        rig.check(repack(envelope, **{part: msgspec.Raw(flip_bit(raw, index))}), p.Reason.BAD_MAC)


def test_command_replayed_to_another_truck_rejected():
    rig = Rig()
    rig.check(rig.send(), p.Reason.BAD_MAC, key=p.truck_key(SITE, "t2", "command"))


def test_forged_mac_and_wrong_key_rejected():
    rig = Rig()
    envelope = envelope_of(rig.send())
    rig.check(repack(envelope, auth=p.Auth("k1", flip_bit(envelope.auth.mac, 0))), p.Reason.BAD_MAC)
    rig.check(repack(envelope, auth=p.Auth("k1", b"short")), p.Reason.BAD_MAC)
    # Signed with a key the truck does not have, under an id it has.
    impostor = p.Outbox("coordinator", keyring=Keyring({"k1": b"\x55" * 32}, "k1"), clock=rig.clock)
    rig.check(impostor.pack(KEY, p.EStop()), p.Reason.BAD_MAC)
    rig.check(repack(envelope, auth=p.Auth("k9", envelope.auth.mac)), p.Reason.UNKNOWN_KEY)
    # The truck's other key id, with the mac of the first: the key id is covered too.
    rig.check(repack(envelope, auth=p.Auth("k0", envelope.auth.mac)), p.Reason.BAD_MAC)


def test_rotated_key_accepted():
    rig = Rig()
    old = p.Outbox("coordinator", keyring=Keyring(rig.ring.keys, "k0"), clock=rig.clock)
    verdict = rig.verifier.verify(old.pack(KEY, p.EStop()), KEY)
    assert verdict.accepted and verdict.message.key_id == "k0"


def test_stale_and_future_commands_rejected():
    rig = Rig(window_s=2.0)
    rig.check(rig.send(time_s=rig.clock.now_s - 2.5), p.Reason.STALE)
    rig.check(rig.send(time_s=rig.clock.now_s + 2.5), p.Reason.STALE)
    assert rig.verifier.verify(rig.send(time_s=rig.clock.now_s - 1.9), KEY).accepted
    payload = rig.send()
    rig.clock.now_s += 3.0  # delivered late
    rig.check(payload, p.Reason.STALE)


def test_replayed_and_reordered_commands_rejected():
    rig = Rig()
    first, second = rig.send(), rig.send()
    assert rig.verifier.verify(second, KEY).accepted
    rig.check(second, p.Reason.REPLAYED)
    rig.check(first, p.Reason.REPLAYED)  # older seq of the same epoch


def test_older_epoch_rejected_after_restart():
    rig = Rig()
    before_restart = [rig.send(), rig.send()]
    assert rig.verifier.verify(before_restart[0], KEY).accepted
    restarted = p.Outbox("coordinator", keyring=rig.ring, clock=rig.clock)
    assert rig.verifier.verify(restarted.pack(KEY, p.EStop()), KEY).accepted  # a new epoch, seq back to 1
    rig.check(before_restart[1], p.Reason.OLD_EPOCH)
    assert rig.verifier.verify(restarted.pack(KEY, p.EStop()), KEY).accepted


def test_an_older_epoch_is_refused_however_many_epochs_came_since():
    """Within the freshness window, a message of an older epoch is refused after any number of newer epochs
    (a verifier that remembered the last 16 superseded epochs accepted it again after 17)."""
    rig = Rig()
    assert rig.verifier.verify(rig.send(), KEY).accepted
    captured = rig.send()
    for _ in range(17):
        restarted = p.Outbox("coordinator", keyring=rig.ring, clock=rig.clock)
        assert rig.verifier.verify(restarted.pack(KEY, p.EStop()), KEY).accepted
    verdict = rig.check(captured, p.Reason.OLD_EPOCH)
    assert f"below its current epoch {restarted.epoch}" in verdict.detail


def test_a_restarted_verifier_still_refuses_an_older_epoch(tmp_path):
    """The high-water marks are kept in the epoch file: a verifier started again on it refuses the epoch a
    newer one superseded before the restart (a verifier that forgot them took it as a new sender)."""
    rig = Rig()
    path = tmp_path / "t1-command-epochs.json"
    verifier = p.CommandVerifier(rig.ring, clock=rig.clock, epochs=EpochFile(path))
    assert verifier.verify(rig.send(), KEY).accepted
    captured = rig.send()
    newer = p.Outbox("coordinator", keyring=rig.ring, clock=rig.clock)
    assert verifier.verify(newer.pack(KEY, p.EStop()), KEY).accepted
    assert EpochFile(path).load() == {"coordinator": newer.epoch}
    restarted = p.CommandVerifier(rig.ring, clock=rig.clock, epochs=EpochFile(path))
    verdict = restarted.verify(captured, KEY)
    assert verdict.reason == p.Reason.OLD_EPOCH, verdict
    latest = newer.pack(KEY, p.EStop())
    assert restarted.verify(latest, KEY).accepted  # the current epoch goes on
    assert restarted.verify(latest, KEY).reason == p.Reason.REPLAYED


def test_a_quiet_sender_is_forgotten_and_a_heard_one_is_not(tmp_path):
    """One mark per operator client would pile up in the store: a sender not heard for FORGET_AFTER_WINDOWS
    windows is dropped (any message of its is stale by then), one heard within them keeps its mark."""
    rig = Rig()
    path = tmp_path / "operator-epochs.json"
    verifier = p.CommandVerifier(rig.ring, clock=rig.clock, epochs=EpochFile(path))
    quiet = p.Outbox("op.host.1-1", keyring=rig.ring, clock=rig.clock)
    captured = quiet.pack(KEY, p.EStop())
    assert verifier.verify(captured, KEY).accepted
    talking = p.Outbox("op.host.2-1", keyring=rig.ring, clock=rig.clock)
    rig.clock.now_s += FORGET_AFTER_WINDOWS * rig.verifier.window_s - 1.0
    assert verifier.verify(talking.pack(KEY, p.EStop()), KEY).accepted
    assert set(EpochFile(path).load()) == {"op.host.1-1", "op.host.2-1"}  # heard within the windows
    rig.clock.now_s += 2.0
    third = p.Outbox("op.host.3-1", keyring=rig.ring, clock=rig.clock)
    assert verifier.verify(third.pack(KEY, p.EStop()), KEY).accepted
    assert set(EpochFile(path).load()) == {"op.host.2-1", "op.host.3-1"}
    assert verifier.verify(captured, KEY).reason == p.Reason.STALE  # forgotten, but its old message is stale


def test_two_clients_of_one_operator_have_names_of_their_own():
    """The coordinator refuses a sender's older epoch: two clients sharing a name would refuse each other."""
    first, second = requester_name(), requester_name()
    assert first != second and first.rsplit("-", 1)[0] == second.rsplit("-", 1)[0]
    assert p.check_name(first, "sender") == first


@pytest.mark.parametrize("text", ["{not json", '{"epochs": {"c": -1}}', '{"epochs": {"c": 1.5}}',
                                  '{"epochs": {"c": 9007199254740992}}', '{"epochs": [1]}', "{}", "[]", "\udcff",
                                  "[" * 100_000])
def test_a_corrupt_epoch_file_is_an_error_naming_it(tmp_path, text):
    """Nothing older than the kept marks may be accepted, and a corrupt file keeps none: no verifier starts."""
    path = tmp_path / "t1-command-epochs.json"
    path.write_text(text, errors="surrogateescape")
    with pytest.raises(EpochFileError) as error:
        p.CommandVerifier(keyring(), epochs=EpochFile(path))
    message = str(error.value)
    assert str(path) in message and "\n" not in message


def test_next_epoch_moves_forward_after_the_clock_stepped_back(tmp_path):
    store = EpochFile(tmp_path / "epoch.json")
    ahead = p.new_epoch() + 10_000_000  # kept by a run whose clock was 10 s ahead
    store.save({"coordinator": ahead, "other": 5})
    assert p.next_epoch("coordinator", store) == ahead + 1
    assert store.load() == {"coordinator": ahead + 1, "other": 5}
    with pytest.raises(EpochFileError, match=r"below-a-file\.json"):  # its folder is a file
        p.next_epoch("coordinator", EpochFile(tmp_path / "epoch.json" / "below-a-file.json"))


def test_an_epoch_that_cannot_be_kept_is_accepted_and_logged(tmp_path, caplog):
    rig = Rig()
    verifier = p.CommandVerifier(rig.ring, clock=rig.clock, epochs=EpochFile(tmp_path / "a-file" / "epochs.json"))
    (tmp_path / "a-file").write_text("")
    with caplog.at_level(logging.ERROR, logger="firmware_host.wire.verifier"):
        assert verifier.verify(rig.send(), KEY).accepted
    assert "high-water epochs not kept" in caplog.text and "a-file" in caplog.text


def test_senders_are_tracked_separately():
    rig = Rig()
    other = p.Outbox("operator-gui", keyring=rig.ring, clock=rig.clock)
    assert rig.verifier.verify(rig.send(), KEY).accepted
    assert rig.verifier.verify(other.pack(KEY, p.EStop()), KEY).accepted


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"junk", msgspec.msgpack.encode([1, 2]), 12, None])
def test_malformed_bytes_rejected(payload):
    Rig().check(payload, p.Reason.MALFORMED)


def signed_raw_body(rig: Rig, body_builtins: dict, header: p.Header | None = None) -> bytes:
    """A correctly signed envelope around arbitrary body data (what a buggy or hostile signer could send)."""
    header = header or p.Header(p.PROTOCOL_VERSION, "coordinator", 7, 1, rig.clock())
    header_bytes, body_bytes = msgspec.msgpack.encode(header), msgspec.msgpack.encode(body_builtins)
    mac = p.compute_mac(rig.ring.active_key, KEY, "k1", header_bytes, body_bytes)
    return msgspec.msgpack.encode(p.Envelope(msgspec.Raw(header_bytes), msgspec.Raw(body_bytes), p.Auth("k1", mac)))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_signed_nan_field_rejected(bad):
    rig = Rig()
    body = p.to_builtins(chunk())
    body["lengths_m"][1] = bad
    verdict = rig.check(signed_raw_body(rig, body), p.Reason.MALFORMED)
    assert "lengths_m[1]" in verdict.detail and "finite" in verdict.detail


@pytest.mark.parametrize(
    "change",
    [{"type": "nonsense"}, {"step_s": -0.01}, {"robot_hash": "xyz"}, {"rates_mps": [0.0]}, {"winch": "a/b"}],
)
def test_signed_invalid_fields_rejected(change):
    rig = Rig()
    rig.check(signed_raw_body(rig, p.to_builtins(chunk()) | change), p.Reason.MALFORMED)


def test_wrong_version_and_wrong_type_rejected():
    rig = Rig()
    header = p.Header(p.PROTOCOL_VERSION + 1, "coordinator", 7, 1, rig.clock())
    rig.check(signed_raw_body(rig, p.to_builtins(p.EStop()), header), p.Reason.WRONG_VERSION)
    rig.check(rig.send(p.StatusRequest()), p.Reason.WRONG_TYPE)


def test_previous_protocol_version_refused_by_both_sides():
    """A version-4 side and a version-5 side refuse each other's payloads, naming both versions."""
    assert p.PROTOCOL_VERSION == 5
    rig = Rig()
    old_header = p.Header(4, "t1", 7, 1, rig.clock())
    old_report = msgspec.msgpack.encode(p.Envelope(msgspec.Raw(msgspec.msgpack.encode(old_header)),
                                                   msgspec.Raw(msgspec.msgpack.encode(p.EStop()))))
    with pytest.raises(p.ProtocolError) as error:
        p.unpack(old_report, KEY)
    assert error.value.reason == p.Reason.WRONG_VERSION
    assert str(error.value) == "wrong_version: protocol version 4 from t1, expected 5"
    old_command = signed_raw_body(rig, p.to_builtins(p.EStop()), p.Header(4, "coordinator", 7, 1, rig.clock()))
    verdict = rig.check(old_command, p.Reason.WRONG_VERSION)
    assert verdict.detail == "protocol version 4 from coordinator, expected 5"


def test_verifier_accepts_zenoh_bytes_and_counts_every_outcome():
    import zenoh

    rig = Rig()
    assert rig.verifier.verify(zenoh.ZBytes(rig.send()), KEY).accepted
    rig.check(b"junk", p.Reason.MALFORMED)
    assert rig.verifier.rejected == 1 and rig.verifier.counts[p.Reason.ACCEPTED] == 1


def test_unpack_reports_reasons():
    with pytest.raises(p.ProtocolError) as error:
        p.unpack(b"junk", KEY)
    assert error.value.reason == p.Reason.MALFORMED
    outbox = p.Outbox("t1")
    with pytest.raises(p.ProtocolError) as error:
        p.unpack(outbox.pack(KEY, p.StatusRequest()), KEY, expected=p.TruckReport)
    assert error.value.reason == p.Reason.WRONG_TYPE


# ------------------------------------------------------------------------------------ key files


def test_key_file_generate_and_load(tmp_path):
    path = tmp_path / "site.keys"
    created = generate_key_file(path, "2026-12a")
    assert path.stat().st_mode & 0o777 == 0o600
    loaded = load_keyring(path)
    assert loaded.active_id == "2026-12a" and loaded.active_key == created.active_key
    assert created.active_key.hex() not in repr(loaded)
    with pytest.raises(KeyFileError, match="exists"):
        generate_key_file(path, "other")


def test_key_file_with_several_keys(tmp_path):
    path = tmp_path / "site.keys"
    path.write_text(f'active = "new"\n[keys]\nold = "{"11" * 32}"\nnew = "{"22" * 40}"\n')
    path.chmod(0o600)
    ring = load_keyring(path)
    assert set(ring.keys) == {"old", "new"} and ring.active_key == bytes.fromhex("22" * 40)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[keys]\nk = "abcd"\n', "2 bytes; at least 32"),
        ('[keys]\nk = "zz"\n', "keys.k: not a hex string"),
        ("[keys]\n", "missing \\[keys\\]"),
        (f'[keys]\na = "{"11" * 32}"\nb = "{"11" * 32}"\n', "missing field 'active'"),
        (f'active = "c"\n[keys]\na = "{"11" * 32}"\n', "active key id 'c' is not among"),
        ("keys = [", "not valid TOML"),
        (f'extra = 1\n[keys]\na = "{"11" * 32}"\n', "unknown field"),
        (f'[keys]\n"bad id!" = "{"11" * 32}"\n', "key id 'bad id!'"),
    ],
)
def test_key_file_errors(tmp_path, text, message):
    path = tmp_path / "site.keys"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(KeyFileError, match=message) as error:
        load_keyring(path)
    assert str(path) in str(error.value)


def test_missing_key_file(tmp_path):
    with pytest.raises(KeyFileError, match="not found"):
        load_keyring(tmp_path / "absent.keys")


def test_key_file_readable_by_others_warns(tmp_path, caplog):
    path = tmp_path / "site.keys"
    generate_key_file(path, "k1")
    path.chmod(0o644)
    with caplog.at_level(logging.WARNING, logger="firmware_host.wire.key_file"):
        load_keyring(path)
    assert "chmod 600" in caplog.text


def test_documented_signing_vector_matches():
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
    block = text.split("```test-vector\n", 1)[1].split("```", 1)[0]
    vector = dict(line.split(" = ", 1) for line in block.strip().splitlines())
    key, key_expr, key_id = bytes.fromhex(vector["key_hex"]), vector["key_expr"], vector["key_id"]
    header, body = bytes.fromhex(vector["header_hex"]), bytes.fromhex(vector["body_hex"])
    assert p.compute_mac(key, key_expr, key_id, header, body).hex() == vector["mac_hex"]
    envelope = bytes.fromhex(vector["envelope_hex"])
    verifier = p.CommandVerifier(Keyring({key_id: key}, key_id), clock=ManualClock(1234.5))
    verdict = verifier.verify(envelope, key_expr)
    assert verdict.accepted, verdict
    assert verdict.message.body == p.Authority(move_id="m-0001", until_s=1236.0, ramp_s=1.5)
    outbox = p.Outbox("coordinator", keyring=Keyring({key_id: key}, key_id), clock=lambda: 1234.5, epoch=4242)
    assert outbox.pack(key_expr, verdict.message.body) == envelope


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_no_corruption_of_a_signed_command_is_accepted(data):
    rig = Rig()
    payload = rig.send(chunk())
    index = data.draw(st.integers(0, len(payload) - 1))
    mask = data.draw(st.integers(1, 255))
    corrupted = bytearray(payload)
    corrupted[index] ^= mask
    verdict = rig.verifier.verify(bytes(corrupted), KEY)
    assert not verdict.accepted
    assert verdict.reason in {p.Reason.MALFORMED, p.Reason.BAD_MAC, p.Reason.UNSIGNED, p.Reason.UNKNOWN_KEY}


@settings(max_examples=100, deadline=None)
@given(junk=st.binary(max_size=400))
def test_arbitrary_bytes_never_raise(junk):
    verdict = Rig().verifier.verify(junk, KEY)
    assert not verdict.accepted and verdict.reason == p.Reason.MALFORMED


def test_an_oversized_payload_is_refused_before_it_is_decoded():
    """A validly signed request larger than MAX_PAYLOAD_BYTES (here a 300 kB robot file) is refused as
    oversized by the verifier (before decoding and MAC) and by unpack; the largest chunk still passes."""
    rig = Rig()
    operators = p.CommandVerifier(rig.ring, clock=rig.clock, expected=p.OperatorRequest)
    request_key = p.coordinator_request_key(SITE)
    payload = rig.outbox.pack(request_key, p.InstallRobotRequest("#" * 300_000))
    assert len(payload) > p.MAX_PAYLOAD_BYTES
    verdict = operators.verify(payload, request_key)
    assert not verdict.accepted and verdict.reason == p.Reason.OVERSIZED, verdict
    assert str(p.MAX_PAYLOAD_BYTES) in verdict.detail
    with pytest.raises(p.ProtocolError) as error:
        p.unpack(payload, request_key)
    assert error.value.reason == p.Reason.OVERSIZED
    largest = p.TrajectoryChunk("m" * 64, "w1", "f" * 64, 1, 1e9, 0.004, [123.456789] * p.MAX_CHUNK_SAMPLES,
                                [-1.2345678] * p.MAX_CHUNK_SAMPLES, True)
    assert rig.verifier.verify(rig.send(largest), KEY).accepted  # the largest legitimate payload still passes


@pytest.mark.parametrize("key_id", ["k1\n", "k1\x00", "", "-k1", "k" * 33])
def test_a_key_id_must_be_all_allowed_characters(key_id):
    """The pattern matches the whole id: "k1\\n" passed a ``$``-terminated match."""
    with pytest.raises(KeyFileError, match="must be 1-32 letters"):
        check_key_id(key_id)
