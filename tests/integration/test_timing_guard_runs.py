"""The real-time fidelity guard on real runs (real Zenoh on 127.0.0.1, one OS process per vehicle):

* limits no run can meet (``timing.max_step_jitter_p99_s: 1e-9``) mark the run ``timing_degraded``
  with its violations listed and a WARNING per limit on stderr; the run exits 0, and 3 under
  ``--strict-timing``; a limit that is met is not listed;
* a genuinely overloaded run (paper-platoon at a 2 ms step: five vehicles, the channel relaying
  10,000 beacons/s on two cores) is marked degraded by the default limits and ``--strict-timing``
  exits 3;
* a virtual-time run has no verdict: ``--strict-timing`` changes nothing.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from proctools import procs_with

pytest.importorskip("zenoh")

from testbed.cli import EXIT_TIMING_DEGRADED  # noqa: E402

RUN_TIMEOUT_S = 180
FIGURES = {"step_jitter_p99_s", "latency_error_p99_s", "step_overrun_fraction", "late_delivery_fraction",
           "sensor_missed_fraction"}


def run(out: Path, *args: str, mode: str = "realtime") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", mode,
                           "--rerun", "none", "--out", str(out), *args],
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S)


def metrics_of(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


def assert_complete_run(out: Path) -> None:
    """The run itself went as it should: every process ok, nothing left running."""
    m = metrics_of(out)
    assert all(o["ok"] for o in m["processes"].values()), m["processes"]
    run_id = json.loads((out / "procs" / "coordinator.json").read_text())["run_id"]
    assert procs_with(run_id) == []


UNMEETABLE = ["--duration-s", "2", "--set", "timing.max_step_jitter_p99_s=1e-9",
              "--set", "timing.max_latency_error_p99_s=1e-9", "--set", "timing.max_step_overrun_fraction=1",
              "--set", "timing.max_late_delivery_fraction=1", "--set", "timing.max_sensor_missed_fraction=1"]


@pytest.mark.parametrize("strict", [False, True], ids=["warn", "strict"])
def test_unmeetable_limits_mark_the_run_degraded(tmp_path, strict):
    out = tmp_path / "rt"
    p = run(out, *UNMEETABLE, *(["--strict-timing"] if strict else []))
    assert p.returncode == (EXIT_TIMING_DEGRADED if strict else 0), p.stderr
    m = metrics_of(out)
    assert m["timing_degraded"] is True
    got = {v["figure"]: v for v in m["timing_violations"]}
    # overruns, late deliveries and missed sensor readings <= 100 % always hold
    assert set(got) == {"step_jitter_p99_s", "latency_error_p99_s"}
    # every CAV of paper-platoon awaits its sensor reading (the lead, scripted, does not): counted
    assert isinstance(m["timing"]["sensor_missed"], int) and 0 <= m["timing"]["sensor_missed_fraction"] <= 1
    assert got["step_jitter_p99_s"]["limit"] == 1e-9
    assert got["step_jitter_p99_s"]["value"] == m["timing"]["step_jitter_p99_s"] > 1e-9
    worst = m["timing"]["latency_error_worst_link"]
    assert got["latency_error_p99_s"]["value"] == m["channel"]["links"][worst]["latency_error_p99_s"] == max(
        link["latency_error_p99_s"] for link in m["channel"]["links"].values())
    assert m["timing"]["limits"]["max_step_jitter_p99_s"] == 1e-9
    assert "WARNING: timing degraded: step_jitter_p99_s" in p.stderr
    assert "exceeds timing.max_step_jitter_p99_s 1e-06 ms" in p.stderr
    assert "exceeds timing.max_latency_error_p99_s 1e-06 ms" in p.stderr
    assert "step_overrun_fraction" not in p.stderr
    assert "timing fidelity DEGRADED: step jitter p99" in p.stdout
    assert_complete_run(out)


def test_an_overloaded_run_is_degraded_by_the_default_limits(tmp_path):
    out = tmp_path / "overload"
    # 500 steps of 2 ms: each of the five vehicles steps at 500 Hz, the channel relays 20 links x 500 Hz
    p = run(out, "--set", "step_s=0.002", "--duration-s", "1", "--strict-timing")
    assert p.returncode == EXIT_TIMING_DEGRADED, p.stderr
    m = metrics_of(out)
    assert m["timing_degraded"] is True and m["timing"]["limits"] == {
        "max_step_jitter_p99_s": 1e-3, "max_latency_error_p99_s": 1e-3, "max_step_overrun_fraction": 1e-3,
        "max_late_delivery_fraction": 1e-2, "max_sensor_missed_fraction": 1e-2}
    assert m["timing_violations"] and {v["figure"] for v in m["timing_violations"]} <= FIGURES
    for v in m["timing_violations"]:
        assert v["value"] > v["limit"] and f"WARNING: timing degraded: {v['figure']}" in p.stderr
    assert f"--strict-timing: exit {EXIT_TIMING_DEGRADED}" in p.stderr
    assert_complete_run(out)


def test_virtual_time_has_no_verdict(tmp_path):
    out = tmp_path / "inprocess"
    p = run(out, "--duration-s", "2", "--strict-timing", "--set", "timing.max_step_jitter_p99_s=1e-9",
            mode="inprocess")
    assert p.returncode == 0, p.stderr
    m = metrics_of(out)
    assert "timing_degraded" not in m and "timing_violations" not in m
    assert "no timing verdict" in p.stderr and "timing fidelity" not in p.stdout
