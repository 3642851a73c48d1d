"""Intelligent Driver Model (IDM) as the paper writes it: eq. 32 with s^safe from eq. 30, Table 2.

``idm_step`` (scalar) and ``idm_step_arrays`` (elementwise, the batch engine's; the same bits).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

from vehicles._config import Ge, Gt, Le, params
from vehicles._numpy import np
from vehicles.exact import filled, pow_exact, pymax
from vehicles.registry import ControllerModel, field_arrays, register


@params
class IDMParams:
    """IDM parameters; defaults are the paper's Table 2."""

    model: Literal["idm"] = "idm"
    # Lower bounds well above 0: eq. 30 divides by 2 sqrt(a b) and eq. 32 by v0 and s^fgap, so values
    # near 0 (1e-300) made the step overflow (OverflowError) instead of running (found by
    # tests/unit/test_registry.py's property test).
    max_accel_mps2: Annotated[float, Ge(0.01), Le(20)] = 1.5  # a (a^max in eq. 29)
    max_decel_mps2: Annotated[float, Ge(0.01), Le(20)] = 1.5  # b (b^max, "comfortable braking")
    standstill_gap_m: Annotated[float, Ge(0), Le(100)] = 2.0  # s^0
    free_flow_speed_mps: Annotated[float, Ge(0.1), Le(100)] = 25.0  # v^freeflow (v^splim)
    time_headway_s: Annotated[float, Ge(0), Le(10)] = 0.1  # T
    accel_exponent: Annotated[float, Gt(0), Le(20)] = 4.0  # delta
    # Alternatives (docs/model.md): IDM's braking is unbounded as written.
    decel_limit: Literal["none", "b_max"] = "none"
    min_gap_m: Annotated[float, Ge(0.001), Le(1)] = 0.01  # floor of s^fgap in eq. 32's ratio


@dataclass(frozen=True, slots=True)
class IDMTerms:
    speed_next_mps: float  # eq. 32
    accel_mps2: float  # the bracket of eq. 32 times a^max
    fspeed_mps: float
    s_fgap_m: float
    s_safe_m: float  # eq. 30
    s_net_m: float  # eq. 31
    bound: str  # 'idm', 'decel_limit' or 'stop'


def idm_safe_gap_m(speed_mps: float, fspeed_mps: float, p: IDMParams) -> float:
    """Eq. 30: s^safe = s^0 + max(0, v T + v dv / (2 sqrt(a b))), dv = v - v^fspeed."""
    dv = speed_mps - fspeed_mps
    dyn = speed_mps * p.time_headway_s + speed_mps * dv / (
        2.0 * math.sqrt(p.max_accel_mps2 * p.max_decel_mps2)
    )
    return p.standstill_gap_m + max(0.0, dyn)


def idm_step(
    speed_mps: float,
    s_fgap_m: float,
    leader_speed_mps: float | None,
    p: IDMParams,
    dt_s: float,
) -> IDMTerms:
    """One IDM decision, eq. 32: v(t+dt) = v + dt a^max [1 - (v/v0)^delta - (s^safe/s^fgap)^2]."""
    fspeed = p.free_flow_speed_mps if leader_speed_mps is None else leader_speed_mps
    s_safe = idm_safe_gap_m(speed_mps, fspeed, p)
    gap = max(s_fgap_m, p.min_gap_m)
    accel = p.max_accel_mps2 * (
        1.0 - (speed_mps / p.free_flow_speed_mps) ** p.accel_exponent - (s_safe / gap) ** 2
    )
    speed_next, bound = speed_mps + dt_s * accel, "idm"
    if p.decel_limit == "b_max" and accel < -p.max_decel_mps2:
        speed_next, bound = speed_mps - p.max_decel_mps2 * dt_s, "decel_limit"
    if speed_next < 0.0:
        speed_next, bound = 0.0, "stop"
    return IDMTerms(
        speed_next_mps=speed_next, accel_mps2=accel, fspeed_mps=fspeed, s_fgap_m=s_fgap_m,
        s_safe_m=s_safe, s_net_m=s_fgap_m - s_safe, bound=bound,
    )


# ---------------------------------------------------------------- the array form (batch engine)
BOUNDS = ("idm", "decel_limit", "stop")  # the scalar's bound values; array codes
IDM, LIMIT, STOP = range(len(BOUNDS))


@dataclass(frozen=True)
class IDMArrays:
    """``IDMParams`` fields as arrays; ``two_sqrt_ab`` is eq. 30's ``2 sqrt(a b)``."""

    max_accel_mps2: np.ndarray
    max_decel_mps2: np.ndarray
    standstill_gap_m: np.ndarray
    free_flow_speed_mps: np.ndarray
    time_headway_s: np.ndarray
    accel_exponent: np.ndarray
    decel_limit: np.ndarray
    min_gap_m: np.ndarray
    two_sqrt_ab: np.ndarray
    any_decel_limit: bool = True

    @classmethod
    def of(cls, params: Sequence[Sequence[IDMParams]]) -> IDMArrays:
        shape = (len(params), len(params[0]))
        f = field_arrays(params)
        two_sqrt = np.array([[2.0 * math.sqrt(p.max_accel_mps2 * p.max_decel_mps2) for p in row]
                             for row in params], dtype=float).reshape(shape)
        lim = f["decel_limit"] == "b_max"
        return cls(
            max_accel_mps2=f["max_accel_mps2"], max_decel_mps2=f["max_decel_mps2"],
            standstill_gap_m=f["standstill_gap_m"], free_flow_speed_mps=f["free_flow_speed_mps"],
            time_headway_s=f["time_headway_s"], accel_exponent=f["accel_exponent"],
            decel_limit=lim, min_gap_m=f["min_gap_m"], two_sqrt_ab=two_sqrt, any_decel_limit=bool(lim.any()),
        )


def idm_step_arrays(speed, s_fgap, leader_speed, has_leader, p: IDMArrays, dt: float) -> dict:
    """``idm_step`` elementwise, in its operation order; ``bound`` as codes into ``BOUNDS``."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        fspeed = np.where(has_leader, leader_speed, p.free_flow_speed_mps)
        dv = speed - fspeed
        dyn = speed * p.time_headway_s + speed * dv / p.two_sqrt_ab
        s_safe = p.standstill_gap_m + pymax(0.0, dyn)
        gap = pymax(s_fgap, p.min_gap_m)
        accel = p.max_accel_mps2 * (
            1.0 - pow_exact(speed / p.free_flow_speed_mps, p.accel_exponent) - pow_exact(s_safe / gap, 2.0)
        )
        nxt = speed + dt * accel
        bound = filled(np.shape(nxt), IDM, np.int8)
        if p.any_decel_limit:
            lim = p.decel_limit & (accel < -p.max_decel_mps2)
            nxt = np.where(lim, speed - p.max_decel_mps2 * dt, nxt)
            bound = np.where(lim, LIMIT, bound)
        stop = nxt < 0.0
        if stop.any():
            nxt = np.where(stop, 0.0, nxt)
            bound = np.where(stop, STOP, bound)
    return {"speed_next_mps": nxt, "accel_mps2": accel, "fspeed_mps": fspeed, "s_fgap_m": s_fgap,
            "s_safe_m": s_safe, "s_net_m": s_fgap - s_safe, "bound": bound}


MODEL = register(ControllerModel(
    name="idm", params=IDMParams, step=idm_step, arrays=IDMArrays.of, step_arrays=idm_step_arrays,
    internals=("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps"), bounds=BOUNDS,
    summary="Intelligent Driver Model as the paper writes it (eqs. 30-32)",
))
