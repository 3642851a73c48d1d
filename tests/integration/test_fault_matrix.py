"""The fault-injection matrix (issue #19): each process kind x {SIGKILL, SIGSTOP for 2 s}, declared
in the scenario (``faults:``), through ``testbed run`` as a user runs it (lockstep, real processes on
127.0.0.1). Every cell: exit 0 (the fault is part of the experiment), the fault and every process's
exit in metrics.json, a kill reported lost within 1 s and a pause not at all, no collision (a
fallback exists for each: a ghost, the sensor), and a
run.mcap the standard MCAP reader opens (after a killed recorder: rewritten by ``testbed recover``,
which ``testbed run`` calls). Malformed input per process kind is in test_multiprocess.py
(``test_malformed_payloads_are_dropped_and_counted``) and test_faults.py (control payloads).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
from mcap.reader import make_reader

pytestmark = pytest.mark.faults  # run by .ci/run (pytest -m faults), not in the default suite

DURATION_S, AT_S = 12, 4.0


@pytest.mark.parametrize("process", ["cav2", "channel", "recorder"])
@pytest.mark.parametrize("action", ["kill", "pause"])
def test_a_declared_fault_runs_to_the_end(tmp_path, process, action):
    fault = f"{{process: {process}, action: {action}, at_s: {AT_S}" + (", pause_s: 2.0}" if action == "pause" else "}")
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "lockstep", "--rerun",
                        "none", "--duration-s", str(DURATION_S), "--set", f"faults=[{fault}]", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert [(f["process"], f["action"]) for f in m["faults"]] == [(process, action)]
    assert AT_S <= m["faults"][0]["fired_at_s"] < AT_S + 1.0
    o = m["processes"][process]
    assert o["ok"] and o["exit_code"] == (-signal.SIGKILL if action == "kill" else 0), o
    assert all(x["ok"] and x["exit_code"] == 0 for name, x in m["processes"].items() if name != process)
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 0
    with (out / "run.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    truths = {summary.channels[c].topic: count for c, count in summary.statistics.channel_message_counts.items()}
    n = DURATION_S * 10 + 1
    if process == "recorder" and action == "kill":
        # up to the kill, less the chunk in progress (at most FLUSH_EVERY_S = 1 s of wall clock, which a
        # fast lockstep run may fill with all of its first seconds): fewer than the run's, maybe none
        assert truths.get("/truth/cav1", 0) < n and (out / "run.truncated.mcap").is_file()
    else:
        assert truths["/truth/cav1"] == n
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    lost = [e for e in events if e["kind"] == "process_lost"]
    if action == "kill":  # every process kind's loss is reported within 1 s (liveliness)
        assert [e["subject"] for e in lost] == [process], lost
        assert 0.0 <= lost[0]["wall_unix_s"] - m["faults"][0]["wall_unix_s"] < 1.0, lost
    else:  # a 2 s pause is not a loss (Zenoh's lease is longer)
        assert lost == [], lost
    if process == "cav2" and action == "kill":  # its ghost drove on
        # lost at the tick the coordinator waited for: the one before the truth that fired the fault, or later
        assert [e["subject"] for e in lost] == ["cav2"] and AT_S - 0.1 - 1e-9 <= lost[0]["t_s"] < AT_S + 1.0, lost
