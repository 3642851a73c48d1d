"""Every attack of issue 17 (vehicles/attacks.py), one by one: recorded as ground truth, detected
where a detector exists (vehicles/misbehaviour.py), and its effect measured against the same run
without it (docs/security.md "Attacks", docs/misbehaviour.md).

The platoon is paper-platoon's with IDM followers (IADM hardly reacts to a false gap while the
speeds are right: its response to the position lies is measured in the attack-detection sweep), the
attack from 30 s to 70 s of an 80 s run, in process (the multi-process runs of the same attacks equal these:
tests/integration/test_attacks_multiprocess.py, test_misbehaviour_multiprocess.py).
"""

from __future__ import annotations

import math

import pytest

from testbed.common.metrics import compute_metrics
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess

CAVS = ("cav1", "cav2", "cav3", "cav4")
IDM = [f"vehicles.{v}.controller.model=idm" for v in CAVS]
DETECT = [f"vehicles.{v}.misbehaviour.enabled=true" for v in CAVS]
WINDOW = "from_s: 30, until_s: 70"
ATTACKS = {
    "constant_position": "vehicle: cav1, position_m: 0",
    "constant_position_offset": "vehicle: cav1, offset_m: -10",
    "random_position": "vehicle: cav1, offset_min_m: -20, offset_max_m: 0",
    "constant_speed": "vehicle: cav1, speed_mps: 5",
    "constant_speed_offset": "vehicle: cav1, offset_mps: -8",
    "random_speed": "vehicle: cav1, min_mps: 0, max_mps: 30",
    "eventual_stop": "vehicle: cav1",
    "phantom_braking": "vehicle: cav1",
    "replay": "vehicle: cav2, victim: cav1, delay_s: 2",
    "sybil": "vehicle: cav1, count: 2, side: behind, spacing_m: 8",
    "jam": "vehicle: cav1",
    "flood": "vehicle: cav1, count: 3",
}
# the attacks that change the followers when nothing detects them (the others: see the asserts)
HARMFUL = {"constant_position_offset", "random_position", "constant_speed", "constant_speed_offset",
           "random_speed", "eventual_stop", "phantom_braking", "sybil", "jam"}
NO_DETECTOR = {"jam", "replay"}  # an outsider's jam leaves no beacon to check; a delayed replay loses to the real one


def _run(sets: list[str]):
    s = load_scenario("paper-platoon", ["duration_s=80", *IDM, *sets])
    r = run_inprocess(s)
    return r, compute_metrics(r)


def _min_gap_m(r) -> float:
    return min(g for v in CAVS[1:] for g in r.traces[v].gap_m if g is not None and math.isfinite(g))


def _max_speed_change_mps(r, base) -> float:
    return max(abs(a - b) for a, b in zip(r.traces["cav2"].speed_mps, base.traces["cav2"].speed_mps))


@pytest.fixture(scope="module")
def baseline():
    return _run([])[0]


@pytest.mark.parametrize("kind", sorted(ATTACKS))
def test_attack_recorded_detected_and_measured(kind, baseline):
    attack = f"attackers=[{{kind: {kind}, {ATTACKS[kind]}, {WINDOW}}}]"
    off, m_off = _run([attack])
    on, m_on = _run([attack, *DETECT])
    # recorded: the run's ground truth names the attack, in both runs
    for m in (m_off, m_on):
        assert [a["kind"] for a in m["attacks"]] == [kind]
        assert m["attacks"][0]["from_s"] == 30.0 and m["attacks"][0]["until_s"] == 70.0
    # measured: what it does to cav2 and the followers' min gap, against the run without attack
    change_mps, gap_m, base_gap_m = _max_speed_change_mps(off, baseline), _min_gap_m(off), _min_gap_m(baseline)
    if kind in HARMFUL:
        assert change_mps > 5.0, (kind, change_mps)
        assert gap_m < base_gap_m - 1.5, (kind, gap_m, base_gap_m)
    else:  # cav1 claims to be behind everyone (ignored: behind), or a 2 s old copy (older than the store's),
        # or copies of its true beacon (flood)
        assert change_mps < 0.5 and gap_m > base_gap_m - 0.1, (kind, change_mps, gap_m)
    if kind == "flood":  # the copies claim the truth: no trajectory changes (lossless links here)
        assert all(off.traces[v].position_m == baseline.traces[v].position_m for v in off.traces)
    trust = m_on["misbehaviour"]["total"]["trust"]
    if kind in NO_DETECTOR:
        assert trust["tp"] == 0  # nothing an attacker signed reached a detector as a lie
        if kind == "jam":  # and nothing undoes a jam: the same harm with detection on
            assert _min_gap_m(on) == pytest.approx(gap_m, abs=0.1)
        return
    # detected: the first distrust 0.5 s or less after the attack began, and the harm gone
    assert trust["tp"] > 0, kind
    assert 0 < trust["time_to_detect_s"]["0"] <= 0.5, (kind, trust["time_to_detect_s"])
    if kind == "flood":
        # beacon_rate catches it: the store's beacon of cav1 is a copy (sent first, kept: same time),
        # its seq 2^20 ahead of the last one's at every step; each of the 3 detecting followers flags
        # all 400 beacons of the window, and the first real one after it (seq going back: 3 fp)
        rate = m_on["misbehaviour"]["total"]["beacon_rate"]
        assert (rate["tp"], rate["fn"], rate["fp"], rate["time_to_detect_s"]["0"]) == (1200, 0, 3, 0.1)
        # distrust 0.2 s in; after the window trust recovers 0.02 per beacon from 0: 25 more steps
        assert (trust["tp"], trust["fn"], trust["fp"]) == (1197, 3, 75)
        # detection costs a little: cav1's true beacons are dropped, its followers fall back to the radar
        assert 0.0 < _max_speed_change_mps(on, baseline) < 0.5
    if kind == "sybil":  # two fake vehicles in the gap: detection halves the harm, it does not undo it
        assert _min_gap_m(on) > gap_m + 3.0, (_min_gap_m(on), gap_m)
    else:
        assert _min_gap_m(on) > base_gap_m - 0.1, (kind, _min_gap_m(on), base_gap_m)
        assert _max_speed_change_mps(on, baseline) < 1.5, (kind, _max_speed_change_mps(on, baseline))


def test_every_attack_is_in_the_recording(tmp_path):
    # one in-process run with each attack in a window of its own: the MCAP's /attacks holds them all
    import subprocess
    import sys

    from testbed.record.mcap_io import read_mcap

    entries = [f"{{kind: {kind}, {ATTACKS[kind]}, from_s: {2 + 2 * i}, until_s: {3 + 2 * i}}}"
               for i, kind in enumerate(sorted(ATTACKS))]
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "inprocess", "--rerun", "none",
                        "--set", "duration_s=30", "--set", f"attackers=[{', '.join(entries)}]", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    got = [r.obj() for r in read_mcap(out / "run.mcap").records if r.topic == "/attacks"]
    assert [a["kind"] for a in got] == sorted(ATTACKS)
    assert [(a["from_s"], a["until_s"]) for a in got] == [(2.0 + 2 * i, 3.0 + 2 * i) for i in range(len(ATTACKS))]
