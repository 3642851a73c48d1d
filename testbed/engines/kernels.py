"""The batch engine's fused step: one compiled pass over every replica and vehicle per step (numba).

``step`` does, for one step of every replica, what ``testbed.engines.batch._Batch.run``'s numpy body
does in ~150 array calls: the true leader (the order of positions, re-sorted from the last step's
order), the sensor's leader (``sense_arrays``: the true leader where no two gaps can round equal,
else the scalar's scan), the sensor noise, the V2X estimate from the ring of beacons
(``_Batch._v2x``), the fusion (``fuse_arrays``), the controllers' step (every built-in model, each
with every alternative reading: ``iadm_step_arrays``, ``idm_step_arrays``, SUMO's ACC and CACC
``acc_step_arrays`` / ``cacc_step_arrays``, Ploeg's ``ploeg_step_arrays``), the trace buffers and
the integration. The models with a memory keep it in ``M`` (replicas, driven vehicles, 3): ACC's and
CACC's control mode, Ploeg's (u, the leader speed of the step before, the estimate), from
``initial_memory()``, updated in place as the numpy path replaces its arrays; their extra inputs
are the kernel's own: the acceleration of the last step (``acc``), ``v2x_fresh`` (the estimate that
fusion keeps) and the chosen beacon's acceleration (Ploeg's ``leader_accel_mps2``). The channel
(``channel.arrays.ChannelArrays``) stays numpy: the engine calls its ``send`` / ``deliver`` between
two kernel calls (~2 % of a step in the profile). ``flush`` writes a
block of trace buffers into the (replicas, vehicles, steps) traces. Both release the GIL
(``nogil``): on ``TESTBED_BATCH_THREADS`` threads ``run_batch`` steps as many sub-batches of
replicas in threads of their own (``testbed.engines.batch._run_part``; the same bytes for any split).

Bit equality with the scalar models: the kernel is compiled without ``fastmath`` and with numba's
default error model, and does each float operation of the scalar code in its order (IEEE
``+ - * /`` and ``sqrt`` are exact, and LLVM neither reassociates nor fuses a multiply-add without
fast-math flags); ``math.tanh`` and ``**`` compile to calls of the C library's ``tanh`` and ``pow``
(numba's ``unary_math_extern("tanh")`` and the ``llvm.pow`` intrinsic), which CPython's
``math.tanh`` and float ``**`` call too. IDM's ``(s_safe / gap) ** 2`` takes its exponent as an
argument, so LLVM cannot rewrite ``pow(x, 2.0)`` as ``x * x``. SUMO's ACC / CACC and Ploeg's CACC
need nothing else: ``+ - * /``, ``sqrt``, ``floor`` / ``trunc`` (exact) and Python's ``min`` /
``max`` with their ties and NaN (``_pmin`` / ``_pmax``, the arguments in the scalar's order); the
only transcendental, Ploeg's lag weight ``exp(-dt / tau)``, is ``PloegArrays.lag_k`` computed in
Python (``columns``). ``kernel_is_exact`` checks both
functions against Python's once per process; where they differ (or numba is missing) the engine
keeps its numpy path. tests/unit/test_batch_kernel.py compares the two paths byte for byte.

Compiled code is cached (``cache=True``): in ``__pycache__`` beside this file, or where that is not
writable numba's user-wide cache (``~/.cache/numba``) or ``NUMBA_CACHE_DIR``. A first run in a
fresh cache compiles for ~10 s; later processes load it in well under a second.

Only ``testbed.engines.batch`` imports this module, at its first batch: a vehicle process never
loads numba. Pure core: numba, numpy and math.
"""

from __future__ import annotations

import functools
import math
import os

import numpy as np

from channel.arrays import OUT_RANGE

ENV = "TESTBED_BATCH_KERNEL"  # "0": numpy path; "1": the kernel (an error if it cannot run); unset: auto
THREADS_ENV = "TESTBED_BATCH_THREADS"  # threads stepping a batch's replicas (default 1: a sweep runs processes)

try:  # the numpy path is the fallback where numba is not installed
    import numba
except ImportError:  # pragma: no cover - numba is a dependency
    numba = None

# the models with a kernel: their codes in the kernel, their parameter columns in ``P``
IADM, IDM, ACC, CACC, PLOEG = range(5)
IADM_FIELDS = ("max_accel_mps2", "max_decel_mps2", "aggressiveness", "standstill_gap_m", "free_flow_speed_mps",
               "decel_negative", "radicand_zero", "decel_limit", "speed_equal_tol_mps", "dec_binding")
IDM_FIELDS = ("max_accel_mps2", "max_decel_mps2", "standstill_gap_m", "free_flow_speed_mps", "time_headway_s",
              "accel_exponent", "decel_limit", "min_gap_m", "two_sqrt_ab")
# SUMO's ACC law's gains and thresholds (``vehicles.acc.acc_law``), a block of P in this order: ACC's own
# (P[8:17]) and CACC's ACC fallback (P[20:29], ``CACCArrays.acc``)
ACC_LAW = ("speed_control_gain", "gap_closing_gain_speed", "gap_closing_gain_space", "gap_gain_speed",
           "gap_gain_space", "collision_gain_speed", "collision_gain_space", "speed_control_above_m",
           "gap_control_below_m")
_SUMO_COMMON = ("time_gap_s", "desired_speed_mps", "max_speed_mps", "min_gap_m", "max_accel_mps2", "max_decel_mps2",
                "emergency_decel_mps2", "leader_decel_mps2")  # P[0:8] of ACC and CACC
ACC_FIELDS = (*_SUMO_COMMON, *ACC_LAW, "emergency_override_mps", "xiao", "cap")
CACC_FIELDS = (*_SUMO_COMMON, "speed_control_gain", "gap_closing_gain_gap", "gap_closing_gain_gap_dot",
               "gap_gain_gap", "gap_gain_gap_dot", "collision_gain_gap", "collision_gain_gap_dot",
               "speed_control_min_gap_m", "speed_control_time_gap_s", "gap_control_time_gap_s",
               "emergency_override_mps", "acc_time_gap_s", *("acc." + g for g in ACC_LAW), "cap")
PLOEG_FIELDS = ("time_gap_s", "standstill_gap_m", "kp_per_s2", "kd_per_s", "desired_speed_mps", "cruise_gain_per_s",
                "max_accel_mps2", "max_decel_mps2", "degraded_time_gap_s", "estimate_filter_s", "lag_k",
                "sensor_estimate")
IADM_INTERNALS = ("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps", "v_acc_mps", "v_dec_mps", "a_comf_mps2",
                  "b_comf_mps2")
IDM_INTERNALS = ("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps")
ACC_INTERNALS = ("s_fgap_m", "desired_accel_mps2", "spacing_error_m", "v_safe_mps")
CACC_INTERNALS = (*ACC_INTERNALS, "v2x_fallback")
PLOEG_INTERNALS = ("s_fgap_m", "desired_accel_mps2", "spacing_error_m", "leader_accel_mps2", "v2x_fallback")
FIELDS = {IADM: IADM_FIELDS, IDM: IDM_FIELDS, ACC: ACC_FIELDS, CACC: CACC_FIELDS, PLOEG: PLOEG_FIELDS}
INTERNALS = {IADM: IADM_INTERNALS, IDM: IDM_INTERNALS, ACC: ACC_INTERNALS, CACC: CACC_INTERNALS,
             PLOEG: PLOEG_INTERNALS}
N_PARAMS = max(map(len, FIELDS.values()))
N_MEMORY = 3  # the widest memory (Ploeg's: u, the leader speed of the step before, the estimate)
ACC_NUMERICAL_EPS = 0.001  # vehicles.acc.NUMERICAL_EPS (SUMO's; a test pins them equal)
ACC_EMERGENCY_DECEL_AMPLIFIER = 1.2  # vehicles.acc.EMERGENCY_DECEL_AMPLIFIER


def _step_arrays_by_code() -> dict:
    from vehicles.acc import acc_step_arrays  # noqa: PLC0415 - the models' modules, at the first batch
    from vehicles.cacc import cacc_step_arrays  # noqa: PLC0415
    from vehicles.iadm import iadm_step_arrays  # noqa: PLC0415
    from vehicles.idm import idm_step_arrays  # noqa: PLC0415
    from vehicles.ploeg import ploeg_step_arrays  # noqa: PLC0415

    return {IADM: iadm_step_arrays, IDM: idm_step_arrays, ACC: acc_step_arrays, CACC: cacc_step_arrays,
            PLOEG: ploeg_step_arrays}


def model_code(model) -> int | None:
    """The kernel's code of a registered controller model (``vehicles.registry.ControllerModel``),
    None where it has no kernel: a model other than the built-ins (IADM, IDM, ACC, CACC, Ploeg),
    or one whose array step is not the registered one (a test's replacement)."""
    return {id(f): code for code, f in _step_arrays_by_code().items()}.get(id(model.step_arrays))


def columns(code: int, params, dt: float) -> list:
    """The parameter columns ``P[:, vehicles, j]`` of a model's vehicles, in ``FIELDS[code]``
    order, from its array params (``model.arrays(...)``; switches as 1.0 / 0.0): IADM's and IDM's
    attributes; ACC's ``f`` fields, its gap margin and cap switches; CACC's ``f`` fields, its
    fallback's gains (``acc``) and cap switch; Ploeg's ``f`` fields, its lag's weight at ``dt``
    (``PloegArrays.lag_k``: ``math.exp`` in Python, not compiled) and its estimate switch."""
    if code in (IADM, IDM):
        return [getattr(params, name) for name in FIELDS[code]]
    special = {"xiao": lambda: getattr(params, "xiao"), "cap": lambda: params.cap,
               "lag_k": lambda: params.lag_k(dt), "sensor_estimate": lambda: params.sensor_estimate}
    out = []
    for name in FIELDS[code]:
        if name in special:
            out.append(special[name]())
        elif name.startswith("acc."):
            out.append(params.acc[name[4:]])
        else:
            out.append(params.f[name])
    return out


def wanted() -> bool | None:
    """What ``ENV`` asks for: False ("0"), True ("1"), None (unset or empty: use it if it can run)."""
    v = os.environ.get(ENV, "").strip()
    if v in ("", "auto"):
        return None
    if v in ("0", "1"):
        return v == "1"
    raise ValueError(f"{ENV}={v!r}: allowed values are 0 (numpy path), 1 (the compiled kernel), auto or unset")


def threads() -> int:
    """The threads ``run_batch`` splits a batch's replicas over (``THREADS_ENV``, default 1: one
    thread), each a sub-batch stepped by ``step``; the same bits for any number."""
    v = os.environ.get(THREADS_ENV, "").strip() or "1"
    if not v.isdigit() or int(v) < 1:
        raise ValueError(f"{THREADS_ENV}={v!r}: allowed values are whole numbers >= 1")
    return int(v)


def available() -> bool:
    """numba importable and its ``tanh`` / ``pow`` are Python's here (``kernel_is_exact``)."""
    return numba is not None and kernel_is_exact()


if numba is not None:
    _jit = functools.partial(numba.njit, cache=True, fastmath=False, nogil=True)
    _inline = functools.partial(numba.njit, cache=True, fastmath=False, nogil=True, inline="always")

    @_jit
    def _tanh_pow(x, y, two):
        t = np.empty(x.size)
        p = np.empty(x.size)
        q = np.empty(x.size)
        for i in range(x.size):
            t[i] = math.tanh(x[i])
            p[i] = x[i] ** y[i]
            q[i] = x[i] ** two
        return t, p, q

    @_inline
    def _before(x, i, j):
        """Whether vehicle ``i`` comes before ``j`` in numpy's stable argsort of ``x``: by value, NaN
        after every number, ties (and NaNs) in column order. A total order, so every sort that
        uses it gives ``argsort(x, kind='stable')``, whatever order it starts from."""
        a, b = x[i], x[j]
        if a < b:
            return True
        if a > b:
            return False
        an, bn = a != a, b != b
        if an != bn:
            return bn  # the number first
        return i < j  # equal, or both NaN

    @_inline
    def _argsort_row(x, order, tmp):
        """``order`` (a permutation of the columns, last step's order) sorted by ``_before``:
        insertion sort (about V comparisons where the order changed little), a merge sort if it
        has to move more than 4 V elements."""
        V = x.size
        moves = 0
        for q in range(1, V):
            j = order[q]
            m = q
            while m > 0 and _before(x, j, order[m - 1]):
                order[m] = order[m - 1]
                m -= 1
            order[m] = j
            moves += q - m
            if moves > 4 * V + 16:
                break
        if moves <= 4 * V + 16:
            return
        width = 1  # bottom-up merge sort
        src, dst = order, tmp
        while width < V:
            lo = 0
            while lo < V:
                mid = min(lo + width, V)
                hi = min(lo + 2 * width, V)
                i, j, o = lo, mid, lo
                while i < mid and j < hi:
                    if _before(x, src[j], src[i]):
                        dst[o] = src[j]
                        j += 1
                    else:
                        dst[o] = src[i]
                        i += 1
                    o += 1
                while i < mid:
                    dst[o] = src[i]
                    i += 1
                    o += 1
                while j < hi:
                    dst[o] = src[j]
                    j += 1
                    o += 1
                lo += 2 * width
            src, dst = dst, src
            width *= 2
        if src is not order:
            for i in range(V):
                order[i] = src[i]

    @_inline
    def _scan_ahead(p, a, i, V):
        """``perception._scan_ahead`` for vehicle ``i``: the first minimum of ``a_j - p_i`` over the
        vehicles strictly ahead (numpy's argmin: the first NaN wins), (V, inf) if none is ahead."""
        own = p[i]
        ahead = False
        bi = 0
        bv = a[0] - own if p[0] > own else math.inf
        if p[0] > own:
            ahead = True
        for j in range(1, V):
            if p[j] > own:
                ahead = True
                g = a[j] - own
            else:
                g = math.inf
            if bv == bv and (g < bv or g != g):
                bi, bv = j, g
        if not ahead:
            return V, math.inf
        return bi, bv

    @_inline
    def _iadm_terms(speed, fspeed, s_fgap, P, r, i, dt):
        amax, bmax, kk, s0 = P[r, i, 0], P[r, i, 1], P[r, i, 2], P[r, i, 3]
        d = (speed - fspeed) * dt
        s_safe = s0 + speed * dt + (d if d > 0.0 else 0.0)
        s_net = s_fgap - s_safe
        adv = abs(fspeed - speed)
        x = adv if adv > P[r, i, 8] else abs(s_net)
        th = math.tanh(kk * x)
        a_comf = amax * th
        b = bmax * th
        b_comf = -b if P[r, i, 5] != 0.0 else b
        v_acc = speed + a_comf * dt
        radicand = fspeed * fspeed - 2.0 * b_comf * s_net
        if radicand >= 0.0:
            v_dec = math.sqrt(radicand)
        else:
            v_dec = 0.0 if P[r, i, 6] != 0.0 else math.inf
        return s_safe, s_net, a_comf, b_comf, v_acc, v_dec

    @_inline
    def _iadm(speed, s_fgap, lspeed, has, P, i, dt, codes, ints, bint, kb, r, c, rec):
        """``vehicles.iadm.iadm_step_arrays`` for one element: (speed_next, bound code)."""
        v_free = P[r, i, 4]
        fspeed = lspeed if has else v_free
        s_safe, s_net, a_comf, b_comf, v_acc, v_dec = _iadm_terms(speed, fspeed, s_fgap, P, r, i, dt)
        if has and P[r, i, 9] != 0.0 and v_dec >= v_free:
            fspeed = v_free
            s_safe, s_net, a_comf, b_comf, v_acc, v_dec = _iadm_terms(speed, fspeed, s_fgap, P, r, i, dt)
        m = v_free if v_free < v_acc else v_acc
        nxt = v_dec if v_dec < m else m
        bound = 0 if nxt == v_acc else (1 if nxt == v_free else 2)
        if P[r, i, 7] != 0.0:
            limit = speed - P[r, i, 1] * dt
            if nxt < limit:
                nxt, bound = limit, 3
        if nxt < 0.0:
            nxt, bound = 0.0, 4
        if rec:
            bint[ints[0], kb, r, c] = s_fgap
            bint[ints[1], kb, r, c] = s_safe
            bint[ints[2], kb, r, c] = s_net
            bint[ints[3], kb, r, c] = fspeed
            bint[ints[4], kb, r, c] = v_acc
            bint[ints[5], kb, r, c] = v_dec
            bint[ints[6], kb, r, c] = a_comf
            bint[ints[7], kb, r, c] = b_comf
        return nxt, codes[bound]

    @_inline
    def _idm(speed, s_fgap, lspeed, has, P, i, dt, two, codes, ints, bint, kb, r, c, rec):
        """``vehicles.idm.idm_step_arrays`` for one element: (speed_next, bound code)."""
        amax, bmax, s0, v0, T, delta, lim, min_gap, two_sqrt_ab = P[r, i, 0], P[r, i, 1], P[r, i, 2], P[r, i, 3], P[r, i, 4], P[r, i, 5], P[r, i, 6], P[r, i, 7], P[r, i, 8]
        fspeed = lspeed if has else v0
        dv = speed - fspeed
        dyn = speed * T + speed * dv / two_sqrt_ab
        s_safe = s0 + (dyn if dyn > 0.0 else 0.0)
        gap = min_gap if min_gap > s_fgap else s_fgap
        accel = amax * (1.0 - (speed / v0) ** delta - (s_safe / gap) ** two)
        nxt = speed + dt * accel
        bound = 0
        if lim != 0.0 and accel < -bmax:
            nxt, bound = speed - bmax * dt, 1
        if nxt < 0.0:
            nxt, bound = 0.0, 2
        if rec:
            bint[ints[0], kb, r, c] = s_fgap
            bint[ints[1], kb, r, c] = s_safe
            bint[ints[2], kb, r, c] = s_fgap - s_safe
            bint[ints[3], kb, r, c] = fspeed
        return nxt, codes[bound]

    # ------------------------------------------------------------ SUMO's ACC and CACC, Ploeg's CACC
    # Python's ``min(a, b)`` / ``max(a, b)`` (``vehicles.exact.pymin`` / ``pymax``): ``b`` only if
    # strictly smaller / larger (ties and NaN keep ``a``), the argument order as the scalar writes it.
    @_inline
    def _pmin(a, b):
        return b if b < a else a

    @_inline
    def _pmax(a, b):
        return b if b > a else a

    @_inline
    def _brake_gap(speed, decel, dt):
        """``vehicles.acc.brake_gap`` (SUMO's ``brakeGapEuler``)."""
        red = decel * dt
        steps = np.trunc(speed / red)
        return dt * (steps * speed - red * steps * (steps + 1.0) / 2.0)

    @_inline
    def _safe_stop_speed(gap, decel, headway, dt):
        """``vehicles.acc.safe_stop_speed`` (SUMO's ``maximumSafeStopSpeedEuler``)."""
        g = gap - ACC_NUMERICAL_EPS
        if g <= 0.0:
            return 0.0
        b = decel * dt
        t, s = headway, dt
        n = np.floor(0.5 - ((t + math.sqrt(s * s + 4.0 * (s * (2.0 * g / b - t) + t * t)) * -0.5) / s))
        h = 0.5 * n * (n - 1) * b * s + n * b * t
        r = (g - h) / (n * s + t)
        return n * b + r

    @_inline
    def _emergency_decel(gap, speed, leader_speed, leader_decel, b_emergency):
        """``vehicles.acc.emergency_decel`` (SUMO's ``calculateEmergencyDeceleration``)."""
        if gap <= 0.0:
            return b_emergency
        b1 = 0.5 * speed * speed / (gap + 0.5 * leader_speed * leader_speed / leader_decel)
        if b1 <= leader_decel:
            return b1
        return 0.5 * (speed * speed - leader_speed * leader_speed) / gap

    @_inline
    def _safe_follow_speed(gap, speed, leader_speed, decel, leader_decel, b_emergency, headway, dt, on_insertion):
        """``vehicles.acc.safe_follow_speed`` (SUMO's ``maximumSafeFollowSpeed``, Euler)."""
        if gap >= 0.0:
            x = _safe_stop_speed(gap + _brake_gap(leader_speed, _pmax(decel, leader_decel), dt), decel, headway, dt)
        else:
            x = _pmax(speed - b_emergency * dt, 0.0)
        if decel != b_emergency and not on_insertion:
            orig = (speed - x) / dt
            if orig > decel + ACC_NUMERICAL_EPS:
                safe = ACC_EMERGENCY_DECEL_AMPLIFIER * _emergency_decel(gap, speed, leader_speed, leader_decel,
                                                                        b_emergency)
                safe = _pmin(_pmax(safe, decel), orig)
                x = _pmax(speed - safe * dt, 0.0)
        return x

    @_inline
    def _lane_speed(speed, v_des, v_max, a_max, b, dt):
        """``vehicles.acc.lane_speed``."""
        max_next = _pmin(speed + a_max * dt, v_max)
        return _pmin(max_next, _pmax(v_des, _pmax(0.0, speed - b * dt)))

    @_inline
    def _finalize(speed, v_pos, v_des, v_max, a_max, b, b_emergency, dt):
        """``vehicles.acc.finalize`` (SUMO's ``finalizeSpeed``)."""
        v_min = _pmin(_pmax(0.0, speed - b * dt), _pmax(v_pos, _pmax(0.0, speed - b_emergency * dt)))
        a_cap = (_pmax(v_des, v_pos) - speed) / dt
        return _pmax(v_min, _pmin(_pmin(speed + a_cap * dt, _pmin(speed + a_max * dt, v_max)), v_pos))

    @_inline
    def _acc_law(gap2pred, speed, leader_speed, v_des, mode, P, r, i, o, time_gap, xiao):
        """``vehicles.acc.acc_law``: (a, e, code, new mode); the gains in ``P[r, i, o:o + 9]``
        (``ACC_LAW``'s order)."""
        v_err = speed - v_des
        if gap2pred > P[r, i, o + 7]:
            use_speed, new_mode = True, 0.0
        elif gap2pred < P[r, i, o + 8]:
            use_speed, new_mode = False, 1.0
        else:
            use_speed, new_mode = mode == 0.0, mode
        if use_speed:
            return P[r, i, o] * v_err, math.nan, 0, new_mode  # SPEED
        d0 = 0.0
        if xiao:
            d0 = _pmax(0.0, _pmin(75.0 / speed - 5.0, 2.0)) if speed != 0.0 else 2.0
        e = gap2pred - time_gap * speed - d0
        dv = leader_speed - speed
        if abs(e) < 0.2 and abs(v_err) < 0.1:
            return P[r, i, o + 3] * dv + P[r, i, o + 4] * e, e, 1, new_mode  # GAP
        if e < 0.0:
            return P[r, i, o + 5] * dv + P[r, i, o + 6] * e, e, 3, new_mode  # COLLISION
        return P[r, i, o + 1] * dv + P[r, i, o + 2] * e, e, 2, new_mode  # CLOSING

    @_inline
    def _acc(speed, s_fgap, lspeed, has, P, i, dt, codes, ints, bint, kb, r, c, rec, M):
        """``vehicles.acc.acc_step_arrays`` for one element: (speed_next, bound code); its mode in ``M``."""
        v_des, v_max, a_max, b, b_e = P[r, i, 1], P[r, i, 2], P[r, i, 4], P[r, i, 5], P[r, i, 6]
        v_lane = _lane_speed(speed, v_des, v_max, a_max, b, dt)
        if not has:
            nxt = _finalize(speed, v_lane, v_des, v_max, a_max, b, b_e, dt)
            code = 5 if nxt == v_lane else (7 if nxt < v_lane else 8)  # FREE, ACCEL_LIMIT, DECEL_LIMIT
            a, e, v_safe = math.nan, math.nan, math.nan
        else:
            gap2pred = s_fgap - P[r, i, 3]
            a, e, code, new_mode = _acc_law(gap2pred, speed, lspeed, v_des, M[r, i, 0], P, r, i, 8, P[r, i, 0],
                                            P[r, i, 18] != 0.0)
            v_acc = _pmax(0.0, speed + a * dt)
            v_safe = _safe_follow_speed(gap2pred, speed, lspeed, b, P[r, i, 7], b_e, P[r, i, 0], dt, False)
            if P[r, i, 19] != 0.0 and v_safe + P[r, i, 17] < v_acc:
                v_acc, code = v_safe + P[r, i, 17], 4  # CAP
            v_pos = v_acc
            if v_lane < v_pos:
                v_pos, code = v_lane, 6  # LIMIT
            nxt = _finalize(speed, v_pos, v_des, v_max, a_max, b, b_e, dt)
            if nxt != v_pos:
                code = 7 if nxt < v_pos else 8
            M[r, i, 0] = new_mode
        if rec:
            bint[ints[0], kb, r, c] = s_fgap
            bint[ints[1], kb, r, c] = a
            bint[ints[2], kb, r, c] = e
            bint[ints[3], kb, r, c] = v_safe
        return nxt, codes[code]

    @_inline
    def _cacc(speed, s_fgap, lspeed, has, P, i, dt, codes, ints, bint, kb, r, c, rec, M, accel, fresh):
        """``vehicles.cacc.cacc_step_arrays`` for one element: (speed_next, bound code); its mode in ``M``."""
        v = speed
        v_des, v_max, a_max, b, b_e = P[r, i, 1], P[r, i, 2], P[r, i, 4], P[r, i, 5], P[r, i, 6]
        v_lane = _lane_speed(v, v_des, v_max, a_max, b, dt)
        if not has:
            nxt = _finalize(v, v_lane, v_des, v_max, a_max, b, b_e, dt)
            code = 6 if nxt == v_lane else (8 if nxt < v_lane else 9)  # FREE, ACCEL_LIMIT, DECEL_LIMIT
            desired, err, v_safe, fallback = math.nan, math.nan, math.nan, 0.0
        else:
            mode = M[r, i, 0]
            time_gap_s = P[r, i, 0]
            gap2pred = s_fgap - P[r, i, 3]
            v_err = v - v_des
            time_gap = gap2pred / _pmax(0.001, v)
            e = gap2pred - time_gap_s * v
            if time_gap > P[r, i, 16] and e > P[r, i, 15]:
                gap_law, new_mode = False, 0.0
            elif time_gap < P[r, i, 17]:
                gap_law, new_mode = True, 1.0
            else:
                gap_law, new_mode = mode != 0.0, mode
            if not gap_law:
                law, err, code = v + P[r, i, 8] * v_err * dt, math.nan, 0  # CRUISE
            elif not fresh:
                a, err, _, _ = _acc_law(gap2pred, v, lspeed, v_des, 0.0, P, r, i, 20, P[r, i, 19], True)
                law, code = _pmax(0.0, v + a * dt), 1  # FALLBACK
            else:
                err = e
                e_dot = lspeed - v - time_gap_s * accel
                if 0.0 < e < 0.2 and v_err < 0.1:
                    law, code = v + P[r, i, 11] * e + P[r, i, 12] * e_dot, 2  # C_GAP
                elif e < 0.0:
                    law, code = v + P[r, i, 13] * e + P[r, i, 14] * e_dot, 4  # C_COLLISION
                else:
                    law, code = v + P[r, i, 9] * e + P[r, i, 10] * e_dot, 3  # C_CLOSING
            if dt < 0.1:
                law = v + (law - v) * 10.0 * dt
            law = _pmax(0.0, law)
            desired = (law - v) / dt
            v_safe = _safe_follow_speed(gap2pred, v, lspeed, b, P[r, i, 7], b_e, time_gap_s, dt, True)
            override = _pmin(P[r, i, 18], gap2pred)
            if P[r, i, 29] != 0.0 and v_safe + override < law:
                law, code = _pmax(0.0, v_safe + override), 5  # CAP
            v_pos = law
            if v_lane < v_pos:
                v_pos, code = v_lane, 7  # speed_limit
            nxt = _finalize(v, v_pos, v_des, v_max, a_max, b, b_e, dt)
            if nxt != v_pos:
                code = 8 if nxt < v_pos else 9
            fallback = 0.0 if fresh else 1.0
            M[r, i, 0] = new_mode
        if rec:
            bint[ints[0], kb, r, c] = s_fgap
            bint[ints[1], kb, r, c] = desired
            bint[ints[2], kb, r, c] = err
            bint[ints[3], kb, r, c] = v_safe
            bint[ints[4], kb, r, c] = fallback
        return nxt, codes[code]

    @_inline
    def _ploeg(speed, s_fgap, lspeed, has, P, i, dt, codes, ints, bint, kb, r, c, rec, M, accel, fresh, l_accel):
        """``vehicles.ploeg.ploeg_step_arrays`` for one element: (speed_next, bound code); its memory
        (u, the leader speed of the step before, the acceleration estimate) in ``M``."""
        u, v_prev, est = M[r, i, 0], M[r, i, 1], M[r, i, 2]
        v, a = speed, accel
        cruise = P[r, i, 5] * (P[r, i, 4] - v)
        if not has:
            cmd, code, e, a_l, fallback = cruise, 3, math.nan, math.nan, 0.0  # FREE
            u_new, v_prev_new, est_new = cruise, math.nan, est
        else:
            raw = (lspeed - v_prev) / dt if v_prev == v_prev else 0.0
            est_new = est + dt / (P[r, i, 9] + dt) * (raw - est)
            if fresh:
                h, a_l, code, fallback = P[r, i, 0], l_accel, 0, 0.0  # PLOEG
            else:
                h, code, fallback = P[r, i, 8], 1, 1.0  # DEGRADED
                a_l = est_new if P[r, i, 11] != 0.0 else 0.0
            e = s_fgap - (P[r, i, 1] + h * v)
            e_dot = lspeed - v - h * a
            u_new = u + dt * (-u + P[r, i, 2] * e + P[r, i, 3] * e_dot + a_l) / h
            cmd = u_new
            if cruise < cmd:
                cmd, code = cruise, 2  # CRUISE
            v_prev_new = lspeed
        if cmd > P[r, i, 6]:
            cmd, code = P[r, i, 6], 4  # ACCEL_LIMIT
        elif cmd < -P[r, i, 7]:
            cmd, code = -P[r, i, 7], 5  # DECEL_LIMIT
        a_next = cmd + (a - cmd) * P[r, i, 10]
        nxt = v + a_next * dt
        if nxt < 0.0:
            nxt, code = 0.0, 6  # STOP
        M[r, i, 0], M[r, i, 1], M[r, i, 2] = u_new, v_prev_new, est_new
        if rec:
            bint[ints[0], kb, r, c] = s_fgap
            bint[ints[1], kb, r, c] = cmd
            bint[ints[2], kb, r, c] = e
            bint[ints[3], kb, r, c] = a_l
            bint[ints[4], kb, r, c] = fallback
        return nxt, codes[code]

    @_jit
    def _chunk(ch, k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks,
             kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec,
             sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed,
             use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx,
             recv, recv_of_d, inbound,
             driven, policy, assoc, cap, free_gap,
             model_of_d, P, codes, ints, M,
             scripted, script_speed):
        """Step ``k`` of the replicas of chunk ``ch`` of ``chunks`` (``step``'s arguments)."""
        R, V = pos.shape
        L = tx.size
        nd = driven.size
        depth_mask = ring.shape[0] - 1
        if True:  # one chunk of replicas
            r0, r1 = ch * R // chunks, (ch + 1) * R // chunks
            tmp = np.empty(V, dtype=np.intp)
            order = np.empty(V, dtype=np.intp)
            p = np.empty(V)
            v = np.empty(V)
            lead = np.empty(V, dtype=np.intp)
            a = np.empty(V)
            nxt = np.empty(V)
            est_gap = np.empty(max(1, inbound.shape[0]))
            est_spd = np.empty(max(1, inbound.shape[0]))
            est_acc = np.empty(max(1, inbound.shape[0]))
            for r in range(r0, r1):
                for c in range(V):  # the row in scratch arrays (no array views in the loop)
                    p[c] = pos[r, c]
                    v[c] = spd[r, c]
                    order[c] = orders[r, c]
                for c in range(V):
                    b_pos[kb, r, c] = p[c]
                    b_spd[kb, r, c] = v[c]
                    a[c] = p[c] - length[r, c]
                if use_v2x:
                    slot = k & depth_mask
                    for c in range(V):
                        ring[slot, 0, r, c] = p[c]
                        ring[slot, 1, r, c] = v[c]
                        ring[slot, 2, r, c] = acc[r, c]
                # the true leader: the next vehicle in the stable order of positions
                _argsort_row(p, order, tmp)
                for c in range(V):
                    orders[r, c] = order[c]
                for q in range(V - 1):
                    lead[order[q]] = order[q + 1]
                if V:
                    lead[order[V - 1]] = V
                for c in range(V):
                    j = lead[c]
                    b_lead[kb, r, c] = j
                    if j < V:
                        b_gap[kb, r, c] = a[j] - p[c]
                        b_lspd[kb, r, c] = v[j]
                    else:
                        b_gap[kb, r, c] = math.nan
                        b_lspd[kb, r, c] = math.nan
                # may the sensor's leader be the true one? (sense_arrays: equal lengths, no two gaps can tie)
                true_ok = False
                if V > 1 and eq_len[r]:
                    s0, s1 = order[0], order[V - 1]
                    bound = max(abs(a[s0]), abs(a[s1])) + max(abs(p[s0]), abs(p[s1]))
                    tol = 2.0 * np.spacing(2.0 * bound)
                    true_ok = True
                    for q in range(V - 1):
                        if not (a[order[q + 1]] - a[order[q]] > tol):
                            true_ok = False
                            break
                # the V2X estimate of every receiver: the nearest fresh beacon in range, the first on ties
                if use_v2x:
                    for w in range(inbound.shape[0]):
                        own = p[recv[w]]
                        best = math.inf
                        bs_best = math.nan
                        ba_best = math.nan
                        for m in range(inbound.shape[1]):
                            l = inbound[w, m]
                            if l < 0:
                                break
                            k0 = store[r * L + l]
                            age = t - times_ext[k0]
                            if not (age <= l_timeout_eps[r, l]):
                                continue
                            sl = k0 & depth_mask
                            s = tx[l]
                            bp = ring[sl, 0, r, s]
                            bs = ring[sl, 1, r, s]
                            mode = l_mode[r, l]
                            if mode == 0:
                                position = bp
                                speed = bs
                            elif mode == 1:
                                position = bp + bs * age
                                speed = bs
                            else:
                                x = bs + ring[sl, 2, r, s] * age
                                sp = x if x > 0.0 else 0.0
                                position = bp + 0.5 * (bs + sp) * age
                                speed = sp
                            gap = position - l_length[r, l] - own
                            if position > own and gap <= l_range[r, l] and gap < best:
                                best = gap
                                bs_best = speed
                                ba_best = ring[sl, 2, r, s]
                        est_gap[w] = best
                        est_spd[w] = bs_best
                        est_acc[w] = ba_best  # the beacon's own acceleration (V2XEstimate.accel_mps2)
                # the scripted vehicles' next speed
                for j in range(scripted.size):
                    nxt[scripted[j]] = script_speed[j, r, k]
                # sense, fuse, decide: every driven vehicle
                for i in range(nd):
                    c = driven[i]
                    sensed = False
                    rd_gap = math.inf
                    rd_spd = math.nan
                    si = sens_of_d[i]
                    if si >= 0:
                        if not true_ok:
                            sl_, sg = _scan_ahead(p, a, c, V)
                        else:
                            sl_ = lead[c]
                            sg = a[sl_] - p[c] if sl_ < V else math.nan
                        ss = v[sl_] if sl_ < V else math.nan
                        sensed = sl_ < V and not (sg > sens_range[r, si])
                        if noisy_gap:
                            sg = sg + gap_std[r, si] * noise[k, r, si, 0]
                        if noisy_speed:
                            ss = ss + speed_std[r, si] * noise[k, r, si, 1]
                        rd_gap, rd_spd = sg, ss
                    est_ok = False
                    eg = math.inf
                    es = math.nan
                    ea = math.nan
                    ri = recv_of_d[i]
                    if use_v2x and ri >= 0:
                        eg, es, ea = est_gap[ri], est_spd[ri], est_acc[ri]
                        est_ok = eg < math.inf
                    # fuse_arrays; what it keeps of the estimate is vehicles.vehicle.v2x_fresh
                    est_ok = est_ok and not (sensed and rd_gap < eg - assoc[r, i])
                    fresh = est_ok
                    if est_ok:
                        gap, lsp, src = eg, es, 0
                    else:
                        gap, lsp, src = rd_gap, rd_spd, 1
                    if est_ok and sensed:
                        pol = policy[r, i]
                        if pol == 1:
                            gap, lsp, src = rd_gap, rd_spd, 1
                        elif pol == 2:
                            gap = rd_gap if rd_gap < eg else eg
                            lsp = rd_spd if rd_spd < es else es
                            src = 2
                    has = est_ok or sensed
                    if has:
                        cp = cap[r, i]
                        s_fgap = gap if gap < cp else cp
                    else:
                        s_fgap, lsp, src = free_gap[r, i], math.nan, 3
                    b_src[kb, r, c] = src
                    sp0 = v[c]
                    m = model_of_d[i]
                    if m == IADM:
                        nx, bd = _iadm(sp0, s_fgap, lsp, has, P, i, dt, codes[IADM], ints[IADM], b_int, kb, r, c,
                                       rec)
                    elif m == IDM:
                        nx, bd = _idm(sp0, s_fgap, lsp, has, P, i, dt, two, codes[IDM], ints[IDM], b_int, kb, r, c,
                                      rec)
                    elif m == ACC:
                        nx, bd = _acc(sp0, s_fgap, lsp, has, P, i, dt, codes[ACC], ints[ACC], b_int, kb, r, c, rec,
                                      M)
                    elif m == CACC:
                        nx, bd = _cacc(sp0, s_fgap, lsp, has, P, i, dt, codes[CACC], ints[CACC], b_int, kb, r, c,
                                       rec, M, acc[r, c], fresh)
                    else:
                        nx, bd = _ploeg(sp0, s_fgap, lsp, has, P, i, dt, codes[PLOEG], ints[PLOEG], b_int, kb, r,
                                        c, rec, M, acc[r, c], fresh, ea if fresh else math.nan)
                    nxt[c] = nx
                    b_bound[kb, r, c] = bd
                # the acceleration decided and the integration
                for c in range(V):
                    dec = nxt[c] - v[c]
                    dec /= dt
                    b_acc[kb, r, c] = dec
                    if k < n:
                        if integration == 0:
                            dx = 0.5 * (v[c] + nxt[c]) * dt
                        elif integration == 1:
                            dx = v[c] * dt
                        else:
                            dx = nxt[c] * dt
                        p[c] = p[c] + dx
                        pos[r, c] = p[c]
                        acc[r, c] = dec
                        v[c] = nxt[c]
                        spd[r, c] = v[c]
                if k < n:
                    hi = -math.inf
                    lo = math.inf
                    nan = False
                    for c in range(V):
                        x = p[c]
                        if x != x:
                            nan = True
                        if x > hi:
                            hi = x
                        if x < lo:
                            lo = x
                    span[r] = math.nan if nan or V == 0 else hi - lo


    @_jit
    def step(k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks,
             kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec,
             sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed,
             use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx,
             recv, recv_of_d, inbound,
             driven, policy, assoc, cap, free_gap,
             model_of_d, P, codes, ints, M,
             scripted, script_speed):
        """Step ``k`` (time ``t``) of every replica; ``pos``, ``spd``, ``acc`` (R, V) advanced in place
        to step k + 1 (k < n) and ``span`` (R) set to their max - min (NaN if one is NaN).
        ``orders`` (R, V): each row's order of positions at the last step (any permutation at the
        first), sorted in place. The replicas in ``chunks`` chunks, one after the other."""
        for ch in range(chunks):
            _chunk(ch, k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks, kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec, sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed, use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx, recv, recv_of_d, inbound, driven, policy, assoc, cap, free_gap, model_of_d, P, codes, ints, M, scripted, script_speed)

if numba is not None:
    @_jit
    def flush(buf, out, k0, m):
        """``out[:, :, k0:k0 + m] = buf[:m].transpose(1, 2, 0)``: a block of ``m`` steps of (B, R, V)
        trace buffers written into the (R, V, steps) traces, 8 vehicles at a time over the
        flattened (replica, vehicle) axis (one cache line of ``buf`` per step holds them, whatever
        V), each written as a contiguous run of ``m`` steps (for 5 vehicles a replica, 0.019 s per
        float series of 1,000 paper-platoons against 0.042 s blocking by replica)."""
        RV = buf.shape[1] * buf.shape[2]
        b = buf.reshape(buf.shape[0], RV)
        o = out.reshape(RV, out.shape[2])
        for f0 in range(0, RV, 8):
            f1 = min(f0 + 8, RV)
            for f in range(f0, f1):
                row = o[f]
                for j in range(m):
                    row[k0 + j] = b[j, f]


if numba is not None:
    @_jit
    def _send_certain(k, n, pos, span, outcome, schedule, range_m, range_min, due, slot_group, tx, rx):
        """``channel.arrays.ChannelArrays.send`` where no packet can be lost but out of range (every
        link's PDR 1 with no drop model that draws, a constant latency, no outage): the slots out
        of range get ``OUT_RANGE`` (``outcome``'s other slots stay ``OUT_DELIVERED``, its zeros),
        the others are scheduled at their latency group's due step. Distances as ``send``: for
        every slot as soon as one replica's span exceeds its smallest range. ``slot_group``: each
        slot's latency group, or empty where every slot is in group 0 (one row fill per step)."""
        R = pos.shape[0]
        L = tx.size
        far = False
        for r in range(R):
            if not (span[r] <= range_min[r]):
                far = True
                break
        if not far and slot_group.size == 0:
            d = due[0, k]
            if d <= n:
                schedule[d, :] = k
            return
        for r in range(R):
            for l in range(L):
                slot = r * L + l
                if far and abs(pos[r, rx[l]] - pos[r, tx[l]]) > range_m[slot]:
                    outcome[k, slot] = OUT_RANGE
                    continue
                d = due[0 if slot_group.size == 0 else slot_group[slot], k]
                if d <= n:
                    schedule[d, slot] = k

    @_jit
    def _deliver(k, schedule, store):
        """``ChannelArrays.deliver``: the newest send step delivered so far per slot."""
        row = schedule[k]
        for i in range(store.size):
            store[i] = max(store[i], row[i])

    @_jit
    def run_steps(chan_on, outcome, schedule, range_m, range_min, due, slot_group, times, B,
                  o_pos, o_spd, o_acc, o_gap, o_lspd, o_lead, o_src, o_bound, o_int,
                  n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks,
                  b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec,
                  sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed,
                  use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx,
                  recv, recv_of_d, inbound,
                  driven, policy, assoc, cap, free_gap,
                  model_of_d, P, codes, ints, M,
                  scripted, script_speed):
        """Every step of a batch in one call, where the channel needs no draw (``_send_certain``;
        ``chan_on`` False: no links): per step the channel's send and deliver, ``step``, and each
        block of ``B`` steps flushed into the traces ``o_*`` (``o_int``: (internals, R, V, steps),
        written where ``rec``). The engine's Python loop does the same calls one step at a time;
        here no step returns to Python, so nothing of a batch holds the GIL while it steps."""
        for k in range(n + 1):
            t = times[k]
            kb = k % B
            if chan_on:
                _send_certain(k, n, pos, span, outcome, schedule, range_m, range_min, due, slot_group, tx, rx)
                _deliver(k, schedule, store)
            step(k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks,
                 kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec,
                 sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed,
                 use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx,
                 recv, recv_of_d, inbound,
                 driven, policy, assoc, cap, free_gap,
                 model_of_d, P, codes, ints, M,
                 scripted, script_speed)
            if kb == B - 1 or k == n:
                k0, m = k - kb, kb + 1
                flush(b_pos, o_pos, k0, m)
                flush(b_spd, o_spd, k0, m)
                flush(b_acc, o_acc, k0, m)
                flush(b_gap, o_gap, k0, m)
                flush(b_lspd, o_lspd, k0, m)
                flush(b_lead, o_lead, k0, m)
                flush(b_src, o_src, k0, m)
                flush(b_bound, o_bound, k0, m)
                if rec:
                    for i in range(o_int.shape[0]):
                        flush(b_int[i], o_int[i], k0, m)


def _check_inputs() -> tuple[np.ndarray, np.ndarray]:
    """Inputs spanning every branch of tanh (|x| < 2**-55, < 1, < 22, beyond; the specials) and
    bases 1e-8..1e8 for pow, with exponent 4 or a random one in 0.5..20."""
    rng = np.random.default_rng(20240611)
    x = np.concatenate([
        rng.standard_normal(4000) * 3.0, rng.uniform(-25.0, 25.0, 2000), rng.random(1000) * 1e-4,
        np.exp(rng.uniform(-60.0, 3.5, 2000)), -np.exp(rng.uniform(-60.0, 3.5, 500)),
        [0.0, -0.0, 1.0, -1.0, 22.0, -22.0, 2.0**-55, 2.0**-56, np.inf, -np.inf, np.nan,
         np.nextafter(1.0, 0.0), np.nextafter(22.0, 0.0), 1e-300, 5e-324, 19.0, 19.1, 0.5493],
        np.geomspace(1e-8, 1e8, 10_001)])
    y = np.where(rng.random(x.size) < 0.5, 4.0, rng.uniform(0.5, 20.0, x.size))
    return x, y


def _pypow(x: float, y: float) -> float:
    """Python's ``x ** y`` for floats, with the C library's answers where Python raises."""
    try:
        r = x ** y
        return math.nan if isinstance(r, complex) else r
    except (OverflowError, ZeroDivisionError):
        return math.inf


@functools.lru_cache(maxsize=1)
def kernel_is_exact() -> bool:
    """Whether the compiled ``tanh`` and ``**`` give Python's bits here (checked once per process
    on ~20,000 inputs: every branch of tanh, bases 1e-8..1e8 with exponent 2, 4 and random ones;
    a different function, numpy's SIMD one say, differs on thousands of them)."""
    if numba is None:
        return False
    x, y = _check_inputs()
    t, _, _ = _tanh_pow(x, y, 2.0)
    want_t = np.array([math.tanh(v) for v in x.tolist()])
    xs, ys = np.abs(x).tolist(), y.tolist()
    _, p2, q2 = _tanh_pow(np.abs(x), y, 2.0)
    want_p = np.array([_pypow(a, b) for a, b in zip(xs, ys)])
    want_q = np.array([_pypow(a, 2.0) for a in xs])
    return bool(np.array_equal(t, want_t, equal_nan=True) and np.array_equal(p2, want_p, equal_nan=True)
                and np.array_equal(q2, want_q, equal_nan=True))
