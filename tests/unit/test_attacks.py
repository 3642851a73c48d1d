"""Attacker models (vehicles/attacks.py): each kind's beacons, windows, determinism, scenario errors."""

from __future__ import annotations

import dataclasses
import math

import pytest

from testbed.config.scenario import ScenarioError, load_scenario, vehicle_specs
from vehicles import attacks
from vehicles.kinematics import KinState
from vehicles.perception import Beacon

ST = KinState(100.0, 20.0, 0.5)


def spec_with(*extra, seed_sets=()):
    sets = [f"attackers=[{', '.join(extra)}]"] + list(seed_sets)
    s = load_scenario("paper-platoon", sets)
    return s, {v.id: v for v in vehicle_specs(s)}


def sent(spec, t_s, state=ST, memory=None, store=None, seed=0, k=None):
    memory = attacks.initial_memory(spec, seed) if memory is None else memory
    return attacks.transmit(spec, state, round(t_s * 10) if k is None else k, t_s, memory, store or {})


@pytest.mark.parametrize("entry, field, value", [
    ("{kind: constant_position, vehicle: cav1, position_m: 42}", "position_m", 42.0),
    ("{kind: constant_position_offset, vehicle: cav1, offset_m: -7.5}", "position_m", 92.5),
    ("{kind: constant_speed, vehicle: cav1, speed_mps: 3}", "speed_mps", 3.0),
    ("{kind: constant_speed_offset, vehicle: cav1, offset_mps: -4}", "speed_mps", 16.0),
])
def test_constant_lies_change_only_their_field(entry, field, value):
    _, specs = spec_with(entry)
    out, _ = sent(specs["cav1"], 1.0)
    assert len(out) == 1
    b = out[0]
    assert getattr(b, field) == value
    honest = {"sender": "cav1", "seq": 10, "gen_time_s": 1.0, "position_m": 100.0, "speed_mps": 20.0,
              "accel_mps2": 0.5, "length_m": 5.0}
    assert {k: getattr(b, k) for k in honest if k != field} == {k: v for k, v in honest.items() if k != field}


def test_window_from_inclusive_until_exclusive():
    _, specs = spec_with("{kind: constant_position_offset, vehicle: cav1, offset_m: 10, from_s: 2, until_s: 3}")
    spec = specs["cav1"]
    assert [sent(spec, t)[0][0].position_m for t in (1.9, 2.0, 2.9, 3.0)] == [100.0, 110.0, 110.0, 100.0]
    assert sent(specs["cav2"], 2.5)[0][0].position_m == 100.0  # an honest vehicle is untouched
    assert attacks.malicious(list(specs.values()), "cav1", 2.0)
    assert not attacks.malicious(list(specs.values()), "cav1", 3.0)
    assert not attacks.malicious(list(specs.values()), "cav2", 2.5)


def test_eventual_stop_freezes_the_position_of_its_first_step():
    _, specs = spec_with("{kind: eventual_stop, vehicle: cav1, from_s: 5}")
    spec = specs["cav1"]
    mem = attacks.initial_memory(spec, 0)
    out, mem = sent(spec, 4.9, memory=mem)
    assert out[0].position_m == 100.0 and out[0].speed_mps == 20.0
    out, mem = sent(spec, 5.0, KinState(130.0, 20.0, 0.0), memory=mem)
    assert (out[0].position_m, out[0].speed_mps, out[0].accel_mps2) == (130.0, 0.0, 0.0)
    out, mem = sent(spec, 9.0, KinState(210.0, 20.0, 0.0), memory=mem)
    assert (out[0].position_m, out[0].speed_mps, out[0].accel_mps2) == (130.0, 0.0, 0.0)


def test_phantom_braking_reports_a_stop_at_the_given_rate():
    _, specs = spec_with("{kind: phantom_braking, vehicle: cav1, from_s: 1, accel_mps2: -5}")
    spec = specs["cav1"]
    mem = attacks.initial_memory(spec, 0)
    _, mem = sent(spec, 1.0, KinState(100.0, 20.0, 0.0), memory=mem)  # t0 = 1, p0 = 100, v0 = 20
    out, mem = sent(spec, 3.0, KinState(140.0, 20.0, 0.0), memory=mem)
    b = out[0]
    assert b.speed_mps == pytest.approx(10.0) and b.accel_mps2 == -5.0
    assert b.position_m == pytest.approx(100 + 20 * 2 - 0.5 * 5 * 4)  # 130
    out, mem = sent(spec, 9.0, KinState(260.0, 20.0, 0.0), memory=mem)  # stopped after 4 s, at 140 m
    assert (out[0].speed_mps, out[0].accel_mps2) == (0.0, 0.0)
    assert out[0].position_m == pytest.approx(140.0)


@pytest.mark.parametrize("entry, field, lo, hi", [
    ("{kind: random_position, vehicle: cav1, offset_min_m: -20, offset_max_m: 10}", "position_m", 80.0, 110.0),
    ("{kind: random_speed, vehicle: cav1, min_mps: 5, max_mps: 9}", "speed_mps", 5.0, 9.0),
])
def test_random_lies_are_in_range_and_the_same_for_a_seed(entry, field, lo, hi):
    _, specs = spec_with(entry)
    spec = specs["cav1"]

    def series(seed):
        mem, out = attacks.initial_memory(spec, seed), []
        for k in range(200):
            beacons, mem = attacks.transmit(spec, ST, k, k * 0.1, mem, {})
            out.append(getattr(beacons[0], field))
        return out

    a, b, c = series(0), series(0), series(1)
    assert a == b and a != c
    assert all(lo <= x < hi for x in a)
    assert max(a) - min(a) > 0.8 * (hi - lo)  # spread over the range


def test_replay_rebroadcasts_the_victims_old_beacon_unchanged_and_once():
    _, specs = spec_with("{kind: replay, vehicle: cav2, victim: cav1, delay_s: 1.0, from_s: 2}")
    spec = specs["cav2"]
    mem = attacks.initial_memory(spec, 0)
    replayed = []
    for k in range(40):
        t = k * 0.1
        store = {"cav1": Beacon("cav1", k - 1, t - 0.1, 500.0 + k, 20.0, 0.0, 5.0)} if k else {}
        out, mem = attacks.transmit(spec, ST, k, t, mem, store)
        assert out[-1].sender == "cav2" and out[-1].position_m == 100.0  # its own beacon last, honest
        replayed += [(k, b) for b in out[:-1]]
    assert replayed[0][0] == 20  # the window starts at 2 s
    k, b = replayed[0]
    assert b == Beacon("cav1", 9, pytest.approx(0.9), 510.0, 20.0, 0.0, 5.0)  # seen at 1.0 s = t - delay_s
    assert [b.seq for _, b in replayed] == list(range(9, 9 + len(replayed)))  # each once, in order
    specs_l = list(specs.values())
    assert attacks.malicious(specs_l, "cav1", 1.0) and not attacks.malicious(specs_l, "cav1", 0.9)
    assert not attacks.malicious(specs_l, "cav2", 3.0)


def test_sybil_places_fake_identities_behind_with_its_speed():
    _, specs = spec_with("{kind: sybil, vehicle: cav1, count: 3, spacing_m: 7, prefix: ghost, from_s: 1}")
    spec = specs["cav1"]
    assert sent(spec, 0.5)[0] == [sent(spec, 0.5)[0][0]] and len(sent(spec, 0.5)[0]) == 1
    out, _ = sent(spec, 1.0)
    assert [(b.sender, b.position_m, b.speed_mps, b.seq) for b in out] == [
        ("ghost1", 93.0, 20.0, 10), ("ghost2", 86.0, 20.0, 10), ("ghost3", 79.0, 20.0, 10), ("cav1", 100.0, 20.0, 10)]
    specs_l = list(specs.values())
    assert attacks.malicious(specs_l, "ghost2", 1.0) and not attacks.malicious(specs_l, "cav1", 1.0)
    assert attacks.identities(specs_l) == {"cav1": frozenset({"ghost1", "ghost2", "ghost3"})}


def test_flood_sends_copies_of_its_beacon_under_seqs_no_real_beacon_has():
    _, specs = spec_with("{kind: flood, vehicle: cav1, count: 3, from_s: 1, until_s: 2}",
                         "{kind: constant_position_offset, vehicle: cav1, offset_m: 4, from_s: 1.5}")
    spec = specs["cav1"]
    assert len(sent(spec, 0.9)[0]) == 1 and len(sent(spec, 2.0)[0]) == 1  # [from_s, until_s)
    out, _ = sent(spec, 1.0)
    own = out[-1]
    assert (own.sender, own.seq, own.position_m) == ("cav1", 10, 100.0)  # its own beacon last, unchanged
    base = attacks.FLOOD_SEQ_BASE + 10 * attacks.FLOOD_SEQ_STRIDE
    assert [b.seq for b in out[:-1]] == [base, base + 1, base + 2] == [attacks.flood_seq(10, j) for j in range(3)]
    assert all(b == dataclasses.replace(own, seq=b.seq) for b in out[:-1])  # the same claim, time and sender
    assert all(attacks.is_flood_copy(b) for b in out[:-1]) and not attacks.is_flood_copy(own)
    out, _ = sent(spec, 1.5)  # a copy of what the radio sends: the lie too
    assert [b.position_m for b in out] == [104.0] * 4
    # no copy's seq is another step's copy or any real seq (a real seq is the step: < 2^40)
    seqs = [b.seq for k in range(10, 20) for b in sent(spec, k / 10, k=k)[0]]
    assert len(set(seqs)) == len(seqs) == 40
    assert min(b for b in seqs if b >= attacks.FLOOD_SEQ_BASE) > 2**40 - 1
    specs_l = list(specs.values())
    assert attacks.malicious(specs_l, "cav1", 1.0) and not attacks.malicious(specs_l, "cav1", 0.9)
    assert not attacks.malicious(specs_l, "cav2", 1.0)
    assert attacks.identities(specs_l) == {}  # it claims no other id


def test_two_floods_of_one_vehicle_number_their_copies_on():
    _, specs = spec_with("{kind: flood, vehicle: cav1, count: 2}", "{kind: flood, vehicle: cav1, count: 1000}")
    out, _ = sent(specs["cav1"], 1.0)
    assert [b.seq for b in out[:-1]] == [attacks.flood_seq(10, j) for j in range(1002)]
    assert out[-2].seq < attacks.flood_seq(11, 0)


def test_flood_in_process_every_copy_takes_its_links_draws_and_nothing_changes():
    from testbed.engines.inprocess import run_inprocess

    base = run_inprocess(load_scenario("paper-platoon", ["duration_s=10"]))
    flood = "attackers=[{kind: flood, vehicle: cav2, count: 4, from_s: 2, until_s: 5}]"
    r = run_inprocess(load_scenario("paper-platoon", ["duration_s=10", flood]))
    for (a, b), link in r.links.items():
        want = base.links[(a, b)].stats()
        got = link.stats()
        extra = 4 * 30 if a == "cav2" else 0  # four copies per step of 2..5 s on each of its links
        assert (got.sent, got.delivered) == (want.sent + extra, want.delivered + extra), (a, b)
    assert all(r.traces[v].position_m == base.traces[v].position_m for v in r.traces)
    assert all(r.traces[v].speed_mps == base.traces[v].speed_mps for v in r.traces)


def test_jam_windows_and_delays_per_link():
    s, specs = spec_with("{kind: jam, from_s: 1, until_s: 2, links: [{sender: cav1, receiver: '*'}]}",
                         "{kind: jam, vehicle: cav4, from_s: 3, delay_s: 0.25}")
    assert all(not v.attacks for v in specs.values())  # an outsider: no vehicle carries it out
    assert s.link_model("cav1", "cav2").outages_s == ((1.0, 2.0),)
    assert s.link_model("cav2", "cav1").outages_s == ()
    assert s.jam_delays("cav3", "cav4") == ((3.0, attacks.math.inf, 0.25),)
    assert s.jam_delays("cav1", "cav2") == ()
    assert not attacks.malicious(list(specs.values()), "cav1", 1.5)


def test_jam_drops_and_delays_in_process():
    from testbed.engines.inprocess import run_inprocess

    s = load_scenario("paper-platoon", ["duration_s=10", "attackers=[{kind: jam, from_s: 2, until_s: 4, "
                                        "links: [{sender: cav1, receiver: cav2}]}, {kind: jam, from_s: 5, until_s: 6, "
                                        "delay_s: 0.2, links: [{sender: lead, receiver: cav1}]}]"])
    r = run_inprocess(s)
    jammed = r.links[("cav1", "cav2")].stats()
    assert (jammed.sent, jammed.lost_outage, jammed.delivered) == (101, 20, 81)
    assert r.links[("cav2", "cav1")].stats().lost_outage == 0
    delayed = r.links[("lead", "cav1")].stats()
    assert delayed.delivered == 101 and delayed.latency_s["max"] == pytest.approx(0.3)


@pytest.mark.parametrize("entry, message", [
    ("{kind: eventual_stop, vehicle: nobody}", "attackers.0.vehicle: unknown vehicle 'nobody'"),
    ("{kind: replay, vehicle: cav2, victim: nobody}", "attackers.0.victim: unknown vehicle 'nobody'"),
    ("{kind: replay, vehicle: cav2, victim: cav2}", "attackers.0.victim: an attacker cannot replay"),
    ("{kind: eventual_stop, vehicle: cav1, from_s: 5, until_s: 5}", "attackers.0.until_s: must be after from_s (5)"),
    ("{kind: random_speed, vehicle: cav1, min_mps: 9, max_mps: 5}", "attackers.0.max_mps: must be greater than min_mps"),
    ("{kind: random_position, vehicle: cav1, offset_min_m: 1, offset_max_m: 0}",
     "attackers.0.offset_max_m: must be greater than offset_min_m"),
    ("{kind: random_speed, vehicle: cav1, max_mps: 500}", "attackers.0.max_mps: Input should be less than or equal to 100"),
    ("{kind: phantom_braking, vehicle: cav1, accel_mps2: 3}", "attackers.0.accel_mps2: Input should be less than"),
    ("{kind: sybil, vehicle: cav1, prefix: cav, count: 2}", "attackers.0.prefix: the fake identities cav1, cav2"),
    ("{kind: jam, links: [{sender: cav9}]}", "attackers.0.links.0.sender: unknown vehicle 'cav9'"),
    ("{kind: flud, vehicle: cav1}", "attackers.0: Input tag 'flud' found using 'kind' does not match"),
    ("{kind: flood, vehicle: cav1, count: 0}", "attackers.0.count: Input should be greater than or equal to 1"),
    ("{kind: flood, vehicle: cav1, count: 1001}", "attackers.0.count: Input should be less than or equal to 1000"),
    ("{kind: flood, vehicle: nobody}", "attackers.0.vehicle: unknown vehicle 'nobody'"),
    ("{kind: flood, count: 3}", "attackers.0.vehicle: Field required"),
    ("{kind: flood, vehicle: cav1, from_s: 3, until_s: 2}", "attackers.0.until_s: must be after from_s (3)"),
])
def test_scenario_errors_name_the_field(entry, message):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", [f"attackers=[{entry}]"])
    assert any(message in p for p in exc.value.problems), exc.value.problems


def test_the_batch_engine_refuses_attackers():
    from testbed.engines.batch import BatchError, run_batch

    with pytest.raises(BatchError, match="attackers"):
        run_batch([load_scenario("attack-demo")])


def test_the_launcher_refuses_sybil_without_signing(tmp_path):
    from testbed.engines.lockstep import LockstepError, run_multiprocess

    s = load_scenario("paper-platoon", ["security.signing=false", "attackers=[{kind: sybil, vehicle: cav1}]"])
    with pytest.raises(LockstepError, match=r"attackers.0 \(sybil\)"):
        run_multiprocess(s, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_the_plan_carries_the_attacks_exactly():
    from testbed.config.plan import dumps, loads
    from testbed.config.scenario import plan_of

    s, _ = spec_with("{kind: random_speed, vehicle: cav1, min_mps: 1, max_mps: 2, from_s: 3}",
                     "{kind: sybil, vehicle: cav2, count: 2}")
    plan = plan_of(s)
    assert loads(dumps(plan)) == plan
    assert math.isinf(loads(dumps(plan)).spec("cav1").attacks[0].until_s)


def test_attack_demo_changes_the_platoon():
    from testbed.engines.inprocess import run_inprocess

    base = run_inprocess(load_scenario("attack-demo", ["attackers=[]"])).traces
    hit = run_inprocess(load_scenario("attack-demo")).traces
    assert min(base["cav2"].speed_mps) == pytest.approx(15.0)
    assert min(hit["cav2"].speed_mps) < 0.1  # cav2 brakes to a standstill for the phantom stop
    assert hit["cav1"].position_m == base["cav1"].position_m  # the liar's own truth is unchanged
