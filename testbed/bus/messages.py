"""The payloads of the multi-process runners: versioned JSON, floats lossless, strict decoding.

Every payload is a JSON object ``{"v": 1, "type": ..., ...}``. Floats are written with
orjson (the shortest round-trip repr, as ``json.dumps``), so a float decodes to the very same double;
a decoded float must be finite (NaN, inf and the JSON extensions ``NaN``/``Infinity`` are refused).

``decode_*`` takes the payload's bytes, or the dict ``orjson.loads`` made of them (a caller that
parsed the payload already, as the recorder does, is not made to parse it twice: orjson refused
NaN, Infinity and bad UTF-8 either way). It never raises: anything malformed (bad bytes or JSON,
wrong version or type, missing or ill-typed field, NaN/inf, unknown sender, key/payload mismatch)
gives None, and the caller counts the message as dropped.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Container
from dataclasses import dataclass

import orjson

from vehicles.misbehaviour import DETECTORS, Detection, Verdict
from vehicles.perception import NO_READING, Beacon, SensorReading

VERSION = 1


def _dump(obj: dict) -> bytes:
    """Compact JSON. orjson writes the shortest round-trip repr of a float, like ``json.dumps``,
    ten times faster; it would write NaN/inf as null, so every float an encoder writes goes
    through ``_f``, which refuses them."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def _f(x) -> float:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"refusing to encode a non-finite float ({x})")
    return x


def _load(payload, type_: str) -> dict | None:
    if isinstance(payload, dict):  # parsed by the caller with orjson.loads (never changed here)
        obj = payload
    else:
        try:  # orjson refuses NaN, Infinity and invalid UTF-8, as the decoders must
            obj = orjson.loads(bytes(payload))
        except Exception:
            return None
    if not isinstance(obj, dict) or obj.get("v") != VERSION or obj.get("type") != type_:
        return None
    if isinstance(obj.get("v"), bool):
        return None
    return obj


class _Bad(Exception):
    """A payload field that is missing, of the wrong type, or not allowed."""


def _decode(payload, type_: str, build):
    """``build(obj)`` of a well-formed payload of ``type_``, or None for anything else."""
    obj = _load(payload, type_)
    if obj is None:
        return None
    try:
        return build(obj)
    except _Bad:
        return None


def _float(obj: dict, key: str) -> float:
    x = obj.get(key)
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise _Bad(key)
    x = float(x)
    if not math.isfinite(x):
        raise _Bad(key)
    return x


def _int(obj: dict, key: str) -> int:
    x = obj.get(key)
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise _Bad(key)
    return x


def _str(obj: dict, key: str) -> str:
    x = obj.get(key)
    if not isinstance(x, str):
        raise _Bad(key)
    return x


# --- beacon -------------------------------------------------------------------------------------
#
# A signed beacon carries ``signer`` (the id of the certificate it is signed with: its sender) and
# ``sig`` (base64 of the DER ECDSA P-256 / SHA-256 signature, testbed/bus/pki.py) after its fields;
# the signature covers ``beacon_signed_bytes``: the beacon's own encoding with its signer, so its
# sender, sequence number and generation time are signed. An ``auth`` is ``(signer, signature
# bytes)`` or None (unsigned). Decoders keep a beacon whose ``sig`` is not base64 (its auth then has
# an empty signature: the verifier counts it as badly signed, not as malformed).

Auth = tuple  # (signer: str, signature: bytes)
SIG_MAX_CHARS = 200  # a DER P-256 signature is at most 72 bytes (96 base64 characters)


def _beacon_dict(b: Beacon, auth: Auth | None = None) -> dict:
    out = {
        "sender": b.sender, "seq": int(b.seq), "gen_time_s": _f(b.gen_time_s),
        "position_m": _f(b.position_m), "speed_mps": _f(b.speed_mps),
        "accel_mps2": _f(b.accel_mps2), "length_m": _f(b.length_m),
    }
    if auth is not None:
        out["signer"] = auth[0]
        out["sig"] = base64.b64encode(auth[1]).decode("ascii")
    return out


def beacon_signed_bytes(b: Beacon, signer: str) -> bytes:
    """What a beacon's signature covers: its encoding with its signer id (no signature)."""
    return _dump({"v": VERSION, "type": "beacon", **_beacon_dict(b), "signer": signer})


def _beacon_from(obj: dict, senders: Container[str]) -> Beacon:
    # the common case first, in one pass: what orjson makes of a well-formed beacon (exact types;
    # ``x - x`` is 0.0 for every finite float, NaN for inf and NaN); anything else, the checks below
    if type(obj) is dict:
        get = obj.get
        sender, seq = get("sender"), get("seq")
        g, p, v, a, ln = get("gen_time_s"), get("position_m"), get("speed_mps"), get("accel_mps2"), get("length_m")
        if (type(sender) is str and type(seq) is int and seq >= 0 and type(g) is float and type(p) is float
                and type(v) is float and type(a) is float and type(ln) is float
                and (g - g) + (p - p) + (v - v) + (a - a) + (ln - ln) == 0.0 and sender in senders):
            return Beacon(sender, seq, g, p, v, a, ln)
    if not isinstance(obj, dict):
        raise _Bad("beacon")
    sender = _str(obj, "sender")
    if sender not in senders:
        raise _Bad("sender")
    return Beacon(
        sender=sender, seq=_int(obj, "seq"), gen_time_s=_float(obj, "gen_time_s"),
        position_m=_float(obj, "position_m"), speed_mps=_float(obj, "speed_mps"),
        accel_mps2=_float(obj, "accel_mps2"), length_m=_float(obj, "length_m"),
    )


def _auth_from(obj: dict) -> Auth | None:
    """The ``(signer, signature)`` of a beacon object, None if it has neither field."""
    signer, sig = obj.get("signer"), obj.get("sig")
    if signer is None and sig is None:
        return None
    if not isinstance(signer, str):
        raise _Bad("signer")
    raw = b""
    if isinstance(sig, str) and len(sig) <= SIG_MAX_CHARS:
        try:
            raw = base64.b64decode(sig, validate=True)
        except ValueError:
            raw = b""
    return signer, raw


def _beacons_from(items, senders: Container[str]) -> tuple[tuple[Beacon, ...], tuple]:
    if not isinstance(items, list):
        raise _Bad("beacons")
    bs = tuple(_beacon_from(b, senders) for b in items)
    auth = tuple(_auth_from(b) for b in items)
    return bs, (auth if any(a is not None for a in auth) else ())  # (): none signed


def _beacon_dicts(beacons, auth) -> list[dict]:
    if auth and len(auth) != len(beacons):
        raise ValueError("a bundle's auth must be one entry per beacon")
    return [_beacon_dict(b, auth[i] if auth else None) for i, b in enumerate(beacons)]


def encode_beacon(b: Beacon, auth: Auth | None = None) -> bytes:
    return _dump({"v": VERSION, "type": "beacon", **_beacon_dict(b, auth)})


def decode_beacon(payload, senders: Container[str]) -> Beacon | None:
    """A beacon from one of ``senders``, or None (its signature, if any, is not looked at)."""
    return _decode(payload, "beacon", lambda obj: _beacon_from(obj, senders))


def decode_beacon_auth(payload, senders: Container[str]) -> tuple[Beacon, Auth | None] | None:
    """A beacon from one of ``senders`` and its ``(signer, signature)`` (None: unsigned), or None."""
    return _decode(payload, "beacon", lambda obj: (_beacon_from(obj, senders), _auth_from(obj)))


# --- truth --------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Truth:
    vehicle: str
    k: int
    position_m: float
    speed_mps: float
    accel_mps2: float


def encode_truth(m: Truth) -> bytes:
    return _dump({"v": VERSION, "type": "truth", "vehicle": m.vehicle, "k": int(m.k),
                  "position_m": _f(m.position_m), "speed_mps": _f(m.speed_mps),
                  "accel_mps2": _f(m.accel_mps2)})


def decode_truth(payload, vehicles: Container[str]) -> Truth | None:
    def build(obj: dict) -> Truth:
        vid = _str(obj, "vehicle")
        if vid not in vehicles:
            raise _Bad("vehicle")
        return Truth(vid, _int(obj, "k"), _float(obj, "position_m"), _float(obj, "speed_mps"),
                     _float(obj, "accel_mps2"))

    return _decode(payload, "truth", build)


# --- step: a vehicle's messages of one step, in one publication ----------------------------------
# A vehicle (lockstep and real time) sends, one right after the other, its ``state`` of step k (none
# before step 0), its ``truth`` of k + 1 and its beacons of k + 1 (none after the last step, or when
# not connected). ``step/<id>`` carries them as one publication: ``parts``, each part the message it
# would have been on its own key (the same object, version and type included), so its receivers
# (channel, coordinator, recorder) split it and handle each part as they handle that key's
# messages, with the same checks. One publication instead of three takes a tick of N vehicles from
# 4N publications and 9N deliveries to 2N and 5N (docs/performance.md, lockstep).

STEP_PARTS = {"state": "state", "truth": "truth", "beacon": "tx"}  # a part's type -> the kind of its key


def encode_step(vehicle: str, parts: list[bytes]) -> bytes:
    """``step/<vehicle>``: the encoded messages ``parts`` (each from ``encode_state``,
    ``encode_truth`` or ``encode_beacon``) as one payload, without encoding them again."""
    return b"".join((_dump({"v": VERSION, "type": "step", "vehicle": vehicle})[:-1], b',"parts":[',
                     b",".join(parts), b"]}"))


def split_step(payload, vehicle: str) -> list[tuple[str, dict]] | None:
    """The parts of a ``step/<vehicle>`` payload as ``(kind, object)`` in their order, the kind that
    of the key each would have come on (``state``, ``truth``, ``tx``); None when it is not such a
    message of ``vehicle``: bad JSON or version, another vehicle's, a part that is no object of
    those types, more than one state or truth. The beacons are not capped in number (an
    attacker's flood or sybil extras of a tick, up to the scenario's counts, come in the one
    message; the work is linear in the payload). Each part is checked later, by the decoder of
    its kind."""
    obj = _load(payload, "step")
    if obj is None or obj.get("vehicle") != vehicle:
        return None
    parts = obj.get("parts")
    if not isinstance(parts, list):
        return None
    out = []
    for p in parts:
        typ = p.get("type") if isinstance(p, dict) else None
        kind = STEP_PARTS.get(typ) if isinstance(typ, str) else None
        if kind is None:
            return None
        out.append((kind, p))
    kinds = [k for k, _ in out]
    if kinds.count("state") > 1 or kinds.count("truth") > 1:
        return None
    return out


# --- rx: what the channel hands a vehicle for tick k --------------------------------------------

@dataclass(frozen=True, slots=True)
class Rx:
    receiver: str
    k: int
    beacons: tuple[Beacon, ...]  # in delivery order (the order of the in-process engine)
    reading: SensorReading
    auth: tuple = ()  # per beacon its (signer, signature) or None; () : none signed


def encode_rx(m: Rx) -> bytes:
    return encode_rx_wire(m.receiver, m.k, _beacon_dicts(m.beacons, m.auth), m.reading)


def beacon_wire(b: Beacon, auth: Auth | None = None) -> dict:
    """A beacon (and its auth) as the JSON object an ``rx`` bundle carries it as: the channel
    builds it once per beacon and hands it to every receiver's bundle (``encode_rx_wire``)."""
    return _beacon_dict(b, auth)


def encode_rx_wire(receiver: str, k: int, beacons: list[dict], reading: SensorReading) -> bytes:
    """``encode_rx`` of beacons already turned into their objects (``beacon_wire``): the same bytes."""
    return _dump({"v": VERSION, "type": "rx", "receiver": receiver, "k": int(k), "beacons": beacons,
                  "sensor": _reading_dict(reading)})


def decode_rx(payload, senders: Container[str]) -> Rx | None:
    def build(obj: dict) -> Rx:
        bs, auth = _beacons_from(obj.get("beacons"), senders)
        return Rx(_str(obj, "receiver"), _int(obj, "k"), bs, _reading_from(obj.get("sensor")), auth)

    return _decode(payload, "rx", build)


# --- ctl ---------------------------------------------------------------------------------------

def encode_ctl(cmd: str, reason: str = "") -> bytes:
    return _dump({"v": VERSION, "type": "ctl", "cmd": cmd, "reason": reason})


CTL_COMMANDS = ("stop", "abort")


def decode_ctl(payload) -> tuple[str, str] | None:
    """``(cmd, reason)`` of a valid control message (``cmd`` one of ``CTL_COMMANDS``), else None."""
    obj = _load(payload, "ctl")
    if obj is None:
        return None
    cmd, reason = obj.get("cmd"), obj.get("reason", "")
    if cmd not in CTL_COMMANDS or not isinstance(reason, str):
        return None
    return cmd, reason


# --- state: what a vehicle did at tick k (the acknowledgement of k, and the recorder's record) ----

def _opt_float(obj: dict, key: str) -> float:
    """A float that may be absent/None in the payload (NaN in Python: 'not defined at this step')."""
    x = obj.get(key)
    if x is None:
        return math.nan
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
        raise _Bad(key)
    return float(x)


def _opt_counts(obj: dict, key: str) -> dict | None:
    """A ``{name: count}`` field that may be absent (None): every count an int >= 0."""
    counts = obj.get(key)
    if counts is None:
        return None
    if not isinstance(counts, dict) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in counts.values()):
        raise _Bad(key)
    return {str(name): int(n) for name, n in counts.items()}


def _nan_to_none(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


@dataclass(frozen=True, slots=True)
class State:
    """Vehicle ``vehicle`` at tick k: its true state at t_k and its decision on that snapshot.

    ``accel_mps2`` is the decision's acceleration (v_{k+1} - v_k)/dt as the engine records it;
    ``internals`` the controller's internals (NaN: not defined for this controller). ``by`` is
    ``vehicle`` or ``ghost`` (the channel stepping a vehicle whose process was lost).
    In real time ``lateness_s`` is how late the step started against its wall-clock slot and
    ``busy_s`` how long it took; ``latency_errors`` (final state only) the applied - due latency
    of every beacon the vehicle received, per sender (applied: the wall time it released the beacon
    to its controller - (t0 + generation time); due: the channel's delivery time - generation time,
    the drawn latency plus any in-order hold-back); ``late_deliveries`` (final state only) per
    sender the number of those beacons that came in after their due time (released at once);
    ``sensor_missed`` (final state only, a vehicle that awaits sensor readings) the steps whose
    reading did not come within the vehicle's wait (it decided without one).
    """

    vehicle: str
    k: int
    t_s: float
    position_m: float
    speed_mps: float
    accel_mps2: float
    source: str
    bound: str
    internals: dict
    by: str = "vehicle"
    lateness_s: float | None = None
    busy_s: float | None = None
    final: bool = False
    latency_errors: dict | None = None
    speed_next_mps: float | None = None  # the decision v(t_k + dt) itself (the next state follows exactly)
    late_deliveries: dict | None = None
    signing: dict | None = None  # final state only, signing on: the beacon checks' counts (pki.Verifier)
    detection: Detection | None = None  # misbehaviour detection on: what the detector did this step
    sensor_missed: int | None = None  # final state only, real time: steps decided without a sensor reading


STATE_SOURCES = ("v2x", "sensor", "fused", "free", "script")


def encode_state(m: State) -> bytes:
    obj = {"v": VERSION, "type": "state", "vehicle": m.vehicle, "k": int(m.k), "t_s": _f(m.t_s),
           "position_m": _f(m.position_m), "speed_mps": _f(m.speed_mps),
           "accel_mps2": _f(m.accel_mps2), "source": m.source, "bound": m.bound,
           "internals": {key: _nan_to_none(x) for key, x in m.internals.items()}, "by": m.by,
           "final": bool(m.final)}
    if m.lateness_s is not None:
        obj["lateness_s"] = _f(m.lateness_s)
    if m.busy_s is not None:
        obj["busy_s"] = _f(m.busy_s)
    if m.speed_next_mps is not None:
        obj["speed_next_mps"] = _f(m.speed_next_mps)
    if m.latency_errors is not None:
        obj["latency_errors"] = {s: [_f(x) for x in xs] for s, xs in m.latency_errors.items()}
    if m.late_deliveries is not None:
        obj["late_deliveries"] = {s: int(n) for s, n in m.late_deliveries.items()}
    if m.signing is not None:
        obj["signing"] = {str(key): int(n) for key, n in m.signing.items()}
    if m.sensor_missed is not None:
        obj["sensor_missed"] = int(m.sensor_missed)
    if m.detection is not None:
        obj["detection"] = {"verdicts": [[v.sender, _f(v.gen_time_s), list(v.flags), bool(v.distrusted)]
                                         for v in m.detection.verdicts],
                            "distrusted": list(m.detection.distrusted)}
    return _dump(obj)


def _ids(xs, vehicles: Container[str], allowed_order: tuple | None = None) -> tuple[str, ...]:
    """A list of distinct names (known vehicles, or with ``allowed_order`` names of it in its order)."""
    if not isinstance(xs, list) or not all(isinstance(x, str) for x in xs) or len(set(xs)) != len(xs):
        raise _Bad("names")
    if allowed_order is None:
        if not all(x in vehicles for x in xs):
            raise _Bad("vehicle")
    elif not all(x in allowed_order for x in xs) or xs != sorted(xs, key=allowed_order.index):
        raise _Bad("detector")
    return tuple(xs)


def _detection(obj: dict, vehicles: Container[str]) -> Detection | None:
    """A state's ``detection`` (absent: None): verdicts of known senders, detectors of
    ``vehicles.misbehaviour.DETECTORS`` each once in that order, distinct distrusted senders."""
    d = obj.get("detection")
    if d is None:
        return None
    if not isinstance(d, dict) or set(d) != {"verdicts", "distrusted"} or not isinstance(d["verdicts"], list):
        raise _Bad("detection")
    verdicts = []
    for item in d["verdicts"]:
        if not isinstance(item, list) or len(item) != 4 or not isinstance(item[0], str) \
                or item[0] not in vehicles or not isinstance(item[3], bool):
            raise _Bad("detection.verdicts")
        gen = _float({"g": item[1]}, "g")
        verdicts.append(Verdict(item[0], gen, _ids(item[2], vehicles, DETECTORS), item[3]))
    return Detection(tuple(verdicts), _ids(d["distrusted"], vehicles))


def detection_of(obj: dict, vehicles: Container[str]) -> Detection | None:
    """The ``detection`` of a state payload already parsed to a dict (a recording's record): None when
    absent or malformed (testbed/record/report.py can rebuild a trace's detection with it)."""
    try:
        return _detection(obj, vehicles) if isinstance(obj, dict) else None
    except _Bad:
        return None


def decode_state(payload, vehicles: Container[str]) -> State | None:
    def build(obj: dict) -> State:
        vid = _str(obj, "vehicle")
        if vid not in vehicles:
            raise _Bad("vehicle")
        internals = obj.get("internals")
        if not isinstance(internals, dict):
            raise _Bad("internals")
        source, by, final = _str(obj, "source"), _str(obj, "by"), obj.get("final", False)
        if source not in STATE_SOURCES or by not in ("vehicle", "ghost") or not isinstance(final, bool):
            raise _Bad("source/by/final")
        errors = obj.get("latency_errors")
        if errors is not None:
            if not isinstance(errors, dict) or not all(
                    isinstance(xs, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                 and math.isfinite(x) for x in xs) for xs in errors.values()):
                raise _Bad("latency_errors")
            errors = {str(s): [float(x) for x in xs] for s, xs in errors.items()}
        late, signing = _opt_counts(obj, "late_deliveries"), _opt_counts(obj, "signing")
        return State(
            vid, _int(obj, "k"), _float(obj, "t_s"), _float(obj, "position_m"), _float(obj, "speed_mps"),
            _float(obj, "accel_mps2"), source, _str(obj, "bound"),
            {str(key): _opt_float(internals, key) for key in internals}, by,
            None if obj.get("lateness_s") is None else _float(obj, "lateness_s"),
            None if obj.get("busy_s") is None else _float(obj, "busy_s"),
            final, errors,
            None if obj.get("speed_next_mps") is None else _float(obj, "speed_next_mps"),
            late, signing, _detection(obj, vehicles),
            None if obj.get("sensor_missed") is None else _int(obj, "sensor_missed"),
        )

    return _decode(payload, "state", build)


# --- channel stats, run start, events -------------------------------------------------------------

def encode_stats(links: list[dict], dropped: dict, *, k: int, final: bool, extra: dict | None = None) -> bytes:
    """The channel's per-link stats (``LinkStats`` as dicts, ``burst_hist`` as [[len, count], ...])."""
    return _dump({"v": VERSION, "type": "stats", "k": int(k), "final": bool(final), "links": links,
                  "dropped": dropped, **(extra or {})})


def decode_stats(payload) -> dict | None:
    """The channel's stats: ``k``, ``final`` (a bool), ``dropped`` (a dict) and ``links``, each an
    object naming its sender and receiver with a ``stats`` object of at least the ``sent`` and
    ``delivered`` counts (the final stats' full form is checked by the coordinator, which builds
    ``LinkStats`` from them: this module stays free of the channel library)."""
    def build(obj: dict) -> dict:
        links = obj.get("links")
        if not isinstance(links, list) or not isinstance(obj.get("dropped"), dict):
            raise _Bad("links/dropped")
        if not isinstance(obj.get("final"), bool):
            raise _Bad("final")
        _int(obj, "k")
        for item in links:
            if not isinstance(item, dict) or not isinstance(item.get("stats"), dict):
                raise _Bad("links")
            _str(item, "sender")
            _str(item, "receiver")
            _int(item["stats"], "sent")
            _int(item["stats"], "delivered")
        return obj

    return _decode(payload, "stats", build)


def encode_start(t0_unix_s: float, mode: str) -> bytes:
    """The coordinator's start: step k runs at wall time ``t0_unix_s + k * step_s`` (real time)."""
    return _dump({"v": VERSION, "type": "start", "t0_unix_s": _f(t0_unix_s), "mode": mode})


def decode_start(payload) -> tuple[float, str] | None:
    return _decode(payload, "start", lambda obj: (_float(obj, "t0_unix_s"), _str(obj, "mode")))


EVENT_KINDS = ("process_lost", "process_ready", "collision", "fallback_sensor", "fallback_v2x",
               "burst_start", "burst_end", "takeover", "run_start", "run_end", "clock_offset",
               "controller_fallback", "controller_resume")


@dataclass(frozen=True, slots=True)
class Event:
    kind: str
    t_s: float  # simulation time
    wall_unix_s: float
    subject: str = ""
    detail: str = ""


def encode_event(e: Event) -> bytes:
    return _dump({"v": VERSION, "type": "event", "kind": e.kind, "t_s": _f(e.t_s),
                  "wall_unix_s": _f(e.wall_unix_s), "subject": e.subject, "detail": e.detail})


def decode_event(payload) -> Event | None:
    def build(obj: dict) -> Event:
        kind = _str(obj, "kind")
        if kind not in EVENT_KINDS:
            raise _Bad("kind")
        return Event(kind, _float(obj, "t_s"), _float(obj, "wall_unix_s"), _str(obj, "subject"),
                     _str(obj, "detail"))

    return _decode(payload, "event", build)


# --- real time: single deliveries and sensor readings ------------------------------------------------

DELIVERY_TIMINGS = ("receiver", "timed")


@dataclass(frozen=True, slots=True)
class Delivery:
    """Beacons the channel hands ``receiver`` (real time), each with its drawn latency and its due time.

    ``due_s[i]`` is beacon i's delivery time on the run's clock (seconds after t0, as its
    ``gen_time_s``): ``gen_time_s + drawn_latency_s[i]``, later when the link's in-order delivery
    (``reorder: false``) holds it back behind an earlier packet. ``timing`` says who keeps that
    time: ``receiver`` (the channel sends a step's beacons as soon as their fate is known, the
    receiver holds each until ``t0 + due_s``) or ``timed`` (the channel publishes at the due time
    itself, for receivers that do not hold: the receiver takes a beacon when it comes).

    One message per receiver per step (``receiver``) or per due time (``timed``), not one per
    beacon: with N vehicles a step has N (N - 1) beacons but only N receivers, which is what keeps
    the relay on time.
    """

    receiver: str
    beacons: tuple[Beacon, ...]
    drawn_latency_s: tuple[float, ...]
    due_s: tuple[float, ...]
    timing: str = "receiver"
    auth: tuple = ()  # per beacon its (signer, signature) or None; (): none signed


def encode_delivery(m: Delivery) -> bytes:
    return _dump({"v": VERSION, "type": "delivery", "receiver": m.receiver, "timing": m.timing,
                  "beacons": _beacon_dicts(m.beacons, m.auth),
                  "drawn_latency_s": [_f(x) for x in m.drawn_latency_s], "due_s": [_f(x) for x in m.due_s]})


def _floats(obj: dict, key: str, n: int) -> tuple[float, ...]:
    """The list ``obj[key]`` of ``n`` finite numbers."""
    xs = obj.get(key)
    if not isinstance(xs, list) or len(xs) != n:
        raise _Bad(key)
    if all(type(x) is float for x in xs) and sum(x - x for x in xs) == 0.0:  # orjson's finite floats
        return tuple(xs)
    out = []
    for x in xs:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise _Bad(key)
        out.append(float(x))
    return tuple(out)


def decode_delivery(payload, senders: Container[str]) -> Delivery | None:
    """A delivery whose beacons all come from ``senders``, with one drawn latency (>= 0) and one
    due time (>= generation + drawn latency, to round-off) per beacon, or None."""
    def build(obj: dict) -> Delivery:
        timing = obj.get("timing")
        if timing not in DELIVERY_TIMINGS:
            raise _Bad("timing")
        bs, auth = _beacons_from(obj.get("beacons"), senders)
        drawn, due = _floats(obj, "drawn_latency_s", len(bs)), _floats(obj, "due_s", len(bs))
        if any(lat < 0.0 or d < b.gen_time_s + lat - 1e-9 for b, lat, d in zip(bs, drawn, due)):
            raise _Bad("due_s")  # due before the beacon could have come
        return Delivery(_str(obj, "receiver"), bs, drawn, due, timing, auth)

    return _decode(payload, "delivery", build)


def _reading_dict(r: SensorReading) -> dict:
    return ({"detected": True, "gap_m": _f(r.gap_m), "speed_mps": _f(r.speed_mps)}
            if r.detected else {"detected": False})


def _reading_from(sensor) -> SensorReading:
    if not isinstance(sensor, dict):
        raise _Bad("sensor")
    detected = sensor.get("detected")
    if detected is True:
        return SensorReading(True, _float(sensor, "gap_m"), _float(sensor, "speed_mps"))
    if detected is False:
        return NO_READING
    raise _Bad("detected")


def encode_sensor(vehicle: str, k: int, reading: SensorReading) -> bytes:
    return _dump({"v": VERSION, "type": "sensor", "vehicle": vehicle, "k": int(k), "sensor": _reading_dict(reading)})


def decode_sensor(payload) -> tuple[str, int, SensorReading] | None:
    return _decode(payload, "sensor", lambda obj: (_str(obj, "vehicle"), _int(obj, "k"),
                                                    _reading_from(obj.get("sensor"))))


def encode_summary(run_id: str, metrics: dict) -> bytes:
    """The coordinator's final metrics of a run (the content of ``metrics.json``)."""
    return _dump({"v": VERSION, "type": "summary", "run_id": run_id, "metrics": metrics})


def decode_summary(payload) -> dict | None:
    def build(obj: dict) -> dict:
        if not isinstance(obj.get("metrics"), dict):
            raise _Bad("metrics")
        _str(obj, "run_id")
        return obj["metrics"]

    return _decode(payload, "summary", build)
