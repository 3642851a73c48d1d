"""``testbed paper --readings`` on the reduced grid (seconds; the full grid is timed by hand, see
docs/model.md): the readings nearest to the paper's Tables 3-4, with their switches and distances."""

from __future__ import annotations

import json

import pytest

from testbed.config.scenario import load_scenario
from testbed.studies.paper import PAPER_TABLES, run_paper
from testbed.studies.readings import KEYS, RECONSTRUCTED, distance, profile_overrides


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    out = tmp_path_factory.mktemp("readings") / "paper"
    assert run_paper(out, readings="small") == 0
    return out, json.loads((out / "paper.json").read_text(encoding="utf-8"))


def test_the_reconstructed_profile_is_paper_platoons():
    assert load_scenario("paper-platoon", profile_overrides(**RECONSTRUCTED)) == load_scenario("paper-platoon")
    assert profile_overrides(30.0, 60.0, 40.0, 0.25) is None  # no room left for the 20 m/s period


def test_distance_is_the_mean_relative_error():
    assert distance(PAPER_TABLES, PAPER_TABLES) == 0.0
    off = json.loads(json.dumps(PAPER_TABLES))
    off["speed_error"]["iadm"]["l1"] *= 1.8  # one of eight numbers 80 % off
    assert distance(off, PAPER_TABLES) == pytest.approx(0.1)


def test_readings_are_nearest_first_with_switches_and_distances(paper):
    _, doc = paper
    rs = doc["readings"]
    assert len(rs) > 10
    assert [r["distance"] for r in rs] == sorted(r["distance"] for r in rs)
    for r in rs:
        assert {"extrapolation", "decel_sign", "idm_decel_limit", "free_gap", "gap_error",
                "window_s"} <= set(r["switches"])
        assert r["distance"] == pytest.approx(distance(r["ours"], PAPER_TABLES), rel=1e-12)
    assert doc["readings_search"]["grid"] == "small" and doc["readings_search"]["runs"] >= 24


def test_the_default_reading_is_the_papers_table_bit_for_bit(paper):
    """The batch engine's default reading equals `testbed paper`'s in-process table exactly."""
    _, doc = paper
    d = doc["readings_search"]["default"]
    assert d["switches"]["extrapolation"] == "none" and d["profile"] == RECONSTRUCTED
    for kind, model, n in KEYS:
        assert d["ours"][kind][model][n] == doc["tables"][kind]["ours"][model][n], (kind, model, n)
    assert d["distance"] == pytest.approx(0.5158, abs=1e-4)


def test_paper_md_has_the_readings_table(paper):
    out, doc = paper
    md = (out / "paper.md").read_text(encoding="utf-8")
    assert "## Which reading did the authors use?" in md
    assert "| paper | | 1205 / 2897 | 47 / 105 | 782 / 4714 | 39 / 152 | 0 |" in md
    best = doc["readings"][0]
    assert "| 1 | " in md and f"{best['distance']:.3f} |" in md
    assert f"still {best['distance']:.1%} off" in md
