"""A cut-short run made readable (issue #19, "recordings survive"; testbed/record/recover.py).

* a recorder killed by a declared fault: ``testbed run`` exits 0 and leaves a run.mcap that the
  standard MCAP reader opens (rewritten with its summary), the truncated original kept beside it;
* a coordinator killed from outside: the run fails within seconds (not after a readiness timeout),
  every other process stops cleanly (by itself, on the coordinator's liveliness token), and ``testbed recover`` rebuilds trajectories.csv and
  metrics.json (``complete: false``) up to the last recorded step, saying how much was lost.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from proctools import StateSubscription, procs_with

from testbed.bus.zenoh_conf import client_config
from testbed.config.scenario import load_scenario
from testbed.engines.lockstep import LockstepError, run_multiprocess

pytestmark = pytest.mark.faults  # run by .ci/run (pytest -m faults), not in the default suite

IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]


def _testbed(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed", *args], capture_output=True, text=True, timeout=timeout)


def _summary_counts(path: Path) -> dict[str, int]:
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    return {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}


def test_a_recorder_killed_by_a_declared_fault_leaves_a_standard_mcap(tmp_path):
    out = tmp_path / "run"
    p = _testbed("run", "paper-platoon", "--mode", "lockstep", "--duration-s", "40", "--rerun", "none",
                 "--set", "faults=[{process: recorder, action: kill, at_s: 20}]", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "recovered:" in p.stderr and "run.truncated.mcap" in p.stderr, p.stderr
    counts = _summary_counts(out / "run.mcap")  # the standard reader: a summary section
    # up to the kill (20 s of 40) less the chunk in progress (at most 1 s of wall clock): not to the end
    assert counts.get("/truth/cav1", 0) < 401 and counts["/run/scenario"] == 1
    assert (out / "run.truncated.mcap").is_file()
    m = json.loads((out / "metrics.json").read_text())
    assert m["processes"]["recorder"]["exit_code"] == -signal.SIGKILL and m["processes"]["recorder"]["ok"]
    again = _testbed("recover", str(out))
    assert again.returncode == 0 and "nothing to recover" in again.stdout


def test_a_killed_coordinator_fails_fast_and_recover_keeps_what_was_recorded(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=60"])
    out = tmp_path / "run"
    t: dict = {}
    sessions: list = []

    def on_ready(run_id: str, endpoint: str) -> None:  # SIGKILL the coordinator once cav4's state 200 is seen
        t["run"] = run_id
        pid = next(p for p in procs_with(run_id) if b"testbed\0coordinator\0" in Path(f"/proc/{p}/cmdline").read_bytes())
        z = zenoh.open(client_config(endpoint))
        sessions.append(z)

        def on_state(m) -> None:
            if m.k >= 200 and "kill" not in t:
                t["kill"], t["kill_unix_s"] = time.monotonic(), time.time()
                os.kill(pid, signal.SIGKILL)

        t["sub"] = StateSubscription(z, run_id, on_state, IDS, "cav4")

    try:
        with pytest.raises(LockstepError, match="killed by signal 9"):
            run_multiprocess(s, out, on_ready=on_ready, max_wall_s=180, insecure=True)
        t["raised"] = time.monotonic()
    finally:
        t.get("sub") and t["sub"].undeclare()
        for z in sessions:
            z.close()
    launcher = json.loads((out / "procs" / "launcher.json").read_text())
    seen_s = launcher["failure"]["wall_unix_s"] - t["kill_unix_s"]
    assert 0.0 <= seen_s < 1.0, seen_s  # reported within 1 s (it was a 60 s readiness timeout, then 10 s)
    assert t["raised"] - t["kill"] < 70.0  # and the recorder wrote what it had queued before it closed
    codes = launcher["exit_codes"]
    assert codes["coordinator"] == -signal.SIGKILL
    assert codes["recorder"] == 0, codes  # it closed the recording: "the coordinator is gone"
    for name in ("channel", *IDS):  # each left by itself on the coordinator's loss (1: the run could not
        log = (out / "procs" / f"{name}.log").read_text()  # go on), or was stopped by the launcher first (0)
        assert (codes[name] == 1 and "the coordinator is gone: the run cannot go on" in log) or codes[name] == 0, \
            (name, codes[name], log[-500:])
    assert procs_with(t["run"]) == []
    assert not (out / "metrics.json").exists()
    p = _testbed("recover", str(out))
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["n_steps"] == 601 and 200 <= m["steps_recorded"] < 601, m["steps_recorded"]
    rows = (out / "trajectories.csv").read_text().splitlines()
    assert len(rows) == 1 + 5 * m["steps_recorded"]
    assert f"steps 0..{m['steps_recorded'] - 1} of 0..600" in p.stdout


def test_a_whole_run_killed_leaves_a_recording_that_recover_makes_readable(tmp_path):
    """SIGKILL of the launcher and every process of the run at once (the process group)."""
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "lockstep",
                            "--rerun", "none", "--out", str(out)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not ((out / "run.mcap").is_file()
                                                   and (out / "run.mcap").stat().st_size > 200_000):
            time.sleep(0.1)  # polling a file's size: no readiness signal says "some steps recorded"
        assert (out / "run.mcap").is_file(), "the run never started recording"
    finally:
        os.killpg(run.pid, signal.SIGKILL)
        run.wait(timeout=30)
    deadline = time.monotonic() + 30
    while procs_with(str(out)) and time.monotonic() < deadline:
        time.sleep(0.1)  # the group's children may take a moment to be reaped by init
    assert procs_with(str(out)) == []
    with (out / "run.mcap").open("rb") as fh:  # what a killed writer leaves: no summary (or no footer)
        try:
            opened = make_reader(fh).get_summary() is not None
        except Exception:  # noqa: BLE001 - the standard reader refuses the truncated file
            opened = False
    assert not opened
    p = _testbed("recover", str(out))
    assert p.returncode == 0, p.stderr
    assert _summary_counts(out / "run.mcap")["/truth/cav1"] > 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and 0 < m["steps_recorded"] < 2001
