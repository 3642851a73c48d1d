"""Physics through the in-process engine: stopping short of a stopped vehicle, the free road,
two-phase stepping, determinism. Scenarios are built as raw mappings, as a user's YAML would be."""

import math

import numpy as np
import pytest

from testbed.common.metrics import compute_metrics
from testbed.config.scenario import scenario_from_raw
from testbed.engines.inprocess import run_inprocess

CAV = {"role": "cav", "length_m": 5.0, "controller": {"model": "iadm"}, "sensor": {"range_m": 150},
       "v2x": {"range_m": 300}}


def scenario(vehicles, duration_s=120.0, **extra):
    return scenario_from_raw({"name": "t", "step_s": 0.1, "duration_s": duration_s,
                              "vehicles": vehicles, **extra})


def stopped(x):
    return {"id": "obstacle", "role": "scripted", "initial_position_m": x, "initial_speed_mps": 0.0,
            "controller": {"model": "scripted"}}


@pytest.mark.parametrize("speed", [10.0, 20.0, 25.0])
def test_iadm_approaching_a_stopped_vehicle_stops_one_standstill_gap_short(speed):
    cav = {**CAV, "id": "cav1", "initial_position_m": 0.0, "initial_speed_mps": speed}
    r = run_inprocess(scenario([stopped(250.0), cav]))
    gap = np.asarray(r.traces["cav1"].gap_m)
    v = np.asarray(r.traces["cav1"].speed_mps)
    assert gap.min() > 0.0, "collided"
    assert v[-1] == pytest.approx(0.0, abs=1e-6)
    assert gap[-1] == pytest.approx(2.0, abs=0.05)  # s0 = 2 m
    assert gap.min() >= 2.0 - 0.05  # never closer than s0 on the way


@pytest.mark.parametrize("speed", [10.0, 20.0, 25.0])
def test_idm_as_written_stops_without_collision_but_inside_s0(speed):
    # Eq. 32 stepped at 0.1 s with T = 0.1 s brakes late and hard; the speed floor at 0 leaves the
    # vehicle short of s0 (docs/model.md reports it). It must still never collide.
    cav = {**CAV, "id": "cav1", "initial_position_m": 0.0, "initial_speed_mps": speed,
           "controller": {"model": "idm"}}
    r = run_inprocess(scenario([stopped(250.0), cav]))
    gap = np.asarray(r.traces["cav1"].gap_m)
    assert gap.min() > 0.5 and r.traces["cav1"].speed_mps[-1] == 0.0
    assert gap[-1] < 2.0


def test_iadm_deceleration_bound_alternative_keeps_b_max_and_still_stops():
    def run(**controller):
        cav = {**CAV, "id": "cav1", "initial_position_m": 0.0, "initial_speed_mps": 20.0,
               "controller": {"model": "iadm", **controller}}
        r = run_inprocess(scenario([stopped(250.0), cav]))
        return compute_metrics(r)["vehicles"]["cav1"], r.traces["cav1"].gap_m[-1]

    as_written, _ = run()
    bounded, final_gap = run(decel_limit="b_max")
    assert as_written["max_abs_accel_mps2"] > 1.5  # eq. 11 alone does not bound deceleration
    assert bounded["max_abs_accel_mps2"] <= 1.5 + 1e-9
    assert not bounded["collided"] and final_gap == pytest.approx(2.0, abs=0.05)


def test_free_road_converges_to_free_flow_speed():
    cav = {**CAV, "id": "cav1", "initial_position_m": 0.0, "initial_speed_mps": 5.0}
    r = run_inprocess(scenario([cav], duration_s=60.0))
    v = np.asarray(r.traces["cav1"].speed_mps)
    assert np.all(np.diff(v) >= 0) and np.all(v <= 25.0)
    assert v[-1] == pytest.approx(25.0, abs=1e-6)
    assert set(r.traces["cav1"].source) == {"free"}
    # eq. 1 with nothing detected: s_fgap = min(s_sens, s_comm) = 150 m
    assert r.traces["cav1"].internals["s_fgap_m"][0] == 150.0


def test_ideal_link_delays_beacons_by_100_ms():
    lead = {"id": "lead", "role": "scripted", "initial_position_m": 50.0, "initial_speed_mps": 15.0,
            "controller": {"model": "scripted"}}
    cav = {**CAV, "id": "cav1", "initial_position_m": 0.0, "initial_speed_mps": 15.0}
    r = run_inprocess(scenario([lead, cav], duration_s=2.0))
    src = r.traces["cav1"].source
    assert src[0] == "sensor" and set(src[1:]) == {"v2x"}  # the first beacon lands at 0.1 s
    stats = r.links[("lead", "cav1")].stats().to_json()
    assert stats["sent"] == 21 and stats["latency_s"]["max"] == pytest.approx(0.1)


def test_two_phase_step_does_not_depend_on_vehicle_order(tmp_path):
    from testbed.config.scenario import load_scenario

    s = load_scenario("paper-platoon", ["duration_s=30"])
    raw = s.model_dump(mode="json")
    raw["vehicles"] = list(reversed(raw["vehicles"]))
    a = run_inprocess(s)
    b = run_inprocess(scenario_from_raw(raw))
    for vid in a.traces:
        assert a.traces[vid].position_m == b.traces[vid].position_m
        assert a.traces[vid].speed_mps == b.traces[vid].speed_mps


def test_same_seed_same_numbers_with_noisy_sensors():
    from testbed.config.scenario import load_scenario

    ov = ["vehicles.*.sensor.gap_noise_std_m=0.3", "vehicles.*.fusion.policy=sensor_first",
          "duration_s=20"]
    a = run_inprocess(load_scenario("paper-platoon", ov))
    b = run_inprocess(load_scenario("paper-platoon", ov))
    c = run_inprocess(load_scenario("paper-platoon", ov + ["seed=1"]))
    assert a.traces["cav3"].speed_mps == b.traces["cav3"].speed_mps
    assert a.traces["cav3"].speed_mps != c.traces["cav3"].speed_mps


def test_paper_platoon_metrics_are_consistent():
    from testbed.config.scenario import load_scenario

    r = run_inprocess(load_scenario("paper-platoon"))
    m = compute_metrics(r)
    p = m["platoon"]
    # eq. 33 recomputed by hand from the traces
    ref = np.asarray(r.traces["cav1"].speed_mps)
    l1 = sum(np.abs(ref - np.asarray(r.traces[j].speed_mps)).sum() for j in ("cav2", "cav3", "cav4"))
    l2 = sum(math.sqrt(((ref - np.asarray(r.traces[j].speed_mps)) ** 2).sum()) for j in ("cav2", "cav3", "cav4"))
    assert p["speed_error_l1"] == pytest.approx(l1, rel=1e-12)
    assert p["speed_error_l2"] == pytest.approx(l2, rel=1e-12)
    assert p["collisions"] == 0 and p["min_gap_m"] > 2.0
    for vid in ("cav1", "cav2", "cav3", "cav4"):
        tbs = m["vehicles"][vid]["time_by_source_s"]
        assert sum(tbs.values()) == pytest.approx(200.0)
        assert tbs["sensor"] == pytest.approx(0.1) and tbs["v2x"] == pytest.approx(199.9)
