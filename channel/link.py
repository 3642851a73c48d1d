"""Runtime of one directed V2X link (sender -> receiver): losses, latency, delivery order, stats.

``Link.send`` offers one packet and decides its fate at once; ``Link.pop_due`` hands over the packets
whose delivery time has come. The checks, in order (docs/channel.md has the formulas):

1. range: ``distance_m > model.range_m`` -> lost, reason ``range``;
2. outage: ``start_s <= gen_time_s < end_s`` for a window of ``model.outages_s`` -> lost, ``outage``;
3. drop model (``model.drops`` with ``model.pdr``) -> lost, reason ``loss``;
4. latency: one draw of ``model.latency`` per delivered packet; plus, in the windows of a jam that
   delays (``delays``: ``(start_s, end_s, delay_s)`` by generation time, vehicles/attacks.py), its delay.
   A jam that drops is an outage window (``Scenario.link_model`` adds it to ``outages_s``): like an
   outage, a jammed packet takes no draw and does not step the drop model.

Randomness comes only from two generators, so a link's draws depend only on (seed, sender,
receiver) and on the sequence of ``send`` calls, never on other links or on the process:

* ``rng_for(seed, Purpose.LINK_LOSS, sender, receiver)``: the drop model. It is read as a stream of
  uniform doubles ``u_1, u_2, ...`` (``u_k`` is the k-th value of ``Generator.random``; they are
  fetched in blocks, which yields the same values). Packets lost to range or outage consume
  nothing and do not step the drop model. Per packet that reaches the drop model:
  bernoulli: one ``u``, delivered iff ``u < pdr(d)``;
  gilbert_elliott: two ``u``: first the transition (Good->Bad iff ``u < p``, Bad->Good iff
  ``u < r``), then the loss (lost iff ``u < loss_state``);
  empirical: none while a burst is running or for the packet right after it (forced delivery);
  otherwise one ``u`` (a burst starts iff ``u < q``) and, if a burst starts, one more ``u`` for its
  length (the first table entry whose cumulative probability exceeds ``u``).
* ``rng_for(seed, Purpose.LINK_LATENCY, sender, receiver)``: exactly one latency sample per delivered
  packet, drawn at ``send`` time with ``channel.models.latency_sampler``.
"""

from __future__ import annotations

import heapq
import math
from bisect import bisect_right
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Optional

import numpy as np

from channel.models import (
    DropsBernoulli,
    DropsEmpirical,
    DropsGilbertElliott,
    LinkModel,
    empirical_burst_start_prob,
    empirical_mean_burst_len,
    ge_transition_probs,
    latency_sampler,
    pdr_function,
)
from channel.due import DUE_EPS_S  # ``pop_due(now_s)`` hands over packets due by ``now_s + DUE_EPS_S``
from channel.seeding import Purpose, rng_for

__all__ = ["DUE_EPS_S", "Link", "LinkStats"]


_BLOCK = 256


class _Uniforms:
    """The uniform doubles of one generator, in order, fetched ``_BLOCK`` at a time.

    ``Generator.random(n)`` yields the same values as ``n`` calls of ``Generator.random()``, so the
    k-th value read here is the k-th double of the generator whatever the block size.
    """

    __slots__ = ("_rng", "_buf", "_i")

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        i = self._i
        buf = self._buf
        if i >= len(buf):
            buf = self._buf = self._rng.random(_BLOCK).tolist()
            i = 0
        self._i = i + 1
        return buf[i]


class _BernoulliDrops:
    __slots__ = ("_u", "_pdr")

    def __init__(self, u: _Uniforms, pdr) -> None:
        self._u = u
        self._pdr = pdr

    def lost(self, distance_m: float) -> bool:
        return not self._u.next() < self._pdr(distance_m)


class _GilbertElliottDrops:
    __slots__ = ("_u", "_pdr", "_model", "_p", "_r", "_loss_good", "_loss_bad", "_bad")

    def __init__(self, u: _Uniforms, pdr, model: DropsGilbertElliott, constant_pdr: bool) -> None:
        self._u = u
        self._pdr = pdr
        self._model = model
        self._loss_good = float(model.loss_good)
        self._loss_bad = float(model.loss_bad)
        self._bad = False  # the chain starts in Good
        if model.explicit or constant_pdr:
            p, r = ge_transition_probs(model, pdr(0.0))
            self._p: Optional[float] = min(p, 1.0)
            self._r = r
        else:
            self._p = None  # depends on pdr(d): computed per packet
            self._r = 1.0 / float(model.mean_burst_len)

    def lost(self, distance_m: float) -> bool:
        u = self._u
        if self._bad:
            if u.next() < self._r:
                self._bad = False
        else:
            p = self._p
            if p is None:
                pdr = self._pdr(distance_m)
                p = 1.0 if pdr <= 0.0 else min(1.0, self._r * (1.0 - pdr) / pdr)
            if u.next() < p:
                self._bad = True
        return u.next() < (self._loss_bad if self._bad else self._loss_good)


class _EmpiricalDrops:
    __slots__ = ("_u", "_pdr", "_lengths", "_cum", "_mean", "_q", "_remaining", "_after_burst")

    def __init__(self, u: _Uniforms, pdr, model: DropsEmpirical, constant_pdr: bool) -> None:
        self._u = u
        self._pdr = pdr
        self._lengths = tuple(int(x) for x in model.burst_len)
        cum = np.cumsum(np.asarray(model.prob, dtype=float)).tolist()
        cum[-1] = math.inf  # a draw u in [0, 1) always finds an entry, whatever the rounding
        self._cum = tuple(cum)
        self._mean = empirical_mean_burst_len(model)
        self._q: Optional[float] = (
            min(1.0, empirical_burst_start_prob(model, pdr(0.0))) if constant_pdr else None
        )
        self._remaining = 0  # packets still to drop in the running burst
        self._after_burst = False  # the next packet is the forced delivery after a burst

    def lost(self, distance_m: float) -> bool:
        if self._remaining > 0:
            self._remaining -= 1
            if self._remaining == 0:
                self._after_burst = True
            return True
        if self._after_burst:
            self._after_burst = False
            return False
        q = self._q
        if q is None:
            pdr = self._pdr(distance_m)
            q = 1.0 if pdr <= 0.0 else min(1.0, (1.0 - pdr) / (self._mean * pdr))
        u = self._u
        if not u.next() < q:
            return False
        length = self._lengths[bisect_right(self._cum, u.next())]
        self._remaining = length - 1
        if self._remaining == 0:
            self._after_burst = True
        return True


def _summary(values: list[float], keys: tuple[str, ...]) -> dict[str, Optional[float]]:
    if not values:
        return {k: None for k in keys}
    arr = np.asarray(values, dtype=float)
    out: dict[str, Optional[float]] = {}
    for k in keys:
        if k == "mean":
            out[k] = float(arr.mean())
        elif k == "max":
            out[k] = float(arr.max())
        else:  # "p50", "p99": numpy's default (linear interpolation) percentile
            out[k] = float(np.percentile(arr, float(k[1:])))
    return out


LATENCY_KEYS = ("mean", "p50", "p99", "max")
AOI_KEYS = ("mean", "p99", "max")


@dataclass(frozen=True)
class LinkStats:
    """Counters and summaries of one link, as of the ``Link.stats()`` call.

    * ``sent``: packets offered; ``delivered``: packets that passed every check (counted at
      ``send`` time, whether or not they have been popped yet); ``lost_range`` / ``lost_outage`` /
      ``lost_loss``: losses by reason; ``pdr = delivered / sent`` (None if nothing was sent).
    * ``burst_hist``: {length: count} of the maximal runs of consecutive non-delivered packets in
      send order, whatever the reason; a run still open at the end counts. ``mean_burst_len`` is
      None and ``max_burst_len`` 0 when there was no loss.
    * ``latency_s``: {mean, p50, p99, max} of the applied latency (delivery time - generation
      time, including any hold-back for in-order delivery) of every delivered packet;
      ``latency_drawn_s`` the same for the drawn latency. Values are None when nothing was
      delivered. Percentiles are numpy's default (linear interpolation).
    * ``aoi_s``: {mean, p99, max} of the age of information ``now_s - (generation time of the
      newest packet popped so far)`` sampled at each ``pop_due(now_s)`` call once at least one
      packet has been popped (the packets popped by that call count).
    * ``latency_error_p99_s``: None here; the real-time runner fills it in (p99 of |applied - due
      latency| as the receiver measured it).
    * ``late_deliveries``: None here; the real-time runner fills it in (beacons of this link that
      reached the receiver after their due time).
    """

    sent: int
    delivered: int
    lost_range: int
    lost_outage: int
    lost_loss: int
    pdr: Optional[float]
    burst_hist: dict[int, int]
    mean_burst_len: Optional[float]
    max_burst_len: int
    latency_s: dict[str, Optional[float]]
    latency_drawn_s: dict[str, Optional[float]]
    aoi_s: dict[str, Optional[float]]
    latency_error_p99_s: Optional[float] = field(default=None)
    late_deliveries: Optional[int] = field(default=None)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of plain Python numbers (``burst_hist`` keys as strings); ``late_deliveries``
        only when it is known (a real-time run)."""

        def f(x):
            return None if x is None else float(x)

        out = {
            "sent": int(self.sent),
            "delivered": int(self.delivered),
            "pdr": f(self.pdr),
            "mean_burst_len": f(self.mean_burst_len),
            "max_burst_len": int(self.max_burst_len),
            "burst_hist": {str(int(k)): int(v) for k, v in sorted(self.burst_hist.items())},
            "lost": {
                "range": int(self.lost_range),
                "outage": int(self.lost_outage),
                "loss": int(self.lost_loss),
            },
            "latency_s": {k: f(self.latency_s[k]) for k in LATENCY_KEYS},
            "aoi_s": {k: f(self.aoi_s[k]) for k in AOI_KEYS},
            "latency_error_p99_s": f(self.latency_error_p99_s),
        }
        if self.late_deliveries is not None:  # a real-time run's: the other runners' metrics stay as they were
            out["late_deliveries"] = int(self.late_deliveries)
        return out


class Link:
    """One directed link ``sender -> receiver`` running ``model`` with draws fixed by ``seed``."""

    def __init__(self, model: LinkModel, *, seed: int, sender: str, receiver: str,
                 delays: tuple[tuple[float, float, float], ...] = ()) -> None:
        if not isinstance(model, LinkModel):
            raise TypeError(f"model must be a channel.models.LinkModel, got {type(model).__name__}")
        self.model = model
        self.sender = sender
        self.receiver = receiver
        self._range_m = float(model.range_m)
        self._outages = tuple((float(a), float(b)) for a, b in model.outages_s)
        self._reorder = bool(model.reorder)
        # jams that delay (vehicles/attacks.py): (start_s, end_s, delay_s) by generation time
        self._delays = tuple((float(a), float(b), float(d)) for a, b, d in delays)
        pdr = pdr_function(model.pdr)
        constant_pdr = model.pdr.kind == "constant"
        uniforms = _Uniforms(rng_for(seed, Purpose.LINK_LOSS, sender, receiver))
        drops = model.drops
        if isinstance(drops, DropsBernoulli):
            self._drops = _BernoulliDrops(uniforms, pdr)
        elif isinstance(drops, DropsGilbertElliott):
            self._drops = _GilbertElliottDrops(uniforms, pdr, drops, constant_pdr)
        elif isinstance(drops, DropsEmpirical):
            self._drops = _EmpiricalDrops(uniforms, pdr, drops, constant_pdr)
        else:  # pragma: no cover - LinkModel validation forbids this
            raise TypeError(f"unknown drop model {drops!r}")
        self._lat_rng = rng_for(seed, Purpose.LINK_LATENCY, sender, receiver)
        self._draw_latency = latency_sampler(model.latency)

        # (delivery time, send sequence number, payload, generation time)
        self._pending: list[tuple[float, int, Any, float]] = []
        self.last_drawn_latency_s: Optional[float] = None  # the drawn latency of the last delivered packet
        self._seq = 0
        self._last_delivery_s = -math.inf
        self._newest_popped_gen_s: Optional[float] = None

        self._sent = 0
        self._delivered = 0
        self._lost_range = 0
        self._lost_outage = 0
        self._lost_loss = 0
        self._run = 0  # length of the current run of non-delivered packets
        self._burst_hist: dict[int, int] = {}
        self._latency_applied: list[float] = []
        self._latency_drawn: list[float] = []
        self._aoi: list[float] = []

    def __repr__(self) -> str:
        return f"Link({self.sender!r} -> {self.receiver!r}, pending={len(self._pending)})"

    def send(self, payload: Any, *, gen_time_s: float, distance_m: float) -> Optional[float]:
        """Offer one packet generated at ``gen_time_s`` (s) with the pair ``distance_m`` (m) apart.

        Returns its delivery time (s), or None if it is lost. Checks in order: range
        (``distance_m > range_m``: reason ``range``), outage window (``outage``), drop model
        (``loss``), then one latency draw. With ``reorder=False`` the delivery time is
        ``max(gen_time_s + latency, previous delivered packet's delivery time)``, so a later packet
        is never delivered before an earlier one; with ``reorder=True`` it is
        ``gen_time_s + latency``. Range and outage losses do not step the drop model.
        """
        self._sent += 1
        if distance_m > self._range_m:
            self._lost_range += 1
            self._run += 1
            return None
        for start, end in self._outages:
            if start <= gen_time_s < end:
                self._lost_outage += 1
                self._run += 1
                return None
        if self._drops.lost(distance_m):
            self._lost_loss += 1
            self._run += 1
            return None

        drawn = self._draw_latency(self._lat_rng)
        self.last_drawn_latency_s = drawn
        t = gen_time_s + drawn
        for start, end, delay in self._delays:  # a jam's delay: after the draws, before the hold-back
            if start <= gen_time_s < end:
                t += delay
        if not self._reorder:
            if t < self._last_delivery_s:
                t = self._last_delivery_s
            self._last_delivery_s = t
        self._delivered += 1
        if self._run:
            hist = self._burst_hist
            hist[self._run] = hist.get(self._run, 0) + 1
            self._run = 0
        self._latency_drawn.append(drawn)
        self._latency_applied.append(t - gen_time_s)
        heapq.heappush(self._pending, (t, self._seq, payload, gen_time_s))
        self._seq += 1
        return t

    def pop_due(self, now_s: float) -> list:
        """Payloads with delivery time ``<= now_s + 1e-9``, in delivery order (ties: send order).

        Also samples the age of information at ``now_s`` once any packet has been popped.
        """
        pending = self._pending
        out = []
        if pending:
            limit = now_s + DUE_EPS_S
            newest = self._newest_popped_gen_s
            while pending and pending[0][0] <= limit:
                _, _, payload, gen = heapq.heappop(pending)
                out.append(payload)
                if newest is None or gen > newest:
                    newest = gen
            self._newest_popped_gen_s = newest
        if self._newest_popped_gen_s is not None:
            self._aoi.append(now_s - self._newest_popped_gen_s)
        return out

    def next_due_s(self) -> Optional[float]:
        """Delivery time (s) of the next pending packet, or None if none is pending."""
        return self._pending[0][0] if self._pending else None

    @property
    def pending(self) -> int:
        """Number of delivered packets not yet popped."""
        return len(self._pending)

    def counts(self) -> dict[str, Any]:
        """The counters of ``stats()`` without its summaries: O(1), for frequent progress reports."""
        return {
            "sent": self._sent, "delivered": self._delivered, "lost_range": self._lost_range,
            "lost_outage": self._lost_outage, "lost_loss": self._lost_loss,
            "pdr": (self._delivered / self._sent) if self._sent else None,
        }

    def stats(self) -> LinkStats:
        """A snapshot of the counters and summaries (see ``LinkStats``)."""
        hist = dict(self._burst_hist)
        if self._run:
            hist[self._run] = hist.get(self._run, 0) + 1
        n_bursts = sum(hist.values())
        mean_burst = sum(k * v for k, v in hist.items()) / n_bursts if n_bursts else None
        return LinkStats(
            sent=self._sent,
            delivered=self._delivered,
            lost_range=self._lost_range,
            lost_outage=self._lost_outage,
            lost_loss=self._lost_loss,
            pdr=self._delivered / self._sent if self._sent else None,
            burst_hist=dict(sorted(hist.items())),
            mean_burst_len=mean_burst,
            max_burst_len=max(hist) if hist else 0,
            latency_s=_summary(self._latency_applied, LATENCY_KEYS),
            latency_drawn_s=_summary(self._latency_drawn, LATENCY_KEYS),
            aoi_s=_summary(self._aoi, AOI_KEYS),
        )


def link_stats_to_wire(st: LinkStats) -> dict[str, Any]:
    """A ``LinkStats`` in its wire form (the final ``channel/stats`` of the channel process and of a
    recording): its fields as a dict, ``burst_hist`` as ``[[length, count], ...]`` by length; the
    inverse of ``link_stats_from_wire``."""
    d = asdict(st)
    d["burst_hist"] = [[int(k), int(v)] for k, v in sorted(d["burst_hist"].items())]
    return d


def link_stats_from_wire(d: dict[str, Any]) -> LinkStats:
    """A ``LinkStats`` from its wire form (the multi-process runners' ``channel/stats``: ``burst_hist``
    as ``[[length, count], ...]``). The periodic messages carry only ``Link.counts()``; their
    summaries are then unknown (None / empty)."""
    st = dict(d)
    st["burst_hist"] = {int(k): int(v) for k, v in st.get("burst_hist", [])}
    none = {"mean": None, "p50": None, "p99": None, "max": None}
    st.setdefault("mean_burst_len", None)
    st.setdefault("max_burst_len", 0)
    st.setdefault("latency_s", dict(none))
    st.setdefault("latency_drawn_s", dict(none))
    st.setdefault("aoi_s", {"mean": None, "p99": None, "max": None})
    return LinkStats(**st)


class FinishedLink:
    """A link known only by its stats (a finished multi-process run, a recording): ``stats()`` as ``Link``."""

    __slots__ = ("sender", "receiver", "final_stats")

    def __init__(self, sender: str, receiver: str, final_stats: LinkStats) -> None:
        self.sender, self.receiver, self.final_stats = sender, receiver, final_stats

    def stats(self) -> LinkStats:
        return self.final_stats


def finished_links(items: list[dict[str, Any]],
                   latency_errors: dict[tuple[str, str], list[float]],
                   late_deliveries: Optional[dict[tuple[str, str], int]] = None) -> dict[tuple[str, str], FinishedLink]:
    """The links of a finished multi-process run from the channel's stats ``items`` (wire form), with
    ``latency_error_p99_s`` filled in (p99 of |applied - due latency|) where the receiver measured
    errors and ``late_deliveries`` where it counted them (both keyed by (sender, receiver))."""
    links = {}
    late_deliveries = late_deliveries or {}
    for item in items:
        st = link_stats_from_wire(item["stats"])
        key = (item["sender"], item["receiver"])
        if latency_errors.get(key):
            st = replace(st, latency_error_p99_s=float(np.percentile(np.abs(latency_errors[key]), 99)))
        if late_deliveries.get(key) is not None:
            st = replace(st, late_deliveries=int(late_deliveries[key]))
        links[key] = FinishedLink(key[0], key[1], st)
    return links
