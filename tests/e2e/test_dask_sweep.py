"""A sweep on a local Dask cluster loses no run when a worker is killed mid-sweep (issue #20).

Two helper processes each start a ``distributed.LocalCluster`` of two single-threaded workers on
127.0.0.1 and run the reduced sweep of tests/reduced_sweep.py (15 cells x 2 seeds, one cell per
chunk) on it. As soon as the first chunk's cell is written, the helper SIGKILLs a worker that is
running a chunk at that moment (the scheduler's ``processing`` says which):

* with Dask's default ``allowed-failures`` the scheduler gives the lost chunk to another worker
  (the nanny restarts the killed one) and the sweep finishes with every run;
* with ``allowed-failures: 0`` the lost chunk fails (``KilledWorker``): the sweep exits 1, keeps
  every finished cell, and the same command run again resumes with the cells that are missing.

Both give ``results.csv`` byte-identical to the local executor's (the suite's run of the same grid,
tests/conftest.py). dask is in the test extra: this
test fails, not skips, without it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import distributed  # noqa: F401 - the test extra has it; a missing dask is a failure, not a skip
import pytest
import yaml
from reduced_sweep import BASE_SET, GRID  # 15 feasible cells x 2 seeds

from testbed.studies import sweep


HELPER = """
import json, os, signal, sys
import dask
from distributed import Client, LocalCluster
import testbed.studies.sweep as sweep

class KillOnce(sweep.DaskExecutor):
    '''The Dask executor; after the first finished chunk, SIGKILL a worker that runs a chunk.'''

    def __init__(self, address, client):
        super().__init__(address)
        self.client, self.killed = client, None

    def run(self, work, engine, done):
        def first_then_kill(results):
            done(results)
            if self.killed is None:
                busy = [w for w, keys in self.client.processing().items() if keys]
                pids = self.client.run(os.getpid)
                self.killed = {"worker": busy[0], "running": len(self.client.processing()[busy[0]]),
                               "done_before": len(results)}
                os.kill(pids[busy[0]], signal.SIGKILL)
        super().run(work, engine, first_then_kill)

if __name__ == "__main__":  # the nannies spawn: they re-import this file
    sweep_file, out, allowed = sys.argv[1], sys.argv[2], int(sys.argv[3])
    with dask.config.set({"distributed.scheduler.allowed-failures": allowed}):
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, worker_dashboard_address=None,
                          scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"}) as cluster:
            with Client(cluster) as client:
                ex = KillOnce(cluster.scheduler_address, client)
                outcome = sweep.run_sweep(sweep_file, out, executor=ex, quiet=True, runs_per_chunk=2)
    print(json.dumps({"status": outcome.status, "computed": outcome.computed_cells, "killed": ex.killed}))
    sys.exit(outcome.status)
"""


def _sweep_file(tmp_path: Path) -> Path:
    spec = {"name": "killed", "scenario": "paper-perturbation", "set": BASE_SET, "grid": GRID, "seeds": 2,
            "infeasible": "skip"}
    path = tmp_path / "killed.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False), encoding="utf-8")
    return path


def _helper(tmp_path: Path, sweep_file: Path, out: Path, allowed_failures: int) -> tuple[int, dict]:
    helper = tmp_path / "kill_helper.py"
    helper.write_text(HELPER, encoding="utf-8")
    p = subprocess.run([sys.executable, str(helper), str(sweep_file), str(out), str(allowed_failures)],
                       capture_output=True, text=True, cwd=tmp_path, timeout=240, check=False)
    lines = p.stdout.strip().splitlines()
    assert lines, p.stderr[-3000:]
    return p.returncode, json.loads(lines[-1])


@pytest.mark.faults  # a killed worker (pytest -m faults; .ci/run runs them)
def test_killed_worker_loses_no_run_and_a_failed_chunk_resumes(tmp_path, reduced_sweep):
    path = _sweep_file(tmp_path)
    _, local, p = reduced_sweep  # the same grid and seeds on the local executor (tests/conftest.py)
    assert p.returncode == 0, p.stderr
    expected = (local / "results.csv").read_bytes()
    assert expected.count(b"\n") == 1 + 30

    # default allowed-failures: the chunk the dead worker ran is rescheduled, nothing is lost
    code, info = _helper(tmp_path, path, tmp_path / "rescheduled", allowed_failures=3)
    assert code == 0 and info["status"] == 0, info
    assert info["killed"]["running"] >= 1 and info["killed"]["worker"].startswith("tcp://127.0.0.1:")
    assert info["computed"] == 15
    assert (tmp_path / "rescheduled" / "results.csv").read_bytes() == expected

    # allowed-failures 0: the killed chunk fails the sweep, the finished cells stay, a re-run resumes
    out = tmp_path / "failed"
    code, info = _helper(tmp_path, path, out, allowed_failures=0)
    assert code == 1 and info["status"] == 1, info
    assert not (out / "results.csv").exists()
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    assert 1 <= len(kept) < 15
    again = sweep.run_sweep(str(path), out, jobs=1, quiet=True, runs_per_chunk=2)
    assert again.status == 0 and again.computed_cells == 15 - len(kept)
    assert {p: (out / "cells" / p).stat().st_mtime_ns for p in kept} == kept  # not recomputed
    assert (out / "results.csv").read_bytes() == expected
