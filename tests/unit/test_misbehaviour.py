"""Misbehaviour detection (vehicles/misbehaviour.py): each check with numbers, the trust, honest runs
never distrusted, and an attack detected with the fusion falling back to the sensor (in process)."""

from __future__ import annotations

import math

import pytest

from testbed.bus import messages as M
from testbed.common.metrics import compute_metrics, platoon_ttc_exposure_s
from testbed.config.scenario import builtin_names, load_scenario
from testbed.engines.inprocess import run_inprocess
from vehicles import misbehaviour as mb
from vehicles.misbehaviour import Detection, DetectorState, MisbehaviourParams, Own, Verdict
from vehicles.perception import NO_READING, Beacon, SensorReading

P = MisbehaviourParams(enabled=True)
DT = 0.1
OWN = Own(position_m=0.0, dt_s=DT, sensor_range_m=150.0, association_tol_m=2.0, timeout_s=0.5)


def beacon(seq=10, t=1.0, x=30.0, v=20.0, a=0.0, sender="cav1", length=5.0):
    return Beacon(sender, seq, t, x, v, a, length)


def run_step(store, reading=NO_READING, state=DetectorState(), t=1.0, own=OWN, p=P):
    return mb.step(state, p, store, reading, own, t)


def flags_after(prev: Beacon, new: Beacon, reading=None):
    """The flags of ``new`` after ``prev`` was seen one step before (reading: the radar at ``new``)."""
    s1, _ = run_step({prev.sender: prev}, SensorReading(True, prev.position_m - 5.0, prev.speed_mps),
                     t=prev.gen_time_s)
    reading = SensorReading(True, new.position_m - 5.0, new.speed_mps) if reading is None else reading
    _, d = run_step({new.sender: new}, reading, s1, t=new.gen_time_s)
    return d.verdicts[0].flags


def test_consistent_beacons_pass_every_check():
    assert flags_after(beacon(), beacon(11, 1.1, 32.0, 20.0)) == ()


def test_position_jump_beyond_tolerance_is_flagged():
    # expected dx = 20 m/s x 0.1 s = 2 m; tolerance 1 m + 10 x 0.01 / 4 = 1.025 m
    assert flags_after(beacon(), beacon(11, 1.1, 33.0, 20.0)) == ()  # off by 1.0 m
    assert "position_jump" in flags_after(beacon(), beacon(11, 1.1, 33.1, 20.0), SensorReading(True, 28.1, 20.0))


def test_speed_jump_beyond_max_accel_is_flagged():
    # |dv| may be 10 m/s2 x 0.1 s + 0.5 = 1.5 m/s
    prev = beacon(v=20.0)
    assert "speed_jump" not in flags_after(prev, beacon(11, 1.1, 32.07, 21.4))
    assert "speed_jump" in flags_after(prev, beacon(11, 1.1, 32.08, 21.6))


def test_speed_and_accel_bounds():
    seen = SensorReading(True, 25.0, 71.0)
    _, d = run_step({"cav1": beacon(v=71.0, a=-10.5)}, seen)
    assert d.verdicts[0].flags == ("speed_bound", "accel_bound")
    _, d = run_step({"cav1": beacon(v=-0.6)}, SensorReading(True, 25.0, 0.0))
    assert d.verdicts[0].flags == ("speed_bound",)
    _, d = run_step({"cav1": beacon(v=70.0, a=10.0)}, SensorReading(True, 25.0, 70.0))
    assert d.verdicts[0].flags == ()


def test_beacon_rate_checks():
    prev = beacon()
    assert "beacon_rate" in flags_after(prev, beacon(15, 1.1, 32.0))  # 5 beacons in one step
    assert "beacon_rate" in flags_after(prev, beacon(11, 1.05, 31.0))  # half a step later
    assert "beacon_rate" in flags_after(prev, beacon(10, 1.1, 32.0))  # the same sequence number again
    assert "beacon_rate" not in flags_after(prev, beacon(13, 1.3, 36.0))  # two lost: 3 steps, 3 numbers
    _, d = run_step({"cav1": beacon(t=1.2)}, t=1.0)  # generated in the future
    assert "beacon_rate" in d.verdicts[0].flags


def test_sensor_vs_v2x_gap_and_speed():
    b = beacon(x=30.0, v=20.0)  # claims a gap of 25 m now (no age)
    cases = {
        SensorReading(True, 25.9, 20.0): (),  # within 1 m
        SensorReading(True, 26.1, 20.0): ("sensor_gap",),  # 1.1 m: the fusion would follow the claim
        SensorReading(True, 23.9, 20.0): ("sensor_gap",),  # the claim is 1.1 m farther... than sensed: closer
        SensorReading(True, 28.0, 20.0): ("sensor_gap",),  # a claimed vehicle 3 m closer than any sensed
        SensorReading(True, 20.0, 20.0): (),  # 5 m closer: perhaps a vehicle without V2X in between
        SensorReading(True, 25.0, 21.1): ("sensor_speed",),  # 1.1 m/s off
        SensorReading(True, 25.0, 20.9): (),
        NO_READING: (),  # nothing seen: perhaps a reading that came too late (real time)
    }
    for reading, want in cases.items():
        _, d = run_step({"cav1": b}, reading)
        assert d.verdicts[0].flags == want, reading
    strict = MisbehaviourParams(enabled=True, sensor_unseen=True)  # a claim inside the radar's 150 m it does not see
    assert run_step({"cav1": b}, NO_READING, p=strict)[1].verdicts[0].flags == ("sensor_gap",)
    assert run_step({"cav1": beacon(x=154.5)}, NO_READING, p=strict)[1].verdicts[0].flags == ()  # 149.5 m: at the range


def test_sensor_check_allows_for_age_and_noise():
    # a beacon 0.4 s old, extrapolated at its 20 m/s: claims 25 + 8 = 33 m; tolerance 1 + 0.5 x 10 x 0.16 = 1.8 m
    b = beacon(t=0.6, x=30.0, v=20.0)
    assert run_step({"cav1": b}, SensorReading(True, 34.7, 20.0))[1].verdicts[0].flags == ()
    assert run_step({"cav1": b}, SensorReading(True, 34.9, 20.0))[1].verdicts[0].flags == ("sensor_gap",)
    noisy = Own(0.0, DT, 150.0, gap_noise_std_m=0.5, association_tol_m=2.0, timeout_s=0.5)  # + 4 x 0.5 m
    assert run_step({"cav1": beacon()}, SensorReading(True, 27.9, 20.0), own=noisy)[1].verdicts[0].flags == ()


def test_only_new_beacons_are_checked_and_only_the_nearest_against_the_sensor():
    near, far = beacon(sender="cav1", x=30.0), beacon(sender="lead", x=60.0)
    s1, d1 = run_step({"cav1": near, "lead": far}, SensorReading(True, 25.0, 20.0))
    assert [v.sender for v in d1.verdicts] == ["cav1", "lead"] and all(v.flags == () for v in d1.verdicts)
    _, d2 = run_step({"cav1": near, "lead": far}, SensorReading(True, 25.0, 20.0), s1, t=1.1)
    assert d2.verdicts == ()  # nothing new in the store


def test_trust_falls_per_failed_check_and_recovers_slowly():
    state, t = DetectorState(), 1.0
    trusts, distrusted = [], []
    # 3 beacons claiming 10 m closer than the radar sees, then 30 consistent ones
    for k in range(33):
        t = 1.0 + k * DT
        x = 30.0 + 20.0 * k * DT
        claimed = x - 10.0 if k < 3 else x
        state, d = run_step({"cav1": beacon(10 + k, t, claimed)}, SensorReading(True, x - 5.0, 20.0), state, t)
        trusts.append(round(state.get("cav1").trust, 9))
        distrusted.append(d.distrusted)
    # k=0: sensor_gap (0.7); k=1, 2: sensor_gap (0.4, 0.1); k=3: the 10 m jump back (position_jump): 0.0
    assert trusts[:4] == [0.7, 0.4, 0.1, 0.0]
    assert trusts[4] == 0.02 and trusts[28] == 0.5  # + 0.02 per clean beacon
    assert distrusted[0] == () and distrusted[1] == ("cav1",) and distrusted[27] == ("cav1",) and distrusted[28] == ()
    assert state.get("cav1").beacons == 33 and state.get("cav1").failed == 4


def test_params_are_checked():
    with pytest.raises(ValueError, match="trust_penalty"):
        MisbehaviourParams(trust_penalty=1.5)
    with pytest.raises(ValueError, match="max_accel_mps2"):
        MisbehaviourParams(max_accel_mps2=0)


def test_state_message_carries_the_detection():
    det = Detection((Verdict("cav1", 30.1, ("sensor_gap", "position_jump"), True),), ("cav1",))
    m = M.State("cav2", 3, 0.3, 1.0, 2.0, 0.0, "sensor", "acc", {}, detection=det)
    assert M.decode_state(M.encode_state(m), {"cav1", "cav2"}) == m
    bad = M.encode_state(m).replace(b'"sensor_gap","position_jump"', b'"position_jump","sensor_gap"')
    assert M.decode_state(bad, {"cav1", "cav2"}) is None  # detectors out of order
    assert M.decode_state(M.encode_state(m), {"cav2"}) is None  # an unknown sender
    import orjson

    assert M.detection_of(orjson.loads(M.encode_state(m)), {"cav1", "cav2"}) == det  # a recording's record
    assert M.detection_of({"detection": {"verdicts": 3, "distrusted": []}}, {"cav1"}) is None
    assert M.detection_of({}, {"cav1"}) is None


@pytest.mark.parametrize("name", builtin_names())
def test_honest_runs_are_never_flagged(name):
    """Every built-in scenario with detection on in every vehicle: no check fails on an honest beacon
    (attack-demo without its attack)."""
    s = load_scenario(name, ["vehicles.*.misbehaviour.enabled=true", "attackers=[]"])
    m = compute_metrics(run_inprocess(s))
    assert m["attacks"] == []
    for det, c in m["misbehaviour"]["total"].items():
        assert c["fp"] == 0 and c["tp"] == 0 and c["fn"] == 0, det
        assert c["fpr"] in (0.0, None)


def _attacked(offset_m: float, detection: bool, model: str = "idm"):
    s = load_scenario("paper-platoon", [f"vehicles.*.controller.model={model}",
        f"attackers=[{{kind: constant_position_offset, vehicle: cav1, offset_m: {offset_m}, from_s: 30, until_s: 60}}]",
        f"vehicles.*.misbehaviour.enabled={str(detection).lower()}", "duration_s=80"])
    r = run_inprocess(s)
    return r, compute_metrics(r)


def test_attack_detected_fusion_falls_back_to_the_sensor_and_its_effect():
    """cav1 claims 10 m closer than it is from 30 s to 60 s (IDM platoon): cav2 detects it at once,
    distrusts it and follows its radar; without detection cav2 brakes for a gap that is not there."""
    r_off, m_off = _attacked(-10.0, False)
    r_on, m_on = _attacked(-10.0, True)
    assert m_off["attacks"] == [{"kind": "constant_position_offset", "attacker": "cav1", "from_s": 30.0,
                                 "until_s": 60.0, "params": {"offset_m": -10.0}}]
    assert "misbehaviour" in m_off and m_off["misbehaviour"]["vehicles"] == {}  # recorded, nobody detects
    trust = m_on["misbehaviour"]["vehicles"]["cav2"]["trust"]
    assert trust["tp"] == 300 and trust["fn"] == 0 and trust["tpr"] == 1.0  # every beacon from 30 s to 60 s
    assert trust["time_to_detect_s"] == {"0": 0.1}  # the first attacked beacon arrives 0.1 s late
    assert m_on["misbehaviour"]["vehicles"]["cav2"]["sensor_gap"]["tp"] == 300
    # after the attack, trust recovers by 0.02 per beacon: 25 honest beacons still distrusted, no more
    assert trust["fp"] == 25
    src = r_on.traces["cav2"].source
    t = r_on.times_s
    on_sensor = [t[k] for k in range(len(t)) if src[k] == "sensor" and t[k] > 1.0]  # (no beacon yet at t = 0)
    assert on_sensor[0] == pytest.approx(30.1) and len(on_sensor) == 300 + 25
    assert r_off.traces["cav2"].source[400] == "v2x"
    # the effect (IDM): without detection cav2 brakes for a gap 10 m shorter than it is and its
    # followers close in: their min gap falls from 5.6 m to 3.2 m and TTC < 3 s for 0.4 vehicle-s
    assert m_off["vehicles"]["cav3"]["min_gap_m"] == pytest.approx(3.177, abs=0.01)
    assert m_on["vehicles"]["cav3"]["min_gap_m"] == pytest.approx(5.639, abs=0.01)
    assert platoon_ttc_exposure_s(r_off) == pytest.approx(0.4) and platoon_ttc_exposure_s(r_on) == 0.0
    # the honest vehicles farther ahead are never distrusted by anyone
    for rx, per in m_on["misbehaviour"]["vehicles"].items():
        assert per["trust"]["fp"] == (25 if rx == "cav2" else 0), rx


def test_detection_off_changes_no_number():
    s = load_scenario("paper-platoon", ["duration_s=40"])
    on = load_scenario("paper-platoon", ["duration_s=40", "vehicles.*.misbehaviour.enabled=true"])
    a, b = run_inprocess(s), run_inprocess(on)
    for vid in a.traces:
        assert a.traces[vid].speed_mps == b.traces[vid].speed_mps
        assert a.traces[vid].source == b.traces[vid].source
    assert all(d is None for d in a.traces["cav2"].detection)
    assert all(isinstance(d, Detection) for d in b.traces["cav2"].detection)
    assert "misbehaviour" not in compute_metrics(a) and "attacks" not in compute_metrics(a)
    assert math.isfinite(compute_metrics(b)["platoon"]["speed_error_l1"])


def test_trajectories_carry_the_detection_columns(tmp_path):
    from testbed.common.rundir import write_run

    r, m = _attacked(-10.0, True)
    write_run(r, m, tmp_path)
    lines = (tmp_path / "trajectories.csv").read_text().splitlines()
    assert lines[0] == "t_s,vehicle,position_m,speed_mps,accel_mps2,gap_m,source,flagged,distrusted"
    row = next(line for line in lines if line.startswith("30.1,cav2,"))
    assert row.endswith(",sensor,cav1:sensor_gap+position_jump,cav1")
    import pyarrow.parquet as pq

    t = pq.read_table(tmp_path / "trajectories.parquet").to_pylist()
    got = next(x for x in t if x["step"] == 301 and x["vehicle"] == "cav2")
    assert (got["flagged"], got["distrusted"]) == ("cav1:sensor_gap+position_jump", "cav1")
    r_off, m_off = _attacked(-10.0, False)
    write_run(r_off, m_off, tmp_path / "off")
    assert (tmp_path / "off" / "trajectories.csv").read_text().splitlines()[0].endswith(",gap_m,source")
