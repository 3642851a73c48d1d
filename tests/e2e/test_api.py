"""End to end: the Python API (testbed/api.py, docs/api.md) gives what the command line gives.

``testbed.run`` writes the run directory ``testbed run`` writes and hands back its Parquet tables as
pandas frames; its errors are the command's (ScenarioError naming the field and range, a non-empty
folder refused); ``testbed.sweep`` runs a reduced grid of a built-in sweep; ``import testbed``
stays cheap (the API is imported on first use).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

import testbed
from testbed.api import OutDirError, Run, Sweep
from testbed.cli import main
from testbed.config.scenario import ScenarioError, load_scenario
from testbed.studies.sweep import SweepError

ROOT = Path(__file__).resolve().parents[2]


def without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "timing"}


def test_import_testbed_imports_no_heavy_module_and_the_api_on_first_use():
    code = ("import sys, testbed; heavy = ('pandas', 'pyarrow', 'pydantic', 'numpy', 'testbed.api');"
            "print([m for m in heavy if m in sys.modules]); testbed.run;"
            "print('testbed.api' in sys.modules, 'pandas' in sys.modules, sorted(set(testbed.__all__) - set(dir(testbed))))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines() == ["[]", "True False []"]  # pandas only when a frame is read
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        testbed.nope  # noqa: B018


@pytest.fixture(scope="module")
def api_run(tmp_path_factory) -> Run:
    out = tmp_path_factory.mktemp("api") / "run"
    return testbed.run("paper-platoon", overrides={"duration_s": 20, "seed": 3}, out=out)


def test_run_returns_its_tables_as_frames(api_run):
    r = api_run
    assert isinstance(r, Run) and r.run_dir.is_dir()
    assert r.metrics_json == json.loads((r.run_dir / "metrics.json").read_text(encoding="utf-8"))
    assert r.metrics_json["duration_s"] == 20.0 and r.metrics_json["seed"] == 3
    assert isinstance(r.metrics, pd.DataFrame) and isinstance(r.trajectories, pd.DataFrame)
    assert list(r.metrics.columns) == ["scenario", "mode", "seed", "vehicle", "metric", "value", "unit"]
    assert r.trajectories["speed_mps"].dtype == "float64"
    assert len(r.trajectories) == 5 * 201  # 5 vehicles x (200 steps + the initial state)
    assert set(r.trajectories["vehicle"]) == {"lead", "cav1", "cav2", "cav3", "cav4"}
    collisions = r.metrics.query("vehicle.isna() and metric == 'platoon.collisions'")["value"]
    assert collisions.tolist() == [float(r.metrics_json["platoon"]["collisions"])]
    assert len(r.links) == len(r.metrics_json["channel"]["links"])
    assert r.rrd == r.run_dir / "run.rrd" and r.mcap.is_file()  # rerun="save", as the command line
    assert testbed.load(r.run_dir).metrics_json == r.metrics_json


def test_run_is_the_command_lines_run(api_run, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["run", "paper-platoon", "--duration-s", "20", "--seed", "3", "--rerun", "none",
                 "--out", str(out)]) == 0
    cli_metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert without_timing(cli_metrics) == without_timing(api_run.metrics_json)
    assert (out / "trajectories.csv").read_bytes() == (api_run.run_dir / "trajectories.csv").read_bytes()


def test_run_takes_a_loaded_scenario_and_list_overrides(tmp_path):
    s = load_scenario("free-road")
    r = testbed.run(s, overrides=["duration_s=1", "vehicles.*.controller.model=idm"], out=tmp_path / "r",
                    rerun="none")
    assert r.metrics_json["duration_s"] == 1.0 and r.rrd is None
    assert r.trajectories["t_s"].max() == pytest.approx(1.0)


def test_a_bad_override_is_the_command_lines_error_and_writes_nothing(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(ScenarioError) as err:
        testbed.run("paper-platoon", overrides={"vehicles.cav2.controller.aggressiveness": -1}, out=out)
    assert "--set vehicles.cav2.controller.aggressiveness: vehicles.cav2.controller.aggressiveness" in str(err.value)
    assert "greater than 0" in str(err.value)
    assert not out.exists()
    with pytest.raises(ValueError, match="mode 'fast'"):
        testbed.run("free-road", mode="fast", out=out)
    with pytest.raises(ValueError, match="allowed none, save, spawn, serve"):
        testbed.run("free-road", rerun="sometimes", out=out)
    with pytest.raises(ValueError, match="testbed run --rerun serve"):
        testbed.run("free-road", rerun="serve", out=out)
    assert not out.exists()


def test_a_non_empty_run_directory_is_replaced_only_with_force(tmp_path):
    out = tmp_path / "r"
    testbed.run("free-road", overrides={"duration_s": 1}, out=out, rerun="none")
    with pytest.raises(OutDirError, match="is not empty"):
        testbed.run("free-road", overrides={"duration_s": 2}, out=out, rerun="none")
    r = testbed.run("free-road", overrides={"duration_s": 2}, out=out, rerun="none", force=True)
    assert r.metrics_json["duration_s"] == 2.0


def test_a_default_run_directory_is_the_command_lines(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = testbed.run("free-road", overrides={"duration_s": 1}, rerun="none")
    assert r.run_dir.parent == Path("runs") and r.run_dir.name.startswith("free-road-")


def test_frames_without_pandas_name_the_extra(api_run, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas raises ImportError
    fresh = Run(api_run.run_dir)
    with pytest.raises(ImportError, match=r"v2x-testbed\[api\]"):
        fresh.metrics  # noqa: B018
    assert fresh.table("metrics").num_rows == len(api_run.metrics)  # pyarrow alone


def test_load_refuses_what_is_no_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a run directory"):
        testbed.load(tmp_path)


GRID = {"controller": ["iadm", "idm"], "pdr": [1.0, 0.6], "burst": [3], "latency_s": [0.1]}


def test_sweep_runs_a_reduced_builtin_grid(tmp_path):
    sw = testbed.sweep("comm-reliability", out=tmp_path / "sw", grid=GRID, seeds=2, workers=1, quiet=True)
    assert isinstance(sw, Sweep) and testbed.load(sw.sweep_dir).summary == sw.summary
    assert sw.summary["dims"] == {"controller": ["iadm", "idm"], "pdr": [1.0, 0.6], "burst": [3],
                                  "latency_s": [0.1]}
    m = sw.metrics
    assert list(m.columns[:6]) == ["cell_id", "controller", "param.pdr", "burst", "latency_s", "seed"]
    runs = m[["cell_id", "seed"]].drop_duplicates()
    assert len(runs) == 4 * 2
    collisions = m.query("vehicle.isna() and metric == 'platoon.collisions'")
    assert len(collisions) == 8 and set(collisions["controller"]) == {"iadm", "idm"}
    assert len(sw.links) > 0 and sw.report.is_file()


def test_sweep_errors_name_the_dimension(tmp_path):
    with pytest.raises(SweepError, match=r"grid: no dimension 'speed' in sweep 'comm-reliability' \(its "
                                         r"dimensions: controller, pdr, burst, latency_s\)"):
        testbed.sweep("comm-reliability", out=tmp_path / "x", grid={"speed": [1]})
    with pytest.raises(SweepError, match="workers: must be >= 1"):
        testbed.sweep("comm-reliability", out=tmp_path / "x", workers=0)
    with pytest.raises(SweepError, match="neither a file nor a built-in sweep"):
        testbed.sweep("nope", out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_a_reduced_sweep_has_a_default_folder_of_its_own():
    from testbed.studies.sweep import default_sweep_out

    full = default_sweep_out("comm-reliability")
    reduced = default_sweep_out("comm-reliability", GRID, 2)
    assert full == Path("runs/sweep-comm-reliability")
    assert reduced.parent == full.parent and reduced.name.startswith("sweep-comm-reliability-") and reduced != full
    assert default_sweep_out("comm-reliability", GRID, 2) == reduced  # the same reduction, the same folder


def test_sweep_takes_a_mapping(tmp_path):
    spec = {"name": "mine", "scenario": "free-road", "set": {"duration_s": 1},
            "grid": [{"vehicles.*.controller.model": ["iadm", "idm"]}], "seeds": 1}
    sw = testbed.sweep(spec, out=tmp_path / "mine", workers=1, quiet=True)
    assert sw.summary["sweep"] == "mine" and len(sw.summary["cells"]) == 2
