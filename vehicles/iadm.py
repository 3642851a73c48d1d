"""Information-Aware Driver Model (IADM), eqs. 11-17 of the paper, as a pure function.

``iadm_step`` (scalar) and ``iadm_step_arrays`` (elementwise, the batch engine's; the same bits)
map the CAV's own speed and its fused view of the vehicle ahead (eq. 1, computed in
``vehicles.perception``) to the speed at t + dt. Every intermediate term of the paper is returned so
the recorder can log it and the tests can pin it. See docs/model.md for the readings chosen where the
paper is ambiguous; each alternative is a field of ``IADMParams``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

from vehicles._config import Ge, Gt, Le, params
from vehicles._numpy import np
from vehicles.exact import pymax, pymin, tanh_exact
from vehicles.registry import ControllerModel, field_arrays, register


@params
class IADMParams:
    """IADM parameters (Table 1); symbols of the paper in the comments."""

    model: Literal["iadm"] = "iadm"
    max_accel_mps2: Annotated[float, Gt(0), Le(20)] = 1.5  # a^max, eq. 16
    max_decel_mps2: Annotated[float, Gt(0), Le(20)] = 1.5  # |b^max|, eq. 17 (Table 1: -1.5)
    aggressiveness: Annotated[float, Gt(0), Le(100)] = 1.0  # k, eqs. 16-17
    standstill_gap_m: Annotated[float, Ge(0), Le(100)] = 2.0  # s^0, eq. 15 (Table 2's value)
    free_flow_speed_mps: Annotated[float, Gt(0), Le(100)] = 25.0  # v^freeflow, eq. 11
    # Alternatives for the paper's ambiguities (docs/model.md):
    decel_sign: Literal["negative", "positive"] = "negative"  # sign of b^comf in eq. 13
    negative_radicand: Literal["zero", "ignore"] = "zero"  # eq. 13 when its radicand < 0
    decel_limit: Literal["none", "b_max"] = "none"  # is v(t+dt) >= v(t) - b^max dt enforced?
    speed_equal_tol_mps: Annotated[float, Ge(0), Le(10)] = 0.0  # eq. 16a/16b switch
    constrained_when: Literal["detected", "dec_binding"] = "detected"  # v^fspeed, eq. after 1


@dataclass(frozen=True, slots=True)
class IADMTerms:
    """Every term of eqs. 11-17 for one decision."""

    speed_next_mps: float  # v^CAV(t + dt), eq. 11
    v_acc_mps: float  # eq. 12
    v_free_mps: float  # v^freeflow
    v_dec_mps: float  # eq. 13 (inf when the 'ignore' reading drops it)
    fspeed_mps: float  # v^fspeed
    s_fgap_m: float  # eq. 1 (input)
    s_safe_m: float  # eq. 15
    s_net_m: float  # eq. 14
    a_comf_mps2: float  # eq. 16
    b_comf_mps2: float  # eq. 17
    bound: str  # which term of eq. 11 bound: 'acc', 'free', 'dec' (or 'decel_limit', 'stop')


def safe_gap_m(speed_mps: float, fspeed_mps: float, p: IADMParams, dt_s: float) -> float:
    """Eq. 15: s^safe = s^0 + v dt + max(0, (v - v^fspeed) dt)."""
    return p.standstill_gap_m + speed_mps * dt_s + max(0.0, (speed_mps - fspeed_mps) * dt_s)


def comfort_argument(speed_mps: float, fspeed_mps: float, s_net_m: float, p: IADMParams) -> float:
    """The argument of tanh in eqs. 16-17: |v^fspeed - v| (16a/17a), else |s^fgap - s^safe| (16b/17b)."""
    dv = fspeed_mps - speed_mps
    if abs(dv) > p.speed_equal_tol_mps:  # with the default tolerance 0: exactly 'v^fspeed != v'
        return abs(dv)
    return abs(s_net_m)


def comfort_accel_mps2(x: float, p: IADMParams) -> float:
    """Eq. 16: a^comf = a^max tanh(k x)."""
    return p.max_accel_mps2 * math.tanh(p.aggressiveness * x)


def comfort_decel_mps2(x: float, p: IADMParams) -> float:
    """Eq. 17: b^comf = -b^max tanh(k x); <= 0 in the default reading."""
    b = p.max_decel_mps2 * math.tanh(p.aggressiveness * x)
    return -b if p.decel_sign == "negative" else b


def dec_speed_mps(fspeed_mps: float, b_comf_mps2: float, s_net_m: float, p: IADMParams) -> float:
    """Eq. 13: v^dec = sqrt(v^fspeed^2 - 2 b^comf s^net); a negative radicand per ``negative_radicand``."""
    radicand = fspeed_mps * fspeed_mps - 2.0 * b_comf_mps2 * s_net_m
    if radicand >= 0.0:
        return math.sqrt(radicand)
    return 0.0 if p.negative_radicand == "zero" else math.inf


def _terms(speed_mps: float, fspeed_mps: float, s_fgap_m: float, p: IADMParams, dt_s: float):
    s_safe = safe_gap_m(speed_mps, fspeed_mps, p, dt_s)
    s_net = s_fgap_m - s_safe
    x = comfort_argument(speed_mps, fspeed_mps, s_net, p)
    a_comf = comfort_accel_mps2(x, p)
    b_comf = comfort_decel_mps2(x, p)
    v_acc = speed_mps + a_comf * dt_s
    v_dec = dec_speed_mps(fspeed_mps, b_comf, s_net, p)
    return s_safe, s_net, a_comf, b_comf, v_acc, v_dec


def iadm_step(
    speed_mps: float,
    s_fgap_m: float,
    leader_speed_mps: float | None,
    p: IADMParams,
    dt_s: float,
) -> IADMTerms:
    """One IADM decision (eq. 11).

    ``s_fgap_m`` is eq. 1's fused gap; ``leader_speed_mps`` is v^fveh, or None when no vehicle is
    detected (then v^fspeed = v^freeflow, eq. 7).
    """
    v_free = p.free_flow_speed_mps
    fspeed = v_free if leader_speed_mps is None else leader_speed_mps
    terms = _terms(speed_mps, fspeed, s_fgap_m, p, dt_s)
    if leader_speed_mps is not None and p.constrained_when == "dec_binding" and terms[5] >= v_free:
        fspeed = v_free  # the leader does not constrain the CAV: v^fspeed = v^freeflow
        terms = _terms(speed_mps, fspeed, s_fgap_m, p, dt_s)
    s_safe, s_net, a_comf, b_comf, v_acc, v_dec = terms
    speed_next = min(v_acc, v_free, v_dec)
    bound = "acc" if speed_next == v_acc else ("free" if speed_next == v_free else "dec")
    if p.decel_limit == "b_max" and speed_next < speed_mps - p.max_decel_mps2 * dt_s:
        speed_next, bound = speed_mps - p.max_decel_mps2 * dt_s, "decel_limit"
    if speed_next < 0.0:
        speed_next, bound = 0.0, "stop"
    return IADMTerms(
        speed_next_mps=speed_next, v_acc_mps=v_acc, v_free_mps=v_free, v_dec_mps=v_dec,
        fspeed_mps=fspeed, s_fgap_m=s_fgap_m, s_safe_m=s_safe, s_net_m=s_net,
        a_comf_mps2=a_comf, b_comf_mps2=b_comf, bound=bound,
    )


# ---------------------------------------------------------------- the array form (batch engine)
BOUNDS = ("acc", "free", "dec", "decel_limit", "stop")  # the scalar's bound values; array codes
ACC, FREE, DEC, LIMIT, STOP = range(len(BOUNDS))


@dataclass(frozen=True)
class IADMArrays:
    """``IADMParams`` fields as arrays broadcastable against the state (one value per vehicle)."""

    max_accel_mps2: np.ndarray
    max_decel_mps2: np.ndarray
    aggressiveness: np.ndarray
    standstill_gap_m: np.ndarray
    free_flow_speed_mps: np.ndarray
    decel_negative: np.ndarray  # decel_sign == 'negative'
    radicand_zero: np.ndarray  # negative_radicand == 'zero'
    decel_limit: np.ndarray  # decel_limit == 'b_max'
    speed_equal_tol_mps: np.ndarray
    dec_binding: np.ndarray  # constrained_when == 'dec_binding'
    # what every / any element has, to skip the alternatives no vehicle uses
    all_negative: bool = True
    all_radicand_zero: bool = True
    any_decel_limit: bool = True
    any_dec_binding: bool = True

    @classmethod
    def of(cls, params: Sequence[Sequence[IADMParams]]) -> IADMArrays:
        f = field_arrays(params)
        neg, rz = f["decel_sign"] == "negative", f["negative_radicand"] == "zero"
        lim, dec = f["decel_limit"] == "b_max", f["constrained_when"] == "dec_binding"
        return cls(
            max_accel_mps2=f["max_accel_mps2"], max_decel_mps2=f["max_decel_mps2"],
            aggressiveness=f["aggressiveness"], standstill_gap_m=f["standstill_gap_m"],
            free_flow_speed_mps=f["free_flow_speed_mps"],
            decel_negative=neg, radicand_zero=rz, decel_limit=lim,
            speed_equal_tol_mps=f["speed_equal_tol_mps"], dec_binding=dec,
            all_negative=bool(neg.all()), all_radicand_zero=bool(rz.all()),
            any_decel_limit=bool(lim.any()), any_dec_binding=bool(dec.any()),
        )


def _terms_arrays(speed, fspeed, s_fgap, p: IADMArrays, dt):
    """Eqs. 12-17 elementwise, in the operation order of ``vehicles.iadm._terms``."""
    s_safe = p.standstill_gap_m + speed * dt + pymax(0.0, (speed - fspeed) * dt)
    s_net = s_fgap - s_safe
    dv = fspeed - speed
    adv = np.abs(dv)
    x = np.where(adv > p.speed_equal_tol_mps, adv, np.abs(s_net))
    th = tanh_exact(p.aggressiveness * x)
    a_comf = p.max_accel_mps2 * th
    b = p.max_decel_mps2 * th
    if p.all_negative:
        b_comf = -b
    else:
        b_comf = np.where(p.decel_negative, -b, b)
    v_acc = speed + a_comf * dt
    radicand = fspeed * fspeed - 2.0 * b_comf * s_net
    ok = radicand >= 0.0
    root = np.sqrt(np.where(ok, radicand, 0.0))
    if p.all_radicand_zero:
        v_dec = root  # sqrt(0.0) = 0.0 where the radicand is negative (or NaN)
    else:
        v_dec = np.where(ok, root, np.where(p.radicand_zero, 0.0, math.inf))
    return s_safe, s_net, a_comf, b_comf, v_acc, v_dec


def iadm_step_arrays(speed, s_fgap, leader_speed, has_leader, p: IADMArrays, dt: float) -> dict:
    """``vehicles.iadm.iadm_step`` elementwise (``has_leader`` False: ``leader_speed_mps=None``).

    Returns the terms of ``IADMTerms`` as arrays, ``bound`` as codes into ``BOUNDS``.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        v_free = np.broadcast_to(p.free_flow_speed_mps, np.shape(speed))
        fspeed = np.where(has_leader, leader_speed, v_free)
        terms = _terms_arrays(speed, fspeed, s_fgap, p, dt)
        if p.any_dec_binding:
            redo = has_leader & p.dec_binding & (terms[5] >= v_free)
            if redo.any():
                alt = _terms_arrays(speed, v_free, s_fgap, p, dt)
                terms = tuple(np.where(redo, a, t) for a, t in zip(alt, terms))
                fspeed = np.where(redo, v_free, fspeed)
        s_safe, s_net, a_comf, b_comf, v_acc, v_dec = terms
        nxt = pymin(pymin(v_acc, v_free), v_dec)
        bound = np.where(nxt == v_acc, ACC, np.where(nxt == v_free, FREE, DEC))
        if p.any_decel_limit:
            limit = speed - p.max_decel_mps2 * dt
            lim = p.decel_limit & (nxt < limit)
            nxt = np.where(lim, limit, nxt)
            bound = np.where(lim, LIMIT, bound)
        stop = nxt < 0.0
        if stop.any():
            nxt = np.where(stop, 0.0, nxt)
            bound = np.where(stop, STOP, bound)
    return {"speed_next_mps": nxt, "v_acc_mps": v_acc, "v_free_mps": v_free, "v_dec_mps": v_dec,
            "fspeed_mps": fspeed, "s_fgap_m": s_fgap, "s_safe_m": s_safe, "s_net_m": s_net,
            "a_comf_mps2": a_comf, "b_comf_mps2": b_comf, "bound": bound}


MODEL = register(ControllerModel(
    name="iadm", params=IADMParams, step=iadm_step, arrays=IADMArrays.of, step_arrays=iadm_step_arrays,
    internals=("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps", "v_acc_mps", "v_dec_mps", "a_comf_mps2",
               "b_comf_mps2"),
    bounds=BOUNDS, summary="Information-Aware Driver Model (the paper's eqs. 11-17)",
))
