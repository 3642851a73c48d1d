"""The channel of many replicas at once, as arrays: the batch engine's links (``testbed.engines.batch``).

``ChannelArrays`` steps every directed link of every replica (``N = replicas x links`` slots) with the
same draws, in the same order, as ``channel.link.Link`` does one link at a time, so a batch run gives
the in-process run's bits: the loss uniforms and latency samples are pre-drawn from the same seeded
streams (``rng_cached``: ``channel.seeding.rng_for`` with the name hashes cached), the drop models
(Bernoulli, Gilbert-Elliott, empirical bursts) are stepped as arrays over links, each reading its own
uniforms through a per-link pointer, and the realised statistics (``BatchLink.stats``) are the
``LinkStats`` of ``Link.stats`` (``summary_exact`` / ``percentile_exact``: the scalar percentiles).

Pure core: numpy, math and the channel models; no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import functools
import math
import mmap
from dataclasses import dataclass

import numpy as np

from channel.link import AOI_KEYS, DUE_EPS_S, LATENCY_KEYS, LinkStats
from channel.models import (
    DropsEmpirical,
    DropsGilbertElliott,
    LatencyConstant,
    LinkModel,
    PdrConstant,
    PdrLogistic,
    PdrTable,
    empirical_burst_start_prob,
    empirical_mean_burst_len,
    ge_transition_probs,
    latency_sequence,
)
from channel.seeding import Purpose, name_words
from vehicles.exact import exp_exact, pymin

OUT_DELIVERED, OUT_RANGE, OUT_OUTAGE, OUT_LOSS = range(4)  # a packet's outcome, per step and slot
OUT_UNSENT = -1  # real time (``ChannelArrays.send_sent``): no packet on the slot


@functools.lru_cache(maxsize=4096)
def _words(name: str) -> tuple[int, ...]:
    return name_words(name)


def rng_cached(seed: int, purpose: str, *names: str) -> np.random.Generator:
    """``channel.seeding.rng_for`` with the name hashes cached (the same generator, faster)."""
    key = _words(purpose)
    for name in names:
        key += _words(name)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy=seed, spawn_key=key)))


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


POPULATE_BYTES = 16 * 2**20  # an array at least this large is mapped with its pages populated


def populated_empty(shape: tuple, dtype=float) -> np.ndarray:
    """An uninitialised array (``np.empty``'s contract). A large one is an anonymous mapping with
    ``MAP_POPULATE`` (Linux): the kernel supplies all its pages in one call instead of a page
    fault at each first write (the batch engine's traces, hundreds of MB: 0.08-1.2 s of faults on
    this VM, 0.15-0.18 s populated; the loss uniforms of 400 lossy paper-perturbation runs, 205
    MB: 0.6-0.7 -> 0.41-0.44 s for the channel's set-up). Elsewhere, or small: ``np.empty``."""
    dtype = np.dtype(dtype)
    size = int(np.prod(shape)) * dtype.itemsize
    populate = getattr(mmap, "MAP_POPULATE", None)
    if size < POPULATE_BYTES or populate is None:
        return np.empty(shape, dtype)
    m = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | populate)
    return np.frombuffer(m, dtype=dtype).reshape(shape)


class ChannelArrays:
    """Every directed link of every replica: ``N = R * L`` slots, slot ``r * L + l``.

    ``scenarios``: one object per replica with ``seed`` and ``link_model(sender, receiver)`` (a
    ``testbed.config.scenario.Scenario``). Recorded per step and slot: the outcome (int8) and the schedule (the send step delivered at
    each step); the latencies and the receiver's newest packet are rebuilt from them, and from the
    pre-drawn latency samples, when the statistics are asked for.
    """

    def __init__(self, scenarios: list, links: list[tuple[str, str]], n: int, dt: float,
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
            self.lat_seq[row] = latency_sequence(models[i].latency, rng_cached(seed, Purpose.LINK_LATENCY, a, b), n + 1)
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
            u = populated_empty((len(slots), per_packet * (n + 1) + 1))
            for row, i in enumerate(slots):
                seed, a, b = names[i]
                rng_cached(seed, Purpose.LINK_LOSS, a, b).random(out=u[row])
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
        delivered = self._drop_losses(reach, distance, out)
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
            idx, _, tdel = self._seq_latency(delivered, t)
            due = _due_steps(k, tdel[idx], self.dt)
            keep = due <= n
            self.schedule[due[keep], seq[idx[keep]]] = k

    def _drop_losses(self, reach: np.ndarray, distance: np.ndarray | None, out: np.ndarray) -> np.ndarray:
        """Step every drop model on the slots that ``reach`` it; the slots delivered (``reach``
        itself when nothing is lost), ``OUT_LOSS`` written into ``out`` for the lost ones."""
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
        return delivered

    def _seq_latency(self, delivered: np.ndarray, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The drawn latencies of the sequence-latency slots (``seq_slots``) delivered, each its
        next pre-drawn sample, and their delivery times ``t + drawn`` (``t``: the generation time,
        a number or one per sequence slot), held back behind the previous delivery where
        ``reorder`` is false: (the delivered rows of ``seq_slots``, drawn, tdel), ``drawn`` and
        ``tdel`` over every row (those not delivered: what they would have been)."""
        dl = delivered[self.seq_slots]
        drawn = self.lat_seq[self.seq_rows, self.lat_ptr]
        self.lat_ptr += dl
        tdel = t + drawn
        held = self.seq_hold & (tdel < self.seq_last)
        tdel = np.where(held, self.seq_last, tdel)
        self.seq_last = np.where(dl & self.seq_hold, tdel, self.seq_last)
        return np.flatnonzero(dl), drawn, tdel

    def send_sent(self, gen_s: np.ndarray, distance_m: np.ndarray, sent: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Real time (testbed/procs/channel.py): one packet on each slot where ``sent``, generated
        at ``gen_s`` (per slot) with the pair ``distance_m`` apart; the other slots are untouched
        (their drop-model and latency pointers do not move), so a slot's draws follow its own
        sequence of sends exactly as ``Link.send`` does. Returns (outcome per slot, int8:
        ``OUT_*``, ``OUT_UNSENT`` where not sent; the drawn latency (NaN where not delivered);
        the delivery time ``tdel``, NaN where not delivered). Records nothing in ``outcome`` /
        ``schedule`` (the batch engine's); use one ``ChannelArrays`` for one or the other."""
        out = np.full(self.N, OUT_UNSENT, dtype=np.int8)
        out[sent] = OUT_DELIVERED
        lost_range = sent & (distance_m > self.range_m)
        out[lost_range] = OUT_RANGE
        reach = sent & ~lost_range
        if self.has_outages:
            g = gen_s[:, None]
            dark = reach & ((self.o_start <= g) & (g < self.o_end)).any(axis=1)
            out[dark] = OUT_OUTAGE
            reach &= ~dark
        delivered = self._drop_losses(reach, distance_m, out)
        drawn = np.where(delivered, self.lat_const, math.nan)
        tdel = gen_s + drawn
        if self.seq_slots.size:
            seq = self.seq_slots
            idx, d, t = self._seq_latency(delivered, gen_s[seq])
            drawn[seq[idx]] = d[idx]
            tdel[seq[idx]] = t[idx]
        return out, drawn, tdel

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
        hist, mean_burst, max_burst = _burst_hists(out)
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
            # held until the previous delivery: a running maximum, where the latency is drawn (with
            # a constant one the delivery times grow with the send times: the maximum is the identity)
            hold = np.flatnonzero(~self.reorder[s0:s1] & (rows >= 0))
            if hold.size:
                tdel[hold] = np.maximum.accumulate(tdel[hold], axis=1)
            applied = tdel - sent_at
            lat = summaries(applied, m, LATENCY_KEYS)
            lat_drawn = summaries(drawn, m, LATENCY_KEYS, constant=rows < 0)
            store = np.maximum.accumulate(self.schedule[:, s0:s1], axis=0).T.astype(np.intp)
            seen = store >= 0
            m_seen = seen.sum(axis=1)
            aoi = np.full((S, n1), math.nan)
            aoi[cols < m_seen[:, None]] = (times[None, :] - times[np.maximum(store, 0)])[seen]
            age = summaries(aoi, m_seen, AOI_KEYS)
            for i in range(S):
                slot = s0 + i
                delivered = counts[0][slot]
                self._stats[slot] = LinkStats(
                    sent=n1, delivered=delivered, lost_range=counts[1][slot], lost_outage=counts[2][slot],
                    lost_loss=counts[3][slot], pdr=delivered / n1 if n1 else None,
                    burst_hist=hist.get(slot, {}), mean_burst_len=mean_burst.get(slot),
                    max_burst_len=max_burst.get(slot, 0),
                    latency_s=lat[i], latency_drawn_s=lat_drawn[i], aoi_s=age[i])


def _burst_hists(outcome: np.ndarray) -> tuple[dict[int, dict[int, int]], dict[int, float], dict[int, int]]:
    """Every slot's burst histogram {length: count} of its lost packets (lengths in increasing
    order), its mean burst length (sum of length x count / bursts: integers, then one division,
    as ``Link.stats``) and its longest burst, vectorised; slots without a burst are absent."""
    n1, N = outcome.shape
    lost = np.ascontiguousarray((outcome != OUT_DELIVERED).T).astype(np.int8)
    pad = np.zeros((N, 1), dtype=np.int8)
    edges = np.diff(np.concatenate([pad, lost, pad], axis=1), axis=1)
    s_slot, s_col = np.nonzero(edges == 1)
    _, e_col = np.nonzero(edges == -1)
    width = n1 + 2
    keys, counts = np.unique(s_slot * width + (e_col - s_col), return_counts=True)
    slots, lengths = np.divmod(keys, width)  # sorted by slot, then by length
    hist: dict[int, dict[int, int]] = {}
    mean: dict[int, float] = {}
    longest: dict[int, int] = {}
    if not keys.size:
        return hist, mean, longest
    starts = np.flatnonzero(np.r_[True, slots[1:] != slots[:-1]])
    ends = np.r_[starts[1:], slots.size]
    bursts = np.add.reduceat(counts, starts).tolist()
    total = np.add.reduceat(lengths * counts, starts).tolist()  # int64: exact
    lengths_l, counts_l = lengths.tolist(), counts.tolist()
    for slot, a, b, nb, tot in zip(slots[starts].tolist(), starts.tolist(), ends.tolist(), bursts, total):
        hist[slot] = dict(zip(lengths_l[a:b], counts_l[a:b]))
        mean[slot] = tot / nb
        longest[slot] = lengths_l[b - 1]
    return hist, mean, longest


def summaries(values: np.ndarray, m: np.ndarray, keys: tuple[str, ...], constant: np.ndarray | None = None) -> list[dict]:
    """``summary_exact`` of each row's first ``m`` values (the rest is padding), vectorised:
    the same sort, the same percentile arithmetic, the same pairwise sum per row (each row's own
    ``sum``, over its own length). ``constant``: rows whose values are all equal (a constant
    drawn latency), used as they are: sorted already."""
    S = len(m)
    some = m > 0
    if not some.any():
        return [dict.fromkeys(keys) for _ in range(S)]
    if constant is not None and constant.any():
        ordered = values.copy()
        varies = np.flatnonzero(~constant)
        if varies.size:
            ordered[varies] = np.sort(values[varies], axis=1)  # NaN padding sorts last
    else:
        ordered = np.sort(values, axis=1)  # NaN padding sorts last
    rows = np.arange(S)
    last = np.maximum(m - 1, 0)
    cols: dict[str, list] = {}
    for k in keys:
        if k == "mean":  # a row's pairwise sum is that of its own length: one sum per row
            cols[k] = [float(row[:length].sum() / length) if length else math.nan
                       for row, length in zip(values, m.tolist())]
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
    empty = dict.fromkeys(keys)
    return [dict(zip(keys, row)) if has else dict(empty)
            for has, row in zip(some.tolist(), zip(*(cols[k] for k in keys)))]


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
    _channel: ChannelArrays
    _slot: int

    def stats(self) -> LinkStats:
        return self._channel.stats(self._slot)
