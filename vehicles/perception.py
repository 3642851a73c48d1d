"""Perception and fusion: sensor reading, V2X estimate and eq. 1, as pure functions.

A vehicle's controller sees the vehicle ahead only through this module:

* the **sensor** (radar) measures the bumper-to-bumper gap and the speed of the nearest vehicle ahead
  within ``s_sens`` (``sense_leader``; the in-process engine and the channel process call it on the
  true states, with the sensor's noise);
* **V2X** gives the newest beacon of each sender; ``v2x_estimate`` ages it by its generation time,
  extrapolates it and keeps the nearest sender ahead within ``s_comm`` and the timeout;
* ``fuse`` combines them per eq. 1, s^fgap = min(s^sens, s^comm, s^fveh), and records the source
  (``v2x``, ``sensor``, ``fused`` or ``free``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Annotated, Literal

from vehicles._config import Ge, Gt, Le, params
from vehicles._numpy import np
from vehicles.exact import pymin

SOURCES = ("v2x", "sensor", "fused", "free")


@params
class SensorParams:
    """On-board range sensor (radar)."""

    range_m: Annotated[float, Gt(0), Le(10_000)] = 150.0  # s^sens
    gap_noise_std_m: Annotated[float, Ge(0), Le(100)] = 0.0
    speed_noise_std_mps: Annotated[float, Ge(0), Le(100)] = 0.0


@params
class V2XParams:
    """V2X receiver of a connected vehicle."""

    range_m: Annotated[float, Gt(0), Le(10_000)] = 300.0  # s^comm
    timeout_s: Annotated[float, Gt(0), Le(60)] = 0.5  # a beacon older than this is ignored
    extrapolation: Literal["none", "constant_speed", "constant_accel"] = "constant_speed"


@params
class FusionParams:
    """How sensor and V2X are combined into the controller input (docs/model.md)."""

    policy: Literal["v2x_first", "sensor_first", "min"] = "v2x_first"
    free_gap: Literal["min_range", "max_range", "infinite"] = "min_range"  # eq. 1 vs eqs. 3-10
    # A sensed vehicle this much closer than the V2X one is a different (non-connected) vehicle.
    association_tol_m: Annotated[float, Ge(0), Le(1000)] = 2.0


@dataclass(frozen=True, slots=True)
class Beacon:
    """A V2X beacon (what a BSM core block or a platooning beacon carries)."""

    sender: str
    seq: int
    gen_time_s: float
    position_m: float  # front bumper
    speed_mps: float
    accel_mps2: float
    length_m: float


@dataclass(frozen=True, slots=True)
class SensorReading:
    detected: bool
    gap_m: float = math.inf  # bumper to bumper, noisy
    speed_mps: float | None = None  # leader speed, noisy


@dataclass(frozen=True, slots=True)
class V2XEstimate:
    sender: str
    gap_m: float
    speed_mps: float
    age_s: float
    accel_mps2: float = 0.0  # the sender's acceleration as its beacon carries it (not extrapolated)


@dataclass(frozen=True, slots=True)
class LeaderInput:
    """The controller input: eq. 1's s^fgap and v^fveh (None when nothing is detected)."""

    s_fgap_m: float
    speed_mps: float | None
    source: str  # one of SOURCES


NO_READING = SensorReading(detected=False)


def sense_leader(
    own_position_m: float,
    others: Iterable[tuple[float, float, float]],
    sensor: SensorParams,
    rng: np.random.Generator | None,
) -> SensorReading:
    """The nearest vehicle ahead within ``s_sens``; ``others`` are (front position, speed, length).

    Two normal draws are taken per call whatever is detected, so the noise stream of a vehicle does
    not depend on what happens around it.
    """
    noise_gap, noise_speed = (0.0, 0.0) if rng is None else rng.standard_normal(2)
    best: tuple[float, float] | None = None
    for position, speed, length in others:
        if position > own_position_m:
            gap = position - length - own_position_m
            if best is None or gap < best[0]:
                best = (gap, speed)
    if best is None or best[0] > sensor.range_m:
        return NO_READING
    return SensorReading(
        detected=True,
        gap_m=best[0] + sensor.gap_noise_std_m * float(noise_gap),
        speed_mps=best[1] + sensor.speed_noise_std_mps * float(noise_speed),
    )


def newest_beacons(store: Mapping[str, Beacon], received: Iterable[Beacon]) -> dict[str, Beacon]:
    """The store updated with ``received``: per sender, the beacon with the latest generation time."""
    out = dict(store)
    for beacon in received:
        old = out.get(beacon.sender)
        if old is None or beacon.gen_time_s > old.gen_time_s:
            out[beacon.sender] = beacon
    return out


def extrapolate(beacon: Beacon, age_s: float, how: str) -> tuple[float, float]:
    """(position, speed) of the sender now, from a beacon ``age_s`` old."""
    if how == "none":
        return beacon.position_m, beacon.speed_mps
    if how == "constant_speed":
        return beacon.position_m + beacon.speed_mps * age_s, beacon.speed_mps
    speed = max(0.0, beacon.speed_mps + beacon.accel_mps2 * age_s)
    return beacon.position_m + 0.5 * (beacon.speed_mps + speed) * age_s, speed


def v2x_estimate(
    store: Mapping[str, Beacon], own_position_m: float, now_s: float, v2x: V2XParams
) -> V2XEstimate | None:
    """The nearest connected vehicle ahead per the newest fresh beacons, within ``s_comm``."""
    best: V2XEstimate | None = None
    for beacon in store.values():
        age = now_s - beacon.gen_time_s
        if age > v2x.timeout_s + 1e-9:
            continue
        position, speed = extrapolate(beacon, max(age, 0.0), v2x.extrapolation)
        if position <= own_position_m:
            continue
        gap = position - beacon.length_m - own_position_m
        if gap <= v2x.range_m and (best is None or gap < best.gap_m):
            best = V2XEstimate(sender=beacon.sender, gap_m=gap, speed_mps=speed, age_s=age,
                               accel_mps2=beacon.accel_mps2)
    return best


def fuse(
    reading: SensorReading,
    estimate: V2XEstimate | None,
    *,
    sensor: SensorParams | None,
    v2x: V2XParams | None,
    fusion: FusionParams,
) -> LeaderInput:
    """Eq. 1: s^fgap = min(s^sens, s^comm, s^fveh) over the equipment the vehicle has.

    s^fveh and v^fveh come from the source the policy picks; a sensed vehicle clearly closer than the
    V2X one means a non-connected vehicle in between, so the sensor wins whatever the policy.
    """
    ranges = [e.range_m for e in (sensor, v2x) if e is not None]
    cap = min(ranges) if ranges else math.inf
    sensed = reading.detected
    if estimate is not None and sensed and reading.gap_m < estimate.gap_m - fusion.association_tol_m:
        estimate = None
    if estimate is not None and sensed:
        if fusion.policy == "v2x_first":
            gap, speed, source = estimate.gap_m, estimate.speed_mps, "v2x"
        elif fusion.policy == "sensor_first":
            gap, speed, source = reading.gap_m, reading.speed_mps, "sensor"
        else:
            gap = min(estimate.gap_m, reading.gap_m)
            speed, source = min(estimate.speed_mps, reading.speed_mps), "fused"
    elif estimate is not None:
        gap, speed, source = estimate.gap_m, estimate.speed_mps, "v2x"
    elif sensed:
        gap, speed, source = reading.gap_m, reading.speed_mps, "sensor"
    else:
        free = {"min_range": cap, "max_range": max(ranges, default=math.inf), "infinite": math.inf}
        return LeaderInput(s_fgap_m=free[fusion.free_gap], speed_mps=None, source="free")
    return LeaderInput(s_fgap_m=min(cap, gap), speed_mps=speed, source=source)


# ---------------------------------------------------------------- the array forms (batch engine)
# ``sense_leader`` and ``fuse`` over (replicas x vehicles) arrays, with the same floating-point
# operations and tie rules, so the batch engine reproduces the in-process engine bit for bit.
SOURCE_NAMES = ("v2x", "sensor", "fused", "free", "script")  # the controller input's source, as codes
V2X, SENSOR, FUSED, FREE, SCRIPT = range(len(SOURCE_NAMES))
POLICIES = ("v2x_first", "sensor_first", "min")
FREE_GAPS = ("min_range", "max_range", "infinite")


def _scan_ahead(pos: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sense_leader``'s choice by the full O(V^2) scan: (index, V if none; gap, inf if none)."""
    R, V = pos.shape
    lead = np.empty((R, V), dtype=np.intp)
    gap = np.empty((R, V))
    a = pos - length
    step = max(1, 4_000_000 // max(1, V * V))
    with np.errstate(invalid="ignore"):
        for r0 in range(0, R, step):
            p, aa = pos[r0:r0 + step], a[r0:r0 + step]
            own = p[:, :, None]
            g = np.where(p[:, None, :] > own, aa[:, None, :] - own, math.inf)  # self: never ahead
            j = np.argmin(g, axis=2)  # the first minimum: the scalar's strict '<' in column order
            best = np.take_along_axis(g, j[:, :, None], axis=2)[:, :, 0]
            ahead = (p[:, None, :] > own).any(axis=2)
            lead[r0:r0 + step] = np.where(ahead, j, V)
            gap[r0:r0 + step] = np.where(ahead, best, math.inf)
    return lead, gap


def sense_arrays(pos: np.ndarray, length: np.ndarray, order: np.ndarray | None = None, *,
                 true_lead: np.ndarray | None = None, true_gap: np.ndarray | None = None,
                 equal_lengths: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``vehicles.perception.sense_leader``'s choice for every vehicle of every row, before the
    range check and the noise: (index of the vehicle picked, V where none is ahead; its gap
    ``position - length - own``, inf where none).

    The scalar takes the smallest gap over the vehicles strictly ahead, the first in column order
    on ties. ``x -> fl(x - own)`` is monotone, so the smallest gap is that of the smallest
    ``a = position - length`` ahead: a suffix minimum over the stable argsort of the positions
    (``order``), O(V log V). Where two vehicles' ``a`` are closer than the rounding of a gap (or
    equal, or a position is not finite), their gaps could tie: those rows are scanned in full.
    ``equal_lengths`` (every row's lengths are all the same; the caller knows) with ``true_lead`` /
    ``true_gap`` (the next vehicle by position and its gap, from the same ``order``) returns those
    when no row can tie: with equal lengths and distinct ``a`` the nearest by gap is the next one.
    """
    R, V = pos.shape
    if V < 2:
        return np.full((R, V), V, dtype=np.intp), np.full((R, V), math.inf)
    if order is None:
        order = np.argsort(pos, axis=1, kind="stable")
    a = pos - length
    if equal_lengths and true_lead is not None:  # one check over every row: no gap can tie
        sa = np.take(a, order + (np.arange(R) * V)[:, None])
        with np.errstate(invalid="ignore", over="ignore"):
            top = float(np.abs(sa[:, ::V - 1]).max())
            tol = 2.0 * float(np.spacing(2.0 * (2.0 * top + float(np.abs(length).max()))))
            if float((sa[:, 1:] - sa[:, :-1]).min()) > tol:  # NaN: not
                return true_lead, true_gap
    sa = np.take_along_axis(a, order, axis=1)
    sp = np.take_along_axis(pos, order, axis=1)
    if equal_lengths:
        sorted_a = sa  # fl(p - L) is monotone in p
    else:
        eq = (length == length[:, :1]).all(axis=1)
        sorted_a = sa if eq.all() else np.where(eq[:, None], sa, np.sort(a, axis=1))
    with np.errstate(invalid="ignore", over="ignore"):
        # |fl(a1 - p) - fl(a2 - p)| >= |a1 - a2| - ulp(max |a - p|): no tie once |a1 - a2| > tol
        bound = np.abs(sorted_a[:, ::V - 1]).max(axis=1) + np.abs(sp[:, ::V - 1]).max(axis=1)
        tol = 2.0 * np.spacing(2.0 * bound)
        good = (np.diff(sorted_a, axis=1) > tol[:, None]).all(axis=1)  # NaN, inf: not good
    if equal_lengths and true_lead is not None and good.all():
        return true_lead, true_gap
    idx = np.arange(V)
    same = sp[:, 1:] == sp[:, :-1]
    if same.any():  # the candidates of rank q start at the first rank with a greater position
        starts = np.where(np.concatenate([np.ones((R, 1), bool), ~same], axis=1), idx, V)
        first = np.minimum.accumulate(starts[:, ::-1], axis=1)[:, ::-1]
        nxt = np.concatenate([first[:, 1:], np.full((R, 1), V)], axis=1)
    else:
        nxt = np.broadcast_to(idx + 1, (R, V))
    rev = sa[:, ::-1]
    cm = np.minimum.accumulate(rev, axis=1)
    at = np.maximum.accumulate(np.where(rev == cm, idx, 0), axis=1)  # reversed index of the minimum
    best_from = (V - 1 - at)[:, ::-1]  # rank of the smallest a over ranks >= j
    has = nxt < V
    pick = np.take_along_axis(order, np.take_along_axis(best_from, np.minimum(nxt, V - 1), axis=1), axis=1)
    lead = np.empty((R, V), dtype=np.intp)
    np.put_along_axis(lead, order, np.where(has, pick, V), axis=1)
    with np.errstate(invalid="ignore"):
        gap = np.where(lead < V, np.take_along_axis(a, np.minimum(lead, V - 1), axis=1) - pos, math.inf)
    if not good.all():
        bad = np.flatnonzero(~good)
        lead[bad], gap[bad] = _scan_ahead(pos[bad], length[bad])
    return lead, gap


def fuse_arrays(sensed, rd_gap, rd_speed, est_ok, est_gap, est_speed, *, policy, assoc_tol_m,
                cap_m, free_gap_m, any_sensor_first=None, any_min=None):
    """``vehicles.perception.fuse`` elementwise.

    ``policy`` holds indices into ``POLICIES``; ``cap_m`` is min(s^sens, s^comm) over the equipment
    the vehicle has and ``free_gap_m`` the gap used when nothing is detected (per ``free_gap``);
    ``any_sensor_first`` / ``any_min`` (optional) say whether any element has that policy.
    Returns (s_fgap_m, leader speed, has_leader, source code).
    """
    if any_sensor_first is None:
        any_sensor_first = bool(np.any(policy == 1))
    if any_min is None:
        any_min = bool(np.any(policy == 2))
    with np.errstate(invalid="ignore"):
        est_ok = est_ok & ~(sensed & (rd_gap < est_gap - assoc_tol_m))
        gap = np.where(est_ok, est_gap, rd_gap)
        speed = np.where(est_ok, est_speed, rd_speed)
        source = np.where(est_ok, V2X, SENSOR)
        if any_sensor_first or any_min:
            both = est_ok & sensed
            if any_sensor_first:
                sensor_first = both & (policy == 1)
                gap = np.where(sensor_first, rd_gap, gap)
                speed = np.where(sensor_first, rd_speed, speed)
                source = np.where(sensor_first, SENSOR, source)
            if any_min:
                fused = both & (policy == 2)
                gap = np.where(fused, pymin(est_gap, rd_gap), gap)
                speed = np.where(fused, pymin(est_speed, rd_speed), speed)
                source = np.where(fused, FUSED, source)
        has = est_ok | sensed
        s_fgap = np.where(has, pymin(cap_m, gap), free_gap_m)
    return s_fgap, np.where(has, speed, np.nan), has, np.where(has, source, FREE)


# ---------------------------------------------------------------- the channel, vectorised
