"""The batch engine: many replicas of one scenario layout stepped together as numpy arrays.

Replicas that share a *layout* (the same vehicle ids, roles, controller models, who is connected,
who has a sensor or a V2X receiver, the same step, duration and integration rule) are stepped as
``(replicas x vehicles)`` arrays and their links as ``(replicas x links)`` arrays. Everything else
may differ per replica: the seed, every channel parameter of every link, every controller, sensor,
V2X and fusion parameter, initial positions, speeds and lengths, the scripted profiles.

The engine runs the five phases of ``testbed.engines.inprocess`` (tx, deliver, sense, decide, integrate) with
the same equations in the same floating-point order, so it reproduces the in-process engine bit for
bit on the same seed (the tests ask for 1e-9 relative and get 0):

* every random draw is pre-drawn from the same seeded streams: per link the loss uniforms
  (``rng_for(seed, "link-loss", s, r)``), the latency samples (``rng_for(seed, "link-latency", s,
  r)``, the k-th delivered packet gets the k-th sample), per vehicle the sensor noise
  (``rng_for(seed, "sensor", id)``, two normals per step). numpy's array draws equal the
  sequential scalar draws for every distribution used (pinned by ``tests/unit/test_batch.py``);
  the truncated normal keeps the non-negative values of the normal stream, which is exactly what
  the scalar rejection loop consumes;
* the drop models (Bernoulli, Gilbert-Elliott, empirical bursts) are stepped as arrays over links,
  each reading its own pre-drawn uniforms through a per-link pointer;
* the sensor's leader (``sense_leader``: the smallest gap ``position - length - own`` ahead, the
  first in scenario order on ties) and the true leader come from one stable argsort of the
  positions per step (``sense_arrays``, O(V log V)); a row where two gaps could round to the same
  value is scanned in full;
* transcendental functions whose numpy version is not the C library's: ``tanh`` (eqs. 16-17) is
  evaluated with the C library's own formula on numpy's ``expm1`` where a self-check shows that
  this reproduces ``math.tanh`` (else element by element with ``math.tanh``), ``pow`` with
  exponent 2 (eq. 32) with ``np.power`` and an array exponent, ``exp`` (logistic PDR) with
  ``math.exp``;
* Python's ``min``/``max`` are mirrored exactly (``pymin``/``pymax``), ties included.

The only difference left: where two V2X senders give exactly the same extrapolated gap, the scalar
engine keeps the one it received first, this engine the one whose link comes first; an exact tie of
two different vehicles' floating-point gaps does not happen in practice.

Pure core: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from channel.link import AOI_KEYS, DUE_EPS_S, LATENCY_KEYS, LinkStats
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
from channel.seeding import name_words
from testbed.common.result import INTERNAL_KEYS, RunResult, VehicleTrace
from testbed.config.scenario import Scenario, time_at, vehicle_specs
from vehicles import registry
from vehicles.exact import exp_exact, filled, pymax, pymin
from vehicles.scripted import scripted_speed_mps

MODE = "batch"
SOURCE_NAMES = ("v2x", "sensor", "fused", "free", "script")
V2X, SENSOR, FUSED, FREE, SCRIPT = range(5)
BOUND_NAMES = (*registry.bound_names(), "script")  # every registered model's, and a scripted vehicle's
B_SCRIPT = BOUND_NAMES.index("script")
OUT_DELIVERED, OUT_RANGE, OUT_OUTAGE, OUT_LOSS = range(4)
MEMORY_BUDGET_BYTES = 1536 * 2**20  # one array batch's working set (run_batch sizes batches by it)
BLOCK = 64  # steps buffered before the traces are written out (replica-major) in one copy


class BatchError(ValueError):
    """Scenarios that cannot be stepped together (different layouts)."""


@functools.lru_cache(maxsize=4096)
def _words(name: str) -> tuple[int, ...]:
    return name_words(name)


def _rng(seed: int, purpose: str, *names: str) -> np.random.Generator:
    """``channel.seeding.rng_for`` with the name hashes cached (the same generator, faster)."""
    key = _words(purpose)
    for name in names:
        key += _words(name)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy=seed, spawn_key=key)))


def _nothing(shape: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(found, gap, speed) where nothing is found: false, inf, nan (read-only, made once)."""
    return filled(shape, False, bool), filled(shape, math.inf), filled(shape, math.nan)


def _in_columns(shape: tuple, cols, found, gap, speed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(found, gap, speed) of every driven vehicle from those of some of them (columns ``cols``);
    the others found nothing."""
    f, g, v = np.zeros(shape, dtype=bool), np.full(shape, math.inf), np.full(shape, math.nan)
    f[:, cols], g[:, cols], v[:, cols] = found, gap, speed
    return f, g, v


# ---------------------------------------------------------------- parameters as arrays
def _distinct(params: Sequence[Sequence[object]]):
    """The rows of ``params`` with one entry per distinct parameter set (frozen dataclasses hash)."""
    cache: dict = {}
    return [[cache.setdefault(p, p) for p in row] for row in params]


# ---------------------------------------------------------------- vectorised perception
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
            keyed.setdefault(("constant", float(m.value)) if isinstance(m, PdrConstant) else repr(m), ([], m))[0].append(i)
        for idx, m in keyed.values():
            self.groups.append((np.asarray(idx), m))
        self.size = len(models)
        self.constant = None  # every model constant: the values, no distance needed
        if all(isinstance(m, PdrConstant) for m in models):
            self.constant = np.array([float(m.value) for m in models])

    def __call__(self, d: np.ndarray | None) -> np.ndarray:
        if self.constant is not None:
            return self.constant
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
            per = np.where(pdr <= 0.0, 1.0, pymin(1.0, self.r * (1.0 - pdr) / pdr))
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
            per = np.where(pdr <= 0.0, 1.0, pymin(1.0, (1.0 - pdr) / (self.mean * pdr)))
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


def _due_steps(k, tdel: np.ndarray, dt: float) -> np.ndarray:
    """The step at whose ``pop_due(time_at(j))`` each delivery time is first due (``k``: the send
    step, a number or an array like ``tdel``)."""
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


class _Channel:
    """Every directed link of every replica: ``N = R * L`` slots, slot ``r * L + l``.

    Recorded per step and slot: the outcome (int8) and the schedule (the send step delivered at
    each step); the latencies and the receiver's newest packet are rebuilt from them, and from the
    pre-drawn latency samples, when the statistics are asked for.
    """

    def __init__(self, scenarios: list[Scenario], links: list[tuple[str, str]], n: int, dt: float,
                 tx: np.ndarray, rx: np.ndarray, times: np.ndarray):
        R, L = len(scenarios), len(links)
        N = R * L
        self.R, self.L, self.N, self.n, self.dt = R, L, N, n, dt
        self.times = times
        self.tx, self.rx = tx, rx
        models = [s.link_model(a, b) for s in scenarios for a, b in links]
        names = [(s.seed, a, b) for s in scenarios for a, b in links]
        self.models = models
        distinct = {id(m): m for m in models}
        self.range_m = np.array([float(m.range_m) for m in models])
        self.range_min = self.range_m.reshape(R, L).min(axis=1)
        w = max((len(m.outages_s) for m in distinct.values()), default=0)
        self.has_outages = w > 0
        if self.has_outages:
            self.o_start = np.full((N, w), math.inf)
            self.o_end = np.full((N, w), -math.inf)
            windows = set()
            for i, m in enumerate(models):
                for j, (a, b) in enumerate(m.outages_s):
                    self.o_start[i, j], self.o_end[i, j] = float(a), float(b)
                    windows.add((float(a), float(b)))
            self.dark_any = np.zeros(n + 1, dtype=bool)
            for a, b in windows:
                self.dark_any |= (a <= times) & (times < b)
        self.reorder = np.array([bool(m.reorder) for m in models])
        # latency: a constant value (its due step precomputed per send step), or a pre-drawn sequence
        is_const = np.array([isinstance(m.latency, LatencyConstant) for m in models])
        self.lat_const = np.array([float(m.latency.value_s) if c else math.nan for m, c in zip(models, is_const)])
        self.const_groups = []  # (slots or None for all, due step per send step)
        values = self.lat_const[is_const]
        for c in np.unique(values):
            slots = np.flatnonzero(is_const & (self.lat_const == c))
            due = _due_steps(np.arange(n + 1), times + c, dt)
            self.const_groups.append((None if slots.size == N else slots, due.tolist()))
        seq = np.flatnonzero(~is_const)
        self.seq_slots = seq
        self.seq_row = np.full(N, -1, dtype=np.intp)
        self.seq_row[seq] = np.arange(seq.size)
        self.lat_seq = np.empty((len(seq), n + 1))
        for row, i in enumerate(seq.tolist()):
            seed, a, b = names[i]
            self.lat_seq[row] = latency_sequence(models[i].latency, _rng(seed, "link-latency", a, b), n + 1)
        self.lat_ptr = np.zeros(len(seq), dtype=np.intp)
        self.seq_rows = np.arange(len(seq))
        self.seq_hold = ~self.reorder[seq]
        self.seq_last = np.full(len(seq), -math.inf)
        self.groups = self._drop_groups(models, names, n)
        self.need_distance = any(g.needs_distance for g in self.groups)
        self.outcome = np.zeros((n + 1, N), dtype=np.int8)
        sdt = np.int16 if n < 32000 else np.int32
        self.schedule = np.full((n + 1, N), -1, dtype=sdt)
        self.store = np.full(N, -1, dtype=np.intp)  # newest delivered send step per slot
        self.all_true = np.ones(N, dtype=bool)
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
                _rng(seed, "link-loss", a, b).random(out=u[row])
            g = _DropGroup(kind, slots, [models[i] for i in slots], u)
            g.all_slots = len(slots) == len(models)
            g.needs_distance = g.needs_pdr and any(not isinstance(models[i].pdr, PdrConstant) for i in slots)
            groups.append(g)
        return groups

    def _distance(self, pos: np.ndarray) -> np.ndarray:
        return np.abs(pos[:, self.rx] - pos[:, self.tx]).ravel()

    def send(self, k: int, t: float, pos: np.ndarray, span: np.ndarray | None = None) -> None:
        """Phase 1 on every slot: one beacon generated at ``t`` per link, the sender and receiver at
        ``pos`` (R, V); ``span``: max - min of each row's positions (NaN if one is NaN), if known."""
        out = self.outcome[k]
        distance = self._distance(pos) if self.need_distance else None
        reach = None  # None: every slot reaches the drop model
        if distance is None:
            # fl(|x - y|) <= fl(max - min): when the span is within every range, nothing is out of it
            if span is None:
                span = pos.max(axis=1) - pos.min(axis=1)
            if not (span <= self.range_min).all():
                distance = self._distance(pos)
        if distance is not None:
            lost_range = distance > self.range_m
            if lost_range.any():
                out[lost_range] = OUT_RANGE
                reach = ~lost_range
        if self.has_outages and self.dark_any[k]:
            dark = ((self.o_start <= t) & (t < self.o_end)).any(axis=1)
            if reach is not None:
                dark &= reach
            if dark.any():
                out[dark] = OUT_OUTAGE
                reach = ~dark if reach is None else reach & ~dark
        if reach is None:
            reach = self.all_true
        delivered = reach
        for g in self.groups:
            if g.all_slots:
                lost = g.lost(reach, distance)
                if lost.any():
                    out[lost] = OUT_LOSS
                    delivered = delivered & ~lost
            else:
                lost = g.lost(reach[g.slots], None if distance is None else distance[g.slots])
                if lost.any():
                    gone = g.slots[lost]
                    out[gone] = OUT_LOSS
                    delivered = delivered.copy() if delivered is reach else delivered
                    delivered[gone] = False
        n = self.n
        for slots, due_steps in self.const_groups:
            due = due_steps[k]
            if due > n:
                continue
            row = self.schedule[due]
            if slots is None:
                if delivered is self.all_true:
                    row.fill(k)
                else:
                    np.copyto(row, k, where=delivered)
            else:
                row[slots] = np.where(delivered[slots], k, row[slots])
        if self.seq_slots.size:
            seq = self.seq_slots
            dl = delivered[seq]
            drawn = self.lat_seq[self.seq_rows, self.lat_ptr]
            self.lat_ptr += dl
            tdel = t + drawn
            held = self.seq_hold & (tdel < self.seq_last)
            tdel = np.where(held, self.seq_last, tdel)
            self.seq_last = np.where(dl & self.seq_hold, tdel, self.seq_last)
            idx = np.flatnonzero(dl)
            due = _due_steps(k, tdel[idx], self.dt)
            keep = due <= n
            self.schedule[due[keep], seq[idx[keep]]] = k

    def deliver(self, k: int) -> np.ndarray:
        """Phase 2: the newest send step delivered so far per slot (-1: none)."""
        np.maximum(self.store, self.schedule[k], out=self.store)
        return self.store

    # ------------------------------------------------------------ statistics
    def stats(self, slot: int) -> LinkStats:
        """``Link.stats()`` of one slot, from the recorded outcomes (all slots at once, once)."""
        if self._stats is None:
            self._finish()
        return self._stats[slot]

    def _finish(self) -> None:
        n1, N = self.n + 1, self.N
        times = self.times
        self._stats = {}
        out = self.outcome
        counts = [np.count_nonzero(out == code, axis=0).tolist()
                  for code in (OUT_DELIVERED, OUT_RANGE, OUT_OUTAGE, OUT_LOSS)]
        hist = _burst_hists(out)
        chunk = max(1, 1_500_000 // n1)
        cols = np.arange(n1)
        for s0 in range(0, N, chunk):
            s1 = min(N, s0 + chunk)
            S = s1 - s0
            dl = np.ascontiguousarray((out[:, s0:s1] == OUT_DELIVERED).T)
            m = dl.sum(axis=1)
            fill = cols < m[:, None]
            # the drawn latency of the j-th delivered packet: the constant, or the j-th sample
            drawn = np.where(fill, self.lat_const[s0:s1, None], math.nan)
            rows = self.seq_row[s0:s1]
            sq = np.flatnonzero(rows >= 0)
            if sq.size:
                drawn[sq] = np.where(fill[sq], self.lat_seq[rows[sq]], math.nan)
            sent_at = np.full((S, n1), math.nan)
            sent_at[fill] = times[np.nonzero(dl)[1]]
            tdel = sent_at + drawn
            hold = np.flatnonzero(~self.reorder[s0:s1])
            if hold.size:  # held until the previous delivery: a running maximum
                tdel[hold] = np.maximum.accumulate(tdel[hold], axis=1)
            applied = tdel - sent_at
            lat = _summaries(applied, m, LATENCY_KEYS)
            lat_drawn = _summaries(drawn, m, LATENCY_KEYS)
            store = np.maximum.accumulate(self.schedule[:, s0:s1], axis=0).T.astype(np.intp)
            seen = store >= 0
            m_seen = seen.sum(axis=1)
            aoi = np.full((S, n1), math.nan)
            aoi[cols < m_seen[:, None]] = (times[None, :] - times[np.maximum(store, 0)])[seen]
            age = _summaries(aoi, m_seen, AOI_KEYS)
            for i in range(S):
                slot = s0 + i
                h = hist.get(slot, {})
                nb = sum(h.values())
                delivered = counts[0][slot]
                self._stats[slot] = LinkStats(
                    sent=n1, delivered=delivered, lost_range=counts[1][slot], lost_outage=counts[2][slot],
                    lost_loss=counts[3][slot], pdr=delivered / n1 if n1 else None,
                    burst_hist=dict(sorted(h.items())),
                    mean_burst_len=sum(k * v for k, v in h.items()) / nb if nb else None,
                    max_burst_len=max(h) if h else 0,
                    latency_s=lat[i], latency_drawn_s=lat_drawn[i], aoi_s=age[i])


def _burst_hists(outcome: np.ndarray) -> dict[int, dict[int, int]]:
    """Every slot's burst histogram {length: count} of its lost packets, vectorised."""
    n1, N = outcome.shape
    lost = np.ascontiguousarray((outcome != OUT_DELIVERED).T).astype(np.int8)
    pad = np.zeros((N, 1), dtype=np.int8)
    edges = np.diff(np.concatenate([pad, lost, pad], axis=1), axis=1)
    s_slot, s_col = np.nonzero(edges == 1)
    _, e_col = np.nonzero(edges == -1)
    width = n1 + 2
    keys, counts = np.unique(s_slot * width + (e_col - s_col), return_counts=True)
    hist: dict[int, dict[int, int]] = {}
    for key, count in zip(keys.tolist(), counts.tolist()):
        hist.setdefault(key // width, {})[key % width] = count
    return hist


def _summaries(values: np.ndarray, m: np.ndarray, keys: tuple[str, ...]) -> list[dict]:
    """``summary_exact`` of each row's first ``m`` values (the rest is padding), vectorised:
    the same sort, the same percentile arithmetic, the same pairwise sum per row (rows of one
    length summed together)."""
    S = len(m)
    out = [dict.fromkeys(keys) for _ in range(S)]
    some = m > 0
    if not some.any():
        return out
    ordered = np.sort(values, axis=1)  # NaN padding sorts last
    rows = np.arange(S)
    last = np.maximum(m - 1, 0)
    cols: dict[str, list] = {}
    for k in keys:
        if k == "mean":
            mean = np.full(S, math.nan)
            for length in np.unique(m[some]).tolist():
                sel = np.flatnonzero(m == length)
                mean[sel] = np.ascontiguousarray(values[sel, :length]).sum(axis=1) / length
            cols[k] = mean.tolist()
        elif k == "max":
            cols[k] = ordered[rows, last].tolist()
        else:
            p = float(k[1:])
            virtual = last * (p / 100)
            top = virtual >= last
            lo_f = np.floor(virtual)
            lo = np.minimum(lo_f.astype(np.intp), np.maximum(last - 1, 0))
            a = ordered[rows, lo]
            b = ordered[rows, np.minimum(lo + 1, last)]
            gamma = virtual - lo_f
            diff = b - a
            with np.errstate(invalid="ignore"):
                val = np.where(gamma >= 0.5, b - diff * (1 - gamma), a + diff * gamma)
            cols[k] = np.where(top, ordered[rows, last], val).tolist()
    for i in np.flatnonzero(some).tolist():
        out[i] = {k: cols[k][i] for k in keys}
    return out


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

    def stats(self) -> LinkStats:
        return self._channel.stats(self._slot)


class Labels(Sequence):
    """A read-only sequence of names stored as codes (``names[codes[i]]``): the ``leader``,
    ``source`` and ``bound`` series of a trace when ``run_batch(lists=False)``. Compares equal to
    the list of the same names; a slice is a list."""

    __slots__ = ("codes", "names")

    def __init__(self, codes: np.ndarray, names: tuple) -> None:
        self.codes, self.names = codes, names

    def __len__(self) -> int:
        return len(self.codes)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return list(map(self.names.__getitem__, self.codes[i].tolist()))
        return self.names[self.codes[i]]

    def __iter__(self):
        return iter(map(self.names.__getitem__, self.codes.tolist()))

    def __eq__(self, other) -> bool:
        return isinstance(other, Sequence) and len(other) == len(self) and list(self) == list(other)

    def __repr__(self) -> str:
        return f"Labels({list(self)!r})"

    def tolist(self) -> list:
        return list(self)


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


def _ix(cols: Sequence[int]):
    """A column selection: a slice where the columns are consecutive, else an index array."""
    cols = list(cols)
    if cols and cols == list(range(cols[0], cols[-1] + 1)):
        return slice(cols[0], cols[-1] + 1)
    return np.asarray(cols, dtype=np.intp)


def _replica_bytes(s: Scenario, record_internals: bool) -> int:
    """About what one replica of ``s`` holds while its batch runs (traces, channel records,
    pre-drawn draws), for sizing the batches."""
    specs = vehicle_specs(s)
    V, n1 = len(specs), s.n_steps + 1
    per_vehicle = 5 * 8 + 2 + 2 + (8 * len(INTERNAL_KEYS) if record_internals else 0)
    links = [(a.id, b.id) for a in specs if a.connected for b in specs if b.id != a.id and b.v2x is not None]
    total = V * n1 * per_vehicle + n1 * 16 * sum(v.sensor is not None and bool(v.sensor.gap_noise_std_m or v.sensor.speed_noise_std_mps) for v in specs)
    for a, b in links:
        m = s.link_model(a, b)
        total += n1 * 3  # outcome, schedule
        total += 0 if isinstance(m.latency, LatencyConstant) else 8 * n1
        total += 0 if (isinstance(m.pdr, PdrConstant) and float(m.pdr.value) == 1.0) else 16 * n1
    return total


class _Batch:
    """One layout's replicas, stepped together."""

    def __init__(self, scenarios: list[Scenario], record_internals: bool, lists: bool = True) -> None:
        self.lists = lists
        self.all_specs = [vehicle_specs(s) for s in scenarios]
        keys = {self._key(s, sp) for s, sp in zip(scenarios, self.all_specs)}
        if len(keys) != 1:
            raise BatchError("run_batch: the scenarios of one batch must share their layout")
        self.scenarios = scenarios
        self.record_internals = record_internals
        s0 = scenarios[0]
        self.specs = specs = self.all_specs[0]
        self.R, self.V = len(scenarios), len(specs)
        self.n, self.dt = s0.n_steps, s0.step_s
        self.integration = s0.integration
        self.ids = [v.id for v in specs]
        self.times = np.array([time_at(k, self.dt) for k in range(self.n + 1)])
        col = {v.id: i for i, v in enumerate(specs)}
        self.length = self._per_vehicle(lambda v: v.length_m)
        self.eq_len = bool((self.length == self.length[:, :1]).all())
        self.links = [(a.id, b.id) for a in specs if a.connected
                      for b in specs if b.id != a.id and b.v2x is not None]
        self.tx = np.array([col[a] for a, _ in self.links], dtype=np.intp)
        self.rx = np.array([col[b] for _, b in self.links], dtype=np.intp)
        self.scripted = [i for i, v in enumerate(specs) if v.role == "scripted"]
        self.driven = [i for i, v in enumerate(specs) if v.role != "scripted"]
        self._setup_perception()
        # the driven vehicles of each registered model: (model, their columns, the model's array
        # params over replicas x those vehicles, its bound codes -> BOUND_NAMES codes)
        self.controllers = []
        for model in registry.models():
            cols = [i for i in self.driven if specs[i].controller.model == model.name]
            if cols:
                params = model.arrays(_distinct([[sp[i].controller for i in cols] for sp in self.all_specs]))
                codes = np.array([BOUND_NAMES.index(b) for b in model.bounds], np.int8)
                self.controllers.append((model, cols, params, codes))
        times_next = [t + self.dt for t in self.times.tolist()]
        self.script_speed = {c: _unique_profile_speeds(scenarios, c, times_next) for c in self.scripted}

    @staticmethod
    def _key(s: Scenario, specs) -> tuple:
        return (s.step_s, s.n_steps, s.integration, tuple(
            (v.id, v.role, v.controller.model, v.connected, v.v2x is None, v.sensor is None) for v in specs))

    def _per_vehicle(self, f, cols=None) -> np.ndarray:
        cols = range(self.V) if cols is None else cols
        return np.array([[float(f(sp[c])) for c in cols] for sp in self.all_specs]).reshape(self.R, -1)

    def _setup_perception(self) -> None:
        specs, n, R, V = self.specs, self.n, self.R, self.V
        self.sens = [i for i in self.driven if specs[i].sensor is not None]
        self.noisy_gap = self.noisy_speed = False
        if self.sens:
            self.sens_range = self._per_vehicle(lambda v: v.sensor.range_m, self.sens)
            self.gap_std = self._per_vehicle(lambda v: v.sensor.gap_noise_std_m, self.sens)
            self.speed_std = self._per_vehicle(lambda v: v.sensor.speed_noise_std_mps, self.sens)
            self.noisy_gap, self.noisy_speed = bool(self.gap_std.any()), bool(self.speed_std.any())
            if self.noisy_gap or self.noisy_speed:  # else noise * 0 changes nothing: nothing drawn
                self.noise = np.zeros((n + 1, R, len(self.sens), 2))
                for r, s in enumerate(self.scenarios):
                    for j, c in enumerate(self.sens):
                        if self.gap_std[r, j] or self.speed_std[r, j]:
                            z = _rng(s.seed, "sensor", specs[c].id).standard_normal(2 * (n + 1))
                            self.noise[:, r, j, :] = z.reshape(n + 1, 2)
        self.recv = [i for i in self.driven if specs[i].v2x is not None]
        self.use_v2x = bool(self.recv and self.links)
        if self.use_v2x:
            L = len(self.links)
            per_link = lambda f: np.array([[float(f(sp[b])) for b in self.rx] for sp in self.all_specs])
            self.l_timeout = per_link(lambda v: v.v2x.timeout_s)
            self.l_timeout_eps = self.l_timeout + 1e-9
            self.l_range = per_link(lambda v: v.v2x.range_m)
            extra = np.array([[sp[b].v2x.extrapolation for b in self.rx] for sp in self.all_specs])
            self.l_none, self.l_accel = extra == "none", extra == "constant_accel"
            self.any_none, self.all_none = bool(self.l_none.any()), bool(self.l_none.all())
            self.any_accel = bool(self.l_accel.any())
            self.l_length = np.array([[sp[a].length_m for a in self.tx] for sp in self.all_specs])
            inbound = [[l for l, b in enumerate(self.rx) if b == c] for c in self.recv]
            width = max(1, max(len(x) for x in inbound))
            padded = np.array([x + [-1] * (width - len(x)) for x in inbound], dtype=np.intp)
            rows = np.arange(R)[:, None, None]
            # flat slot index r * L + l of each receiver's inbound links; R * L (an inf) where padded
            self.inbound_flat = np.where(padded[None] >= 0, rows * L + padded[None], R * L)
            self.inbound_w = np.ascontiguousarray(self.inbound_flat.transpose(2, 0, 1))  # (W, R, receivers)
            self.base = np.arange(R)[:, None] * V + self.tx[None, :]
            self.rx_flat = np.arange(R)[:, None] * V + self.rx[None, :]
            self.comp_off = (np.arange(3) * (R * V))[:, None, None]
            need = math.ceil((float(self.l_timeout.max()) + 1e-6) / self.dt) + 3
            depth = 1 << max(0, (min(need, n + 1) - 1).bit_length())
            self.ring_depth = depth
            self.times_ext = np.append(self.times, -math.inf)
        d = self.driven
        self.policy = np.array([[POLICIES.index(sp[c].fusion.policy) for c in d] for sp in self.all_specs])
        self.any_sensor_first, self.any_min = bool((self.policy == 1).any()), bool((self.policy == 2).any())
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
        self.cap = np.array(caps, dtype=float).reshape(R, -1)
        self.free_gap = np.array(frees, dtype=float).reshape(R, -1)

    # ------------------------------------------------------------ phases
    def _v2x(self, t, store, pos, ring):
        """``v2x_estimate`` per receiving column from the newest delivered beacons."""
        R, L = self.R, len(self.links)
        k0 = store.reshape(R, L)
        # times_ext[-1] = -inf: no beacon yet (-1) is infinitely old, never fresh
        age = t - self.times_ext.take(k0)
        fresh = age <= self.l_timeout_eps  # age is never NaN
        idx = (k0 & (self.ring_depth - 1)) * (3 * R * self.V) + self.base
        bp, bs, ba = ring.ravel().take(idx[None] + self.comp_off)
        age0 = age  # max(age, 0.0): a beacon delivered by now was generated by now, age >= 0
        if self.all_none:
            position = bp
        else:
            position = bp + bs * age0
            if self.any_none:
                position = np.where(self.l_none, bp, position)
        speed = bs
        if self.any_accel:
            sp = pymax(0.0, bs + ba * age0)
            position = np.where(self.l_accel, bp + 0.5 * (bs + sp) * age0, position)
            speed = np.where(self.l_accel, sp, bs)
        own = pos.ravel().take(self.rx_flat)
        gap = position - self.l_length - own
        # ~(position <= own): a NaN position or own gives a NaN gap, which fails gap <= range
        ok = fresh & (position > own) & (gap <= self.l_range)
        gv = self.gbuf[:R * L].reshape(R, L)
        gv.fill(math.inf)
        np.copyto(gv, gap, where=ok)
        if len(self.inbound_w) <= 8:  # few senders: a running minimum over them, first kept on ties
            inb = self.inbound_w
            est_gap = self.gbuf.take(inb[0])
            link = inb[0]
            for w in range(1, len(inb)):
                g = self.gbuf.take(inb[w])
                better = g < est_gap
                est_gap = np.where(better, g, est_gap)
                link = np.where(better, inb[w], link)
        else:
            g = self.gbuf.take(self.inbound_flat)
            est_gap = g.min(axis=2)
            j = g.argmin(axis=2)  # the first minimum: ties go to the link listed first
            link = np.take_along_axis(self.inbound_flat, j[:, :, None], axis=2)[:, :, 0]
        est_speed = speed.ravel().take(link, mode="clip")
        return est_gap < math.inf, est_gap, est_speed

    def run(self) -> list[RunResult]:
        started = time.perf_counter()
        R, V, n, dt = self.R, self.V, self.n, self.dt
        n1 = n + 1
        chan = (_Channel(self.scenarios, self.links, n, dt, self.tx, self.rx, self.times)
                if self.links else None)
        pos = self._per_vehicle(lambda v: v.initial_position_m)
        spd = self._per_vehicle(lambda v: v.initial_speed_mps)
        acc = np.zeros((R, V))
        B = min(BLOCK, n1)
        lead_t = np.int16 if V < 32000 else np.int32
        fl = ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps")
        out = {key: np.empty((R, V, n1)) for key in fl}
        buf = {key: np.empty((B, R, V)) for key in fl}
        out["leader"], buf["leader"] = np.empty((R, V, n1), lead_t), np.empty((B, R, V), lead_t)
        out["source"], buf["source"] = np.empty((R, V, n1), np.int8), np.full((B, R, V), SCRIPT, np.int8)
        out["bound"], buf["bound"] = np.empty((R, V, n1), np.int8), np.full((B, R, V), B_SCRIPT, np.int8)
        if self.record_internals:
            for key in INTERNAL_KEYS:
                out["int:" + key] = np.empty((R, V, n1))
                buf["int:" + key] = np.full((B, R, V), math.nan)
        b_pos, b_spd, b_acc, b_gap, b_lspd = (buf[key] for key in fl)
        b_lead, b_src, b_bound = buf["leader"], buf["source"], buf["bound"]
        b_int = {key: buf["int:" + key] for key in INTERNAL_KEYS} if self.record_internals else {}
        d_ix = _ix(self.driven)
        nd = len(self.driven)
        pos_in_d = {c: i for i, c in enumerate(self.driven)}
        sens_ix = _ix(self.sens)
        sens_d = _ix([pos_in_d[c] for c in self.sens])
        recv_d = _ix([pos_in_d[c] for c in self.recv])
        sens_all = self.sens == self.driven
        recv_all = self.recv == self.driven
        ctrl = [(_ix(cols), _ix([pos_in_d[c] for c in cols]), model.step_arrays, params, codes)
                for model, cols, params, codes in self.controllers]
        use_v2x = chan is not None and self.use_v2x
        if use_v2x:
            ring = np.empty((self.ring_depth, 3, R, V))
            self.gbuf = np.full(R * len(self.links) + 1, math.inf)
        apad = np.full((R, V + 1), math.nan)  # a = position - length; column V: no vehicle
        spad = np.full((R, V + 1), math.nan)
        off = (np.arange(R) * (V + 1))[:, None]
        offv2 = (np.arange(R) * V)[:, None]
        rows = np.arange(R)[:, None]
        lead = np.empty((R, V), dtype=np.intp)
        times = self.times.tolist()
        length = self.length
        for k in range(n1):
            t = times[k]
            kb = k % B
            b_pos[kb], b_spd[kb] = pos, spd
            if use_v2x:
                slot = ring[k & (self.ring_depth - 1)]
                slot[0], slot[1], slot[2] = pos, spd, acc
            # the true leader: the next vehicle in the stable order of positions
            order = np.argsort(pos, axis=1, kind="stable")
            if chan is not None:
                ends = np.take(pos, order[:, ::max(1, V - 1)] + offv2)  # NaN sorts last
                chan.send(k, t, pos, ends[:, -1] - ends[:, 0])
                store = chan.deliver(k)
            lead[rows, order[:, :-1]] = order[:, 1:]
            lead[rows[:, 0], order[:, -1]] = V
            b_lead[kb] = lead
            np.subtract(pos, length, out=apad[:, :V])
            spad[:, :V] = spd
            flat = lead + off
            gap = b_gap[kb]
            np.take(apad, flat, out=gap)
            gap -= pos
            lspd = b_lspd[kb]
            np.take(spad, flat, out=lspd)
            nxt = np.empty((R, V))
            for c in self.scripted:
                nxt[:, c] = self.script_speed[c][:, k]
            if nd:
                with np.errstate(invalid="ignore"):
                    if self.sens:
                        if self.eq_len:
                            s_lead, s_gap = sense_arrays(pos, length, order, true_lead=lead, true_gap=gap,
                                                         equal_lengths=True)
                        else:
                            s_lead, s_gap = sense_arrays(pos, length, order)
                        sl = np.ascontiguousarray(s_lead[:, sens_ix])
                        if s_lead is lead:
                            sg, ss = np.ascontiguousarray(gap[:, sens_ix]), np.ascontiguousarray(lspd[:, sens_ix])
                        else:
                            sg = np.ascontiguousarray(s_gap[:, sens_ix])
                            ss = np.take(spad, sl + off)
                        detected = (sl < V) & ~(sg > self.sens_range)
                        if self.noisy_gap:
                            sg = sg + self.gap_std * self.noise[k, :, :, 0]
                        if self.noisy_speed:
                            ss = ss + self.speed_std * self.noise[k, :, :, 1]
                        sensed, rd_gap, rd_spd = ((detected, sg, ss) if sens_all
                                                  else _in_columns((R, nd), sens_d, detected, sg, ss))
                    else:
                        sensed, rd_gap, rd_spd = _nothing((R, nd))
                    if use_v2x:
                        e_ok, e_gap, e_spd = self._v2x(t, store, pos, ring)
                        est_ok, est_gap, est_spd = ((e_ok, e_gap, e_spd) if recv_all
                                                    else _in_columns((R, nd), recv_d, e_ok, e_gap, e_spd))
                    else:
                        est_ok, est_gap, est_spd = _nothing((R, nd))
                    s_fgap, l_speed, has, src = fuse_arrays(
                        sensed, rd_gap, rd_spd, est_ok, est_gap, est_spd, policy=self.policy,
                        assoc_tol_m=self.assoc, cap_m=self.cap, free_gap_m=self.free_gap,
                        any_sensor_first=self.any_sensor_first, any_min=self.any_min)
                b_src[kb][:, d_ix] = src
                for cols, idx, step, p, codes in ctrl:
                    if isinstance(idx, slice) and idx == slice(0, nd):  # every driven vehicle
                        fg, ls, hs = s_fgap, l_speed, has
                    else:
                        fg, ls, hs = s_fgap[:, idx], l_speed[:, idx], has[:, idx]
                    terms = step(np.ascontiguousarray(spd[:, cols]), fg, ls, hs, p, dt)
                    nxt[:, cols] = terms["speed_next_mps"]
                    b_bound[kb][:, cols] = codes[terms["bound"]]
                    for key, bk in b_int.items():
                        if key in terms:
                            bk[kb][:, cols] = terms[key]
            dec = b_acc[kb]
            np.subtract(nxt, spd, out=dec)
            dec /= dt
            if kb == B - 1 or k == n:
                k0 = k - kb
                for key, b in buf.items():
                    out[key][:, :, k0:k + 1] = b[:kb + 1].transpose(1, 2, 0)
            if k < n:
                if self.integration == "ballistic":
                    dx = 0.5 * (spd + nxt) * dt
                elif self.integration == "euler":
                    dx = spd * dt
                else:
                    dx = nxt * dt
                pos, acc, spd = pos + dx, dec.copy(), nxt
        wall = (time.perf_counter() - started) / R
        return self._results(chan, out, wall)

    def _results(self, chan, out, wall) -> list[RunResult]:
        R, L = self.R, len(self.links)
        ids = tuple(self.ids) + (None,)
        fl = ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps")
        times = self.times.tolist()
        results = []
        for r in range(R):
            traces = {}
            for c, vid in enumerate(self.ids):
                series = {key: out[key][r, c] for key in fl}
                labels = {"leader": Labels(out["leader"][r, c], ids),
                          "source": Labels(out["source"][r, c], SOURCE_NAMES),
                          "bound": Labels(out["bound"][r, c], BOUND_NAMES)}
                internals = ({key: out["int:" + key][r, c] for key in INTERNAL_KEYS} if self.record_internals
                             else {key: [] for key in INTERNAL_KEYS})
                if self.lists:
                    series = {key: v.tolist() for key, v in series.items()}
                    labels = {key: v.tolist() for key, v in labels.items()}
                    internals = {key: (v.tolist() if isinstance(v, np.ndarray) else v)
                                 for key, v in internals.items()}
                traces[vid] = VehicleTrace(**series, **labels, internals=internals)
            s = self.scenarios[r]
            links = {(a, b): BatchLink(chan.models[r * L + l], a, b, chan, r * L + l)
                     for l, (a, b) in enumerate(self.links)}
            results.append(RunResult(s, MODE, list(times) if self.lists else times, traces, links, wall_s=wall))
        return results


def run_batch(scenarios: Sequence[Scenario], *, record_internals: bool = True, lists: bool = True,
              max_replicas: int | None = None, memory_bytes: int = MEMORY_BUDGET_BYTES) -> list[RunResult]:
    """Run every scenario, stepping those of one layout together; results in the input order.

    The replicas of one layout go into as few array batches as ``memory_bytes`` (the working set
    of one batch, estimated per replica) and ``max_replicas`` (None: no other bound) allow, of
    equal sizes. ``record_internals=False`` leaves the controller internals out of the traces
    (``compute_metrics`` does not read them); ``lists=False`` keeps the numeric trace series as
    numpy arrays (views into one replica-major array) and ``leader`` / ``source`` / ``bound`` as
    ``Labels`` (read-only sequences of names) instead of lists (same values; ``compute_metrics``
    accepts both, and it saves the conversion).
    """
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(scenarios):
        groups.setdefault(layout_key(s), []).append(i)
    out: list[RunResult | None] = [None] * len(scenarios)
    for idx in groups.values():
        per = _replica_bytes(scenarios[idx[0]], record_internals)
        size = max(1, memory_bytes // max(1, per))
        if max_replicas is not None:
            size = min(size, max_replicas)
        parts = -(-len(idx) // size)
        size = -(-len(idx) // parts)
        for start in range(0, len(idx), size):
            part = idx[start:start + size]
            for i, res in zip(part, _Batch([scenarios[i] for i in part], record_internals, lists).run()):
                out[i] = res
    return out  # type: ignore[return-value]
