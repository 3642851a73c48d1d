"""Ploeg et al. 2011's CACC ("Design and experimental evaluation of cooperative adaptive cruise
control", ITSC 2011), with graceful degradation when V2X times out (after Ploeg et al. 2015, "Graceful
degradation of CACC": the predecessor's acceleration estimated from the sensor, a larger time gap).

The law (every reading that is not in the paper is a field below; docs/model.md, "Ploeg CACC"):

* constant time-gap spacing: e = s^fgap - (r + h v) (s^fgap the bumper gap of eq. 1);
* ė = v_L - v - h a (a: the vehicle's own acceleration over the last step);
* the controller state u (the desired acceleration), u̇ = (-u + k_p e + k_d ė + a_L) / h, by an
  Euler step: u' = u + dt (-u + k_p e + k_d ė + a_L) / h. a_L is the predecessor's acceleration as its
  beacon carries it (the paper sends the predecessor's u; the testbed's beacons carry the realised
  acceleration);
* without fresh V2X from the predecessor (degraded): h -> ``degraded_time_gap_s`` and a_L -> the
  sensor's estimate (v_L - v_L,prev) / dt, low-passed with ``estimate_filter_s`` (``"zero"``: a_L = 0,
  plain ACC);
* the command u_c = min(u', k_cc (v_des - v)) (a cruise controller caps it, as Plexe does) within
  [-b, a_max]; without a leader u_c = k_cc (v_des - v) within the same bounds and u' = u_c;
* the first-order actuator lag ȧ = (u_c - a) / tau: a' = u_c + (a - u_c) exp(-dt / tau) (``exact``)
  or a + dt (u_c - a) / tau (``euler``); tau = 0: a' = u_c;
* v' = max(0, v + a' dt).

Memory: (u, the leader speed of the step before (nan: none), the acceleration estimate).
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


@params
class PloegParams:
    """Ploeg et al. 2011's gains and time gap (the paper's experiments); the rest is documented choices."""

    model: Literal["ploeg"] = "ploeg"
    time_gap_s: Annotated[float, Ge(0.05), Le(5)] = 0.7  # h
    standstill_gap_m: Annotated[float, Ge(0), Le(20)] = 2.0  # r (Plexe's 2 m; the paper's r)
    kp_per_s2: Annotated[float, Ge(0), Le(10)] = 0.2  # k_p
    kd_per_s: Annotated[float, Ge(0), Le(10)] = 0.7  # k_d
    actuator_lag_s: Annotated[float, Ge(0), Le(2)] = 0.1  # tau (the paper's vehicles)
    lag: Literal["exact", "euler"] = "exact"  # the lag's discretisation
    desired_speed_mps: Annotated[float, Ge(0.1), Le(60)] = 25.0  # v_des of the cruise controller
    cruise_gain_per_s: Annotated[float, Ge(0.01), Le(10)] = 1.0  # k_cc (Plexe's ccKp)
    max_accel_mps2: Annotated[float, Ge(0.01), Le(20)] = 2.5
    max_decel_mps2: Annotated[float, Ge(0.01), Le(20)] = 4.0
    # degradation without fresh V2X from the predecessor (Ploeg et al. 2015)
    degraded_time_gap_s: Annotated[float, Ge(0.05), Le(10)] = 1.5
    degraded_leader_accel: Literal["sensor_estimate", "zero"] = "sensor_estimate"
    estimate_filter_s: Annotated[float, Ge(0), Le(10)] = 0.5  # first-order low pass of the estimate


@dataclass(frozen=True, slots=True)
class PloegTerms:
    speed_next_mps: float
    desired_accel_mps2: float  # the command u_c
    spacing_error_m: float  # e (nan without a leader)
    leader_accel_mps2: float  # a_L used (V2X or the estimate; nan without a leader)
    v2x_fallback: float  # 1.0: degraded (a leader, no fresh V2X from it)
    s_fgap_m: float
    bound: str
    memory: tuple  # (u, leader speed of the step before, acceleration estimate)


BOUNDS = ("ploeg", "ploeg_degraded", "cruise", "free", "accel_limit", "decel_limit", "stop")
PLOEG, DEGRADED, CRUISE, FREE, ACCEL_LIMIT, DECEL_LIMIT, STOP = range(len(BOUNDS))


def _lag_factor(p: PloegParams, dt: float) -> float:
    """The weight of the old acceleration in a' (0: no lag)."""
    if p.actuator_lag_s == 0.0:
        return 0.0
    return math.exp(-dt / p.actuator_lag_s) if p.lag == "exact" else 1.0 - dt / p.actuator_lag_s


def ploeg_problems(p: PloegParams, step_s: float) -> list[str]:
    """The euler lag a' = a + dt (u_c - a) / tau weighs the old acceleration by 1 - dt / tau: for
    dt / tau > 2 that is below -1 and the acceleration oscillates with a growing amplitude (the run
    diverges to inf), so such a tau is refused at that step (``exact`` is stable for every tau)."""
    if p.lag == "euler" and p.actuator_lag_s > 0 and step_s / p.actuator_lag_s > 2.0:
        return [f"actuator_lag_s: the euler lag is unstable for step_s / actuator_lag_s > 2 (got {step_s:g} / "
                f"{p.actuator_lag_s:g} = {step_s / p.actuator_lag_s:.3g}): use actuator_lag_s >= {step_s / 2:g}, "
                "lag: exact, or a shorter step_s"]
    return []


def ploeg_step(speed_mps, s_fgap_m, leader_speed_mps, p: PloegParams, dt_s, extra) -> PloegTerms:
    """One Ploeg CACC decision (module docstring); ``extra``: accel_mps2, v2x_fresh, leader_accel_mps2, memory."""
    u, v_prev, est = extra["memory"]
    v, a = speed_mps, extra["accel_mps2"]
    cruise = p.cruise_gain_per_s * (p.desired_speed_mps - v)
    if leader_speed_mps is None:
        cmd, code, e, a_l, fallback = cruise, FREE, math.nan, math.nan, 0.0
        u_new, v_prev_new, est_new = cruise, math.nan, est
    else:
        fresh = bool(extra["v2x_fresh"])
        raw = (leader_speed_mps - v_prev) / dt_s if v_prev == v_prev else 0.0
        est_new = est + dt_s / (p.estimate_filter_s + dt_s) * (raw - est)
        if fresh:
            h, a_l, code, fallback = p.time_gap_s, extra["leader_accel_mps2"], PLOEG, 0.0
        else:
            h, code, fallback = p.degraded_time_gap_s, DEGRADED, 1.0
            a_l = est_new if p.degraded_leader_accel == "sensor_estimate" else 0.0
        e = s_fgap_m - (p.standstill_gap_m + h * v)
        e_dot = leader_speed_mps - v - h * a
        u_new = u + dt_s * (-u + p.kp_per_s2 * e + p.kd_per_s * e_dot + a_l) / h
        cmd = u_new
        if cruise < cmd:
            cmd, code = cruise, CRUISE
        v_prev_new = leader_speed_mps
    if cmd > p.max_accel_mps2:
        cmd, code = p.max_accel_mps2, ACCEL_LIMIT
    elif cmd < -p.max_decel_mps2:
        cmd, code = -p.max_decel_mps2, DECEL_LIMIT
    k = _lag_factor(p, dt_s)
    a_next = cmd + (a - cmd) * k
    nxt = v + a_next * dt_s
    if nxt < 0.0:
        nxt, code = 0.0, STOP
    return PloegTerms(nxt, cmd, e, a_l, fallback, s_fgap_m, BOUNDS[code], (u_new, v_prev_new, est_new))


# ---------------------------------------------------------------- the array form (batch engine)
@dataclass(frozen=True)
class PloegArrays:
    """``PloegParams`` fields as arrays; ``lag_k`` the lag's weight per step length (``_lag_factor``)."""

    f: dict
    rows: tuple
    sensor_estimate: np.ndarray
    _k: dict

    @classmethod
    def of(cls, rows: Sequence[Sequence[PloegParams]]) -> PloegArrays:
        f = field_arrays(rows)
        return cls(f=f, rows=tuple(tuple(r) for r in rows),
                   sensor_estimate=f["degraded_leader_accel"] == "sensor_estimate", _k={})

    def lag_k(self, dt: float) -> np.ndarray:
        k = self._k.get(dt)
        if k is None:
            k = np.array([[_lag_factor(p, dt) for p in row] for row in self.rows], dtype=float)
            self._k[dt] = k
        return k


def ploeg_step_arrays(speed, s_fgap, leader_speed, has_leader, p: PloegArrays, dt, extra) -> dict:
    """``ploeg_step`` elementwise, in its operation order; ``bound`` as codes into ``BOUNDS``."""
    f = p.f
    u, v_prev, est = extra["memory"]
    fresh = np.asarray(extra["v2x_fresh"], dtype=bool)
    v, a = speed, extra["accel_mps2"]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        cruise = f["cruise_gain_per_s"] * (f["desired_speed_mps"] - v)
        raw = np.where(v_prev == v_prev, (leader_speed - v_prev) / dt, 0.0)
        est_l = est + dt / (f["estimate_filter_s"] + dt) * (raw - est)
        h = np.where(fresh, f["time_gap_s"], f["degraded_time_gap_s"])
        a_l = np.where(fresh, extra["leader_accel_mps2"], np.where(p.sensor_estimate, est_l, 0.0))
        e = s_fgap - (f["standstill_gap_m"] + h * v)
        e_dot = leader_speed - v - h * a
        u_l = u + dt * (-u + f["kp_per_s2"] * e + f["kd_per_s"] * e_dot + a_l) / h
        capped = cruise < u_l
        cmd = np.where(has_leader, np.where(capped, cruise, u_l), cruise)
        code = np.where(has_leader, np.where(capped, CRUISE, np.where(fresh, PLOEG, DEGRADED)), FREE)
        hi = cmd > f["max_accel_mps2"]
        lo = ~hi & (cmd < -f["max_decel_mps2"])
        cmd = np.where(hi, f["max_accel_mps2"], np.where(lo, -f["max_decel_mps2"], cmd))
        code = np.where(hi, ACCEL_LIMIT, np.where(lo, DECEL_LIMIT, code))
        a_next = cmd + (a - cmd) * p.lag_k(dt)
        nxt = v + a_next * dt
        stop = nxt < 0.0
        nxt = np.where(stop, 0.0, nxt)
        code = np.where(stop, STOP, code)
    memory = (np.where(has_leader, u_l, cruise), np.where(has_leader, leader_speed, np.nan),
              np.where(has_leader, est_l, est))
    return {"speed_next_mps": nxt, "desired_accel_mps2": cmd, "spacing_error_m": np.where(has_leader, e, np.nan),
            "leader_accel_mps2": np.where(has_leader, a_l, np.nan),
            "v2x_fallback": np.where(has_leader & ~fresh, 1.0, 0.0), "s_fgap_m": s_fgap,
            "bound": code.astype(np.int8), "memory": memory}


MODEL = register(ControllerModel(
    name="ploeg", params=PloegParams, step=ploeg_step, arrays=PloegArrays.of, step_arrays=ploeg_step_arrays,
    internals=("s_fgap_m", "desired_accel_mps2", "spacing_error_m", "leader_accel_mps2", "v2x_fallback"),
    bounds=BOUNDS, summary="Ploeg et al. 2011's CACC (gap error, its derivative, the predecessor's acceleration; "
                           "actuator lag), degrading to a sensor estimate and a larger time gap without V2X",
    inputs=("accel_mps2", "v2x_fresh", "leader_accel_mps2"),
    memory=(("u", 0.0), ("leader_speed", math.nan), ("accel_estimate", 0.0)), fallback="v2x_fallback",
    problems=ploeg_problems,
))
