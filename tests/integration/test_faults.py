"""Faults and bad control input in real multi-process runs (issue #19): the exit status tells the truth.

* a fault the scenario declares (``faults:``) is part of the experiment: the run exits 0 and
  ``metrics.json`` records it and every process's exit; a paused vehicle in lockstep changes no number;
* an undeclared kill of a vehicle fails the run, naming the process and the signal (the run still
  went on with its ghost and wrote its metrics);
* a forged ``abort`` on the control key ends the vehicles with 1: the run fails and says so;
* an undecodable control payload is counted and dropped: the recording goes on to the end.

Real processes and Zenoh sessions on 127.0.0.1 (the launcher's own router).
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from proctools import StateSubscription, procs_with

from testbed.bus import keys
from testbed.bus.messages import encode_ctl
from testbed.bus.zenoh_conf import client_config
from testbed.common.metrics import compute_metrics
from testbed.common.rundir import write_run
from testbed.config.scenario import Fault, ScenarioError, load_scenario
from testbed.engines.inprocess import run_inprocess
from testbed.engines.lockstep import LockstepError, run_multiprocess

BLOCK = zenoh.CongestionControl.BLOCK  # an outsider's puts all reach the router (DROP, put's default, may not)

pytestmark = pytest.mark.faults  # run by .ci/run (pytest -m faults), not in the default suite

IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]


def _publish_at_tick(k_at: int, key_of, payload: bytes, sessions: list, done: dict):
    """An on_ready hook: put ``payload`` on ``key_of(run_id)`` once cav1's state of ``k_at`` is seen."""

    def on_ready(run_id: str, endpoint: str) -> None:
        z = zenoh.open(client_config(endpoint))
        sessions.append(z)
        done["run"] = run_id

        def on_state(m) -> None:
            if m.vehicle != "cav1" or m.k < k_at or "put" in done:
                return
            done["put"] = m.k
            z.put(key_of(run_id), payload, congestion_control=BLOCK)

        done["sub"] = StateSubscription(z, run_id, on_state, IDS)

    return on_ready


def _run_with_hook(s, out: Path, on_ready, sessions, done):
    try:
        return run_multiprocess(s, out, on_ready=on_ready, max_wall_s=180, insecure=True)
    finally:
        done.get("sub") and done["sub"].undeclare()
        for z in sessions:
            z.close()


def test_a_declared_pause_is_part_of_the_run_and_changes_no_number(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=20", "faults=[{process: cav2, action: pause, at_s: 5.0, pause_s: 2.0}]"])
    out = tmp_path / "paused"
    m = run_multiprocess(s, out, mode="lockstep", max_wall_s=180)
    assert [(f["process"], f["action"], f["pause_s"]) for f in m["faults"]] == [("cav2", "pause", 2.0)]
    assert 5.0 <= m["faults"][0]["fired_at_s"] < 5.5
    assert all(o["ok"] and o["exit_code"] == 0 for o in m["processes"].values()), m["processes"]
    assert m["processes"]["cav2"]["faults"][0]["action"] == "pause"
    ref = tmp_path / "inprocess"
    result = run_inprocess(s)
    write_run(result, compute_metrics(result), ref)
    assert (out / "trajectories.csv").read_bytes() == (ref / "trajectories.csv").read_bytes()
    assert m["timing"]["wall_s"] >= 2.0  # it did wait for the paused vehicle


def test_an_undeclared_kill_fails_the_run_and_names_the_process(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=30"])
    out = tmp_path / "killed"
    sessions: list = []
    done: dict = {}

    def on_ready(run_id: str, endpoint: str) -> None:
        # kill cav2 from outside once the run is stepping (cav1's state of step 5 seen), not at the
        # launcher's readiness: the coordinator may not have seen cav2's token yet, and would then
        # wait for a vehicle that never came up instead of losing one
        z = zenoh.open(client_config(endpoint))
        sessions.append(z)
        done["run"] = run_id
        pid = next(p for p in procs_with(run_id) if b"--id\0cav2" in Path(f"/proc/{p}/cmdline").read_bytes())

        def on_state(m) -> None:
            if m.vehicle != "cav1" or m.k < 5 or "killed" in done:
                return
            done["killed"] = m.k
            os.kill(pid, signal.SIGKILL)
        done["sub"] = StateSubscription(z, run_id, on_state, IDS)

    with pytest.raises(LockstepError) as err:
        _run_with_hook(s, out, on_ready, sessions, done)
    assert done["killed"] >= 5
    assert "cav2: killed by signal 9 (SIGKILL)" in str(err.value)
    assert "faults the scenario declares are part of the experiment" in str(err.value)
    m = json.loads((out / "metrics.json").read_text())  # the run went on (cav2 as a ghost) and scored
    assert m["processes"]["cav2"] == {"exit_code": -9, "faults": [], "ok": False,
                                      "why": "killed by signal 9 (SIGKILL)"}
    assert all(o["ok"] for name, o in m["processes"].items() if name != "cav2"), m["processes"]
    assert m["faults"] == []
    assert procs_with(done["run"]) == []


def test_a_forged_abort_fails_the_run(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=30"])
    out = tmp_path / "forged"
    sessions: list = []
    done: dict = {}
    hook = _publish_at_tick(100, keys.ctl, encode_ctl("abort", "forged"), sessions, done)
    with pytest.raises(LockstepError) as err:
        _run_with_hook(s, out, hook, sessions, done)
    text = str(err.value)
    for vid in IDS:
        assert f"{vid}: exited with status 1" in text, text
    assert procs_with(done["run"]) == []


def test_an_undecodable_control_payload_is_dropped_and_the_recording_goes_on(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=30"])
    out = tmp_path / "garbage-ctl"
    sessions: list = []
    done: dict = {}
    hook = _publish_at_tick(50, keys.ctl, b"\xff\x00 not a command", sessions, done)
    m = _run_with_hook(s, out, hook, sessions, done)
    assert done["put"] >= 50
    assert all(o["ok"] for o in m["processes"].values()), m["processes"]
    recorder = json.loads((out / "procs" / "recorder.json").read_text())
    assert recorder["ctl_ignored"] == 1 and recorder["finished"] == "ctl"
    with (out / "run.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert all(counts[f"/truth/{v}"] == 301 for v in IDS), counts  # to the end, not to step ~50


def test_faults_are_checked_by_validate():
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper-platoon", ["faults=[{process: coordinator, action: kill, at_s: 5}, "
                                        "{process: cav9, action: pause, at_s: 500}]"])
    text = "\n".join(err.value.lines())
    assert "faults.0.process: 'coordinator' is no process a fault can hit" in text
    assert "faults.1.process: 'cav9'" in text and "faults.1.at_s: 500 s is after the end of the run (200 s)" in text
    assert "faults.1.pause_s: a pause needs pause_s" in text
    assert Fault(process="cav1", action="stop", at_s=1.0).pause_s is None
