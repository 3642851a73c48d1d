"""Verify on demand (testbed/procs/ondemand.py, ``security.verify``): which senders' beacons a
vehicle verifies, and that what it decides on is what verifying every beacon gives, bit for bit,
under forged, badly signed and replayed beacons (the multi-process run:
tests/integration/test_verify_on_demand_multiprocess.py)."""

from __future__ import annotations

import dataclasses
import json
import random
from functools import partial

import pytest
from fakebus import FakeBus, inprocess_steps

from testbed.bus import pki
from testbed.bus.messages import Delivery, Rx, decode_state, encode_ctl, encode_delivery, encode_rx, encode_start
from testbed.config.plan import PlanError, dumps, loads
from testbed.config.scenario import ScenarioError, load_scenario, plan_of
from testbed.procs import run_main
from testbed.procs.busio import Item
from testbed.procs.ondemand import OnDemand, eager_senders, needs_all
from testbed.procs.vehicle import Lockstep, Realtime
from vehicles.perception import Beacon, V2XParams, newest_beacons, v2x_estimate

IDS = ["lead", "cav1", "cav2", "cav3", "cav4", "cav5"]


@pytest.fixture(scope="module")
def run_keys():
    return pki.run_pki("unit", IDS)


@pytest.fixture(scope="module")
def other_keys():
    return pki.run_pki("other", IDS)


def signer(keys, vid):
    return pki.Signer.from_document(pki.signing_document(keys, vid), vid)


def verifier(keys, user="cav2", **kw):
    return pki.Verifier.from_document(pki.signing_document(keys, user), **kw)


@pytest.fixture(scope="module")
def spec():
    return plan_of(load_scenario("paper-platoon", ["duration_s=2"])).spec("cav2")


def beacon(sender, k, position_m, speed_mps=25.0):
    return Beacon(sender, k, 0.1 * k, position_m, speed_mps, 0.0, 5.0)


class Both:
    """One receiver twice: verify-all (``check`` as each beacon comes in, ``newest_beacons``) and
    verify on demand; ``step`` hands both the same beacons and compares what ``decide`` would read."""

    def __init__(self, spec, keys, **kw):
        self.spec = spec
        self.all_v, self.od_v = verifier(keys, window_s=spec.v2x.timeout_s), verifier(keys, window_s=spec.v2x.timeout_s)
        self.od = OnDemand.of(spec, self.od_v, **kw)
        self.all_store: dict = {}
        self.od_store: dict = {}

    def step(self, t, position_m, pairs):
        got = [b for b, a in pairs if self.all_v.check(b, a, t) is None]
        self.all_store = newest_beacons(self.all_store, got)
        for b, a in pairs:
            p = self.od.arrive(b, a, t)
            if p is not None:
                self.od_store = self.od.due(self.od_store, p)
        self.od_store = self.od.settle(self.od_store, position_m, t)
        want = v2x_estimate(self.all_store, position_m, t, self.spec.v2x)
        assert v2x_estimate(self.od_store, position_m, t, self.spec.v2x) == want
        return want


def test_only_the_predecessor_is_verified_in_a_platoon(spec, run_keys):
    both = Both(spec, run_keys)
    sig = {v: signer(run_keys, v) for v in IDS}
    for k in range(10):
        x = 25.0 * 0.1 * k
        pairs = [(b, sig[b.sender].sign(b)) for b in (beacon("lead", k, x + 60), beacon("cav1", k, x + 30),
                                                      beacon("cav3", k, x - 30), beacon("cav4", k, x - 60))]
        est = both.step(0.1 * k, x, pairs)
        assert est.sender == "cav1"
    counts = both.od_v.counts
    # cav1 every step; lead, cav3 and cav4 once: a sender not yet in the store has its beacons
    # checked as they come in, up to its first accepted one (which places it in the store's order
    # of senders); the rest are skipped
    assert counts["verified"] == 10 + 3 and both.od.counts()["skipped"] == 40 - 13
    assert both.all_v.counts["verified"] == 40
    assert list(both.od_store) == list(both.all_store)  # the same order of senders
    # every one of them is checked as it comes in, not at a decision (in real time: off the step's
    # slot): the first beacon of each sender (not in the store yet), then cav1's (the sender the
    # last decision read)
    assert both.od.hot == {"cav1"} and both.od.early == 4 + 9


def test_a_forgery_claiming_to_be_nearer_is_verified_and_dropped(spec, run_keys, other_keys):
    both = Both(spec, run_keys)
    sig = {v: signer(run_keys, v) for v in IDS}
    for k in range(6):
        x = 2.5 * k
        real = [beacon("lead", k, x + 60), beacon("cav1", k, x + 30)]
        lie = beacon("lead", k, x + 10, 0.0)  # lead, stopped, just ahead: nearer than cav1
        pairs = [(lie, None), (lie, signer(other_keys, "lead").sign(lie))] + [(b, sig[b.sender].sign(b)) for b in real]
        assert both.step(0.1 * k, x, pairs).sender == "cav1"
    for v in (both.od_v, both.all_v):  # every forgery dropped and counted by both
        assert (v.counts["unsigned"], v.counts["bad_signature"]) == (6, 6)
    assert both.od_v.counts["verified"] == 12  # lead's real beacons too: it was read each step


def test_a_newer_forgery_of_the_predecessor_is_dropped_whatever_it_claims(spec, run_keys, other_keys):
    both = Both(spec, run_keys)
    for k in range(6):
        x = 2.5 * k
        real = beacon("cav1", k, x + 30)
        far = dataclasses.replace(real, seq=10**6 + k, gen_time_s=0.1 * k + 0.05, position_m=x + 5000.0)
        pairs = [(far, signer(other_keys, "cav1").sign(far)), (real, signer(run_keys, "cav1").sign(real))]
        assert both.step(0.1 * k + 0.05, x, pairs).sender == "cav1"
    assert both.od_v.counts["bad_signature"] == both.all_v.counts["bad_signature"] == 6


def test_replays_of_the_predecessor_are_dropped_as_replayed(spec, run_keys):
    both = Both(spec, run_keys)
    s1, s0 = signer(run_keys, "cav1"), signer(run_keys, "lead")
    prev = None
    for k in range(8):
        x = 2.5 * k
        pairs = [(b, (s1 if b.sender == "cav1" else s0).sign(b)) for b in (beacon("cav1", k, x + 30), beacon("lead", k, x + 60))]
        pairs_in = pairs + ([prev] if prev else [])
        both.step(0.1 * k, x, pairs_in)
        prev = pairs[0]
    assert both.od_v.counts["replayed"] == both.all_v.counts["replayed"] == 7


def test_a_new_predecessor_is_verified_when_the_old_one_leaves(spec, run_keys):
    """Mixed traffic: cav1 drops back behind cav2 (a lane change in one dimension: its beacons
    say it is behind); cav3, ahead, unread so far, becomes the predecessor and is verified."""
    both = Both(spec, run_keys)
    sig = {v: signer(run_keys, v) for v in IDS}
    picked = []
    for k in range(12):
        x = 2.5 * k
        c1 = x + 20 if k < 6 else x - 15
        pairs = [(b, sig[b.sender].sign(b)) for b in (beacon("cav1", k, c1), beacon("cav3", k, x + 45))]
        picked.append(both.step(0.1 * k, x, pairs).sender)
    assert picked == ["cav1"] * 6 + ["cav3"] * 6
    assert both.od_v.counts["verified"] < both.all_v.counts["verified"] == 24


def test_equal_gaps_keep_verify_alls_order_of_senders(spec, run_keys):
    """Two senders at the same gap: ``v2x_estimate`` takes the first in the store's order, which
    on demand keeps (the order of each sender's first accepted beacon)."""
    both = Both(spec, run_keys)
    sig = {v: signer(run_keys, v) for v in IDS}
    for k in range(10):
        x = 2.5 * k
        a, b = beacon("cav3", k, x + 30, 20.0), beacon("cav1", k, x + 30, 24.0)
        pairs = [(a, sig["cav3"].sign(a)), (b, sig["cav1"].sign(b))] if k else [(a, sig["cav3"].sign(a))]
        assert both.step(0.1 * k, x, pairs).sender == "cav3"
    assert list(both.od_store) == list(both.all_store) == ["cav3", "cav1"]


def test_random_beacons_give_the_same_estimate(spec, run_keys, other_keys):
    """Random senders, positions, delays, duplicates, replays and forgeries (unsigned, another CA's,
    the wrong signer) over 40 steps: at every step the estimate is verify-all's."""
    rng = random.Random(7)
    sig = {v: signer(run_keys, v) for v in IDS}
    bad = {v: signer(other_keys, v) for v in IDS}
    senders = ["lead", "cav1", "cav3", "cav4", "cav5"]
    for trial in range(6):
        both = Both(spec, run_keys)
        pos = {s: rng.uniform(-100, 200) for s in senders}
        history = []
        for k in range(40):
            t, x = 0.1 * k, 2.0 * k
            pairs = []
            for s in senders:
                pos[s] += rng.uniform(0.0, 4.0)
                if rng.random() < 0.15:
                    continue  # lost
                back = rng.choice([0, 0, 0, 1, 2])
                b = Beacon(s, k - back, 0.1 * (k - back), pos[s] - 2.0 * back, 20.0, 0.0, 5.0)
                pairs.append((b, sig[s].sign(b)))
                history.append(pairs[-1])
                r = rng.random()
                lie = dataclasses.replace(b, position_m=x + rng.uniform(-5, 40))
                if r < 0.1:
                    pairs.append((lie, bad[s].sign(lie)))
                elif r < 0.15:
                    pairs.append((lie, None))
                elif r < 0.2:
                    pairs.append((lie, sig[rng.choice(senders)].sign(lie)))
                elif r < 0.3 and history:
                    pairs.append(rng.choice(history))  # a replay (or a duplicate)
            rng.shuffle(pairs)
            both.step(t, x, pairs)
        assert both.od_v.counts["verified"] + both.od.counts()["skipped"] >= both.all_v.counts["verified"]
        for r in ("unsigned", "unknown_signer", "expired"):  # prechecked as they come in: the same counts
            assert both.od_v.counts[r] == both.all_v.counts[r], (trial, r)


def test_detection_and_replay_victims_read_more(run_keys):
    s = load_scenario("paper-platoon", ["duration_s=2", "vehicles.2.misbehaviour.enabled=true"])
    assert needs_all(plan_of(s).spec("cav2"))
    v = Lockstep.for_scenario(s, "cav2", verifier=verifier(run_keys))
    assert v.ondemand is None  # the detector scores every sender's beacons: verified as they come in
    s = load_scenario("paper-platoon", ["duration_s=2", "attackers=[{kind: replay, vehicle: cav3, victim: lead}]"])
    assert eager_senders(plan_of(s).spec("cav3")) == {"lead"}


def test_the_switch_is_parsed_and_travels_in_the_plan():
    assert load_scenario("paper-platoon").security.verify == "on_demand"  # the default (docs/security.md)
    assert loads(dumps(plan_of(load_scenario("paper-platoon")))).verify == "on_demand"
    s = load_scenario("paper-platoon", ["security.verify=all"])
    assert s.security.verify == "all" and loads(dumps(plan_of(s))).verify == "all"
    doc = json.loads(dumps(plan_of(s)))
    del doc["verify"]  # a plan file without the field
    assert loads(json.dumps(doc)).verify == "on_demand"
    with pytest.raises(ScenarioError):
        load_scenario("paper-platoon", ["security.verify=some"])
    with pytest.raises(PlanError):
        loads(dumps(plan_of(s)).replace('"verify": "all"', '"verify": "some"'))


# --- the vehicle process over the fake bus ---------------------------------------------------------

@pytest.mark.parametrize("verify", ["on_demand", "all"])
def test_the_lockstep_vehicle_decides_as_the_engine_and_drops_the_predecessors_forgeries(verify, run_keys,
                                                                                         other_keys):
    s = load_scenario("paper-platoon", ["duration_s=3"])
    result, views = inprocess_steps(s)
    bus = FakeBus()
    bus.feed("start", encode_start(2000.0, "lockstep"))
    for view in views:
        got = view.delivered["cav2"]
        auth = [signer(run_keys, b.sender).sign(b) for b in got]
        fake = Beacon("cav1", 10**6 + view.k, view.t_s, -20.0, 0.0, -6.0, 5.0)
        pairs = [(fake, None), (fake, signer(other_keys, "cav1").sign(fake))] + list(zip(got, auth))
        bus.feed("rx", encode_rx(Rx("cav2", view.k, tuple(p[0] for p in pairs), view.readings["cav2"],
                                    tuple(p[1] for p in pairs))), "cav2")
    bus.feed("ctl", encode_ctl("stop", "done"))
    v = Lockstep.for_scenario(s, "cav2", verifier=verifier(run_keys), verify=verify)
    assert run_main("cav2", partial(v.run, bus)) == 0
    states = [decode_state(p, {"cav2"}) for p in bus.published("state")]
    trace = result.traces["cav2"]
    assert [m.speed_mps for m in states] == trace.speed_mps and [m.position_m for m in states] == trace.position_m
    n = s.n_steps + 1
    counts = states[-1].signing
    delivered = sum(len(view.delivered["cav2"]) for view in views)
    from_cav1 = sum(1 for view in views for b in view.delivered["cav2"] if b.sender == "cav1")
    assert (counts["unsigned"], counts["bad_signature"]) == (n, n)
    assert counts["verified"] + counts["skipped"] == delivered
    if verify == "all":
        assert counts["skipped"] == 0
    else:
        assert from_cav1 <= counts["verified"] < delivered / 2, counts


def test_the_realtime_vehicle_verifies_on_demand(run_keys, other_keys):
    s = load_scenario("paper-platoon", ["duration_s=1", "security.verify=on_demand"])
    v = Realtime.for_scenario(s, "cav2", verifier=verifier(run_keys))
    assert v.ondemand is not None
    v.t0 = 2000.0
    # cav1 and lead known already: their first beacons (checked as they come in: not in the store yet)
    known = (Beacon("cav1", 1, 0.1, 117.5, 25.0, -0.5, 5.0), Beacon("lead", 1, 0.1, 147.5, 25.0, 0.0, 5.0))
    d0 = Delivery("cav2", known, (0.1,) * 2, (0.2,) * 2, "receiver",
                  tuple(signer(run_keys, b.sender).sign(b) for b in known))
    v.take_delivery(Item("rx", "cav2", encode_delivery(d0), 2000.15), 2000.15)
    assert v.verifier.counts["verified"] == 2
    v.release_due(2000.2)
    v.absorb(0.2)
    v.store = v.ondemand.settle(v.store, 97.5, 0.2)
    assert v.store == dict(zip(("cav1", "lead"), known))
    v.verifier.counts["verified"] = 0
    real = Beacon("cav1", 2, 0.2, 120.0, 25.0, -0.5, 5.0)
    forged = dataclasses.replace(real, position_m=-20.0)
    far = Beacon("lead", 2, 0.2, 150.0, 25.0, 0.0, 5.0)
    auth = signer(run_keys, "cav1").sign(real)
    d = Delivery("cav2", (forged, forged, real, real, far), (0.1,) * 5, (0.3,) * 5, "receiver",
                 (None, signer(other_keys, "cav1").sign(forged), auth, auth, signer(run_keys, "lead").sign(far)))
    v.take_delivery(Item("rx", "cav2", encode_delivery(d), 2000.25), 2000.25)
    # cav1, the sender the last decision read, checked as its beacons come in; lead's waits
    assert v.ondemand.hot == {"cav1"}
    assert v.verifier.counts["unsigned"] == 1 and v.verifier.counts["verified"] == 1
    v.release_due(2000.3)
    v.absorb(0.3)
    v.state = dataclasses.replace(v.state, position_m=100.0)
    v.store = v.ondemand.settle(v.store, 100.0, 0.3)
    # the forged copies did not take cav1's place; lead not read (its entry the older one)
    assert v.store == {"cav1": real, "lead": known[1]}
    assert v.verifier.counts == {"verified": 1, "unsigned": 1, "bad_signature": 1, "unknown_signer": 0,
                                 "expired": 0, "replayed": 1}
    assert v.signing_counts()["skipped"] == 1


def test_gap_of_is_v2x_estimates_gap(spec):
    from testbed.procs.ondemand import gap_of

    rng = random.Random(3)
    for how in ("none", "constant_speed", "constant_accel"):
        v2x = V2XParams(range_m=rng.uniform(50, 400), timeout_s=0.5, extrapolation=how)
        for _ in range(3000):
            b = Beacon("cav1", 1, rng.uniform(0, 10), rng.uniform(-500, 500), rng.uniform(-1, 40),
                       rng.uniform(-8, 3), rng.uniform(3, 20))
            own, now = rng.uniform(-500, 500), b.gen_time_s + rng.choice([0.0, rng.uniform(-0.2, 0.7)])
            est = v2x_estimate({"cav1": b}, own, now, v2x)
            assert gap_of(b, own, now, v2x) == (None if est is None else est.gap_m)
