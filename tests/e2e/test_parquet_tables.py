"""End to end: the tidy Parquet tables of a sweep and of single runs (docs/recording.md "Tables").

A reduced sweep (tests/reduced_sweep.py, the suite's one run of it: five controllers x two PDRs x two burst
lengths, one combination infeasible, 2 seeds, 25 s) writes metrics.parquet and links.parquet that
pandas.read_parquet loads as one frame each, with the documented columns, dtypes and row counts,
and the numbers of results.csv. A single run's tables (in-process through the CLI, and one lockstep
run) hold exactly its metrics.json and trajectories.csv; the lockstep tables equal the in-process ones.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from testbed.cli import main as cli_main
from testbed.common.tables import flatten, split_metric
from testbed.config.scenario import load_scenario
from testbed.engines.lockstep import run_multiprocess

RUNS, VEHICLES, LINKS = 15 * 2, 5, 5 * 4  # 15 feasible cells x 2 seeds; paper-perturbation: 5 vehicles
VEHICLE_METRICS = ["min_gap_m", "min_ttc_s", "max_abs_accel_mps2", "max_abs_jerk_mps3", "rms_jerk_mps3",
                   "time_by_source_s.v2x", "time_by_source_s.sensor", "time_by_source_s.fused",
                   "time_by_source_s.free", "collided"]
RUN_METRICS = ["platoon.speed_error_l1", "platoon.speed_error_l2", "platoon.gap_error_l1", "platoon.gap_error_l2",
               "platoon.collisions", "platoon.min_gap_m", "platoon.max_abs_jerk_mps3",
               "platoon.string_stability.stable", "sensor_fallback_share", "ttc_below_3s_s", "max_speed_peak_ratio"]
SHORT = ["duration_s=25", "metrics.stability_window_s=[10, 25]"]


def _csv_value(text: str) -> float:
    """A results.csv cell as the table's float64: empty (null) NaN, booleans 1 / 0."""
    return {"": math.nan, "true": 1.0, "false": 0.0}[text] if text in ("", "true", "false") else float(text)


def _same(a, b) -> bool:
    """Equal numbers, or both missing (None / NaN)."""
    missing = lambda x: x is None or (isinstance(x, float) and math.isnan(x))  # noqa: E731
    return (missing(a) and missing(b)) or (not missing(a) and not missing(b) and float(a) == float(b))


@pytest.fixture(scope="module")
def swept(reduced_sweep):
    """The reduced sweep (tests/reduced_sweep.py), the suite's one run of it (tests/conftest.py)."""
    _, out, p = reduced_sweep
    assert p.returncode == 0, p.stderr
    with (out / "results.csv").open(newline="", encoding="utf-8") as fh:
        results = list(csv.DictReader(fh))
    return out, results


def test_sweep_metrics_load_as_one_tidy_frame(swept):
    out, results = swept
    df = pd.read_parquet(out / "metrics.parquet")
    assert list(df.columns) == ["cell_id", "controller", "param.pdr", "burst", "seed", "vehicle", "metric", "value",
                                "unit"]
    assert {c: str(t) for c, t in df.dtypes.items() if c in ("param.pdr", "burst", "seed", "value")} == {
        "param.pdr": "float64", "burst": "int64", "seed": "int64", "value": "float64"}
    for c in ("cell_id", "controller", "vehicle", "metric", "unit"):
        assert pd.api.types.is_string_dtype(df[c]), c
    assert len(results) == RUNS
    assert len(df) == RUNS * (len(RUN_METRICS) + VEHICLES * len(VEHICLE_METRICS))
    assert sorted(df[df.vehicle.isna()].metric.unique()) == sorted(RUN_METRICS)
    assert sorted(df[df.vehicle.notna()].metric.unique()) == sorted(VEHICLE_METRICS)
    assert (df.groupby(["cell_id", "seed", "vehicle"]).size() == len(VEHICLE_METRICS)).all()
    assert df.groupby(["cell_id", "seed"]).ngroups == RUNS
    units = dict(zip(df.metric, df.unit))
    assert units["min_gap_m"] == "m" and units["collided"] == "bool" and units["platoon.speed_error_l1"] == "m/s"
    assert not (out / "trajectories.parquet").exists()  # a sweep writes no per-run trajectories


def test_sweep_metrics_equal_results_csv(swept):
    out, results = swept
    df = pd.read_parquet(out / "metrics.parquet")
    table = {(r.cell_id, r.seed, None if pd.isna(r.vehicle) else r.vehicle, r.metric): r.value
             for r in df.itertuples()}
    checked = 0
    for row in results:
        cell, seed = row["cell"], int(row["seed"])
        labels = df[(df.cell_id == cell) & (df.seed == seed)].iloc[0]
        assert (labels.controller, labels["param.pdr"], labels.burst) == (
            row["controller"], float(row["pdr"]), int(row["burst"]))
        for key, text in row.items():
            where = split_metric(key)
            if key in ("cell", "controller", "pdr", "burst") or where is None or key.startswith("channel."):
                continue
            if text.startswith("["):  # a list (speed_peak_ratio): not in the table
                continue
            assert _same(table[(cell, seed, *where)], _csv_value(text)), (cell, seed, key)
            checked += 1
    assert checked == len(df)  # every row of the table is a cell of results.csv


def test_sweep_links_one_row_per_run_and_link(swept):
    out, results = swept
    df = pd.read_parquet(out / "links.parquet")
    assert list(df.columns[:7]) == ["cell_id", "controller", "param.pdr", "burst", "seed", "sender", "receiver"]
    assert len(df) == RUNS * LINKS
    assert {c: str(df[c].dtype) for c in ("sent", "delivered", "pdr", "latency_p99_s", "max_burst_len")} == {
        "sent": "int64", "delivered": "int64", "pdr": "float64", "latency_p99_s": "float64", "max_burst_len": "int64"}
    by = {(r.cell_id, r.seed, r.sender, r.receiver): r for r in df.itertuples()}
    for row in results:
        link = by[(row["cell"], int(row["seed"]), "cav1", "cav2")]
        assert link.pdr == float(row["channel.links.cav1->cav2.pdr"])
        assert link.sent == int(row["channel.links.cav1->cav2.sent"])
        assert _same(link.latency_p99_s, _csv_value(row["channel.links.cav1->cav2.latency_s.p99"]))
        assert json.loads(link.burst_hist_json) == json.loads(row["channel.links.cav1->cav2.burst_hist"])


# ---------------------------------------------------------------- single runs
def check_run_tables(run: Path) -> None:
    """The run's three tables hold exactly its metrics.json and trajectories.csv."""
    metrics = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
    m = pd.read_parquet(run / "metrics.parquet")
    assert list(m.columns) == ["scenario", "mode", "seed", "vehicle", "metric", "value", "unit"]
    assert set(m.scenario) == {metrics["scenario"]} and set(m["mode"]) == {metrics["mode"]}
    for r in m.itertuples():
        if pd.isna(r.vehicle):
            want = flatten(metrics)[r.metric]
        else:
            want = flatten(metrics["vehicles"][r.vehicle]).get(r.metric)
            if r.metric == "timing.clock_offset_s":
                want = metrics["timing"]["clock_offset_s"][r.vehicle]
        assert _same(r.value, want), (r.vehicle, r.metric)
    vehicle_rows = m[m.vehicle.notna()]
    assert len(vehicle_rows) == sum(len(flatten(v)) for v in metrics["vehicles"].values())
    assert m.value.isna().sum() == sum(1 for k, v in flatten(metrics).items()
                                       if v is None and split_metric(k) is not None)  # null: a None of metrics.json

    t = pd.read_parquet(run / "trajectories.parquet")
    with (run / "trajectories.csv").open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(t) == len(rows)
    assert {c: str(t[c].dtype) for c in ("t_s", "step", "position_m", "gap_m")} == {
        "t_s": "float64", "step": "int64", "position_m": "float64", "gap_m": "float64"}
    assert list(t.vehicle) == [r["vehicle"] for r in rows] and list(t.source) == [r["source"] for r in rows]
    for col in ("t_s", "position_m", "speed_mps", "accel_mps2", "gap_m"):
        assert all(_same(a, math.nan if b == "" else float(b)) for a, b in zip(t[col], (r[col] for r in rows))), col
    assert pq.read_table(run / "trajectories.parquet").column("gap_m").null_count == sum(
        1 for r in rows if r["gap_m"] == "")  # no vehicle ahead: null

    links = pd.read_parquet(run / "links.parquet")
    assert len(links) == len(metrics["channel"]["links"])
    for r in links.itertuples():
        want = metrics["channel"]["links"][f"{r.sender}->{r.receiver}"]
        assert r.sent == want["sent"] and r.delivered == want["delivered"] and _same(r.pdr, want["pdr"])
        assert _same(r.latency_p50_s, want["latency_s"]["p50"]) and _same(r.aoi_max_s, want["aoi_s"]["max"])


@pytest.fixture(scope="module")
def inprocess_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tables-run") / "run"
    args = ["run", "paper-perturbation", "--rerun", "none", "--quiet", "--out", str(out)]
    assert cli_main([*args, *(x for kv in SHORT for x in ("--set", kv))]) == 0
    return out


def test_inprocess_run_tables_equal_its_files(inprocess_run):
    check_run_tables(inprocess_run)


def test_lockstep_run_tables_equal_its_files_and_the_inprocess_tables(inprocess_run, tmp_path):
    run_multiprocess(load_scenario("paper-perturbation", SHORT), tmp_path / "run", mode="lockstep", rerun="none",
                     quiet=True)
    check_run_tables(tmp_path / "run")
    drop = ["mode"]
    a, b = (pd.read_parquet(r / "trajectories.parquet").drop(columns=drop) for r in (inprocess_run, tmp_path / "run"))
    pd.testing.assert_frame_equal(a, b)
    a, b = (pd.read_parquet(r / "metrics.parquet").drop(columns=drop) for r in (inprocess_run, tmp_path / "run"))
    keep = lambda df: df[~df.metric.str.startswith("timing.")].reset_index(drop=True)  # noqa: E731
    pd.testing.assert_frame_equal(keep(a), keep(b))
