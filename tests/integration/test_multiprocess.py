"""The multi-process testbed over real Zenoh (127.0.0.1, multicast scouting off), one OS process per vehicle.

* ``--mode lockstep`` gives byte-identical ``trajectories.csv`` and the same ``metrics.json``
  (apart from ``mode`` and ``timing``) as ``--mode inprocess`` for paper-platoon and lossy-v2x;
* ``--mode realtime`` runs paper-platoon for 20 s on the wall clock and reports its timing
  (real-time factor, step overruns, step jitter p99) and the per-link latency error, and on time
  has the in-process trajectories byte for byte;
* malformed payloads (random bytes, wrong version, NaN, unknown sender...) injected on the run's
  ``tx`` and ``state`` keys by a foreign session change nothing and are counted;
* a vehicle killed with SIGKILL is reported within 100 ms, goes on as a ghost, its follower falls
  back to its sensor and nothing collides; a killed channel leaves every CAV on its sensor, no
  collision (these fault tests, and the double faults, are marked ``faults``: ``pytest -m faults``,
  run by .ci/run after the default suite); the single processes have the same entry shape;
* no process of a run is left behind (scan of /proc for the run id; tests/conftest.py checks the
  whole suite).
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from proctools import StateSubscription, procs_with

zenoh = pytest.importorskip("zenoh")

from testbed.bus import keys  # noqa: E402
from testbed.bus.zenoh_conf import client_config  # noqa: E402
from testbed.common.metrics import compute_metrics  # noqa: E402
from testbed.common.rundir import write_run  # noqa: E402
from testbed.config.scenario import Fault, load_scenario  # noqa: E402
from testbed.engines.inprocess import run_inprocess  # noqa: E402
from testbed.engines.lockstep import LockstepError, run_lockstep, run_multiprocess  # noqa: E402

BLOCK = zenoh.CongestionControl.BLOCK  # an outsider's puts all reach the router (DROP, put's default, may not)

RUN_TIMEOUT_S = 180
IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]


def listening_addresses(pids: list[int]) -> set[str]:
    """'ip:port' of every TCP/UDP socket in LISTEN (or unconnected UDP) state owned by ``pids``."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                try:
                    target = os.readlink(f"/proc/{pid}/fd/{fd}")
                except OSError:
                    continue
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    found = set()
    for table, listen_state in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):
        try:
            lines = Path(f"/proc/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if inode in inodes and state == listen_state:
                addr_hex, port_hex = local.split(":")
                if len(addr_hex) == 8:
                    addr = ".".join(str(int(addr_hex[i:i + 2], 16)) for i in (6, 4, 2, 0))
                else:
                    addr = "::1" if addr_hex == "00000000000000000000000001000000" else addr_hex
                found.add(f"{addr}:{int(port_hex, 16)}")
    return found


def pid_of(run_id: str, flag: str) -> int:
    pids = [pid for pid in procs_with(run_id)
            if flag in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()]
    assert len(pids) == 1, pids
    return pids[0]


def same_run(a: Path, b: Path, mode: str = "lockstep") -> None:
    assert (a / "trajectories.csv").read_bytes() == (b / "trajectories.csv").read_bytes()
    ma = json.loads((a / "metrics.json").read_text())
    mb = json.loads((b / "metrics.json").read_text())
    assert ma.pop("mode") == "inprocess" and mb.pop("mode") == mode
    ma.pop("timing"), mb.pop("timing")
    assert mb.pop("faults") == [] and all(o["ok"] for o in mb.pop("processes").values())  # the launcher's
    assert ma == mb


def inprocess_run(s, out: Path) -> Path:
    result = run_inprocess(s)
    return write_run(result, compute_metrics(result), out)


def rows(run: Path) -> list[dict]:
    with (run / "trajectories.csv").open() as fh:
        return list(csv.DictReader(fh))


def info_of(run: Path) -> dict:
    return json.loads((run / "procs" / "coordinator.json").read_text())


def events_of(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("scenario", ["paper-platoon", pytest.param("lossy-v2x", marks=pytest.mark.long)])  # (long: -m long)
def test_lockstep_equals_inprocess(tmp_path, scenario):
    # the first 60 s through the CLI (the whole runs in lockstep: tests/e2e/test_fingerprints.py)
    ref = inprocess_run(load_scenario(scenario, ["duration_s=60"]), tmp_path / "inprocess")
    out = tmp_path / "lockstep"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", scenario, "--mode", "lockstep", "--duration-s", "60",
                        "--rerun", "none", "--out", str(out)],
                       capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert p.returncode == 0, p.stderr
    assert f"{scenario} (lockstep)" in p.stdout
    same_run(ref, out)
    info = info_of(out)
    assert info["dropped"] == {"coordinator": {}, "channel": {}}
    assert info["lost"] == {} and info["final_stats"] is True
    launcher = json.loads((out / "procs" / "launcher.json").read_text())
    assert set(launcher["exit_codes"].values()) == {0}
    assert procs_with(info["run_id"]) == []


def test_realtime_reports_timing_and_latency_error(tmp_path):
    out = tmp_path / "realtime"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "realtime",
                        "--duration-s", "20", "--rerun", "none", "--out", str(out)],
                       capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "realtime" and m["duration_s"] == 20
    t = m["timing"]
    # 200 steps of 0.1 s on the wall clock: about 20 s, whatever the load
    assert 0.9 < t["realtime_factor"] < 1.05
    assert 19.5 < t["loop_s"] < 30
    assert isinstance(t["step_overrun_count"], int) and 0 <= t["step_overrun_count"] <= 201 * 5
    assert 0.0 <= t["step_jitter_p99_s"] < 0.1
    # the four CAVs await their sensor readings (the scripted lead does not): each counted its misses
    assert isinstance(t["sensor_missed"], int) and t["sensor_missed_fraction"] == t["sensor_missed"] / (201 * 4)
    links = m["channel"]["links"]
    assert len(links) == 20
    for name, link in links.items():
        assert link["sent"] >= 199, name  # one beacon per step per link (the first may predate the start)
        assert link["latency_error_p99_s"] is not None and 0.0 <= link["latency_error_p99_s"] < 0.1, name
    assert m["platoon"]["collisions"] == 0
    got = rows(out)
    assert len(got) == 201 * 5
    assert {r["source"] for r in got if r["vehicle"] != "lead"} <= {"v2x", "sensor", "fused", "free"}
    assert procs_with(info_of(out)["run_id"]) == []
    # real time runs lockstep's order on the wall clock (each step's inputs sent a step ahead, the
    # vehicles at their phases in the step): on time, nothing comes late, and the run has the
    # in-process numbers bit for bit
    assert (t["late_deliveries"], t["sensor_missed"]) == (0, 0), t
    assert m["timing"]["phases_steps"] == {"start": 0.1, "spread": 0.5}
    ref = tmp_path / "inprocess"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "inprocess",
                        "--duration-s", "20", "--rerun", "none", "--out", str(ref)],
                       capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert p.returncode == 0, p.stderr
    assert (out / "trajectories.csv").read_bytes() == (ref / "trajectories.csv").read_bytes()


@pytest.mark.parametrize("name, sets", [("lossy-v2x", []), ("paper-platoon", ["channel.default.latency.value_s=0"])],
                         ids=["lossy-v2x", "zero-latency"])
def test_realtime_on_time_equals_inprocess(tmp_path, name, sets):
    """Lognormal latency, Gilbert-Elliott losses and in-order hold-back (lossy-v2x), and a latency
    of 0 (which the old order, the beacon sent at its generation time, could never deliver in time):
    each step's inputs go out a step ahead, so nothing is late and real time has the in-process
    numbers byte for byte."""
    flags = [x for kv in sets for x in ("--set", kv)]
    out, ref = tmp_path / "realtime", tmp_path / "inprocess"
    for mode, where in (("realtime", out), ("inprocess", ref)):
        p = subprocess.run([sys.executable, "-m", "testbed", "run", name, "--mode", mode, "--duration-s", "10",
                            "--rerun", "none", "--out", str(where), *flags],
                           capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
        assert p.returncode == 0, p.stderr
    t = json.loads((out / "metrics.json").read_text())["timing"]
    assert (t["late_deliveries"], t["sensor_missed"]) == (0, 0), t
    assert (out / "trajectories.csv").read_bytes() == (ref / "trajectories.csv").read_bytes()


def _bad_beacons(sender: str) -> list[tuple[str, str, bytes]]:
    good = {"v": 1, "type": "beacon", "sender": sender, "seq": 0, "gen_time_s": 0.0,
            "position_m": 1.0, "speed_mps": 1.0, "accel_mps2": 0.0, "length_m": 5.0}
    missing = dict(good)
    del missing["speed_mps"]
    other = "cav3" if sender != "cav3" else "cav2"
    return [
        ("tx", sender, os.urandom(64)),
        ("tx", sender, b"\xff\xfe not json"),
        ("tx", sender, json.dumps({**good, "v": 2}).encode()),
        ("tx", sender, json.dumps({**good, "type": "truth"}).encode()),
        ("tx", sender, json.dumps(missing).encode()),
        ("tx", sender, json.dumps({**good, "position_m": math.nan}).encode()),  # NaN literal
        ("tx", sender, json.dumps({**good, "speed_mps": math.inf}).encode()),
        ("tx", sender, json.dumps({**good, "sender": "intruder"}).encode()),  # unknown sender
        ("tx", "intruder", json.dumps({**good, "sender": "intruder"}).encode()),  # unknown sender, own key
        ("tx", sender, json.dumps({**good, "sender": other}).encode()),  # key and payload disagree
    ]


def _bad_states(vehicle: str) -> list[tuple[str, str, bytes]]:
    good = {"v": 1, "type": "state", "vehicle": vehicle, "k": 0, "t_s": 0.0, "position_m": 0.0,
            "speed_mps": 0.0, "accel_mps2": 0.0, "source": "v2x", "bound": "", "internals": {},
            "by": "vehicle", "final": False}
    return [
        ("state", vehicle, os.urandom(32)),
        ("state", vehicle, json.dumps({**good, "v": 7}).encode()),
        ("state", vehicle, json.dumps({**good, "speed_mps": math.nan}).encode()),
        ("state", vehicle, json.dumps({**good, "vehicle": "intruder"}).encode()),
        ("state", "intruder", json.dumps({**good, "vehicle": "intruder"}).encode()),
    ]


def test_malformed_payloads_are_dropped_and_counted(tmp_path):
    s = load_scenario("lossy-v2x", ["duration_s=20"])
    ref = inprocess_run(s, tmp_path / "inprocess")
    batch = [item for v in IDS for item in (*_bad_beacons(v), *_bad_states(v))]
    n_tx = sum(1 for kind, _, _ in batch if kind == "tx")
    n_state = len(batch) - n_tx
    sent = {"rounds": 0}
    listening: dict = {}
    stop = threading.Event()
    threads, sessions = [], []

    def on_ready(run_id: str, endpoint: str) -> None:
        z = zenoh.open(client_config(endpoint))
        sessions.append(z)
        key = {"tx": keys.tx, "state": keys.state}
        # every process of the run (and this one, which hosts the router) listens on loopback only
        listening["addresses"] = listening_addresses([os.getpid(), *procs_with(run_id)])

        def inject_round() -> None:
            for kind, who, payload in batch:
                z.put(key[kind](run_id, who), payload, congestion_control=BLOCK)
            sent["rounds"] += 1

        inject_round()  # before tick 0 (the coordinator waits for our token): every one is counted

        def keep_injecting() -> None:  # and while the ticks run
            while not stop.is_set():
                inject_round()
                stop.wait(0.01)

        th = threading.Thread(target=keep_injecting, daemon=True)
        th.start()
        threads.append(th)

    out = tmp_path / "lockstep"
    try:
        run_lockstep(s, out, on_ready=on_ready, max_wall_s=RUN_TIMEOUT_S, insecure=True)
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=10)
        for z in sessions:
            z.close()
    same_run(ref, out)
    info = info_of(out)
    tx_dropped = info["dropped"]["channel"].get("tx_malformed", 0)
    state_dropped = info["dropped"]["coordinator"].get("state_malformed", 0)
    assert n_tx <= tx_dropped <= n_tx * sent["rounds"]
    assert n_state <= state_dropped <= n_state * sent["rounds"]
    assert listening["addresses"], "the run's router must be listening"
    assert all(a.startswith("127.0.0.1:") for a in listening["addresses"]), listening["addresses"]
    assert procs_with(info["run_id"]) == []


def _kill_at_tick(victim: str, k_kill: int, flag: str, killed: dict, then: tuple = ()):
    """An on_ready hook: SIGKILL the process with ``flag`` once ``victim``'s state of ``k_kill`` is
    seen (``killed``: its wall time and tick); ``then``: more ``(victim, k_kill, flag)`` kills, each
    after the one before (all of them in ``killed["kills"]``)."""
    sessions = []
    plans = [(victim, k_kill, flag), *then]

    def on_ready(run_id: str, endpoint: str) -> None:
        pids = [pid_of(run_id, f) for _, _, f in plans]
        z = zenoh.open(client_config(endpoint))
        sessions.append(z)
        killed["run"] = run_id
        killed["kills"] = []

        def on_state(m) -> None:
            i = len(killed["kills"])
            if i == len(plans) or m.vehicle != plans[i][0] or m.k < plans[i][1]:
                return
            os.kill(pids[i], signal.SIGKILL)
            killed["kills"].append({"flag": plans[i][2], "wall": time.time(), "k": m.k})
            if i == 0:
                killed["wall"], killed["k"] = killed["kills"][0]["wall"], m.k

        killed["sub"] = StateSubscription(z, run_id, on_state, IDS)

    return on_ready, sessions


def _process_of(flag: str) -> str:
    return flag.removeprefix("--id ").removeprefix("testbed ")


def run_and_kill(s, out: Path, *, victim: str, k_kill: int, flag: str, mode: str = "lockstep",
                 max_wall_s: float = RUN_TIMEOUT_S, then: tuple = ()):
    """Run ``s`` (lockstep or realtime) with a declared fault (the scenario's ``faults``): SIGKILL the
    process with ``flag`` (``--id cav2``, ``testbed channel``) once the run reaches tick ``k_kill`` (and
    the ``then`` ``(victim, k, flag)`` ones after it); (metrics, kill info, process_lost events). The
    run exits 0: the faults are part of it. ``victim`` is kept for the call sites' reading only."""
    plans = [(victim, k_kill, flag), *then]
    faults = tuple(Fault(process=_process_of(f), action="kill", at_s=k * s.step_s) for _, k, f in plans)
    m = run_multiprocess(s.model_copy(update={"faults": faults}), out, mode=mode, max_wall_s=max_wall_s)
    fired = m["faults"]
    assert [f["process"] for f in fired] == [f.process for f in faults], fired
    for f in fired:
        assert m["processes"][f["process"]]["exit_code"] == -signal.SIGKILL and m["processes"][f["process"]]["ok"]
    assert all(o["ok"] for o in m["processes"].values()), m["processes"]
    kills = [{"flag": flag_, "wall": f["wall_unix_s"], "k": round(f["fired_at_s"] / s.step_s)}
             for (_, _, flag_), f in zip(plans, fired)]
    run_id = json.loads((out / "procs" / "launcher.json").read_text())["run_id"]
    killed = {"run": run_id, "kills": kills, "wall": kills[0]["wall"], "k": kills[0]["k"]}
    lost = [e for e in events_of(out) if e["kind"] == "process_lost"]
    return m, killed, lost


def sources_after(got: list[dict], vehicle: str, t_s: float) -> list[str]:
    return [r["source"] for r in got if r["vehicle"] == vehicle and float(r["t_s"]) > t_s]


@pytest.mark.faults  # a killed process (pytest -m faults; .ci/run runs them)
def test_killed_vehicle_is_reported_and_its_follower_falls_back_to_its_sensor(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=60"])
    out = tmp_path / "killed-vehicle"
    m, killed, lost = run_and_kill(s, out, victim="cav2", k_kill=200, flag="--id cav2")
    assert "wall" in killed
    assert [e["subject"] for e in lost] == ["cav2"]
    assert 0.0 <= lost[0]["wall_unix_s"] - killed["wall"] < 0.1  # reported within 100 ms
    assert "cav2" in info_of(out)["lost"]
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 0
    got = rows(out)
    assert len(got) == 601 * 5  # the run went on to the end, cav2 as a ghost
    t_kill = killed["k"] * s.step_s
    cav3_after = sources_after(got, "cav3", t_kill + 1.0)
    assert cav3_after and set(cav3_after) == {"sensor"}
    cav3_before = [r["source"] for r in got if r["vehicle"] == "cav3" and 1.0 < float(r["t_s"]) < t_kill]
    assert set(cav3_before) == {"v2x"}
    cav2_speed = [float(r["speed_mps"]) for r in got if r["vehicle"] == "cav2"]
    assert cav2_speed[-1] > 10.0  # the ghost kept driving
    launcher = json.loads((out / "procs" / "launcher.json").read_text())
    assert launcher["exit_codes"]["cav2"] == -signal.SIGKILL
    assert procs_with(killed["run"]) == []


@pytest.mark.faults  # a killed process (pytest -m faults; .ci/run runs them)
def test_killed_channel_leaves_every_cav_on_its_sensor(tmp_path):
    s = load_scenario("paper-platoon")
    out = tmp_path / "killed-channel"
    m, killed, lost = run_and_kill(s, out, victim="cav1", k_kill=300, flag="testbed channel")
    assert [e["subject"] for e in lost] == ["channel"]
    assert 0.0 <= lost[0]["wall_unix_s"] - killed["wall"] < 0.1
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 0
    got = rows(out)
    assert len(got) == 2001 * 5
    t_kill = killed["k"] * s.step_s
    for cav in IDS[1:]:
        assert set(sources_after(got, cav, t_kill + 1.0)) == {"sensor"}, cav
    assert procs_with(killed["run"]) == []


@pytest.mark.faults  # a killed process (pytest -m faults; .ci/run runs them)
def test_a_failing_coordinator_fails_the_run_clearly(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=30"])
    killed: dict = {}
    on_ready, sessions = _kill_at_tick("cav1", 50, "testbed coordinator", killed)
    try:
        with pytest.raises(LockstepError, match="coordinator"):
            run_lockstep(s, tmp_path / "killed-coordinator", on_ready=on_ready, max_wall_s=60, insecure=True)
    finally:
        killed.get("sub") and killed["sub"].undeclare()
        for z in sessions:
            z.close()
    assert procs_with(killed["run"]) == []  # (no run directory to read: the run failed)


def test_single_processes_have_one_entry_shape():
    for cmd in ("vehicle", "channel", "coordinator"):
        p = subprocess.run([sys.executable, "-m", "testbed", cmd, "--help"], capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 0
        for flag in ("--run-dir", "--run-id", "--scenario", "--connect", "--listen", "--user", "--password",
                     "--mode", "--max-wall-s", "--step-timeout-s"):
            assert flag in p.stdout, (cmd, flag)
    p = subprocess.run([sys.executable, "-m", "testbed", "vehicle", "--run-dir", "/tmp", "--run-id", "x",
                        "--id", "cav1", "--connect", "not-an-endpoint"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "not-an-endpoint" in p.stderr


def _start_router(port: int) -> subprocess.Popen:
    router = subprocess.Popen([sys.executable, "-m", "testbed", "router", "--listen", f"tcp/127.0.0.1:{port}",
                               "--max-wall-s", "300"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = router.stdout.readline()  # the readiness line: blocks until it listens (or it died)
    assert line.startswith(f"router ready on tcp/127.0.0.1:{port}"), (line, router.stderr.read())
    return router


def test_run_joins_an_existing_router_with_connect(tmp_path):
    from testbed.bus.zenoh_conf import free_port

    port = free_port()
    router = _start_router(port)
    try:
        ref = inprocess_run(load_scenario("lossy-v2x", ["duration_s=20"]), tmp_path / "inprocess")
        out = tmp_path / "connected"
        p = subprocess.run([sys.executable, "-m", "testbed", "run", "lossy-v2x", "--mode", "lockstep",
                            "--duration-s", "20", "--connect", f"tcp/127.0.0.1:{port}", "--rerun", "none",
                            "--out", str(out)], capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
        assert p.returncode == 0, p.stderr
        same_run(ref, out)
        assert router.poll() is None  # the router is not the run's: it is still up
    finally:
        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=30) == 0  # a clean stop
        router.stdout.close()
        router.stderr.close()


def _default_signals() -> None:
    """The run gets SIGINT/SIGTERM's default dispositions: a test started in the background of a
    non-interactive shell inherits SIGINT ignored (POSIX), which the run rightly keeps."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_the_whole_run_cleanly(tmp_path, sig):
    from testbed.bus.zenoh_conf import free_port

    port = free_port()
    router = _start_router(port)
    out = tmp_path / "stopped"
    ticking = threading.Event()
    z = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
    sub = z.declare_subscriber("v2x/*/step/cav4", lambda sample: ticking.set())  # readiness: lockstep steps flow
    run = subprocess.Popen([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "lockstep",
                            "--connect", f"tcp/127.0.0.1:{port}", "--rerun", "none", "--out", str(out)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           preexec_fn=_default_signals)
    try:
        assert ticking.wait(timeout=60), "the run never started"
        run.send_signal(sig)
        stdout, stderr = run.communicate(timeout=60)
    finally:
        sub.undeclare()
        z.close()
        if run.poll() is None:
            run.kill()
            run.communicate()
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=30)
        router.stdout.close()
        router.stderr.close()
    assert run.returncode == 0, stderr
    assert "stopped by a signal" in stderr
    assert not (out / "metrics.json").exists()  # it did not finish: no metrics pretend it did
    codes = json.loads((out / "procs" / "launcher.json").read_text())["exit_codes"]
    assert set(codes) == {"coordinator", "channel", "recorder", *IDS}
    assert set(codes.values()) == {0}, codes  # each child stopped cleanly on SIGTERM
    assert procs_with(str(out)) == []


@pytest.mark.faults  # a killed process (pytest -m faults; .ci/run runs them)
def test_realtime_killed_vehicle_goes_on_as_a_ghost(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=15"])
    out = tmp_path / "realtime-killed"
    m, killed, lost = run_and_kill(s, out, victim="cav2", k_kill=50, flag="--id cav2", mode="realtime")
    assert [e["subject"] for e in lost] == ["cav2"]
    assert 0.0 <= lost[0]["wall_unix_s"] - killed["wall"] < 0.1
    assert m["mode"] == "realtime" and m["platoon"]["collisions"] == 0
    got = rows(out)
    assert len(got) == 151 * 5
    t_kill = killed["k"] * s.step_s
    cav3_after = sources_after(got, "cav3", t_kill + 1.0)
    # on its sensor, but for a step whose reading came too late (timing.sensor_missed, all vehicles):
    # eq. 1 then has no sensed gap and takes cav1's beacon (v2x) or nothing (free). Under load that
    # happened (a test run once saw cav3 on V2X after the kill); cav2's stale beacons (0.5 s timeout)
    # would put every step on V2X
    not_sensor = len(cav3_after) - cav3_after.count("sensor")
    assert cav3_after and set(cav3_after) <= {"sensor", "v2x", "free"}
    assert not_sensor <= m["timing"]["sensor_missed"] and cav3_after.count("sensor") >= 0.5 * len(cav3_after), \
        (not_sensor, m["timing"]["sensor_missed"])
    assert float([r for r in got if r["vehicle"] == "cav2"][-1]["speed_mps"]) > 10.0  # the ghost drove on
    assert procs_with(killed["run"]) == []


@pytest.mark.faults  # a killed process (pytest -m faults; .ci/run runs them)
def test_realtime_killed_channel_leaves_every_cav_on_its_sensor(tmp_path):
    s = load_scenario("paper-platoon", ["duration_s=15"])
    out = tmp_path / "realtime-killed-channel"
    m, killed, lost = run_and_kill(s, out, victim="cav1", k_kill=50, flag="testbed channel", mode="realtime")
    assert [e["subject"] for e in lost] == ["channel"]
    assert 0.0 <= lost[0]["wall_unix_s"] - killed["wall"] < 0.1
    assert m["platoon"]["collisions"] == 0
    got = rows(out)
    assert len(got) == 151 * 5
    t_kill = killed["k"] * s.step_s
    for cav in IDS[1:]:
        after = sources_after(got, cav, t_kill + 1.0)
        # on its sensor (a reading that came too late for its step leaves one step 'free')
        assert after.count("sensor") >= 0.95 * len(after) and set(after) <= {"sensor", "free"}, cav
    assert procs_with(killed["run"]) == []


@pytest.mark.faults  # a double fault (pytest -m faults; .ci/run runs them)
@pytest.mark.parametrize("mode, order", [("lockstep", "channel-first"), ("lockstep", "vehicle-first"),
                                         ("realtime", "channel-first")])
def test_double_fault_the_coordinator_steps_the_lost_vehicle_once_the_channel_is_gone(tmp_path, mode, order):
    duration_s, k1, k2 = (60, 200, 300) if mode == "lockstep" else (15, 40, 70)
    s = load_scenario("paper-platoon", [f"duration_s={duration_s}"])
    out = tmp_path / f"double-{mode}-{order}"
    channel, vehicle = ("cav1", "testbed channel"), ("cav2", "--id cav2")
    first, second = (channel, vehicle) if order == "channel-first" else (vehicle, channel)
    m, killed, lost = run_and_kill(s, out, victim=first[0], k_kill=k1, flag=first[1], mode=mode,
                                   then=((second[0], k2, second[1]),))
    assert [k["flag"] for k in killed["kills"]] == [first[1], second[1]]
    want = ["channel", "cav2"] if order == "channel-first" else ["cav2", "channel"]
    assert [e["subject"] for e in lost] == want
    for e, k in zip(lost, killed["kills"]):
        assert 0.0 <= e["wall_unix_s"] - k["wall"] < 0.1  # each reported within 100 ms
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 0
    got = rows(out)
    n1 = round(duration_s / s.step_s) + 1
    assert len(got) == n1 * 5  # the run went on to the end, cav2 as a ghost
    cav2 = [r for r in got if r["vehicle"] == "cav2"]
    assert float(cav2[-1]["speed_mps"]) > 10.0  # the ghost kept driving
    t_both = max(k["k"] for k in killed["kills"]) * s.step_s
    for cav in ("cav2", "cav3", "cav4"):  # no V2X any more: the ghost and the others on their sensors
        after = sources_after(got, cav, t_both + 1.0)
        assert after and after.count("sensor") >= 0.95 * len(after) and set(after) <= {"sensor", "free"}, cav
    info = info_of(out)
    by_coordinator = info["ghosts_by_coordinator"]
    assert list(by_coordinator) == ["cav2"]
    k_vehicle = killed["kills"][want.index("cav2")]["k"]
    k_channel = killed["kills"][want.index("channel")]["k"]
    # the coordinator takes cav2 over from its newest state: after the vehicle's (channel first) or
    # after the channel's ghost's (vehicle first); a fault fires at the first truth of its step, when
    # the victim may still be a step behind
    assert max(k_vehicle, k_channel) - 1 <= by_coordinator["cav2"] <= max(k_vehicle, k_channel) + 3
    if order == "vehicle-first":
        assert info["ghosts"]["cav2"] <= k_vehicle + 2  # the channel's ghost came first
    assert procs_with(killed["run"]) == []
