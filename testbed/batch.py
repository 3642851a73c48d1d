"""The batch engine: many replicas of one scenario layout stepped together as numpy arrays.

Replicas that share a *layout* (the same vehicle ids, roles, controller models, who is connected,
who has a sensor or a V2X receiver, the same step, duration and integration rule) are stepped as
``(replicas x vehicles)`` arrays and their links as ``(replicas x links)`` arrays. Everything else
may differ per replica: the seed, every channel parameter of every link, every controller, sensor,
V2X and fusion parameter, initial positions, speeds and lengths, the scripted profiles.

The engine runs the five phases of ``testbed.engine`` (tx, deliver, sense, decide, integrate) with
the same equations in the same floating-point order, so it reproduces the in-process engine bit for
bit on the same seed (the tests ask for 1e-9 relative):

* every random draw is pre-drawn from the same seeded streams: per link the loss uniforms
  (``rng_for(seed, "link-loss", s, r)``), the latency samples (``rng_for(seed, "link-latency", s,
  r)``, the k-th delivered packet gets the k-th sample), per vehicle the sensor noise
  (``rng_for(seed, "sensor", id)``, two normals per step). numpy's array draws equal the
  sequential scalar draws for every distribution used (pinned by ``tests/unit/test_batch.py``);
  the truncated normal keeps the non-negative values of the normal stream, which is exactly what
  the scalar rejection loop consumes;
* the drop models (Bernoulli, Gilbert-Elliott, empirical bursts) are stepped as arrays over links,
  each reading its own pre-drawn uniforms through a per-link pointer;
* transcendental functions whose numpy version is not the C library's (``tanh`` in eqs. 16-17,
  ``pow`` with exponent 2 in eq. 32, ``exp`` in the logistic PDR) are evaluated with the C library's
  function (``math.tanh``, ``np.power`` with an array exponent, ``math.exp``);
* Python's ``min``/``max`` are mirrored exactly (``_pymin``/``_pymax``), ties included.

The only difference left: where two V2X senders give exactly the same extrapolated gap, the scalar
engine keeps the one it received first, this engine the one whose link comes first; an exact tie of
two different vehicles' floating-point gaps does not happen in practice.

Pure core: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from channel.link import _AOI_KEYS, _LATENCY_KEYS, DUE_EPS_S, LinkStats
from channel.models import (
    DropsEmpirical,
    DropsGilbertElliott,
    LatencyConstant,
    LatencyEmpirical,
    LatencyGamma,
    LatencyLognormal,
    LatencyNormal,
    LatencyUniform,
    LinkModel,
    PdrConstant,
    PdrLogistic,
    PdrTable,
    empirical_burst_start_prob,
    empirical_mean_burst_len,
    gamma_shape_scale,
    ge_transition_probs,
    lognormal_mu_sigma,
)
from channel.seeding import rng_for
from testbed.engine import INTERNAL_KEYS, RunResult, VehicleTrace
from testbed.scenario import Scenario, time_at, vehicle_specs
from vehicles.iadm import IADMParams
from vehicles.idm import IDMParams
from vehicles.scripted import scripted_speed_mps

MODE = "batch"
SOURCE_NAMES = ("v2x", "sensor", "fused", "free", "script")
V2X, SENSOR, FUSED, FREE, SCRIPT = range(5)
BOUND_NAMES = ("acc", "free", "dec", "decel_limit", "stop", "idm", "script")
B_ACC, B_FREE, B_DEC, B_LIMIT, B_STOP, B_IDM, B_SCRIPT = range(7)
OUT_DELIVERED, OUT_RANGE, OUT_OUTAGE, OUT_LOSS = range(4)


class BatchError(ValueError):
    """Scenarios that cannot be stepped together (different layouts)."""


# ---------------------------------------------------------------- exact twins of Python scalars
def _pymin(a, b):
    """Python's ``min(a, b)`` elementwise: ``b`` only if ``b < a`` (ties and NaN keep ``a``)."""
    return np.where(b < a, b, a)


def _pymax(a, b):
    """Python's ``max(a, b)`` elementwise: ``b`` only if ``b > a``."""
    return np.where(b > a, b, a)


def tanh_exact(x: np.ndarray) -> np.ndarray:
    """``math.tanh`` elementwise (numpy's SIMD tanh differs from the C library's in the last bit)."""
    x = np.asarray(x, dtype=float)
    return np.fromiter(map(math.tanh, x.ravel().tolist()), float, count=x.size).reshape(x.shape)


def exp_exact(x: np.ndarray) -> np.ndarray:
    """``math.exp`` elementwise."""
    x = np.asarray(x, dtype=float)
    return np.fromiter(map(math.exp, x.ravel().tolist()), float, count=x.size).reshape(x.shape)


def pow_exact(x: np.ndarray, y) -> np.ndarray:
    """Python's ``x ** y`` for floats, elementwise: the C library's ``pow``. An array exponent keeps
    numpy off its ``x ** 2 -> x * x`` fast path, which rounds differently from ``pow``."""
    x = np.asarray(x, dtype=float)
    return np.power(x, np.broadcast_to(np.asarray(y, dtype=float), x.shape).copy())


# ---------------------------------------------------------------- parameters as arrays
def _field_arrays(params: Sequence[Sequence[object]], shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """``params[r][c]`` (frozen dataclasses) -> {field: (R, C) array} (floats, or object for text)."""
    names = list(type(params[0][0]).__dataclass_fields__)
    out = {}
    for name in names:
        values = [[getattr(p, name) for p in row] for row in params]
        arr = np.array(values, dtype=object if isinstance(values[0][0], str) else float)
        out[name] = arr.reshape(shape)
    return out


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

    @classmethod
    def of(cls, params: Sequence[Sequence[IADMParams]]) -> IADMArrays:
        shape = (len(params), len(params[0]))
        f = _field_arrays(params, shape)
        return cls(
            max_accel_mps2=f["max_accel_mps2"], max_decel_mps2=f["max_decel_mps2"],
            aggressiveness=f["aggressiveness"], standstill_gap_m=f["standstill_gap_m"],
            free_flow_speed_mps=f["free_flow_speed_mps"],
            decel_negative=f["decel_sign"] == "negative",
            radicand_zero=f["negative_radicand"] == "zero",
            decel_limit=f["decel_limit"] == "b_max",
            speed_equal_tol_mps=f["speed_equal_tol_mps"],
            dec_binding=f["constrained_when"] == "dec_binding",
        )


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

    @classmethod
    def of(cls, params: Sequence[Sequence[IDMParams]]) -> IDMArrays:
        shape = (len(params), len(params[0]))
        f = _field_arrays(params, shape)
        two_sqrt = np.array([[2.0 * math.sqrt(p.max_accel_mps2 * p.max_decel_mps2) for p in row]
                             for row in params], dtype=float).reshape(shape)
        return cls(
            max_accel_mps2=f["max_accel_mps2"], max_decel_mps2=f["max_decel_mps2"],
            standstill_gap_m=f["standstill_gap_m"], free_flow_speed_mps=f["free_flow_speed_mps"],
            time_headway_s=f["time_headway_s"], accel_exponent=f["accel_exponent"],
            decel_limit=f["decel_limit"] == "b_max", min_gap_m=f["min_gap_m"], two_sqrt_ab=two_sqrt,
        )


# ---------------------------------------------------------------- vectorised controllers
def _iadm_terms(speed, fspeed, s_fgap, p: IADMArrays, dt):
    """Eqs. 12-17 elementwise, in the operation order of ``vehicles.iadm._terms``."""
    s_safe = p.standstill_gap_m + speed * dt + _pymax(0.0, (speed - fspeed) * dt)
    s_net = s_fgap - s_safe
    dv = fspeed - speed
    x = np.where(np.abs(dv) > p.speed_equal_tol_mps, np.abs(dv), np.abs(s_net))
    th = tanh_exact(p.aggressiveness * x)
    a_comf = p.max_accel_mps2 * th
    b = p.max_decel_mps2 * th
    b_comf = np.where(p.decel_negative, -b, b)
    v_acc = speed + a_comf * dt
    radicand = fspeed * fspeed - 2.0 * b_comf * s_net
    root = np.sqrt(np.where(radicand >= 0.0, radicand, 0.0))
    v_dec = np.where(radicand >= 0.0, root, np.where(p.radicand_zero, 0.0, math.inf))
    return s_safe, s_net, a_comf, b_comf, v_acc, v_dec


def iadm_step_arrays(speed, s_fgap, leader_speed, has_leader, p: IADMArrays, dt: float) -> dict:
    """``vehicles.iadm.iadm_step`` elementwise (``has_leader`` False: ``leader_speed_mps=None``).

    Returns the terms of ``IADMTerms`` as arrays, ``bound`` as codes into ``BOUND_NAMES``.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        v_free = np.broadcast_to(p.free_flow_speed_mps, np.shape(speed))
        fspeed = np.where(has_leader, leader_speed, v_free)
        terms = _iadm_terms(speed, fspeed, s_fgap, p, dt)
        redo = has_leader & p.dec_binding & (terms[5] >= v_free)
        if redo.any():
            alt = _iadm_terms(speed, v_free, s_fgap, p, dt)
            terms = tuple(np.where(redo, a, t) for a, t in zip(alt, terms))
            fspeed = np.where(redo, v_free, fspeed)
        s_safe, s_net, a_comf, b_comf, v_acc, v_dec = terms
        nxt = _pymin(_pymin(v_acc, v_free), v_dec)
        bound = np.where(nxt == v_acc, B_ACC, np.where(nxt == v_free, B_FREE, B_DEC))
        limit = speed - p.max_decel_mps2 * dt
        lim = p.decel_limit & (nxt < limit)
        nxt = np.where(lim, limit, nxt)
        bound = np.where(lim, B_LIMIT, bound)
        stop = nxt < 0.0
        nxt = np.where(stop, 0.0, nxt)
        bound = np.where(stop, B_STOP, bound)
    return {"speed_next_mps": nxt, "v_acc_mps": v_acc, "v_free_mps": v_free, "v_dec_mps": v_dec,
            "fspeed_mps": fspeed, "s_fgap_m": s_fgap, "s_safe_m": s_safe, "s_net_m": s_net,
            "a_comf_mps2": a_comf, "b_comf_mps2": b_comf, "bound": bound}


def idm_step_arrays(speed, s_fgap, leader_speed, has_leader, p: IDMArrays, dt: float) -> dict:
    """``vehicles.idm.idm_step`` elementwise, in its operation order."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        fspeed = np.where(has_leader, leader_speed, p.free_flow_speed_mps)
        dv = speed - fspeed
        dyn = speed * p.time_headway_s + speed * dv / p.two_sqrt_ab
        s_safe = p.standstill_gap_m + _pymax(0.0, dyn)
        gap = _pymax(s_fgap, p.min_gap_m)
        accel = p.max_accel_mps2 * (
            1.0 - pow_exact(speed / p.free_flow_speed_mps, p.accel_exponent) - pow_exact(s_safe / gap, 2.0)
        )
        nxt = speed + dt * accel
        lim = p.decel_limit & (accel < -p.max_decel_mps2)
        nxt = np.where(lim, speed - p.max_decel_mps2 * dt, nxt)
        bound = np.where(lim, B_LIMIT, B_IDM)
        stop = nxt < 0.0
        nxt = np.where(stop, 0.0, nxt)
        bound = np.where(stop, B_STOP, bound)
    return {"speed_next_mps": nxt, "accel_mps2": accel, "fspeed_mps": fspeed, "s_fgap_m": s_fgap,
            "s_safe_m": s_safe, "s_net_m": s_fgap - s_safe, "bound": bound}


# ---------------------------------------------------------------- vectorised perception
POLICIES = ("v2x_first", "sensor_first", "min")
FREE_GAPS = ("min_range", "max_range", "infinite")


def fuse_arrays(sensed, rd_gap, rd_speed, est_ok, est_gap, est_speed, *, policy, assoc_tol_m,
                cap_m, free_gap_m):
    """``vehicles.perception.fuse`` elementwise.

    ``policy`` holds indices into ``POLICIES``; ``cap_m`` is min(s^sens, s^comm) over the equipment
    the vehicle has and ``free_gap_m`` the gap used when nothing is detected (per ``free_gap``).
    Returns (s_fgap_m, leader speed, has_leader, source code).
    """
    est_ok = est_ok & ~(est_ok & sensed & (rd_gap < est_gap - assoc_tol_m))
    both = est_ok & sensed
    gap = np.where(est_ok, est_gap, rd_gap)
    speed = np.where(est_ok, est_speed, rd_speed)
    source = np.where(est_ok, V2X, SENSOR)
    sensor_first = both & (policy == 1)
    gap = np.where(sensor_first, rd_gap, gap)
    speed = np.where(sensor_first, rd_speed, speed)
    source = np.where(sensor_first, SENSOR, source)
    fused = both & (policy == 2)
    gap = np.where(fused, _pymin(est_gap, rd_gap), gap)
    speed = np.where(fused, _pymin(est_speed, rd_speed), speed)
    source = np.where(fused, FUSED, source)
    has = est_ok | sensed
    s_fgap = np.where(has, _pymin(cap_m, gap), free_gap_m)
    return s_fgap, np.where(has, speed, np.nan), has, np.where(has, source, FREE)


# ---------------------------------------------------------------- the channel, vectorised
def latency_sequence(model, rng: np.random.Generator | None, count: int) -> np.ndarray:
    """The first ``count`` latencies (s) a ``Link`` with this model draws from ``rng``, in order."""
    if isinstance(model, LatencyConstant):
        return np.full(count, float(model.value_s))
    if isinstance(model, LatencyUniform):
        return rng.uniform(float(model.low_s), float(model.high_s), count)
    if isinstance(model, LatencyNormal):
        mean, std = float(model.mean_s), float(model.std_s)
        kept = np.empty(0)
        while kept.size < count:  # the scalar sampler rejects negatives, one normal per attempt
            draw = rng.normal(mean, std, max(64, 2 * (count - kept.size) + 16))
            kept = np.concatenate([kept, draw[draw >= 0.0]])
        return kept[:count]
    if isinstance(model, LatencyLognormal):
        mu, sigma = lognormal_mu_sigma(model)
        return rng.lognormal(mu, sigma, count)
    if isinstance(model, LatencyGamma):
        shape, scale = gamma_shape_scale(model)
        return rng.gamma(shape, scale, count)
    if isinstance(model, LatencyEmpirical):
        return model.samples[rng.integers(len(model.samples), size=count)].astype(float)
    raise TypeError(f"not a latency model: {model!r}")


class _Pdr:
    """``pdr_function`` of each slot's model, evaluated elementwise over a group of slots."""

    def __init__(self, models: list) -> None:
        self.groups: list[tuple[np.ndarray, object]] = []
        keyed: dict[str, tuple[list[int], object]] = {}
        for i, m in enumerate(models):
            keyed.setdefault(repr(m), ([], m))[0].append(i)
        for idx, m in keyed.values():
            self.groups.append((np.asarray(idx), m))
        self.size = len(models)

    def __call__(self, d: np.ndarray) -> np.ndarray:
        out = np.empty(self.size)
        for idx, m in self.groups:
            out[idx] = _pdr_values(m, d[idx])
        return out


def _pdr_values(m, d: np.ndarray) -> np.ndarray:
    if isinstance(m, PdrConstant):
        return np.full(d.shape, float(m.value))
    if isinstance(m, PdrTable):
        xs, ys = np.asarray(m.distance_m, float), np.asarray(m.pdr, float)
        if len(xs) == 1:
            return np.full(d.shape, ys[0])
        i = np.clip(np.searchsorted(xs, d, side="right"), 1, len(xs) - 1)
        x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
        mid = y0 + (y1 - y0) * (d - x0) / (x1 - x0)
        return np.where(d <= xs[0], ys[0], np.where(d >= xs[-1], ys[-1], mid))
    if isinstance(m, PdrLogistic):
        x = float(m.slope_per_m) * (d - float(m.d50_m))
        safe = np.where(x > 700.0, 0.0, x)
        return np.where(x > 700.0, 0.0, float(m.max_pdr) / (1.0 + exp_exact(safe)))
    raise TypeError(f"not a PDR model: {m!r}")


class _DropGroup:
    """The links of one drop-model kind (and one burst table), stepped as arrays.

    Each slot reads its own pre-drawn loss uniforms through ``ptr``; a slot whose outcome cannot
    depend on the draws (PDR constant 1 and a PDR-driven model) draws nothing.
    """

    def __init__(self, kind: str, slots: list[int], models: list[LinkModel], uniforms: np.ndarray):
        self.kind = kind
        self.slots = np.asarray(slots, dtype=np.intp)
        self.u = uniforms  # (G, M)
        self.u_flat = uniforms.ravel()
        g = len(slots)
        self.base = np.arange(g, dtype=np.intp) * uniforms.shape[1]
        self.ptr = np.zeros(g, dtype=np.intp)
        self.pdr = _Pdr([m.pdr for m in models])
        constant = np.array([m.pdr.kind == "constant" for m in models])
        self.needs_pdr = kind == "bernoulli"
        if kind == "gilbert_elliott":
            self.bad = np.zeros(g, dtype=bool)
            self.loss_good = np.array([float(m.drops.loss_good) for m in models])
            self.loss_bad = np.array([float(m.drops.loss_bad) for m in models])
            p_fixed, r = [], []
            for m, const in zip(models, constant):
                if m.drops.explicit or const:
                    p, rr = ge_transition_probs(m.drops, float(_pdr_values(m.pdr, np.zeros(1))[0]))
                    p_fixed.append(min(p, 1.0))
                    r.append(rr)
                else:
                    p_fixed.append(math.nan)
                    r.append(1.0 / float(m.drops.mean_burst_len))
            self.p_fixed, self.r = np.array(p_fixed), np.array(r)
            self.lossless_good_lossy_bad = bool((self.loss_good == 0.0).all() and (self.loss_bad == 1.0).all())
            self.needs_pdr = bool(np.isnan(self.p_fixed).any())
        elif kind == "empirical":  # one table per group
            table = models[0].drops
            cum = np.cumsum(np.asarray(table.prob, dtype=float))
            cum[-1] = math.inf
            self.cum, self.lengths = cum, np.asarray(table.burst_len, dtype=np.int64)
            self.mean = empirical_mean_burst_len(table)
            self.q_fixed = np.array([
                min(1.0, empirical_burst_start_prob(table, float(m.pdr.value))) if const else math.nan
                for m, const in zip(models, constant)])
            self.needs_pdr = bool(np.isnan(self.q_fixed).any())
            self.remaining = np.zeros(g, dtype=np.int64)
            self.after = np.zeros(g, dtype=bool)

    def lost(self, reach: np.ndarray, distance: np.ndarray) -> np.ndarray:
        """Step the models of the slots that reach the drop model; True where a packet is lost."""
        with np.errstate(invalid="ignore", divide="ignore"):
            pdr = self.pdr(distance) if self.needs_pdr else None
            if self.kind == "bernoulli":
                u = self.u_flat.take(self.base + self.ptr)
                self.ptr += reach
                return reach & ~(u < pdr)
            if self.kind == "gilbert_elliott":
                return self._ge(reach, pdr)
            return self._empirical(reach, pdr)

    def _ge(self, reach, pdr):
        flat = self.base + self.ptr
        u1 = self.u_flat.take(flat)
        p = self.p_fixed
        if pdr is not None:
            per = np.where(pdr <= 0.0, 1.0, _pymin(1.0, self.r * (1.0 - pdr) / pdr))
            p = np.where(np.isnan(p), per, p)
        bad = np.where(self.bad, ~(u1 < self.r), u1 < p)
        if self.lossless_good_lossy_bad:  # u2 < 0 never, u2 < 1 always: the loss is the state
            lost = bad
        else:
            lost = self.u_flat.take(flat + 1) < np.where(bad, self.loss_bad, self.loss_good)
        self.bad = np.where(reach, bad, self.bad)
        self.ptr += 2 * reach
        return reach & lost

    def _empirical(self, reach, pdr):
        running = reach & (self.remaining > 0)
        forced = reach & ~running & self.after
        fresh = reach & ~running & ~self.after
        q = self.q_fixed
        if pdr is not None:
            per = np.where(pdr <= 0.0, 1.0, _pymin(1.0, (1.0 - pdr) / (self.mean * pdr)))
            q = np.where(np.isnan(q), per, q)
        u1 = self.u_flat.take(self.base + self.ptr)
        u2 = self.u_flat.take(self.base + self.ptr + 1)
        start = fresh & (u1 < q)
        length = self.lengths[np.searchsorted(self.cum, u2, side="right").clip(0, len(self.lengths) - 1)]
        rem = np.where(running, self.remaining - 1, np.where(start, length - 1, self.remaining))
        self.after = np.where(running | start, rem == 0, np.where(forced, False, self.after))
        self.remaining = rem
        self.ptr += fresh.astype(np.intp) + start
        return running | start


class _Channel:
    """Every directed link of every replica: ``N = R * L`` slots, slot ``r * L + l``."""

    def __init__(self, scenarios: list[Scenario], links: list[tuple[str, str]], n: int, dt: float):
        R, L = len(scenarios), len(links)
        N = R * L
        self.N, self.n, self.dt = N, n, dt
        models = [s.link_model(a, b) for s in scenarios for a, b in links]
        names = [(s.seed, a, b) for s in scenarios for a, b in links]
        self.models = models
        self.range_m = np.array([float(m.range_m) for m in models])
        w = max((len(m.outages_s) for m in models), default=0)
        self.o_start = np.full((N, w), math.inf)
        self.o_end = np.full((N, w), -math.inf)
        for i, m in enumerate(models):
            for j, (a, b) in enumerate(m.outages_s):
                self.o_start[i, j], self.o_end[i, j] = float(a), float(b)
        self.has_outages = w > 0
        self.reorder = np.array([bool(m.reorder) for m in models])
        self.all_reorder = bool(self.reorder.all())
        # latency: a constant value, or a pre-drawn sequence read through lat_ptr
        self.lat_const = np.array([float(m.latency.value_s) if isinstance(m.latency, LatencyConstant)
                                   else math.nan for m in models])
        seq = [i for i, m in enumerate(models) if not isinstance(m.latency, LatencyConstant)]
        self.seq_slots = np.asarray(seq, dtype=np.intp)
        self.lat_seq = np.empty((len(seq), n + 1))
        for row, i in enumerate(seq):
            seed, a, b = names[i]
            self.lat_seq[row] = latency_sequence(models[i].latency, rng_for(seed, "link-latency", a, b), n + 1)
        self.lat_ptr = np.zeros(len(seq), dtype=np.intp)
        self.seq_rows = np.arange(len(seq))
        self.last = np.full(N, -math.inf)
        self.groups = self._drop_groups(models, names, n)
        self.outcome = np.zeros((n + 1, N), dtype=np.int8)
        self.applied = np.full((n + 1, N), math.nan)
        self.drawn = np.full((n + 1, N), math.nan)
        self.schedule = np.full((n + 1, N), -1, dtype=np.int32)
        self.store = np.full(N, -1, dtype=np.int32)  # newest delivered send step per link
        self.store_hist = np.empty((n + 1, N), dtype=np.int32)
        self._stats: dict[int, LinkStats] | None = None

    @staticmethod
    def _drop_groups(models, names, n) -> list[_DropGroup]:
        keyed: dict[tuple, list[int]] = {}
        for i, m in enumerate(models):
            d = m.drops
            certain = (isinstance(m.pdr, PdrConstant) and float(m.pdr.value) == 1.0
                       and not (isinstance(d, DropsGilbertElliott) and d.explicit))
            if certain:
                continue  # nothing can be lost by the drop model: no draw changes an outcome
            key = (d.kind, repr((d.burst_len, d.prob)) if isinstance(d, DropsEmpirical) else "")
            keyed.setdefault(key, []).append(i)
        groups = []
        for (kind, _), slots in keyed.items():
            per_packet = 1 if kind == "bernoulli" else 2
            u = np.empty((len(slots), per_packet * (n + 1) + 1))
            for row, i in enumerate(slots):
                seed, a, b = names[i]
                u[row] = rng_for(seed, "link-loss", a, b).random(u.shape[1])
            groups.append(_DropGroup(kind, slots, [models[i] for i in slots], u))
        return groups

    def send(self, k: int, t: float, distance: np.ndarray) -> None:
        """Phase 1 on every slot: one beacon generated at ``t`` per link, ``distance`` (N,) apart."""
        out = self.outcome[k]
        lost_range = distance > self.range_m
        reach = ~lost_range
        out[lost_range] = OUT_RANGE
        if self.has_outages:
            dark = reach & ((self.o_start <= t) & (t < self.o_end)).any(axis=1)
            out[dark] = OUT_OUTAGE
            reach &= ~dark
        delivered = reach.copy()
        for g in self.groups:
            lost = g.lost(reach[g.slots], distance[g.slots])
            out[g.slots[lost]] = OUT_LOSS
            delivered[g.slots[lost]] = False
        drawn = self.lat_const.copy()
        if self.seq_slots.size:
            drawn[self.seq_slots] = self.lat_seq[self.seq_rows, self.lat_ptr]
            self.lat_ptr += delivered[self.seq_slots]
        tdel = t + drawn
        if not self.all_reorder:
            held = ~self.reorder & (tdel < self.last)
            tdel = np.where(held, self.last, tdel)
            self.last = np.where(delivered & ~self.reorder, tdel, self.last)
        self.applied[k] = np.where(delivered, tdel - t, math.nan)
        self.drawn[k] = np.where(delivered, drawn, math.nan)
        slots = np.flatnonzero(delivered)
        due = self._due_steps(k, tdel[slots])
        keep = due <= self.n
        self.schedule[due[keep], slots[keep]] = k

    def _due_steps(self, k: int, tdel: np.ndarray) -> np.ndarray:
        """The step at whose ``pop_due(time_at(j))`` each delivery time is first due."""
        dt = self.dt
        j = np.maximum(k, np.ceil((tdel - DUE_EPS_S) / dt).astype(np.int64) - 1)
        while True:  # up: not yet due at j
            late = j * dt + DUE_EPS_S < tdel
            if not late.any():
                break
            j = j + late
        while True:  # down: due at j - 1 already (only if the estimate overshot)
            early = (j > k) & ((j - 1) * dt + DUE_EPS_S >= tdel)
            if not early.any():
                return j
            j = j - early

    def deliver(self, k: int) -> np.ndarray:
        """Phase 2: the newest send step delivered so far per slot (-1: none)."""
        np.maximum(self.store, self.schedule[k], out=self.store)
        self.store_hist[k] = self.store
        return self.store

    def stats(self, slot: int, times: np.ndarray) -> LinkStats:
        """``Link.stats()`` of one slot, from the recorded outcomes (computed once per slot)."""
        if self._stats is None:
            self._finish(times)
        cached = self._stats.get(slot)
        if cached is None:
            cached = self._stats[slot] = self._slot_stats(slot, times)
        return cached

    def _finish(self, times: np.ndarray) -> None:
        """Per-slot rows (contiguous) and every slot's burst histogram, vectorised."""
        self._stats = {}
        self._out = np.ascontiguousarray(self.outcome.T)
        self._applied = np.ascontiguousarray(self.applied.T)
        self._drawn = np.ascontiguousarray(self.drawn.T)
        self._store = np.ascontiguousarray(self.store_hist.T)
        lost = (self._out != OUT_DELIVERED).astype(np.int8)
        pad = np.zeros((self.N, 1), dtype=np.int8)
        edges = np.diff(np.concatenate([pad, lost, pad], axis=1), axis=1)
        s_slot, s_col = np.nonzero(edges == 1)
        _, e_col = np.nonzero(edges == -1)
        width = self.n + 3
        keys, counts = np.unique(s_slot * width + (e_col - s_col), return_counts=True)
        self._hist: dict[int, dict[int, int]] = {}
        for key, count in zip(keys.tolist(), counts.tolist()):
            self._hist.setdefault(key // width, {})[key % width] = count

    def _slot_stats(self, slot: int, times: np.ndarray) -> LinkStats:
        out = self._out[slot]
        delivered = out == OUT_DELIVERED
        hist = self._hist.get(slot, {})
        n_bursts = sum(hist.values())
        store = self._store[slot]
        seen = store >= 0
        sent = len(out)
        n_delivered = int(np.count_nonzero(delivered))
        return LinkStats(
            sent=sent, delivered=n_delivered,
            lost_range=int(np.count_nonzero(out == OUT_RANGE)),
            lost_outage=int(np.count_nonzero(out == OUT_OUTAGE)),
            lost_loss=int(np.count_nonzero(out == OUT_LOSS)),
            pdr=n_delivered / sent if sent else None,
            burst_hist=dict(sorted(hist.items())),
            mean_burst_len=sum(k * v for k, v in hist.items()) / n_bursts if n_bursts else None,
            max_burst_len=max(hist) if hist else 0,
            latency_s=summary_exact(self._applied[slot][delivered], _LATENCY_KEYS),
            latency_drawn_s=summary_exact(self._drawn[slot][delivered], _LATENCY_KEYS),
            aoi_s=summary_exact(times[seen] - times[store[seen]], _AOI_KEYS),
        )


def percentile_exact(sorted_values: np.ndarray, p: float) -> float:
    """``np.percentile(values, p)`` (method 'linear') of already sorted values, without its
    overhead: the same virtual index, the same two-sided interpolation (numpy's ``_lerp``)."""
    m = len(sorted_values)
    virtual = (m - 1) * (p / 100)
    if virtual >= m - 1:
        return float(sorted_values[-1])
    lo = math.floor(virtual)
    a, b = float(sorted_values[lo]), float(sorted_values[lo + 1])
    gamma = virtual - lo
    diff = b - a
    return b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma


def summary_exact(values: np.ndarray, keys: tuple[str, ...]) -> dict[str, float | None]:
    """``channel.link._summary`` of a 1-D array (mean, max, pXX), the same numbers, faster."""
    if values.size == 0:
        return {k: None for k in keys}
    values = np.ascontiguousarray(values, dtype=float)
    ordered = np.sort(values)
    out: dict[str, float | None] = {}
    for k in keys:
        if k == "mean":
            out[k] = float(values.mean())
        elif k == "max":
            out[k] = float(ordered[-1])
        else:
            out[k] = percentile_exact(ordered, float(k[1:]))
    return out


@dataclass
class BatchLink:
    """A finished link of one replica: what ``compute_metrics`` needs of a ``channel.link.Link``."""

    model: LinkModel
    sender: str
    receiver: str
    _channel: _Channel
    _slot: int
    _times: np.ndarray

    def stats(self) -> LinkStats:
        return self._channel.stats(self._slot, self._times)


# ---------------------------------------------------------------- the layout and the stepping
def layout_key(s: Scenario) -> tuple:
    """What replicas stepped together must share."""
    return (s.step_s, s.n_steps, s.integration, tuple(
        (v.id, v.role, v.controller.model, v.connected, v.v2x is None, v.sensor is None)
        for v in vehicle_specs(s)))


def _unique_profile_speeds(scenarios, col, times_next) -> np.ndarray:
    """(R, n+1) scripted speeds at t_k + dt, computed once per distinct (profile, initial speed)."""
    cache: dict[str, np.ndarray] = {}
    rows = []
    for s in scenarios:
        v = s.vehicles[col]
        key = repr((v.controller.profile, v.initial_speed_mps))
        if key not in cache:
            cache[key] = np.array([scripted_speed_mps(t, v.initial_speed_mps, v.controller.profile)
                                   for t in times_next])
        rows.append(cache[key])
    return np.array(rows)


class _Batch:
    """One layout's replicas, stepped together."""

    def __init__(self, scenarios: list[Scenario], record_internals: bool, lists: bool = True) -> None:
        self.lists = lists
        keys = {layout_key(s) for s in scenarios}
        if len(keys) != 1:
            raise BatchError("run_batch: the scenarios of one batch must share their layout")
        self.scenarios = scenarios
        self.record_internals = record_internals
        s0 = scenarios[0]
        self.specs = specs = vehicle_specs(s0)
        self.all_specs = [vehicle_specs(s) for s in scenarios]
        self.R, self.V = len(scenarios), len(specs)
        self.n, self.dt = s0.n_steps, s0.step_s
        self.integration = s0.integration
        self.ids = [v.id for v in specs]
        self.times = np.array([time_at(k, self.dt) for k in range(self.n + 1)])
        col = {v.id: i for i, v in enumerate(specs)}
        self.length = self._per_vehicle(lambda v: v.length_m)
        self.links = [(a.id, b.id) for a in specs if a.connected
                      for b in specs if b.id != a.id and b.v2x is not None]
        self.tx = np.array([col[a] for a, _ in self.links], dtype=np.intp)
        self.rx = np.array([col[b] for _, b in self.links], dtype=np.intp)
        self.scripted = [i for i, v in enumerate(specs) if v.role == "scripted"]
        self.driven = [i for i, v in enumerate(specs) if v.role != "scripted"]
        self.iadm = [i for i in self.driven if specs[i].controller.model == "iadm"]
        self.idm = [i for i in self.driven if specs[i].controller.model == "idm"]
        self._setup_perception()
        if self.iadm:
            self.p_iadm = IADMArrays.of([[sp[i].controller for i in self.iadm] for sp in self.all_specs])
        if self.idm:
            self.p_idm = IDMArrays.of([[sp[i].controller for i in self.idm] for sp in self.all_specs])
        times_next = [t + self.dt for t in self.times.tolist()]
        self.script_speed = {c: _unique_profile_speeds(scenarios, c, times_next) for c in self.scripted}

    def _per_vehicle(self, f, cols=None) -> np.ndarray:
        cols = range(self.V) if cols is None else cols
        return np.array([[float(f(sp[c])) for c in cols] for sp in self.all_specs]).reshape(self.R, -1)

    def _setup_perception(self) -> None:
        specs, n = self.specs, self.n
        self.sens = [i for i in self.driven if specs[i].sensor is not None]
        if self.sens:
            self.sens_range = self._per_vehicle(lambda v: v.sensor.range_m, self.sens)
            self.gap_std = self._per_vehicle(lambda v: v.sensor.gap_noise_std_m, self.sens)
            self.speed_std = self._per_vehicle(lambda v: v.sensor.speed_noise_std_mps, self.sens)
            self.noise = np.zeros((n + 1, self.R, len(self.sens), 2))
            for r, s in enumerate(self.scenarios):
                for j, c in enumerate(self.sens):
                    if self.gap_std[r, j] or self.speed_std[r, j]:  # else noise * 0 changes nothing
                        z = rng_for(s.seed, "sensor", specs[c].id).standard_normal(2 * (n + 1))
                        self.noise[:, r, j, :] = z.reshape(n + 1, 2)
            self.others = np.array([[o for o in range(self.V) if o != c] for c in self.sens])
        self.recv = [i for i in self.driven if specs[i].v2x is not None]
        if self.recv and self.links:
            per_link = lambda f: np.array([[float(f(sp[b])) for b in self.rx] for sp in self.all_specs])
            self.l_timeout = per_link(lambda v: v.v2x.timeout_s)
            self.l_range = per_link(lambda v: v.v2x.range_m)
            extra = np.array([[sp[b].v2x.extrapolation for b in self.rx] for sp in self.all_specs])
            self.l_none, self.l_accel = extra == "none", extra == "constant_accel"
            self.l_length = np.array([[sp[a].length_m for a in self.tx] for sp in self.all_specs])
            inbound = [[l for l, b in enumerate(self.rx) if b == c] for c in self.recv]
            width = max(1, max(len(x) for x in inbound))
            self.inbound = np.array([x + [-1] * (width - len(x)) for x in inbound], dtype=np.intp)
            self.inbound_pad = self.inbound < 0
        d = self.driven
        self.policy = np.array([[POLICIES.index(sp[c].fusion.policy) for c in d] for sp in self.all_specs])
        self.assoc = self._per_vehicle(lambda v: v.fusion.association_tol_m, d)
        caps, frees = [], []
        for sp in self.all_specs:
            cap_row, free_row = [], []
            for c in d:
                v = sp[c]
                ranges = [e.range_m for e in (v.sensor, v.v2x) if e is not None]
                cap = min(ranges) if ranges else math.inf
                cap_row.append(cap)
                free_row.append({"min_range": cap, "max_range": max(ranges, default=math.inf),
                                 "infinite": math.inf}[v.fusion.free_gap])
            caps.append(cap_row)
            frees.append(free_row)
        self.cap = np.array(caps, dtype=float).reshape(self.R, -1)
        self.free_gap = np.array(frees, dtype=float).reshape(self.R, -1)

    # ------------------------------------------------------------ phases
    def _true_leaders(self, pos, spd):
        R, V = self.R, self.V
        rows = np.arange(R)[:, None]
        order = np.argsort(pos, axis=1, kind="stable")
        ahead = np.full((R, V), -1, dtype=np.intp)
        ahead[rows, order[:, :-1]] = order[:, 1:]
        has = ahead >= 0
        a = np.where(has, ahead, 0)
        gap = np.where(has, pos[rows, a] - self.length[rows, a] - pos, math.nan)
        return ahead, gap, np.where(has, spd[rows, a], math.nan)

    def _sense(self, k, pos, spd):
        """Phase 3: (detected, gap, speed) per sensor column, as ``sense_leader``."""
        own = pos[:, self.sens][:, :, None]
        opos = pos[:, self.others]
        gaps = opos - self.length[:, self.others] - own
        gaps = np.where(opos > own, gaps, math.inf)
        j = np.argmin(gaps, axis=2)
        best = np.take_along_axis(gaps, j[:, :, None], axis=2)[:, :, 0]
        which = self.others[np.arange(len(self.sens))[None, :], j]
        speed = np.take_along_axis(spd, which, axis=1)
        detected = np.isfinite(best) & ~(best > self.sens_range)
        noise = self.noise[k]
        return detected, best + self.gap_std * noise[:, :, 0], speed + self.speed_std * noise[:, :, 1]

    def _v2x(self, t, store, pos, h_pos, h_spd, h_acc):
        """``v2x_estimate`` per receiving column from the newest delivered beacons."""
        R, L, V = self.R, len(self.links), self.V
        kk = store.reshape(R, L)
        has = kk >= 0
        k0 = np.where(has, kk, 0)
        gen = self.times[k0]
        age = t - gen
        fresh = has & ~(age > self.l_timeout + 1e-9)
        flat = (k0 * R + np.arange(R)[:, None]) * V + self.tx[None, :]
        bp, bs, ba = h_pos.ravel()[flat], h_spd.ravel()[flat], h_acc.ravel()[flat]
        age0 = _pymax(age, 0.0)
        position = np.where(self.l_none, bp, bp + bs * age0)
        speed = bs
        if self.l_accel.any():
            sp = _pymax(0.0, bs + ba * age0)
            position = np.where(self.l_accel, bp + 0.5 * (bs + sp) * age0, position)
            speed = np.where(self.l_accel, sp, bs)
        own = pos[:, self.rx]
        gap = position - self.l_length - own
        ok = fresh & ~(position <= own) & (gap <= self.l_range)
        gap = np.where(ok, gap, math.inf)
        g = np.where(self.inbound_pad[None], math.inf, gap[:, self.inbound])
        ok_g = np.where(self.inbound_pad[None], False, ok[:, self.inbound])
        j = np.argmin(g, axis=2)
        est_gap = np.take_along_axis(g, j[:, :, None], axis=2)[:, :, 0]
        est_speed = np.take_along_axis(speed[:, self.inbound], j[:, :, None], axis=2)[:, :, 0]
        return ok_g.any(axis=2), est_gap, est_speed

    def run(self) -> list[RunResult]:
        started = time.perf_counter()
        R, V, n, dt = self.R, self.V, self.n, self.dt
        chan = _Channel(self.scenarios, self.links, n, dt) if self.links else None
        pos = self._per_vehicle(lambda v: v.initial_position_m)
        spd = self._per_vehicle(lambda v: v.initial_speed_mps)
        acc = np.zeros((R, V))
        shape = (n + 1, R, V)
        h_pos, h_spd, h_acc = np.empty(shape), np.empty(shape), np.empty(shape)
        h_dec, h_gap, h_lspd = np.empty(shape), np.empty(shape), np.empty(shape)
        h_lead = np.empty(shape, dtype=np.int8)
        h_src = np.full(shape, SCRIPT, dtype=np.int8)
        h_bound = np.full(shape, B_SCRIPT, dtype=np.int8)
        h_int = {key: np.full(shape, math.nan) for key in INTERNAL_KEYS} if self.record_internals else {}
        d = self.driven
        nd = len(d)
        pos_in_d = {c: i for i, c in enumerate(d)}
        sens_d = np.array([pos_in_d[c] for c in self.sens], dtype=np.intp)
        recv_d = np.array([pos_in_d[c] for c in self.recv], dtype=np.intp)
        iadm_d = np.array([pos_in_d[c] for c in self.iadm], dtype=np.intp)
        idm_d = np.array([pos_in_d[c] for c in self.idm], dtype=np.intp)
        use_v2x = chan is not None and len(self.recv) > 0
        for k in range(n + 1):
            t = float(self.times[k])
            h_pos[k], h_spd[k], h_acc[k] = pos, spd, acc
            if chan is not None:
                chan.send(k, t, np.abs(pos[:, self.rx] - pos[:, self.tx]).ravel())
                store = chan.deliver(k)
            ahead, gap, lspd = self._true_leaders(pos, spd)
            nxt = np.empty((R, V))
            for c in self.scripted:
                nxt[:, c] = self.script_speed[c][:, k]
            if nd:
                sensed = np.zeros((R, nd), dtype=bool)
                rd_gap, rd_spd = np.full((R, nd), math.inf), np.full((R, nd), math.nan)
                if self.sens:
                    sensed[:, sens_d], rd_gap[:, sens_d], rd_spd[:, sens_d] = self._sense(k, pos, spd)
                est_ok = np.zeros((R, nd), dtype=bool)
                est_gap, est_spd = np.full((R, nd), math.inf), np.full((R, nd), math.nan)
                if use_v2x:
                    est_ok[:, recv_d], est_gap[:, recv_d], est_spd[:, recv_d] = self._v2x(
                        t, store, pos, h_pos, h_spd, h_acc)
                s_fgap, l_speed, has, src = fuse_arrays(
                    sensed, rd_gap, rd_spd, est_ok, est_gap, est_spd, policy=self.policy,
                    assoc_tol_m=self.assoc, cap_m=self.cap, free_gap_m=self.free_gap)
                h_src[k][:, d] = src
                for cols, idx, step, p in ((self.iadm, iadm_d, iadm_step_arrays, "p_iadm"),
                                           (self.idm, idm_d, idm_step_arrays, "p_idm")):
                    if not cols:
                        continue
                    terms = step(spd[:, cols], s_fgap[:, idx], l_speed[:, idx], has[:, idx],
                                 getattr(self, p), dt)
                    nxt[:, cols] = terms["speed_next_mps"]
                    h_bound[k][:, cols] = terms["bound"]
                    for key in h_int:
                        if key in terms:
                            h_int[key][k][:, cols] = terms[key]
            h_dec[k] = (nxt - spd) / dt
            h_gap[k], h_lspd[k], h_lead[k] = gap, lspd, ahead
            if k < n:
                if self.integration == "ballistic":
                    dx = 0.5 * (spd + nxt) * dt
                elif self.integration == "euler":
                    dx = spd * dt
                else:
                    dx = nxt * dt
                pos, acc, spd = pos + dx, (nxt - spd) / dt, nxt
        wall = (time.perf_counter() - started) / R
        return [self._result(r, chan, h_pos, h_spd, h_dec, h_gap, h_lspd, h_lead, h_src, h_bound, h_int,
                             wall) for r in range(R)]

    def _result(self, r, chan, h_pos, h_spd, h_dec, h_gap, h_lspd, h_lead, h_src, h_bound, h_int,
                wall) -> RunResult:
        ids = np.array(self.ids + [None], dtype=object)
        src_names = np.array(SOURCE_NAMES, dtype=object)
        bound_names = np.array(BOUND_NAMES, dtype=object)
        conv = (lambda a: a.tolist()) if self.lists else np.ascontiguousarray
        traces = {}
        for c, vid in enumerate(self.ids):
            internals = ({key: conv(h_int[key][:, r, c]) for key in INTERNAL_KEYS} if h_int
                         else {key: [] for key in INTERNAL_KEYS})
            traces[vid] = VehicleTrace(
                position_m=conv(h_pos[:, r, c]), speed_mps=conv(h_spd[:, r, c]),
                accel_mps2=conv(h_dec[:, r, c]), gap_m=conv(h_gap[:, r, c]),
                leader=ids[h_lead[:, r, c]].tolist(), leader_speed_mps=conv(h_lspd[:, r, c]),
                source=src_names[h_src[:, r, c]].tolist(), bound=bound_names[h_bound[:, r, c]].tolist(),
                internals=internals,
            )
        L = len(self.links)
        s = self.scenarios[r]
        links = {(a, b): BatchLink(s.link_model(a, b), a, b, chan, r * L + l, self.times)
                 for l, (a, b) in enumerate(self.links)}
        return RunResult(s, MODE, self.times.tolist(), traces, links, wall_s=wall)


def run_batch(scenarios: Sequence[Scenario], *, record_internals: bool = True, lists: bool = True,
              max_replicas: int = 256) -> list[RunResult]:
    """Run every scenario, stepping those of one layout together; results in the input order.

    ``max_replicas`` bounds one array batch (memory grows with replicas x steps x links);
    ``record_internals=False`` leaves the controller internals out of the traces (``compute_metrics``
    does not read them); ``lists=False`` keeps the numeric trace series as numpy arrays instead of
    lists (same values; ``compute_metrics`` accepts both, and it saves the conversion).
    """
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(scenarios):
        groups.setdefault(layout_key(s), []).append(i)
    out: list[RunResult | None] = [None] * len(scenarios)
    for idx in groups.values():
        for start in range(0, len(idx), max_replicas):
            part = idx[start:start + max_replicas]
            for i, res in zip(part, _Batch([scenarios[i] for i in part], record_internals, lists).run()):
                out[i] = res
    return out  # type: ignore[return-value]
