"""Smoke test of the benchmark harness (issue #8): one cheap benchmark in quick mode writes its JSON.

Benchmarks never fail on a number; this only checks the harness runs and the JSON has its fields.
SUMO is compared only where the ``bench`` extra is installed (CI does not install it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_engine_quick_writes_json(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bench", "engine", "--quick", "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    data = json.loads((tmp_path / "engine.json").read_text())
    assert data["benchmark"] == "engine" and data["quick"] is True
    for key in ("cpu", "cores", "ram_gib", "os", "python", "versions", "git_commit"):
        assert key in data["machine"]
    assert data["machine"]["versions"]["numpy"] and data["machine"]["versions"]["eclipse-zenoh"]
    lanes = data["figures"]["lanes"]
    assert [row["n"] for row in lanes] == [4, 100, 1000]
    for row in lanes:
        assert row["inprocess"]["vehicle_steps_per_s"] > 0
        assert "sumo_binary" in row and "ratio" in row
        if row["sumo_binary"].get("available"):
            assert row["sumo_binary"]["vehicle_steps_per_s"] > 0
    assert set(data["goals"]) == {"batch_vs_sumo_n1000", "batch_replicas"}
    for g in data["goals"].values():
        assert {"goal", "target", "value", "met"} <= set(g)
    assert "| engine |" in proc.stdout  # the printed table


def test_write_docs_regenerates_the_table(tmp_path):
    from bench.__main__ import BEGIN, END, write_docs

    (tmp_path / "results").mkdir()
    doc = tmp_path / "performance.md"
    doc.write_text(f"# perf\n\n{BEGIN}\nold\n{END}\n\nafter\n", encoding="utf-8")
    assert write_docs(tmp_path / "results", doc)
    text = doc.read_text(encoding="utf-8")
    assert "old" not in text and "| benchmark | figure | value | goal |" in text and text.endswith("after\n")


def test_sumo_without_its_ups_line_falls_back_to_the_wall_clock(monkeypatch):
    """SUMO prints no UPS when its loop took under a millisecond (CI's quick run of 4 vehicles once):
    the figure is then the wall clock with start-up, never None."""
    from bench import sumo

    if sumo.available() is None:
        pytest.fail("eclipse-sumo is not installed (pip install -e '.[bench]')")
    times = iter([1.0, 1.2])  # start-up 1.0 s, the whole run 1.2 s: mostly start-up
    monkeypatch.setattr(sumo, "_time_binary", lambda *a, **k: next(times))
    monkeypatch.setattr(sumo, "_self_reported", lambda *a, **k: {})
    r = sumo.run_binary(4, duration_s=10.0)
    assert r["vehicle_steps_per_s"] == 4 * 100 / 1.2
    assert "printed no UPS" in r["figure_from"]
