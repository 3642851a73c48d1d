"""The batch engine's fused step: one compiled pass over every replica and vehicle per step (numba).

``step`` does, for one step of every replica, what ``testbed.engines.batch._Batch.run``'s numpy body
does in ~150 array calls: the true leader (the order of positions, re-sorted from the last step's
order), the sensor's leader (``sense_arrays``: the true leader where no two gaps can round equal,
else the scalar's scan), the sensor noise, the V2X estimate from the ring of beacons
(``_Batch._v2x``), the fusion (``fuse_arrays``), the controllers' step (IADM and IDM:
``iadm_step_arrays``, ``idm_step_arrays``, every alternative reading), the trace buffers and the
integration. The channel (``channel.arrays.ChannelArrays``) stays numpy: the engine calls its
``send`` / ``deliver`` between two kernel calls (~2 % of a step in the profile). ``flush`` writes a
block of trace buffers into the (replicas, vehicles, steps) traces. ``step_threads`` is ``step``
over ``TESTBED_BATCH_THREADS`` threads, each a chunk of replicas (the same bytes for any split).

Bit equality with the scalar models: the kernel is compiled without ``fastmath`` and with numba's
default error model, and does each float operation of the scalar code in its order (IEEE
``+ - * /`` and ``sqrt`` are exact, and LLVM neither reassociates nor fuses a multiply-add without
fast-math flags); ``math.tanh`` and ``**`` compile to calls of the C library's ``tanh`` and ``pow``
(numba's ``unary_math_extern("tanh")`` and the ``llvm.pow`` intrinsic), which CPython's
``math.tanh`` and float ``**`` call too. IDM's ``(s_safe / gap) ** 2`` takes its exponent as an
argument, so LLVM cannot rewrite ``pow(x, 2.0)`` as ``x * x``. ``kernel_is_exact`` checks both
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

ENV = "TESTBED_BATCH_KERNEL"  # "0": numpy path; "1": the kernel (an error if it cannot run); unset: auto
THREADS_ENV = "TESTBED_BATCH_THREADS"  # threads of the kernel's step (default 1: a sweep runs processes)

try:  # the numpy path is the fallback where numba is not installed
    import numba
except ImportError:  # pragma: no cover - numba is a dependency
    numba = None

# the models with a kernel: their codes in the kernel, their parameter columns in ``P``
IADM, IDM = 0, 1
IADM_FIELDS = ("max_accel_mps2", "max_decel_mps2", "aggressiveness", "standstill_gap_m", "free_flow_speed_mps",
               "decel_negative", "radicand_zero", "decel_limit", "speed_equal_tol_mps", "dec_binding")
IDM_FIELDS = ("max_accel_mps2", "max_decel_mps2", "standstill_gap_m", "free_flow_speed_mps", "time_headway_s",
              "accel_exponent", "decel_limit", "min_gap_m", "two_sqrt_ab")
IADM_INTERNALS = ("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps", "v_acc_mps", "v_dec_mps", "a_comf_mps2",
                  "b_comf_mps2")
IDM_INTERNALS = ("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps")
N_PARAMS = max(len(IADM_FIELDS), len(IDM_FIELDS))
FIELDS = {IADM: IADM_FIELDS, IDM: IDM_FIELDS}
INTERNALS = {IADM: IADM_INTERNALS, IDM: IDM_INTERNALS}


def model_code(model) -> int | None:
    """The kernel's code of a registered controller model (``vehicles.registry.ControllerModel``),
    None where it has no kernel: a model other than IADM and IDM, or one whose array step is not
    the registered one (a test's replacement)."""
    from vehicles.iadm import iadm_step_arrays
    from vehicles.idm import idm_step_arrays

    return {id(iadm_step_arrays): IADM, id(idm_step_arrays): IDM}.get(id(model.step_arrays))


def wanted() -> bool | None:
    """What ``ENV`` asks for: False ("0"), True ("1"), None (unset or empty: use it if it can run)."""
    v = os.environ.get(ENV, "").strip()
    if v in ("", "auto"):
        return None
    if v in ("0", "1"):
        return v == "1"
    raise ValueError(f"{ENV}={v!r}: allowed values are 0 (numpy path), 1 (the compiled kernel), auto or unset")


def threads() -> int:
    """The threads ``step_threads`` splits the replicas over (``THREADS_ENV``, default 1: one
    thread, ``step``); the same bits for any number."""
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

    @_jit
    def _chunk(ch, k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks,
             kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec,
             sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed,
             use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx,
             recv, recv_of_d, inbound,
             driven, policy, assoc, cap, free_gap,
             model_of_d, P, iadm_codes, idm_codes, iadm_ints, idm_ints,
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
                        est_gap[w] = best
                        est_spd[w] = bs_best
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
                    ri = recv_of_d[i]
                    if use_v2x and ri >= 0:
                        eg, es = est_gap[ri], est_spd[ri]
                        est_ok = eg < math.inf
                    # fuse_arrays
                    est_ok = est_ok and not (sensed and rd_gap < eg - assoc[r, i])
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
                    if model_of_d[i] == IADM:
                        nx, bd = _iadm(sp0, s_fgap, lsp, has, P, i, dt, iadm_codes, iadm_ints, b_int, kb, r, c, rec)
                    else:
                        nx, bd = _idm(sp0, s_fgap, lsp, has, P, i, dt, two, idm_codes, idm_ints, b_int, kb, r, c,
                                      rec)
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
             model_of_d, P, iadm_codes, idm_codes, iadm_ints, idm_ints,
             scripted, script_speed):
        """Step ``k`` (time ``t``) of every replica; ``pos``, ``spd``, ``acc`` (R, V) advanced in place
        to step k + 1 (k < n) and ``span`` (R) set to their max - min (NaN if one is NaN).
        ``orders`` (R, V): each row's order of positions at the last step (any permutation at the
        first), sorted in place. The replicas in ``chunks`` chunks, one after the other."""
        for ch in range(chunks):
            _chunk(ch, k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks, kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec, sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed, use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx, recv, recv_of_d, inbound, driven, policy, assoc, cap, free_gap, model_of_d, P, iadm_codes, idm_codes, iadm_ints, idm_ints, scripted, script_speed)

    @functools.partial(numba.njit, cache=True, fastmath=False, nogil=True, parallel=True)
    def step_threads(k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks,
             kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec,
             sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed,
             use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx,
             recv, recv_of_d, inbound,
             driven, policy, assoc, cap, free_gap,
             model_of_d, P, iadm_codes, idm_codes, iadm_ints, idm_ints,
             scripted, script_speed):
        """``step`` with its chunks of replicas on numba's threads (independent replicas: the same
        bytes for any split). A function of its own, not a second dispatcher of ``step``'s: numba's
        cache keys a compiled function by its name and signature, not by ``parallel``."""
        for ch in numba.prange(chunks):
            _chunk(ch, k, t, n, dt, integration, two, pos, spd, acc, length, eq_len, span, orders, chunks, kb, b_pos, b_spd, b_acc, b_gap, b_lspd, b_lead, b_src, b_bound, b_int, rec, sens_of_d, sens_range, gap_std, speed_std, noise, noisy_gap, noisy_speed, use_v2x, store, ring, times_ext, l_timeout_eps, l_range, l_mode, l_length, tx, rx, recv, recv_of_d, inbound, driven, policy, assoc, cap, free_gap, model_of_d, P, iadm_codes, idm_codes, iadm_ints, idm_ints, scripted, script_speed)

if numba is not None:
    @_jit
    def flush(buf, out, k0, m):
        """``out[:, :, k0:k0 + m] = buf[:m].transpose(1, 2, 0)``: a block of ``m`` steps of (B, R, V)
        trace buffers written into the (R, V, steps) traces, 8 vehicles at a time (one cache line
        of ``buf`` per step, 8 contiguous runs of ``out``)."""
        R, V = buf.shape[1], buf.shape[2]
        for r in range(R):
            for c0 in range(0, V, 8):
                c1 = min(c0 + 8, V)
                for c in range(c0, c1):
                    o = out[r, c]
                    for j in range(m):
                        o[k0 + j] = buf[j, r, c]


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
