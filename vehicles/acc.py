"""SUMO's ACC (``MSCFModel_ACC``, after Milanés & Shladover 2014 and Xiao, Wang & van Arem 2017/2018),
with SUMO's safety cap and SUMO's per-step speed bounds: sensor only (the fused leader of eq. 1).

Source: SUMO 1.28, ``src/microsim/cfmodels/MSCFModel_ACC.cpp`` (defaults lines 58-91, ``followSpeed``
122-158, ``_v`` / ``accelSpeedControl`` / ``accelGapControl`` 244-313) and ``MSCFModel.cpp``
(``brakeGap`` 87-109, ``minNextSpeed`` 178-195, ``finalizeSpeed`` 269-328, ``maximumSafeStopSpeed``
860-954, ``maximumSafeFollowSpeed`` 958-1034, ``calculateEmergencyDeceleration`` 1038-1086), as a
SUMO 1.28 source digest cites them; the v1_28_0 tag itself could not be fetched here (docs/model.md,
"ACC (SUMO)", says which text each line was read from). SUMO's default Euler update is assumed.

One decision, gap2pred = s^fgap - minGap (SUMO's gap has the follower's minGap taken off), vErr = v - v_des:

* mode: gap2pred > 120 m: speed control (mode 0); gap2pred < 100 m: gap control (mode 1); in between
  the mode of the step before (the memory ``mode``, 0 at the start: SUMO's ``ACC_ControlMode``);
* speed control: a = k_sc vErr;
* gap control: d0 = max(0, min(75 / v - 5, 2)) (Xiao 2018's margin; 2 at v = 0), e = gap2pred - T v - d0,
  dv = v_L - v; gap mode if |e| < 0.2 and |vErr| < 0.1: a = k_gc,v dv + k_gc,s e; else collision
  avoidance if e < 0: a = k_ca,v dv + k_ca,s e; else gap closing: a = k_gcc,v dv + k_gcc,s e;
* v_ACC = max(0, v + a dt) (the gains are per second: the step length enters through a dt only);
* the safety cap (``followSpeed``): if vSafe + 2 < v_ACC then vSafe + 2, vSafe SUMO's
  ``maximumSafeFollowSpeed`` (the leader braking with max(b, b_L), headway T, and SUMO's emergency
  refinement, onInsertion = false);
* the lane and the bounds (``planMoveInternal``, ``finalizeSpeed``): vPos = min(v_ACC, v + a_max dt,
  max(v_des, vMin_comfort)); vMin = min(max(0, v - b dt), max(vPos, max(0, v - b_emergency dt)));
  v_next = max(vMin, min(v + aMax dt, v + a_max dt, vPos)) with aMax = (max(v_des, vPos) - v) / dt.

Without a leader SUMO computes no follow speed: v_next is the lane's bound alone (``free``), the mode kept.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

from vehicles._config import Ge, Le, params
from vehicles._numpy import np
from vehicles.exact import pymax, pymin
from vehicles.registry import ControllerModel, field_arrays, register

NUMERICAL_EPS = 0.001  # SUMO's NUMERICAL_EPS (config.h.cmake)
EMERGENCY_DECEL_AMPLIFIER = 1.2  # SUMO's (MSCFModel.h:35)


@params
class ACCParams:
    """SUMO's ACC; defaults are SUMO's (``MSCFModel_ACC.cpp`` and a passenger vType); SUMO's names in comments."""

    model: Literal["acc"] = "acc"
    time_gap_s: Annotated[float, Ge(0.1), Le(5)] = 1.0  # tau
    desired_speed_mps: Annotated[float, Ge(0.1), Le(60)] = 25.0  # v_des: the lane's speed limit
    max_speed_mps: Annotated[float, Ge(0.1), Le(70)] = 55.55  # maxSpeed (passenger: 200 km/h)
    min_gap_m: Annotated[float, Ge(0), Le(20)] = 2.5  # minGap
    max_accel_mps2: Annotated[float, Ge(0.01), Le(20)] = 2.6  # accel
    max_decel_mps2: Annotated[float, Ge(0.01), Le(20)] = 4.5  # decel (b)
    emergency_decel_mps2: Annotated[float, Ge(0.01), Le(30)] = 9.0  # emergencyDecel
    leader_decel_mps2: Annotated[float, Ge(0.01), Le(20)] = 4.5  # the leader's apparentDecel (predMaxDecel)
    speed_control_gain: Annotated[float, Ge(-10), Le(0)] = -0.4  # speedControlGain
    gap_closing_gain_speed: Annotated[float, Ge(0), Le(10)] = 0.8  # gapClosingControlGainSpeed
    gap_closing_gain_space: Annotated[float, Ge(0), Le(10)] = 0.04  # gapClosingControlGainSpace
    gap_gain_speed: Annotated[float, Ge(0), Le(10)] = 0.07  # gapControlGainSpeed
    gap_gain_space: Annotated[float, Ge(0), Le(10)] = 0.23  # gapControlGainSpace
    collision_gain_speed: Annotated[float, Ge(0), Le(10)] = 0.23  # collisionAvoidanceGainSpeed
    collision_gain_space: Annotated[float, Ge(0), Le(10)] = 0.8  # collisionAvoidanceGainSpace
    speed_control_above_m: Annotated[float, Ge(0), Le(1000)] = 120.0  # GAP_THRESHOLD_SPEEDCTRL (fixed in SUMO)
    gap_control_below_m: Annotated[float, Ge(0), Le(1000)] = 100.0  # GAP_THRESHOLD_GAPCTRL (fixed in SUMO)
    emergency_override_mps: Annotated[float, Ge(0), Le(50)] = 2.0  # collisionAvoidanceOverride
    # Alternatives (docs/model.md): "none" drops Xiao 2018's margin d0 (SUMO before 1.16).
    gap_margin: Literal["xiao2018", "none"] = "xiao2018"
    safety_cap: Literal["sumo", "none"] = "sumo"


@dataclass(frozen=True, slots=True)
class ACCTerms:
    speed_next_mps: float
    desired_accel_mps2: float  # the law's acceleration (before the cap and the bounds)
    spacing_error_m: float  # e of the gap law (nan in speed control and without a leader)
    v_safe_mps: float  # SUMO's maximumSafeFollowSpeed (nan without a leader)
    s_fgap_m: float
    bound: str
    memory: tuple  # (mode,): 0 speed control, 1 gap control


BOUNDS = ("speed_control", "gap_control", "gap_closing", "collision_avoidance", "safety_cap", "free",
          "speed_limit", "accel_limit", "decel_limit")
SPEED, GAP, CLOSING, COLLISION, CAP, FREE, LIMIT, ACCEL_LIMIT, DECEL_LIMIT = range(len(BOUNDS))


# ---------------------------------------------------------------- SUMO's shared arithmetic, scalar
def brake_gap(speed: float, decel: float, dt: float) -> float:
    """``MSCFModel::brakeGapEuler(speed, decel, 0)``: steps = int(v / (b dt)); dt (steps v - b dt steps (steps + 1) / 2)."""
    red = decel * dt
    steps = float(int(speed / red))
    return dt * (steps * speed - red * steps * (steps + 1.0) / 2.0)


def safe_stop_speed(gap: float, decel: float, headway: float, dt: float) -> float:
    """``MSCFModel::maximumSafeStopSpeedEuler``: the speed now from which braking by b dt a step,
    after a headway, stops within ``gap`` (less NUMERICAL_EPS)."""
    g = gap - NUMERICAL_EPS
    if g <= 0.0:
        return 0.0
    b = decel * dt
    t, s = headway, dt
    n = float(math.floor(0.5 - ((t + math.sqrt(s * s + 4.0 * (s * (2.0 * g / b - t) + t * t)) * -0.5) / s)))
    h = 0.5 * n * (n - 1) * b * s + n * b * t
    r = (g - h) / (n * s + t)
    return n * b + r


def emergency_decel(gap: float, speed: float, leader_speed: float, leader_decel: float, b_emergency: float) -> float:
    """``MSCFModel::calculateEmergencyDeceleration``."""
    if gap <= 0.0:
        return b_emergency
    b1 = 0.5 * speed * speed / (gap + 0.5 * leader_speed * leader_speed / leader_decel)
    if b1 <= leader_decel:
        return b1
    return 0.5 * (speed * speed - leader_speed * leader_speed) / gap


def safe_follow_speed(gap, speed, leader_speed, decel, leader_decel, b_emergency, headway, dt, on_insertion) -> float:
    """``MSCFModel::maximumSafeFollowSpeed`` (Euler): stop behind the leader braking with max(b, b_L);
    a negative gap brakes by the emergency deceleration; unless ``on_insertion``, a braking harder
    than b is replaced by 1.2 x the exact emergency deceleration, within [b, the first answer]."""
    if gap >= 0.0:
        x = safe_stop_speed(gap + brake_gap(leader_speed, max(decel, leader_decel), dt), decel, headway, dt)
    else:
        x = max(speed - b_emergency * dt, 0.0)
    if decel != b_emergency and not on_insertion:
        orig = (speed - x) / dt
        if orig > decel + NUMERICAL_EPS:
            safe = EMERGENCY_DECEL_AMPLIFIER * emergency_decel(gap, speed, leader_speed, leader_decel, b_emergency)
            safe = min(max(safe, decel), orig)
            x = max(speed - safe * dt, 0.0)
    return x


def lane_speed(speed: float, v_des: float, v_max: float, a_max: float, b: float, dt: float) -> float:
    """``planMoveInternal``'s start: maximumLaneSpeedCF = min(maxNextSpeed, max(v_des, minNextSpeed))."""
    max_next = min(speed + a_max * dt, v_max)
    return min(max_next, max(v_des, max(0.0, speed - b * dt)))


def finalize(speed: float, v_pos: float, v_des: float, v_max: float, a_max: float, b: float,
             b_emergency: float, dt: float) -> float:
    """``MSCFModel::finalizeSpeed`` (Euler, no stops, friction 1, action step = dt)."""
    v_min = min(max(0.0, speed - b * dt), max(v_pos, max(0.0, speed - b_emergency * dt)))
    a_cap = (max(v_des, v_pos) - speed) / dt
    return max(v_min, min(speed + a_cap * dt, min(speed + a_max * dt, v_max), v_pos))


def bound_of(nxt: float, v_pos: float, code: int) -> int:
    return code if nxt == v_pos else (ACCEL_LIMIT if nxt < v_pos else DECEL_LIMIT)


def acc_law(gap2pred, speed, leader_speed, v_des, mode, p, time_gap) -> tuple[float, float, int, float]:
    """``MSCFModel_ACC::_v`` before ``max(0, v + a dt)``: (a, e, code, new mode); ``p`` has ACC's gains."""
    v_err = speed - v_des
    if gap2pred > p.speed_control_above_m:
        use_speed, new_mode = True, 0.0
    elif gap2pred < p.gap_control_below_m:
        use_speed, new_mode = False, 1.0
    else:
        use_speed, new_mode = mode == 0.0, mode
    if use_speed:
        return p.speed_control_gain * v_err, math.nan, SPEED, new_mode
    d0 = 0.0
    if p.gap_margin == "xiao2018":
        d0 = max(0.0, min(75.0 / speed - 5.0, 2.0)) if speed != 0.0 else 2.0
    e = gap2pred - time_gap * speed - d0
    dv = leader_speed - speed
    if abs(e) < 0.2 and abs(v_err) < 0.1:
        return p.gap_gain_speed * dv + p.gap_gain_space * e, e, GAP, new_mode
    if e < 0.0:
        return p.collision_gain_speed * dv + p.collision_gain_space * e, e, COLLISION, new_mode
    return p.gap_closing_gain_speed * dv + p.gap_closing_gain_space * e, e, CLOSING, new_mode


def acc_step(speed_mps, s_fgap_m, leader_speed_mps, p: ACCParams, dt_s, extra) -> ACCTerms:
    """One SUMO ACC decision (module docstring); ``extra["memory"]`` = (mode,)."""
    (mode,) = extra["memory"]
    v_lane = lane_speed(speed_mps, p.desired_speed_mps, p.max_speed_mps, p.max_accel_mps2, p.max_decel_mps2, dt_s)
    if leader_speed_mps is None:
        nxt = finalize(speed_mps, v_lane, p.desired_speed_mps, p.max_speed_mps, p.max_accel_mps2,
                       p.max_decel_mps2, p.emergency_decel_mps2, dt_s)
        return ACCTerms(nxt, math.nan, math.nan, math.nan, s_fgap_m, BOUNDS[bound_of(nxt, v_lane, FREE)], (mode,))
    gap2pred = s_fgap_m - p.min_gap_m
    a, e, code, new_mode = acc_law(gap2pred, speed_mps, leader_speed_mps, p.desired_speed_mps, mode, p, p.time_gap_s)
    v_acc = max(0.0, speed_mps + a * dt_s)
    v_safe = safe_follow_speed(gap2pred, speed_mps, leader_speed_mps, p.max_decel_mps2, p.leader_decel_mps2,
                               p.emergency_decel_mps2, p.time_gap_s, dt_s, False)
    if p.safety_cap == "sumo" and v_safe + p.emergency_override_mps < v_acc:
        v_acc, code = v_safe + p.emergency_override_mps, CAP
    v_pos = v_acc
    if v_lane < v_pos:
        v_pos, code = v_lane, LIMIT
    nxt = finalize(speed_mps, v_pos, p.desired_speed_mps, p.max_speed_mps, p.max_accel_mps2,
                   p.max_decel_mps2, p.emergency_decel_mps2, dt_s)
    return ACCTerms(nxt, a, e, v_safe, s_fgap_m, BOUNDS[bound_of(nxt, v_pos, code)], (new_mode,))


# ---------------------------------------------------------------- the array form (batch engine)
def brake_gap_arrays(speed, decel, dt):
    red = decel * dt
    steps = np.trunc(speed / red)
    return dt * (steps * speed - red * steps * (steps + 1.0) / 2.0)


def safe_stop_speed_arrays(gap, decel, headway, dt):
    g = gap - NUMERICAL_EPS
    b = decel * dt
    t, s = headway, dt
    n = np.floor(0.5 - ((t + np.sqrt(s * s + 4.0 * (s * (2.0 * g / b - t) + t * t)) * -0.5) / s))
    h = 0.5 * n * (n - 1) * b * s + n * b * t
    r = (g - h) / (n * s + t)
    return np.where(g <= 0.0, 0.0, n * b + r)


def emergency_decel_arrays(gap, speed, leader_speed, leader_decel, b_emergency):
    b1 = 0.5 * speed * speed / (gap + 0.5 * leader_speed * leader_speed / leader_decel)
    b2 = 0.5 * (speed * speed - leader_speed * leader_speed) / gap
    return np.where(gap <= 0.0, b_emergency, np.where(b1 <= leader_decel, b1, b2))


def safe_follow_speed_arrays(gap, speed, leader_speed, decel, leader_decel, b_emergency, headway, dt, on_insertion):
    x = np.where(gap >= 0.0,
                 safe_stop_speed_arrays(gap + brake_gap_arrays(leader_speed, pymax(decel, leader_decel), dt),
                                        decel, headway, dt),
                 pymax(speed - b_emergency * dt, 0.0))
    if not on_insertion:
        orig = (speed - x) / dt
        refine = (decel != b_emergency) & (orig > decel + NUMERICAL_EPS)
        safe = EMERGENCY_DECEL_AMPLIFIER * emergency_decel_arrays(gap, speed, leader_speed, leader_decel, b_emergency)
        safe = pymin(pymax(safe, decel), orig)
        x = np.where(refine, pymax(speed - safe * dt, 0.0), x)
    return x


def lane_speed_arrays(speed, v_des, v_max, a_max, b, dt):
    max_next = pymin(speed + a_max * dt, v_max)
    return pymin(max_next, pymax(v_des, pymax(0.0, speed - b * dt)))


def finalize_arrays(speed, v_pos, v_des, v_max, a_max, b, b_emergency, dt):
    v_min = pymin(pymax(0.0, speed - b * dt), pymax(v_pos, pymax(0.0, speed - b_emergency * dt)))
    a_cap = (pymax(v_des, v_pos) - speed) / dt
    return pymax(v_min, pymin(pymin(speed + a_cap * dt, pymin(speed + a_max * dt, v_max)), v_pos))


def bound_of_arrays(nxt, v_pos, code):
    return np.where(nxt == v_pos, code, np.where(nxt < v_pos, ACCEL_LIMIT, DECEL_LIMIT))


@dataclass(frozen=True)
class ACCArrays:
    """``ACCParams`` fields as arrays (``field_arrays``); the text switches as booleans."""

    f: dict
    xiao: np.ndarray  # gap_margin == "xiao2018"
    cap: np.ndarray  # safety_cap == "sumo"

    @classmethod
    def of(cls, rows: Sequence[Sequence[ACCParams]]) -> ACCArrays:
        f = field_arrays(rows)
        return cls(f=f, xiao=f["gap_margin"] == "xiao2018", cap=f["safety_cap"] == "sumo")


def acc_law_arrays(f, xiao, gap2pred, speed, leader_speed, v_des, mode, time_gap):
    """``acc_law`` elementwise: (a, e, code, new mode); ``f`` has ACC's gains by their field names."""
    v_err = speed - v_des
    above, below = gap2pred > f["speed_control_above_m"], gap2pred < f["gap_control_below_m"]
    use_speed = above | (~below & (mode == 0.0))
    new_mode = np.where(above, 0.0, np.where(below, 1.0, mode))
    d0 = np.where(xiao, np.where(speed != 0.0, pymax(0.0, pymin(75.0 / speed - 5.0, 2.0)), 2.0), 0.0)
    e = gap2pred - time_gap * speed - d0
    dv = leader_speed - speed
    gap_mode = (np.abs(e) < 0.2) & (np.abs(v_err) < 0.1)
    ca = ~gap_mode & (e < 0.0)
    a_gap = np.where(gap_mode, f["gap_gain_speed"] * dv + f["gap_gain_space"] * e,
                     np.where(ca, f["collision_gain_speed"] * dv + f["collision_gain_space"] * e,
                              f["gap_closing_gain_speed"] * dv + f["gap_closing_gain_space"] * e))
    code = np.where(use_speed, SPEED, np.where(gap_mode, GAP, np.where(ca, COLLISION, CLOSING)))
    a = np.where(use_speed, f["speed_control_gain"] * v_err, a_gap)
    return a, np.where(use_speed, np.nan, e), code, new_mode


def acc_step_arrays(speed, s_fgap, leader_speed, has_leader, p: ACCArrays, dt, extra) -> dict:
    """``acc_step`` elementwise, in its operation order; ``bound`` as codes into ``BOUNDS``."""
    f = p.f
    (mode,) = extra["memory"]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        v_lane = lane_speed_arrays(speed, f["desired_speed_mps"], f["max_speed_mps"], f["max_accel_mps2"],
                                   f["max_decel_mps2"], dt)
        gap2pred = s_fgap - f["min_gap_m"]
        a, e, code, new_mode = acc_law_arrays(f, p.xiao, gap2pred, speed, leader_speed, f["desired_speed_mps"],
                                              mode, f["time_gap_s"])
        v_acc = pymax(0.0, speed + a * dt)
        v_safe = safe_follow_speed_arrays(gap2pred, speed, leader_speed, f["max_decel_mps2"], f["leader_decel_mps2"],
                                          f["emergency_decel_mps2"], f["time_gap_s"], dt, False)
        capped = p.cap & (v_safe + f["emergency_override_mps"] < v_acc)
        v_acc = np.where(capped, v_safe + f["emergency_override_mps"], v_acc)
        code = np.where(capped, CAP, code)
        lim = v_lane < v_acc
        v_pos = np.where(lim, v_lane, v_acc)
        code = np.where(lim, LIMIT, code)
        v_pos = np.where(has_leader, v_pos, v_lane)
        code = np.where(has_leader, code, FREE)
        nxt = finalize_arrays(speed, v_pos, f["desired_speed_mps"], f["max_speed_mps"], f["max_accel_mps2"],
                              f["max_decel_mps2"], f["emergency_decel_mps2"], dt)
    return {"speed_next_mps": nxt, "desired_accel_mps2": np.where(has_leader, a, np.nan),
            "spacing_error_m": np.where(has_leader, e, np.nan), "v_safe_mps": np.where(has_leader, v_safe, np.nan),
            "s_fgap_m": s_fgap, "bound": bound_of_arrays(nxt, v_pos, code).astype(np.int8),
            "memory": (np.where(has_leader, new_mode, mode),)}


MODEL = register(ControllerModel(
    name="acc", params=ACCParams, step=acc_step, arrays=ACCArrays.of, step_arrays=acc_step_arrays,
    internals=("s_fgap_m", "desired_accel_mps2", "spacing_error_m", "v_safe_mps"), bounds=BOUNDS,
    summary="SUMO's ACC (MSCFModel_ACC 1.28): speed, gap, gap-closing and collision-avoidance laws, SUMO's cap",
    memory=(("mode", 0.0),),
))
