"""Every payload decoder of the bus, fuzzed (issue #17, item 5).

``testbed/bus/messages.py``'s ``decode_*`` take what any process on the bus may put and return the
message or None (the caller counts the drop): they never raise. Fed random bytes, random JSON and,
more to the point, valid payloads of the project's own encoders then mutated (fields removed or
retyped, huge integers, deep nesting, ``NaN``/``Infinity`` text, invalid UTF-8, duplicate keys,
big lists, ids that are no Zenoh key chunk), each returns None or a value of its type whose floats
are all finite and whose sender is one it was told to accept; a valid message round-trips exactly;
a payload of about 1 MB is decoded or refused with work linear in its size (counted in Python
calls, not timed).

The recorder reads every key of the run with its own, laxer decoder (``Recording.bus``: the
bus message as MCAP records): the same fuzz there found payloads that made it raise (a run's
recorder died on them: an MCAP time past uint64, a sequence past uint32, fields of the wrong
type). It now runs the processes' strict decoders first and clamps times and sequences:
``test_recorder_*`` keep those examples.

Examples per property: ``max_examples`` below (derandomized, so CI sees the same inputs); more
with ``--hypothesis-seed=N`` and a larger ``HYPOTHESIS_MAX_EXAMPLES`` (see docs/reliability.md).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

import orjson
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from testbed.bus import messages as M
from vehicles.perception import NO_READING, Beacon, SensorReading

N = int(os.environ.get("HYPOTHESIS_MAX_EXAMPLES", "0")) or None  # more examples on request


def fuzz(n: int):
    """The settings of every property here: ``n`` examples (or $HYPOTHESIS_MAX_EXAMPLES), reproducible."""
    return settings(max_examples=N or n, deadline=None, derandomize=N is None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


IDS = ("lead", "cav1", "cav2")
SENDERS = frozenset(IDS)
# strings that are no valid Zenoh key chunk (and no id a scenario accepts)
BAD_CHUNKS = ("a/b", "*", "**", "$x", "$*", "?", "#", "", " ", "cav 1", "cav1/", "/cav1", "cav1\x00", "é", "\ud7ff")

# ------------------------------------------------------------------ valid messages
finite = st.floats(allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
natural = st.integers(0, 2**63 - 1)
text = st.text(max_size=20)
ids = st.sampled_from(IDS)


@st.composite
def beacons(draw, sender=ids):
    return Beacon(draw(sender), draw(natural), draw(finite), draw(finite), draw(finite), draw(finite), draw(finite))


readings = st.one_of(st.just(NO_READING), st.builds(SensorReading, st.just(True), finite, finite))
truths = st.builds(M.Truth, ids, natural, finite, finite, finite)
auths = st.one_of(st.none(), st.tuples(ids, st.binary(max_size=M.SIG_MAX_CHARS * 3 // 4)))  # (signer, signature)


def _with_auth(bs: tuple, draw) -> tuple:
    """A bundle's auth for beacons ``bs``: none signed (``()``) or one entry per beacon, some signed."""
    if not bs or not draw(st.booleans()):
        return ()
    auth = tuple(draw(auths) for _ in bs)
    return auth if any(a is not None for a in auth) else ()


@st.composite
def rxs(draw):
    bs = tuple(draw(st.lists(beacons(), max_size=4)))
    return M.Rx(draw(text), draw(natural), bs, draw(readings), _with_auth(bs, draw))


ctls = st.tuples(st.sampled_from(M.CTL_COMMANDS), text)
internals = st.dictionaries(text, st.one_of(finite, st.just(math.nan)), max_size=4)
opt = st.one_of(st.none(), finite)


verdicts = st.builds(M.Verdict, ids, finite, st.sets(st.sampled_from(M.DETECTORS)).map(
    lambda got: tuple(d for d in M.DETECTORS if d in got)), st.booleans())
detections = st.one_of(st.none(), st.builds(M.Detection, st.lists(verdicts, max_size=3).map(tuple),
                                            st.lists(ids, unique=True, max_size=3).map(tuple)))


@st.composite
def states(draw):
    return M.State(
        draw(ids), draw(natural), draw(finite), draw(finite), draw(finite), draw(finite),
        draw(st.sampled_from(M.STATE_SOURCES)), draw(text), draw(internals),
        draw(st.sampled_from(("vehicle", "ghost"))), draw(opt), draw(opt), draw(st.booleans()),
        draw(st.one_of(st.none(), st.dictionaries(text, st.lists(finite, max_size=3), max_size=3))), draw(opt),
        draw(st.one_of(st.none(), st.dictionaries(text, natural, max_size=3))), detection=draw(detections))


links = st.lists(st.fixed_dictionaries({
    "sender": text, "receiver": text,
    "stats": st.fixed_dictionaries({"sent": natural, "delivered": natural}, optional={"pdr": finite})}), max_size=3)
stats_args = st.tuples(links, st.dictionaries(text, natural, max_size=3), natural, st.booleans())
starts = st.tuples(finite, text)
events = st.builds(M.Event, st.sampled_from(M.EVENT_KINDS), finite, finite, text, text)


@st.composite
def deliveries(draw):
    bs = draw(st.lists(beacons(), max_size=4).map(
        lambda bs: [dataclasses.replace(b, gen_time_s=max(-1e6, min(1e6, b.gen_time_s))) for b in bs]))
    drawn = [draw(st.floats(0, 10)) for _ in bs]
    due = [b.gen_time_s + lat + draw(st.floats(0, 10)) for b, lat in zip(bs, drawn)]
    return M.Delivery(draw(text), tuple(bs), tuple(drawn), tuple(due), draw(st.sampled_from(M.DELIVERY_TIMINGS)),
                      _with_auth(tuple(bs), draw))


sensors = st.tuples(text, natural, readings)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | finite | text,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(text, kids, max_size=4), max_leaves=20)
summaries = st.tuples(text, st.dictionaries(text, json_values, max_size=4))


# name: (decode(payload), the type of what it returns, valid message strategy, encode(message),
#        the message decode(encode(message)) must equal)
def _stats_expected(a):
    links_, dropped, k, final = a
    return {"v": 1, "type": "stats", "k": k, "final": final, "links": links_, "dropped": dropped}


DECODERS = {
    "beacon": (lambda p: M.decode_beacon(p, SENDERS), Beacon, beacons(), M.encode_beacon, lambda m: m),
    "truth": (lambda p: M.decode_truth(p, SENDERS), M.Truth, truths, M.encode_truth, lambda m: m),
    "beacon_auth": (lambda p: M.decode_beacon_auth(p, SENDERS), tuple, st.tuples(beacons(), auths),
                    lambda a: M.encode_beacon(*a), lambda a: a),
    "rx": (lambda p: M.decode_rx(p, SENDERS), M.Rx, rxs(), M.encode_rx, lambda m: m),
    "ctl": (M.decode_ctl, tuple, ctls, lambda a: M.encode_ctl(*a), lambda a: a),
    "state": (lambda p: M.decode_state(p, SENDERS), M.State, states(), M.encode_state, lambda m: m),
    "stats": (M.decode_stats, dict, stats_args,
              lambda a: M.encode_stats(a[0], a[1], k=a[2], final=a[3]), _stats_expected),
    "start": (M.decode_start, tuple, starts, lambda a: M.encode_start(*a), lambda a: a),
    "event": (M.decode_event, M.Event, events, M.encode_event, lambda m: m),
    "delivery": (lambda p: M.decode_delivery(p, SENDERS), M.Delivery, deliveries(), M.encode_delivery, lambda m: m),
    "sensor": (M.decode_sensor, tuple, sensors, lambda a: M.encode_sensor(*a), lambda a: a),
    "summary": (M.decode_summary, dict, summaries, lambda a: M.encode_summary(*a), lambda a: a[1]),
}
KINDS = sorted(DECODERS)


def test_every_decoder_of_the_module_is_fuzzed():
    assert {n[len("decode_"):] for n in dir(M) if n.startswith("decode_")} == set(DECODERS)


# ------------------------------------------------------------------ what a decoded value may be
def _floats_of(x):
    if isinstance(x, SensorReading) and not x.detected:
        return  # NO_READING: its gap is inf by definition
    if isinstance(x, float):
        yield x
    elif dataclasses.is_dataclass(x):
        for f in dataclasses.fields(x):
            yield from _floats_of(getattr(x, f.name))
    elif isinstance(x, dict):
        for v in x.values():
            yield from _floats_of(v)
    elif isinstance(x, (list, tuple)):
        for v in x:
            yield from _floats_of(v)


def _beacons_of(x):
    if isinstance(x, Beacon):
        yield x
    elif isinstance(x, (M.Rx, M.Delivery)):
        yield from x.beacons


def check_decoded(kind: str, got) -> None:
    """None, or a value of the decoder's type, finite (but a state's 'not defined' internals, NaN),
    from an accepted sender."""
    decode, typ, *_ = DECODERS[kind]
    if got is None:
        return
    assert isinstance(got, typ), (kind, got)
    floats = _floats_of(dataclasses.replace(got, internals={}) if isinstance(got, M.State) else got)
    assert all(math.isfinite(x) for x in floats), got
    if isinstance(got, M.State):
        assert all(isinstance(v, float) for v in got.internals.values())
        assert got.vehicle in SENDERS and got.source in M.STATE_SOURCES and got.by in ("vehicle", "ghost")
    if isinstance(got, M.Truth):
        assert got.vehicle in SENDERS and got.k >= 0
    for b in _beacons_of(got):
        assert b.sender in SENDERS and isinstance(b.seq, int) and b.seq >= 0
    if kind == "ctl":
        assert got[0] in M.CTL_COMMANDS and isinstance(got[1], str)
    if kind in ("start", "sensor"):
        assert isinstance(got[1], (str, int)) and not isinstance(got[1], bool)


def decode_checked(kind: str, payload) -> object:
    got = DECODERS[kind][0](payload)  # an exception here fails the property: decoders never raise
    check_decoded(kind, got)
    return got


def same(a, b) -> bool:
    """Equality, a state's NaN internals ('not defined') equal to NaN."""
    if isinstance(a, M.State) and isinstance(b, M.State):
        nan_a = {k for k, v in a.internals.items() if math.isnan(v)}
        nan_b = {k for k, v in b.internals.items() if math.isnan(v)}
        return nan_a == nan_b and dataclasses.replace(
            a, internals={k: v for k, v in a.internals.items() if k not in nan_a}) == dataclasses.replace(
            b, internals={k: v for k, v in b.internals.items() if k not in nan_b})
    return a == b


# ------------------------------------------------------------------ round trip
@pytest.mark.parametrize("kind", KINDS)
def test_a_valid_message_round_trips_exactly(kind):
    decode, typ, strategy, encode, expected = DECODERS[kind]

    @fuzz(60)
    @given(strategy)
    def prop(m):
        got = decode_checked(kind, encode(m))
        assert got is not None and same(got, expected(m)), (m, got)
        assert same(decode_checked(kind, orjson.loads(encode(m))), got)  # parsed by the caller: the same

    prop()


# ------------------------------------------------------------------ random input
@fuzz(300)
@given(st.binary(max_size=300), st.sampled_from(KINDS))
@example(b"\xff\xfe{", "beacon")
@example(b'{"v": 1, "type": "beacon", "sender": "\xff"}', "beacon")
@example(b'{"v": true, "type": "ctl", "cmd": "stop"}', "ctl")
@example(b'{"v": 1.0, "type": "ctl", "cmd": "stop"}', "ctl")
def test_random_bytes_decode_to_none_or_a_valid_message(payload, kind):
    decode_checked(kind, payload)
    decode_checked(kind, bytearray(payload))
    decode_checked(kind, memoryview(payload))


@fuzz(300)
@given(json_values, st.sampled_from(KINDS))
def test_random_json_decodes_to_none_or_a_valid_message(value, kind):
    decode_checked(kind, json.dumps(value).encode())
    if isinstance(value, dict):  # with the right header: the fields are all that is left to check
        decode_checked(kind, json.dumps({**value, "v": 1, "type": _type_of(kind)}).encode())


@pytest.mark.parametrize("payload", [None, 7, "text", 1.5, [1, 2], object()])
def test_a_payload_that_is_not_bytes_is_refused(payload):
    for kind in KINDS:
        assert DECODERS[kind][0](payload) is None


def _type_of(kind: str) -> str:
    return orjson.loads(_valid_payload(kind))["type"]


# a valid payload of each kind, the seed of the mutations below
_SEEDS = {
    "beacon": M.encode_beacon(Beacon("cav1", 3, 0.3, -12.5, 19.75, -0.25, 5.0)),
    "beacon_auth": M.encode_beacon(Beacon("cav1", 3, 0.3, -12.5, 19.75, -0.25, 5.0), ("cav1", bytes(range(70)))),
    "truth": M.encode_truth(M.Truth("cav1", 3, -12.5, 19.75, -0.25)),
    "rx": M.encode_rx(M.Rx("cav2", 3, (Beacon("cav1", 3, 0.3, -12.5, 19.75, -0.25, 5.0),),
                           SensorReading(True, 14.5, 19.5))),
    "ctl": M.encode_ctl("stop", "end of run"),
    "state": M.encode_state(M.State("cav1", 3, 0.3, -12.5, 19.75, -0.25, "fused", "acc",
                                    {"a_iadm": 0.5, "s_star": math.nan}, lateness_s=0.001, busy_s=0.002,
                                    final=True, latency_errors={"lead": [0.0001, -0.0002]}, speed_next_mps=19.7,
                                    late_deliveries={"lead": 1}, sensor_missed=2)),
    "stats": M.encode_stats([{"sender": "lead", "receiver": "cav1", "stats": {"sent": 30, "delivered": 29}}],
                            {"tx_malformed": 2}, k=30, final=False),
    "start": M.encode_start(1.7e9, "lockstep"),
    "event": M.encode_event(M.Event("collision", 12.3, 1.7e9, "cav2", "gap -0.4 m")),
    "delivery": M.encode_delivery(M.Delivery("cav2", (Beacon("cav1", 3, 0.3, -12.5, 19.75, -0.25, 5.0),),
                                             (0.1,), (0.4,))),
    "sensor": M.encode_sensor("cav2", 3, SensorReading(True, 14.5, 19.5)),
    "summary": M.encode_summary("paper-platoon-1", {"platoon": {"collisions": 0, "min_gap_m": 4.5}}),
}


def _valid_payload(kind: str) -> bytes:
    return _SEEDS[kind]


def test_the_seeds_decode():
    for kind in KINDS:
        assert decode_checked(kind, _SEEDS[kind]) is not None, kind


# ------------------------------------------------------------------ mutated valid payloads
def _paths(x, here=()):
    """Every (path, value) inside a JSON value, the root included."""
    yield here, x
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, (*here, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, (*here, i))


def _get(x, path):
    for p in path:
        x = x[p]
    return x


HOSTILE = st.deferred(lambda: _HOSTILE).map(copy.deepcopy)  # a fresh copy: the mutations change it in place
_HOSTILE = st.one_of(
    json_values, st.sampled_from(BAD_CHUNKS),
    st.sampled_from([2**64, 2**200, -2**63 - 1, -1, -2**70, math.nan, math.inf, -math.inf, 1e308, -0.0, 5e-324,
                     True, False, None, "", "1.5", "NaN", [], {}, [[[[[]]]]], list(range(1000)),
                     {str(i): i for i in range(200)}, "x" * 10_000]))


@st.composite
def mutated(draw, kind_strategy=st.sampled_from(KINDS)):
    """(kind, payload): a valid payload of ``kind`` with 1..4 mutations, JSON level or text level."""
    kind = draw(kind_strategy)
    obj = orjson.loads(_SEEDS[kind])
    for _ in range(draw(st.integers(1, 4))):
        paths = list(_paths(obj))
        path, _value = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["delete", "retype", "wrap", "add", "bigger"]))
        if not path:  # the root
            obj = draw(HOSTILE) if op == "retype" else [obj] if op == "wrap" else obj
            continue
        parent, key = _get(obj, path[:-1]), path[-1]
        if op == "delete":
            del parent[key]
        elif op == "retype":
            parent[key] = draw(HOSTILE)
        elif op == "wrap":  # the same value, one level deeper
            parent[key] = draw(st.sampled_from([[parent[key]], {"x": parent[key]}, [[[[parent[key]]]]]]))
        elif op == "add" and isinstance(parent, dict):
            parent[draw(st.one_of(text, st.sampled_from(BAD_CHUNKS)))] = draw(HOSTILE)
        elif op == "bigger" and isinstance(parent[key], list) and parent[key]:
            parent[key] = parent[key] * draw(st.integers(2, 50))
    data = json.dumps(obj, allow_nan=True, ensure_ascii=draw(st.booleans())).encode("utf-8", "surrogatepass")
    for _ in range(draw(st.integers(0, 2))):
        data = draw(text_mutation(data))
    return kind, data


@st.composite
def text_mutation(draw, data: bytes):
    """One change to the bytes: NaN/Infinity/huge numbers, invalid UTF-8, a duplicate key, truncation,
    deep nesting."""
    op = draw(st.sampled_from(["number", "utf8", "duplicate", "truncate", "nest", "splice"]))
    if op == "number" and any(c in data for c in b"0123456789"):
        at = draw(st.sampled_from([i for i, c in enumerate(data) if chr(c).isdigit()]))
        end = at
        while end < len(data) and chr(data[end]) in "0123456789.eE+-":
            end += 1
        word = draw(st.sampled_from([b"NaN", b"Infinity", b"-Infinity", b"1e400", b"-1e400", b"9" * 400,
                                     b"123456789012345678901234567890", b"0x10", b"01", b"1.", b".5", b"+1"]))
        return data[:at] + word + data[end:]
    if op == "utf8":
        at = draw(st.integers(0, len(data)))
        return data[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x00", b"\xc0\xaf"])) + data[at:]
    if op == "duplicate" and data.startswith(b"{") and data.endswith(b"}") and len(data) > 2:
        key = draw(st.sampled_from(["v", "type", "sender", "vehicle", "k", "seq", "beacons", "cmd", "final"]))
        dup = json.dumps({key: draw(HOSTILE)}, allow_nan=True)[1:-1].encode()
        return data[:-1] + b"," + dup + b"}" if draw(st.booleans()) else b"{" + dup + b"," + data[1:]
    if op == "truncate":
        return data[:draw(st.integers(0, max(0, len(data) - 1)))]
    if op == "nest":
        n = draw(st.sampled_from([10, 1000, 100_000]))
        return b"[" * n + data + b"]" * n
    at = draw(st.integers(0, len(data)))
    return data[:at] + draw(st.binary(max_size=8)) + data[at:]


@fuzz(1000)
@given(mutated())
def test_mutated_valid_payloads_decode_to_none_or_a_valid_message(case):
    kind, payload = case
    got = decode_checked(kind, payload)
    for other in KINDS:  # on the wrong key too: whatever arrives on a key is decoded as that key's type
        decode_checked(other, payload)
    try:  # the object orjson parsed (the recorder's, parsed once) decodes as its bytes do
        parsed = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return
    if isinstance(parsed, dict):
        assert same(decode_checked(kind, parsed), got), (kind, payload)


@fuzz(400)
@given(st.sampled_from(["beacon", "rx", "delivery"]), st.sampled_from(BAD_CHUNKS + ("cav3", "CAV1", "cav1 ")))
def test_a_sender_not_accepted_is_refused(kind, sender):
    obj = orjson.loads(_SEEDS[kind])
    target = obj if kind == "beacon" else obj["beacons"][0]
    target["sender"] = sender
    assert DECODERS[kind][0](json.dumps(obj).encode()) is None


REQUIRED = {  # fields without which the message is refused
    "beacon": ["v", "type", "sender", "seq", "gen_time_s", "position_m", "speed_mps", "accel_mps2", "length_m"],
    # a signed beacon without its signer is refused; without its signature it is kept with an empty
    # one (refused as badly signed by the verifier, testbed/bus/pki.py), unsigned with neither
    "beacon_auth": ["v", "type", "sender", "seq", "gen_time_s", "position_m", "speed_mps", "accel_mps2", "length_m",
                    "signer"],
    "truth": ["v", "type", "vehicle", "k", "position_m", "speed_mps", "accel_mps2"],
    "rx": ["v", "type", "receiver", "k", "beacons", "sensor"],
    "ctl": ["v", "type", "cmd"],
    "state": ["v", "type", "vehicle", "k", "t_s", "position_m", "speed_mps", "accel_mps2", "source", "bound",
              "internals", "by"],
    "stats": ["v", "type", "k", "final", "links", "dropped"],
    "start": ["v", "type", "t0_unix_s", "mode"],
    "event": ["v", "type", "kind", "t_s", "wall_unix_s", "subject", "detail"],
    "delivery": ["v", "type", "receiver", "timing", "beacons", "drawn_latency_s", "due_s"],
    "sensor": ["v", "type", "vehicle", "k", "sensor"],
    "summary": ["v", "type", "run_id", "metrics"],
}


@pytest.mark.parametrize("kind", KINDS)
def test_a_required_field_removed_or_retyped_is_refused(kind):
    seed = orjson.loads(_SEEDS[kind])
    assert set(REQUIRED[kind]) <= set(seed)
    for key in REQUIRED[kind]:
        obj = dict(seed)
        del obj[key]
        assert DECODERS[kind][0](orjson.dumps(obj)) is None, (kind, "without", key)
        wrong = [None, [seed[key]]] + ([] if isinstance(seed[key], dict) else [{"x": seed[key]}])
        wrong += ["1.5", True] if isinstance(seed[key], (int, float)) and not isinstance(seed[key], bool) else [7]
        wrong += [-1] if isinstance(seed[key], int) and not isinstance(seed[key], bool) else []
        for value in wrong:
            if key == "final" and value is True:
                continue
            obj[key] = value
            assert DECODERS[kind][0](json.dumps(obj).encode()) is None, (kind, key, value)


@pytest.mark.parametrize("word", ["NaN", "Infinity", "-Infinity", "1e400"])
@pytest.mark.parametrize("kind", ["beacon", "truth", "state", "start", "event", "delivery", "rx", "sensor"])
def test_nan_and_infinity_text_is_refused_wherever_a_number_is(kind, word):
    seed = orjson.loads(_SEEDS[kind])
    numbers = [p for p, v in _paths(seed) if isinstance(v, float) and p]
    assert numbers
    for path in numbers:
        obj = orjson.loads(_SEEDS[kind])
        _get(obj, path[:-1])[path[-1]] = "@@"
        payload = json.dumps(obj).replace('"@@"', word).encode()
        assert DECODERS[kind][0](payload) is None, (kind, path, word)


def test_duplicate_keys_the_last_wins_as_in_json_objects_everywhere():
    # orjson (like json.loads) keeps the last of duplicate keys: a payload is read one way only
    good = _SEEDS["ctl"][:-1] + b',"cmd":"abort"}'
    assert M.decode_ctl(good) == ("abort", "end of run")
    assert M.decode_ctl(_SEEDS["ctl"][:-1] + b',"cmd":"reboot"}') is None
    assert M.decode_beacon(_SEEDS["beacon"][:-1] + b',"sender":"a/b"}', SENDERS) is None


# ------------------------------------------------------------------ big payloads: bounded work
def _calls(fn, *args) -> tuple[object, int]:
    """``fn(*args)`` and the number of Python and C function calls it made (the work, not the time)."""
    n = 0

    def count(frame, event, arg):
        nonlocal n
        if event in ("call", "c_call"):
            n += 1

    old = sys.getprofile()
    sys.setprofile(count)
    try:
        out = fn(*args)
    finally:
        sys.setprofile(old)
    return out, n


MB = 2**20
_B = _SEEDS["beacon"]
_beacon_obj = orjson.loads(_B)
BIG = {  # (kind, about 1 MB of payload, decoded?, elements in it)
    "rx with 8000 beacons": ("rx", orjson.dumps({**orjson.loads(_SEEDS["rx"]), "beacons": [_beacon_obj] * 8000}),
                             True, 8000),
    "delivery with 8000 beacons": ("delivery", orjson.dumps({
        **orjson.loads(_SEEDS["delivery"]), "beacons": [_beacon_obj] * 8000, "drawn_latency_s": [0.1] * 8000,
        "due_s": [0.4] * 8000}), True, 8000),
    "state with 40000 internals": ("state", orjson.dumps({
        **orjson.loads(_SEEDS["state"]), "internals": {f"x{i}": i * 0.5 for i in range(40000)}}), True, 40000),
    "state with 100000 latency errors": ("state", orjson.dumps({
        **orjson.loads(_SEEDS["state"]), "latency_errors": {"lead": [0.001] * 100_000}}), True, 100_000),
    "stats with 20000 links": ("stats", orjson.dumps({**orjson.loads(_SEEDS["stats"]), "links": [
        {"sender": "lead", "receiver": "cav1", "stats": {"sent": 1, "delivered": 1}}] * 20000}), True, 20000),
    "a 1 MB reason": ("ctl", M.encode_ctl("stop", "x" * MB), True, 1),
    "a 1 MB sender": ("beacon", _B.replace(b'"cav1"', b'"' + b"c" * MB + b'"'), False, 1),
    "1 MB of [": ("rx", b"[" * MB, False, 1),
    "1 MB of nested objects": ("state", b'{"a":' * (MB // 5) + b"1" + b"}" * (MB // 5), False, 1),
    "a 1 MB number": ("truth", _SEEDS["truth"].replace(b'"k":3', b'"k":' + b"9" * MB), False, 1),
    "8000 rx beacons, the last bad": ("rx", orjson.dumps({**orjson.loads(_SEEDS["rx"]), "beacons": [
        _beacon_obj] * 7999 + [{**_beacon_obj, "sender": "a/b"}]}), False, 8000),
    "100000 duplicate keys": ("beacon", _B[:-1] + b',"seq":1' * 100_000 + b"}", True, 1),
}


@pytest.mark.parametrize("name", list(BIG))
def test_a_1mb_payload_is_decoded_or_refused_with_linear_work(name):
    kind, payload, decoded, elements = BIG[name]
    assert len(payload) >= 0.5 * MB
    got, calls = _calls(DECODERS[kind][0], payload)
    assert (got is not None) == decoded, name
    check_decoded(kind, got)
    # the Python work: a few dozen calls per element (a beacon's fields), none per byte
    assert calls <= 60 * elements + 200, (name, calls)


# ------------------------------------------------------------------ the recorder's decoder
RECORDER_KEYS = ["truth/cav1", "tx/cav1", "rx/cav2", "sensor/cav2", "state/cav1", "channel/stats", "events",
                 "summary", "start", "ctl"]
_KIND_OF_KEY = {"truth": "truth", "tx": "beacon", "rx": "rx", "sensor": "sensor", "state": "state",
                "channel": "stats", "events": "event", "summary": "summary", "start": "start", "ctl": "ctl"}


@pytest.fixture(scope="module")
def recording_factory():
    from testbed.config.scenario import load_scenario
    from testbed.record.recording import Recording

    s = load_scenario("paper-platoon", ["duration_s=2"])
    root = Path(tempfile.mkdtemp(prefix="fuzz-recorder-"))
    made = []

    def make():
        rec = Recording(s, root / str(len(made)), "fuzz-1", "lockstep")
        made.append(rec)
        return rec

    yield make
    for rec in made:
        try:
            rec.close()
        except Exception:  # noqa: BLE001 - a recording broken by the payload under test
            pass
    shutil.rmtree(root, ignore_errors=True)


def recorder_takes(make, key: str, payload: bytes) -> None:
    """``Recording.bus`` of ``payload`` on ``key``: it must not raise (a malformed payload is counted
    in ``dropped``), and the recording must still close."""
    rec = make()
    kind, _, who = key.partition("/")
    rec.bus(kind, who, payload)
    rec.close()


# What the fuzz found: a payload the channel/vehicles refuse, but that makes the recorder raise
# (OverflowError, struct.error, KeyError, TypeError): a recorder that dies on it ends the run's recording.
RECORDER_CRASHES = {
    "state t_s 1e300 (ns overflows)": ("state/cav1",
                                       b'{"v":1,"type":"state","vehicle":"cav1","k":0,"t_s":1e300}'),
    "state t_s 1e11 (past uint64 ns)": ("state/cav1",
                                        b'{"v":1,"type":"state","vehicle":"cav1","k":0,"t_s":1e11}'),
    "truth k -1 (negative sequence)": ("truth/cav1", b'{"v":1,"type":"truth","vehicle":"cav1","k":-1}'),
    "truth k 2**32 (sequence past uint32)": ("truth/cav1",
                                             b'{"v":1,"type":"truth","vehicle":"cav1","k":4294967296}'),
    "state without source (KeyError in the deriver)": (
        "state/cav1", b'{"v":1,"type":"state","vehicle":"cav1","k":0,"t_s":1.0,"position_m":"x"}'),
    "state k a string": ("state/cav1", b'{"v":1,"type":"state","vehicle":"cav1","k":"a","t_s":1.0}'),
    "event kind a list (unhashable)": ("events", b'{"v":1,"type":"event","t_s":1,"kind":[]}'),
}


def test_the_recorder_takes_the_seeds(recording_factory):
    for key in RECORDER_KEYS:
        recorder_takes(recording_factory, key, _SEEDS[_KIND_OF_KEY[key.split("/")[0]]])


@pytest.mark.parametrize("name", list(RECORDER_CRASHES))
def test_recorder_survives_what_the_fuzz_found(recording_factory, name):
    key, payload = RECORDER_CRASHES[name]
    assert M.decode_state(payload, SENDERS) is None and M.decode_truth(payload, SENDERS) is None
    recorder_takes(recording_factory, key, payload)


@fuzz(300)
@given(mutated(), st.sampled_from(RECORDER_KEYS))
@example(("state", RECORDER_CRASHES["state t_s 1e300 (ns overflows)"][1]), "state/cav1")
def test_recorder_survives_mutated_payloads(recording_factory, case, key):
    recorder_takes(recording_factory, key, case[1])


@pytest.mark.parametrize("t0", [math.nan, math.inf, -math.inf])
def test_a_start_with_a_non_finite_clock_is_refused_at_encoding(t0):
    # orjson would write it as null, which every decoder refuses: the coordinator fails at the
    # source instead of the vehicles dropping its start
    with pytest.raises(ValueError, match="non-finite"):
        M.encode_start(t0, "realtime")


# ------------------------------------------------------------------ lockstep's step message
# ``messages.split_step`` is no decoder (its parts are decoded later, each by its kind's): fuzzed
# here on its own: it never raises, and what it returns is only ever parts its receivers decode
# with the decoder of the key each would have come on (the checks of ``decode_checked``).
_SEEDS["step"] = M.encode_step("cav1", [_SEEDS["state"], _SEEDS["truth"], _SEEDS["beacon_auth"], _SEEDS["beacon"]])
_STEP_DECODER = {"state": "state", "truth": "truth", "tx": "beacon_auth"}


def split_checked(payload, vehicle: str = "cav1"):
    parts = M.split_step(payload, vehicle)  # an exception here fails the property
    if parts is not None:
        assert [k for k, _ in parts].count("state") <= 1 and [k for k, _ in parts].count("truth") <= 1
        for kind, obj in parts:
            assert isinstance(obj, dict) and kind in _STEP_DECODER, (kind, obj)
            decode_checked(_STEP_DECODER[kind], obj)
    return parts


def test_the_step_seed_splits_into_its_parts_exactly():
    parts = split_checked(_SEEDS["step"])
    assert [k for k, _ in parts] == ["state", "truth", "tx", "tx"]
    assert [orjson.dumps(obj) for _, obj in parts] == [
        _SEEDS["state"], _SEEDS["truth"], _SEEDS["beacon_auth"], _SEEDS["beacon"]]
    assert M.split_step(_SEEDS["step"], "cav2") is None  # on another vehicle's key


@fuzz(1000)
@given(st.one_of(mutated(st.just("step")), mutated().map(lambda case: ("wrapped", M.encode_step("cav1", [case[1]])))))
def test_mutated_step_messages_split_to_none_or_parts_that_decode_safely(case):
    split_checked(case[1])


@fuzz(300)
@given(st.binary(max_size=200) | json_values.map(lambda v: json.dumps(v, allow_nan=True).encode()))
def test_random_bytes_and_json_never_split(payload):
    assert split_checked(payload) is None


@fuzz(300)
@given(mutated(st.just("step")))
def test_recorder_survives_mutated_step_messages(recording_factory, case):
    recorder_takes(recording_factory, "step/cav1", case[1])


@fuzz(200)
@given(rxs())
def test_an_rx_of_beacon_objects_built_once_is_the_same_bytes(m):
    # the lockstep channel builds each delivered beacon's object once for all its receivers
    wire = [M.beacon_wire(b, m.auth[i] if m.auth else None) for i, b in enumerate(m.beacons)]
    assert M.encode_rx_wire(m.receiver, m.k, wire, m.reading) == M.encode_rx(m)


# ------------------------------------------------------------------ the decoders' fast paths
# ``_beacon_from`` and ``_floats`` take what orjson makes of a well-formed payload (exact types,
# finite floats) in one pass and leave everything else to their general checks: the fast path must
# decide every input as the general checks do. A dict subclass is not ``dict``, so it takes the
# general path of ``_beacon_from``; ``_floats`` is checked against the general loop written out.
class _NotPlain(dict):
    """Not exactly ``dict``: ``_beacon_from`` takes its general checks."""


BEACON_FIELDS = ("sender", "seq", "gen_time_s", "position_m", "speed_mps", "accel_mps2", "length_m")
any_field = st.one_of(st.floats(), st.integers(-2**70, 2**70), st.booleans(), st.none(), text,
                      st.sampled_from(IDS + ("ghost",)), st.lists(finite, max_size=2))


def _outcome(f, *args):
    try:
        return f(*args)
    except M._Bad as exc:
        return ("bad", type(exc))


@fuzz(600)
@given(beacons(st.sampled_from(IDS + ("ghost",))),
       st.dictionaries(st.sampled_from(BEACON_FIELDS), st.one_of(st.just(None), any_field), max_size=3))
@example(Beacon("lead", 1, 0.5, 1.0, 2.0, 0.0, 4.5), {"seq": True})
@example(Beacon("lead", 1, 0.5, 1.0, 2.0, 0.0, 4.5), {"seq": -1})
@example(Beacon("lead", 1, 0.5, 1.0, 2.0, 0.0, 4.5), {"speed_mps": math.inf})
@example(Beacon("lead", 1, 0.5, 1.0, 2.0, 0.0, 4.5), {"accel_mps2": math.nan})
@example(Beacon("lead", 1, 0.5, 1.0, 2.0, 0.0, 4.5), {"length_m": 4})
@example(Beacon("lead", 1, 0.5, 1.0, 2.0, 0.0, 4.5), {"seq": 2.0})
def test_the_beacon_fast_path_decides_as_the_general_checks(b, changes):
    obj = json.loads(M.encode_beacon(b))  # (a float written as 4.0 reads back a float)
    for key, value in changes.items():
        if value is None:
            obj.pop(key, None)
        else:
            obj[key] = value
    fast, general = _outcome(M._beacon_from, obj, SENDERS), _outcome(M._beacon_from, _NotPlain(obj), SENDERS)
    assert fast == general
    if isinstance(fast, Beacon):
        assert all(type(getattr(fast, f)) is float for f in BEACON_FIELDS[2:]) and type(fast.seq) is int


def _floats_general(xs):
    out = []
    for x in xs:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise M._Bad("xs")
        out.append(float(x))
    return tuple(out)


@fuzz(400)
@given(st.lists(st.one_of(st.floats(), st.integers(-2**70, 2**70), st.booleans(), st.none(), text), max_size=5))
@example([1.0, math.inf])
@example([0.5, -0.0, math.nan])
@example([1.0, 2])
@example([1.0, True])
def test_the_floats_fast_path_decides_as_the_general_checks(xs):
    got = _outcome(M._floats, {"xs": xs}, "xs", len(xs))
    want = _outcome(_floats_general, xs)
    assert got == want
    if isinstance(got, tuple) and got and got[0] != "bad":
        assert all(type(x) is float for x in got)
