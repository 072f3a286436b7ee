"""Fuzzing the truck's command gate (issue #13), for every command message type the truck accepts.

The types are those of ``firmware_host.wire.messages.Command``, and the values come from their msgspec
annotations and ``Meta`` constraints (``msgspec.inspect``): a new command type or field is fuzzed with no
change here, and one whose field type has no generator of out-of-range values fails
``test_every_command_type_and_field_has_out_of_range_generators``. For each type, the real
``CommandVerifier`` must refuse, under the right ``Reason``, count once, and never raise on:

- random payloads: bytes, msgpack values, envelopes of random parts (unsigned, unknown key, bad MAC), a valid
  signed payload with bytes flipped, inserted or cut out, and validly signed bodies of random field values;
- truncated valid payloads;
- oversized payloads: a validly signed command padded past ``MAX_PAYLOAD_BYTES`` (the same one padded to
  exactly that size is accepted: the size alone refuses it);
- validly signed commands with one field out of range, non-finite, of the wrong type or a name with a control
  character (each checked against the same body with that field valid, which is accepted);
- validly signed bodies of the wrong shape: missing fields or tag, unknown tags, another message's tag, a body
  that is no map, a field given twice with an invalid last value; and headers with a field out of range,
  another protocol version or a time outside the window.

An independent oracle (``conforms``: ``re.fullmatch`` of the patterns, the bounds, finiteness) decides
whether a random body is valid; whatever the verifier accepts must satisfy it. Unknown extra fields are
accepted and ignored, as docs/protocol.md ("Versioning") requires.

On a live ``TruckFleetLink`` of an in-process HIL truck (homed, enabled, holding), a sample of these rejected
payloads is published on the truck's command key: each is counted under the reason of an offline verifier,
logged as a warning naming it, and nothing acts (no fault reported, winch state, e-stop latch, model and
playbacks unchanged, the winch within 0.2 mm of where it was). Schema-valid commands beyond the truck's
limits (``BEYOND_LIMITS``: huge speeds, distances and lengths, authority too far ahead, winches it lacks) are
accepted by the gate and refused by the link with a fault (or find nothing to act on), moving nothing.

Counts: how many cases ran per message type and kind are printed by the last test (a table; it shows
even without ``-s``). Run the whole file in one process to get them:

    PYTHONPATH=. python -m pytest -n 0 -q tests/test_fuzz_wire.py

(``-n 0``: with xdist each worker counts its own share). Hypothesis is derandomized: every run draws the
same cases.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import re
import struct
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from helpers.truck import hil_truck, make_config
from helpers.waiting import wait_for
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from msgspec import inspect as mi

from firmware_host import wire as p
from firmware_host.agent import TruckAgent
from firmware_host.fleet_link import TruckFleetLink
from firmware_host.wire.key_file import Keyring
from firmware_host.wire.transport import free_tcp_endpoint, open_session

SITE = "fuzz-site"
TRUCK = "t1"  # the example truck file's id
KEY = p.truck_key(SITE, TRUCK, "command")
KEYS = Keyring({"k1": bytes(range(1, 33))}, "k1")
R = p.Reason
COMMAND_TYPES: tuple[type, ...] = tuple(p.Command.__args__)
TYPE_IDS = [cls.__name__ for cls in COMMAND_TYPES]
ALL_TAGS = frozenset(cls.__struct_config__.tag for cls in p.AnyMessage.__args__)
COMMAND_TAGS = frozenset(cls.__struct_config__.tag for cls in COMMAND_TYPES)
ENCODER = msgspec.msgpack.Encoder()
PAD_FIELD = "zz_fuzz_padding"  # an unknown field: receivers ignore it

# Cases that ran, per message type and kind (printed by the last test).
FUZZ_COUNTS: defaultdict[str, Counter[str]] = defaultdict(Counter)

# Examples per hypothesis test (each test is one message type, or one field for "out_of_range"; a live example
# is a batch of one refused case per kind): the file runs in about 30 s on an idle 2-core machine.
EXAMPLES = {"random": 120, "truncated": 25, "oversized": 6, "out_of_range": 30, "structure": 50, "header": 40,
            "valid": 15, "live": 5}


def fuzz_settings(kind: str) -> settings:
    # No shrinking of the cases of 256 KiB or on the live truck: the first failing case is reported as found.
    phases = [Phase.explicit, Phase.generate] if kind in ("oversized", "live") else list(Phase)
    return settings(max_examples=EXAMPLES[kind], deadline=None, derandomize=True, database=None, phases=phases,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# ------------------------------------------------------------------------ types, oracle and generators


class NoGenerator(TypeError):
    """A field type this suite cannot fuzz: add its valid and out-of-range generators here."""


def struct_fields(cls: type) -> tuple[mi.Field, ...]:
    return mi.type_info(cls).fields


def _in_bounds(t: mi.FloatType | mi.IntType, value: float) -> bool:
    return ((t.ge is None or value >= t.ge) and (t.gt is None or value > t.gt)
            and (t.le is None or value <= t.le) and (t.lt is None or value < t.lt))


def conforms(t: mi.Type, value: Any) -> bool:
    """Whether ``value`` (as decoded from msgpack) is valid for the field type ``t``: the oracle, written
    from the annotations' meaning independently of msgspec's checks (NaN and infinities are never valid)."""
    if isinstance(t, mi.FloatType):
        if t.multiple_of is not None:
            raise NoGenerator(f"multiple_of in {t!r}")
        return type(value) in (int, float) and math.isfinite(value) and _in_bounds(t, value)
    if isinstance(t, mi.IntType):
        if t.multiple_of is not None:
            raise NoGenerator(f"multiple_of in {t!r}")
        return type(value) is int and _in_bounds(t, value)
    if isinstance(t, mi.StrType):
        return (type(value) is str and (t.pattern is None or re.fullmatch(t.pattern, value) is not None)
                and (t.min_length is None or len(value) >= t.min_length)
                and (t.max_length is None or len(value) <= t.max_length))
    if isinstance(t, mi.BoolType):
        return type(value) is bool
    if isinstance(t, mi.NoneType):
        return value is None
    if isinstance(t, mi.LiteralType):
        return any(type(value) is type(option) and value == option for option in t.values)
    if isinstance(t, mi.ListType):
        return (type(value) in (list, tuple) and (t.min_length is None or len(value) >= t.min_length)
                and (t.max_length is None or len(value) <= t.max_length)
                and all(conforms(t.item_type, item) for item in value))
    if isinstance(t, mi.UnionType):
        return any(conforms(member, value) for member in t.types)
    raise NoGenerator(f"no generator for field type {t!r}")


def body_conforms(cls: type, body: Any) -> bool:
    """Whether a body (plain data) is a valid ``cls`` by the oracle: its tag, every required field, every
    known field valid (unknown fields are ignored)."""
    if not isinstance(body, dict) or body.get("type") != cls.__struct_config__.tag:
        return False
    return all((f.name in body and conforms(f.type, body[f.name])) or (not f.required and f.name not in body)
               for f in struct_fields(cls))


def message_conforms(message: Any) -> bool:
    """Whether a decoded message satisfies the oracle in every field."""
    return all(conforms(f.type, getattr(message, f.name)) for f in struct_fields(type(message)))


INT64_MIN, UINT64_MAX = -(2**63), 2**64 - 1  # the integers msgpack carries
KIND_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "int": st.integers(INT64_MIN, UINT64_MAX),
    "float": st.floats(),  # NaN and infinities included
    "str": st.text(max_size=8),
    "bytes": st.binary(max_size=8),
    "bool": st.booleans(),
    "nil": st.none(),
    "array": st.lists(st.integers(0, 9), max_size=3),
    "map": st.dictionaries(st.text(max_size=4), st.integers(0, 9), max_size=2),
}
_KINDS_OF = {mi.FloatType: {"int", "float"}, mi.IntType: {"int"}, mi.StrType: {"str"}, mi.BoolType: {"bool"},
             mi.NoneType: {"nil"}, mi.ListType: {"array"}}
# Characters that no name may hold, at the end ("$" matches before a final newline), the start or inside.
ODD_CHARACTERS = ["\n", "\r", "\x00", "\t", " ", "/", "*", "$", "?", "#", "é", "\u200b", "\x7f", "\ufeff", "\x1b[2J"]
NAN_WITH_PAYLOAD = struct.unpack(">d", bytes.fromhex("7ff8000000000001"))[0]
NON_FINITE = st.sampled_from([math.nan, -math.nan, NAN_WITH_PAYLOAD, math.inf, -math.inf])


def _wrong_kinds(t: mi.Type) -> st.SearchStrategy[Any]:
    """Values of msgpack kinds the type never takes."""
    if isinstance(t, mi.LiteralType):
        accepted = {"str" if isinstance(v, str) else "int" if isinstance(v, int) else "other" for v in t.values}
    elif isinstance(t, mi.UnionType):
        accepted = set().union(*(_KINDS_OF.get(type(member), set()) for member in t.types))
    else:
        accepted = _KINDS_OF[type(t)]
    return st.one_of([strategy for kind, strategy in KIND_VALUES.items() if kind not in accepted])


def valid_values(t: mi.Type) -> st.SearchStrategy[Any]:
    """Values valid for the field type ``t`` (lists of a struct get one length from ``valid_body``)."""
    if isinstance(t, mi.FloatType):
        low = t.ge if t.ge is not None else t.gt
        high = t.le if t.le is not None else t.lt
        return st.floats(min_value=low, max_value=high, exclude_min=t.gt is not None and t.ge is None,
                         exclude_max=t.lt is not None and t.le is None, allow_nan=False, allow_infinity=False)
    if isinstance(t, mi.IntType):
        low = t.ge if t.ge is not None else (t.gt + 1 if t.gt is not None else INT64_MIN)
        high = t.le if t.le is not None else (t.lt - 1 if t.lt is not None else UINT64_MAX)
        return st.integers(max(low, INT64_MIN), min(high, UINT64_MAX))
    if isinstance(t, mi.StrType):
        if t.pattern is not None:
            strategy = st.from_regex(t.pattern, fullmatch=True)
        else:
            strategy = st.text(min_size=t.min_length or 0, max_size=min(t.max_length or 24, 24))
        return strategy.filter(lambda value: conforms(t, value))
    if isinstance(t, mi.BoolType):
        return st.booleans()
    if isinstance(t, mi.NoneType):
        return st.none()
    if isinstance(t, mi.LiteralType):
        return st.sampled_from(t.values)
    if isinstance(t, mi.ListType):
        return st.lists(valid_values(t.item_type), min_size=max(t.min_length or 0, 1), max_size=4)
    if isinstance(t, mi.UnionType):
        return st.one_of([valid_values(member) for member in t.types])
    raise NoGenerator(f"no valid-value generator for field type {t!r}")


def _outside(t: mi.Type, values: list[Any]) -> list[st.SearchStrategy[Any]]:
    """Those of ``values`` that ``t`` refuses, as one strategy (none if it takes them all)."""
    refused = [value for value in values if not conforms(t, value)]
    return [st.sampled_from(refused)] if refused else []


def invalid_values(t: mi.Type) -> st.SearchStrategy[Any]:
    """Values the field type ``t`` must refuse: out of its bounds (huge ones included), non-finite, names
    that do not match, lists with one bad item, and values of the wrong kind; each checked by the oracle."""
    choices: list[st.SearchStrategy[Any]] = [_wrong_kinds(t)]
    if isinstance(t, mi.FloatType):
        conforms(t, 0.0)  # NoGenerator for constraints the oracle does not know
        choices.append(NON_FINITE)
        if t.ge is not None or t.gt is not None:
            low = t.ge if t.ge is not None else t.gt
            choices += [st.floats(max_value=low, allow_nan=False, allow_infinity=False),
                        *_outside(t, [math.nextafter(low, -math.inf), -1e308, -5e-324, low - 1]),
                        st.integers(INT64_MIN, math.ceil(low))]
        if t.le is not None or t.lt is not None:
            high = t.le if t.le is not None else t.lt
            choices += [st.floats(min_value=high, allow_nan=False, allow_infinity=False),
                        *_outside(t, [math.nextafter(high, math.inf), 1e308, high + 1, 2.0**64]),
                        st.integers(math.floor(high), UINT64_MAX)]
    elif isinstance(t, mi.IntType):
        conforms(t, 0)
        choices += _outside(t, [INT64_MIN, UINT64_MAX, -1, 0, 2**53, 2**63])
        low = t.ge if t.ge is not None else (t.gt + 1 if t.gt is not None else None)
        high = t.le if t.le is not None else (t.lt - 1 if t.lt is not None else None)
        if low is not None and low > INT64_MIN:
            choices.append(st.integers(INT64_MIN, low - 1))
        if high is not None and high < UINT64_MAX:
            choices.append(st.integers(high + 1, UINT64_MAX))
    elif isinstance(t, mi.StrType):
        valid = valid_values(t)
        if t.pattern is not None:
            choices += [valid.map(lambda value: value + "\n"),
                        st.builds(lambda value, odd, at: value[:at % (len(value) + 1)] + odd
                                  + value[at % (len(value) + 1):], valid, st.sampled_from(ODD_CHARACTERS),
                                  st.integers(0, 99)),
                        st.text(max_size=80), valid.map(lambda value: value * 70), st.just("")]
        if t.max_length is not None:
            choices.append(st.text(min_size=t.max_length + 1, max_size=t.max_length + 8))
        if t.min_length:
            choices.append(st.text(max_size=t.min_length - 1))
    elif isinstance(t, mi.LiteralType):
        choices.append(st.text(max_size=12))
    elif isinstance(t, mi.ListType):
        bad_item = invalid_values(t.item_type)
        choices.append(st.builds(lambda items, bad, at: [*items[:at % (len(items) + 1)], bad,
                                                         *items[at % (len(items) + 1):]],
                                 st.lists(valid_values(t.item_type), max_size=3), bad_item, st.integers(0, 9)))
        if t.max_length is not None:
            choices.append(st.lists(valid_values(t.item_type), min_size=t.max_length + 1,
                                    max_size=t.max_length + 2))
        if t.min_length:
            choices.append(st.lists(valid_values(t.item_type), max_size=t.min_length - 1))
    elif isinstance(t, mi.UnionType):
        choices += [invalid_values(member) for member in t.types]
    elif not isinstance(t, mi.BoolType | mi.NoneType):
        raise NoGenerator(f"no out-of-range generator for field type {t!r}")
    return st.one_of(choices).filter(lambda value: not conforms(t, value))


def field_type(cls: type, name: str) -> mi.Type:
    return next(f.type for f in struct_fields(cls) if f.name == name)


@functools.cache
def valid_field(cls: type, name: str) -> st.SearchStrategy[Any]:
    return valid_values(field_type(cls, name))


@functools.cache
def invalid_field(cls: type, name: str) -> st.SearchStrategy[Any]:
    return invalid_values(field_type(cls, name))


@functools.cache
def valid_body(cls: type) -> st.SearchStrategy[dict[str, Any]]:
    """Valid bodies of ``cls`` as plain data (a struct's lists share one length, 1-4); optional fields are
    left out at times."""
    tag = cls.__struct_config__.tag
    fields = struct_fields(cls)
    values = {f.name: (valid_values(f.type.item_type) if isinstance(f.type, mi.ListType) else valid_values(f.type))
              for f in fields}

    @st.composite
    def build(draw: st.DrawFn) -> dict[str, Any]:
        size = draw(st.integers(1, 4))
        body: dict[str, Any] = {"type": tag}
        for f in fields:
            if not f.required and draw(st.booleans()):
                continue
            if isinstance(f.type, mi.ListType):
                body[f.name] = draw(st.lists(values[f.name], min_size=size, max_size=size))
            else:
                body[f.name] = draw(values[f.name])
        return body

    return build()


SCALARS = (st.none() | st.booleans() | st.integers(INT64_MIN, UINT64_MAX) | st.floats()
           | st.text(max_size=12) | st.binary(max_size=12))
ANY_VALUE = st.recursive(SCALARS, lambda children: st.lists(children, max_size=4)
                         | st.dictionaries(st.text(max_size=8), children, max_size=4), max_leaves=12)


# ------------------------------------------------------------------------------------- signing and cases


class ManualClock:
    def __init__(self, now_s: float = 1000.0) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


def envelope_of(payload: bytes) -> p.Envelope:
    return msgspec.msgpack.decode(payload, type=p.Envelope)


def envelope_bytes(header: bytes, body: bytes, auth: Any) -> bytes:
    return ENCODER.encode({"header": msgspec.Raw(header), "body": msgspec.Raw(body), "auth": auth})


def msgpack_map(pairs: list[tuple[str, Any]]) -> bytes:
    """A msgpack map written pair by pair (a key may repeat)."""
    count = len(pairs)
    head = bytes([0x80 | count]) if count < 16 else b"\xde" + struct.pack(">H", count)
    return head + b"".join(ENCODER.encode(key) + ENCODER.encode(value) for key, value in pairs)


class Signer:
    """Signs hand-made bodies as a sender holding the site key could: the header comes from a real Outbox
    (version, epoch and a new sequence number as the protocol has them), the MAC from ``compute_mac``."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.outbox = p.Outbox("fuzzer", keyring=KEYS, clock=clock)

    def header_bytes(self) -> bytes:
        return bytes(envelope_of(self.outbox.pack(KEY, p.EStop())).header)

    def header(self) -> dict[str, Any]:
        return msgspec.msgpack.decode(self.header_bytes())

    def sign(self, body: Any, header: Any = None) -> bytes:
        body_bytes = body if isinstance(body, bytes) else ENCODER.encode(body)
        if header is None:
            header_bytes = self.header_bytes()
        else:
            header_bytes = header if isinstance(header, bytes) else ENCODER.encode(header)
        mac = p.compute_mac(KEYS.active_key, KEY, KEYS.active_id, header_bytes, body_bytes)
        return envelope_bytes(header_bytes, body_bytes, {"key_id": KEYS.active_id, "mac": mac})


@dataclass(frozen=True)
class Case:
    """One fuzz case: how to build its payload, the verdicts allowed (ACCEPTED only where the payload may be
    valid by chance), and the valid body it was derived from (accepted: the refusal is the change's)."""

    kind: str
    what: str
    build: Callable[[Signer], bytes] = field(repr=False)
    reasons: frozenset[str]
    control: dict[str, Any] | None = None

    @property
    def always_refused(self) -> bool:
        return R.ACCEPTED not in self.reasons


def case(kind: str, what: str, build: Callable[[Signer], bytes], *reasons: str,
         control: dict[str, Any] | None = None) -> Case:
    return Case(kind, what, build, frozenset(reasons), control)


def _mutate(data: bytes, how: str, at: int, blob: bytes, mask: int) -> bytes:
    at %= len(data)
    if how == "flip":
        return data[:at] + bytes([data[at] ^ mask]) + data[at + 1:]
    if how == "insert":
        return data[:at] + blob + data[at:]
    if how == "delete":
        return data[:at] + data[at + 1 + len(blob):]
    return data[:at] + bytes(b ^ mask for b in data[at:at + len(blob)]) + data[at + len(blob):]  # overwrite


MUTATIONS = st.tuples(st.sampled_from(["flip", "insert", "delete", "overwrite"]), st.integers(0, 10**6),
                      st.binary(min_size=1, max_size=6), st.integers(1, 255))


@st.composite
def random_body(draw: st.DrawFn, cls: type) -> dict[str, Any]:
    """A body with the type's tag and, per field, nothing, a valid value or any msgpack value."""
    body: dict[str, Any] = {"type": cls.__struct_config__.tag}
    for f in struct_fields(cls):
        choice = draw(st.integers(0, 2))
        if choice == 1:
            body[f.name] = draw(valid_field(cls, f.name))
        elif choice == 2:
            body[f.name] = draw(ANY_VALUE)
    return body


@st.composite
def random_case(draw: st.DrawFn, cls: type) -> Case:
    name = cls.__name__
    shape = draw(st.sampled_from(["bytes", "msgpack", "unsigned", "unknown_key", "bad_mac", "bad_auth",
                                  "random_header", "mutated", "random_body", "mutated_body"]))
    if shape == "bytes":
        junk = draw(st.binary(max_size=512))
        return case("random", f"{len(junk)} random bytes", lambda _: junk, R.MALFORMED)
    if shape == "msgpack":
        value = draw(ANY_VALUE)
        return case("random", f"msgpack {value!r:.80}", lambda _: ENCODER.encode(value), R.MALFORMED)
    if shape in ("unsigned", "unknown_key", "bad_mac", "bad_auth", "random_header"):
        header, body = ENCODER.encode(draw(ANY_VALUE)), ENCODER.encode(draw(random_body(cls)))
        if shape == "unsigned":
            return case("random", "envelope of random parts, no auth", lambda _: envelope_bytes(header, body, None),
                        R.UNSIGNED)
        if shape == "unknown_key":
            key_id = draw(st.text(max_size=12).filter(lambda text: text not in KEYS.keys))
            mac = draw(st.binary(max_size=40))
            return case("random", f"random parts, key id {key_id!r}",
                        lambda _: envelope_bytes(header, body, {"key_id": key_id, "mac": mac}), R.UNKNOWN_KEY)
        if shape == "bad_mac":
            mac = draw(st.binary(max_size=40))
            return case("random", "random parts, random mac",
                        lambda _: envelope_bytes(header, body, {"key_id": KEYS.active_id, "mac": mac}), R.BAD_MAC)
        if shape == "bad_auth":
            auth = draw(ANY_VALUE.filter(lambda value: value is not None))
            return case("random", f"random parts, auth {auth!r:.60}", lambda _: envelope_bytes(header, body, auth),
                        R.MALFORMED)
        return case("random", "signed random header", lambda signer: signer.sign(body, header=header), R.MALFORMED)
    base = draw(valid_body(cls))
    if shape == "mutated":
        how, at, blob, mask = draw(MUTATIONS)
        return case("random", f"signed {name} payload, {how} at {at}",
                    lambda signer: _mutate(signer.sign(base), how, at, blob, mask),
                    R.MALFORMED, R.BAD_MAC, R.UNSIGNED, R.UNKNOWN_KEY, control=base)
    if shape == "random_body":
        body_data = draw(random_body(cls))
        reasons = (R.MALFORMED, R.ACCEPTED) if body_conforms(cls, body_data) else (R.MALFORMED,)
        return case("random", f"signed random body {body_data!r:.100}", lambda signer: signer.sign(body_data),
                    *reasons)
    how, at, blob, mask = draw(MUTATIONS)
    return case("random", f"{name} body {how} at {at}, then signed",
                lambda signer: signer.sign(_mutate(ENCODER.encode(base), how, at, blob, mask)),
                R.MALFORMED, R.WRONG_TYPE, R.ACCEPTED)  # accepted: the oracle checks what was


@st.composite
def truncated_case(draw: st.DrawFn, cls: type) -> Case:
    base, cut = draw(valid_body(cls)), draw(st.integers(0, 10**6))

    def build(signer: Signer) -> bytes:
        payload = signer.sign(base)
        return payload[:cut % len(payload)]

    return case("truncated", f"signed {cls.__name__} cut at {cut}", build, R.MALFORMED, control=base)


def padded(signer: Signer, body: dict[str, Any], size: int) -> bytes:
    """``body`` with an unknown padding field, signed, exactly ``size`` bytes on the wire."""
    header = signer.header_bytes()  # one header for every attempt: a new seq may be a byte longer
    length = 0
    for _ in range(3):
        payload = signer.sign(body | {PAD_FIELD: b"\0" * length}, header=header)
        if len(payload) == size:
            return payload
        length += size - len(payload)
    raise AssertionError(f"could not pad to {size} bytes")


@st.composite
def oversized_case(draw: st.DrawFn, cls: type) -> Case:
    over = draw(st.one_of(st.integers(1, 16), st.integers(1, 64 * 1024)))
    size = p.MAX_PAYLOAD_BYTES + over
    if draw(st.booleans()):
        base = draw(valid_body(cls))
        return case("oversized", f"signed {cls.__name__} padded to MAX + {over}",
                    lambda signer: padded(signer, base, size), R.OVERSIZED, control=base)
    prefix = draw(st.binary(max_size=64))
    return case("oversized", f"{size} junk bytes", lambda _: (prefix + b"\xc1" * size)[:size], R.OVERSIZED)


@st.composite
def out_of_range_case(draw: st.DrawFn, cls: type, name: str | None = None) -> Case:
    name = name or draw(st.sampled_from(sorted(f.name for f in struct_fields(cls))))
    base, value = draw(valid_body(cls)), draw(invalid_field(cls, name))
    body = base | {name: value}
    return case("out_of_range", f"signed {cls.__name__}.{name} = {value!r:.80}", lambda signer: signer.sign(body),
                R.MALFORMED, control=base)


def _non_command_types() -> list[type]:
    """Messages of the protocol that are not commands and that this suite can generate."""
    usable = []
    for cls in p.AnyMessage.__args__:
        if cls in COMMAND_TYPES:
            continue
        try:
            valid_body(cls)
            for f in struct_fields(cls):
                valid_values(f.type)
        except NoGenerator:
            continue
        usable.append(cls)
    return usable


NON_COMMANDS = _non_command_types()


@st.composite
def structure_case(draw: st.DrawFn, cls: type) -> Case:
    name = cls.__name__
    base = draw(valid_body(cls))
    required = [f.name for f in struct_fields(cls) if f.required]
    shapes = ["no_tag", "unknown_tag", "tag_kind", "other_tag", "other_message", "not_a_map"]
    shapes += ["missing", "duplicate"] if required else []
    shape = draw(st.sampled_from(shapes))
    if shape == "missing":
        gone = draw(st.sampled_from(required))
        body = {key: value for key, value in base.items() if key != gone}
        return case("structure", f"{name} without {gone}", lambda signer: signer.sign(body), R.MALFORMED, control=base)
    if shape == "duplicate":
        twice = draw(st.sampled_from(required))
        bad = draw(invalid_field(cls, twice))
        raw = msgpack_map([*base.items(), (twice, bad)])
        return case("structure", f"{name}.{twice} again, last {bad!r:.60}", lambda signer: signer.sign(raw),
                    R.MALFORMED, control=base)
    if shape == "no_tag":
        body = {key: value for key, value in base.items() if key != "type"}
        return case("structure", f"{name} without its tag", lambda signer: signer.sign(body), R.MALFORMED,
                    control=base)
    if shape == "unknown_tag":
        tag = draw(st.text(max_size=16).filter(lambda text: text not in ALL_TAGS))
        return case("structure", f"{name} tagged {tag!r}", lambda signer: signer.sign(base | {"type": tag}),
                    R.MALFORMED, control=base)
    if shape == "tag_kind":
        tag = draw(_wrong_kinds(mi.StrType()))
        return case("structure", f"{name} tagged {tag!r:.40}", lambda signer: signer.sign(base | {"type": tag}),
                    R.MALFORMED, control=base)
    if shape == "other_tag":
        other = draw(st.sampled_from(sorted(ALL_TAGS - COMMAND_TAGS)))  # a command's tag may fit: EStop
        return case("structure", f"{name} fields tagged {other!r}",
                    lambda signer: signer.sign(base | {"type": other}), R.MALFORMED, R.WRONG_TYPE, control=base)
    if shape == "other_message":
        other_cls = draw(st.sampled_from(NON_COMMANDS))
        other_body = draw(valid_body(other_cls))
        return case("structure", f"a valid {other_cls.__name__} on the command key",
                    lambda signer: signer.sign(other_body), R.WRONG_TYPE)
    value = draw(ANY_VALUE.filter(lambda value: not isinstance(value, dict)))
    return case("structure", f"body {value!r:.60}", lambda signer: signer.sign(value), R.MALFORMED, control=base)


HEADER_FIELDS = {f.name: f for f in struct_fields(p.Header)}


@st.composite
def header_case(draw: st.DrawFn, cls: type) -> Case:
    base = draw(valid_body(cls))
    shape = draw(st.sampled_from(["field", "version", "stale", "missing", "not_a_map"]))
    if shape == "field":
        name = draw(st.sampled_from(sorted(HEADER_FIELDS)))
        value = draw(invalid_field(p.Header, name))
        return case("header", f"header {name} = {value!r:.60}",
                    lambda signer: signer.sign(base, header=signer.header() | {name: value}), R.MALFORMED,
                    control=base)
    if shape == "version":
        version = draw(st.integers(INT64_MIN, UINT64_MAX).filter(lambda value: value != p.PROTOCOL_VERSION))
        return case("header", f"header version {version}",
                    lambda signer: signer.sign(base, header=signer.header() | {"version": version}),
                    R.WRONG_VERSION, control=base)
    if shape == "stale":
        off_s = draw(st.floats(min_value=p.DEFAULT_WINDOW_S * 1.001, max_value=1e300)) * draw(st.sampled_from([-1, 1]))
        return case("header", f"header time {off_s:+.3g} s from now",
                    lambda signer: signer.sign(base, header=signer.header() | {"time_s": signer.clock() + off_s}),
                    R.STALE, control=base)
    if shape == "missing":
        gone = draw(st.sampled_from(sorted(name for name, f in HEADER_FIELDS.items() if f.required)))
        return case("header", f"header without {gone}",
                    lambda signer: signer.sign(base, header={k: v for k, v in signer.header().items() if k != gone}),
                    R.MALFORMED, control=base)
    value = draw(ANY_VALUE.filter(lambda value: not isinstance(value, dict)))
    return case("header", f"header {value!r:.60}", lambda signer: signer.sign(base, header=ENCODER.encode(value)),
                R.MALFORMED, control=base)


CASES: dict[str, Callable[[type], st.SearchStrategy[Case]]] = {
    "random": random_case, "truncated": truncated_case, "oversized": oversized_case,
    "out_of_range": out_of_range_case, "structure": structure_case, "header": header_case,
}


# ------------------------------------------------------------------------------------------ checking


def check(verifier: p.CommandVerifier, signer: Signer, fuzz: Case) -> p.Verdict:
    """Verify the case's payload: an allowed verdict, counted exactly once under its reason, no exception
    caught by the verifier's last resort; an accepted body satisfies the oracle. Its control is accepted."""
    if fuzz.control is not None:
        control = verifier.verify(signer.sign(fuzz.control), KEY)
        assert control.accepted, f"the valid body {fuzz.control!r} was refused: {control}"
    payload = fuzz.build(signer)
    before = Counter(verifier.counts)
    verdict = verifier.verify(payload, KEY)
    assert verdict.reason in fuzz.reasons, f"{fuzz.what}: {verdict.reason}: {verdict.detail} ({fuzz.reasons})"
    assert not verdict.detail.startswith("unexpected "), f"{fuzz.what}: an exception escaped: {verdict.detail}"
    assert verifier.counts[verdict.reason] == before[verdict.reason] + 1
    assert sum(verifier.counts.values()) == sum(before.values()) + 1
    if verdict.accepted:
        assert message_conforms(verdict.message.body), f"{fuzz.what}: accepted {verdict.message.body!r}"
    else:
        assert verdict.message is None and verdict.detail
    return verdict


def run_offline(cls: type, fuzz: Case) -> p.Verdict:
    clock = ManualClock()
    verdict = check(p.CommandVerifier(KEYS, clock=clock), Signer(clock), fuzz)
    FUZZ_COUNTS[cls.__name__][fuzz.kind] += 1
    return verdict


# ------------------------------------------------------------------------------------------ offline fuzzing


@pytest.mark.timeout(30)
def test_every_command_type_and_field_has_out_of_range_generators():
    """Every command type, enumerated from the protocol, and each of its fields can be fuzzed (a field type
    this suite does not know raises NoGenerator here), and each type is in BEYOND_LIMITS."""
    assert COMMAND_TYPES and all(cls.signed for cls in COMMAND_TYPES)
    for cls in COMMAND_TYPES:
        for f in struct_fields(cls):
            invalid_values(f.type)
            valid_values(f.type)
    for f in HEADER_FIELDS.values():
        invalid_values(f.type)
    assert set(BEYOND_LIMITS) == set(COMMAND_TYPES), "add the new command type to BEYOND_LIMITS"
    assert NON_COMMANDS, "no non-command message to send on the command key"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("valid")
@given(data=st.data())
def test_generated_valid_bodies_are_accepted_and_extra_fields_ignored(cls, data):
    """The generators' valid bodies are accepted as they are (so the refusals below are the changes'), and
    unknown extra fields change nothing (docs/protocol.md: receivers ignore them)."""
    base = data.draw(valid_body(cls))
    extra = data.draw(st.dictionaries(st.text(min_size=1, max_size=10).filter(
        lambda key: key != "type" and key not in {f.name for f in struct_fields(cls)}), ANY_VALUE, max_size=3))
    verdict = run_offline(cls, case("valid", f"{base!r} + {extra!r}", lambda signer: signer.sign(base | extra),
                                    R.ACCEPTED))
    assert verdict.message.body == msgspec.msgpack.decode(ENCODER.encode(base), type=cls)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("random")
@given(data=st.data())
def test_random_payloads_are_refused(cls, data):
    run_offline(cls, data.draw(random_case(cls)))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("truncated")
@given(data=st.data())
def test_truncated_payloads_are_malformed(cls, data):
    run_offline(cls, data.draw(truncated_case(cls)))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("oversized")
@given(data=st.data())
def test_oversized_payloads_are_refused_before_decoding(cls, data):
    run_offline(cls, data.draw(oversized_case(cls)))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("oversized")
@given(data=st.data())
def test_a_payload_of_exactly_the_limit_is_accepted(cls, data):
    """The size alone refuses an oversized command: padded to exactly MAX_PAYLOAD_BYTES it is accepted."""
    base = data.draw(valid_body(cls))
    verdict = run_offline(cls, case("valid", f"{cls.__name__} padded to MAX",
                                    lambda signer: padded(signer, base, p.MAX_PAYLOAD_BYTES), R.ACCEPTED))
    assert verdict.message.body == msgspec.msgpack.decode(ENCODER.encode(base), type=cls)


@pytest.mark.timeout(10)
@pytest.mark.parametrize("seq", [125, 253])
def test_padding_is_exact_when_the_seq_grows_a_byte(seq):
    """Padding signed three times, each with a new seq: from 126 to 128 (or 254 to 256) the header grew a byte
    at the last attempt and the padding missed its size."""
    signer = Signer(lambda: 1000.0)
    for _ in range(seq):
        signer.header_bytes()
    assert len(padded(signer, {"type": "reset"}, p.MAX_PAYLOAD_BYTES + 16)) == p.MAX_PAYLOAD_BYTES + 16


OUT_OF_RANGE_FIELDS = [(cls, f.name) for cls in COMMAND_TYPES for f in struct_fields(cls)]


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("cls", "name"), OUT_OF_RANGE_FIELDS,
                         ids=[f"{cls.__name__}.{name}" for cls, name in OUT_OF_RANGE_FIELDS])
@fuzz_settings("out_of_range")
@given(data=st.data())
def test_signed_out_of_range_fields_are_refused(cls, name, data):
    run_offline(cls, data.draw(out_of_range_case(cls, name)))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("structure")
@given(data=st.data())
def test_signed_bodies_of_the_wrong_shape_are_refused(cls, data):
    run_offline(cls, data.draw(structure_case(cls)))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("header")
@given(data=st.data())
def test_signed_commands_with_a_bad_header_are_refused(cls, data):
    run_offline(cls, data.draw(header_case(cls)))


# ------------------------------------------------------------------------------------------ a live truck

# Schema-valid commands beyond what this truck allows: the gate accepts them, the link refuses them with a
# fault (its code) or they find nothing to act on (None); no winch moves, no fault latches. For each command
# type: what, and the commands (from the truck clock's now, the winch's limits and the model the truck runs).
Beyond = Callable[[float, Any, str], list[tuple[Any, str | None]]]
MODEL = "0123456789abcdef" * 4  # the model the live truck is told to run
BEYOND_LIMITS: dict[type, tuple[str, Beyond | None]] = {
    p.TrajectoryChunk: ("samples beyond the length limits; another model; a winch the truck lacks", lambda now, lim,
                        model: [
        (p.TrajectoryChunk("m-far", "w1", model, 0, now + 0.5, 0.01, [1e300, 1e300], [0.0, 0.0], True),
         "trajectory_refused"),
        (p.TrajectoryChunk("m-long", "w1", model, 0, now + 0.5, 0.01, [lim.max_length_m + 0.5] * 3, [0.0] * 3, True),
         "trajectory_refused"),
        (p.TrajectoryChunk("m-short", "w1", model, 0, now + 0.5, 0.01, [lim.min_length_m - 0.5], [0.0], True),
         "trajectory_refused"),
        (p.TrajectoryChunk("m-other", "w1", "f" * 64, 0, now + 0.5, 0.01, [10.0], [0.0]), "trajectory_refused"),
        (p.TrajectoryChunk("m-w9", "w9", model, 0, now + 0.5, 0.01, [10.0], [0.0]), "trajectory_refused")]),
    p.Authority: ("authority ending beyond MAX_AUTHORITY_AHEAD_S; for a move the truck does not run",
                  lambda now, lim, model: [
        (p.Authority("m-none", 1e300, 60.0), "authority_refused"),
        (p.Authority("m-none", now + p.MAX_AUTHORITY_AHEAD_S + 1.0, 1.0), "authority_refused"),
        (p.Authority("m-none", now + 1.0, 1.0), None), (p.Authority("m-none", -1e300, 1e-300), None)]),
    p.Stop: ("a stop of a move the truck does not run", lambda now, lim, model: [(p.Stop("m-none", "fuzz"), None)]),
    p.EStop: ("none: every EStop is obeyed, whatever its reason", None),
    p.Reset: ("a reset of a winch the truck lacks", lambda now, lim, model: [(p.Reset("w9"), "reset_refused")]),
    p.Jog: ("jog speeds beyond the limit; a winch the truck lacks", lambda now, lim, model: [
        (p.Jog("w1", 1e300, now + 0.3), "jog_refused"),
        (p.Jog("w1", -1.5 * lim.max_speed_mps, now + 0.3), "jog_refused"),
        (p.Jog("w9", 0.01, now + 0.3), "jog_refused")]),
    p.JogBy: ("distances beyond the length limits, speeds beyond the limit; a winch the truck lacks",
              lambda now, lim, model: [
        (p.JogBy("w1", 1e300), "jog_by_refused"), (p.JogBy("w1", -1e300), "jog_by_refused"),
        (p.JogBy("w1", lim.max_length_m + 1.0), "jog_by_refused"), (p.JogBy("w1", 0.01, 1e300), "jog_by_refused"),
        (p.JogBy("w9", 0.01), "jog_by_refused")]),
    p.Hold: ("a winch the truck lacks", lambda now, lim, model: [(p.Hold("w9"), "hold_refused")]),
    p.Home: ("lengths other than the truck file's known length; a winch the truck lacks", lambda now, lim, model: [
        (p.Home("w1", 1e300), "home_refused"), (p.Home("w1", 0.0), "home_refused"),
        (p.Home("w9", 10.0), "home_refused")]),
    p.SetModel: ("none: any well-formed hash is a model the truck may be told to run", None),
}
REST_TOLERANCE_M = 2e-4  # the emulated drive holds to a few encoder counts (15 um each)
REST_SPEED_MPS = 1e-3


@dataclass
class LiveTruck:
    """An in-process HIL truck with its fleet link, the hub session publishing on its command key, and an
    offline twin of its verifier (what it must answer)."""

    hub: zenoh.Session
    link: TruckFleetLink
    agent: TruckAgent
    signer: Signer
    twin: p.CommandVerifier
    baseline: dict[str, Any] = field(default_factory=dict)
    start_m: dict[str, float] = field(default_factory=dict)
    worst_m: float = 0.0
    worst_speed_mps: float = 0.0

    def publish(self, payloads: list[bytes]) -> None:
        for payload in payloads:
            self.hub.put(KEY, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def heard(self) -> int:
        return sum(self.link.verifier.counts.values())

    def state(self) -> dict[str, Any]:
        """What a command could change: each winch's mode, drive state, homing, fault and setpoint source,
        the e-stop latch, the model, the playbacks."""
        winches = {s.winch: (s.mode, s.drive_state, s.homed, s.fault, s.source, s.brake_engaged, s.sto_open)
                   for s in self.agent.status()}
        return {"winches": winches, "estop": self.link.estop_latched, "robot_hash": self.link.robot_hash,
                "playbacks": dict(self.link.playbacks)}

    def track(self) -> bool:
        """Note how far each winch is from where it was, and how fast it goes."""
        for status in self.agent.status():
            self.worst_m = max(self.worst_m, abs(status.length_m - self.start_m[status.winch]))
            self.worst_speed_mps = max(self.worst_speed_mps, abs(status.speed_mps))
        return True

    def assert_nothing_acted(self) -> None:
        self.track()
        assert self.state() == self.baseline
        assert self.worst_m < REST_TOLERANCE_M, f"a winch moved {self.worst_m * 1e3:.3f} mm"
        assert self.worst_speed_mps < REST_SPEED_MPS, f"a winch ran at {self.worst_speed_mps:.4f} m/s"


@contextlib.contextmanager
def started_truck(tmp_path: Path) -> Iterator[LiveTruck]:
    """Truck t1 homed and holding, its fleet link joined to a hub, told to run MODEL."""
    config = make_config(tmp_path)
    assert config.truck_id == TRUCK
    endpoint = free_tcp_endpoint()
    hub = open_session(listen=[endpoint])  # the coordinator's role: the hub the truck is a client of
    try:
        with hil_truck(config) as (_, agent):
            for executor in agent.executors.values():
                executor.home()
            link = TruckFleetLink(agent, open_session(connect=[endpoint], mode="client"), SITE, KEYS)
            link.owns_session = True
            link.start()
            try:
                live = LiveTruck(hub, link, agent, Signer(agent.clock.now),
                                 p.CommandVerifier(KEYS, clock=agent.clock.now))
                # Until the truck's subscription has reached the hub, puts are lost: probe, then fence (same
                # key and session, so in order: no probe arrives after the fence is counted).
                wait_for(lambda: (live.publish([b"probe"]), link.verifier.counts[R.MALFORMED])[1], 20.0,
                         "the truck hearing its command key", period_s=0.2)
                live.publish([p.Outbox("fence").pack(KEY, p.StatusRequest())])
                wait_for(lambda: link.verifier.counts[R.UNSIGNED] == 1, 10.0, "the fence")
                live.publish([live.signer.outbox.pack(KEY, p.SetModel(MODEL))])
                wait_for(lambda: link.robot_hash == MODEL, 10.0, "the model told")
                live.baseline, live.start_m = live.state(), {s.winch: s.length_m for s in agent.status()}
                yield live
            finally:
                link.close()
    finally:
        hub.close()


@pytest.fixture(scope="module")
def live_truck(tmp_path_factory) -> Iterator[LiveTruck]:
    """One truck for every refused payload: none may change it."""
    with started_truck(tmp_path_factory.mktemp("fuzz-wire")) as live:
        yield live


@pytest.fixture
def fresh_truck(tmp_path) -> Iterator[LiveTruck]:
    """A truck of its own for accepted commands (a bug they reveal stays in its test)."""
    with started_truck(tmp_path) as live:
        yield live


def link_records(caplog: pytest.LogCaptureFixture, since: int, level: int) -> list[logging.LogRecord]:
    return [record for record in caplog.records[since:]
            if record.name == "firmware_host.fleet_link" and record.levelno == level]


@st.composite
def live_batch(draw: st.DrawFn, cls: type) -> list[Case]:
    """One refused case of each kind."""
    return [draw(strategy(cls).filter(lambda fuzz: fuzz.always_refused)) for strategy in CASES.values()]


@pytest.mark.hil
@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", COMMAND_TYPES, ids=TYPE_IDS)
@fuzz_settings("live")
@given(data=st.data())
def test_refused_payloads_on_a_live_truck_are_counted_logged_and_never_act(live_truck, caplog, cls, data):
    live = live_truck
    caplog.set_level(logging.WARNING, logger="firmware_host.fleet_link")
    batch = data.draw(live_batch(cls))
    payloads = [fuzz.build(live.signer) for fuzz in batch]
    expected = Counter()
    for fuzz, payload in zip(batch, payloads, strict=True):
        verdict = live.twin.verify(payload, KEY)
        assert not verdict.accepted and verdict.reason in fuzz.reasons, (fuzz.what, verdict)
        expected[verdict.reason] += 1
    before, since, heard = Counter(live.link.verifier.counts), len(caplog.records), live.heard()
    live.publish(payloads)
    # The verifier counts a payload before the link logs it: wait for both.
    wait_for(lambda: live.track() and live.heard() >= heard + len(payloads)
             and len(link_records(caplog, since, logging.WARNING)) >= len(payloads), 15.0, f"{len(payloads)} payloads")
    assert Counter(live.link.verifier.counts) - before == expected
    warnings = [record.getMessage() for record in link_records(caplog, since, logging.WARNING)]
    assert len(warnings) == len(payloads), warnings
    assert Counter(re.search(r"command rejected \((\w+)\)", text)[1] for text in warnings) == expected
    assert not link_records(caplog, since, logging.ERROR)  # no fault reported: nothing was dispatched
    live.assert_nothing_acted()
    FUZZ_COUNTS[cls.__name__]["live"] += len(payloads)


BEYOND_TYPES = [cls for cls in COMMAND_TYPES if BEYOND_LIMITS.get(cls, ("", None))[1] is not None]


@pytest.mark.hil
@pytest.mark.timeout(60)
@pytest.mark.parametrize("cls", BEYOND_TYPES, ids=[cls.__name__ for cls in BEYOND_TYPES])
def test_valid_commands_beyond_the_trucks_limits_are_refused_and_never_act(fresh_truck, caplog, cls):
    live = fresh_truck
    caplog.set_level(logging.WARNING, logger="firmware_host.fleet_link")
    limits = live.agent.config.winches["w1"].limits
    commands = BEYOND_LIMITS[cls][1](live.agent.clock.now(), limits, MODEL)
    since, accepted = len(caplog.records), live.link.verifier.counts[R.ACCEPTED]
    live.publish([live.signer.outbox.pack(KEY, body) for body, _ in commands])
    wait_for(lambda: live.track() and live.link.verifier.counts[R.ACCEPTED] == accepted + len(commands), 15.0,
             f"{len(commands)} commands accepted by the gate")
    codes = Counter(code for _, code in commands if code is not None)

    def reported() -> Counter[str]:
        live.track()
        return Counter(re.match(r"truck \S+ winch \S+: (\w+): ", record.getMessage())[1]
                       for record in link_records(caplog, since, logging.ERROR))

    with contextlib.suppress(AssertionError):  # what was reported instead is checked below
        wait_for(lambda: reported().total() >= codes.total(), 10.0, f"faults {dict(codes)}")
    live.assert_nothing_acted()
    assert reported() == codes
    assert not link_records(caplog, since, logging.WARNING)
    FUZZ_COUNTS[cls.__name__]["beyond_limits"] += len(commands)


# ------------------------------------------------------------------------------------------ the counts


@pytest.mark.timeout(10)
def test_zz_print_the_fuzz_counts_per_message_type(capsys):
    """The number of cases that ran in this process, per command type and kind (last in the file)."""
    if not FUZZ_COUNTS:
        pytest.skip("no fuzz case ran in this process (run the file with -n 0)")
    kinds = ["valid", *CASES, "live", "beyond_limits"]
    rows = [["type", *kinds, "total"]]
    for cls in COMMAND_TYPES:
        counts = FUZZ_COUNTS[cls.__name__]
        rows.append([cls.__name__, *(str(counts[kind]) for kind in kinds), str(sum(counts.values()))])
    rows.append(["all", *(str(sum(FUZZ_COUNTS[c.__name__][kind] for c in COMMAND_TYPES)) for kind in kinds),
                 str(sum(sum(counts.values()) for counts in FUZZ_COUNTS.values()))])
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    with capsys.disabled():
        print("\nfuzz cases per command type (tests/test_fuzz_wire.py):")
        for row in rows:
            print("  " + "  ".join(cell.rjust(width) for cell, width in zip(row, widths, strict=True)))
