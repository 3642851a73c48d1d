"""channel.link.Link: range, outages, determinism contract, draw order, stats() and to_json()."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from channel.link import Link, LinkStats, link_stats_from_wire, link_stats_to_wire
from channel.models import (
    DropsBernoulli,
    DropsEmpirical,
    DropsGilbertElliott,
    LatencyConstant,
    LatencyLognormal,
    LatencyNormal,
    LatencyUniform,
    LinkModel,
    PdrConstant,
    PdrLogistic,
    lognormal_mu_sigma,
)
from channel.seeding import Purpose, rng_for

REPO = Path(__file__).resolve().parents[3]

RICH = LinkModel(
    range_m=400.0,
    pdr=PdrLogistic(d50_m=250.0, slope_per_m=0.03),
    drops=DropsGilbertElliott(mean_burst_len=2.5),
    latency=LatencyLognormal(mean_s=0.05, std_s=0.03),
    outages_s=((30.0, 31.5),),
)


def trace(model: LinkModel, seed: int, sender: str, receiver: str, n: int = 2000):
    """Delivery times (None = lost) of n beacons at 10 Hz with a distance sweeping 0..450 m."""
    link = Link(model, seed=seed, sender=sender, receiver=receiver)
    return [
        link.send(i, gen_time_s=i / 10, distance_m=(i * 0.37) % 450.0) for i in range(n)
    ]


# ---------------------------------------------------------------------------- range / outage


def test_range_beyond_range_m_nothing_delivered():
    link = Link(LinkModel(range_m=150.0), seed=1, sender="a", receiver="b")
    for i in range(500):
        assert link.send(i, gen_time_s=i / 10, distance_m=150.0 + 1e-6 + i) is None
    assert link.send("edge", gen_time_s=50.0, distance_m=150.0) is not None  # at range: in range
    s = link.stats()
    assert (s.sent, s.delivered, s.lost_range, s.lost_outage, s.lost_loss) == (501, 1, 500, 0, 0)
    assert link.pop_due(100.0) == ["edge"]


def test_outage_windows_drop_everything_inside_nothing_outside():
    model = LinkModel(outages_s=((2.0, 3.0), (5.0, 5.5)))
    link = Link(model, seed=1, sender="a", receiver="b")
    results = {i: link.send(i, gen_time_s=i / 10, distance_m=10.0) for i in range(100)}
    inside = {i for i in range(100) if 2.0 <= i / 10 < 3.0 or 5.0 <= i / 10 < 5.5}
    assert len(inside) == 15  # [2, 3) has 10 beacons, [5, 5.5) has 5; end is exclusive
    assert {i for i, t in results.items() if t is None} == inside
    s = link.stats()
    assert (s.lost_outage, s.lost_range, s.lost_loss, s.delivered) == (15, 0, 0, 85)
    assert s.burst_hist == {10: 1, 5: 1}


def test_range_checked_before_outage():
    link = Link(LinkModel(range_m=100.0, outages_s=((0.0, 10.0),)), seed=1, sender="a", receiver="b")
    link.send(0, gen_time_s=1.0, distance_m=200.0)
    link.send(1, gen_time_s=1.0, distance_m=50.0)
    s = link.stats()
    assert (s.lost_range, s.lost_outage) == (1, 1)


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_names_identical():
    a = trace(RICH, 42, "cav1", "cav2")
    b = trace(RICH, 42, "cav1", "cav2")
    assert a == b
    lost = sum(t is None for t in a)
    assert 0 < lost < len(a)  # the trace exercises both outcomes


def test_purposes_are_the_strings_every_stream_was_seeded_with():
    # the strings are hashed into the seeds: any other spelling changes every draw (fingerprints)
    assert [str(p) for p in Purpose] == ["link-loss", "link-latency", "sensor", "sensor-takeover", "attack"]
    for p in Purpose:
        assert np.array_equal(rng_for(7, p, "a", "b").random(4), rng_for(7, p.value, "a", "b").random(4))
    first = rng_for(7, Purpose.LINK_LOSS, "a", "b").random()
    assert first != rng_for(7, Purpose.LINK_LATENCY, "a", "b").random()


def test_different_seed_or_names_give_different_draws():
    base = trace(RICH, 42, "cav1", "cav2")
    for other in (
        trace(RICH, 43, "cav1", "cav2"),
        trace(RICH, 42, "cav2", "cav1"),  # the reverse direction is another link
        trace(RICH, 42, "cav1", "cav3"),
    ):
        assert other != base
        assert [t is None for t in other] != [t is None for t in base]


def test_different_links_are_uncorrelated():
    n = 50_000
    model = LinkModel(pdr=PdrConstant(value=0.5), latency=LatencyUniform(low_s=0.0, high_s=1.0),
                      reorder=True)
    lost, lat = {}, {}
    for pair in (("cav1", "cav2"), ("cav2", "cav1"), ("cav1", "cav3")):
        link = Link(model, seed=5, sender=pair[0], receiver=pair[1])
        res = [link.send(i, gen_time_s=0.0, distance_m=1.0) for i in range(n)]
        lost[pair] = np.array([t is None for t in res], dtype=float)
        lat[pair] = np.array([t for t in res if t is not None])
    pairs = list(lost)
    for i in range(len(pairs)):
        for j in range(i + 1, len(pairs)):
            a, b = pairs[i], pairs[j]
            # independent streams: the sample correlation has standard error 1/sqrt(n)
            assert abs(np.corrcoef(lost[a], lost[b])[0, 1]) < 5 / math.sqrt(n)
            m = min(lat[a].size, lat[b].size)
            assert abs(np.corrcoef(lat[a][:m], lat[b][:m])[0, 1]) < 5 / math.sqrt(m)


def test_other_links_do_not_change_a_links_draws():
    alone = trace(RICH, 7, "cav2", "cav3")
    # a bigger platoon: links built before and after, sends interleaved with the link's own
    names = [f"cav{i}" for i in range(1, 7)]
    before = [Link(RICH, seed=7, sender=s, receiver=r) for s in names for r in names if s != r]
    link = Link(RICH, seed=7, sender="cav2", receiver="cav3")
    after = [Link(RICH, seed=7, sender="rsu", receiver=r) for r in names]
    got = []
    for i in range(2000):
        for other in before[:10] + after:
            other.send(i, gen_time_s=i / 10, distance_m=100.0)
        got.append(link.send(i, gen_time_s=i / 10, distance_m=(i * 0.37) % 450.0))
    assert got == alone


def _digest(results) -> str:
    return hashlib.sha256(repr(results).encode()).hexdigest()


_CHILD = """
import hashlib, sys
sys.path.insert(0, {repo!r})
from channel.link import Link
from channel.models import *
model = LinkModel(range_m=400.0, pdr=PdrLogistic(d50_m=250.0, slope_per_m=0.03),
                  drops=DropsGilbertElliott(mean_burst_len=2.5),
                  latency=LatencyLognormal(mean_s=0.05, std_s=0.03), outages_s=((30.0, 31.5),))
link = Link(model, seed=42, sender="cav1", receiver="cav2")
res = [link.send(i, gen_time_s=i / 10, distance_m=(i * 0.37) % 450.0) for i in range(2000)]
print(hashlib.sha256(repr(res).encode()).hexdigest())
"""


def test_same_draws_in_another_process():
    expected = _digest(trace(RICH, 42, "cav1", "cav2"))
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run(
        [sys.executable, "-c", _CHILD.format(repo=str(REPO))],
        env=env, capture_output=True, text=True, timeout=60, check=True,
    )
    assert out.stdout.strip() == expected


# -------------------------------------------------------------------- documented draw order


def test_bernoulli_draw_order_and_skipped_packets():
    """One uniform per packet reaching the drop model; range/outage packets consume nothing."""
    pdr, n = 0.6, 3000
    model = LinkModel(range_m=100.0, pdr=PdrConstant(value=pdr), outages_s=((50.0, 60.0),),
                      latency=LatencyConstant(value_s=0.0))
    link = Link(model, seed=9, sender="x", receiver="y")
    u = iter(rng_for(9, Purpose.LINK_LOSS, "x", "y").random(n))
    for i in range(n):
        gen, dist = i / 10, (250.0 if i % 7 == 3 else 20.0)
        got = link.send(i, gen_time_s=gen, distance_m=dist)
        if dist > 100.0 or 50.0 <= gen < 60.0:
            assert got is None  # skipped: no draw
        else:
            assert (got is not None) == (next(u) < pdr)


def test_gilbert_elliott_draw_order():
    """Per packet: one uniform for the transition, then one for the loss in the new state."""
    p, r, lg, lb, n = 0.2, 0.4, 0.1, 0.8, 5000
    model = LinkModel(drops=DropsGilbertElliott(p_good_to_bad=p, p_bad_to_good=r,
                                                loss_good=lg, loss_bad=lb))
    link = Link(model, seed=3, sender="x", receiver="y")
    u = iter(rng_for(3, Purpose.LINK_LOSS, "x", "y").random(2 * n))
    bad = False
    for i in range(n):
        t = next(u)
        bad = (t >= r) if bad else (t < p)
        expected_lost = next(u) < (lb if bad else lg)
        assert (link.send(i, gen_time_s=i / 10, distance_m=1.0) is None) == expected_lost


def test_empirical_burst_draw_order():
    """No draw inside a burst or for the forced delivery after it; else u for start, u for length."""
    lengths, probs, pdr, n = (1, 3), (0.6, 0.4), 0.75, 5000
    model = LinkModel(pdr=PdrConstant(value=pdr),
                      drops=DropsEmpirical(burst_len=lengths, prob=probs))
    link = Link(model, seed=4, sender="x", receiver="y")
    u = iter(rng_for(4, Purpose.LINK_LOSS, "x", "y").random(3 * n))
    q = (1 - pdr) / ((1 * 0.6 + 3 * 0.4) * pdr)
    remaining, forced = 0, False
    for i in range(n):
        if remaining:
            remaining -= 1
            forced = remaining == 0
            lost = True
        elif forced:
            forced, lost = False, False
        elif next(u) < q:
            length = 1 if next(u) < 0.6 else 3
            remaining = length - 1
            forced = remaining == 0
            lost = True
        else:
            lost = False
        assert (link.send(i, gen_time_s=i / 10, distance_m=1.0) is None) == lost


def test_latency_draw_order_one_per_delivered_packet():
    model = LinkModel(pdr=PdrConstant(value=0.5), latency=LatencyLognormal(mean_s=0.1, std_s=0.05),
                      reorder=True, range_m=100.0)
    link = Link(model, seed=8, sender="x", receiver="y")
    got = [link.send(i, gen_time_s=0.0, distance_m=20.0 if i % 5 else 500.0) for i in range(4000)]
    delivered = np.array([t for t in got if t is not None])
    mu, sigma = lognormal_mu_sigma(model.latency)
    expected = rng_for(8, Purpose.LINK_LATENCY, "x", "y").lognormal(mu, sigma, delivered.size)
    assert np.array_equal(delivered, expected)


def test_truncated_normal_draw_order_redraws_negatives():
    model = LinkModel(latency=LatencyNormal(mean_s=0.01, std_s=0.02), reorder=True)
    link = Link(model, seed=2, sender="x", receiver="y")
    got = [link.send(i, gen_time_s=0.0, distance_m=1.0) for i in range(500)]
    rng = rng_for(2, Purpose.LINK_LATENCY, "x", "y")
    expected = []
    while len(expected) < 500:
        x = rng.normal(0.01, 0.02)
        if x >= 0:
            expected.append(x)
    assert got == expected


# ---------------------------------------------------------------------------------- stats


def test_stats_hand_checked_example():
    # pdr 1, latency 0.1 s, outage [0.25, 0.45), range 100 m; 10 beacons at 10 Hz
    link = Link(LinkModel(range_m=100.0, outages_s=((0.25, 0.45),)), seed=0,
                sender="a", receiver="b")
    far = {6, 8, 9}
    fates = [link.send(i, gen_time_s=i / 10, distance_m=500.0 if i in far else 10.0)
             for i in range(10)]
    # delivered: 0 1 2 5 7; outage: 3 4; range: 6 8 9 (8, 9 an open run at the end)
    assert [t is not None for t in fates] == [1, 1, 1, 0, 0, 1, 0, 1, 0, 0]
    assert link.next_due_s() == pytest.approx(0.1)
    assert link.pop_due(0.05) == []  # nothing delivered yet: no AoI sample
    assert link.pop_due(0.35) == [0, 1, 2]  # newest gen 0.2 -> AoI 0.15
    assert link.pop_due(0.65) == [5]  # newest gen 0.5 -> AoI 0.15
    assert link.pop_due(1.0) == [7]  # newest gen 0.7 -> AoI 0.3
    assert link.pop_due(1.5) == []  # newest gen 0.7 -> AoI 0.8
    assert link.next_due_s() is None

    s = link.stats()
    assert isinstance(s, LinkStats)
    assert (s.sent, s.delivered, s.lost_range, s.lost_outage, s.lost_loss) == (10, 5, 3, 2, 0)
    assert s.pdr == 0.5
    assert s.burst_hist == {1: 1, 2: 2}  # runs [3, 4], [6], [8, 9]
    assert s.mean_burst_len == pytest.approx(5 / 3)
    assert s.max_burst_len == 2
    assert s.latency_s == pytest.approx({"mean": 0.1, "p50": 0.1, "p99": 0.1, "max": 0.1})
    # AoI samples [0.15, 0.15, 0.3, 0.8]: p99 = 0.3 + 0.97 * (0.8 - 0.3) (linear interpolation)
    assert s.aoi_s == pytest.approx({"mean": 0.35, "p99": 0.785, "max": 0.8})
    assert s.latency_error_p99_s is None

    j = s.to_json()
    assert set(j) == {"sent", "delivered", "pdr", "mean_burst_len", "max_burst_len", "burst_hist",
                      "lost", "latency_s", "aoi_s", "latency_error_p99_s"}
    assert j["burst_hist"] == {"1": 1, "2": 2}
    assert j["lost"] == {"range": 3, "outage": 2, "loss": 0}
    assert set(j["latency_s"]) == {"mean", "p50", "p99", "max"}
    assert set(j["aoi_s"]) == {"mean", "p99", "max"}
    assert j["latency_error_p99_s"] is None
    assert replace(s, late_deliveries=2).to_json() == {**j, "late_deliveries": 2}  # only when known (real time)
    assert json.loads(json.dumps(j)) == j

    def plain(x):
        if isinstance(x, dict):
            return all(type(k) is str and plain(v) for k, v in x.items())
        return x is None or type(x) in (int, float)

    assert plain(j)


def test_stats_wire_form_round_trips():
    # the hand-checked link above: runs [3, 4], [6], [8, 9] -> burst_hist [[1, 1], [2, 2]] on the wire
    link = Link(LinkModel(range_m=100.0, outages_s=((0.25, 0.45),)), seed=0, sender="a", receiver="b")
    for i in range(10):
        link.send(i, gen_time_s=i / 10, distance_m=500.0 if i in {6, 8, 9} else 10.0)
    link.pop_due(1.5)
    st = link.stats()
    wire = link_stats_to_wire(st)
    assert wire["burst_hist"] == [[1, 1], [2, 2]]
    assert (wire["sent"], wire["delivered"], wire["lost_range"], wire["lost_outage"]) == (10, 5, 3, 2)
    assert json.loads(json.dumps(wire)) == wire
    assert link_stats_from_wire(wire) == st


def test_stats_hold_back_and_empty_link():
    empty = Link(LinkModel(), seed=0, sender="a", receiver="b").stats()
    assert empty.sent == 0 and empty.pdr is None
    assert empty.mean_burst_len is None and empty.max_burst_len == 0 and empty.burst_hist == {}
    assert empty.latency_s == {"mean": None, "p50": None, "p99": None, "max": None}
    assert empty.aoi_s == {"mean": None, "p99": None, "max": None}
    j = empty.to_json()
    assert j["pdr"] is None and j["latency_s"]["p99"] is None and j["aoi_s"]["max"] is None

    # drawn vs applied latency: the second packet is held back behind the first
    link = Link(LinkModel(latency=LatencyUniform(low_s=0.0, high_s=1.0)), seed=0,
                sender="a", receiver="b")
    t0 = link.send(0, gen_time_s=0.0, distance_m=1.0)
    t1 = link.send(1, gen_time_s=t0 - 1e-3, distance_m=1.0)  # generated just before t0
    assert t1 >= t0
    s = link.stats()
    assert s.latency_s["max"] >= s.latency_drawn_s["max"]
    # a loss-only run open at the end counts
    lossy = Link(LinkModel(pdr=PdrConstant(value=0.0)), seed=0, sender="a", receiver="b")
    for i in range(4):
        lossy.send(i, gen_time_s=i, distance_m=1.0)
    assert lossy.stats().burst_hist == {4: 1} and lossy.stats().lost_loss == 4


def test_aoi_with_reordering_uses_newest_generation():
    link = Link(LinkModel(latency=LatencyUniform(low_s=0.0, high_s=0.0), reorder=True),
                seed=0, sender="a", receiver="b")
    link.send("new", gen_time_s=1.0, distance_m=1.0)
    link.send("old", gen_time_s=0.5, distance_m=1.0)
    assert link.pop_due(1.0) == ["old", "new"]  # delivery order
    assert link.pop_due(2.0) == []
    assert link.stats().aoi_s == pytest.approx({"mean": 0.5, "p99": 0.99, "max": 1.0})


def test_aoi_matches_independent_computation_under_reordering():
    model = LinkModel(pdr=PdrConstant(value=0.7), latency=LatencyUniform(low_s=0.0, high_s=0.6),
                      reorder=True)
    link = Link(model, seed=13, sender="a", receiver="b")
    newest, aoi, late = None, [], 0
    for step in range(20_000):  # 200 s at 100 Hz, a beacon every 10th step
        now = step / 100
        if step % 10 == 0:
            link.send(now, gen_time_s=now, distance_m=1.0)  # payload = generation time
        popped = link.pop_due(now)
        for gen in popped:
            late += newest is not None and gen < newest  # an older packet arrives after a newer
            newest = gen if newest is None else max(newest, gen)
        if newest is not None:
            aoi.append(now - newest)
    assert late > 50
    expected = {"mean": np.mean(aoi), "p99": np.percentile(aoi, 99), "max": np.max(aoi)}
    assert link.stats().aoi_s == pytest.approx(expected)


def test_link_rejects_non_model():
    with pytest.raises(TypeError):
        Link({"range_m": 10}, seed=0, sender="a", receiver="b")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Link(LinkModel(), seed=-1, sender="a", receiver="b")


def test_counts_are_the_counters_of_stats():
    model = LinkModel(range_m=50.0, pdr=PdrConstant(value=0.7), outages_s=((1.0, 2.0),))
    link = Link(model, seed=3, sender="a", receiver="b")
    for k in range(400):
        link.send(k, gen_time_s=k * 0.01, distance_m=60.0 if k % 50 == 0 else 10.0)
        link.pop_due(k * 0.01)
        if k % 97 == 0:
            st = link.stats()
            got = link.counts()
            assert got == {"sent": st.sent, "delivered": st.delivered, "lost_range": st.lost_range,
                           "lost_outage": st.lost_outage, "lost_loss": st.lost_loss, "pdr": st.pdr}
    got = link.counts()
    assert got["sent"] == 400 and got["lost_range"] == 8 and got["lost_outage"] > 0 and 0.5 < got["pdr"] < 0.8
