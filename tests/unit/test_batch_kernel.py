"""The batch engine's compiled kernel (testbed/engines/kernels.py) against its numpy path, byte for byte.

Each case runs ``run_batch`` twice, the kernel forced on (``kernel=True``: an error if it cannot run)
and forced off, and compares every trace array's bytes, the links' statistics and the fingerprints
(tests/fingerprint.py). The cases cover what the kernel re-expresses: every built-in controller
(IADM, IDM, SUMO's ACC and CACC, Ploeg's CACC) with every alternative reading of each, their
memories (control modes, Ploeg's state), CACC's ACC fallback and Ploeg's degraded mode on lossy
links, every model in one batch, the three extrapolations and fusion policies, sensor noise,
unequal lengths, the integration rules, lossy links, a blackout, overtaking (the order of positions
changing) and replicas of different parameters in one batch. Then the kernel's own parts: its sort
against numpy's stable argsort, the self-check of tanh / pow, and the choice (environment variable,
a model without a kernel, a test's replacement of an array step).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from fingerprint import of_result
from hypothesis import HealthCheck, given, reject, settings
from test_batch_property import BASE as random_base
from test_batch_property import scenarios as random_scenarios

from testbed.config.scenario import ScenarioError, load_scenario
from testbed.engines import kernels
from testbed.engines.batch import BatchError, _Batch, run_batch
from testbed.engines.inprocess import run_inprocess
from vehicles import registry

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba not installed (the numpy path is used)")

CAVS = ("cav1", "cav2", "cav3", "cav4")
IADM_ALT = ["decel_sign=positive", "negative_radicand=ignore", "decel_limit=b_max", "constrained_when=dec_binding",
            "speed_equal_tol_mps=0.05", "aggressiveness=0.3"]


def _each(vids, *settings) -> list[str]:
    return [f"vehicles.{v}.{s}" for v in vids for s in settings]


# the platoons of SUMO's ACC / CACC and Ploeg's CACC: gaps that start far (ACC's speed control and
# its 100-120 m band, CACC's cruise), close (collision avoidance, the safety cap), a short sensor
# without V2X (no leader: free), lossy links (CACC's ACC fallback, Ploeg degraded)
FAR_AND_CLOSE = ["vehicles.cav1.initial_position_m=-60", "vehicles.cav2.initial_position_m=-40",
                 "vehicles.cav3.initial_position_m=-50", "vehicles.cav4.initial_position_m=-170"]
LOSSY = ["channel.pdr.value=0.6", "channel.latency.kind=uniform", "channel.latency.low_s=0.0",
         "channel.latency.high_s=0.3"]
HARD_STOP = "vehicles.lead.controller.profile=[{start_s: 5, target_mps: 0, accel_mps2: 8}]"
SUMO_AND_PLOEG_CASES = {
    "acc": ("cacc-platoon", [*_each(CAVS, "controller.model=acc")]),
    "acc readings, far and close, free": ("cacc-platoon", [
        "duration_s=120", *_each(CAVS, "controller.model=acc"), *FAR_AND_CLOSE,
        "vehicles.cav1.controller.gap_margin=none", "vehicles.cav2.controller.safety_cap=none",
        "vehicles.cav3.controller.speed_control_above_m=60", "vehicles.cav3.controller.gap_control_below_m=30",
        "vehicles.cav4.sensor.range_m=40", "vehicles.cav4.v2x=null", "vehicles.cav4.controller.desired_speed_mps=30",
        *_each(CAVS, "sensor.gap_noise_std_m=0.3"), "vehicles.cav2.length_m=7.0"]),
    "cacc": ("cacc-platoon", []),
    "cacc lossy, readings, far and close, 0.05 s": ("cacc-platoon", [
        "duration_s=100", "step_s=0.05", *LOSSY, *FAR_AND_CLOSE, "vehicles.cav2.controller.safety_cap=none",
        "vehicles.cav3.controller.acc_gap_closing_gain_space=0.1", "vehicles.cav3.controller.acc_time_gap_s=1.4",
        "vehicles.cav4.sensor.range_m=40", "vehicles.cav4.v2x.range_m=40",
        "vehicles.cav1.v2x.extrapolation=constant_accel", "vehicles.cav2.v2x.extrapolation=constant_speed",
        "vehicles.cav3.fusion.policy=min", "vehicles.cav4.fusion.policy=sensor_first",
        *_each(CAVS, "sensor.speed_noise_std_mps=0.1")]),
    "ploeg": ("ploeg-platoon", []),
    "ploeg lossy, readings, far and close, euler": ("ploeg-platoon", [
        "duration_s=100", "integration=euler", *LOSSY, *FAR_AND_CLOSE, "vehicles.cav1.controller.lag=euler",
        "vehicles.cav2.controller.actuator_lag_s=0", "vehicles.cav3.controller.degraded_leader_accel=zero",
        "vehicles.cav4.controller.estimate_filter_s=0", "vehicles.cav4.sensor.range_m=40",
        "vehicles.cav4.v2x.range_m=40", "vehicles.cav1.v2x.extrapolation=constant_accel",
        "vehicles.cav2.v2x.extrapolation=constant_speed", "vehicles.cav3.fusion.policy=min",
        *_each(CAVS, "sensor.gap_noise_std_m=0.3")]),
    **{f"{m}: hard stop": ("stop", [HARD_STOP, "vehicles.cav1.initial_position_m=22",
                                     f"vehicles.cav1.controller={{model: {m}}}"]) for m in ("cacc", "ploeg")},
    "acc: hard stop from 30 m/s, weak collision gains (the safety cap)": ("stop", [
        HARD_STOP, "vehicles.cav1.initial_speed_mps=30",
        "vehicles.cav1.controller={model: acc, collision_gain_space: 0.1, collision_gain_speed: 0.05}"]),
    "ploeg: creeping up to a standing vehicle (stop)": ("stop", [
        "duration_s=20", "vehicles.lead.initial_speed_mps=0", "vehicles.lead.controller.profile=[]",
        "vehicles.cav1.initial_position_m=30", "vehicles.cav1.initial_speed_mps=3",
        "vehicles.cav1.controller={model: ploeg}"]),
    "every model in one batch": ("cacc-platoon", [
        "duration_s=100", *LOSSY, "vehicles.cav1.controller.model=acc", "vehicles.cav3.controller.model=ploeg",
        "vehicles.cav4.controller={model: idm}", "vehicles.cav2.initial_position_m=30"]),
    "every model in one batch, iadm": ("cacc-platoon", [
        "duration_s=60", "vehicles.cav1.controller={model: iadm}", "vehicles.cav2.controller.model=ploeg",
        "vehicles.cav4.controller.model=acc", "vehicles.cav2.v2x.extrapolation=constant_accel"]),
}


CASES = {
    "paper-platoon": ("paper-platoon", ["duration_s=40"]),
    "lossy-v2x": ("lossy-v2x", ["duration_s=40"]),
    "mixed-traffic": ("mixed-traffic", ["duration_s=40"]),
    "v2x-blackout": ("v2x-blackout", []),
    "stop": ("stop", []),
    "free-road": ("free-road", ["duration_s=20"]),
    "iadm readings, extrapolations, policies": ("lossy-v2x", [
        "duration_s=30", *(f"vehicles.cav1.controller.{s}" for s in IADM_ALT[:3]),
        *(f"vehicles.cav2.controller.{s}" for s in IADM_ALT[3:]),
        "vehicles.cav1.v2x.extrapolation=constant_accel", "vehicles.cav2.v2x.extrapolation=constant_speed",
        "vehicles.cav2.fusion.policy=sensor_first", "vehicles.cav3.fusion.policy=min",
        "vehicles.cav4.fusion.free_gap=infinite", "channel.latency.kind=uniform", "channel.latency.low_s=0.0",
        "channel.latency.high_s=0.3"]),
    "idm, noise, lengths, euler": ("paper-platoon", [
        "duration_s=30", "integration=euler", *_each(("cav2", "cav4"), "controller.model=idm"),
        "vehicles.cav4.controller.decel_limit=b_max", "vehicles.cav2.controller.accel_exponent=2.5",
        *_each(CAVS, "sensor.gap_noise_std_m=0.5", "sensor.speed_noise_std_mps=0.2"),
        "vehicles.cav3.length_m=7.5", "channel.pdr.value=0.7"]),
    "semi-implicit, sensor only": ("paper-platoon", [
        "duration_s=30", "integration=semi_implicit", *_each(CAVS, "v2x=null")]),
    # a channel that draws nothing (PDR 1, constant latency) with links out of its 60 m range: the
    # compiled channel of kernels.run_steps decides them (the far cavs start 70-130 m back)
    "certain channel, out of range": ("paper-platoon", [
        "duration_s=60", "channel.range_m=60", "vehicles.cav3.initial_position_m=-70",
        "vehicles.cav4.initial_position_m=-130"]),
    # and with two latency groups (cav1 -> cav2 at 0.3 s, every other link 0.1 s): a due step per slot
    "certain channel, two latencies, out of range": ("paper-platoon", [
        "duration_s=60", "channel.range_m=60", "vehicles.cav4.initial_position_m=-130",
        "channel.links=[{sender: cav1, receiver: cav2, latency: {kind: constant, value_s: 0.3}}]"]),
    # SUMO's ACC, SUMO's CACC and Ploeg's CACC (their memories: the control mode; u, the leader speed
    # of the step before and the estimate) and every alternative reading of theirs
    **SUMO_AND_PLOEG_CASES,
}


def _raw(results) -> list[dict]:
    """Every trace array's bytes and every link's statistics, per run."""
    out = []
    for res in results:
        view = res.batch
        arrays = {key: np.ascontiguousarray(a[view.row]).tobytes() for key, a in view.arrays.items()}
        out.append({"arrays": arrays, "links": {k: repr(link.stats()) for k, link in res.links.items()}})
    return out


def _both(scenarios):
    on = run_batch(scenarios, kernel=True)
    off = run_batch(scenarios, kernel=False)
    return on, off


@pytest.mark.parametrize("case", list(CASES))
def test_kernel_on_equals_kernel_off_byte_for_byte(case):
    name, overrides = CASES[case]
    s = load_scenario(name, overrides)
    on, off = _both([s, s.model_copy(update={"seed": s.seed + 1})])
    assert _raw(on) == _raw(off)
    assert [of_result(r) for r in on] == [of_result(r) for r in off]


@settings(max_examples=15, deadline=None, derandomize=True,  # the same examples in every CI run
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(random_scenarios())
def test_kernel_equals_numpy_path_on_random_scenarios(overrides):
    # test_batch_property's random platoons (every registered controller with random params, random
    # V2X, fusion and channel): the kernel runs wherever the models have one (all built-ins), so its
    # property against inprocess no longer reaches the numpy path; this one ties the two, byte for byte
    try:
        s = load_scenario(random_base, overrides)
    except ScenarioError:
        reject()
    if not _Batch([s], True).kernel:
        reject()  # a model registered from outside, without a kernel
    on, off = _both([s])
    assert _raw(on) == _raw(off), "kernel != numpy path for --set " + " --set ".join(overrides)


def test_a_channel_that_draws_nothing_runs_the_whole_loop_compiled(monkeypatch):
    # kernels.run_steps (no step returns to Python) where the channel needs no draw, and only there:
    # paper-platoon's links (PDR 1, 0.1 s) and no links at all (free-road) take it, lossy links do not; the
    # out-of-range case above really loses packets to the range (and equals the numpy path there)
    from testbed.engines import batch  # noqa: PLC0415

    calls = []
    real = kernels.run_steps
    monkeypatch.setattr(kernels, "run_steps", lambda *a: calls.append(a[0]) or real(*a))
    for name, overrides, fused in [("paper-platoon", ["duration_s=5"], [True]),
                                   (*CASES["certain channel, two latencies, out of range"], [True]),
                                   ("free-road", ["duration_s=5"], [False]),  # no links: chan_on False
                                   ("lossy-v2x", ["duration_s=5"], []),
                                   ("paper-platoon", ["duration_s=5", "channel.latency.kind=uniform",
                                                      "channel.latency.low_s=0.0", "channel.latency.high_s=0.3"], [])]:
        calls.clear()
        run_batch([load_scenario(name, overrides)], kernel=True)
        assert calls == fused, (name, overrides)
    name, overrides = CASES["certain channel, out of range"]
    res = run_batch([load_scenario(name, overrides)], kernel=True)[0]
    stats = [link.stats() for link in res.links.values()]
    assert sum(st.lost_range for st in stats) > 1000
    assert sum(st.delivered for st in stats) > 1000
    assert batch._certain_channel(None, 10)[0] is False


def test_the_cases_reach_every_bound_of_acc_cacc_and_ploeg():
    # what the cases above compare is worth comparing: together they reach every term that can
    # bind each of these models' decisions (accel_limit of ACC and CACC, finalizeSpeed's v + a_cap
    # dt rounding below v_pos, aside) and both sides of the fallback / degraded flag
    hit: dict[str, set] = {}
    for name, overrides in SUMO_AND_PLOEG_CASES.values():
        s = load_scenario(name, overrides)
        for res in run_batch([s, s.model_copy(update={"seed": s.seed + 1})], kernel=True):
            for v in s.vehicles:
                if v.role != "scripted":
                    trace = res.traces[v.id]
                    hit.setdefault(v.controller.model, set()).update(trace.bound)
                    if v.controller.model in ("cacc", "ploeg"):
                        hit[v.controller.model].update(f"fallback={x}" for x in trace.internals["v2x_fallback"])
    for model in ("acc", "cacc", "ploeg"):
        want = {b for b in registry.get(model).bounds if not (model != "ploeg" and b == "accel_limit")}
        if model != "acc":
            want |= {"fallback=0.0", "fallback=1.0"}
        assert want <= hit[model], (model, sorted(want - hit[model]))
    assert {"iadm", "idm", "acc", "cacc", "ploeg"} <= set(hit)


def test_the_models_constants_are_the_kernels():
    from vehicles import acc  # noqa: PLC0415

    assert kernels.ACC_NUMERICAL_EPS == acc.NUMERICAL_EPS
    assert kernels.ACC_EMERGENCY_DECEL_AMPLIFIER == acc.EMERGENCY_DECEL_AMPLIFIER
    for code, keys in kernels.INTERNALS.items():  # the kernel records each model's internals, no other
        model = next(m for m in registry.models() if kernels.model_code(m) == code)
        assert set(keys) == set(model.internals), model.name
        assert len(model.memory) <= kernels.N_MEMORY


def test_kernel_equals_inprocess_on_replicas_of_different_parameters():
    base = load_scenario("lossy-v2x", ["duration_s=20"])
    variants = [base, load_scenario("lossy-v2x", ["duration_s=20", "seed=7", "vehicles.cav2.controller.max_accel_mps2=2.5",
                                                   "vehicles.cav3.fusion.policy=min", "channel.pdr.value=0.5"])]
    on = run_batch(variants, kernel=True)
    assert [of_result(r) for r in on] == [of_result(run_inprocess(s)) for s in variants]


@pytest.mark.parametrize("case", ["cacc lossy, readings, far and close, 0.05 s",
                                  "ploeg lossy, readings, far and close, euler", "every model in one batch"])
def test_kernel_equals_inprocess_for_the_sumo_and_ploeg_models(case):
    name, overrides = SUMO_AND_PLOEG_CASES[case]
    s = load_scenario(name, [*overrides, "duration_s=40"])
    on = run_batch([s], kernel=True)
    assert of_result(on[0]) == of_result(run_inprocess(s))


def test_overtaking_reorders_positions_and_stays_exact():
    # the last vehicle sees nothing (no sensor, no V2X) and drives at 40 m/s through the platoon:
    # positions cross four times, the sort starts from an order that is no longer right
    s = load_scenario("mixed-traffic", ["duration_s=60", "vehicles.cav4.sensor=null", "vehicles.cav4.v2x=null",
                                        "vehicles.cav4.controller.free_flow_speed_mps=40"])
    on, off = _both([s])
    position = on[0].batch.arrays["position_m"][0]
    order = np.argsort(position, axis=0, kind="stable")
    assert int((order[:, 1:] != order[:, :-1]).any(axis=0).sum()) == 4
    assert _raw(on) == _raw(off)
    assert of_result(on[0]) == of_result(run_inprocess(s))


def test_the_sort_is_numpys_stable_argsort_from_any_start():
    rng = np.random.default_rng(3)
    for V in (1, 2, 5, 31, 33, 200):
        for _ in range(20):
            x = rng.choice([0.0, -0.0, 1.0, 2.5, math.nan, math.inf, -math.inf, 3.0], V)
            if rng.random() < 0.5:
                x = rng.standard_normal(V)
            order = rng.permutation(V).astype(np.intp)
            kernels._argsort_row(x, order, np.empty(V, dtype=np.intp))
            assert order.tolist() == np.argsort(x, kind="stable").tolist()


def test_the_compiled_tanh_and_pow_are_pythons():
    assert kernels.kernel_is_exact()
    x = np.array([0.3, 1e-20, 21.9, 0.5493, 2.0 ** -56, 3.7])
    t, p, q = kernels._tanh_pow(x, np.full(x.size, 4.0), 2.0)
    assert t.tolist() == [math.tanh(v) for v in x.tolist()]
    assert p.tolist() == [v ** 4.0 for v in x.tolist()]
    assert q.tolist() == [v ** 2.0 for v in x.tolist()]


def test_the_environment_variable_chooses(monkeypatch):
    s = load_scenario("paper-platoon", ["duration_s=2"])
    monkeypatch.setenv(kernels.ENV, "0")
    assert not _Batch([s], True).kernel
    monkeypatch.setenv(kernels.ENV, "1")
    assert _Batch([s], True).kernel
    monkeypatch.setenv(kernels.ENV, "yes")
    with pytest.raises(ValueError, match="TESTBED_BATCH_KERNEL='yes'"):
        _Batch([s], True)
    monkeypatch.delenv(kernels.ENV)
    assert _Batch([s], True).kernel and not _Batch([s], True, kernel=False).kernel


def test_every_built_in_controller_has_a_kernel():
    built_in = [m for m in registry.models() if m.params.__module__ in registry.BUILTIN]
    assert sorted(m.name for m in built_in) == ["acc", "cacc", "iadm", "idm", "ploeg"]
    assert sorted(kernels.model_code(m) for m in built_in) == list(range(5))
    for name in ("cacc-platoon", "ploeg-platoon"):
        assert _Batch([load_scenario(name, ["duration_s=2"])], True).kernel


def test_a_model_without_a_kernel_uses_the_numpy_path(monkeypatch):
    cacc = registry.get("cacc")
    replaced = dataclasses.replace(cacc, step_arrays=lambda *a: cacc.step_arrays(*a))
    monkeypatch.setitem(registry._MODELS, "cacc", replaced)
    s = load_scenario("cacc-platoon", ["duration_s=2"])
    assert not _Batch([s], True).kernel
    with pytest.raises(BatchError, match=r"no kernel for the controller models \['cacc'\]"):
        run_batch([s], kernel=True)


def test_a_replaced_array_step_is_not_bypassed(monkeypatch):
    iadm = registry.get("iadm")
    monkeypatch.setitem(registry._MODELS, "iadm", dataclasses.replace(iadm, step_arrays=lambda *a: iadm.step_arrays(*a)))
    assert not _Batch([load_scenario("paper-platoon", ["duration_s=2"])], True).kernel


@pytest.mark.parametrize("lengths", ["equal", "unequal"])
def test_a_long_lane_sorts_and_senses_exactly(lengths):
    # 60 vehicles: the merge sort at the first step (column order is the reverse of the positions'),
    # the sensor's leader as the true one (equal lengths) or by the scalar's scan (unequal)
    from bench.common import lane_raw  # noqa: PLC0415 - the benchmark's lane
    from testbed.config.scenario import scenario_from_raw  # noqa: PLC0415

    raw = lane_raw(60, connected=False, duration_s=5.0)
    if lengths == "unequal":
        for i, v in enumerate(raw["vehicles"]):
            v["length_m"] = 4.0 + (i % 3)
    s = scenario_from_raw(raw)
    on, off = _both([s])
    assert _raw(on) == _raw(off)
    assert of_result(on[0]) == of_result(run_inprocess(s))


def test_the_threaded_step_gives_the_same_bytes(monkeypatch):
    from testbed.engines import batch  # noqa: PLC0415

    name, overrides = SUMO_AND_PLOEG_CASES["every model in one batch"]  # the memories too (M, per replica)
    layouts = (load_scenario("lossy-v2x", ["duration_s=10"]), load_scenario(name, [*overrides, "duration_s=10"]))
    scenarios = [s.model_copy(update={"seed": i}) for s in layouts for i in range(5)]  # 2 threads: uneven chunks
    one = _raw(run_batch(scenarios, kernel=True))
    monkeypatch.setenv(kernels.THREADS_ENV, "2")
    assert kernels.threads() == 2
    threaded = run_batch(scenarios, kernel=True)
    assert _raw(threaded) == one
    # each layout's 5 replicas as 5 sub-batches (2 threads x SUB_BATCHES_PER_THREAD, at most one a replica)
    assert batch.SUB_BATCHES_PER_THREAD == 4
    assert [len({id(r.batch.arrays) for r in threaded[j:j + 5]}) for j in (0, 5)] == [5, 5]
    monkeypatch.setattr(batch, "SUB_BATCHES_PER_THREAD", 1)  # one each: sub-batches of 2 and 3
    threaded = run_batch(scenarios, kernel=True)
    assert _raw(threaded) == one
    assert [len({id(r.batch.arrays) for r in threaded[j:j + 5]}) for j in (0, 5)] == [2, 2]
    monkeypatch.setenv(kernels.THREADS_ENV, "0")
    with pytest.raises(ValueError, match="TESTBED_BATCH_THREADS='0'"):
        kernels.threads()


def test_large_trace_arrays_are_populated_mappings():
    import mmap  # noqa: PLC0415

    from channel.arrays import POPULATE_BYTES  # noqa: PLC0415
    from testbed.engines.batch import _trace_array  # noqa: PLC0415

    big = _trace_array((4, 5, POPULATE_BYTES // 16), np.int16)  # 2.5 x the threshold
    assert big.shape == (4, 5, POPULATE_BYTES // 16) and big.dtype == np.int16 and big.flags.writeable
    big[3, 4, -1] = -7
    assert int(big[3, 4, -1]) == -7
    owner = big
    while isinstance(owner, np.ndarray):
        owner = owner.base
    owner = getattr(owner, "obj", owner)  # a memoryview of the mapping
    assert isinstance(owner, mmap.mmap) == hasattr(mmap, "MAP_POPULATE")
    small = _trace_array((2, 3), float)
    assert small.shape == (2, 3) and small.base is None
