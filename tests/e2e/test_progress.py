"""Progress on a terminal: a multi-process run shows simulated time, the real-time factor and V2X
losses on a terminal (a pseudo-terminal here), and nothing when stderr is not one or with --quiet."""

from __future__ import annotations

import subprocess
import sys

from terminal import on_a_terminal

ARGS = ["run", "lossy-v2x", "--mode", "lockstep", "--duration-s", "40", "--rerun", "none"]
# the controls (--quiet; stderr on a pipe): the same run, shorter. On a terminal the bar and its real-time
# factor are there from the first steps on (tqdm redraws every 0.25 s), so 10 s of lockstep is long enough
# to show them; the controls show none
CONTROL_ARGS = [*ARGS[:5], "10", *ARGS[6:]]


def _on_a_terminal(argv: list[str], cwd) -> tuple[int, str]:
    """Run ``python -m testbed ARGV`` with stderr on a 120-column pseudo-terminal; (status, what it showed)."""
    p = on_a_terminal(argv, cwd)
    return p.returncode, p.stderr


def test_a_multiprocess_run_shows_progress_on_a_terminal(tmp_path):
    code, shown = _on_a_terminal([*ARGS, "--out", str(tmp_path / "tty")], tmp_path)
    assert code == 0, shown[-2000:]
    lines = [x for x in shown.replace("\r", "\n").splitlines() if "real time" in x]
    assert lines, shown[-2000:]
    last = lines[-1]
    assert last.startswith("lossy-v2x (lockstep): ") and "/40.0 s |" in last
    sim_s = float(last.split(": ", 1)[1].split("/", 1)[0])
    assert 20.0 <= sim_s <= 40.0, last
    lost, sent = (int(x) for x in last.split("V2X lost ", 1)[1].split(" of "))
    assert sent > 1000 and 0.05 < lost / sent < 0.5, last  # lossy-v2x: PDR 0.8


def test_no_progress_when_quiet_or_not_a_terminal(tmp_path):
    code, shown = _on_a_terminal([*CONTROL_ARGS, "--out", str(tmp_path / "quiet"), "--quiet"], tmp_path)
    assert code == 0 and "real time" not in shown, shown[-2000:]
    p = subprocess.run([sys.executable, "-m", "testbed", *CONTROL_ARGS, "--out", str(tmp_path / "pipe")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "real time" not in p.stderr and "\r" not in p.stderr


def test_testbed_paper_shows_its_runs_on_a_terminal(paper_on_a_terminal):
    out, p = paper_on_a_terminal  # `testbed paper --out DIR`, stderr on a terminal (tests/conftest.py)
    code, shown = p.returncode, p.stderr
    assert code == 0, shown[-2000:]
    lines = [x for x in shown.replace("\r", "\n").splitlines() if x.startswith("testbed paper: ")]
    assert lines, shown[-2000:]
    assert any(x.startswith("testbed paper: 14/14 |") for x in lines), lines[-3:]
    assert any(x.endswith(", variant sensor_first") for x in lines), lines[-3:]
    assert (out / "paper.json").is_file()
