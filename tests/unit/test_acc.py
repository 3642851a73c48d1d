"""SUMO's ACC (vehicles/acc.py) with numbers: the law's equilibrium, its gains, the 100/120 m mode
hysteresis, SUMO's safety cap, and a platoon settling at minGap + T v + d0."""

from __future__ import annotations

import pytest

from testbed.config.scenario import load_scenario
from testbed.engines.batch import run_batch
from testbed.engines.inprocess import run_inprocess
from vehicles.acc import ACCParams, acc_step

P = ACCParams()
DT = 0.1


def step(v, s_fgap, v_leader, mode=1.0, p=P, dt=DT):
    return acc_step(v, s_fgap, v_leader, p, dt, {"memory": (mode,)})


@pytest.mark.parametrize("v, d0", [(20.0, 0.0), (10.0, 2.0), (12.0, 75.0 / 12.0 - 5.0)])
def test_the_equilibrium_is_min_gap_plus_time_gap_plus_xiao_margin(v, d0):
    t = step(v, 2.5 + 1.0 * v + d0, v)
    assert t.spacing_error_m == pytest.approx(0.0, abs=1e-12)
    assert t.desired_accel_mps2 == pytest.approx(0.0, abs=1e-12) and t.speed_next_mps == pytest.approx(v)


def test_speed_control_is_the_gain_times_the_speed_error():
    t = step(20.0, 2.5 + 150.0, 20.0, mode=0.0)  # beyond 120 m
    assert t.bound == "speed_control" and t.desired_accel_mps2 == pytest.approx(-0.4 * (20.0 - 25.0))
    assert t.speed_next_mps == pytest.approx(20.2)


def test_gap_mode_uses_the_fine_gains_only_near_the_desired_gap_and_speed():
    near = step(24.95, 2.5 + 24.95 + 0.1, 24.95)  # |e| < 0.2 and |v - v_des| < 0.1
    assert near.bound == "gap_control" and near.desired_accel_mps2 == pytest.approx(0.23 * 0.1)
    closing = step(24.95, 2.5 + 24.95 + 0.3, 24.95)
    assert closing.bound == "gap_closing" and closing.desired_accel_mps2 == pytest.approx(0.04 * 0.3)
    ca = step(25.0, 2.5 + 25.0 - 0.3, 25.5)
    assert ca.bound == "collision_avoidance"
    assert ca.desired_accel_mps2 == pytest.approx(0.23 * 0.5 + 0.8 * -0.3)


@pytest.mark.parametrize("gap2pred, mode, want_mode", [
    (120.1, 1.0, 0.0), (99.9, 0.0, 1.0), (110.0, 0.0, 0.0), (110.0, 1.0, 1.0), (100.0, 1.0, 1.0),
    (120.0, 0.0, 0.0)])
def test_the_mode_switches_at_120_and_100_m_and_holds_in_between(gap2pred, mode, want_mode):
    t = step(24.0, 2.5 + gap2pred, 24.0, mode=mode)
    assert t.memory == (want_mode,)
    law = -0.4 * (24.0 - 25.0) if want_mode == 0.0 else 0.8 * 0.0 + 0.04 * (gap2pred - 24.0)
    assert t.desired_accel_mps2 == pytest.approx(law)


def test_sumos_safety_cap_binds_close_behind_a_slower_car():
    # found by search: 0.45 m past minGap at 4.65 m/s behind a car at 1.01 m/s
    t = step(4.6531976162823385, 2.9459798343211077, 1.0144236436644727, mode=0.0)
    assert t.bound == "safety_cap" and t.speed_next_mps == pytest.approx(t.v_safe_mps + 2.0)
    free = step(4.6531976162823385, 2.9459798343211077, 1.0144236436644727, mode=0.0,
                p=ACCParams(safety_cap="none"))
    assert free.bound == "collision_avoidance" and free.speed_next_mps > t.speed_next_mps  # the law brakes less


def test_no_leader_drives_to_the_desired_speed_within_the_acceleration():
    t = step(20.0, 150.0, None, mode=1.0)
    assert t.bound == "free" and t.speed_next_mps == pytest.approx(20.0 + 2.6 * 0.1)  # maxNextSpeed
    assert t.memory == (1.0,)  # the mode is kept
    assert step(24.9, 150.0, None).speed_next_mps == 25.0


def test_an_acc_platoon_settles_at_the_laws_gap_and_batch_equals_inprocess():
    sets = [f"vehicles.cav{i}.controller={{model: acc}}" for i in range(1, 5)]
    sets += ["channel.default.latency={kind: constant, value_s: 0.0}", "duration_s=300"]
    s = load_scenario("paper-platoon", sets)
    a = run_inprocess(s)
    for vid in ("cav1", "cav2", "cav3", "cav4"):
        tr = a.traces[vid]
        assert min(g for g in tr.gap_m if g == g) > 10.0
        assert tr.speed_mps[-1] == pytest.approx(20.0, abs=1e-3)
        assert tr.gap_m[-1] == pytest.approx(2.5 + 1.0 * 20.0, abs=0.05)  # d0 = 0 above 15 m/s
    b = run_batch([s])[0]
    assert all(a.traces[v].speed_mps == b.traces[v].speed_mps for v in a.traces)
