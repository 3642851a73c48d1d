"""Channel scenarios end to end (issue #3): lossy-v2x, v2x-blackout, mixed-traffic, overrides,
bad channel parameters, and determinism of a link's draws when the scenario grows."""

import json
import subprocess
import sys

import pytest

from testbed.cli import main
from testbed.common.metrics import compute_metrics
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess

CAVS = ("cav1", "cav2", "cav3", "cav4")


@pytest.fixture(scope="module")
def lossy(tmp_path_factory):
    out = tmp_path_factory.mktemp("lossy")
    proc = subprocess.run([sys.executable, "-m", "testbed", "run", "lossy-v2x", "--rerun", "none",
                           "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "metrics.json").read_text())


def test_lossy_v2x_falls_back_to_sensor_without_collision(lossy):
    assert lossy["platoon"]["collisions"] == 0
    for vid in CAVS:
        tbs = lossy["vehicles"][vid]["time_by_source_s"]
        assert tbs["sensor"] > 1.0, f"{vid} never fell back"
        assert tbs["v2x"] > 150.0, f"{vid} hardly used V2X"
        assert sum(tbs.values()) == pytest.approx(200.0)


def test_lossy_v2x_realised_pdr_and_bursts(lossy):
    links = lossy["channel"]["links"]
    assert len(links) == 20  # 5 senders x 4 V2X receivers
    sent = sum(s["sent"] for s in links.values())
    delivered = sum(s["delivered"] for s in links.values())
    # 40k packets over 20 independent Gilbert-Elliott links: std of the pooled PDR is ~0.004
    # (binomial inflated by the burst correlation, (1 + l) / (1 - l) with l = 1 - p - r = 0.58)
    assert delivered / sent == pytest.approx(0.8, abs=0.02)
    mean_burst = sum(s["mean_burst_len"] for s in links.values()) / len(links)
    assert mean_burst == pytest.approx(3.0, abs=0.4)
    lat = links["cav1->cav2"]["latency_s"]
    assert lat["mean"] == pytest.approx(0.1, abs=0.01) and lat["p99"] > 0.15


def test_blackout_runs_on_sensors_for_the_outage(tmp_path):
    m = compute_metrics(run_inprocess(load_scenario("v2x-blackout")))
    for vid in CAVS:
        tbs = m["vehicles"][vid]["time_by_source_s"]
        # 20 s without new beacons, less the 0.5 s for which the last one stays fresh, plus the
        # 0.1 s until the first new one arrives, plus the first step (t = 0, nothing received yet)
        assert tbs["sensor"] == pytest.approx(20.0 - 0.5 + 0.1 + 0.1, abs=1e-6)
    stats = m["channel"]["links"]["lead->cav1"]
    assert stats["lost"]["outage"] == 200 and stats["max_burst_len"] == 200
    assert m["platoon"]["collisions"] == 0


def test_mixed_traffic_cav_behind_a_silent_car_is_sensor_only():
    r = run_inprocess(load_scenario("mixed-traffic"))
    m = compute_metrics(r)
    assert m["vehicles"]["cav4"]["time_by_source_s"]["sensor"] == pytest.approx(200.0)
    assert m["vehicles"]["cav2"]["time_by_source_s"]["v2x"] == pytest.approx(199.9)
    assert not any(k.startswith("human1->") for k in m["channel"]["links"])  # it sends nothing
    assert not any(k.endswith("->human1") for k in m["channel"]["links"])
    assert m["platoon"]["collisions"] == 0


def test_per_link_override_and_set_on_channel():
    s = load_scenario("paper-platoon", ["duration_s=50", "channel.links=[{sender: cav1, receiver: cav2, "
                                         "pdr: {kind: constant, value: 0.5}}]"])
    m = compute_metrics(run_inprocess(s))
    links = m["channel"]["links"]
    assert links["cav1->cav2"]["pdr"] == pytest.approx(0.5, abs=0.05)
    assert links["cav2->cav3"]["pdr"] == 1.0
    s2 = load_scenario("paper-platoon", ["duration_s=50", "channel.default.pdr.value=0.9"])
    assert s2.channel.default.pdr.value == 0.9


def test_adding_a_vehicle_does_not_change_an_existing_links_draws():
    base = load_scenario("lossy-v2x", ["duration_s=60"])
    raw = base.model_dump(mode="json")
    extra = dict(raw["vehicles"][-1], id="cav5", initial_position_m=-20.0)
    raw["vehicles"].append(extra)
    from testbed.config.scenario import scenario_from_raw

    grown = scenario_from_raw(raw)
    a, b = run_inprocess(base), run_inprocess(grown)
    for key in (("lead", "cav1"), ("cav1", "cav2"), ("cav3", "cav4")):
        assert a.links[key].stats().to_json() == b.links[key].stats().to_json()
    assert a.traces["cav2"].speed_mps == b.traces["cav2"].speed_mps


@pytest.mark.parametrize("override,field", [
    ("channel.default.pdr.value=1.5", "channel.default.pdr.value"),
    ("channel.default.latency={kind: constant, value_s: -0.1}", "channel.default.latency.value_s"),
    ("channel.default.drops={kind: gilbert_elliott, mean_burst_len: 0.5}",
     "channel.default.drops.mean_burst_len"),
    ("channel.default.latency={kind: empirical, file: /nonexistent/lat.csv}",
     "channel.default.latency.file"),
    ("channel.default.bogus=1", "channel.default.bogus"),
])
def test_bad_channel_parameters_exit_2_naming_the_field(override, field, capsys):
    code = main(["validate", "paper-platoon", "--set", override])
    err = capsys.readouterr().err
    assert code == 2
    assert field in err, err


def test_empirical_latency_file_relative_to_the_scenario(tmp_path):
    (tmp_path / "lat.csv").write_text("latency_s\n0.05\n0.07\n0.2\n")
    text = load_scenario("paper-platoon").model_dump(mode="json")
    text["channel"]["default"]["latency"] = {"kind": "empirical", "file": "lat.csv"}
    text["duration_s"] = 10
    import yaml

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(text))
    m = compute_metrics(run_inprocess(load_scenario(str(path))))
    lat = m["channel"]["links"]["cav1->cav2"]["latency_s"]
    assert 0.05 - 1e-9 <= lat["p50"] and lat["max"] <= 0.2 + 1e-9
