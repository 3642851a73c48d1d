"""Ploeg et al. 2011's CACC (vehicles/ploeg.py) with numbers: the equilibrium r + h v, one Euler step of
u, the actuator lag, the degraded mode (larger h, the sensor's acceleration estimate), the
platoon's settled gap and string stability on the perturbation."""

from __future__ import annotations

import math

import pytest

from testbed.common.metrics import compute_metrics
from testbed.config.scenario import load_scenario
from testbed.engines.batch import run_batch
from testbed.engines.inprocess import run_inprocess
from vehicles.ploeg import PloegParams, ploeg_step

P = PloegParams()
DT = 0.1


def step(v, s_fgap, v_leader, *, fresh=True, accel=0.0, leader_accel=0.0, memory=(0.0, math.nan, 0.0), p=P):
    return ploeg_step(v, s_fgap, v_leader, p, DT, {"accel_mps2": accel, "v2x_fresh": fresh,
                                                   "leader_accel_mps2": leader_accel if fresh else math.nan,
                                                   "memory": memory})


def test_the_equilibrium_is_standstill_gap_plus_time_gap():
    t = step(20.0, 2.0 + 0.7 * 20.0, 20.0)
    assert t.spacing_error_m == pytest.approx(0.0, abs=1e-12)
    assert t.desired_accel_mps2 == 0.0 and t.speed_next_mps == 20.0 and t.bound == "ploeg"


def test_one_euler_step_of_the_controller_state():
    u0, e, la = 0.3, 1.5, -0.4
    t = step(20.0, 2.0 + 14.0 + e, 20.5, accel=0.2, leader_accel=la, memory=(u0, 20.4, 0.0))
    e_dot = 20.5 - 20.0 - 0.7 * 0.2
    u1 = u0 + DT * (-u0 + 0.2 * e + 0.7 * e_dot + la) / 0.7
    assert t.memory[0] == pytest.approx(u1) and t.desired_accel_mps2 == pytest.approx(u1)
    # the lag: a' = u + (a - u) exp(-dt / tau)
    assert t.speed_next_mps == pytest.approx(20.0 + (u1 + (0.2 - u1) * math.exp(-1.0)) * DT)
    euler = step(20.0, 2.0 + 14.0 + e, 20.5, accel=0.2, leader_accel=la, memory=(u0, 20.4, 0.0),
                 p=PloegParams(lag="euler"))
    assert euler.speed_next_mps == pytest.approx(20.0 + u1 * DT)  # dt = tau: Euler's lag is no lag


def test_degraded_without_v2x_larger_time_gap_and_estimated_leader_acceleration():
    t = step(20.0, 2.0 + 1.5 * 20.0, 19.5, fresh=False, memory=(0.0, 20.0, 0.0))
    raw = (19.5 - 20.0) / DT
    est = 0.0 + DT / (0.5 + DT) * (raw - 0.0)
    assert t.bound == "ploeg_degraded" and t.v2x_fallback == 1.0
    assert t.spacing_error_m == pytest.approx(0.0, abs=1e-12)  # e with h = 1.5 s
    assert t.leader_accel_mps2 == pytest.approx(est) and t.memory[2] == pytest.approx(est)
    zero = step(20.0, 32.0, 19.5, fresh=False, memory=(0.0, 20.0, 0.0), p=PloegParams(degraded_leader_accel="zero"))
    assert zero.leader_accel_mps2 == 0.0


def test_far_from_the_leader_the_cruise_controller_caps_the_command():
    t = step(20.0, 120.0, 20.0)  # e = 104 m: Ploeg's u grows, cruise k (v_des - v) = 5 caps, 2.5 bounds
    assert t.bound == "accel_limit" and t.desired_accel_mps2 == 2.5
    t = step(24.5, 2.0 + 0.7 * 24.5 + 30.0, 24.5, memory=(1.0, 24.5, 0.0))
    assert t.bound == "cruise" and t.desired_accel_mps2 == pytest.approx(1.0 * (25.0 - 24.5))


def test_ploeg_platoon_settles_at_r_plus_h_v_plus_the_beacons_age_and_batch_equals_inprocess():
    s = load_scenario("ploeg-platoon")
    a, b = run_inprocess(s), run_batch([s])[0]
    assert compute_metrics(a)["platoon"]["collisions"] == 0
    for vid in ("cav1", "cav2", "cav3", "cav4"):
        # the 100 ms old beacon, not extrapolated, places the predecessor 2 m behind at 20 m/s
        assert a.traces[vid].gap_m[-1] == pytest.approx(2.0 + 0.7 * 20.0 + 0.1 * 20.0, abs=0.01)
        assert a.traces[vid].speed_mps == b.traces[vid].speed_mps


def test_string_stable_on_the_perturbation_at_h_0_7_s():
    sets = [f"vehicles.cav{i}.controller={{model: ploeg}}" for i in range(1, 5)]
    m = compute_metrics(run_inprocess(load_scenario("paper-perturbation", sets)))["platoon"]
    assert m["collisions"] == 0 and m["string_stability"]["stable"]
    assert all(r < 0.95 for r in m["string_stability"]["speed_peak_ratio"])


def test_a_blackout_degrades_without_collision():
    s = load_scenario("ploeg-platoon", ["duration_s=120", "channel.default.pdr={kind: constant, value: 0.0}"])
    a = run_inprocess(s)
    assert compute_metrics(a)["platoon"]["collisions"] == 0
    tr = a.traces["cav3"]
    assert set(tr.internals["v2x_fallback"]) == {1.0}
    assert tr.gap_m[-1] == pytest.approx(2.0 + 1.5 * 15.0, abs=0.5)  # at 120 s the leader drives 15 m/s


def test_an_unstable_euler_lag_is_refused_naming_the_field():
    # 1 - dt / tau < -1 makes the acceleration oscillate and grow: such a tau is refused at that step
    from testbed.config.scenario import ScenarioError, load_scenario

    sets = ["vehicles.*.controller.model=ploeg", "vehicles.*.controller.lag=euler"]
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper-platoon", [*sets, "vehicles.cav2.controller.actuator_lag_s=0.0499"])
    assert any(p.startswith("vehicles.cav2.controller.actuator_lag_s: the euler lag is unstable") for p in err.value.problems)
    assert len(err.value.problems) == 1
    load_scenario("paper-platoon", [*sets, "vehicles.*.controller.actuator_lag_s=0.05"])  # dt / tau = 2: not growing
    load_scenario("paper-platoon", ["vehicles.*.controller.model=ploeg", "vehicles.*.controller.actuator_lag_s=0.001"])
