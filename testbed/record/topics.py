"""The MCAP topics of a run, their JSON Schemas, and how one bus message becomes MCAP records.

Topics (one MCAP channel each; message encoding ``json``, schema encoding ``jsonschema``):

| topic | schema | one message per | from bus key |
|---|---|---|---|
| ``/run/scenario`` | ``v2x.Scenario`` | run (t = 0) | the recorder's resolved scenario |
| ``/run/start`` | ``v2x.Start`` | run (real time: the wall-clock origin) | ``start`` |
| ``/truth/<id>`` | ``v2x.Truth`` | step, sequence = k | ``truth/<id>`` |
| ``/tx/<id>`` | ``v2x.Beacon`` | beacon sent, sequence = seq = k | ``tx/<id>`` |
| ``/rx/<receiver>/<sender>`` | ``v2x.LinkRx`` | beacon delivered on that link | ``rx/<receiver>`` |
| ``/sensor/<id>`` | ``v2x.Sensor`` | step, sequence = k | ``rx/<id>`` (lockstep) or ``sensor/<id>`` |
| ``/state/<id>`` | ``v2x.State`` | step, sequence = k (controller internals) | ``state/<id>`` |
| ``/channel/stats`` | ``v2x.ChannelStats`` | 5 s of simulated time, and a final one | ``channel/stats`` |
| ``/events`` | ``v2x.Event`` | event (published, or derived by the recorder) | ``events`` |
| ``/run/summary`` | ``v2x.Summary`` | run (the metrics.json) | ``summary`` |
| ``/run/ctl`` | ``v2x.Ctl`` | stop / abort | ``ctl`` |
| ``/attacks`` | ``v2x.Attack`` | attack of the scenario (t = its from_s; the ground truth) | the recorder's resolved scenario |

Log time and publish time are both the simulation time of the message in nanoseconds (t_k for a
step, the generation time for a beacon sent, the delivery time for a beacon delivered). Except for
``/rx`` (split per link), ``/sensor`` from a lockstep ``rx`` and ``/run/scenario``, a record's data
is the bus payload byte for byte.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import orjson

from testbed.bus import keys, messages
from testbed.bus.messages import VERSION
from vehicles import registry

NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class Record:
    """One MCAP message: topic, schema name, simulation time (ns), sequence and JSON bytes.

    ``parsed`` may hold ``data`` already decoded (a cache for the consumers, never written)."""

    topic: str
    schema: str
    t_ns: int
    data: bytes
    sequence: int = 0
    parsed: dict | None = field(default=None, compare=False, repr=False)

    def obj(self) -> dict:
        return self.parsed if self.parsed is not None else orjson.loads(self.data)


MAX_NS = 2**64 - 1  # MCAP times are uint64 nanoseconds, sequences uint32


def ns(t_s: float) -> int:
    """Simulation seconds as MCAP nanoseconds (non-finite or negative: 0; past uint64: its largest)."""
    if not math.isfinite(t_s) or t_s <= 0:
        return 0
    return min(int(round(t_s * NS)), MAX_NS) if t_s < MAX_NS / NS else MAX_NS


def _seq(k: int) -> int:
    """A step or beacon sequence number as an MCAP sequence (uint32: wraps past 2**32)."""
    return k % 2**32


def dump(obj: dict) -> bytes:
    """Compact JSON with orjson, as ``testbed.bus.messages`` writes it (floats round-trip exactly). The
    records are built from decoded bus payloads, which are finite by construction."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


# ------------------------------------------------------------------ JSON Schemas
_NUM = {"type": "number"}
_OPT_NUM = {"type": ["number", "null"]}
_INT = {"type": "integer", "minimum": 0}
_STR = {"type": "string"}
_HEAD = {"v": {"const": VERSION}, "type": _STR}


def _obj(title: str, props: dict, required: list[str] | None = None, extra: bool = False) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": {**_HEAD, **props}, "required": ["v", "type", *(required or list(props))],
            "additionalProperties": extra}


_BEACON = {"sender": _STR, "seq": _INT, "gen_time_s": _NUM, "position_m": _NUM, "speed_mps": _NUM,
           "accel_mps2": _NUM, "length_m": _NUM}
_BEACON_OBJ = {"type": "object", "properties": _BEACON, "required": list(_BEACON)}
_READING = {"type": "object", "properties": {"detected": {"type": "boolean"}, "gap_m": _NUM, "speed_mps": _NUM},
            "required": ["detected"]}
_LINKS = {"type": "array", "items": {"type": "object", "properties": {
    "sender": _STR, "receiver": _STR, "stats": {"type": "object"}}}}

SCHEMAS: dict[str, dict] = {
    "v2x.Scenario": _obj("scenario", {"name": _STR, "run_id": _STR, "mode": _STR, "step_s": _NUM,
                                      "n_steps": _INT, "yaml": _STR}),
    "v2x.Start": _obj("start", {"t0_unix_s": _NUM, "mode": _STR}),
    "v2x.Truth": _obj("true state at t_k", {"vehicle": _STR, "k": _INT, "position_m": _NUM,
                                             "speed_mps": _NUM, "accel_mps2": _NUM}),
    "v2x.Beacon": _obj("V2X beacon sent", _BEACON),
    "v2x.LinkRx": _obj("beacon delivered on one link", {
        "receiver": _STR, "sender": _STR, "k": {"type": ["integer", "null"]}, "t_s": _NUM, "order": _INT,
        "latency_s": _NUM, "beacon": _BEACON_OBJ}),
    "v2x.Sensor": _obj("sensor reading", {"vehicle": _STR, "k": _INT, "sensor": _READING}),
    "v2x.State": _obj("vehicle state, decision and controller internals", {
        "vehicle": _STR, "k": _INT, "t_s": _NUM, "position_m": _NUM, "speed_mps": _NUM, "accel_mps2": _NUM,
        "source": {"enum": ["v2x", "sensor", "fused", "free", "script"]},
        "bound": {"type": "string", "description": "which term of eq. 11 bound: acc, free, dec, ..."},
        "internals": {"type": "object", "additionalProperties": _OPT_NUM,
                      "description": f"{', '.join(registry.internal_keys())} (null: not defined)"},
        "by": {"enum": ["vehicle", "ghost"]}, "final": {"type": "boolean"}, "lateness_s": _NUM, "busy_s": _NUM,
        "speed_next_mps": _NUM, "latency_errors": {"type": "object"},
        "detection": {"type": "object", "description": "misbehaviour detection this step (docs/misbehaviour.md): "
                      "verdicts [sender, generation time, failed checks, distrusted] and the distrusted senders"}},
        required=["vehicle", "k", "t_s", "position_m", "speed_mps", "accel_mps2", "source", "bound",
                  "internals", "by", "final"], extra=True),
    "v2x.ChannelStats": _obj("per-link channel statistics", {
        "k": _INT, "final": {"type": "boolean"}, "links": _LINKS, "dropped": {"type": "object"}},
        extra=True),
    "v2x.Event": _obj("run event", {"kind": _STR, "t_s": _NUM, "wall_unix_s": _NUM, "subject": _STR,
                                    "detail": _STR}),
    "v2x.Summary": _obj("the run's metrics.json", {"run_id": _STR, "metrics": {"type": "object"}}),
    "v2x.Ctl": _obj("run control", {"cmd": _STR, "reason": _STR}),
    "v2x.Attack": _obj("an attack of the run (ground truth: vehicles/attacks.py)", {
        "index": _INT, "kind": _STR, "attacker": {"type": ["string", "null"]}, "from_s": _NUM,
        "until_s": _OPT_NUM, "params": {"type": "object"}}, extra=True),
}


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], sort_keys=True).encode("utf-8")


# ------------------------------------------------------------------ bus message -> records
def scenario_record(s, run_id: str, mode: str) -> Record:
    from testbed.config.scenario import dump_yaml

    return Record("/run/scenario", "v2x.Scenario", 0, dump({
        "v": VERSION, "type": "scenario", "name": s.name, "run_id": run_id, "mode": mode,
        "step_s": s.step_s, "n_steps": s.n_steps, "yaml": dump_yaml(s)}))


def attack_records(s) -> list[Record]:
    """``/attacks``: one message per attack of ``s`` (its ``attackers:``), logged at its start:
    kind, attacker (None: an outsider), window (``until_s`` None: never ends) and its other fields."""
    import dataclasses

    out = []
    for i, a in enumerate(s.attackers):
        fields = {f.name: getattr(a, f.name) for f in dataclasses.fields(a)}
        params = {k: (dataclasses.asdict(v) if dataclasses.is_dataclass(v) else
                      [dataclasses.asdict(x) for x in v] if isinstance(v, tuple) else v)
                  for k, v in fields.items() if k not in ("kind", "vehicle", "from_s", "until_s")}
        until = a.until_s if math.isfinite(a.until_s) else None
        m = {"v": VERSION, "type": "attack", "index": i, "kind": a.kind, "attacker": a.vehicle, "from_s": a.from_s,
             "until_s": until, "params": params}
        out.append(Record("/attacks", "v2x.Attack", ns(a.from_s), dump(m), i, m))
    return out


def _rx_records(obj: dict, dt: float) -> list[Record]:
    """A lockstep ``rx`` (beacons + sensor reading of tick k): one record per link, one sensor record."""
    receiver, k = obj["receiver"], obj["k"]
    t = k * dt
    out = []
    for i, b in enumerate(obj["beacons"]):
        m = {"v": VERSION, "type": "link_rx", "receiver": receiver, "sender": b["sender"], "k": k, "t_s": t,
             "order": i, "latency_s": t - b["gen_time_s"], "beacon": b}
        out.append(Record(f"/rx/{receiver}/{b['sender']}", "v2x.LinkRx", ns(t), dump(m), _seq(b["seq"]), m))
    m = {"v": VERSION, "type": "sensor", "vehicle": receiver, "k": k, "sensor": obj["sensor"]}
    out.append(Record(f"/sensor/{receiver}", "v2x.Sensor", ns(t), dump(m), _seq(k), m))
    return out


def _delivery_records(obj: dict) -> list[Record]:
    """A real-time ``delivery`` bundle: one ``LinkRx`` per beacon, logged at its due time (``due_s``;
    generation + drawn latency where a bundle has none), with the latency it was delivered with."""
    beacons, drawn = obj["beacons"], obj["drawn_latency_s"]
    due = obj.get("due_s") or [b["gen_time_s"] + d for b, d in zip(beacons, drawn)]
    if not isinstance(beacons, list) or len(drawn) != len(beacons) or len(due) != len(beacons):
        raise ValueError("a delivery's beacons, drawn latencies and due times differ in number")
    out = []
    for order, (b, t) in enumerate(zip(beacons, due)):
        m = {"v": VERSION, "type": "link_rx", "receiver": obj["receiver"], "sender": b["sender"], "k": None,
             "t_s": t, "order": order, "latency_s": t - b["gen_time_s"], "beacon": b}
        out.append(Record(f"/rx/{obj['receiver']}/{b['sender']}", "v2x.LinkRx", ns(t), dump(m), _seq(b["seq"]), m))
    return out


class _Anyone:
    def __contains__(self, x) -> bool:
        return isinstance(x, str)


_STRICT = {
    ("truth", "truth"): lambda p, ids: messages.decode_truth(p, ids),
    ("tx", "beacon"): lambda p, ids: messages.decode_beacon(p, ids),
    ("rx", "rx"): lambda p, ids: messages.decode_rx(p, ids),
    ("rx", "delivery"): lambda p, ids: messages.decode_delivery(p, ids),
    ("sensor", "sensor"): lambda p, ids: messages.decode_sensor(p),
    ("state", "state"): lambda p, ids: messages.decode_state(p, ids),
    ("channel", "stats"): lambda p, ids: messages.decode_stats(p),
    ("events", "event"): lambda p, ids: messages.decode_event(p),
    ("summary", "summary"): lambda p, ids: messages.decode_summary(p),
    ("start", "start"): lambda p, ids: messages.decode_start(p),
}  # (not ctl: the recorder records any ctl-typed payload and counts the undecodable ones as ignored)


def from_bus(kind: str, who: str, payload: bytes, dt: float, last_t_s: float = 0.0,
             senders=_Anyone(), claims: dict | None = None, obj: dict | None = None) -> list[Record]:
    """The records of one bus message (``kind`` the key's kind, ``who`` its last chunk).

    ``claims``: per attacking vehicle, the other ids its radio claims (``vehicles.attacks.identities``:
    a replay's victim, its sybil identities); such a beacon on the attacker's ``tx`` key is recorded
    on the ``/tx/`` of the id it claims, as the in-process engine records it.

    ``obj``: ``payload`` already parsed (a part of a ``step`` message), not parsed again.

    Raises ``ValueError`` (or ``KeyError``/``TypeError``) for a payload that is not what its key says;
    the caller counts and drops it.
    """
    if obj is None:
        obj = orjson.loads(payload)
    if not isinstance(obj, dict) or obj.get("v") != VERSION:
        raise ValueError("not a versioned payload")
    typ = obj.get("type")
    # the processes' own strict decoders first (testbed/bus/messages.py): what they refuse is
    # dropped here too, so a record's fields have the types the code below and the deriver expect
    check = _STRICT.get((kind, typ))
    if check is not None and check(obj, senders) is None:  # (the parsed object: parsed once)
        raise ValueError(f"a malformed {typ!r} on {kind}/{who}")
    if kind == "truth" and typ == "truth" and obj["vehicle"] == who:
        return [Record(f"/truth/{who}", "v2x.Truth", ns(obj["k"] * dt), payload, _seq(obj["k"]), obj)]
    if kind == "tx" and typ == "beacon" and (obj["sender"] == who or obj["sender"] in (claims or {}).get(who, ())):
        return [Record(f"/tx/{obj['sender']}", "v2x.Beacon", ns(obj["gen_time_s"]), payload, _seq(obj["seq"]), obj)]
    if kind == "rx" and typ == "rx" and obj["receiver"] == who:
        return _rx_records(obj, dt)
    if kind == "rx" and typ == "delivery" and obj["receiver"] == who:
        return _delivery_records(obj)
    if kind == "sensor" and typ == "sensor" and obj["vehicle"] == who:
        return [Record(f"/sensor/{who}", "v2x.Sensor", ns(obj["k"] * dt), payload, _seq(obj["k"]), obj)]
    if kind == "state" and typ == "state" and obj["vehicle"] == who:
        return [Record(f"/state/{who}", "v2x.State", ns(obj["t_s"]), payload, _seq(obj["k"]), obj)]
    if kind == "channel" and typ == "stats":
        return [Record("/channel/stats", "v2x.ChannelStats", ns(obj["k"] * dt), payload, _seq(obj["k"]), obj)]
    if kind == "events" and typ == "event":
        return [Record("/events", "v2x.Event", ns(obj["t_s"]), payload, 0, obj)]
    if kind == "summary" and typ == "summary":
        return [Record("/run/summary", "v2x.Summary", ns(last_t_s), payload, 0, obj)]
    if kind == "start" and typ == "start":
        return [Record("/run/start", "v2x.Start", 0, payload, 0, obj)]
    if kind == "ctl" and typ == "ctl":
        return [Record("/run/ctl", "v2x.Ctl", ns(last_t_s), payload, 0, obj)]
    raise ValueError(f"unexpected {typ!r} on {kind}/{who}")


def bus_kind(key: str, run_id: str) -> tuple[str, str]:
    """``v2x/<run>/<kind>[/<who>]`` -> (kind, who) (``keys.kind_and_name``)."""
    return keys.kind_and_name(key)
