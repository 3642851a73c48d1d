"""The five controllers in the multi-process engines (issue #15): a mixed platoon of every model
on a lossy link gives in lockstep exactly the in-process numbers (trajectories.csv byte for byte,
metrics.json apart from mode, timing and the launcher's account of its processes), and the two
new built-in scenarios finish without collision on the wall clock (real time). Real processes,
Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import json

import pytest

from testbed.common.metrics import compute_metrics
from testbed.common.rundir import write_run
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess
from testbed.engines.lockstep import run_multiprocess

MIXED = [f"vehicles.cav{i + 1}.controller={{model: {m}}}" for i, m in enumerate(["acc", "cacc", "ploeg", "idm"])]


def test_a_mixed_platoon_of_every_model_in_lockstep_equals_inprocess(tmp_path):
    s = load_scenario("lossy-v2x", [*MIXED, "duration_s=40"])
    assert [v.controller.model for v in s.vehicles] == ["scripted", "acc", "cacc", "ploeg", "idm"]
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


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
@pytest.mark.parametrize("name", ["cacc-platoon", "ploeg-platoon"])
def test_the_new_platoons_run_on_the_wall_clock_without_collision(tmp_path, name):
    s = load_scenario(name, ["duration_s=15"])
    m = run_multiprocess(s, tmp_path / "rt", mode="realtime", rerun="none", max_wall_s=120)
    assert m["mode"] == "realtime"
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 5.0, m["platoon"]
    assert all(o["ok"] for o in m["processes"].values()), m["processes"]
