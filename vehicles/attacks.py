"""Attacker models (issue 17, item 3): what an attacking vehicle's radio transmits, as pure functions.

CONTRACT (the engines call only this; its internals may grow):

* ``Attack`` (one union member per kind, each a ``@params`` dataclass with ``kind``, ``vehicle`` (the
  attacker: an insider with a valid certificate), ``from_s`` and ``until_s``) is what a scenario's
  ``attackers:`` entry holds; ``VehicleSpec.attacks`` are the attacks a vehicle carries out.
* ``initial_memory(spec, seed)`` is the attack state a vehicle starts with (its random streams,
  what it froze or recorded); ``transmit(spec, state, seq, t_s, memory, store)`` returns the
  beacons its radio sends at ``t_s`` (the honest ``beacon_of`` when no attack is active) and the
  memory for the next step. ``store`` is what the attacker has received (replay).
* ``malicious(specs, sender, t_s)`` is the ground truth: whether beacons that claim ``sender``
  and were generated at ``t_s`` are (possibly) made by an attacker.

The kinds (docs/security.md, "Attacks"). Insider lies, after VeReMi (van der Heijden et al., "VeReMi:
A Dataset for Comparable Evaluation of Misbehavior Detection in VANETs", SecureComm 2018, attacks
1, 2, 4, 8, 16 and its extension VeReMi Extension, Kamel et al. ICC 2020, for the speed attacks):
``constant_position``, ``constant_position_offset``, ``random_position``, ``constant_speed``,
``constant_speed_offset``, ``random_speed``, ``eventual_stop``; ``phantom_braking`` (a beacon of a
hard braking that does not happen); ``replay`` (re-broadcast of a victim's received beacon);
``sybil`` (fake identities, VeReMi Extension's "traffic congestion Sybil"); ``flood`` (``count``
extra copies of its own beacon per step, under sequence numbers of their own, ``flood_seq``); and
the outsider ``jam`` (no beacon of its own: it acts on the channel's links, ``jam_windows``).

Rules every engine relies on:

* Lies apply to what the radio sends; the vehicle's own truth and control never change, and the
  channel's range is the radio's TRUE distance, whatever a beacon claims.
* The beacons of one step are returned extras first (replayed, sybil, flood copies), the attacker's own beacon
  (possibly lying) LAST: a vehicle process publishes them in this order, so a channel that has the
  transmitter's own beacon of step k has its extras of k too (one publisher's order is kept).
* Random draws come only from ``rng_for(seed, Purpose.ATTACK, attacker id)``, one generator per
  attacking vehicle, carried in its memory: one uniform per active random attack per step, in
  the order of the vehicle's attacks. No other draw anywhere depends on an attack.

Pure core: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Annotated, Literal

from vehicles._config import Ge, Gt, Le, params
from vehicles.kinematics import KinState
from vehicles.perception import Beacon

INF = math.inf
NEVER_S = 1e15  # a window without end as an outage (the link model's windows are finite): past any run
_T = Annotated[float, Ge(0), Le(1e6)]  # from_s
_U = Annotated[float, Gt(0)]  # until_s: the attack ends before this time (inf: never)
_POS = Annotated[float, Ge(-1e4), Le(1e4)]
_SPD = Annotated[float, Ge(0), Le(100)]
_DSPD = Annotated[float, Ge(-100), Le(100)]


@params
class ConstantPosition:
    """VeReMi attack 1, constant position: every beacon claims the fixed position ``position_m``."""

    kind: Literal["constant_position"]
    vehicle: str  # the attacker (an insider: its beacons stay validly signed)
    position_m: Annotated[float, Ge(-1e6), Le(1e6)] = 0.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class ConstantPositionOffset:
    """VeReMi attack 2, constant position offset: the beacons' position is the true one plus ``offset_m``."""

    kind: Literal["constant_position_offset"]
    vehicle: str
    offset_m: _POS = 0.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class RandomPosition:
    """VeReMi attack 4 (random position), as an offset: each beacon's position is the true one plus
    an offset drawn uniformly in [``offset_min_m``, ``offset_max_m``) anew every beacon."""

    kind: Literal["random_position"]
    vehicle: str
    offset_min_m: _POS = -50.0
    offset_max_m: _POS = 50.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class ConstantSpeed:
    """VeReMi Extension's constant speed: every beacon claims the speed ``speed_mps``."""

    kind: Literal["constant_speed"]
    vehicle: str
    speed_mps: _SPD = 0.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class ConstantSpeedOffset:
    """VeReMi Extension's constant speed offset: the beacons' speed is the true one plus ``offset_mps``."""

    kind: Literal["constant_speed_offset"]
    vehicle: str
    offset_mps: _DSPD = 0.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class RandomSpeed:
    """VeReMi Extension's random speed: each beacon's speed drawn uniformly in [``min_mps``, ``max_mps``)."""

    kind: Literal["random_speed"]
    vehicle: str
    min_mps: _SPD = 0.0
    max_mps: _SPD = 30.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class EventualStop:
    """VeReMi attack 16, eventual stop: from the attack's first step on, the beacons claim the
    position the vehicle truly had then, speed 0 and acceleration 0."""

    kind: Literal["eventual_stop"]
    vehicle: str
    from_s: _T = 0.0
    until_s: _U = INF


@params
class PhantomBraking:
    """A phantom braking: from the attack's first step (t0, true position p0, true speed v0) the
    beacons report the acceleration ``accel_mps2`` and the speed falling at that rate,
    v = max(0, v0 + a (t - t0)), the position following it (0 acceleration once stopped)."""

    kind: Literal["phantom_braking"]
    vehicle: str
    accel_mps2: Annotated[float, Ge(-20), Le(-0.1)] = -6.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class Replay:
    """A replay: the attacker re-broadcasts, unchanged (the victim's id, seq and generation time),
    the newest beacon it received from ``victim`` at least ``delay_s`` ago, each such beacon once.
    It still sends its own (honest) beacon too."""

    kind: Literal["replay"]
    vehicle: str
    victim: str
    delay_s: Annotated[float, Ge(0), Le(60)] = 1.0
    from_s: _T = 0.0
    until_s: _U = INF


@params
class Sybil:
    """A Sybil attack: besides its own (honest) beacon the attacker broadcasts ``count`` fake
    identities ``<prefix>1`` .. ``<prefix><count>``, the i-th placed ``i * spacing_m`` ahead of
    (``side: ahead``) or behind its true position, with its own true speed, acceleration and length."""

    kind: Literal["sybil"]
    vehicle: str
    count: Annotated[int, Ge(1), Le(100)] = 1
    prefix: str = "sybil"
    spacing_m: Annotated[float, Gt(0), Le(1e4)] = 10.0
    side: Literal["ahead", "behind"] = "behind"
    from_s: _T = 0.0
    until_s: _U = INF


FLOOD_SEQ_BASE = 1 << 40  # a flood copy's sequence number: above every real one (a real seq is the step index)
FLOOD_SEQ_STRIDE = 1 << 20  # per step: room for the copies of every flood of a vehicle (each at most 1000)


@params
class Flood:
    """A flood: during the window the attacker's radio sends, besides its own beacon, ``count``
    copies of it (same claim, same generation time), each under its own sequence number
    ``flood_seq(seq, j)`` that no real beacon has (real ones are the step index ``seq``), each signed
    and sent as any beacon: it takes its links' draws, the channel and every receiver verify it."""

    kind: Literal["flood"]
    vehicle: str  # the flooding radio (an insider: an outsider without credentials is refused by the bus)
    count: Annotated[int, Ge(1), Le(1000)] = 10
    from_s: _T = 0.0
    until_s: _U = INF


def flood_seq(seq: int, j: int) -> int:
    """The sequence number of the ``j``-th (0-based, over the vehicle's active floods in order)
    flood copy of the beacon ``seq``: FLOOD_SEQ_BASE + seq * FLOOD_SEQ_STRIDE + j. Distinct from every
    real seq (< FLOOD_SEQ_BASE: 2^40 steps) and from every other copy, increasing in sending order."""
    return FLOOD_SEQ_BASE + seq * FLOOD_SEQ_STRIDE + j


def is_flood_copy(b: Beacon) -> bool:
    """Whether ``b`` carries a flood copy's sequence number (``flood_seq``)."""
    return b.seq >= FLOOD_SEQ_BASE


@params
class JamLink:
    """One directed link a jam hits; ``*`` matches every vehicle."""

    sender: str = "*"
    receiver: str = "*"


@params
class Jam:
    """An outsider that jams: during the window the links it hits drop every packet (``delay_s``
    0) or deliver it ``delay_s`` later. The links: those of ``links`` (sender/receiver pairs, ``*``
    any), or every link to and from ``vehicle`` when given, or every link when neither is.
    A dropped packet is an outage of the link (channel/link.py): it takes no random draw, exactly as
    the link model's own ``outages_s``; a delayed one takes its draws as usual."""

    kind: Literal["jam"]
    vehicle: str | None = None  # not an attacker: the vehicle whose links are jammed
    links: tuple[JamLink, ...] = ()
    delay_s: Annotated[float, Ge(0), Le(60)] = 0.0
    from_s: _T = 0.0
    until_s: _U = INF


ATTACK_TYPES = (ConstantPosition, ConstantPositionOffset, RandomPosition, ConstantSpeed, ConstantSpeedOffset,
                RandomSpeed, EventualStop, PhantomBraking, Replay, Sybil, Flood, Jam)  # by ``kind``: ``attackers:``
KINDS = tuple(typing.get_args(typing.get_type_hints(a)["kind"])[0] for a in ATTACK_TYPES)  # their ``kind`` tags
OUTSIDER_KINDS = ("jam",)  # attacks on the channel, not by a vehicle's radio
INSIDER_KINDS = tuple(k for k in KINDS if k not in OUTSIDER_KINDS)
RANDOM_KINDS = ("random_position", "random_speed")


def active(attack, t_s: float) -> bool:
    """Whether ``attack`` acts on what is generated at ``t_s`` (from_s <= t_s < until_s)."""
    return attack.from_s <= t_s < attack.until_s


def is_insider(attack) -> bool:
    """An attack carried out by a vehicle's radio (not a jam on the channel)."""
    return attack.kind not in OUTSIDER_KINDS


def sybil_ids(attack) -> tuple[str, ...]:
    return tuple(f"{attack.prefix}{i}" for i in range(1, attack.count + 1))


def identities(specs: Sequence) -> dict[str, frozenset[str]]:
    """Per attacking vehicle, the other ids its radio claims (a replay's victim, its sybil ids)."""
    out: dict[str, set[str]] = {}
    for spec in specs:
        for a in spec.attacks:
            if a.kind == "replay":
                out.setdefault(spec.id, set()).add(a.victim)
            elif a.kind == "sybil":
                out.setdefault(spec.id, set()).update(sybil_ids(a))
    return {k: frozenset(v) for k, v in out.items()}


def problems(attack, ids: Sequence[str]) -> list[tuple[str, str]]:
    """(field, what is wrong) of one attack against the scenario's vehicle ids (the scenario's
    semantic checks name them ``attackers.<i>.<field>``)."""
    out: list[tuple[str, str]] = []
    known = ", ".join(ids)
    if attack.kind == "jam":
        if attack.vehicle is not None and attack.vehicle not in ids:
            out.append(("vehicle", f"unknown vehicle {attack.vehicle!r} (known: {known})"))
        for j, link in enumerate(attack.links):
            for end in ("sender", "receiver"):
                name = getattr(link, end)
                if name != "*" and name not in ids:
                    out.append((f"links.{j}.{end}", f"unknown vehicle {name!r} (known: {known}, or '*')"))
        if attack.vehicle is not None and attack.links:
            out.append(("links", "give either vehicle (all its links) or links, not both"))
    elif attack.vehicle not in ids:
        out.append(("vehicle", f"unknown vehicle {attack.vehicle!r} (known: {known})"))
    if not attack.from_s < attack.until_s:
        out.append(("until_s", f"must be after from_s ({attack.from_s:g}), got {attack.until_s:g}"))
    if attack.kind == "random_position" and not attack.offset_min_m < attack.offset_max_m:
        out.append(("offset_max_m", f"must be greater than offset_min_m ({attack.offset_min_m:g}), "
                                    f"got {attack.offset_max_m:g}"))
    if attack.kind == "random_speed" and not attack.min_mps < attack.max_mps:
        out.append(("max_mps", f"must be greater than min_mps ({attack.min_mps:g}), got {attack.max_mps:g}"))
    if attack.kind == "replay":
        if attack.victim not in ids:
            out.append(("victim", f"unknown vehicle {attack.victim!r} (known: {known})"))
        elif attack.victim == attack.vehicle:
            out.append(("victim", "an attacker cannot replay its own beacons"))
    if attack.kind == "sybil":
        import re

        taken = [i for i in sybil_ids(attack) if i in ids]
        if taken:
            out.append(("prefix", f"the fake identities {', '.join(taken)} are ids of vehicles of the scenario"))
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]{0,24}", attack.prefix):
            out.append(("prefix", f"must be a letter then up to 24 letters, digits, '_' or '-', got {attack.prefix!r}"))
    return out


def jam_windows(attackers: Sequence, sender: str, receiver: str) -> tuple[tuple[float, float], ...]:
    """The windows ``[from_s, until_s)`` (generation time) in which jams drop every packet of the
    link ``sender -> receiver`` (added to its outages)."""
    return tuple((a.from_s, min(a.until_s, NEVER_S)) for a in attackers if _jams(a, sender, receiver) and a.delay_s == 0)


def jam_delays(attackers: Sequence, sender: str, receiver: str) -> tuple[tuple[float, float, float], ...]:
    """The windows ``(from_s, until_s, delay_s)`` in which jams delay the packets of ``sender -> receiver``."""
    return tuple((a.from_s, a.until_s, a.delay_s) for a in attackers if _jams(a, sender, receiver) and a.delay_s > 0)


def _jams(a, sender: str, receiver: str) -> bool:
    if a.kind != "jam":
        return False
    if a.vehicle is not None:
        return a.vehicle in (sender, receiver)
    if not a.links:
        return True
    return any(link.sender in ("*", sender) and link.receiver in ("*", receiver) for link in a.links)


# ---------------------------------------------------------------- the radio
def initial_memory(spec, seed: int) -> tuple:
    """The attack state a vehicle starts with (empty for an honest vehicle): its random stream
    (None without random attacks) and one state per attack (None until it needs one)."""
    mine = tuple(a for a in spec.attacks if is_insider(a))
    if not mine:
        return ()
    rng = None
    if any(a.kind in RANDOM_KINDS for a in mine):
        from channel.seeding import Purpose, rng_for  # pure: numpy only

        rng = rng_for(seed, Purpose.ATTACK, spec.id)
    return (rng, (None,) * len(spec.attacks))


def _replay(a, t_s: float, st, store: Mapping[str, Beacon]) -> tuple[Beacon | None, tuple]:
    """The beacon a replay sends at ``t_s`` (None: none new) and its state: (history of (t seen,
    beacon) of the victim, generation time of the last replayed)."""
    history, last = st if st is not None else ((), -INF)
    got = store.get(a.victim)
    if got is not None and (not history or got.gen_time_s > history[-1][1].gen_time_s):
        history = history + ((t_s, got),)
    limit = t_s - a.delay_s + 1e-9
    old = [i for i, (seen, _) in enumerate(history) if seen <= limit]
    out = None
    if old:
        i = old[-1]
        history = history[i:]  # the newest old enough is kept: it may be replayed later
        pick = history[0][1]
        if active(a, t_s) and pick.gen_time_s > last:
            out, last = pick, pick.gen_time_s
    return out, (history, last)


def transmit(spec, state: KinState, seq: int, t_s: float, memory: tuple,
             store: Mapping[str, Beacon]) -> tuple[list[Beacon], tuple]:
    """The beacons ``spec``'s radio sends at ``t_s`` (extras first, its own beacon last) and its
    attack memory for the next step."""
    from vehicles.vehicle import beacon_of

    beacon = beacon_of(spec, state, seq, t_s)
    if not memory:
        return [beacon], memory
    rng, states = memory
    states = list(states)
    extras: list[Beacon] = []
    flood = 0  # copies of its own beacon to send after the loop (of the beacon as the lies leave it)
    for i, a in enumerate(spec.attacks):
        kind = a.kind
        if kind == "replay":  # records the victim's beacons even before its window
            got, states[i] = _replay(a, t_s, states[i], store)
            if got is not None:
                extras.append(got)
            continue
        if not active(a, t_s):
            continue
        if kind == "constant_position":
            beacon = replace(beacon, position_m=a.position_m)
        elif kind == "constant_position_offset":
            beacon = replace(beacon, position_m=beacon.position_m + a.offset_m)
        elif kind == "random_position":
            u = float(rng.random())
            beacon = replace(beacon, position_m=beacon.position_m + (a.offset_min_m + u * (a.offset_max_m - a.offset_min_m)))
        elif kind == "constant_speed":
            beacon = replace(beacon, speed_mps=a.speed_mps)
        elif kind == "constant_speed_offset":
            beacon = replace(beacon, speed_mps=beacon.speed_mps + a.offset_mps)
        elif kind == "random_speed":
            u = float(rng.random())
            beacon = replace(beacon, speed_mps=a.min_mps + u * (a.max_mps - a.min_mps))
        elif kind == "eventual_stop":
            if states[i] is None:
                states[i] = state.position_m
            beacon = replace(beacon, position_m=states[i], speed_mps=0.0, accel_mps2=0.0)
        elif kind == "phantom_braking":
            if states[i] is None:
                states[i] = (t_s, state.position_m, state.speed_mps)
            t0, p0, v0 = states[i]
            acc = a.accel_mps2
            tau = min(t_s - t0, v0 / -acc)
            speed = max(0.0, v0 + acc * tau)
            beacon = replace(beacon, position_m=p0 + v0 * tau + 0.5 * acc * tau * tau, speed_mps=speed,
                           accel_mps2=acc if speed > 0.0 else 0.0)
        elif kind == "sybil":
            sign = 1.0 if a.side == "ahead" else -1.0
            for j, fake in enumerate(sybil_ids(a), start=1):
                extras.append(Beacon(fake, seq, t_s, state.position_m + sign * j * a.spacing_m, state.speed_mps,
                                     state.accel_mps2, spec.length_m))
        elif kind == "flood":
            flood += a.count
    if flood:
        extras.extend(replace(beacon, seq=flood_seq(beacon.seq, j)) for j in range(flood))
    return extras + [beacon], (rng, tuple(states))


def made_by(attack, sender: str, t_s: float) -> bool:
    """Ground truth of one attack: beacons claiming ``sender`` generated at ``t_s`` may be its.

    Insider lies: the attacker's beacons inside the window. Sybil: the fake identities' beacons
    inside the window (the attacker's own beacon is honest). Replay: the victim's beacons
    generated at ``t_s`` with ``t_s + delay_s`` inside the window (a copy of them may be replayed;
    the genuine copy carries the same claim). Flood: the attacker's beacons inside the window (its
    own and the copies: they claim the same). A jam makes no beacon."""
    kind = attack.kind
    if kind == "jam":
        return False
    if kind == "sybil":
        return sender in sybil_ids(attack) and active(attack, t_s)
    if kind == "replay":
        return sender == attack.victim and active(attack, t_s + attack.delay_s)
    return attack.vehicle == sender and active(attack, t_s)


def malicious(specs: Sequence, sender: str, t_s: float) -> bool:
    """Ground truth: beacons claiming ``sender`` generated at ``t_s`` may be an attacker's
    (``made_by`` of any attack of the run)."""
    return any(made_by(a, sender, t_s) for spec in specs for a in spec.attacks)
