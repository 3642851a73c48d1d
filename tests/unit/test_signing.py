"""Signed beacons (testbed/bus/pki.py, issue #17 item 2): sign and verify, the certificates of the
run CA, the freshness window, replays, and what the vehicle and the channel do with forgeries
(over the fake bus: the real run is tests/integration/test_signed_beacons.py)."""

from __future__ import annotations

import dataclasses
import json
import stat
from functools import partial

import orjson
import pytest
from fakebus import FakeBus, inprocess_steps

from testbed.bus import pki
from testbed.bus.messages import (Delivery, Rx, State, beacon_signed_bytes, decode_beacon, decode_beacon_auth,
                                  decode_delivery, decode_rx, decode_state, decode_stats, encode_beacon,
                                  encode_ctl, encode_delivery, encode_rx, encode_start, encode_state, encode_truth,
                                  Truth)
from testbed.config.plan import dumps, loads
from testbed.config.scenario import load_scenario, plan_of
from testbed.procs import run_main
from testbed.procs.channel import NAME, STATS, Lockstep as ChannelLockstep, Realtime as ChannelRealtime
from testbed.procs.vehicle import Lockstep, Realtime
from vehicles.perception import NO_READING, Beacon

IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]
B = Beacon("cav1", 7, 0.7, 120.0, 25.0, -0.5, 5.0)


@pytest.fixture(scope="module")
def run_keys():
    return pki.run_pki("unit", IDS)


@pytest.fixture(scope="module")
def other_keys():  # another run's CA: its keys are not certified by this run's
    return pki.run_pki("other", IDS)


def signer(keys, vid="cav1"):
    return pki.Signer.from_document(pki.signing_document(keys, vid), vid)


def verifier(keys, user="cav2", **kw):
    return pki.Verifier.from_document(pki.signing_document(keys, user), **kw)


def test_a_signed_beacon_round_trips_and_verifies(run_keys):
    auth = signer(run_keys).sign(B)
    assert auth[0] == "cav1" and 64 <= len(auth[1]) <= 72  # DER ECDSA P-256
    wire = encode_beacon(B, auth)
    assert decode_beacon(wire, IDS) == B  # the plain decoder ignores the signature
    b, a = decode_beacon_auth(wire, IDS)
    assert (b, a) == (B, auth)
    assert json.loads(wire)["signer"] == "cav1"
    v = verifier(run_keys)
    assert v.check(b, a, now_s=0.8) is None
    assert v.counts == {"verified": 1, "unsigned": 0, "bad_signature": 0, "unknown_signer": 0, "expired": 0,
                        "replayed": 0}
    # the signature covers the beacon's fields and its signer
    assert beacon_signed_bytes(B, "cav1") != beacon_signed_bytes(B, "cav3")
    assert decode_beacon_auth(encode_beacon(B), IDS) == (B, None)


def test_bundles_carry_each_beacons_signature(run_keys):
    s = signer(run_keys)
    b2 = dataclasses.replace(B, sender="lead", seq=6)
    auth = (s.sign(B), None)
    rx = Rx("cav2", 7, (B, b2), NO_READING, auth)
    assert decode_rx(encode_rx(rx), IDS) == rx
    d = Delivery("cav2", (B, b2), (0.1, 0.2), (0.8, 0.9), "receiver", auth)
    assert decode_delivery(encode_delivery(d), IDS) == d
    plain = Rx("cav2", 7, (B,), NO_READING)
    assert decode_rx(encode_rx(plain), IDS) == plain  # unsigned bundles: auth () as before
    with pytest.raises(ValueError):
        encode_rx(Rx("cav2", 7, (B, b2), NO_READING, auth[:1]))


@pytest.mark.parametrize("forge, reason", [
    ("unsigned", "unsigned"),
    ("other_ca", "bad_signature"),  # cav1's name, a key the run CA never certified
    ("tampered", "bad_signature"),  # a real signature, a field changed
    ("garbage_sig", "bad_signature"),  # not base64 at all
    ("unknown", "unknown_signer"),  # a signer the run has no certificate of
    ("other_signer", "unknown_signer"),  # cav3 signing cav1's beacon
])
def test_forgeries_are_dropped_by_reason(run_keys, other_keys, forge, reason):
    auth = signer(run_keys).sign(B)
    beacon = B
    if forge == "unsigned":
        auth = None
    elif forge == "other_ca":
        auth = signer(other_keys).sign(B)
    elif forge == "tampered":
        beacon = dataclasses.replace(B, position_m=B.position_m + 1.0)
    elif forge == "unknown":
        auth = ("mallory", auth[1])
    elif forge == "other_signer":
        auth = signer(run_keys, "cav3").sign(B)
        auth = ("cav3", auth[1])
    wire = encode_beacon(beacon, auth)
    if forge == "garbage_sig":
        wire = orjson.dumps({**orjson.loads(wire), "sig": "!!not base64!!"})
    b, a = decode_beacon_auth(wire, IDS)
    v = verifier(run_keys)
    assert v.check(b, a, now_s=0.8) == reason
    assert v.counts[reason] == 1 and v.counts["verified"] == 0


def test_freshness_window_on_the_run_clock(run_keys):
    s, v = signer(run_keys), verifier(run_keys, window_s=0.5, step_s=0.1)
    auth = s.sign(B)  # generated at 0.7 s
    assert v.check(B, auth, now_s=0.7 + 0.5 + 1e-6) == "expired"  # older than the V2X timeout
    assert v.check(B, auth, now_s=0.7 - 0.1 - 0.05 - 1e-3) == "expired"  # from the future
    assert v.check(B, auth, now_s=0.7 + 0.5) is None  # the edge is in (v2x_estimate's edge too)
    assert v.counts["expired"] == 2 and v.counts["verified"] == 1


def test_a_replay_is_dropped_and_a_forged_early_copy_does_not_evict_the_real_one(run_keys, other_keys):
    s, v = signer(run_keys), verifier(run_keys)
    forged = dataclasses.replace(B, position_m=-20.0, speed_mps=0.0)  # the real (sender, seq)
    assert v.check(forged, signer(other_keys).sign(forged), 0.8) == "bad_signature"
    assert v.check(forged, None, 0.8) == "unsigned"
    auth = s.sign(B)
    assert v.check(B, auth, 0.8) is None  # the real one comes after its forgeries: accepted
    assert v.check(B, auth, 0.9) == "replayed"
    assert v.check(forged, auth, 0.9) == "replayed"  # the same (sender, seq) again, whatever it says
    assert v.counts == {"verified": 1, "unsigned": 1, "bad_signature": 1, "unknown_signer": 0, "expired": 0,
                        "replayed": 2}


def test_the_replay_memory_holds_only_the_window(run_keys):
    s, v = signer(run_keys), verifier(run_keys, window_s=0.5)
    for k in range(200):
        b = dataclasses.replace(B, seq=k, gen_time_s=0.1 * k)
        assert v.check(b, s.sign(b), 0.1 * k + 0.1) is None
    assert len(v.accepted["cav1"]) <= 12
    old = dataclasses.replace(B, seq=3, gen_time_s=0.3)
    assert v.check(old, s.sign(old), 20.0) == "expired"  # forgotten, but outside the window anyway


def test_an_expired_certificate_and_certificates_not_of_the_run_ca(run_keys, other_keys):
    clock = [0.0]
    doc = pki.signing_document(run_keys, "cav2")
    v = pki.Verifier.from_document(doc, wall=lambda: clock[0])
    auth = signer(run_keys).sign(B)
    clock[0] = v.certs["cav1"].not_after_unix_s + 1.0
    assert v.check(B, auth, 0.8) == "expired"
    mixed = dict(doc, certs={**doc["certs"], "cav1": other_keys.certs["cav1"].decode()})
    good, refused = pki.load_certs(mixed)
    assert "cav1" not in good and len(good) == 4 and refused and refused[0].startswith("cav1")
    swapped = dict(doc, certs={**doc["certs"], "cav1": doc["certs"]["cav3"]})  # CN cav3 under cav1
    good, refused = pki.load_certs(swapped)
    assert "cav1" not in good and "common name" in refused[0]
    v = pki.Verifier(good)
    assert v.check(B, auth, 0.8) == "unknown_signer"


def test_short_lived_certificates(run_keys):
    good, _ = pki.load_certs(pki.signing_document(run_keys, "cav2"))
    keys = pki.run_pki("short", ["cav1"], valid_s=3600.0)
    short, _ = pki.load_certs(pki.signing_document(keys, "cav1"))
    import time

    assert short["cav1"].not_after_unix_s - time.time() < 3600.0
    assert good["cav1"].not_after_unix_s - time.time() < pki.VALID_S


def test_signing_files_are_private_and_a_vehicle_holds_only_its_own_key(tmp_path, run_keys):
    folder = tmp_path / "secrets"
    paths = pki.write_signing_files(folder, run_keys, [*IDS, "channel"])
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for user, path in paths.items():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        doc = pki.read_signing(path)
        assert sorted(doc["certs"]) == sorted(IDS)
        text = json.dumps(doc)
        holders = [vid for vid in IDS if json.dumps(run_keys.keys[vid].decode())[1:-1] in text]
        assert holders == ([user] if user in IDS else []), user
    with pytest.raises(pki.SigningError, match="no private key"):
        pki.Signer.from_document(pki.read_signing(paths["channel"]), "channel")
    with pytest.raises(FileExistsError):  # never overwritten
        pki.write_signing_files(folder, run_keys, ["cav1"])
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(pki.SigningError, match="bad.json"):
        pki.read_signing(tmp_path / "bad.json")


def test_signing_off_in_a_scenario_and_in_the_plan():
    on = load_scenario("paper-platoon")
    off = load_scenario("paper-platoon", ["security.signing=off"])
    assert on.security.signing is True and off.security.signing is False
    assert loads(dumps(plan_of(off))).signing is False and loads(dumps(plan_of(on))).signing is True


# --- the processes over the fake bus -----------------------------------------------------------------

@pytest.fixture(scope="module")
def paper():
    s = load_scenario("paper-platoon", ["duration_s=2"])
    result, views = inprocess_steps(s)
    return s, result, views


def signed_rx(keys, view, vid="cav2"):
    got = view.delivered[vid]
    return Rx(vid, view.k, tuple(got), view.readings[vid], tuple(signer(keys, b.sender).sign(b) for b in got))


@pytest.mark.parametrize("verify", ["all", "on_demand"])
def test_the_vehicle_drops_forged_beacons_and_decides_as_the_engine(verify, paper, run_keys, other_keys):
    """With ``security.verify`` ``all`` and ``on_demand`` (cav2 reads cav1's beacons, whose forgeries
    and replays these are: dropped and counted the same; on demand the others are skipped)."""
    s, result, views = paper
    bus = FakeBus()
    bus.feed("start", encode_start(2000.0, "lockstep"))
    for view in views:
        rx = signed_rx(run_keys, view)
        fake = Beacon("cav1", view.k, view.t_s, -20.0, 0.0, -6.0, 5.0)  # a stopped car in front of cav2
        extra = [(fake, None), (fake, signer(other_keys).sign(fake))]
        if view.k >= 1:  # a replay of the real cav1 beacon of the step before
            prev = [(b, a) for b, a in zip(signed_rx(run_keys, views[view.k - 1]).beacons,
                                           signed_rx(run_keys, views[view.k - 1]).auth) if b.sender == "cav1"]
            extra += prev
        pairs = extra + list(zip(rx.beacons, rx.auth))  # the forgeries first, in the real bundle
        bus.feed("rx", encode_rx(Rx("cav2", view.k, tuple(p[0] for p in pairs), rx.reading,
                                    tuple(p[1] for p in pairs))), "cav2")
    bus.feed("ctl", encode_ctl("stop", "done"))
    v = Lockstep.for_scenario(s, "cav2", signer=signer(run_keys, "cav2"), verifier=verifier(run_keys), verify=verify)
    assert run_main("cav2", partial(v.run, bus)) == 0
    got = [decode_state(p, {"cav2"}) for p in bus.published("state")]
    trace = result.traces["cav2"]
    assert [m.speed_mps for m in got] == trace.speed_mps and [m.position_m for m in got] == trace.position_m
    n = s.n_steps + 1
    delivered = sum(len(view.delivered["cav2"]) for view in views)
    replays = sum(1 for view in views[:-1] for b in view.delivered["cav2"] if b.sender == "cav1")
    counts = dict(got[-1].signing)
    verified, skipped = counts.pop("verified"), counts.pop("skipped")
    assert counts == {"signed": n, "unsigned": n, "bad_signature": n, "unknown_signer": 0, "expired": 0,
                      "replayed": replays}
    assert verified + skipped == delivered and (skipped == 0) == (verify == "all"), (verified, skipped)
    assert all(m.signing is None for m in got[:-1])
    for p in bus.published("tx"):  # its own beacons are signed by it
        b, a = decode_beacon_auth(p, {"cav2"})
        assert verifier(run_keys, "cav3").check(b, a, b.gen_time_s) is None


def test_the_realtime_vehicle_checks_each_delivered_beacon_on_the_run_clock(run_keys, other_keys):
    s = load_scenario("paper-platoon", ["duration_s=1"])
    v = Realtime.for_scenario(s, "cav2", verifier=verifier(run_keys), verify="all")  # on demand: test_verify_on_demand.py
    bus = FakeBus(now_unix_s=2000.0)
    v.t0 = 2000.0
    real = dataclasses.replace(B, seq=2, gen_time_s=0.2)
    forged = dataclasses.replace(real, position_m=-20.0)
    auth = signer(run_keys).sign(real)
    d = Delivery("cav2", (forged, forged, real, real), (0.1,) * 4, (0.3,) * 4, "receiver",
                 (None, signer(other_keys).sign(forged), auth, auth))
    from testbed.procs.busio import Item

    v.take_delivery(Item("rx", "cav2", encode_delivery(d), 2000.25), 2000.25)
    assert [b for _, _, b in v.pending] == [real]  # the forged early copies did not take its place
    assert v.verifier.counts == {"verified": 1, "unsigned": 1, "bad_signature": 1, "unknown_signer": 0,
                                 "expired": 0, "replayed": 1}
    old = Delivery("cav2", (real,), (0.1,), (0.3,), "receiver", (auth,))
    v.take_delivery(Item("rx", "cav2", encode_delivery(old), 2001.0), 2001.0)  # 0.8 s old: past the window
    assert v.verifier.counts["expired"] == 1


def test_the_channel_verifies_before_it_keeps_a_beacon(paper, run_keys, other_keys):
    """A forged early copy of cav1's beacon of a later step (unsigned, or signed with another CA's
    key) no longer takes the real one's place in the channel's lockstep dedup: each rx is the engine's."""
    s, result, views = paper
    bus = FakeBus()
    for view in views:
        if view.k + 2 < len(views):  # forged copies of cav1's beacon two steps ahead, before the real one
            fake = Beacon("cav1", view.k + 2, views[view.k + 2].t_s, -20.0, 0.0, -6.0, 5.0)
            bus.feed("tx", encode_beacon(fake), "cav1")
            bus.feed("tx", encode_beacon(fake, signer(other_keys).sign(fake)), "cav1")
        for vid in view.states:
            st = view.states[vid]
            bus.feed("truth", encode_truth(Truth(vid, view.k, st.position_m, st.speed_mps, st.accel_mps2)), vid)
        for b in view.sent:
            wire = encode_beacon(b, signer(run_keys, b.sender).sign(b))
            bus.feed("tx", wire, b.sender)
            if b.sender == "cav1":
                bus.feed("tx", wire, b.sender)  # a replay: a duplicate
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=bus.clock + 1.0)
    ch = ChannelLockstep(s, verifier(run_keys, "channel"))
    assert run_main(NAME, partial(ch.run, bus)) == 0
    for vid in ch.ids:
        got = [decode_rx(p, ch.names) for p in bus.published(f"rx/{vid}")]
        assert [m.beacons for m in got] == [tuple(view.delivered[vid]) for view in views], vid
        v = verifier(run_keys, vid)
        assert all(v.check(b, a, m.k * s.step_s) is None for m in got for b, a in zip(m.beacons, m.auth))
    forged = len(views) - 2
    final = decode_stats(bus.published(STATS)[-1])
    assert final["signing"] == {"verified": sum(len(v.sent) for v in views) + len(views), "unsigned": forged,
                                "bad_signature": forged, "unknown_signer": 0, "expired": 0,
                                "replayed": len(views)}
    assert ch.dropped == {"tx_unsigned": forged, "tx_bad_signature": forged,
                          "tx_stale_or_duplicate": len(views)}


def test_the_realtime_channel_forwards_the_signatures(run_keys):
    s = load_scenario("paper-platoon", ["duration_s=1"])
    for delivery, vectorised in (("receiver", True), ("receiver", False), ("timed", False)):
        ch = ChannelRealtime(s, delivery, vectorised=vectorised, verifier=verifier(run_keys, "channel"))
        ch.t0 = 2000.0
        bus = FakeBus(now_unix_s=2000.0)
        from testbed.procs.busio import Item

        for vid, x in (("lead", 200.0), ("cav1", 180.0), ("cav2", 160.0)):
            ch.take(bus, Item("truth", vid, encode_truth(Truth(vid, 0, x, 25.0, 0.0)), 2000.0))
        b = Beacon("lead", 0, 0.0, 200.0, 25.0, 0.0, 5.0)
        ch.take(bus, Item("tx", "lead", encode_beacon(b, signer(run_keys, "lead").sign(b)), 2000.001))
        ch.take(bus, Item("tx", "cav1", encode_beacon(dataclasses.replace(b, sender="cav1")), 2000.001))
        assert ch.dropped == {"tx_unsigned": 1}
        if vectorised:
            ch.decide()
        if delivery == "receiver":
            ch.send_bundles(bus, 0)
        else:
            ch.deliver_next(bus)
        got = decode_delivery(bus.published("rx/cav2")[0], ch.names)
        assert got.beacons == (b,) and verifier(run_keys).check(b, got.auth[0], 0.1) is None, delivery


def test_a_final_state_carries_the_counts():
    m = State("cav2", 3, 0.3, 1.0, 2.0, 0.0, "v2x", "none", {}, final=True,
              signing={"signed": 4, "verified": 3, "unsigned": 1})
    assert decode_state(encode_state(m), {"cav2"}) == m
    bad = orjson.dumps({**orjson.loads(encode_state(m)), "signing": {"verified": -1}})
    assert decode_state(bad, {"cav2"}) is None
