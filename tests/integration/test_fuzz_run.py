"""A real run fed malformed payloads on every key its processes subscribe to (issue #17, item 5).

A short lockstep paper-platoon run on an open bus (``insecure=True``: on the default, authenticated
bus the router refuses an outsider before any payload reaches a process, tests/integration/
test_bus_security.py). Once every process is up (``on_ready``, before tick 0) an outside Zenoh
session on 127.0.0.1 puts a few hundred seeded-random malformed payloads (the project's own
encoders' payloads, then mutated: truncated, invalid UTF-8, NaN/Infinity, fields removed or
retyped, huge integers, deep nesting, big lists, ids that are no key chunk, another message's type,
duplicate keys) on every key: each vehicle's ``tx``, ``rx``, ``truth``, ``sensor``, ``state`` and
``step`` (lockstep's state, truth and beacons in one: there only payloads that do not split, each
counted as ``step_malformed`` by the channel, the coordinator and the recorder), and ``start``, ``ctl``, ``channel/stats``, ``events`` and ``summary``; a thread goes on putting more
during the run. Only payloads that the key's decoder refuses are sent (a decodable one would be a
forgery, not bad input). The recorder used to raise on some payloads the decoders refuse (and the
run failed: "the run did not go as declared: recorder: exited with status 1");
``test_recorder_crashing_payloads_*`` below (``-m faults``) sends four of them.

The run exits 0, every process exits 0, each process counts every malformed payload it got
before tick 0 (exactly) and those of the thread (at most), and the trajectories and metrics equal
the in-process run's.
"""

from __future__ import annotations

import json
import random
import re
import threading
from pathlib import Path

import pytest
import zenoh
from test_bus_security import same_run

from testbed.bus import keys
from testbed.bus.messages import (Beacon, Event, Rx, State, Truth, decode_beacon, decode_ctl, decode_delivery,
                                  decode_event, decode_rx, decode_sensor, decode_start, decode_state, decode_stats,
                                  decode_summary, decode_truth, encode_beacon, encode_ctl, encode_event, encode_rx,
                                  encode_sensor, encode_start, encode_state, encode_stats, encode_step,
                                  encode_summary, encode_truth, split_step)
from testbed.bus.zenoh_conf import client_config
from testbed.common.metrics import compute_metrics
from testbed.common.rundir import write_run
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess
from testbed.engines.lockstep import run_multiprocess
from testbed.record.recording import Recording
from vehicles.perception import SensorReading

SCENARIO, DURATION_S, SEED = "paper-platoon", 3.0, 17
PER_KEY = 8  # payloads per key before tick 0 (35 keys: 280), and as many again during the run
RUN_TIMEOUT_S = 180.0
BAD_CHUNKS = ["a/b", "*", "**", "$x", "cav 1", "", "cav1/", "?"]
PER_VEHICLE = ("tx", "rx", "truth", "sensor", "state", "step")
GLOBAL = ("start", "ctl", "stats", "events", "summary")


def scenario():
    return load_scenario(SCENARIO, [f"duration_s={DURATION_S}"])


# ------------------------------------------------------------------ the payloads
def seeds(kind: str, vid: str) -> bytes:
    """A valid payload of the message a key of ``kind`` carries (for vehicle ``vid``)."""
    if kind == "step":  # a lockstep vehicle's state, truth and beacon in one
        return encode_step(vid, [seeds("state", vid), seeds("truth", vid), seeds("tx", vid)])
    b = Beacon(vid, 3, 0.3, 10.0, 15.0, 0.0, 5.0)
    return {
        "tx": encode_beacon(b),
        "rx": encode_rx(Rx(vid, 3, (b,), SensorReading(True, 20.0, 15.0))),
        "truth": encode_truth(Truth(vid, 3, 10.0, 15.0, 0.0)),
        "sensor": encode_sensor(vid, 3, SensorReading(True, 20.0, 15.0)),
        "state": encode_state(State(vid, 3, 0.3, 10.0, 15.0, 0.0, "fused", "acc", {"a": 0.5})),
        "start": encode_start(1.7e9, "lockstep"),
        "ctl": encode_ctl("stop", "fuzz"),
        "stats": encode_stats([{"sender": "lead", "receiver": vid, "stats": {"sent": 3, "delivered": 3}}], {},
                              k=3, final=True),
        "events": encode_event(Event("collision", 0.3, 1.7e9, vid, "fuzz")),
        "summary": encode_summary("fuzz", {"platoon": {}}),
    }[kind]


def decoders(vids) -> dict:
    """What each key's subscribers decode it with (any one accepting it: not malformed)."""
    ids = frozenset(vids)
    return {
        "tx": [lambda p: decode_beacon(p, ids)], "rx": [lambda p: decode_rx(p, ids), lambda p: decode_delivery(p, ids)],
        "truth": [lambda p: decode_truth(p, ids)], "sensor": [decode_sensor], "state": [lambda p: decode_state(p, ids)],
        "start": [decode_start], "ctl": [decode_ctl], "stats": [decode_stats], "events": [decode_event],
        "summary": [decode_summary],
        # a step that splits on some vehicle's key carries parts its receivers would take: not sent
        "step": [lambda p: next((parts for v in ids if (parts := split_step(p, v)) is not None), None)],
    }


def mutate(rng: random.Random, payload: bytes, kind: str, vid: str) -> bytes:
    op = rng.randrange(13)
    if op == 0:
        return rng.randbytes(rng.randrange(64))
    if op == 1:
        return payload[:rng.randrange(len(payload))]
    if op == 2:
        at = rng.randrange(len(payload) + 1)
        return payload[:at] + rng.choice([b"\xff", b"\xc3", b"\xed\xa0\x80"]) + payload[at:]
    if op == 3:
        return re.sub(rb"(?<=:)-?\d+(\.\d+)?(e-?\d+)?", rng.choice([b"NaN", b"Infinity", b"-Infinity", b"1e400"]),
                      payload, count=rng.randrange(1, 4))
    if op == 12:  # deep nesting
        n = rng.choice([100, 5000])
        return b"[" * n + payload + b"]" * n
    obj = json.loads(payload)
    if op == 4:
        del obj[rng.choice(sorted(obj))]
    elif op == 5:
        obj[rng.choice(sorted(obj))] = rng.choice(["x", [], {}, None, True, -1, 2**70, 1e308, [[[[]]]], *BAD_CHUNKS])
    elif op == 6:
        obj["v"] = rng.choice([2, 0, True, "1", 1.5, None])
    elif op == 7:
        obj["type"] = rng.choice(["beacon", "rx", "truth", "state", "ctl", "stats", "", None, 1])
    elif op == 8:
        for field in ("sender", "vehicle", "receiver"):
            if field in obj:
                obj[field] = rng.choice(BAD_CHUNKS + ["cav9", "CAV1"])
        for b in obj.get("beacons", []):
            b["sender"] = rng.choice(BAD_CHUNKS)
    elif op == 9 and isinstance(obj.get("beacons"), list):  # a big list, one item bad
        obj["beacons"] = obj["beacons"] * 300 + [{"sender": "a/b"}]
    elif op == 10:  # another message's valid payload
        return seeds(rng.choice([k for k in PER_VEHICLE + GLOBAL if k != kind]), vid)
    elif op == 11:  # a duplicate key, the last one bad
        return payload[:-1] + b',"' + rng.choice(sorted(obj)).encode() + b'":"a/b"}'
    return json.dumps(obj).encode()


class _RecorderCheck:
    """A recording of our own: which payloads the recorder survives, and which it counts as dropped."""

    def __init__(self, s, root: Path) -> None:
        self.s, self.root, self.n, self.rec = s, root, 0, None

    def takes(self, kind: str, who: str, payload: bytes) -> tuple[bool, bool]:
        """(survives, counts it in ``dropped``)."""
        if self.rec is None:
            self.n += 1
            self.rec = Recording(self.s, self.root / str(self.n), "fuzz-1", "lockstep")
        dropped = sum(self.rec.dropped.values())
        try:
            self.rec.bus(kind, who, payload)
        except Exception:  # noqa: BLE001 - what the recorder does not survive (a new recording next)
            self.rec = None
            return False, False
        return True, sum(self.rec.dropped.values()) == dropped + 1


def bus_kind(kind: str) -> str:
    return "channel" if kind == "stats" else kind


def key_of(run_id: str, kind: str, vid: str) -> str:
    if kind in PER_VEHICLE:
        return getattr(keys, kind)(run_id, vid)
    return {"start": keys.start, "ctl": keys.ctl, "stats": keys.stats, "events": keys.events,
            "summary": keys.summary}[kind](run_id)


def malformed(rng, vids, check: _RecorderCheck, n: int) -> list[tuple]:
    """(kind, vid, payload, recorder counts it) for ``n`` payloads per key, each refused by its
    key's decoders, and survived by the recorder."""
    dec = decoders(vids)
    out = []
    for kind in PER_VEHICLE + GLOBAL:
        for vid in vids if kind in PER_VEHICLE else [vids[1]]:
            got, tries = 0, 0
            while got < n and tries < 5000:
                tries += 1
                p = mutate(rng, seeds(kind, vid), kind, vid)
                if any(d(p) is not None for d in dec[kind]):
                    continue
                survives, counted = check.takes(bus_kind(kind), vid if kind in PER_VEHICLE else "stats"
                                                if kind == "stats" else "", p)
                if survives:
                    out.append((kind, vid, p, counted))
                    got += 1
    return out


class Outsider:
    """An outside session putting payloads (reliable, congestion control BLOCK: none lost on the way)."""

    def __init__(self, endpoint: str) -> None:
        self.z = zenoh.open(client_config(endpoint))
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.sent: list[tuple] = []

    def put(self, run_id: str, batch: list[tuple]) -> None:
        for kind, vid, payload, counted in batch:
            key = key_of(run_id, kind, vid)
            pub = self.pubs.get(key)
            if pub is None:
                pub = self.pubs[key] = self.z.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            pub.put(payload)
            self.sent.append((kind, vid, payload, counted))

    def close(self) -> None:
        for p in self.pubs.values():
            p.undeclare()
        self.z.close()


def vehicle_dropped(out: Path, vid: str) -> int:
    m = re.search(r"done: \d+ steps, (\d+) messages dropped", (out / "procs" / f"{vid}.log").read_text())
    assert m, vid
    return int(m.group(1))


def count(batch, kinds, vid=None) -> int:
    return sum(1 for k, v, _, _ in batch if k in kinds and (vid is None or v == vid))


def test_malformed_payloads_on_every_key_are_dropped_counted_and_change_nothing(tmp_path):
    s = scenario()
    vids = [v.id for v in s.vehicles]
    ref_result = run_inprocess(s)
    ref = write_run(ref_result, compute_metrics(ref_result), tmp_path / "inprocess")
    rng = random.Random(SEED)
    check = _RecorderCheck(s, tmp_path / "recorder-check")
    before = malformed(rng, vids, check, PER_KEY)
    during = malformed(rng, vids, check, PER_KEY)
    assert len(before) == len(during) == PER_KEY * (len(PER_VEHICLE) * len(vids) + len(GLOBAL))
    holder: dict = {}
    stop = threading.Event()

    def on_ready(run_id: str, endpoint: str) -> None:
        o = holder["outsider"] = Outsider(endpoint)
        o.put(run_id, before)  # before tick 0: every process is up and waits for the launcher

        def go_on() -> None:
            for i in range(0, len(during), 20):
                if stop.is_set():
                    return
                o.put(run_id, during[i:i + 20])
                stop.wait(0.02)

        holder["thread"] = threading.Thread(target=go_on, daemon=True)
        holder["thread"].start()

    out = tmp_path / "lockstep"
    try:
        m = run_multiprocess(s, out, insecure=True, on_ready=on_ready, max_wall_s=RUN_TIMEOUT_S)
    finally:
        stop.set()
        if "thread" in holder:
            holder["thread"].join(timeout=30)
        if "outsider" in holder:
            holder["outsider"].close()
    sent = holder["outsider"].sent
    assert len(sent) >= len(before)
    # every process lived to the end and exited 0; the run is the clean run
    for name, proc in m["processes"].items():
        assert proc["ok"] and proc["exit_code"] == 0, (name, proc)
    same_run(ref, out)
    # every malformed payload is counted where it came in: exactly those before tick 0, at most all
    info = json.loads((out / "procs" / "coordinator.json").read_text())
    coord, channel = info["dropped"]["coordinator"], info["dropped"]["channel"]
    for got, kinds in [(coord.get("state_malformed", 0), ("state",)), (coord.get("stats_malformed", 0), ("stats",)),
                       (channel.get("tx_malformed", 0), ("tx",)), (channel.get("truth_malformed", 0), ("truth",)),
                       (channel.get("ctl_malformed", 0), ("ctl",)), (channel.get("start_malformed", 0), ("start",)),
                       (channel.get("step_malformed", 0), ("step",)), (coord.get("step_malformed", 0), ("step",))]:
        assert count(before, kinds) <= got <= count(sent, kinds), (kinds, got, coord, channel)
    for vid in vids:  # a vehicle takes start, ctl and its own rx and sensor keys
        got = vehicle_dropped(out, vid)
        lo = count(before, ("start", "ctl")) + count(before, ("rx", "sensor"), vid)
        hi = count(sent, ("start", "ctl")) + count(sent, ("rx", "sensor"), vid)
        assert lo <= got <= hi, (vid, got, lo, hi)
    rec = json.loads((out / "procs" / "recorder.json").read_text())
    assert rec["finished"] == "ctl"  # only the coordinator's real stop ended the recording
    assert count(before, ("ctl",)) <= rec.get("ctl_ignored", 0) <= count(sent, ("ctl",))
    for kind in PER_VEHICLE + GLOBAL:
        if kind == "ctl":
            continue
        got = rec["dropped"].get(f"{bus_kind(kind)}_malformed", 0)
        lo = sum(1 for k, _, _, counted in before if k == kind and counted)
        hi = sum(1 for k, _, _, counted in sent if k == kind and counted)
        assert lo <= got <= hi, (kind, got, lo, hi, rec["dropped"])
    assert sum(rec["dropped"].values()) > 0


# payloads the decoders refuse and the recorder raised on (tests/unit/test_fuzz_decoders.py)
RECORDER_CRASHES = [
    ("state", "cav1", b'{"v":1,"type":"state","vehicle":"cav1","k":0,"t_s":1e300}'),  # OverflowError (ns)
    ("truth", "cav1", b'{"v":1,"type":"truth","vehicle":"cav1","k":-1}'),  # struct.error (MCAP sequence)
    ("state", "cav2", b'{"v":1,"type":"state","vehicle":"cav2","k":0,"t_s":1.0,"position_m":"x"}'),  # KeyError
    ("events", "cav1", b'{"v":1,"type":"event","t_s":1,"kind":[]}'),  # TypeError (unhashable)
]


@pytest.mark.faults
def test_recorder_crashing_payloads_leave_every_process_alive(tmp_path):
    s = scenario()
    vids = [v.id for v in s.vehicles]
    dec = decoders(vids)
    batch = [(kind, vid, p, True) for kind, vid, p in RECORDER_CRASHES]
    assert all(d(p) is None for kind, _, p, _ in batch for d in dec[kind])  # malformed, for the processes
    holder: dict = {}

    def on_ready(run_id: str, endpoint: str) -> None:
        holder["outsider"] = Outsider(endpoint)
        holder["outsider"].put(run_id, batch)

    out = tmp_path / "lockstep"
    try:
        m = run_multiprocess(s, out, insecure=True, on_ready=on_ready, max_wall_s=RUN_TIMEOUT_S)
    finally:
        if "outsider" in holder:
            holder["outsider"].close()
    for name, proc in m["processes"].items():
        assert proc["ok"] and proc["exit_code"] == 0, (name, proc)
    assert json.loads((out / "procs" / "recorder.json").read_text())["dropped"]
