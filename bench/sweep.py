"""Benchmark, sweep: the research-scale sweep of issue #20 on the local executor and on Dask.

``comm-reliability-large`` (scenarios/sweeps/: 225 cells x 80 seeds = 18,000 runs of
paper-perturbation, 200 s at 0.1 s) run three times, each in a fresh process and output folder:

* the local executor (``--jobs 2``, spawned worker processes), the figure of the goal (< 120 s);
* a local Dask distributed cluster (``--dask-local``) of 2 workers and of 1 (single-threaded
  worker processes, every listener on 127.0.0.1).

Reported: wall time of each (the whole command: expansion, the runs, results.csv, the Parquet
tables, summary.json and the report), runs per second, the scaling efficiency of Dask
(``T(1 worker) / (2 x T(2 workers))``), Dask's overhead over the local executor at the same worker
count (``T(dask, 2) - T(local, 2)``, cluster start-up and scheduling included), and whether every
``results.csv`` has the local executor's bytes. ``--quick``: 8 seeds instead of 80 (1,800 runs).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import ROOT, goal

NAME = "sweep"
SWEEP = "comm-reliability-large"
FULL = {"sweep": SWEEP, "seeds": None, "jobs": 2, "dask_workers": (2, 1)}
QUICK = {"sweep": SWEEP, "seeds": 8, "jobs": 2, "dask_workers": (2, 1)}
GOAL_S = 120.0

RUN = """
import sys
from pathlib import Path
from testbed.studies.sweep import DaskExecutor, run_sweep
name, out, jobs, dask, seeds = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
executor = DaskExecutor(local_workers=dask) if dask else None
outcome = run_sweep(name, Path(out), jobs=jobs, executor=executor, quiet=True,
                    seeds=None if seeds == "-" else int(seeds))
sys.exit(outcome.status)
"""


def _one(cfg: dict, out: Path, *, dask: int = 0) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    seeds = "-" if cfg["seeds"] is None else str(cfg["seeds"])
    load_before = os.getloadavg()
    started = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", RUN, cfg["sweep"], str(out), str(cfg["jobs"]), str(dask), seeds],
                       capture_output=True, text=True, env=env, timeout=3600, check=False)
    wall = time.perf_counter() - started
    csv = out / "results.csv"
    ok = p.returncode == 0 and csv.is_file()
    runs = csv.read_bytes().count(b"\n") - 1 if ok else None
    return {"executor": f"dask-local {dask}" if dask else f"local --jobs {cfg['jobs']}", "workers": dask or cfg["jobs"],
            "status": p.returncode, "wall_s": wall, "runs": runs, "runs_per_s": runs / wall if runs else None,
            "results_sha256": hashlib.sha256(csv.read_bytes()).hexdigest() if ok else None,
            "load_before": list(load_before), "load_after": list(os.getloadavg()),
            "stderr_tail": None if ok else p.stderr[-2000:]}


def run(*, quick: bool, log=print) -> dict:
    cfg = QUICK if quick else FULL
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        local = _one(cfg, Path(tmp) / "local")
        log(f"  sweep {cfg['sweep']}: local x{cfg['jobs']}: {local['wall_s']:.1f} s, {local['runs']} runs "
            f"(load {local['load_before'][0]:.1f} -> {local['load_after'][0]:.1f})")
        rows.append(local)
        for n in cfg["dask_workers"]:
            r = _one(cfg, Path(tmp) / f"dask{n}", dask=n)
            r["same_bytes_as_local"] = r["results_sha256"] is not None and r["results_sha256"] == local["results_sha256"]
            log(f"  sweep {cfg['sweep']}: dask-local {n}: {r['wall_s']:.1f} s, same bytes: {r['same_bytes_as_local']} "
                f"(load {r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f})")
            rows.append(r)
    by = {r["executor"]: r for r in rows}
    d2, d1 = by.get("dask-local 2"), by.get("dask-local 1")
    eff = d1["wall_s"] / (2 * d2["wall_s"]) if d1 and d2 and d1["status"] == 0 and d2["status"] == 0 else None
    overhead = d2["wall_s"] - local["wall_s"] if d2 and d2["status"] == 0 and local["status"] == 0 else None
    figures = {"config": cfg, "runs": rows, "dask_scaling_efficiency": eff, "dask_overhead_s": overhead}
    goals = {"sweep_18000": goal(f"{cfg['sweep']} ({local['runs'] or 'n/a'} runs) on the local executor "
                                 f"in < {GOAL_S:.0f} s", "wall s", GOAL_S, higher_is_better=False,
                                 value=local["wall_s"] if local["status"] == 0 else None)}
    notes = [f"{r['executor']} failed: {r['stderr_tail']}" for r in rows if r["status"] != 0]
    return {"figures": figures, "goals": goals, "notes": notes}


def table(result: dict) -> list[tuple[str, str]]:
    f = result["figures"]
    out = []
    for r in f["runs"]:
        same = "" if "same_bytes_as_local" not in r else f", results.csv {'=' if r['same_bytes_as_local'] else '!='} local"
        out.append((f"{f['config']['sweep']} {r['executor']}",
                    f"{r['wall_s']:.1f} s, {r['runs']} runs{same} (load {r['load_before'][0]:.1f})"))
    eff, ov = f.get("dask_scaling_efficiency"), f.get("dask_overhead_s")
    out.append(("Dask scaling efficiency 1 -> 2 workers, overhead over local at 2",
                f"{'n/a' if eff is None else f'{eff:.2f}'}, {'n/a' if ov is None else f'{ov:+.1f} s'}"))
    return out
