"""Recording, read back: run.mcap (mcap reader), run.rrd (rerun.chunk.RrdReader, `rerun rrd verify`),
`testbed report` on the .mcap, `testbed replay`, the killed recorder, and recording not changing the numbers.
"""

from __future__ import annotations

import json

import orjson
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from testbed.config.scenario import load_scenario

mcap_reader = pytest.importorskip("mcap.reader")
rr_chunk = pytest.importorskip("rerun.chunk")

RUN_TIMEOUT_S = 180
DURATION_S = 30
IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]
N = round(DURATION_S / 0.1)  # steps 0..N


def _testbed(*argv: str, timeout: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed", *argv], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """paper-platoon, 30 s: lockstep with --rerun save; inprocess with save and with none."""
    root = tmp_path_factory.mktemp("recording")
    out, procs = {}, {}
    started = time.perf_counter()
    try:  # the three at once: the lockstep run's processes wait on each other's messages much of the time
        for name, mode, rerun in (("lockstep", "lockstep", "save"), ("inprocess", "inprocess", "save"),
                                  ("norerun", "inprocess", "none")):
            out[name] = root / name
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", mode, "--duration-s",
                 str(DURATION_S), "--rerun", rerun, "--out", str(out[name])],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for name, p in procs.items():
            _, err = p.communicate(timeout=RUN_TIMEOUT_S)
            assert p.returncode == 0, err
            print(f"{name}: {time.perf_counter() - started:.2f} s")
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    return out


def mcap_messages(path: Path) -> dict[str, list]:
    """topic -> [(sequence, log_time, publish_time, data)] with the standard indexed reader (the data
    channels: JSON; the Foxglove-native ``/foxglove/*`` channels, protobuf: tests/e2e/test_foxglove_recording.py)."""
    got: dict[str, list] = {}
    with path.open("rb") as fh:
        reader = mcap_reader.make_reader(fh)
        for schema, channel, m in reader.iter_messages():
            if channel.topic.startswith("/foxglove/"):
                assert schema.name.startswith("foxglove.") and channel.message_encoding == "protobuf"
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            got.setdefault(channel.topic, []).append((m.sequence, m.log_time, m.publish_time, bytes(m.data)))
    return got


def rrd_rows(path: Path) -> Counter:
    rows: Counter = Counter()
    for chunk in rr_chunk.RrdReader(path).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
    return rows


def test_mcap_holds_every_vehicle_message_in_lockstep(runs):
    path = runs["lockstep"] / "run.mcap"
    got = mcap_messages(path)
    for vid in IDS:
        for topic in (f"/truth/{vid}", f"/tx/{vid}", f"/state/{vid}", f"/sensor/{vid}"):
            assert sorted(seq for seq, *_ in got[topic]) == list(range(N + 1)), topic  # none missing
    for seq, log_ns, pub_ns, data in got["/state/cav2"]:
        assert log_ns == pub_ns == round(seq * 0.1 * 1e9)  # simulation time as publish time
    links = [t for t in got if t.startswith("/rx/")]
    assert len(links) == 20  # one channel per directed link
    assert all(len(got[t]) >= N - 1 for t in links)  # paper-platoon: every beacon is delivered
    state = json.loads(got["/state/cav1"][100][3])
    assert {"s_fgap_m", "s_safe_m", "s_net_m", "v_acc_mps", "v_dec_mps"} <= set(state["internals"])
    assert state["source"] in ("v2x", "fused", "sensor", "free") and state["bound"]
    assert {"/channel/stats", "/events", "/run/scenario", "/run/summary"} <= set(got)
    with path.open("rb") as fh:
        summary = mcap_reader.make_reader(fh).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    print(f"run.mcap {path.stat().st_size} bytes, {summary.statistics.message_count} messages, "
          f"{len(summary.chunk_indexes)} chunks, {len(got)} topics")


def test_inprocess_records_the_same_step_messages_as_lockstep(runs):
    a, b = mcap_messages(runs["inprocess"] / "run.mcap"), mcap_messages(runs["lockstep"] / "run.mcap")
    per_step = [t for t in b if t.split("/")[1] in ("truth", "tx", "state", "sensor", "rx")]
    assert sorted(per_step) == sorted(t for t in a if t.split("/")[1] in ("truth", "tx", "state", "sensor", "rx"))
    signed = 0
    for topic in per_step:
        if topic.split("/")[1] in ("tx", "rx"):  # lockstep's beacons are signed (docs/security.md): the
            theirs = [_unsigned(m) for m in b[topic]]  # same beacons, times and order once the signer
            signed += sum(m != u for m, u in zip(b[topic], theirs))  # and signature are taken off
            assert a[topic] == theirs, topic
        elif topic.startswith("/state/"):  # the final state adds its signature checks' counts
            final = json.loads(b[topic][-1][3])
            assert final["final"] and final["signing"]["verified"] > 0 and final["signing"]["unsigned"] == 0
            del final["signing"]
            assert a[topic] == b[topic][:-1] + [(*b[topic][-1][:3], orjson.dumps(final))], topic
        else:
            assert a[topic] == b[topic], topic  # the same bytes at the same times
    assert signed == sum(len(b[t]) for t in per_step if t.split("/")[1] in ("tx", "rx"))  # every beacon signed


def _unsigned(message: tuple) -> tuple:
    """An MCAP message of a beacon (``/tx``) or a delivered beacon (``/rx``) without its signer and
    signature, written as the in-process engine writes it (the recorder's JSON: orjson, compact)."""
    seq, log_ns, pub_ns, data = message
    obj = json.loads(data)
    beacon = obj["beacon"] if obj.get("type") == "link_rx" else obj
    assert beacon["signer"] == beacon["sender"] and len(beacon["sig"]) > 80
    del beacon["signer"], beacon["sig"]
    return seq, log_ns, pub_ns, orjson.dumps(obj)


def test_rrd_has_the_entity_paths_and_a_row_per_step(runs):
    for name in ("lockstep", "inprocess"):
        rrd = runs[name] / "run.rrd"
        rows = rrd_rows(rrd)
        for vid in IDS:
            for what in (f"/world/vehicles/{vid}", f"/plots/speed/{vid}", f"/plots/accel/{vid}"):
                assert rows[what] == N + 1, (name, what)
            assert rows[f"/plots/jerk/{vid}"] == N
            if vid != "lead":
                assert rows[f"/plots/gap/{vid}"] == N + 1
        assert rows["/channel/lead-\\>cav1/latency"] >= N - 1
        assert rows["/channel/lead-\\>cav1/pdr"] > 0 and rows["/events"] > 0
        reader = rr_chunk.RrdReader(rrd)
        assert [r.recording_id for r in reader.recordings()] == [json.loads(
            (runs[name] / "procs" / "launcher.json").read_text())["run_id"] if name == "lockstep" else name]
        assert reader.blueprints(), "no default blueprint"
        p = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr


def test_report_on_the_mcap_equals_the_runs_metrics_json(runs):
    for name in ("lockstep", "inprocess"):
        p = _testbed("report", str(runs[name] / "run.mcap"), "--json")
        assert p.returncode == 0, p.stderr
        metrics = json.loads((runs[name] / "metrics.json").read_text())
        if name == "lockstep":  # the launcher's account of its processes, added after the recording ended
            assert metrics.pop("faults") == [] and all(o["ok"] for o in metrics.pop("processes").values())
        assert json.loads(p.stdout) == metrics
        assert "equal to the run's metrics.json" in p.stderr
    p = _testbed("report", str(runs["lockstep"]))
    assert p.returncode == 0 and "paper-platoon (lockstep" in p.stdout


def test_report_prints_rounded_figures_with_units(runs):
    import re

    m = json.loads((runs["lockstep"] / "metrics.json").read_text())
    out = _testbed("report", str(runs["lockstep"])).stdout
    p = m["platoon"]
    assert f"speed error  l1 {p['speed_error_l1']:.1f} m/s  l2 {p['speed_error_l2']:.2f} m/s" in out
    assert f"min gap {p['min_gap_m']:.2f} m;" in out
    cav1 = next(line for line in out.splitlines() if line.startswith("cav1 "))
    assert f"{m['vehicles']['cav1']['min_gap_m']:.2f} m" in cav1 and "m/s2" in cav1 and "m/s3" in cav1
    link = next(line for line in out.splitlines() if line.startswith("lead->cav1 "))
    assert "100.0 ms" in link  # paper-platoon: a constant 100 ms
    assert not re.search(r"\d\.\d{5,}", out), out  # no float printed with all its digits


def test_replay_gives_the_live_entities_and_rows(runs, tmp_path):
    out = tmp_path / "replay.rrd"
    p = _testbed("replay", str(runs["lockstep"] / "run.mcap"), "--save", str(out))
    assert p.returncode == 0, p.stderr
    assert rrd_rows(out) == rrd_rows(runs["lockstep"] / "run.rrd")


def test_recording_does_not_change_the_numbers(runs):
    a = json.loads((runs["inprocess"] / "metrics.json").read_text())
    b = json.loads((runs["norerun"] / "metrics.json").read_text())
    a.pop("timing"), b.pop("timing")
    assert a == b
    assert (runs["inprocess"] / "trajectories.csv").read_bytes() == (runs["norerun"] / "trajectories.csv").read_bytes()
    assert (runs["norerun"] / "run.mcap").is_file() and not (runs["norerun"] / "run.rrd").exists()
    c = json.loads((runs["lockstep"] / "metrics.json").read_text())
    assert c.pop("mode") == "lockstep" and a.pop("mode") == "inprocess"
    c.pop("timing"), c.pop("processes"), c.pop("faults")  # the launcher's account of its processes
    assert a == c


def test_spawn_without_a_display_saves_with_a_note(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--duration-s", "2", "--rerun",
                        "spawn", "--out", str(tmp_path / "r")], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "no display" in p.stderr and (tmp_path / "r" / "run.rrd").is_file()


def _recorder_pid(run_id: str) -> int:
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if run_id in cmd and "testbed recorder" in cmd:
                return int(entry)
    raise AssertionError("no recorder process")


@pytest.mark.faults  # a killed process (pytest -m faults; .ci/run runs them)
def test_a_killed_recorder_leaves_files_that_report_and_replay_read(tmp_path):
    from testbed.engines.lockstep import run_lockstep

    # a declared fault (the scenario's faults): the run exits 0 without its recorder from 15 s on
    s = load_scenario("paper-platoon", [f"duration_s={DURATION_S}", "faults=[{process: recorder, action: kill, at_s: 15}]"])
    out = tmp_path / "killed-recorder"
    m = run_lockstep(s, out, max_wall_s=RUN_TIMEOUT_S, rerun="save")
    killed = {"k": round(m["faults"][0]["fired_at_s"] / s.step_s)}
    assert m["processes"]["recorder"]["exit_code"] == -signal.SIGKILL and m["processes"]["recorder"]["ok"]
    assert "k" in killed and m["platoon"]["collisions"] == 0  # the run went on without its recorder
    assert json.loads((out / "procs" / "launcher.json").read_text())["exit_codes"]["recorder"] == -signal.SIGKILL
    p = _testbed("report", str(out / "run.mcap"), "--json")
    assert p.returncode == 0, p.stderr
    assert "recovery path" in p.stderr and "partial" in p.stderr
    partial = json.loads(p.stdout)
    assert 0 < partial["duration_s"] < DURATION_S
    p = _testbed("replay", str(out / "run.mcap"), "--save", str(tmp_path / "replay.rrd"))
    assert p.returncode == 0 and "recovered" in p.stderr, p.stderr
    assert rrd_rows(tmp_path / "replay.rrd")["/plots/speed/cav1"] > 0
    rows = rrd_rows(out / "run.rrd")  # the killed run's own .rrd still reads
    assert rows["/plots/speed/cav1"] > 0
