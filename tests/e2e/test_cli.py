"""End to end: the ``testbed`` command line and the files it writes (docs/interface.md).

The CLI runs as ``python -m testbed`` in a subprocess (which also checks that entry point), and for
the many small error cases in process through ``testbed.cli.main``. The two expensive runs (one
``testbed run paper-platoon`` and one ``testbed paper``) are fixtures that several tests read; the
``testbed paper`` run is the suite's one (tests/conftest.py), whose terminal tests/e2e/test_progress.py reads.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from testbed.cli import main
from testbed.config.scenario import load_scenario

IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]
CAVS = IDS[1:]
HEADER = ["t_s", "vehicle", "position_m", "speed_mps", "accel_mps2", "gap_m", "source"]
SOURCES = {"v2x", "sensor", "fused", "free"}
FIGURES = ["fig04", "fig05", "fig06", "fig07", "fig08", "fig09", "fig10", "fig11", "fig12",
           "fig13", "fig14"]


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def run_args(out: Path, *extra: str, scenario: str = "paper-platoon") -> list[str]:
    return ["run", scenario, "--mode", "inprocess", "--rerun", "none", "--out", str(out), *extra]


def read_trajectories(path: Path) -> tuple[list[str], list[dict]]:
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        return list(reader.fieldnames), rows


def without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "timing"}


# ---------------------------------------------------------------- validate
def test_validate_builtin_ok(tmp_path):
    p = cli("validate", "paper-platoon", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "ok: paper-platoon: 5 vehicles, 2000 steps of 0.1 s (10,005 vehicle-steps)"
    assert list(tmp_path.iterdir()) == []  # validate writes nothing


def test_validate_bad_set_exits_2_naming_the_field(tmp_path):
    p = cli("validate", "paper-platoon", "--set", "vehicles.cav2.controller.aggressiveness=-1",
                cwd=tmp_path)
    assert p.returncode == 2
    assert "vehicles.cav2.controller.aggressiveness" in p.stderr
    assert "greater than 0" in p.stderr
    assert p.stdout == ""


def test_validate_malformed_file_exits_2_naming_the_field(tmp_path):
    raw = yaml.safe_load((Path(__file__).parents[2] / "scenarios" / "paper-platoon.yaml").read_text())
    raw["vehicles"][3]["controller"]["aggresiveness"] = 2.0  # typo'd key on cav3
    raw["vehicles"][4]["v2x"]["timeout_s"] = 0  # out of range on cav4
    (tmp_path / "mine.yaml").write_text(yaml.safe_dump(raw), encoding="utf-8")
    p = cli("validate", "mine.yaml", cwd=tmp_path)  # a relative path, resolved against cwd
    assert p.returncode == 2
    assert "vehicles.cav3.controller.aggresiveness: unknown field" in p.stderr
    assert "vehicles.cav4.v2x.timeout_s: Input should be greater than 0" in p.stderr


def test_validate_unparsable_file_exits_2(tmp_path):
    (tmp_path / "broken.yaml").write_text("name: [oops\n", encoding="utf-8")
    p = cli("validate", "broken.yaml", cwd=tmp_path)
    assert p.returncode == 2
    assert "scenario: not valid YAML" in p.stderr


@pytest.mark.parametrize("argv, words", [
    (["validate", "paper-platoon", "--set", "vehicles.cav9.length_m=4"],
     ["vehicles.cav9", "known: lead, cav1, cav2, cav3, cav4"]),
    (["validate", "paper-platoon", "--set", "vehicles.cav2.fusion.policy=bogus"],
     ["vehicles.cav2.fusion.policy", "'v2x_first', 'sensor_first' or 'min'"]),
    (["validate", "paper-platoon", "--set", "seed"], ["expected PATH=VALUE"]),
    (["validate", "paper-platoon", "--set", "metrics.reference=lead"], ["metrics.reference"]),
    (["validate", "nope"], ["neither a file nor a built-in", "paper-platoon", "free-road"]),
    (["validate", "stop", "--set", "duration_s=0.05"], ["duration_s", "step_s"]),
])
def test_bad_input_in_process_exits_2(capsys, argv, words):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("scenario error:")
    for word in words:
        assert word in err


def test_validate_in_process_prints_notes(capsys):
    argv = ["validate", "paper-platoon", "--set", "vehicles.cav1.controller.aggressiveness=2",
            "--set", "vehicles.cav1.controller.model=idm"]
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert "note: vehicles.cav1.controller.model: model changed to idm" in cap.err
    assert "aggressiveness" in cap.err
    assert cap.out.startswith("ok: paper-platoon:")


# ---------------------------------------------------------------- run
@pytest.fixture(scope="module")
def paper_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    cwd = tmp_path_factory.mktemp("run")
    out = cwd / "out"
    p = cli(*run_args(out), cwd=cwd)
    return out, p


def test_run_exit_0_and_files(paper_run):
    out, p = paper_run
    assert p.returncode == 0, p.stderr
    assert {f.name for f in out.iterdir()} >= {"scenario.yaml", "metrics.json", "trajectories.csv"}
    assert not (out / "run.rrd").exists()  # --rerun none
    assert f"run directory: {out}" in p.stdout
    assert "collisions 0" in p.stdout
    assert "not built yet" not in p.stderr  # --rerun none gives no note


def test_run_scenario_yaml_is_the_resolved_scenario(paper_run):
    out, _ = paper_run
    raw = yaml.safe_load((out / "scenario.yaml").read_text(encoding="utf-8"))
    assert raw["name"] == "paper-platoon" and raw["seed"] == 0
    assert raw["vehicles"][1]["controller"]["aggressiveness"] == 1.0  # defaults filled in
    s = load_scenario(str(out / "scenario.yaml"))
    assert s == load_scenario("paper-platoon")


def test_run_metrics_json_has_every_interface_key(paper_run):
    out, _ = paper_run
    m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert m["scenario"] == "paper-platoon" and m["mode"] == "inprocess"
    assert m["seed"] == 0 and isinstance(m["seed"], int)
    assert m["step_s"] == 0.1 and m["duration_s"] == 200.0
    p = m["platoon"]
    for key in ("speed_error_l1", "speed_error_l2", "gap_error_l1", "gap_error_l2", "min_gap_m",
                "max_abs_jerk_mps3"):
        assert isinstance(p[key], float) and math.isfinite(p[key]), key
    assert p["speed_error_l1"] > 0 and p["speed_error_l2"] > 0
    assert p["collisions"] == 0 and isinstance(p["collisions"], int)
    assert p["min_gap_m"] > 0
    ss = p["string_stability"]
    assert isinstance(ss["stable"], bool)
    assert len(ss["speed_peak_ratio"]) == 4 and all(isinstance(r, float) for r in ss["speed_peak_ratio"])
    assert set(m["vehicles"]) == set(IDS)
    for vid, v in m["vehicles"].items():
        assert set(v) >= {"min_gap_m", "min_ttc_s", "max_abs_accel_mps2", "max_abs_jerk_mps3",
                          "rms_jerk_mps3", "time_by_source_s", "collided"}, vid
        assert set(v["time_by_source_s"]) == SOURCES
        assert v["collided"] is False
        assert v["min_ttc_s"] is None or v["min_ttc_s"] > 0
    for vid in CAVS:
        v = m["vehicles"][vid]
        assert v["min_gap_m"] > 0
        assert v["max_abs_accel_mps2"] <= 1.5 + 1e-9  # a^max = b^max = 1.5 m/s2
        assert sum(v["time_by_source_s"].values()) == pytest.approx(200.0, abs=1e-6)
    assert p["min_gap_m"] == min(m["vehicles"][v]["min_gap_m"] for v in CAVS)
    links = m["channel"]["links"]
    assert {"lead->cav1", "cav1->cav2", "cav2->cav3", "cav3->cav4"} <= set(links)
    for name, link in links.items():
        a, b = name.split("->")
        assert a in IDS and b in IDS and a != b
        assert set(link) >= {"sent", "delivered", "pdr", "mean_burst_len", "max_burst_len",
                             "latency_s", "latency_error_p99_s"}
        assert set(link["latency_s"]) >= {"mean", "p50", "p99", "max"}
    ideal = links["lead->cav1"]  # the paper's ideal link: no loss, fixed 100 ms
    assert ideal["sent"] == ideal["delivered"] > 0 and ideal["pdr"] == 1.0
    assert ideal["latency_s"]["mean"] == pytest.approx(0.1, abs=1e-9)
    t = m["timing"]
    assert set(t) >= {"wall_s", "realtime_factor", "step_overrun_count", "step_jitter_p99_s"}
    assert t["wall_s"] > 0 and t["realtime_factor"] == pytest.approx(200.0 / t["wall_s"])


def test_run_trajectories_csv(paper_run):
    out, _ = paper_run
    header, rows = read_trajectories(out / "trajectories.csv")
    assert header == HEADER
    assert len(rows) == 5 * 2001
    by_vehicle = {vid: [r for r in rows if r["vehicle"] == vid] for vid in IDS}
    assert all(len(by_vehicle[vid]) == 2001 for vid in IDS)
    # one row per vehicle per step, in step order, vehicles in scenario order within a step
    assert [r["vehicle"] for r in rows[:10]] == IDS * 2
    for vid in IDS:
        times = [float(r["t_s"]) for r in by_vehicle[vid]]
        assert times[0] == 0.0 and times[-1] == pytest.approx(200.0)
        assert times == pytest.approx([k * 0.1 for k in range(2001)], abs=1e-9)
    assert {r["gap_m"] for r in by_vehicle["lead"]} == {""}  # nothing ahead of the lead
    assert {r["source"] for vid in CAVS for r in by_vehicle[vid]} <= SOURCES
    first = {r["vehicle"]: r for r in rows[:5]}
    assert [float(first[v]["position_m"]) for v in IDS] == [80.0, 60.0, 40.0, 20.0, 0.0]
    assert [float(first[v]["gap_m"]) for v in CAVS] == [15.0] * 4  # 20 m apart, 5 m long
    for vid in CAVS:
        assert min(float(r["gap_m"]) for r in by_vehicle[vid]) > 0  # no collision
        assert all(0 <= float(r["speed_mps"]) <= 25.0 + 1e-9 for r in by_vehicle[vid])


def test_run_metrics_agree_with_trajectories(paper_run):
    """Eqs. 33-34 recomputed from the CSV: followers' speed error relative to the reference cav1."""
    out, _ = paper_run
    m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    _, rows = read_trajectories(out / "trajectories.csv")
    speed = {vid: [float(r["speed_mps"]) for r in rows if r["vehicle"] == vid] for vid in IDS}
    gap = {vid: [float(r["gap_m"]) for r in rows if r["vehicle"] == vid] for vid in CAVS}
    errs = [[a - b for a, b in zip(speed["cav1"], speed[j])] for j in ("cav2", "cav3", "cav4")]
    assert m["platoon"]["speed_error_l1"] == pytest.approx(sum(abs(e) for es in errs for e in es),
                                                           rel=1e-9)
    assert m["platoon"]["speed_error_l2"] == pytest.approx(
        sum(math.sqrt(sum(e * e for e in es)) for es in errs), rel=1e-9)
    for vid in CAVS:
        assert m["vehicles"][vid]["min_gap_m"] == min(gap[vid])  # exact: CSV floats round-trip


def test_run_is_deterministic(paper_run, tmp_path, capsys):
    """Same seed, same bytes: the subprocess run and an in-process run of the same scenario."""
    out, _ = paper_run
    again = tmp_path / "again"
    assert main(run_args(again)) == 0
    capsys.readouterr()
    assert (again / "trajectories.csv").read_bytes() == (out / "trajectories.csv").read_bytes()
    assert (again / "scenario.yaml").read_bytes() == (out / "scenario.yaml").read_bytes()
    m1 = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    m2 = json.loads((again / "metrics.json").read_text(encoding="utf-8"))
    assert without_timing(m1) == without_timing(m2)


def test_run_duration_and_seed_flags(tmp_path, capsys):
    out = tmp_path / "short"
    assert main(run_args(out, "--duration-s", "20", "--seed", "5")) == 0
    assert "200 steps" in capsys.readouterr().out
    _, rows = read_trajectories(out / "trajectories.csv")
    counts = {vid: sum(1 for r in rows if r["vehicle"] == vid) for vid in IDS}
    assert counts == {vid: 201 for vid in IDS}
    assert float(rows[-1]["t_s"]) == pytest.approx(20.0)
    m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert m["seed"] == 5 and m["duration_s"] == 20.0
    for vid in CAVS:
        assert sum(m["vehicles"][vid]["time_by_source_s"].values()) == pytest.approx(20.0, abs=1e-6)
    s = yaml.safe_load((out / "scenario.yaml").read_text(encoding="utf-8"))
    assert s["seed"] == 5 and s["duration_s"] == 20.0


def test_run_with_set_switches_to_idm(tmp_path, capsys):
    out = tmp_path / "idm"
    assert main(run_args(out, "--duration-s", "10", "--set", "vehicles.*.controller.model=idm")) == 0
    capsys.readouterr()
    s = yaml.safe_load((out / "scenario.yaml").read_text(encoding="utf-8"))
    assert [v["controller"]["model"] for v in s["vehicles"]] == ["scripted"] + ["idm"] * 4


def test_run_bad_set_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(run_args(out, "--set", "step_s=0")) == 2
    assert "step_s: Input should be greater than 0" in capsys.readouterr().err
    assert not out.exists()


def test_run_external_must_name_a_vehicle(tmp_path, capsys):
    out = tmp_path / "x"
    argv = ["run", "paper-platoon", "--mode", "lockstep", "--external", "cav9", "--rerun", "none", "--out", str(out)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "--external cav9: not a vehicle of paper-platoon" in err and "cav4" in err


def test_run_bad_rerun_value_exits_2(tmp_path, capsys):
    argv = ["run", "paper-platoon", "--rerun", "sometimes", "--out", str(tmp_path / "x")]
    assert main(argv) == 2
    assert "allowed none, save, spawn, serve, or a viewer's URL" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_rerun_takes_exactly_one_value_so_the_scenario_may_come_after_it(tmp_path):
    out = tmp_path / "r"
    p = cli("run", "--rerun", "none", "free-road", "--duration-s", "1", "--out", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert json.loads((out / "metrics.json").read_text())["scenario"] == "free-road"
    assert not (out / "run.rrd").exists()


def test_rerun_connect_url_two_word_form_is_deprecated_but_taken():
    from testbed.cli import deprecated_rerun_connect

    url = "rerun+http://127.0.0.1:9876/proxy"
    argv, notes = deprecated_rerun_connect(["run", "--rerun", "connect", url, "stop"])
    assert argv == ["run", "--rerun", url, "stop"]
    assert notes == [f"--rerun connect URL is deprecated: write --rerun {url}"]
    assert deprecated_rerun_connect(["run", "--rerun", "connect"]) == (["run", "--rerun", "connect"], [])


def test_version_is_the_installed_distributions():
    from importlib.metadata import version

    p = cli("--version", cwd=Path.cwd())
    assert p.returncode == 0
    assert p.stdout.strip() == f"testbed {version('v2x-testbed')}"


def test_run_refuses_a_non_empty_out_unless_force(tmp_path):
    out = tmp_path / "r"
    assert cli(*run_args(out, "--duration-s", "1", scenario="free-road"), cwd=tmp_path).returncode == 0
    (out / "stale.txt").write_text("from an older run", encoding="utf-8")
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    p = cli(*run_args(out, "--duration-s", "2", scenario="free-road"), cwd=tmp_path)
    assert p.returncode == 2 and "is not empty" in p.stderr and "--force" in p.stderr
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before  # nothing touched
    p = cli(*run_args(out, "--duration-s", "2", "--force", scenario="free-road"), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert not (out / "stale.txt").exists()
    assert json.loads((out / "metrics.json").read_text())["duration_s"] == 2.0
    # --force never empties a folder that is not a run directory
    other = tmp_path / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("precious", encoding="utf-8")
    p = cli(*run_args(other, "--force", scenario="free-road"), cwd=tmp_path)
    assert p.returncode == 2 and "not a run directory" in p.stderr
    assert (other / "thesis.tex").read_text() == "precious"


def test_errors_name_the_file_and_line(tmp_path):
    text = (Path(__file__).parents[2] / "scenarios" / "free-road.yaml").read_text(encoding="utf-8")
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if "initial_speed_mps" in line)
    lines[at] = lines[at].split(":")[0] + ": -4"
    (tmp_path / "mine.yaml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    p = cli("validate", "mine.yaml", cwd=tmp_path)
    assert p.returncode == 2
    assert f"mine.yaml:{at + 1}: vehicles." in p.stderr and "initial_speed_mps" in p.stderr
    (tmp_path / "broken.yaml").write_text("name: x\nvehicles: [a: b: c]\n", encoding="utf-8")
    p = cli("validate", "broken.yaml", cwd=tmp_path)
    assert p.returncode == 2 and "broken.yaml:2:16: scenario: not valid YAML" in p.stderr
    assert "<unicode string>" not in p.stderr
    p = cli("validate", "free-road", "--set", "vehicles.cav1.length_m=-1", cwd=tmp_path)
    assert p.returncode == 2 and "--set vehicles.cav1.length_m: vehicles.cav1.length_m:" in p.stderr


def test_sweep_command_is_wired_and_refuses_a_missing_sweep(tmp_path):
    p = cli("sweep", "no-such-sweep", "--out", str(tmp_path / "s"), cwd=tmp_path)
    assert p.returncode == 2 and "no-such-sweep" in p.stderr


def test_unknown_mode_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "paper-platoon", "--mode", "warp", "--rerun", "none"])
    assert exc.value.code == 2
    assert "invalid choice: 'warp'" in capsys.readouterr().err



@pytest.mark.parametrize("value, words", [("0.0011", "must be in [0, 0.001] s, got 0.0011"),
                                          ("-0.0001", "must be in [0, 0.001] s"),
                                          ("nan", "must be in [0, 0.001] s"),
                                          ("soon", "not a number of seconds: 'soon'")])
def test_channel_timed_window_out_of_range_is_a_usage_error(capsys, tmp_path, value, words):
    with pytest.raises(SystemExit) as exc:
        main(["channel", "--run-dir", str(tmp_path), "--run-id", "r", "--mode", "realtime",
              "--delivery", "timed", "--timed-window-s", value])
    assert exc.value.code == 2
    assert f"argument --timed-window-s: {words}" in capsys.readouterr().err


@pytest.mark.parametrize("argv, words", [
    (["--mode", "realtime", "--timed-window-s", "0.0005"], "--timed-window-s is a setting of the timed delivery"),
    (["--mode", "lockstep", "--delivery", "timed", "--timed-window-s", "0"], "--timed-window-s is a setting"),
    (["--mode", "lockstep", "--delivery", "timed"], "--delivery timed is a real-time setting"),
])
def test_channel_timed_settings_outside_timed_delivery_exit_2(capsys, tmp_path, argv, words):
    # (a setting that would do nothing is refused before the process starts: no session opened)
    assert main(["channel", "--run-dir", str(tmp_path), "--run-id", "r", "--connect", "tcp/127.0.0.1:7447", *argv]) == 2
    assert words in capsys.readouterr().err


# ---------------------------------------------------------------- paper
@pytest.fixture(scope="module")
def paper(paper_on_a_terminal) -> tuple[Path, subprocess.CompletedProcess]:
    """``testbed paper --out DIR`` in a subprocess (tests/conftest.py: run once for the suite, stderr on a
    terminal for tests/e2e/test_progress.py; its stdout, the tables and claims, on a pipe)."""
    return paper_on_a_terminal


@pytest.fixture(scope="module")
def paper_json(paper) -> dict:
    out, p = paper
    assert p.returncode == 0, p.stderr
    return json.loads((out / "paper.json").read_text(encoding="utf-8"))


def test_paper_exit_0(paper):
    out, p = paper
    assert p.returncode == 0, p.stderr
    assert f"paper: {out / 'paper.md'}" in p.stdout
    assert "Table 3 (ours): IADM l1" in p.stdout


def test_paper_json_tables(paper_json):
    tab = paper_json["tables"]
    for kind in ("speed_error", "gap_error"):
        for model in ("iadm", "idm"):
            for norm in ("l1", "l2"):
                v = tab[kind]["ours"][model][norm]
                assert isinstance(v, float) and v > 0, (kind, model, norm)
        ours = tab[kind]["ours"]
        assert tab[kind]["ratio_iadm_idm"]["l1"] == pytest.approx(ours["iadm"]["l1"] / ours["idm"]["l1"])
    assert tab["speed_error"]["paper"] == {"iadm": {"l1": 1205.0, "l2": 47.0},
                                           "idm": {"l1": 2897.0, "l2": 105.0}}
    assert tab["gap_error"]["paper"] == {"iadm": {"l1": 782.0, "l2": 39.0},
                                         "idm": {"l1": 4714.0, "l2": 152.0}}


def test_paper_json_matches_its_run_directories(paper, paper_json):
    out, _ = paper
    ours = paper_json["tables"]
    for model in ("iadm", "idm"):
        m = json.loads((out / "runs" / model / "metrics.json").read_text(encoding="utf-8"))
        assert ours["speed_error"]["ours"][model]["l1"] == m["platoon"]["speed_error_l1"]
        assert ours["speed_error"]["ours"][model]["l2"] == m["platoon"]["speed_error_l2"]
        assert ours["gap_error"]["ours"][model]["l1"] == m["platoon"]["gap_error_l1"]
    iadm = yaml.safe_load((out / "runs" / "iadm" / "scenario.yaml").read_text(encoding="utf-8"))
    idm = yaml.safe_load((out / "runs" / "idm" / "scenario.yaml").read_text(encoding="utf-8"))
    assert [v["controller"]["model"] for v in iadm["vehicles"]] == ["scripted"] + ["iadm"] * 4
    assert [v["controller"]["model"] for v in idm["vehicles"]] == ["scripted"] + ["idm"] * 4


def test_paper_iadm_matches_a_plain_run(paper_json, paper_run):
    """`testbed paper` and `testbed run paper-platoon` use the same engine and metrics."""
    out, _ = paper_run
    m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert paper_json["tables"]["speed_error"]["ours"]["iadm"]["l1"] == m["platoon"]["speed_error_l1"]


def test_paper_claims(paper, paper_json):
    _, p = paper
    claims = paper_json["claims"]
    assert claims, "no claims checked"
    ids = [c["id"] for c in claims]
    assert len(ids) == len(set(ids))
    assert {"speed_error_below_idm", "gap_error_below_idm", "jerk_below_1", "string_stability",
            "static_equilibrium", "free_road", "no_collision"} <= set(ids)
    for c in claims:
        assert set(c) >= {"id", "claim", "measured", "holds"}
        assert isinstance(c["holds"], bool) and c["claim"] and c["measured"]
        verdict = "holds" if c["holds"] else "FAILS"
        assert f"{verdict:5}  {c['id']}: {c['measured']}" in p.stdout
    by_id = {c["id"]: c for c in claims}
    # the headline comparison must agree with the table it summarises
    t3 = paper_json["tables"]["speed_error"]["ours"]
    assert by_id["speed_error_below_idm"]["holds"] == (
        t3["iadm"]["l1"] < t3["idm"]["l1"] and t3["iadm"]["l2"] < t3["idm"]["l2"])


def test_paper_md(paper, paper_json):
    out, _ = paper
    md = (out / "paper.md").read_text(encoding="utf-8")
    assert "Table 3" in md and "Table 4" in md
    t3 = paper_json["tables"]["speed_error"]["ours"]
    assert f"| IADM | {t3['iadm']['l1']:.0f} | 1205 |" in md
    assert f"| IDM | {t3['idm']['l1']:.0f} | 2897 |" in md
    lines = md.splitlines()
    for c in paper_json["claims"]:
        (row,) = [ln for ln in lines if ln.startswith(f"| `{c['id']}` | {c['claim']} |")]
        verdict = "| holds |" if c["holds"] else "| **fails** |"
        assert row.endswith(verdict), (c["id"], row)
    for name in paper_json["figures"]:
        assert f"]({name})" in md


def test_paper_md_names_each_claim_id(paper, paper_json):
    out, _ = paper
    md = (out / "paper.md").read_text(encoding="utf-8")
    for c in paper_json["claims"]:
        assert f"| `{c['id']}` |" in md


def test_paper_figures_are_pngs(paper, paper_json):
    out, _ = paper
    pngs = sorted(out.glob("fig*.png"))
    assert [f.name[:5] for f in pngs] == FIGURES
    assert paper_json["figures"] == [f.name for f in pngs]
    for f in pngs:
        data = f.read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n"), f.name
        assert len(data) > 5_000, f.name
