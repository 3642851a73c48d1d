"""SUMO's CACC (vehicles/cacc.py) with numbers: the speed-form gap law and its modes, cruise and the
1.5/2 s hysteresis, the per-step scaling below 0.1 s, the ACC fallback without fresh V2X (recorded,
and an event of the recording), string stability at a time gap of 1.0 s, a mixed platoon of every
model in both engines."""

from __future__ import annotations

import orjson
import pytest

from testbed.common.metrics import compute_metrics
from testbed.config.scenario import load_scenario
from testbed.engines.batch import run_batch
from testbed.engines.inprocess import run_inprocess
from testbed.record.derive import EventDeriver
from testbed.record.topics import Record
from vehicles.acc import ACCParams, acc_step
from vehicles.cacc import CACCParams, cacc_step

P = CACCParams()
DT = 0.1


def step(v, s_fgap, v_leader, *, fresh=True, accel=0.0, mode=1.0, p=P, dt=DT):
    return cacc_step(v, s_fgap, v_leader, p, dt, {"v2x_fresh": fresh, "accel_mps2": accel, "memory": (mode,)})


def test_gap_mode_near_the_desired_gap_uses_0_45_and_0_0125_per_step():
    v = 24.95  # |v - v_des| < 0.1 needs v_des - v < 0.1
    t = step(v, 2.5 + 1.0 * v + 0.1, v + 0.2, accel=0.3)
    e_dot = 0.2 - 1.0 * 0.3
    assert t.bound == "cacc_gap" and t.spacing_error_m == pytest.approx(0.1)
    assert t.speed_next_mps == pytest.approx(v + 0.45 * 0.1 + 0.0125 * e_dot)


def test_the_equilibrium_is_min_gap_plus_time_gap():
    t = step(20.0, 2.5 + 20.0, 20.0)
    assert t.spacing_error_m == pytest.approx(0.0, abs=1e-12) and t.speed_next_mps == pytest.approx(20.0)


def test_gap_closing_and_collision_avoidance_gains():
    far = step(20.0, 2.5 + 20.0 + 5.0, 20.0)
    assert far.bound == "cacc_gap_closing" and far.speed_next_mps == pytest.approx(20.0 + 0.005 * 5.0)
    near = step(20.0, 2.5 + 20.0 - 1.0, 20.0)
    assert near.bound == "cacc_collision_avoidance" and near.speed_next_mps == pytest.approx(20.0 - 0.45)


@pytest.mark.parametrize("gap2pred, mode, want", [
    (41.0, 1.0, 0.0),   # time gap 2.05 s > 2 and e = 21 m > 1.66 m: cruise
    (29.0, 0.0, 1.0),   # 1.45 s < 1.5: gap control
    (35.0, 0.0, 0.0), (35.0, 1.0, 1.0)])  # 1.75 s: the mode of the step before
def test_cruise_and_gap_control_switch_at_2_and_1_5_s(gap2pred, mode, want):
    t = step(20.0, 2.5 + gap2pred, 20.0, mode=mode)
    assert t.memory == (want,)
    if want == 0.0:
        assert t.bound == "cruise" and t.speed_next_mps == pytest.approx(20.0 - 0.4 * (20.0 - 25.0) * DT)
    else:
        assert t.bound.startswith("cacc_")


def test_below_a_tenth_of_a_second_the_per_step_law_is_scaled_by_10_dt():
    t1 = step(20.0, 2.5 + 20.0 + 5.0, 20.0, dt=0.1)
    t05 = step(20.0, 2.5 + 20.0 + 5.0, 20.0, dt=0.05)
    assert t05.speed_next_mps - 20.0 == pytest.approx(0.5 * (t1.speed_next_mps - 20.0))
    t2 = step(20.0, 2.5 + 20.0 + 5.0, 20.0, dt=0.2)  # above 0.1 s: not scaled (SUMO)
    assert t2.speed_next_mps == pytest.approx(t1.speed_next_mps)


def test_without_fresh_v2x_it_runs_sumos_acc_law_at_its_acc_time_gap():
    p = CACCParams(acc_time_gap_s=1.4)
    t = step(20.0, 2.5 + 26.0, 19.0, fresh=False, p=p)
    acc = acc_step(20.0, 2.5 + 26.0, 19.0, ACCParams(time_gap_s=1.4), DT, {"memory": (1.0,)})
    assert t.bound == "acc_fallback" and t.v2x_fallback == 1.0
    assert t.desired_accel_mps2 == pytest.approx(acc.desired_accel_mps2)
    assert t.speed_next_mps == pytest.approx(acc.speed_next_mps)
    assert step(20.0, 2.5 + 26.0, 19.0, fresh=True, p=p).v2x_fallback == 0.0


def _sets(model, **kw):
    out = [f"vehicles.cav{i}.controller={{model: {model}}}" for i in range(1, 5)]
    return out + [f"{k}={v}" for k, v in kw.items()]


def test_string_stable_at_time_gap_1_s_on_the_perturbation():
    s = load_scenario("paper-perturbation", _sets("cacc") + ["channel.default.latency={kind: constant, value_s: 0.0}"])
    m = compute_metrics(run_inprocess(s))["platoon"]
    ratios = m["string_stability"]["speed_peak_ratio"]
    assert m["collisions"] == 0 and m["string_stability"]["stable"]
    assert all(r < 0.95 for r in ratios), ratios  # each vehicle's peak deviation below its predecessor's
    assert m["min_gap_m"] > 14.0


def test_cacc_platoon_runs_without_collision_at_the_laws_gap_and_batch_equals_inprocess():
    s = load_scenario("cacc-platoon")
    a, b = run_inprocess(s), run_batch([s])[0]
    assert compute_metrics(a)["platoon"]["collisions"] == 0
    for vid in ("cav1", "cav2", "cav3", "cav4"):
        assert a.traces[vid].gap_m[-1] == pytest.approx(2.5 + 1.0 * 20.0, abs=0.01)
        assert set(a.traces[vid].internals["v2x_fallback"]) == {0.0}  # V2X without delay: never stale
        assert a.traces[vid].speed_mps == b.traces[vid].speed_mps
        assert a.traces[vid].internals["v2x_fallback"] == b.traces[vid].internals["v2x_fallback"]


def test_a_v2x_blackout_falls_back_to_acc_visibly_and_the_recording_derives_the_events():
    s = load_scenario("cacc-platoon", ["duration_s=40", "channel.default.pdr={kind: constant, value: 0.0}"])
    a = run_inprocess(s)
    tr = a.traces["cav2"]
    assert set(tr.internals["v2x_fallback"]) == {1.0} and "acc_fallback" in set(tr.bound)
    assert compute_metrics(a)["platoon"]["collisions"] == 0
    # the recording's event derivation on the state records
    s2 = load_scenario("cacc-platoon", ["duration_s=2"])
    d = EventDeriver(s2)
    events = []
    for k, flag in enumerate([0.0, 0.0, 1.0, 1.0, 0.0]):
        st = {"vehicle": "cav2", "k": k, "t_s": k * 0.1, "position_m": 40.0 + k, "speed_mps": 15.0, "source": "v2x",
              "internals": {"v2x_fallback": flag}}
        events += [orjson.loads(r.data) for r in d.consume(Record("/state/cav2", "v2x.State", k, orjson.dumps(st)))]
    kinds = [(e["kind"], round(e["t_s"], 1)) for e in events]
    assert kinds == [("controller_fallback", 0.2), ("controller_resume", 0.4)]


def test_a_mixed_platoon_of_every_model_runs_alike_in_both_engines():
    models = ["iadm", "acc", "cacc", "ploeg"]
    s = load_scenario("lossy-v2x", [f"vehicles.cav{i + 1}.controller={{model: {m}}}" for i, m in enumerate(models)]
                      + ["duration_s=60"])
    a, b = run_inprocess(s), run_batch([s])[0]
    for vid in a.traces:
        assert a.traces[vid].speed_mps == b.traces[vid].speed_mps, vid
        assert a.traces[vid].bound == list(b.traces[vid].bound), vid
