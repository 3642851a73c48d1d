"""The reduced sweep several end-to-end tests read (tests/e2e/test_sweep.py, test_parquet_tables.py,
test_dask_sweep.py): the five controllers x two PDRs x two burst lengths on paper-perturbation, 25 s,
2 seeds; pdr 0.4 x burst 1 is infeasible, so 15 cells run (30 runs) and 5 are skipped.
tests/conftest.py runs it once for the suite (``reduced_sweep``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

BASE_SET = {"duration_s": 25, "metrics.stability_window_s": [10, 25],
            "channel.drops": {"kind": "gilbert_elliott", "mean_burst_len": 1}}
MODELS = ["iadm", "idm", "acc", "cacc", "ploeg"]
GRID = [
    {"name": "controller", "path": "vehicles.*.controller.model", "values": MODELS},
    {"name": "pdr", "path": "channel.pdr.value", "values": [1.0, 0.4]},
    {"name": "burst", "path": "channel.drops.mean_burst_len", "values": [1, 5]},
]  # pdr 0.4 x burst 1 is infeasible: 15 cells run, 5 are skipped
OVERVIEW = {"overview": {"x": "pdr"}}


def write_sweep(tmp_path: Path, name="reduced", **fields) -> Path:
    spec = {"name": name, "scenario": "paper-perturbation", "set": BASE_SET, "grid": GRID,
            "seeds": 2, "infeasible": "skip", **fields}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False), encoding="utf-8")
    return path


def cli(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m testbed.studies.sweep`` in a subprocess: whatever processes it spawns (worker pools,
    Dask nannies, multiprocessing's resource tracker) end with it."""
    return subprocess.run([sys.executable, "-m", "testbed.studies.sweep", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, check=False)


def run_reduced(tmp: Path) -> tuple[Path, Path, subprocess.CompletedProcess]:
    """The reduced sweep (with its overview report) through the command line on two local worker
    processes (the default executor): (the folder of ``reduced.yaml``, the sweep's folder, the process)."""
    out = tmp / "out"
    p = cli(str(write_sweep(tmp, report=OVERVIEW)), "--out", str(out), "--jobs", "2", cwd=tmp)
    return tmp, out, p
