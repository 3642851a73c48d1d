"""End to end: ``testbed sweep`` on reduced grids (docs/sweeps.md).

A reduced grid (the five controllers, two PDRs, two burst lengths, 25 s) runs through
``testbed.studies.sweep.main`` (the entry point the CLI wires in): the files it writes and the numbers in
them, the overview figure's data against the runs, the batch engine against ``--engine inprocess`` (the same bytes),
resuming an interrupted sweep without redoing finished cells, malformed sweeps (exit 2 naming the
entry) and a Dask cluster on 127.0.0.1 giving the same results.csv as the local executor.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from reduced_sweep import BASE_SET, GRID, MODELS, cli, write_sweep

from testbed.common.metrics import compute_metrics, platoon_ttc_exposure_s
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess
from testbed.studies import sweep


def read_csv(path: Path) -> tuple[list[str], list[dict]]:
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    return list(reader.fieldnames), rows


@pytest.fixture(scope="module")
def reduced(reduced_sweep):
    """One reduced sweep run on two local worker processes (the default executor; the suite's one,
    tests/conftest.py, which test_parquet_tables.py and test_dask_sweep.py read too)."""
    tmp, out, p = reduced_sweep
    assert p.returncode == 0, p.stderr
    assert "reduced: 100%" in p.stderr and "30/30" in p.stderr  # the progress bar, on stderr
    return tmp, out


def test_reduced_grid_writes_results_summary_and_report(reduced):
    _, out = reduced
    header, rows = read_csv(out / "results.csv")
    assert header[:5] == ["cell", "controller", "pdr", "burst", "seed"]
    assert "platoon.speed_error_l1" in header and "channel.links.cav1->cav2.pdr" in header
    assert "timing.wall_s" not in header and "mode" not in header  # same bytes whoever ran it
    assert len(rows) == 15 * 2
    cells = {(r["controller"], r["pdr"], r["burst"]) for r in rows}
    assert ("iadm", "0.4", "1") not in cells and len(cells) == 15
    assert sorted({r["controller"] for r in rows}) == sorted(MODELS)
    assert all(sum(r["controller"] == m for r in rows) == 6 for m in MODELS)
    assert sorted({r["seed"] for r in rows}) == ["0", "1"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 30 and len(summary["cells"]) == 15 and len(summary["skipped"]) == 5
    assert "infeasible" in summary["skipped"][0]["problems"][0]
    for cs in summary["cells"]:
        cr = cs["collision_rate"]
        assert cr["value"] == 0.0 and cr["collided_runs"] == 0
        assert cr["ci95"][0] == 0.0 and cr["ci95"][1] == pytest.approx(0.6576, abs=1e-4)  # Wilson, n=2
        gaps = [float(r["platoon.min_gap_m"]) for r in rows if r["cell"] == cs["cell"]]
        assert cs["min_gap_m"]["min"] == min(gaps) and cs["min_gap_m"]["max"] == max(gaps)
        l1 = [float(r["platoon.speed_error_l1"]) for r in rows if r["cell"] == cs["cell"]]
        assert cs["speed_error_l1"]["mean"] == pytest.approx(sum(l1) / 2, rel=1e-12)
        assert cs["speed_error_l1"]["std"] == pytest.approx(abs(l1[0] - l1[1]) / math.sqrt(2), rel=1e-9)
        for key in ("speed_error_l2", "max_abs_jerk_mps3", "sensor_fallback_share", "ttc_below_3s_s",
                    "max_speed_peak_ratio"):
            assert cs[key]["mean"] is not None
        ratios = [float(r["max_speed_peak_ratio"]) for r in rows if r["cell"] == cs["cell"]]
        assert cs["max_speed_peak_ratio"]["max"] == max(ratios) and cs["max_speed_peak_ratio"]["unbounded_runs"] == 0
    lossy = [cs for cs in summary["cells"] if cs["labels"]["pdr"] == 0.4]
    ideal = [cs for cs in summary["cells"] if cs["labels"]["pdr"] == 1.0]
    assert min(c["sensor_fallback_share"]["mean"] for c in lossy) > 5 * max(
        c["sensor_fallback_share"]["mean"] for c in ideal)
    report = (out / "report.md").read_text()
    assert "## Findings" in report and "iadm" in report and "skipped" in report
    for m in MODELS:  # a findings line per controller, with its collisions and string stability
        assert f"- **{m}**: 0 of 6 runs collided. String stable in " in report
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert any(p.startswith("heatmap_") for p in pngs) and any(p.startswith("line_") for p in pngs)
    for name in pngs:
        assert f"]({name})" in report and (out / name).stat().st_size > 5000


def test_results_equal_a_single_inprocess_run(reduced):
    _, out = reduced
    _, rows = read_csv(out / "results.csv")
    row = next(r for r in rows if (r["controller"], r["pdr"], r["burst"], r["seed"]) == ("idm", "0.4", "5", "1"))
    overrides = [f"{k}={json.dumps(v)}" for k, v in BASE_SET.items()] + [
        "vehicles.*.controller.model=idm", "channel.pdr.value=0.4", "channel.drops.mean_burst_len=5", "seed=1"]
    m = compute_metrics(run_inprocess(load_scenario("paper-perturbation", overrides)))
    assert float(row["platoon.speed_error_l1"]) == m["platoon"]["speed_error_l1"]
    assert float(row["platoon.min_gap_m"]) == m["platoon"]["min_gap_m"]
    assert int(row["channel.links.cav1->cav2.delivered"]) == m["channel"]["links"]["cav1->cav2"]["delivered"]
    assert float(row["vehicles.cav3.time_by_source_s.sensor"]) == m["vehicles"]["cav3"]["time_by_source_s"]["sensor"]


@pytest.mark.parametrize("model", ["acc", "cacc", "ploeg"])
def test_new_models_rows_equal_a_single_inprocess_run(reduced, model):
    _, out = reduced
    _, rows = read_csv(out / "results.csv")
    row = next(r for r in rows if (r["controller"], r["pdr"], r["burst"], r["seed"]) == (model, "0.4", "5", "0"))
    overrides = [f"{k}={json.dumps(v)}" for k, v in BASE_SET.items()] + [
        f"vehicles.*.controller.model={model}", "channel.pdr.value=0.4", "channel.drops.mean_burst_len=5", "seed=0"]
    res = run_inprocess(load_scenario("paper-perturbation", overrides))
    m = compute_metrics(res)
    assert float(row["platoon.min_gap_m"]) == m["platoon"]["min_gap_m"]
    assert float(row["ttc_below_3s_s"]) == platoon_ttc_exposure_s(res)
    assert float(row["max_speed_peak_ratio"]) == max(m["platoon"]["string_stability"]["speed_peak_ratio"])


def test_inprocess_engine_gives_the_same_bytes(reduced, tmp_path):
    src, out = reduced
    other = tmp_path / "inprocess"
    assert sweep.main([str(src / "reduced.yaml"), "--out", str(other), "--jobs", "1", "--engine", "inprocess",
                       "--quiet"]) == 0
    assert (other / "results.csv").read_bytes() == (out / "results.csv").read_bytes()


def test_interrupted_sweep_resumes_without_redoing_finished_cells(tmp_path, monkeypatch):
    path = write_sweep(tmp_path)
    out = tmp_path / "out"
    real = sweep.run_chunk
    calls: list[list[str]] = []

    def interrupt_after_two(cells, engine):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append([c["cell_id"] for c in cells])
        return real(cells, engine)

    monkeypatch.setattr(sweep, "run_chunk", interrupt_after_two)
    assert sweep.main([str(path), "--out", str(out), "--jobs", "1", "--quiet"]) == 1
    done = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    first = [c for chunk in calls for c in chunk]
    assert sorted(done) == sorted(f"{c}.json" for c in first) and 0 < len(done) < 15
    assert not (out / "results.csv").exists()

    calls.clear()
    monkeypatch.setattr(sweep, "run_chunk", lambda cells, engine: (calls.append([c["cell_id"] for c in cells]),
                                                                    real(cells, engine))[1])
    assert sweep.main([str(path), "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    again = [c for chunk in calls for c in chunk]
    assert len(again) == 15 - len(done) and not set(again) & set(first)
    for name, mtime in done.items():
        assert (out / "cells" / name).stat().st_mtime_ns == mtime  # not rewritten
    _, rows = read_csv(out / "results.csv")
    assert len(rows) == 30

    calls.clear()  # a third run has nothing left to do
    assert sweep.main([str(path), "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    assert calls == []


@pytest.mark.parametrize("change, expected", [
    ({"grid": GRID[:1] + [{"path": "channel.pdrr", "values": [1.0]}]},
     "grid[1].path: no field 'channel.pdrr' in scenario paper-perturbation"),
    ({"grid": []}, "grid: empty"),
    ({"grid": [{"path": "channel.pdr.value", "values": []}]}, "grid[0].values: List should have at least 1 item"),
    ({"grid": [{"path": "channel.pdr.value", "values": [0.9, 1.5]}]},
     "grid[0].values[1]: 1.5: channel.default.pdr.value: Input should be less than or equal to 1"),
    ({"grid": [{"path": "vehicles.cav9.controller.model", "values": ["idm"]}]}, "grid[0].path: no field"),
    ({"grid": [{"channel.latency.value_s": [0.1, -0.2]}]}, "grid[0].values[1]: -0.2: channel.default.latency"),
    ({"infeasible": "error"}, "cell {controller=iadm, pdr=0.4, burst=1}: infeasible combination"),
    ({"seeds": 0}, "seeds: a count of seeds must be in 1..1000000 (got 0)"),
    ({"seeds": [1, 2, 1]}, "seeds: listed twice: [1]"),
    ({"sedes": 3}, "sedes: unknown field"),
    ({"list": [{"vehicles.cav2.v2x.timeout_s": 99}]}, "list[0].vehicles.cav2.v2x.timeout_s: 99:"),
    ({"penetration": [0.5, 1.2]}, "penetration[1]: Input should be less than or equal to 1"),
    ({"grid": [{"path": "channel.pdr.value", "values": [0.9, 0.8], "labels": ["a"]}]},
     "labels: 1 labels for 2 values (one per value)"),
    ({"grid": [{"path": "channel.pdr.value", "values": [0.9, 0.8], "labels": ["a", "a"]}]},
     "labels: each label once"),
    ({"penetration": [0.5, True]}, "penetration[1]: expected a number, got true"),
    ({"grid": GRID[:1] + [{"penetration": [0.5, True]}]},
     "grid[1].values[1]: True: penetration: a share of connected CAVs in [0, 1], got True"),
    ({"scenario": "no-such-scenario"}, "scenario: scenario: 'no-such-scenario' is neither a file"),
    ({"report": {"heatmap": {"x": "burst", "y": "latency"}}}, "report.heatmap: no dimension 'latency'"),
    ({"report": {"overview": {"x": "latency"}}}, "report.overview: no dimension 'latency'"),
    ({"report": {"overview": {"x": "controller"}}}, "report.overview: x is the compared dimension"),
    ({"report": {"overview": {"x": "pdr", "metrics": ["ttc"]}}}, "report.overview.metrics: unknown metric 'ttc'"),
    ({"grid": GRID[1:], "report": {"overview": {"x": "pdr"}}}, "report.overview: needs report.compare"),
])
def test_malformed_sweep_exits_2_naming_the_entry(tmp_path, capsys, change, expected):
    path = write_sweep(tmp_path, **change)
    assert sweep.main([str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sweep error:") and expected in err, err
    assert not (tmp_path / "out").exists()


def test_module_entry_point_and_builtin_sweep(tmp_path):
    p = cli("no-such-sweep", cwd=tmp_path, timeout=60)
    assert p.returncode == 2 and "comm-reliability" in p.stderr  # the built-ins are listed
    spec, folder = sweep.read_sweep("comm-reliability")
    cells, skipped, _, base = sweep.expand(spec, folder)
    assert base == "paper-perturbation" and spec.seed_list == list(range(20))
    assert len(cells) == 210 and len(skipped) == 15 and len(cells) * 20 == 4200
    assert {(c.labels["pdr"], c.labels["burst"]) for c in skipped} == {(0.4, 1)}
    assert [g.values for g in spec.grid][0] == MODELS and {c.labels["controller"] for c in cells} == set(MODELS)
    assert spec.report.compare == "controller" and spec.report.overview.x == "pdr"
    assert spec.report.overview.metrics == ["collision_rate", "min_gap_m", "ttc_below_3s_s", "max_speed_peak_ratio"]


def test_labels_name_the_values_and_pick_them():
    # a whole attackers list as a value, named by its label; a grid override picks values by label
    spec, folder = sweep.read_sweep("attack-detection", grid={"attack": ["stop", "sybil"]})
    cells, _, _, _ = sweep.expand(spec, folder)
    assert [g.labels for g in spec.grid][0] == ["stop", "sybil"]
    assert {c.labels["attack"] for c in cells} == {"stop", "sybil"} and len(cells) == 2 * 2 * 5
    stop = next(c for c in cells if c.labels["attack"] == "stop")
    assert [a.kind for a in stop.scenario.attackers] == ["eventual_stop"]
    spec, _ = sweep.read_sweep("attack-detection", grid={"attack": [[]]})  # raw values: the labels go
    assert spec.grid[0].labels is None and spec.grid[0].values == [[]]


def test_penetration_and_list_cases(tmp_path):
    path = write_sweep(tmp_path, grid=[{"name": "pdr", "path": "channel.pdr.value", "values": [0.8]}],
                       list=[{"vehicles.*.v2x.timeout_s": 0.3}, {"vehicles.*.controller.aggressiveness": 2.0}],
                       penetration=[1.0, 0.5], seeds=[4])
    spec, folder = sweep.read_sweep(str(path))
    cells, skipped, _, _ = sweep.expand(spec, folder)
    assert len(cells) == 4 and not skipped
    half = next(c for c in cells if c.labels == {"pdr": 0.8, "case": 1, "penetration": 0.5})
    connected = {v.id: v.is_connected for v in half.scenario.vehicles}
    assert connected == {"lead": True, "cav1": True, "cav2": True, "cav3": False, "cav4": False}
    assert half.scenario.vehicle("cav2").controller.aggressiveness == 2.0
    out = tmp_path / "out"
    assert sweep.main([str(path), "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    header, rows = read_csv(out / "results.csv")
    assert header[:5] == ["cell", "pdr", "case", "penetration", "seed"] and len(rows) == 4
    # penetration 0.5: cav3 and cav4 send nothing, so no link leaves them
    assert all(r["channel.links.cav3->cav4.sent"] == "" for r in rows if r["penetration"] == "0.5")


DASK_HELPER = """
import json, sys
from distributed import LocalCluster
import testbed.studies.sweep as sweep

if __name__ == "__main__":  # the nannies spawn: they re-import this file
    sweep_file, out = sys.argv[1], sys.argv[2]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, worker_dashboard_address=None,
                      scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"}) as cluster:
        info = {"scheduler": cluster.scheduler_address, "workers": sorted(cluster.scheduler_info["workers"])}
        status = sweep.main([sweep_file, "--out", out, "--dask", cluster.scheduler_address, "--quiet"])
    print(json.dumps(info))
    sys.exit(status)
"""


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_dask_cluster_on_loopback_gives_the_same_results(reduced, tmp_path):
    import distributed  # noqa: F401 - in the test extra: a missing dask fails this test, never skips it
    src, out = reduced
    helper = tmp_path / "dask_helper.py"
    helper.write_text(DASK_HELPER, encoding="utf-8")
    p = subprocess.run([sys.executable, str(helper), str(src / "reduced.yaml"), str(tmp_path / "dask")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=180, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    info = json.loads(p.stdout.strip().splitlines()[-1])
    assert info["scheduler"].startswith("tcp://127.0.0.1:") and len(info["workers"]) == 2
    assert all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
    assert (tmp_path / "dask" / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    p = cli(str(src / "reduced.yaml"), "--out", str(tmp_path / "dask-local"), "--dask-local", "1", "--quiet",
            cwd=tmp_path, timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (tmp_path / "dask-local" / "results.csv").read_bytes() == (out / "results.csv").read_bytes()


def test_overview_figure_has_one_line_per_model_drawn_from_the_runs(reduced):
    """overview_controller_vs_pdr.csv holds what the figure draws: per metric one line (two PDR points)
    per controller, each value the statistic of that controller's runs at that PDR, pooled over burst."""
    _, out = reduced
    _, runs = read_csv(out / "results.csv")
    _, points = read_csv(out / "overview_controller_vs_pdr.csv")
    metrics = ["collision_rate", "min_gap_m", "ttc_below_3s_s", "max_speed_peak_ratio"]
    assert sorted({p["metric"] for p in points}) == sorted(metrics) and len(points) == 4 * 5 * 2
    for metric in metrics:
        lines = {}
        for p in points:
            if p["metric"] == metric:
                lines.setdefault(p["controller"], []).append(p["pdr"])
        assert sorted(lines) == sorted(MODELS) and all(sorted(x) == ["0.4", "1.0"] for x in lines.values())
    for p in points:
        own = [r for r in runs if (r["controller"], r["pdr"]) == (p["controller"], p["pdr"])]
        assert int(p["runs"]) == len(own) == (2 if p["pdr"] == "0.4" else 4)  # pdr 0.4: burst 5 only
        assert int(p["cells"]) == len(own) // 2
        if p["metric"] == "collision_rate":
            want = sum(int(r["platoon.collisions"]) > 0 for r in own) / len(own)
        else:
            column = {"min_gap_m": "platoon.min_gap_m"}.get(p["metric"], p["metric"])
            want = sum(float(r[column]) for r in own) / len(own)
        assert float(p["value"]) == pytest.approx(want, rel=1e-12, abs=1e-15), p
        assert float(p["ci95_low"]) <= float(p["value"]) <= float(p["ci95_high"])
    # the models differ: IDM keeps the smallest gaps, at PDR 1 by far
    gaps = {p["controller"]: float(p["value"]) for p in points if (p["metric"], p["pdr"]) == ("min_gap_m", "1.0")}
    assert min(gaps, key=gaps.get) == "idm" and gaps["idm"] < 0.5 * min(v for m, v in gaps.items() if m != "idm")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pooled"]["by"] == ["controller", "pdr"] and summary["pooled"]["over"] == ["burst"]
    report = (out / "report.md").read_text()
    assert "## Overview" in report and "](overview_controller_vs_pdr.png)" in report
    assert "](overview_controller_vs_pdr.csv)" in report
    assert (out / "overview_controller_vs_pdr.png").stat().st_size > 5000
