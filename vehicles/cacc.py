"""SUMO's CACC (``MSCFModel_CACC``, after Milanés & Shladover 2014 and Xiao, Wang & van Arem 2017), with
SUMO's safety cap and speed bounds; without fresh V2X from its predecessor it runs SUMO's ACC law.

Source: SUMO 1.28, ``src/microsim/cfmodels/MSCFModel_CACC.cpp`` (defaults lines 56-102,
``followSpeed`` 147-175, ``_v`` / ``speedSpeedControl`` / ``speedGapControl`` 285-500), as a SUMO
1.28 source digest cites them (the v1_28_0 tag could not be fetched here: docs/model.md, "CACC (SUMO)").
Communications override mode 0 (SUMO's default). gap2pred = s^fgap - minGap, vErr = v - v_des, a the
vehicle's own acceleration over the last step (SUMO's ``veh->getAcceleration()``):

* mode: time gap tg = gap2pred / max(0.001, v), e = gap2pred - T v; tg > 2 and e > 1.66: speed
  control (mode 0); tg < 1.5: gap control (mode 1); otherwise the mode of the step before (memory
  ``mode``, 0 at the start: SUMO's ``CACC_ControlMode``);
* speed control (cruise): v' = v + k_sc vErr dt;
* gap control with fresh V2X from the predecessor (SUMO: the leader is a CACC vehicle):
  ė = v_L - v - T a; gap mode if 0 < e < 0.2 and vErr < 0.1: v' = v + k_g e + k_gd ė; collision
  avoidance if e < 0: v' = v + k_ca e + k_cad ė; else gap closing: v' = v + k_gc e + k_gcd ė
  (per step, not per second);
* gap control without (the ACC fallback, SUMO: the leader is not a CACC vehicle): SUMO's ACC ``_v``
  (``vehicles.acc``) at the time gap ``acc_time_gap_s`` (headwayTimeCACCToACC) with the ACC gains;
  its own mode is never updated inside CACC (CACC's ``_v`` has set lastUpdateTime first), so it
  stays at its initial speed control in the 100-120 m band;
* below a 0.1 s step: v' = v + (v' - v) 10 dt (SUMO's per-step gains; the ACC fallback's too);
* v' = max(0, v'); the cap: if vSafe + min(2, gap2pred) < v' then max(0, vSafe + min(2, gap2pred)),
  vSafe SUMO's ``maximumSafeFollowSpeed`` with onInsertion = true (no emergency refinement);
* the lane and the bounds as in ``vehicles.acc`` (``planMoveInternal``, ``finalizeSpeed``).

The fallback is recorded per step (``v2x_fallback``: 1.0 with a leader but no fresh V2X from it) and
the recording derives ``controller_fallback`` / ``controller_resume`` events from it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

from vehicles._config import Ge, Le, params
from vehicles._numpy import np
from vehicles.acc import BOUNDS as ACC_BOUNDS
from vehicles.acc import (
    LIMIT,
    acc_law,
    acc_law_arrays,
    bound_of,
    finalize,
    finalize_arrays,
    lane_speed,
    lane_speed_arrays,
    safe_follow_speed,
    safe_follow_speed_arrays,
)
from vehicles.exact import pymax, pymin
from vehicles.registry import ControllerModel, field_arrays, register

ACC_GAINS = ("gap_closing_gain_speed", "gap_closing_gain_space", "gap_gain_speed",
             "gap_gain_space", "collision_gain_speed", "collision_gain_space")


@params
class CACCParams:
    """SUMO's CACC; defaults are SUMO's (``MSCFModel_CACC.cpp``, the ACC fallback's ``MSCFModel_ACC.cpp``,
    a passenger vType); SUMO's names in comments."""

    model: Literal["cacc"] = "cacc"
    time_gap_s: Annotated[float, Ge(0.1), Le(5)] = 1.0  # tau
    desired_speed_mps: Annotated[float, Ge(0.1), Le(60)] = 25.0  # the lane's vehicle max speed
    max_speed_mps: Annotated[float, Ge(0.1), Le(70)] = 55.55  # maxSpeed
    min_gap_m: Annotated[float, Ge(0), Le(20)] = 2.5  # minGap
    max_accel_mps2: Annotated[float, Ge(0.01), Le(20)] = 2.6  # accel
    max_decel_mps2: Annotated[float, Ge(0.01), Le(20)] = 4.5  # decel
    emergency_decel_mps2: Annotated[float, Ge(0.01), Le(30)] = 9.0  # emergencyDecel
    leader_decel_mps2: Annotated[float, Ge(0.01), Le(20)] = 4.5  # the leader's apparentDecel
    speed_control_gain: Annotated[float, Ge(-10), Le(0)] = -0.4  # speedControlGainCACC
    gap_closing_gain_gap: Annotated[float, Ge(0), Le(2)] = 0.005  # gapClosingControlGainGap
    gap_closing_gain_gap_dot: Annotated[float, Ge(0), Le(2)] = 0.05  # gapClosingControlGainGapDot
    gap_gain_gap: Annotated[float, Ge(0), Le(2)] = 0.45  # gapControlGainGap
    gap_gain_gap_dot: Annotated[float, Ge(0), Le(2)] = 0.0125  # gapControlGainGapDot
    collision_gain_gap: Annotated[float, Ge(0), Le(2)] = 0.45  # collisionAvoidanceGainGap
    collision_gain_gap_dot: Annotated[float, Ge(0), Le(2)] = 0.05  # collisionAvoidanceGainGapDot
    speed_control_min_gap_m: Annotated[float, Ge(0), Le(100)] = 1.66  # speedControlMinGap
    speed_control_time_gap_s: Annotated[float, Ge(0), Le(20)] = 2.0  # fixed in SUMO
    gap_control_time_gap_s: Annotated[float, Ge(0), Le(20)] = 1.5  # fixed in SUMO
    emergency_override_mps: Annotated[float, Ge(0), Le(50)] = 2.0  # collisionAvoidanceOverride
    acc_time_gap_s: Annotated[float, Ge(0.1), Le(5)] = 1.0  # headwayTimeCACCToACC
    # the ACC fallback's gains (SUMO's ACC attributes of the same vType; ACC's defaults). Its speed
    # control (gap2pred > 100 m while CACC is in gap control: above 66 m/s) keeps ACC's -0.4.
    acc_gap_closing_gain_speed: Annotated[float, Ge(0), Le(10)] = 0.8
    acc_gap_closing_gain_space: Annotated[float, Ge(0), Le(10)] = 0.04
    acc_gap_gain_speed: Annotated[float, Ge(0), Le(10)] = 0.07
    acc_gap_gain_space: Annotated[float, Ge(0), Le(10)] = 0.23
    acc_collision_gain_speed: Annotated[float, Ge(0), Le(10)] = 0.23
    acc_collision_gain_space: Annotated[float, Ge(0), Le(10)] = 0.8
    safety_cap: Literal["sumo", "none"] = "sumo"


@dataclass(frozen=True, slots=True)
class CACCTerms:
    speed_next_mps: float
    desired_accel_mps2: float  # (v' - v) / dt of the law, before the cap and the bounds
    spacing_error_m: float  # e of the gap law in use (nan in speed control and without a leader)
    v_safe_mps: float  # SUMO's maximumSafeFollowSpeed (nan without a leader)
    v2x_fallback: float  # 1.0: a leader but no fresh V2X from it (the ACC law in gap control)
    s_fgap_m: float
    bound: str
    memory: tuple  # (mode,): 0 speed control, 1 gap control


BOUNDS = ("cruise", "acc_fallback", "cacc_gap", "cacc_gap_closing", "cacc_collision_avoidance", "safety_cap",
          "free", "speed_limit", "accel_limit", "decel_limit")
CRUISE, FALLBACK, C_GAP, C_CLOSING, C_COLLISION, CAP, FREE = range(7)
# vehicles.acc's codes of the shared bounds -> ours
_SHARED = {name: BOUNDS.index(name) for name in ("speed_limit", "accel_limit", "decel_limit")}


@dataclass(frozen=True)
class _ACCGains:
    """What ``vehicles.acc.acc_law`` reads, from a CACC's fallback fields."""

    gap_closing_gain_speed: float
    gap_closing_gain_space: float
    gap_gain_speed: float
    gap_gain_space: float
    collision_gain_speed: float
    collision_gain_space: float
    speed_control_gain: float = -0.4  # ACC's default (unreachable: module docstring)
    speed_control_above_m: float = 120.0  # fixed in SUMO
    gap_control_below_m: float = 100.0
    gap_margin: str = "xiao2018"


@functools.lru_cache(maxsize=256)
def _acc_of(p: CACCParams) -> _ACCGains:
    return _ACCGains(*(getattr(p, "acc_" + g) for g in ACC_GAINS))


def _ours(code: int) -> int:
    """vehicles.acc's bound code (a shared bound) -> ours."""
    return _SHARED[ACC_BOUNDS[code]]


def cacc_step(speed_mps, s_fgap_m, leader_speed_mps, p: CACCParams, dt_s, extra) -> CACCTerms:
    """One SUMO CACC decision (module docstring); ``extra``: v2x_fresh, accel_mps2, memory (mode,)."""
    (mode,) = extra["memory"]
    v = speed_mps
    v_lane = lane_speed(v, p.desired_speed_mps, p.max_speed_mps, p.max_accel_mps2, p.max_decel_mps2, dt_s)
    if leader_speed_mps is None:
        nxt = finalize(v, v_lane, p.desired_speed_mps, p.max_speed_mps, p.max_accel_mps2,
                       p.max_decel_mps2, p.emergency_decel_mps2, dt_s)
        code = FREE if nxt == v_lane else _ours(bound_of(nxt, v_lane, 0))
        return CACCTerms(nxt, math.nan, math.nan, math.nan, 0.0, s_fgap_m, BOUNDS[code], (mode,))
    fresh = bool(extra["v2x_fresh"])
    gap2pred = s_fgap_m - p.min_gap_m
    v_err = v - p.desired_speed_mps
    time_gap = gap2pred / max(0.001, v)
    e = gap2pred - p.time_gap_s * v
    if time_gap > p.speed_control_time_gap_s and e > p.speed_control_min_gap_m:
        gap_law, new_mode = False, 0.0
    elif time_gap < p.gap_control_time_gap_s:
        gap_law, new_mode = True, 1.0
    else:
        gap_law, new_mode = mode != 0.0, mode
    if not gap_law:
        law, err, code = v + p.speed_control_gain * v_err * dt_s, math.nan, CRUISE
    elif not fresh:
        a, err, _, _ = acc_law(gap2pred, v, leader_speed_mps, p.desired_speed_mps, 0.0, _acc_of(p), p.acc_time_gap_s)
        law, code = max(0.0, v + a * dt_s), FALLBACK
    else:
        err = e
        e_dot = leader_speed_mps - v - p.time_gap_s * extra["accel_mps2"]
        if 0.0 < e < 0.2 and v_err < 0.1:
            law, code = v + p.gap_gain_gap * e + p.gap_gain_gap_dot * e_dot, C_GAP
        elif e < 0.0:
            law, code = v + p.collision_gain_gap * e + p.collision_gain_gap_dot * e_dot, C_COLLISION
        else:
            law, code = v + p.gap_closing_gain_gap * e + p.gap_closing_gain_gap_dot * e_dot, C_CLOSING
    if dt_s < 0.1:
        law = v + (law - v) * 10.0 * dt_s
    law = max(0.0, law)
    desired = (law - v) / dt_s
    v_safe = safe_follow_speed(gap2pred, v, leader_speed_mps, p.max_decel_mps2, p.leader_decel_mps2,
                               p.emergency_decel_mps2, p.time_gap_s, dt_s, True)
    override = min(p.emergency_override_mps, gap2pred)
    if p.safety_cap == "sumo" and v_safe + override < law:
        law, code = max(0.0, v_safe + override), CAP
    v_pos = law
    if v_lane < v_pos:
        v_pos, code = v_lane, BOUNDS.index("speed_limit")
    nxt = finalize(v, v_pos, p.desired_speed_mps, p.max_speed_mps, p.max_accel_mps2,
                   p.max_decel_mps2, p.emergency_decel_mps2, dt_s)
    if nxt != v_pos:
        code = _ours(bound_of(nxt, v_pos, LIMIT))
    return CACCTerms(nxt, desired, err, v_safe, 0.0 if fresh else 1.0, s_fgap_m, BOUNDS[code], (new_mode,))


# ---------------------------------------------------------------- the array form (batch engine)
@dataclass(frozen=True)
class CACCArrays:
    """``CACCParams`` fields as arrays; ``acc`` the fallback's gains under ``vehicles.acc``'s names."""

    f: dict
    acc: dict
    cap: np.ndarray  # safety_cap == "sumo"

    @classmethod
    def of(cls, rows: Sequence[Sequence[CACCParams]]) -> CACCArrays:
        f = field_arrays(rows)
        shape = f["time_gap_s"].shape
        acc = {g: f["acc_" + g] for g in ACC_GAINS}
        acc["speed_control_above_m"], acc["gap_control_below_m"] = np.full(shape, 120.0), np.full(shape, 100.0)
        acc["speed_control_gain"] = np.full(shape, -0.4)
        return cls(f=f, acc=acc, cap=f["safety_cap"] == "sumo")


def cacc_step_arrays(speed, s_fgap, leader_speed, has_leader, p: CACCArrays, dt, extra) -> dict:
    """``cacc_step`` elementwise, in its operation order; ``bound`` as codes into ``BOUNDS``."""
    f = p.f
    (mode,) = extra["memory"]
    fresh = np.asarray(extra["v2x_fresh"], dtype=bool)
    v = speed
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        v_lane = lane_speed_arrays(v, f["desired_speed_mps"], f["max_speed_mps"], f["max_accel_mps2"],
                                   f["max_decel_mps2"], dt)
        gap2pred = s_fgap - f["min_gap_m"]
        v_err = v - f["desired_speed_mps"]
        time_gap = gap2pred / pymax(0.001, v)
        e = gap2pred - f["time_gap_s"] * v
        cruise = (time_gap > f["speed_control_time_gap_s"]) & (e > f["speed_control_min_gap_m"])
        close = ~cruise & (time_gap < f["gap_control_time_gap_s"])
        gap_law = close | (~cruise & (mode != 0.0))
        new_mode = np.where(cruise, 0.0, np.where(close, 1.0, mode))
        a_acc, e_acc, _, _ = acc_law_arrays(p.acc, True, gap2pred, v, leader_speed, f["desired_speed_mps"],
                                            0.0, f["acc_time_gap_s"])
        e_dot = leader_speed - v - f["time_gap_s"] * extra["accel_mps2"]
        gap_mode = (0.0 < e) & (e < 0.2) & (v_err < 0.1)
        ca = ~gap_mode & (e < 0.0)
        coop = np.where(gap_mode, v + f["gap_gain_gap"] * e + f["gap_gain_gap_dot"] * e_dot,
                        np.where(ca, v + f["collision_gain_gap"] * e + f["collision_gain_gap_dot"] * e_dot,
                                 v + f["gap_closing_gain_gap"] * e + f["gap_closing_gain_gap_dot"] * e_dot))
        coop_code = np.where(gap_mode, C_GAP, np.where(ca, C_COLLISION, C_CLOSING))
        law = np.where(~gap_law, v + f["speed_control_gain"] * v_err * dt,
                       np.where(fresh, coop, pymax(0.0, v + a_acc * dt)))
        err = np.where(~gap_law, np.nan, np.where(fresh, e, e_acc))
        code = np.where(~gap_law, CRUISE, np.where(fresh, coop_code, FALLBACK))
        if dt < 0.1:
            law = v + (law - v) * 10.0 * dt
        law = pymax(0.0, law)
        desired = (law - v) / dt
        v_safe = safe_follow_speed_arrays(gap2pred, v, leader_speed, f["max_decel_mps2"], f["leader_decel_mps2"],
                                          f["emergency_decel_mps2"], f["time_gap_s"], dt, True)
        override = pymin(f["emergency_override_mps"], gap2pred)
        capped = p.cap & (v_safe + override < law)
        law = np.where(capped, pymax(0.0, v_safe + override), law)
        code = np.where(capped, CAP, code)
        lim = v_lane < law
        v_pos = np.where(lim, v_lane, law)
        code = np.where(lim, _SHARED["speed_limit"], code)
        v_pos = np.where(has_leader, v_pos, v_lane)
        code = np.where(has_leader, code, FREE)
        nxt = finalize_arrays(v, v_pos, f["desired_speed_mps"], f["max_speed_mps"], f["max_accel_mps2"],
                              f["max_decel_mps2"], f["emergency_decel_mps2"], dt)
        code = np.where(nxt == v_pos, code, np.where(nxt < v_pos, _SHARED["accel_limit"], _SHARED["decel_limit"]))
    return {"speed_next_mps": nxt, "desired_accel_mps2": np.where(has_leader, desired, np.nan),
            "spacing_error_m": np.where(has_leader, err, np.nan), "v_safe_mps": np.where(has_leader, v_safe, np.nan),
            "v2x_fallback": np.where(has_leader & ~fresh, 1.0, 0.0), "s_fgap_m": s_fgap,
            "bound": code.astype(np.int8), "memory": (np.where(has_leader, new_mode, mode),)}


MODEL = register(ControllerModel(
    name="cacc", params=CACCParams, step=cacc_step, arrays=CACCArrays.of, step_arrays=cacc_step_arrays,
    internals=("s_fgap_m", "desired_accel_mps2", "spacing_error_m", "v_safe_mps", "v2x_fallback"), bounds=BOUNDS,
    summary="SUMO's CACC (MSCFModel_CACC 1.28): cruise, gap, gap-closing, collision avoidance; ACC without V2X",
    inputs=("accel_mps2", "v2x_fresh"), memory=(("mode", 0.0),), fallback="v2x_fallback",
))
