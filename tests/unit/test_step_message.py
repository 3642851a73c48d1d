"""Lockstep's ``step/<id>`` message (testbed/bus/messages.py ``encode_step``/``split_step``): a
vehicle's state of tick k and truth and beacons of k + 1 in one publication. Its receivers split it
and take each part as the message it would have been on its own key: the channel and coordinator
through ``busio.step_feeder`` / their own callback, the recorder in ``Recording.bus``, which records
the parts with the bytes they would have had on their own keys."""

from __future__ import annotations

import math
from types import SimpleNamespace

import orjson

from fakebus import FakeBus
from testbed.bus.messages import (State, Truth, encode_beacon, encode_state, encode_step, encode_truth,
                                  split_step)
from testbed.config.scenario import load_scenario
from testbed.procs import Inbox
from testbed.procs.busio import Item, step_feeder
from testbed.procs.channel import Lockstep as ChannelLockstep
from testbed.record.mcap_io import read_mcap
from testbed.record.recording import Recording
from vehicles.perception import Beacon

STATE = encode_state(State("cav1", 4, 0.4, -12.5, 19.75, -0.25, "fused", "acc", {"a_iadm": 0.5, "s_star": math.nan},
                           speed_next_mps=19.7))
TRUTH = encode_truth(Truth("cav1", 5, -10.5, 19.7, -0.5))
BEACON = encode_beacon(Beacon("cav1", 5, 0.5, -10.5, 19.7, -0.5, 5.0))


def _sample(key: str, payload: bytes):
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))


def test_a_step_message_is_one_json_object_of_its_parts_unchanged():
    payload = encode_step("cav1", [STATE, TRUTH, BEACON])
    obj = orjson.loads(payload)
    assert (obj["v"], obj["type"], obj["vehicle"]) == (1, "step", "cav1")
    assert [orjson.dumps(p) for p in obj["parts"]] == [STATE, TRUTH, BEACON]
    assert split_step(payload, "cav1") == [("state", orjson.loads(STATE)), ("truth", orjson.loads(TRUTH)),
                                           ("tx", orjson.loads(BEACON))]
    assert split_step(encode_step("cav1", []), "cav1") == []  # (a vehicle sends at least its state or truth)


def test_what_is_not_a_step_message_of_its_key_does_not_split():
    ok = orjson.loads(encode_step("cav1", [STATE, TRUTH]))
    bad = [b"\xff", b"[]", orjson.dumps({**ok, "v": 2}), orjson.dumps({**ok, "type": "state"}),
           orjson.dumps({**ok, "vehicle": "cav2"}), orjson.dumps({**ok, "parts": {"a": 1}}),
           orjson.dumps({**ok, "parts": [1]}), orjson.dumps({**ok, "parts": [{"type": ["state"]}]}),
           orjson.dumps({**ok, "parts": [{"type": "rx"}]}), encode_step("cav1", [STATE, STATE]),
           encode_step("cav1", [TRUTH, TRUTH])]
    assert [split_step(p, "cav1") for p in bad] == [None] * len(bad)


def test_the_feeder_puts_each_part_as_its_own_item_and_a_bad_message_as_one_step_item():
    inbox = Inbox(max_wall_s=10)
    feed = step_feeder(inbox)
    feed(_sample("v2x/r1/step/cav1", encode_step("cav1", [STATE, TRUTH, BEACON])))
    feed(_sample("v2x/r1/step/cav2", encode_step("cav1", [STATE])))  # on another vehicle's key
    items = [inbox.q.take(0.0) for _ in range(4)]
    assert [(i.kind, i.key) for i in items] == [("state", "cav1"), ("truth", "cav1"), ("tx", "cav1"), ("step", "cav2")]
    assert items[0].payload == orjson.loads(STATE) and isinstance(items[3].payload, bytes)
    only = Inbox(max_wall_s=10)
    step_feeder(only, ("state",))(_sample("v2x/r1/step/cav1", encode_step("cav1", [STATE, TRUTH, BEACON])))
    assert [only.q.take(0.0).kind] == ["state"] and only.q.qsize() == 0


def test_the_channel_takes_the_parts_as_truth_and_beacon_and_counts_a_bad_step():
    s = load_scenario("paper-platoon", ["duration_s=1"])
    ch = ChannelLockstep(s)
    bus = FakeBus()
    truth = encode_truth(Truth("cav1", 0, -10.5, 19.7, 0.0))
    beacon = encode_beacon(Beacon("cav1", 0, 0.0, -10.5, 19.7, 0.0, 5.0))
    for kind, obj in split_step(encode_step("cav1", [truth, beacon]), "cav1"):
        ch.take(bus, Item(kind, "cav1", obj, 0.0), 0)
    ch.take(bus, Item("step", "cav1", b"\x00", 0.0), 0)
    assert ch.truths[0]["cav1"].position_m == -10.5 and ch.beacons[0]["cav1"][0][0].seq == 0
    assert dict(ch.dropped) == {"step_malformed": 1}
    # a part naming another vehicle than its key is dropped as that key's message would be
    for kind, obj in split_step(encode_step("cav2", [truth, beacon]), "cav2"):
        ch.take(bus, Item(kind, "cav2", obj, 0.0), 0)
    assert ch.dropped["truth_malformed"] == 1 and ch.dropped["tx_malformed"] == 1 and "cav2" not in ch.truths[0]


def test_the_recorder_records_a_step_as_its_parts_on_their_own_keys(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=1"])

    def record(out, messages):
        rec = Recording(s, out, "r", "lockstep")
        for kind, payload in messages:
            rec.bus(kind, "cav1", payload)
        rec.close()
        return [(r.topic, r.t_ns, r.data, r.sequence) for r in read_mcap(out / "run.mcap").records
                if r.topic != "/run/scenario"], dict(rec.dropped)

    apart, dropped_apart = record(tmp_path / "apart", [("state", STATE), ("truth", TRUTH), ("tx", BEACON)])
    stepped, dropped = record(tmp_path / "step", [("step", encode_step("cav1", [STATE, TRUTH, BEACON])),
                                                  ("step", b"\x00"), ("step", encode_step("cav2", [TRUTH]))])
    assert stepped == apart and any(t == "/truth/cav1" for t, *_ in apart)
    assert dropped_apart == {} and dropped == {"step_malformed": 2}


def test_a_part_nested_deeper_than_orjson_writes_is_counted_not_raised(tmp_path):
    # orjson reads 1024 levels and writes ~254: the recorder writes each part again
    s = load_scenario("paper-platoon", ["duration_s=1"])
    deep = b'{"v":1,"type":"truth","vehicle":"cav1","k":' + b"[" * 300 + b"]" * 300 + b"}"
    payload = b'{"v":1,"type":"step","vehicle":"cav1","parts":[' + deep + b"," + BEACON + b"]}"
    rec = Recording(s, tmp_path, "r", "lockstep")
    rec.bus("step", "cav1", payload)
    rec.close()
    assert dict(rec.dropped) == {"truth_malformed": 1}
    assert [r.topic for r in read_mcap(tmp_path / "run.mcap").records if r.topic.startswith("/tx/")] == ["/tx/cav1"]


def test_a_key_names_its_kind_and_sender():
    # (the launcher tells a step message from a truth by it; the recorder sorts what it records by it)
    from testbed.bus import keys

    assert keys.kind_and_name(keys.step("run-1", "cav2")) == ("step", "cav2")
    assert keys.kind_and_name(keys.truth("run-1", "lead")) == ("truth", "lead")
    assert keys.kind_and_name(keys.stats("run-1")) == ("channel", "stats")
    assert keys.kind_and_name(keys.ctl("run-1")) == ("ctl", "")
    assert keys.kind_and_name("v2x") == ("", "")
