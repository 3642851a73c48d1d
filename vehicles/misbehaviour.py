"""Misbehaviour detection in the receiving vehicle (issue 17, item 4), as pure functions.

CONTRACT: ``MisbehaviourParams`` is a vehicle's ``misbehaviour:`` section (``VehicleSpec.misbehaviour``);
``enabled: false`` (the default) changes no number of any run. The detector's state between steps
travels in ``Decision.memory`` (vehicles/vehicle.py), so every engine threads it as it threads a
controller's memory.

The checks are the local plausibility checks of F2MD / VeReMi (van der Heijden et al., "VeReMi: a
dataset for comparable evaluation of misbehavior detection in VANETs", SecureComm 2018; Kamel et
al., "Simulation framework for misbehavior detection in vehicular networks", IEEE TVT 2020, the
F2MD checks: range, position / speed plausibility, position / speed consistency, beacon
frequency), in one dimension and with the on-board sensor as the independent witness:

* ``sensor_gap`` / ``sensor_speed`` (F2MD's "position / speed plausibility" against what the
  vehicle sees): the nearest sender ahead by its own claim, extrapolated to now at its claimed
  speed and acceleration, against the radar. Flagged: a claimed vehicle closer than anything the
  radar sees (with ``sensor_unseen``: or inside the radar's range while it sees nothing); a claim the fusion would follow
  (within ``FusionParams.association_tol_m`` of the radar) that is off by more than the tolerance;
  when they agree on the vehicle, a speed off by more than the tolerance. A claim farther than the
  association tolerance is not checked: a vehicle without V2X may be in between (mixed traffic).
* ``position_jump`` / ``speed_jump`` (F2MD's "position / speed consistency"): consecutive beacons
  of one sender: the position change against the trapezoid of the claimed speeds, the speed
  change against ``max_accel_mps2`` x the time between them.
* ``speed_bound`` / ``accel_bound``: claimed speed outside [-tol, ``max_speed_mps``], |claimed
  acceleration| above ``max_accel_mps2``.
* ``beacon_rate`` (F2MD's "beacon frequency"): a generation time in the future, one less than a
  step after the previous one, or a sequence number that runs ahead of the time (more beacons than
  one sender sends: one per step) or goes back.

The detector looks at the beacon store (``vehicles.perception.newest_beacons``: newest per sender),
which is what every engine hands ``decide``: a beacon is "new" when the store holds another one of
its sender than at the step before. Each new beacon is one scored sample.

Trust (the "trust" of F2MD's reaction layer, simplified): per sender in [0, 1], starting at 1;
each new beacon with f failed checks lowers it by ``trust_penalty`` x f (down to 0), one with none
raises it by ``trust_recovery`` (up to 1). A sender whose trust is below ``distrust_below`` is
distrusted: ``decide`` drops its beacons from the V2X estimate, so ``fuse`` falls back to the
sensor.

Pure core: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated

from vehicles._config import Ge, Gt, Le, params
from vehicles.perception import Beacon, SensorReading, extrapolate

DETECTORS = ("sensor_gap", "sensor_speed", "position_jump", "speed_jump", "speed_bound", "accel_bound",
             "beacon_rate")
TRUST = "trust"  # the verdict of the trust: the sender is distrusted after this beacon
SCORED = DETECTORS + (TRUST,)  # what metrics.json scores per receiver


@params
class MisbehaviourParams:
    """The receiving vehicle's misbehaviour detection (off by default); tolerances in SI units."""

    enabled: bool = False
    # sensor vs V2X: |claimed gap - sensed gap| beyond this + noise_sigmas x the radar's gap noise
    # + 0.5 max_accel age^2 (a claim extrapolated over the beacon's age) is implausible
    sensor_gap_tol_m: Annotated[float, Ge(0), Le(1000)] = 1.0
    sensor_speed_tol_mps: Annotated[float, Ge(0), Le(100)] = 1.0  # + noise_sigmas x speed noise + max_accel age
    noise_sigmas: Annotated[float, Ge(0), Le(100)] = 4.0
    # flag a claim inside the radar's range that the radar does not see at all (off by default: in
    # real time a sensor reading that came too late is "nothing seen" too, docs/multiprocess.md)
    sensor_unseen: bool = False
    # consistency of consecutive beacons: |dx - (v0 + v1) dt / 2| beyond this + max_accel dt^2 / 4
    position_tol_m: Annotated[float, Ge(0), Le(1000)] = 1.0
    speed_tol_mps: Annotated[float, Ge(0), Le(100)] = 0.5  # |dv| beyond max_accel dt + this
    max_gap_s: Annotated[float, Gt(0), Le(3600)] = 2.0  # beacons further apart are not compared
    # bounds (F2MD's maximum plausible speed and acceleration: a car, about 1 g)
    max_speed_mps: Annotated[float, Gt(0), Le(1000)] = 70.0
    max_accel_mps2: Annotated[float, Gt(0), Le(1000)] = 10.0
    # beacon rate: a sender sends one beacon per step; sequence numbers may run this many ahead
    seq_slack: Annotated[int, Ge(0), Le(1_000_000)] = 0
    # trust
    trust_penalty: Annotated[float, Ge(0), Le(1)] = 0.3  # per failed check of a beacon
    trust_recovery: Annotated[float, Ge(0), Le(1)] = 0.02  # per beacon that passes every check
    distrust_below: Annotated[float, Ge(0), Le(1)] = 0.5


@dataclass(frozen=True, slots=True)
class SenderState:
    """What the detector keeps of one sender: its last beacon, its trust, its counters."""

    last: Beacon
    trust: float = 1.0
    beacons: int = 0  # new beacons checked
    failed: int = 0  # of which at least one check failed


@dataclass(frozen=True, slots=True)
class DetectorState:
    """The detector between steps: per sender (sorted by id, so the state compares and encodes the same
    in every engine)."""

    senders: tuple[tuple[str, SenderState], ...] = ()

    def get(self, sender: str) -> SenderState | None:
        for sid, st in self.senders:
            if sid == sender:
                return st
        return None

    def distrusted(self, params: MisbehaviourParams) -> tuple[str, ...]:
        return tuple(sid for sid, st in self.senders if st.trust < params.distrust_below)


@dataclass(frozen=True, slots=True)
class Verdict:
    """One new beacon checked at this step: its sender, generation time, the checks it failed (in
    ``DETECTORS`` order) and whether its sender is distrusted after it."""

    sender: str
    gen_time_s: float
    flags: tuple[str, ...] = ()
    distrusted: bool = False


@dataclass(frozen=True, slots=True)
class Detection:
    """What the detector did at one step: the verdicts (by sender id) and every sender distrusted now."""

    verdicts: tuple[Verdict, ...] = ()
    distrusted: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class Own:
    """The receiver as the detector needs it."""

    position_m: float
    dt_s: float
    sensor_range_m: float | None = None  # None: no radar
    gap_noise_std_m: float = 0.0
    speed_noise_std_mps: float = 0.0
    association_tol_m: float = 2.0  # FusionParams.association_tol_m
    timeout_s: float = math.inf  # V2XParams.timeout_s


def claimed_now(b: Beacon, now_s: float) -> tuple[float, float, float]:
    """(position, speed, age) the sender claims for now: its beacon at constant acceleration."""
    age = max(0.0, now_s - b.gen_time_s)
    position, speed = extrapolate(b, age, "constant_accel")
    return position, speed, age


def new_beacons(state: DetectorState, store: Mapping[str, Beacon]) -> list[Beacon]:
    """The store's beacons the detector has not seen (by sender id)."""
    out = []
    for sender in sorted(store):
        b = store[sender]
        st = state.get(sender)
        if st is None or (st.last.seq, st.last.gen_time_s) != (b.seq, b.gen_time_s):
            out.append(b)
    return out


def kinematic_flags(prev: Beacon, b: Beacon, p: MisbehaviourParams, dt_s: float) -> list[str]:
    """The consistency and rate checks of ``b`` against its sender's previous beacon ``prev``."""
    flags = []
    gap_s = b.gen_time_s - prev.gen_time_s
    if gap_s < dt_s * (1 - 1e-6) or b.seq <= prev.seq:
        flags.append("beacon_rate")  # two beacons within a step, or time / sequence going back
    elif b.seq - prev.seq > round(gap_s / dt_s) + p.seq_slack:
        flags.append("beacon_rate")  # more beacons than steps
    if 0 < gap_s <= p.max_gap_s:
        expected = 0.5 * (prev.speed_mps + b.speed_mps) * gap_s
        if abs(b.position_m - prev.position_m - expected) > p.position_tol_m + 0.25 * p.max_accel_mps2 * gap_s**2:
            flags.append("position_jump")
        if abs(b.speed_mps - prev.speed_mps) > p.max_accel_mps2 * gap_s + p.speed_tol_mps:
            flags.append("speed_jump")
    return flags


def bound_flags(b: Beacon, p: MisbehaviourParams, now_s: float) -> list[str]:
    flags = []
    if not -p.speed_tol_mps <= b.speed_mps <= p.max_speed_mps:
        flags.append("speed_bound")
    if abs(b.accel_mps2) > p.max_accel_mps2:
        flags.append("accel_bound")
    if b.gen_time_s > now_s + 1e-9:
        flags.append("beacon_rate")  # generated in the future
    return flags


def nearest_claim(store: Mapping[str, Beacon], own: Own, now_s: float):
    """(sender, claimed gap, claimed speed, age) of the nearest sender ahead by its own fresh claim."""
    best = None
    for sender in sorted(store):
        b = store[sender]
        if now_s - b.gen_time_s > own.timeout_s + 1e-9:
            continue
        position, speed, age = claimed_now(b, now_s)
        if position <= own.position_m:
            continue
        gap = position - b.length_m - own.position_m
        if best is None or gap < best[1]:
            best = (sender, gap, speed, age)
    return best


def sensor_flags(claim, reading: SensorReading, p: MisbehaviourParams, own: Own) -> list[str]:
    """The sensor-vs-V2X checks of the nearest claim ``(sender, gap, speed, age)``."""
    _, gap, speed, age = claim
    gap_tol = p.sensor_gap_tol_m + p.noise_sigmas * own.gap_noise_std_m + 0.5 * p.max_accel_mps2 * age**2
    if not reading.detected:
        return ["sensor_gap"] if p.sensor_unseen and gap < own.sensor_range_m - gap_tol else []
    diff = gap - reading.gap_m
    if diff < -gap_tol:
        return ["sensor_gap"]  # a vehicle closer than anything the radar sees
    if diff > own.association_tol_m:
        return []  # perhaps a vehicle without V2X in between: not the same vehicle
    if diff > gap_tol:
        return ["sensor_gap"]  # the fusion would follow this claim, the radar disagrees
    speed_tol = p.sensor_speed_tol_mps + p.noise_sigmas * own.speed_noise_std_mps + p.max_accel_mps2 * age
    if reading.speed_mps is not None and abs(speed - reading.speed_mps) > speed_tol:
        return ["sensor_speed"]
    return []


def step(state: DetectorState, p: MisbehaviourParams, store: Mapping[str, Beacon], reading: SensorReading,
         own: Own, t_s: float) -> tuple[DetectorState, Detection]:
    """One step of the detector: check the store's new beacons, update the trust; the new state and
    what it did (``Detection``)."""
    fresh = new_beacons(state, store)
    if not fresh:
        return state, Detection((), state.distrusted(p))
    claim = nearest_claim(store, own, t_s) if own.sensor_range_m is not None else None
    senders = dict(state.senders)
    verdicts = []
    for b in fresh:
        st = senders.get(b.sender)
        flags = set(bound_flags(b, p, t_s))
        if st is not None:
            flags.update(kinematic_flags(st.last, b, p, own.dt_s))
        if claim is not None and claim[0] == b.sender:
            flags.update(sensor_flags(claim, reading, p, own))
        ordered = tuple(d for d in DETECTORS if d in flags)
        trust = 1.0 if st is None else st.trust
        trust = max(0.0, trust - p.trust_penalty * len(ordered)) if ordered else min(1.0, trust + p.trust_recovery)
        new = SenderState(b, trust, (st.beacons if st else 0) + 1, (st.failed if st else 0) + bool(ordered))
        senders[b.sender] = new
        verdicts.append(Verdict(b.sender, b.gen_time_s, ordered, trust < p.distrust_below))
    out = DetectorState(tuple(sorted(senders.items())))
    return out, Detection(tuple(verdicts), out.distrusted(p))


def own_of(spec, position_m: float, dt_s: float) -> Own:
    """The ``Own`` of a vehicle (``vehicles.vehicle.VehicleSpec``) at ``position_m``."""
    sensor = spec.sensor
    return Own(position_m, dt_s,
               None if sensor is None or spec.role == "scripted" else sensor.range_m,
               0.0 if sensor is None else sensor.gap_noise_std_m,
               0.0 if sensor is None else sensor.speed_noise_std_mps,
               spec.fusion.association_tol_m,
               math.inf if spec.v2x is None else spec.v2x.timeout_s)

