"""The batch engine (testbed/engines/batch.py) against the in-process engine and the scalar equations.

Three layers: (1) numpy's array draws equal the sequential scalar draws for every distribution the
batch engine pre-draws; (2) each vectorised twin equals its scalar original (IADM, IDM, fusion,
percentiles) on random inputs covering every alternative parameter; (3) whole runs: every trace
column and the metrics of ``run_batch`` equal ``run_inprocess`` to 1e-9 relative on sampled cells
(several channel models, both controllers, mixed traffic, several seeds), replicas of different
parameters stepped in one batch.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from channel.arrays import summaries, summary_exact
from channel.link import _summary
from channel.seeding import Purpose, rng_for
from testbed.common.metrics import compute_metrics
from testbed.config.scenario import load_scenario
from testbed.engines.batch import Labels, layout_key, run_batch
from testbed.engines.inprocess import run_inprocess
from vehicles import iadm as iadm_model
from vehicles import idm as idm_model
from vehicles.exact import pow_exact, tanh_exact, tanh_formula, tanh_formula_is_exact
from vehicles.iadm import IADMArrays, IADMParams, iadm_step, iadm_step_arrays
from vehicles.idm import IDMArrays, IDMParams, idm_step, idm_step_arrays
from vehicles.perception import (
    SOURCE_NAMES,
    FusionParams,
    SensorParams,
    SensorReading,
    V2XEstimate,
    V2XParams,
    fuse,
    fuse_arrays,
    sense_arrays,
    sense_leader,
)

REL = 1e-9
SERIES = ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps")
LABELS = ("leader", "source", "bound")


# ---------------------------------------------------------------- (1) draws
def _scalar(rng_name, draw, n):
    rng = rng_for(7, "t", rng_name)
    return np.array([draw(rng) for _ in range(n)], dtype=float)


@pytest.mark.parametrize("name, array, scalar", [
    ("random", lambda g, n: g.random(n), lambda g: g.random()),
    ("standard_normal", lambda g, n: g.standard_normal(n), lambda g: g.standard_normal()),
    ("uniform", lambda g, n: g.uniform(0.004, 0.1, n), lambda g: g.uniform(0.004, 0.1)),
    ("normal", lambda g, n: g.normal(0.02, 0.03, n), lambda g: g.normal(0.02, 0.03)),
    ("lognormal", lambda g, n: g.lognormal(-2.4, 0.3, n), lambda g: g.lognormal(-2.4, 0.3)),
    ("gamma-small", lambda g, n: g.gamma(0.3, 0.05, n), lambda g: g.gamma(0.3, 0.05)),
    ("gamma", lambda g, n: g.gamma(4.0, 0.005, n), lambda g: g.gamma(4.0, 0.005)),
    ("integers", lambda g, n: g.integers(13, size=n), lambda g: g.integers(13)),
    ("integers-1", lambda g, n: g.integers(1, size=n), lambda g: g.integers(1)),
])
def test_array_draws_equal_sequential_scalar_draws(name, array, scalar):
    n = 3000
    a = np.asarray(array(rng_for(7, "t", name), n), dtype=float)
    b = _scalar(name, scalar, n)
    assert np.array_equal(a, b)


def test_two_normals_per_step_equal_one_array():
    rng = rng_for(3, Purpose.SENSOR, "cav1")
    steps = np.array([rng.standard_normal(2) for _ in range(500)]).ravel()
    assert np.array_equal(steps, rng_for(3, Purpose.SENSOR, "cav1").standard_normal(1000))


# ---------------------------------------------------------------- (2) vectorised twins
def test_exact_transcendentals_match_the_c_library():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.standard_normal(20000) * 3, rng.random(20000) * 1e-4, [0.0, np.inf]])
    assert np.array_equal(tanh_exact(x), [math.tanh(v) for v in x])
    y = np.abs(x[:-1])
    for p in (2.0, 4.0, 3.3):
        assert np.array_equal(pow_exact(y, p), [v ** p for v in y.tolist()])


def test_pow_exact_with_an_array_of_exponents_is_the_c_library():
    # IDM's accel_exponent differs per vehicle: each exponent is checked (numpy builds with AVX-512
    # use SVML's pow, ~5 % of results one bit off glibc's: there pow_exact goes element by element)
    rng = np.random.default_rng(5)
    x = rng.uniform(0, 2, (40, 25))
    y = rng.choice([4.0, 2.0, 3.5], size=x.shape)
    assert np.array_equal(pow_exact(x, y), [[a ** b for a, b in zip(r, e)] for r, e in zip(x.tolist(), y.tolist())])
    assert np.array_equal(pow_exact(x, y[0]), [[a ** b for a, b in zip(r, y[0].tolist())] for r in x.tolist()])
    assert pow_exact(np.array([1e200, 0.0]), -2.0).tolist() == [0.0, math.inf]


def test_numpy_tanh_is_not_exact_here_so_the_twin_is_needed():
    # Documents why tanh_exact exists: if numpy's tanh equalled the C library's, this would
    # fail and tanh_exact could go. (On every machine tried so far it differs in the last bit.)
    x = np.random.default_rng(1).standard_normal(100000) * 3
    if np.array_equal(np.tanh(x), [math.tanh(v) for v in x]):
        pytest.skip("numpy's tanh equals math.tanh on this machine")
    assert not np.array_equal(tanh_exact(x), np.tanh(x))


def test_tanh_formula_is_bit_exact_on_random_inputs():
    # the vectorised tanh (the C library's formula on numpy's expm1) against math.tanh, every branch
    if not tanh_formula_is_exact():
        pytest.skip("numpy's expm1 is not the C library's here: tanh_exact uses math.tanh")
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.standard_normal(200000) * 4, rng.uniform(-30, 30, 100000),
                        np.exp(rng.uniform(-80, 3.2, 100000)) * rng.choice([-1.0, 1.0], 100000),
                        rng.random(50000) * 1e-6, [0.0, -0.0, 1.0, -1.0, 22.0, 2.0**-55, math.inf]])
    want = np.array([math.tanh(v) for v in x.tolist()])
    assert np.array_equal(tanh_formula(x), want)
    assert np.array_equal(tanh_exact(x), want)
    assert np.isnan(tanh_exact(np.array([math.nan])))[0]


def _scalar_sense(pos, spd, length, c):
    others = [(pos[o], spd[o], length[o]) for o in range(len(pos)) if o != c]
    reading = sense_leader(pos[c], others, SensorParams(range_m=10_000), None)
    return reading


def _layouts(seed):
    """Random rows: shuffled columns, equal and unequal lengths, equal positions, gaps that tie."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(60):
        V = int(rng.integers(1, 12))
        pos = rng.uniform(-50, 400, V)
        kind = rng.integers(0, 6)
        if kind == 1:  # equal positions
            pos[rng.integers(V, size=max(1, V // 2))] = pos[0]
        elif kind == 2:  # evenly spaced, large offset: neighbours' gaps round alike
            pos = 1e6 + np.arange(V) * 20.0 + rng.integers(0, 2, V) * 1e-10
        elif kind == 3:  # ties of a = position - length between different vehicles
            pos = np.round(rng.uniform(0, 60, V))
        length = np.full(V, 5.0) if rng.random() < 0.5 else np.round(rng.uniform(3, 15, V))
        if kind == 3:
            length = np.round(rng.uniform(3, 8, V))
        if kind == 4:  # nearly equal a
            pos = 100 + np.arange(V) * 7.0
            length = pos - 90 + rng.integers(-1, 2, V) * 1e-13
        rng.shuffle(pos)
        rows.append((pos, rng.uniform(0, 30, V), length))
    return rows


@pytest.mark.parametrize("seed", range(8))
def test_sense_arrays_picks_the_scalar_sensor_leader(seed):
    for pos, spd, length in _layouts(seed):
        V = len(pos)
        for hint in (False, True):
            P, Lg = pos[None], length[None]
            order = np.argsort(P, axis=1, kind="stable")
            kw = {}
            if hint and (length == length[0]).all():
                # the true leader (next by position) and its gap, as the engine passes them
                lead = np.full((1, V), V)
                lead[0, order[0, :-1]] = order[0, 1:]
                gap = np.where(lead < V, (P - Lg)[0, np.minimum(lead, V - 1)] - P, math.nan)
                kw = {"true_lead": lead, "true_gap": gap, "equal_lengths": True}
            got_lead, got_gap = sense_arrays(P, Lg, order, **kw)
            for c in range(V):
                want = _scalar_sense(pos, spd, length, c)
                if not want.detected:
                    assert got_lead[0, c] == V, (pos, length, c)
                    continue
                j = int(got_lead[0, c])
                assert j < V and got_gap[0, c] == want.gap_m and spd[j] == want.speed_mps, (pos, length, c)


def test_sense_arrays_rows_of_one_batch_are_independent():
    rows = [r for r in _layouts(99) if len(r[0]) == 6][:10]
    P = np.array([r[0] for r in rows])
    Lg = np.array([r[2] for r in rows])
    lead, gap = sense_arrays(P, Lg)
    for i, (pos, spd, length) in enumerate(rows):
        one_lead, one_gap = sense_arrays(pos[None], length[None])
        assert np.array_equal(lead[i], one_lead[0]) and np.array_equal(gap[i], one_gap[0])


def test_vectorised_summaries_equal_summary_exact():
    rng = np.random.default_rng(5)
    S, W = 300, 257
    m = rng.integers(0, W + 1, S)
    m[:40] = W
    m[40:60] = 0
    x = np.full((S, W), math.nan)
    for i in range(S):
        x[i, :m[i]] = rng.lognormal(-2, 1, m[i])
    for keys in (("mean", "p50", "p99", "max"), ("mean", "p99", "max")):
        got = summaries(x, m, keys)
        for i in range(S):
            assert got[i] == summary_exact(x[i, :m[i]], keys), i


def test_labels_behave_like_the_list():
    lab = Labels(np.array([0, 2, 1, 2], dtype=np.int8), ("a", "b", "c"))
    assert lab == ["a", "c", "b", "c"] and list(lab) == ["a", "c", "b", "c"] and len(lab) == 4
    assert lab[1] == "c" and lab[-1] == "c" and lab[:-1] == ["a", "c", "b"]


def _inputs(n, seed):
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0, 30, n)
    speed[::7] = 0.0
    leader = np.where(rng.random(n) < 0.3, speed, rng.uniform(0, 30, n))  # exact equality often
    gap = rng.uniform(-5, 200, n)
    gap[::11] = math.inf
    has = rng.random(n) < 0.8
    return speed, gap, leader, has


IADM_VARIANTS = [
    {},
    {"decel_sign": "positive"},
    {"negative_radicand": "ignore"},
    {"decel_limit": "b_max"},
    {"speed_equal_tol_mps": 0.1},
    {"constrained_when": "dec_binding"},
    {"aggressiveness": 3.0, "standstill_gap_m": 0.0, "free_flow_speed_mps": 30.0},
]


@pytest.mark.parametrize("variant", IADM_VARIANTS)
def test_iadm_step_arrays_equals_iadm_step(variant):
    n, dt = 400, 0.1
    speed, gap, leader, has = _inputs(n, 1)
    # one parameter set per element: each row alternates the variant with the default
    params = [IADMParams(**(variant if i % 2 else {})) for i in range(n)]
    p = IADMArrays.of([params])
    got = iadm_step_arrays(speed[None], gap[None], leader[None], has[None], p, dt)
    for i in range(n):
        t = iadm_step(speed[i], gap[i], leader[i] if has[i] else None, params[i], dt)
        for key in ("speed_next_mps", "v_acc_mps", "v_dec_mps", "fspeed_mps", "s_safe_m", "s_net_m",
                    "a_comf_mps2", "b_comf_mps2"):
            a, b = float(got[key][0, i]), getattr(t, key)
            assert a == b or (math.isnan(a) and math.isnan(b)), (key, i, a, b)
        assert iadm_model.BOUNDS[got["bound"][0, i]] == t.bound


@pytest.mark.parametrize("variant", [{}, {"decel_limit": "b_max"}, {"accel_exponent": 2.0, "min_gap_m": 0.5},
                                     {"time_headway_s": 1.0, "max_decel_mps2": 3.0}])
def test_idm_step_arrays_equals_idm_step(variant):
    n, dt = 400, 0.1
    speed, gap, leader, has = _inputs(n, 2)
    params = [IDMParams(**(variant if i % 2 else {})) for i in range(n)]
    got = idm_step_arrays(speed[None], gap[None], leader[None], has[None], IDMArrays.of([params]), dt)
    for i in range(n):
        t = idm_step(speed[i], gap[i], leader[i] if has[i] else None, params[i], dt)
        for key in ("speed_next_mps", "accel_mps2", "fspeed_mps", "s_safe_m", "s_net_m"):
            assert float(got[key][0, i]) == getattr(t, key), (key, i)
        assert idm_model.BOUNDS[got["bound"][0, i]] == t.bound


@pytest.mark.parametrize("policy", ["v2x_first", "sensor_first", "min"])
@pytest.mark.parametrize("free_gap", ["min_range", "max_range", "infinite"])
def test_fuse_arrays_equals_fuse(policy, free_gap):
    rng = np.random.default_rng(3)
    n = 300
    sensed, est_ok = rng.random(n) < 0.6, rng.random(n) < 0.6
    rd_gap, est_gap = rng.uniform(0, 200, n), rng.uniform(0, 350, n)
    est_gap[::5] = rd_gap[::5] + rng.uniform(-3, 3, n)[::5]  # around the association tolerance
    rd_speed, est_speed = rng.uniform(0, 30, n), rng.uniform(0, 30, n)
    sensor, v2x = SensorParams(range_m=150), V2XParams(range_m=300)
    fusion = FusionParams(policy=policy, free_gap=free_gap)
    free = {"min_range": 150.0, "max_range": 300.0, "infinite": math.inf}[free_gap]
    gap, speed, has, src = fuse_arrays(
        sensed, rd_gap, rd_speed, est_ok, est_gap, est_speed,
        policy=np.full(n, ["v2x_first", "sensor_first", "min"].index(policy)),
        assoc_tol_m=np.full(n, 2.0), cap_m=np.full(n, 150.0), free_gap_m=np.full(n, free))
    for i in range(n):
        reading = SensorReading(True, rd_gap[i], rd_speed[i]) if sensed[i] else SensorReading(False)
        est = V2XEstimate("x", est_gap[i], est_speed[i], 0.1) if est_ok[i] else None
        want = fuse(reading, est, sensor=sensor, v2x=v2x, fusion=fusion)
        assert gap[i] == want.s_fgap_m and SOURCE_NAMES[src[i]] == want.source
        assert (want.speed_mps is None and not has[i]) or speed[i] == want.speed_mps


@pytest.mark.parametrize("m", [1, 2, 3, 7, 100, 2001])
def test_summary_exact_equals_link_summary(m):
    rng = np.random.default_rng(m)
    for _ in range(20):
        x = rng.lognormal(-2, 1, m)
        for keys in (("mean", "p50", "p99", "max"), ("mean", "p99", "max")):
            assert summary_exact(x, keys) == _summary(x.tolist(), keys)


# ---------------------------------------------------------------- (3) whole runs
def _rel(a: float, b: float) -> float:
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    return abs(a - b) / max(abs(a), abs(b))


def _max_rel(a, b, where="") -> float:
    """Max relative difference of two nested structures; non-float leaves must be equal."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        return max([_max_rel(a[k], b[k], f"{where}.{k}") for k in a], default=0.0)
    if isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        return max([_max_rel(x, y, where) for x, y in zip(a, b)], default=0.0)
    if isinstance(a, float) and isinstance(b, float):
        return _rel(a, b)
    assert a == b, (where, a, b)
    return 0.0


def compare_runs(ref, got) -> float:
    worst = 0.0
    assert list(ref.traces) == list(got.traces)
    assert ref.times_s == got.times_s
    for vid, ta in ref.traces.items():
        tb = got.traces[vid]
        for col in SERIES:
            worst = max(worst, _max_rel(list(getattr(ta, col)), [float(x) for x in getattr(tb, col)], col))
        for col in LABELS:
            assert list(getattr(ta, col)) == list(getattr(tb, col)), (vid, col)
        worst = max(worst, _max_rel(ta.internals, {k: list(v) for k, v in tb.internals.items()}))
    ma, mb = compute_metrics(ref), compute_metrics(got)
    for m in (ma, mb):
        m.pop("timing")
        m.pop("mode")
    return max(worst, _max_rel(ma, mb, "metrics"))


LOSSY = ["channel.pdr.value=0.7", "channel.drops={kind: gilbert_elliott, mean_burst_len: 3}"]
CELLS = {
    "ideal-iadm": [],
    "ideal-idm": ["vehicles.*.controller.model=idm"],
    "ge-latency-0.3": LOSSY + ["channel.latency.value_s=0.3"],
    "ge-idm-lognormal": LOSSY + ["vehicles.*.controller.model=idm",
                                 "channel.latency={kind: lognormal, mean_s: 0.1, std_s: 0.08}"],
    "bernoulli-reorder-normal": ["channel.pdr.value=0.5", "channel.reorder=true",
                                 "channel.latency={kind: normal, mean_s: 0.1, std_s: 0.1}"],
    "ge-explicit-uniform": [("channel.drops={kind: gilbert_elliott, p_good_to_bad: 0.1, p_bad_to_good: 0.3, "
                             "loss_good: 0.05, loss_bad: 0.9}"),
                            "channel.latency={kind: uniform, low_s: 0.0, high_s: 0.35}"],
    "empirical-bursts-gamma": ["channel.pdr.value=0.8",
                               "channel.drops={kind: empirical, burst_len: [1, 2, 8], prob: [0.5, 0.3, 0.2]}",
                               "channel.latency={kind: gamma, mean_s: 0.12, std_s: 0.06}"],
    "table-pdr-range-outage": ["channel.pdr={kind: table, distance_m: [0, 20, 60], pdr: [1.0, 0.6, 0.2]}",
                               "channel.range_m=45", "channel.outages_s=[[5.0, 9.0], [20.0, 20.5]]",
                               "channel.latency={kind: empirical, samples_s: [0.0, 0.05, 0.19, 0.31]}"],
    "logistic-pdr-bernoulli": ["channel.pdr={kind: logistic, d50_m: 30, slope_per_m: 0.2, max_pdr: 0.95}"],
    "logistic-ge-empirical-drops": [
        "channel.pdr={kind: logistic, d50_m: 40, slope_per_m: 0.1}",
        "channel.drops={kind: gilbert_elliott, mean_burst_len: 4}"],
    "iadm-alternatives-noise": LOSSY + [
        "vehicles.*.controller.decel_limit=b_max", "vehicles.*.controller.negative_radicand=ignore",
        "vehicles.*.controller.constrained_when=dec_binding", "vehicles.*.controller.speed_equal_tol_mps=0.1",
        "vehicles.*.controller.aggressiveness=2.5", "vehicles.*.sensor.gap_noise_std_m=0.3",
        "vehicles.*.sensor.speed_noise_std_mps=0.2", "vehicles.cav2.v2x.extrapolation=constant_accel",
        "vehicles.cav3.v2x.extrapolation=none", "vehicles.cav3.fusion.policy=min",
        "vehicles.cav4.fusion.policy=sensor_first", "vehicles.cav4.fusion.free_gap=infinite",
        "vehicles.*.v2x.timeout_s=0.25"],
    "idm-alternatives-euler": LOSSY + [
        "vehicles.*.controller.model=idm", "vehicles.*.controller.decel_limit=b_max", "integration=euler",
        "vehicles.*.sensor.range_m=12", "vehicles.cav1.fusion.free_gap=max_range"],
}
SHORT = ["duration_s=45", "metrics.stability_window_s=[20, 45]"]


def _cell(name: str, seed: int, scenario: str = "paper-perturbation"):
    return load_scenario(scenario, SHORT + CELLS[name] + [f"seed={seed}"])


def test_batch_agrees_with_inprocess_on_sampled_cells():
    names = list(CELLS)
    scenarios = [_cell(name, seed) for name in names for seed in (0, 3)]
    batch = run_batch(scenarios)
    assert len({layout_key(s) for s in scenarios}) == 3  # iadm, idm, idm with euler: three batches
    worst = 0.0
    for s, got in zip(scenarios, batch):
        assert got.scenario is s and got.mode == "batch"
        worst = max(worst, compare_runs(run_inprocess(s), got))
    assert worst <= REL
    # the cells are not trivial: losses, range, outage and the sensor fallback all happened
    m = compute_metrics(batch[names.index("table-pdr-range-outage") * 2])
    lost = {why: sum(link["lost"][why] for link in m["channel"]["links"].values())
            for why in ("range", "outage", "loss")}
    assert min(lost.values()) > 0, lost
    lossy = compute_metrics(batch[names.index("ge-latency-0.3") * 2])
    assert lossy["vehicles"]["cav2"]["time_by_source_s"]["sensor"] > 1.0


def test_batch_agrees_at_full_length_incl_the_disturbance_and_mixed_traffic():
    # 200 s: paper-perturbation's disturbance at 150 s over a lossy, late channel, and a human,
    # non-connected IDM driver inside the platoon (its follower is sensor-only)
    scenarios = [load_scenario("paper-perturbation", ["seed=2"] + CELLS["ge-latency-0.3"]),
                 load_scenario("mixed-traffic", ["seed=1"] + LOSSY)]
    batch = run_batch(scenarios, max_replicas=1)  # also: one replica per array batch
    for s, got in zip(scenarios, batch):
        assert compare_runs(run_inprocess(s), got) <= REL


def test_the_comparison_can_fail():
    # Two seeds of a lossy cell differ: the agreement test would notice a wrong stream.
    a, b = run_batch([_cell("ge-latency-0.3", 0), _cell("ge-latency-0.3", 1)])
    assert _max_rel(a.traces["cav4"].speed_mps, b.traces["cav4"].speed_mps) > 1e-3
    with pytest.raises(AssertionError):
        compare_runs(a, b)


def test_array_traces_give_the_same_metrics_and_order_is_kept():
    scenarios = [_cell("ideal-idm", 0), _cell("ge-latency-0.3", 4), _cell("ideal-iadm", 2)]
    as_lists = run_batch(scenarios)
    as_arrays = run_batch(scenarios, record_internals=False, lists=False)
    for x, y, s in zip(as_lists, as_arrays, scenarios):
        assert x.scenario is s and y.scenario is s
        mx, my = compute_metrics(x), compute_metrics(y)
        mx.pop("timing"), my.pop("timing")
        assert mx == my
        assert isinstance(y.traces["cav1"].speed_mps, np.ndarray) and y.traces["cav1"].internals["s_net_m"] == []


def test_batches_cut_by_the_memory_budget_agree():
    # a budget for about one replica: every replica its own array batch, the same numbers
    scenarios = [_cell("ge-latency-0.3", seed) for seed in (0, 1, 2)]
    together = run_batch(scenarios, record_internals=False, lists=False)
    apart = run_batch(scenarios, record_internals=False, lists=False, memory_bytes=1)
    for x, y in zip(together, apart):
        mx, my = compute_metrics(x), compute_metrics(y)
        mx.pop("timing"), my.pop("timing")
        assert mx == my
        assert np.array_equal(x.traces["cav3"].speed_mps, y.traces["cav3"].speed_mps)
        assert list(x.traces["cav3"].source) == list(y.traces["cav3"].source)
