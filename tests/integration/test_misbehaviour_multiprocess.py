"""Misbehaviour detection in the multi-process engines: with an attacker and every CAV's detector
on, lockstep gives exactly the in-process numbers (trajectories.csv byte for byte; metrics.json,
whose ``misbehaviour`` is built from each step's detection that the vehicles' states carry, apart
from mode, timing and the launcher's account), and real time records and detects the attack too.
Real processes, Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import json

import pytest

from testbed.common.metrics import compute_metrics
from testbed.common.rundir import write_run
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess
from testbed.engines.lockstep import run_multiprocess
from testbed.record.report import from_mcap


def attacked(duration_s: float, from_s: float, until_s: str = ".inf", *more: str):
    return load_scenario("paper-platoon", [*more,
        "vehicles.*.controller.model=idm", "vehicles.*.misbehaviour.enabled=true", f"duration_s={duration_s}",
        f"attackers=[{{kind: constant_position_offset, vehicle: cav1, offset_m: -10, from_s: {from_s}, "
        f"until_s: {until_s}}}]"])


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_lockstep_with_detection_equals_inprocess(tmp_path):
    s = attacked(25, 10, "20")
    ref = tmp_path / "inprocess"
    result = run_inprocess(s)
    write_run(result, compute_metrics(result), ref)
    out = tmp_path / "lockstep"
    m = run_multiprocess(s, out, mode="lockstep", rerun="none", max_wall_s=180)
    assert (out / "trajectories.csv").read_bytes() == (ref / "trajectories.csv").read_bytes()
    want = json.loads((ref / "metrics.json").read_text())
    for d in (m, want):
        for key in ("mode", "timing", "processes", "faults"):
            d.pop(key, None)
    assert m == want
    trust = m["misbehaviour"]["vehicles"]["cav2"]["trust"]
    assert trust["tp"] + trust["fn"] == 100 and trust["tpr"] > 0.8 and trust["time_to_detect_s"]["0"] <= 0.5
    # the recording holds it too: the report rebuilt from the MCAP scores the same detections
    rebuilt = from_mcap(out / "run.mcap").metrics
    assert rebuilt["misbehaviour"] == m["misbehaviour"] and rebuilt["attacks"] == m["attacks"]


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_realtime_records_and_detects_the_attack(tmp_path):
    # in real time the channel's radar reads each vehicle's newest truth, which may be a step old
    # (about 1.6 m here): the sensor check's tolerance allows for one step (docs/misbehaviour.md)
    s = attacked(6, 2, ".inf", "vehicles.*.misbehaviour.sensor_gap_tol_m=3")
    m = run_multiprocess(s, tmp_path / "rt", mode="realtime", rerun="none", max_wall_s=120)
    assert m["attacks"][0]["attacker"] == "cav1" and m["attacks"][0]["until_s"] is None
    trust = m["misbehaviour"]["vehicles"]["cav2"]["trust"]
    assert trust["tp"] > 30 and trust["fp"] == 0, trust  # about 40 attacked beacons, every one after the first
    assert trust["time_to_detect_s"]["0"] is not None and trust["time_to_detect_s"]["0"] < 0.5
