"""Attacks across processes (issue 17 item 3): lockstep equals inprocess bit for bit for insider
lies and a jam, the MCAP holds the ground truth (/attacks), the effect is measured against the same
run without attack, and signing drops what an insider cannot sign (replay, sybil)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from fingerprint import of_result, of_run_dir  # noqa: E402

from testbed.config.scenario import load_scenario  # noqa: E402
from testbed.engines.inprocess import run_inprocess  # noqa: E402
from testbed.engines.lockstep import run_multiprocess  # noqa: E402
from testbed.record.mcap_io import read_mcap  # noqa: E402

LIES = ("attackers=[{kind: constant_position_offset, vehicle: cav1, offset_m: 8, from_s: 4, until_s: 9},"
        " {kind: random_speed, vehicle: cav2, min_mps: 5, max_mps: 25, from_s: 5},"
        " {kind: eventual_stop, vehicle: cav3, from_s: 10},"
        " {kind: jam, from_s: 6, until_s: 8, links: [{sender: lead, receiver: '*'}]},"
        " {kind: phantom_braking, vehicle: lead, accel_mps2: -4, from_s: 12, until_s: 14},"
        " {kind: random_position, vehicle: cav4, offset_min_m: -30, offset_max_m: 30, from_s: 2}]")


def min_gap(traces, front, back):
    return min(f - 5.0 - b for f, b in zip(traces[front].position_m, traces[back].position_m))


@pytest.fixture(scope="module")
def lies_run(tmp_path_factory):
    s = load_scenario("paper-platoon", ["duration_s=16", LIES])
    out = tmp_path_factory.mktemp("lies") / "run"
    metrics = run_multiprocess(s, out, mode="lockstep", rerun="none")
    return s, out, metrics


def test_lockstep_equals_inprocess_for_insider_lies_and_a_jam(lies_run):
    """constant_position_offset, random_speed, eventual_stop, phantom_braking, random_position and a jam."""
    s, out, _ = lies_run
    want = of_result(run_inprocess(s))
    assert of_run_dir(out) == {"trajectories": want["trajectories"], "metrics": want["metrics"]}


def test_the_mcap_holds_every_attack_and_its_effect_is_measured(lies_run):
    s, out, metrics = lies_run
    got = [r.obj() for r in read_mcap(out / "run.mcap").records if r.topic == "/attacks"]
    assert [(a["kind"], a["attacker"], a["from_s"], a["until_s"]) for a in got] == [
        ("constant_position_offset", "cav1", 4.0, 9.0), ("random_speed", "cav2", 5.0, None),
        ("eventual_stop", "cav3", 10.0, None), ("jam", None, 6.0, 8.0), ("phantom_braking", "lead", 12.0, 14.0),
        ("random_position", "cav4", 2.0, None)]
    assert got[0]["params"] == {"offset_m": 8.0} and got[3]["params"]["links"] == [{"sender": "lead", "receiver": "*"}]
    # the jam: lead's packets of 6-8 s lost on each of its links, as outages
    inproc = run_inprocess(s)
    assert inproc.links[("lead", "cav1")].stats().lost_outage == 20
    base = run_inprocess(load_scenario("paper-platoon", ["duration_s=16"])).traces
    hit = inproc.traces
    # cav4 brakes for cav3's phantom stop: its gap to cav3 opens, its speed falls
    assert min(base["cav4"].speed_mps) == pytest.approx(15.0)
    assert min(hit["cav4"].speed_mps) < 12.0
    assert hit["cav3"].position_m[-1] - hit["cav4"].position_m[-1] > base["cav3"].position_m[-1] - base["cav4"].position_m[-1] + 5


def test_signing_drops_replayed_and_sybil_beacons(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=6", "attackers=[{kind: replay, vehicle: cav3, victim: cav1, "
                                        "delay_s: 0.5, from_s: 2}, {kind: sybil, vehicle: cav2, count: 2, from_s: 3}]"])
    metrics = run_multiprocess(s, tmp_path / "run", mode="lockstep", rerun="none")
    signing = metrics["processes"]["channel"]["signing"]
    # sybil: the attacker signs with its own key what claims another id: unknown signer at the channel
    sybil = 2 * 31  # two fake identities per step of 3..6 s
    assert signing["unknown_signer"] == sybil
    # replay: cav1's beacons sent again 0.5 s late with cav1's own signature (valid: the channel
    # passes them), each receiver drops them as expired (its freshness window is its V2X timeout, 0.5 s)
    replayed = 41  # one per step of 2..6 s (each beacon of cav1 replayed once)
    assert signing["verified"] == 5 * 61 + replayed
    for vid in ("lead", "cav1", "cav2", "cav4"):  # the replay of t = 6 s is sent after the last delivery
        assert metrics["processes"][vid]["signing"]["expired"] == replayed - 1, vid
    assert metrics["processes"]["cav3"]["signing"]["expired"] == 0
    want = of_result(run_inprocess(load_scenario("paper-platoon", ["duration_s=6"])))
    assert of_run_dir(tmp_path / "run")["trajectories"] == want["trajectories"]  # nothing got through
    records = read_mcap(tmp_path / "run" / "run.mcap").records
    got = [r.obj()["kind"] for r in records if r.topic == "/attacks"]
    assert got == ["replay", "sybil"]
    # the attackers' extras are recorded on the /tx of the id they claim, as the in-process engine
    # records them: cav1's own 61 and cav3's 41 replays of them; each sybil id's beacons of 3..6 s
    assert sum(r.topic == "/tx/cav1" for r in records) == 61 + replayed
    sybil_ids = [f"{s.attackers[1].prefix}{i}" for i in (1, 2)]
    assert [sum(r.topic == f"/tx/{sid}" for r in records) for sid in sybil_ids] == [31, 31]
    assert json.loads((tmp_path / "run" / "procs" / "recorder.json").read_text())["dropped"].get("tx_malformed", 0) == 0


def test_realtime_channel_gives_the_inprocess_link_numbers_for_replay_and_a_delaying_jam(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=5", "security.signing=false",
                                        "attackers=[{kind: replay, vehicle: cav3, victim: cav1, delay_s: 0.5, from_s: 2},"
                                        " {kind: jam, from_s: 3, until_s: 4, delay_s: 0.2,"
                                        " links: [{sender: lead, receiver: cav1}]}]"])
    want = run_inprocess(s).links
    metrics = run_multiprocess(s, tmp_path / "run", mode="realtime", rerun="none")
    got = metrics["channel"]["links"]
    for (a, b), link in want.items():
        st = link.stats()
        assert (got[f"{a}->{b}"]["sent"], got[f"{a}->{b}"]["delivered"]) == (st.sent, st.delivered), (a, b)
        assert got[f"{a}->{b}"]["latency_s"]["max"] == pytest.approx(st.latency_s["max"], abs=1e-9), (a, b)
    assert want[("cav3", "cav4")].stats().sent == 51 + 31  # its own beacons and one replay per step of 2..5 s
    assert want[("lead", "cav1")].stats().latency_s["max"] == pytest.approx(0.3)  # 0.1 drawn + 0.2 jammed


def test_lockstep_flood_equals_inprocess_and_every_copy_is_verified(tmp_path):
    """A flood (vehicles/attacks.py): lockstep equals in process bit for bit; each copy is signed by
    the attacker, verified by the channel and by each receiver it reaches, and recorded. 100 copies a
    tick: they travel with the attacker's own beacon, truth and state in its one lockstep step message."""
    s = load_scenario("paper-platoon", ["duration_s=6", "attackers=[{kind: flood, vehicle: cav1, count: 100, "
                                        "from_s: 2, until_s: 4}]"])
    metrics = run_multiprocess(s, tmp_path / "run", mode="lockstep", rerun="none")
    want = of_result(run_inprocess(s))
    assert of_run_dir(tmp_path / "run") == {"trajectories": want["trajectories"], "metrics": want["metrics"]}
    copies = 100 * 20  # a hundred per step of 2..4 s
    procs = metrics["processes"]
    assert procs["channel"]["signing"]["verified"] == 5 * 61 + copies  # every own beacon and every copy
    assert procs["cav1"]["signing"]["signed"] == 61 + copies
    for vid in ("lead", "cav2", "cav3", "cav4"):  # four senders' 60 delivered beacons (the last step's are
        got = procs[vid]["signing"]  # sent after the last delivery), + the copies: each verified, or never read
        assert got["verified"] + got["skipped"] == 4 * 60 + copies, vid  # (skipped: security.verify on_demand)
        assert sum(got[r] for r in ("unsigned", "bad_signature", "unknown_signer", "expired", "replayed")) == 0, vid
    assert procs["cav2"]["signing"]["verified"] >= 60 + copies  # it reads cav1 (its predecessor): every copy
    assert procs["cav1"]["signing"]["verified"] + procs["cav1"]["signing"]["skipped"] == 4 * 60
    records = read_mcap(tmp_path / "run" / "run.mcap").records
    got = [r.obj() for r in records if r.topic == "/attacks"]
    assert [(a["kind"], a["attacker"], a["params"]) for a in got] == [("flood", "cav1", {"count": 100})]
    assert sum(r.topic == "/tx/cav1" for r in records) == 61 + copies  # the copies claim cav1: on its /tx
    assert sum(r.topic == "/rx/cav2/cav1" for r in records) == 60 + copies
    assert not [r.obj() for r in records if r.topic == "/events" and r.obj()["kind"].startswith("burst")]
