"""Statistical tests of the latency models and of delivery order (reordering on/off)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from channel.link import Link
from channel.models import (
    LatencyConstant,
    LatencyEmpirical,
    LatencyGamma,
    LatencyLognormal,
    LatencyNormal,
    LatencyUniform,
    LinkModel,
    draw_latency_s,
    lognormal_mu_sigma,
)
from channel.seeding import Purpose, rng_for

ALPHA = 0.001  # KS / chi-square significance level (99.9 %)
Z = 5.0  # standard errors allowed for sample quantiles
N = 20_000


def link_latencies(latency, n: int = N, seed: int = 3) -> tuple[np.ndarray, Link]:
    """Latencies of n packets through a loss-free link with reorder=True (applied == drawn)."""
    link = Link(LinkModel(latency=latency, reorder=True), seed=seed, sender="rsu", receiver="cav1")
    out = np.array([link.send(i, gen_time_s=0.0, distance_m=10.0) for i in range(n)])
    return out, link


def quantile_se(dist, q: float, n: int) -> float:
    """Asymptotic standard error of the sample q-quantile: sqrt(q (1 - q) / n) / f(x_q)."""
    return math.sqrt(q * (1 - q) / n) / dist.pdf(dist.ppf(q))


def exact_distribution(model):
    if isinstance(model, LatencyUniform):
        return stats.uniform(loc=model.low_s, scale=model.high_s - model.low_s)
    if isinstance(model, LatencyNormal):
        return stats.truncnorm(a=(0.0 - model.mean_s) / model.std_s, b=np.inf,
                               loc=model.mean_s, scale=model.std_s)
    if isinstance(model, LatencyLognormal):
        # scipy's parametrisation, from the mean and std of the latency itself
        sigma2 = math.log(1 + model.std_s**2 / model.mean_s**2)
        return stats.lognorm(s=math.sqrt(sigma2), scale=model.mean_s / math.sqrt(1 + model.std_s**2 / model.mean_s**2))
    if isinstance(model, LatencyGamma):
        return stats.gamma(a=(model.mean_s / model.std_s) ** 2, scale=model.std_s**2 / model.mean_s)
    raise AssertionError(model)


MODELS = [
    LatencyUniform(low_s=0.02, high_s=0.15),
    # mean = std: the truncation at zero removes 16 % of the normal's mass, so a model that clamps
    # negatives to 0 or folds them fails the KS test by far
    LatencyNormal(mean_s=0.05, std_s=0.05),
    LatencyLognormal(mean_s=0.1, std_s=0.03),
    LatencyLognormal(mean_s=0.02, std_s=0.04),  # heavy right tail
    LatencyGamma(mean_s=0.1, std_s=0.05),
    LatencyGamma(mean_s=0.01, std_s=0.02),  # shape 0.25 < 1
]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: f"{m.kind}")
def test_latency_matches_exact_distribution(model):
    dist = exact_distribution(model)
    lat, link = link_latencies(model)
    assert (lat >= 0).all()
    ks = stats.kstest(lat, dist.cdf)
    assert ks.pvalue > ALPHA, ks
    s = link.stats()
    assert s.latency_s == s.latency_drawn_s  # reorder=True: nothing is held back
    for key, q in (("p50", 0.5), ("p99", 0.99)):
        assert abs(s.latency_s[key] - dist.ppf(q)) < Z * quantile_se(dist, q, N), (key, s.latency_s)
    assert s.latency_s["mean"] == pytest.approx(lat.mean())
    assert s.latency_s["max"] == lat.max()
    # the vectorised draw has the same distribution
    batch = draw_latency_s(model, rng_for(5, "batch"), N)
    assert stats.kstest(batch, dist.cdf).pvalue > ALPHA


def test_mean_and_std_parametrisations_hit_the_moments():
    # lognormal and gamma are parametrised by the mean and std of the latency itself
    for model in (LatencyLognormal(mean_s=0.1, std_s=0.03), LatencyGamma(mean_s=0.1, std_s=0.05)):
        dist = exact_distribution(model)
        assert dist.mean() == pytest.approx(model.mean_s)
        assert dist.std() == pytest.approx(model.std_s)
        x = draw_latency_s(model, rng_for(2, "moments"), 200_000)
        # se of the mean is std / sqrt(n) ~ 1e-4
        assert abs(x.mean() - model.mean_s) < 5 * model.std_s / math.sqrt(x.size)


def test_truncated_normal_never_negative_and_not_clamped():
    lat, _ = link_latencies(LatencyNormal(mean_s=0.0, std_s=0.02))
    assert (lat >= 0).all()
    assert (lat == 0).sum() == 0  # resampled, not clamped to 0 (a point mass would show here)
    # N(0, s) truncated at 0 is the half-normal
    assert stats.kstest(lat, stats.halfnorm(scale=0.02).cdf).pvalue > ALPHA


def test_constant_latency_is_exact():
    lat, link = link_latencies(LatencyConstant(value_s=0.1), n=1000)
    assert (lat == 0.1).all()
    assert link.stats().latency_s == pytest.approx({"mean": 0.1, "p50": 0.1, "p99": 0.1, "max": 0.1})
    lat, _ = link_latencies(LatencyConstant(value_s=0.0), n=10)
    assert (lat == 0.0).all()


def test_empirical_latency_resamples_file_samples(tmp_path):
    rng = np.random.default_rng(123)
    # a bimodal measurement: 70 % fast, 30 % slow (e.g. retransmissions)
    samples = np.concatenate([rng.normal(0.03, 0.005, 210), rng.normal(0.2, 0.03, 90)])
    samples = np.round(np.abs(samples), 9)
    assert len(set(samples.tolist())) == samples.size  # distinct, so draws map to indices
    lines = ["seq,latency_s,rssi_dbm"] + [f"{i},{v!r},-80" for i, v in enumerate(samples.tolist())]
    lines.insert(5, "999,,-95")  # a lost packet: blank latency, skipped
    path = tmp_path / "measured.csv"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")

    model = LatencyEmpirical(file=str(path))
    assert np.array_equal(model.samples, samples)
    lat, _ = link_latencies(model)
    ks = stats.ks_2samp(lat, samples)
    assert ks.pvalue > ALPHA, ks
    # each sample is drawn with probability 1/300 (iid bootstrap): chi-square on the counts
    index = {v: i for i, v in enumerate(samples.tolist())}
    counts = np.bincount([index[v] for v in lat.tolist()], minlength=samples.size)
    assert stats.chisquare(counts).pvalue > ALPHA
    assert (counts > 0).all()  # ~67 draws expected per sample: every one of them shows up
    # the documented draw: samples[rng.integers(len(samples))], one per delivered packet
    rng = rng_for(3, Purpose.LINK_LATENCY, "rsu", "cav1")
    assert np.array_equal(lat, samples[[int(rng.integers(samples.size)) for _ in range(N)]])
    # the bimodal shape survives: ~30 % of draws are slow
    assert abs((lat > 0.1).mean() - 0.3) < 5 * math.sqrt(0.3 * 0.7 / N)


# ------------------------------------------------------------------------------- reordering


def _simulate(reorder: bool, n: int = 3000, seed: int = 21):
    """10 Hz beacons with latency U(0, 0.5) s; pop_due every 10 ms. Returns (sent times, pops)."""
    model = LinkModel(latency=LatencyUniform(low_s=0.0, high_s=0.5), reorder=reorder)
    link = Link(model, seed=seed, sender="cav1", receiver="cav2")
    delivery = {}
    pops = []  # (now, payload)
    step = 0
    for i in range(n):
        gen = i / 10
        delivery[i] = link.send(i, gen_time_s=gen, distance_m=20.0)
        for _ in range(10):  # advance the clock to the next beacon in 10 ms steps
            now = step / 100
            pops.extend((now, p) for p in link.pop_due(now))
            step += 1
    while link.next_due_s() is not None:
        now = step / 100
        pops.extend((now, p) for p in link.pop_due(now))
        step += 1
    return delivery, pops, link


def _drawn_uniform(seed: int, n: int) -> np.ndarray:
    # the documented latency stream: one rng.uniform(low, high) per delivered packet
    rng = rng_for(seed, Purpose.LINK_LATENCY, "cav1", "cav2")
    return np.array([rng.uniform(0.0, 0.5) for _ in range(n)])


def test_no_reordering_delivers_in_send_order():
    delivery, pops, link = _simulate(reorder=False)
    order = [p for _, p in pops]
    assert order == sorted(order) == list(range(len(delivery)))
    times = np.array([delivery[i] for i in range(len(delivery))])
    assert (np.diff(times) >= 0).all()  # monotone delivery times
    # delivery time = max(gen + drawn latency, previous delivery time)
    drawn = _drawn_uniform(21, len(times))
    expected = np.maximum.accumulate(np.arange(len(times)) / 10 + drawn)
    assert np.array_equal(times, expected)
    held = (times - np.arange(len(times)) / 10) > drawn + 1e-12
    assert held.mean() > 0.05  # the hold-back actually happened
    # each packet popped at the first 10 ms tick at or after its delivery time
    for now, p in pops:
        assert delivery[p] - 1e-9 <= now < delivery[p] + 0.01 + 1e-9
    s = link.stats()
    assert s.latency_s["mean"] > s.latency_drawn_s["mean"]
    assert s.latency_drawn_s["max"] <= 0.5


def test_reordering_on_lets_later_packets_overtake():
    delivery, pops, link = _simulate(reorder=True)
    order = [p for _, p in pops]
    assert sorted(order) == list(range(len(delivery)))
    inversions = sum(1 for a, b in zip(order, order[1:]) if b < a)
    # U(0, 0.5) latency at 10 Hz: packet i+1 overtakes packet i iff X_i - X_{i+1} > 0.1, which has
    # probability 0.4^2 / (2 * 0.5^2) = 0.32 (the difference is triangular on [-0.5, 0.5]); so
    # there are hundreds of descents in the pop order of 3000 packets
    assert inversions > 300
    times = np.array([delivery[i] for i in range(len(delivery))])
    drawn = _drawn_uniform(21, len(times))
    assert np.allclose(times, np.arange(len(times)) / 10 + drawn, rtol=0, atol=1e-12)
    s = link.stats()
    assert s.latency_s["mean"] == pytest.approx(s.latency_drawn_s["mean"])


def test_pop_due_ties_break_by_send_order_and_epsilon():
    link = Link(LinkModel(latency=LatencyConstant(value_s=0.2), reorder=True), seed=0,
                sender="a", receiver="b")
    for name in "xyz":
        link.send(name, gen_time_s=0.1, distance_m=1.0)
    assert link.next_due_s() == pytest.approx(0.3)
    assert link.pop_due(0.29) == []
    assert link.pop_due(0.3) == ["x", "y", "z"]  # 0.1 + 0.2 = 0.30000000000000004 <= 0.3 + 1e-9
    assert link.next_due_s() is None
    assert link.pop_due(10.0) == []
