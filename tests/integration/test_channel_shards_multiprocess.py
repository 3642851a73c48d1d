"""Two channel shards in a real multi-process lockstep run over Zenoh (127.0.0.1, multicast scouting off).

lossy-v2x (5 vehicles, every link lossy with drawn latencies) for 20 s with ``--set
channel.shards=2``: the lane is split at its middle at the start (30 m: cav3 and cav4 behind it,
lead, cav1 and cav2 ahead), one ``testbed channel --shard I`` process per shard.

(a) each shard decided only its own receivers' links: its own stats messages (as the recorder
    kept them in run.mcap, and its summary in coordinator.json) hold the links to its receivers
    only, 4 senders x its receivers, and no receiver is claimed twice; both shards non-empty;
(b) the trajectories and the per-link statistics equal the one-channel lockstep run and the
    in-process engine bit for bit (trajectories.csv byte for byte, metrics.json apart from
    ``mode``, ``timing`` and the launcher's ``processes``).

In real time (paper-platoon, 10 s) each shard gives its receivers their beacons and the links merge
into the one channel's set. A vehicle killed in a sharded run (a declared
fault; ``pytest -m faults``) goes on as the ghost of the shard that owns it, whose truths the other
shard takes, and its follower falls back to its sensor. No process of a run is left behind.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from proctools import procs_with

pytest.importorskip("zenoh")

from testbed.bus.messages import decode_stats  # noqa: E402
from testbed.common.metrics import compute_metrics  # noqa: E402
from testbed.common.rundir import write_run  # noqa: E402
from testbed.config.scenario import load_scenario  # noqa: E402
from testbed.engines.inprocess import run_inprocess  # noqa: E402
from testbed.engines.lockstep import run_multiprocess  # noqa: E402
from testbed.record.mcap_io import read_mcap  # noqa: E402

RUN_TIMEOUT_S = 240
SCENARIO, DURATION = "lossy-v2x", ["duration_s=20"]
OWNED = {"channel-0": ["cav3", "cav4"], "channel-1": ["lead", "cav1", "cav2"]}


def metrics_of(run: Path) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    for key in ("mode", "timing", "processes", "faults"):
        m.pop(key, None)
    return m


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_two_channel_shards_decide_their_own_links_and_equal_one_channel_and_inprocess(tmp_path):
    s = load_scenario(SCENARIO, DURATION)
    result = run_inprocess(s)
    ref = write_run(result, compute_metrics(result), tmp_path / "inprocess")
    one = tmp_path / "one"
    run_multiprocess(s, one, mode="lockstep", rerun="none")
    two = tmp_path / "two"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", SCENARIO, "--mode", "lockstep", "--duration-s", "20",
                        "--set", "channel.shards=2", "--rerun", "none", "--out", str(two)],
                       capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert p.returncode == 0, p.stderr
    # each shard's own Zenoh user published only what its ACL allows it (its receivers' keys)
    router = json.loads((two / "metrics.json").read_text())["processes"]["router"]["security"]
    assert (router["access_control"], router["denied_messages"], router["refused_sessions"]) == ("acl", 0, 0)

    # (a) each shard's own final stats: only its receivers' links, 4 senders each
    finals = {}
    for rec in read_mcap(two / "run.mcap").by_topic("/channel/stats"):
        m = decode_stats(rec.data)
        if m["final"]:
            finals[m["shard"]["name"]] = m
    assert sorted(finals) == ["channel-0", "channel-1"]
    for name, m in finals.items():
        assert m["shard"]["receivers"] == OWNED[name]
        assert sorted({item["receiver"] for item in m["links"]}) == sorted(OWNED[name])
        assert len(m["links"]) == 4 * len(OWNED[name])
        assert sum(item["stats"]["sent"] for item in m["links"]) == 201 * len(m["links"])  # every step, every link
    assert sum(len(m["links"]) for m in finals.values()) == 20  # 5 x 4 directed links, none twice
    info = json.loads((two / "procs" / "coordinator.json").read_text())
    shards = info["channel_shards"]
    assert {name: (x["receivers"], x["links"], x["bounds_m"]) for name, x in shards.items()} == {
        "channel-0": (OWNED["channel-0"], 8, [30.0]), "channel-1": (OWNED["channel-1"], 12, [30.0])}
    # the platoon drives forward: the rear shard's receivers leave its interval, counted, kept
    assert sorted(shards["channel-0"]["crossed"]) == ["cav3", "cav4"] and shards["channel-1"]["crossed"] == {}
    assert info["dropped"] == {"coordinator": {}, "channel-0": {}, "channel-1": {}}
    assert info["lost"] == {} and info["final_stats"] is True
    launcher = json.loads((two / "procs" / "launcher.json").read_text())
    assert launcher["exit_codes"]["channel-0"] == 0 and launcher["exit_codes"]["channel-1"] == 0
    assert "channel" not in launcher["exit_codes"]
    log0 = (two / "procs" / "channel-0.log").read_text()
    assert "receivers ['cav3', 'cav4'], 8 links, 2 left the interval" in log0

    # (b) bit for bit: the two shards, the one channel, the in-process engine
    traj = (ref / "trajectories.csv").read_bytes()
    assert (one / "trajectories.csv").read_bytes() == traj
    assert (two / "trajectories.csv").read_bytes() == traj
    m_ref, m_one, m_two = metrics_of(ref), metrics_of(one), metrics_of(two)
    assert m_two["channel"]["links"] == m_ref["channel"]["links"]  # the per-link statistics
    assert m_one == m_ref and m_two == m_ref
    links = m_two["channel"]["links"]
    assert len(links) == 20 and sum(x["lost"]["loss"] for x in links.values()) > 0  # a lossy run, not a trivial one
    assert procs_with(info["run_id"]) == []


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_a_real_time_run_with_two_shards_gives_every_receiver_its_beacons_from_its_shard(tmp_path):
    out = tmp_path / "rt"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "realtime", "--duration-s",
                        "10", "--set", "channel.shards=2", "--rerun", "none", "--out", str(out)],
                       capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert p.returncode == 0, p.stderr  # (timing may be degraded on a busy machine: a warning, not a failure)
    m = json.loads((out / "metrics.json").read_text())
    assert all(o["ok"] and o["exit_code"] == 0 for o in m["processes"].values()), m["processes"]
    assert m["platoon"]["collisions"] == 0
    info = json.loads((out / "procs" / "coordinator.json").read_text())
    shards = info["channel_shards"]
    assert {name: (x["receivers"], x["links"]) for name, x in shards.items()} == {
        "channel-0": (OWNED["channel-0"], 8), "channel-1": (OWNED["channel-1"], 12)}
    links = m["channel"]["links"]
    assert len(links) == 20
    # paper-platoon's ideal link: every beacon taken in is delivered (a late one may miss the end)
    assert all(x["sent"] >= 95 and x["delivered"] == x["sent"] for x in links.values()), links
    with (out / "trajectories.csv").open() as fh:
        got = list(csv.DictReader(fh))
    cav4 = [r["source"] for r in got if r["vehicle"] == "cav4" and float(r["t_s"]) > 1.0]
    # its leader's beacons came (from the rear shard, which owns cav4): V2X nearly all the time
    assert cav4 and sum(x in ("v2x", "fused") for x in cav4) >= 0.9 * len(cav4), cav4
    assert procs_with(info["run_id"]) == []


@pytest.mark.faults  # a killed process (pytest -m faults; .ci/run runs them)
def test_a_vehicle_killed_in_a_sharded_run_is_its_shards_ghost(tmp_path):
    out = tmp_path / "killed"
    s = load_scenario("paper-platoon", ["duration_s=20", "channel.shards=2",
                                        "faults=[{process: cav2, action: kill, at_s: 5.0}]"])
    m = run_multiprocess(s, out, mode="lockstep", rerun="none")
    assert m["processes"]["cav2"]["exit_code"] == -signal.SIGKILL and m["processes"]["cav2"]["ok"]
    assert all(o["ok"] and o["exit_code"] == 0 for name, o in m["processes"].items() if name != "cav2")
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 0
    assert m["processes"]["router"]["security"]["denied_messages"] == 0  # the ghost's truths: channel-1's to publish
    info = json.loads((out / "procs" / "coordinator.json").read_text())
    k_ghost = info["ghosts"]["cav2"]  # the front shard (lead, cav1, cav2) stepped it
    # killed once a truth of t >= 5 s came in: a ghost from the tick after its last state (48 or later)
    assert 48 <= k_ghost <= 60 and info["channel_shards"]["channel-1"]["receivers"] == ["lead", "cav1", "cav2"]
    assert f"vehicle cav2 lost; stepping it as a ghost from tick {k_ghost}" in (out / "procs" / "channel-1.log").read_text()
    assert "vehicle cav2 lost; its shard steps it as a ghost" in (out / "procs" / "channel-0.log").read_text()
    with (out / "trajectories.csv").open() as fh:
        got = list(csv.DictReader(fh))
    assert len(got) == 201 * 5  # the run went on to the end, cav2 as a ghost
    cav3 = [r["source"] for r in got if r["vehicle"] == "cav3" and float(r["t_s"]) > k_ghost * 0.1 + 1.0]
    assert cav3 and set(cav3) == {"sensor"}  # cav2's beacons stopped: its follower (the rear shard's) on its sensor
    assert [float(r["speed_mps"]) for r in got if r["vehicle"] == "cav2"][-1] > 10.0  # the ghost kept driving
    assert procs_with(info["run_id"]) == []
