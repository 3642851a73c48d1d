"""The bus of a default multi-process run is authenticated and access-controlled (issue #17 item 1).

An outside Zenoh session on 127.0.0.1 (multicast scouting off) forges what the issue found to
work on an open bus: a ``cav1`` beacon (a stopped car just ahead of cav2, the project's own
encoder), a ``cav1`` truth and an ``rx`` bundle for cav2, for every step, from before tick 0 to the
end of the run. Without credentials the router refuses the session; with another process's
credentials (the recorder's, cav3's) it drops every forged message, and counts it. Either way the
trajectories and metrics equal the in-process run's, and ``metrics.json`` says what was refused.
The control: the same forgeries on an ``insecure`` run change the trajectories.
"""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh
from proctools import live_processes, procs_with, wait_for_bus_json

from testbed.bus import keys
from testbed.bus.credentials import ENV_VAR, SECRETS_DIR, read_credentials
from testbed.bus.messages import Rx, Truth, encode_beacon, encode_rx, encode_step, encode_truth
from testbed.bus.zenoh_conf import client_config
from testbed.common.metrics import compute_metrics
from testbed.common.rundir import write_run
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess
from testbed.engines.lockstep import run_multiprocess
from vehicles.perception import NO_READING, Beacon

BLOCK = zenoh.CongestionControl.BLOCK  # an outsider's puts all reach the router (DROP, put's default, may not)

SCENARIO, DURATION_S = "paper-platoon", 20.0
RUN_TIMEOUT_S = 180.0


def scenario():
    return load_scenario(SCENARIO, [f"duration_s={DURATION_S}"])


def inprocess_run(out: Path) -> Path:
    result = run_inprocess(scenario())
    return write_run(result, compute_metrics(result), out)


def same_run(ref: Path, out: Path) -> None:
    assert (ref / "trajectories.csv").read_bytes() == (out / "trajectories.csv").read_bytes()
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (ref, out))
    for m in (ma, mb):
        m.pop("mode"), m.pop("timing"), m.pop("processes", None), m.pop("faults", None)
    assert ma == mb


def forgeries(run_id: str, n_steps: int) -> list[tuple[str, bytes]]:
    """Per step: a forged cav1 beacon and truth (cav1 stopped 3 m ahead of where cav2 starts), the
    two again as a lockstep step message of cav1, and a forged rx bundle handing cav2 that beacon."""
    out = []
    for k in range(n_steps + 1):
        fake = Beacon(sender="cav1", seq=k, gen_time_s=0.1 * k, position_m=-20.0, speed_mps=0.0,
                      accel_mps2=-6.0, length_m=5.0)
        out += [(keys.tx(run_id, "cav1"), encode_beacon(fake)),
                (keys.truth(run_id, "cav1"), encode_truth(Truth("cav1", k, -20.0, 0.0, -6.0))),
                (keys.step(run_id, "cav1"), encode_step("cav1", [encode_truth(Truth("cav1", k, -20.0, 0.0, -6.0)),
                                                                 encode_beacon(fake)])),
                (keys.rx(run_id, "cav2"), encode_rx(Rx("cav2", k, (fake,), NO_READING)))]
    return out


class Attacker:
    """Sessions that put ``forgeries`` from a thread until ``stop()``; ``sent``: puts made."""

    def __init__(self) -> None:
        self.sessions: list[zenoh.Session] = []
        self.sent = 0
        self.refused: list[str] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def join(self, endpoint: str, who: str, user: str | None = None, password: str | None = None):
        try:
            z = zenoh.open(client_config(endpoint, user=user, password=password, connect_timeout_ms=1500))
        except zenoh.ZError:
            self.refused.append(who)
            return None
        self.sessions.append(z)
        return z

    def flood(self, z: zenoh.Session, batch: list[tuple[str, bytes]], *, rounds: int | None = 3,
              pause_s: float = 0.05) -> None:
        """``rounds`` rounds of ``batch`` (None: until ``stop``), ``pause_s`` apart."""
        def one_round() -> None:
            for key, payload in batch:
                z.put(key, payload, congestion_control=BLOCK)
                self.sent += 1

        one_round()  # before tick 0 when called from on_ready (the coordinator waits for the launcher)

        def loop() -> None:
            n = 1
            while not self._stop.is_set() and (rounds is None or n < rounds):
                one_round()
                n += 1
                self._stop.wait(pause_s)

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        self._threads.append(th)

    def wait(self, timeout_s: float = 30.0) -> None:
        for th in self._threads:
            th.join(timeout=timeout_s)
            assert not th.is_alive(), "the attacker did not finish its rounds"

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=30)
        for z in self.sessions:
            z.close()


def security_of(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())["processes"]["router"]["security"]


def test_forged_beacon_truth_and_rx_are_refused_and_counted(tmp_path):
    ref = inprocess_run(tmp_path / "inprocess")
    s = scenario()
    out = tmp_path / "lockstep"
    attacker = Attacker()
    seen: dict = {}

    def on_ready(run_id: str, endpoint: str) -> None:
        batch = forgeries(run_id, s.n_steps)
        assert attacker.join(endpoint, "nobody") is None  # no credentials: the router refuses the session
        assert attacker.join(endpoint, "cav1-wrong-password", "cav1", "not-the-password") is None
        secrets = out / SECRETS_DIR
        for user in ("recorder", "cav3"):  # another process's credentials: a session, but no forged message
            z = attacker.join(endpoint, user, *read_credentials(secrets / f"zenoh-{user}.json"))
            assert z is not None, user
            attacker.flood(z, batch)
        passwords = [read_credentials(p)[1] for p in secrets.glob("zenoh-*.json")]
        seen["cmdlines"] = [cmd for pid, cmd, _ in live_processes() if any(pw in cmd for pw in passwords)]
        seen["passwords"] = passwords

    try:
        m = run_multiprocess(s, out, on_ready=on_ready, max_wall_s=RUN_TIMEOUT_S)
        attacker.wait()  # its rounds ended long before the run (they are counted up to the router's stop)
    finally:
        attacker.stop()
    same_run(ref, out)
    assert attacker.refused == ["nobody", "cav1-wrong-password"]
    sec = m["processes"]["router"]["security"]
    assert sec["bus"] == "authenticated" and sec["access_control"] == "acl"
    assert attacker.sent >= 2 * len(forgeries("x", s.n_steps))
    assert sec["denied_messages"] == attacker.sent, sec  # every forged put dropped, and counted once
    assert sec["refused_sessions"] >= 2 and sec["refused_reasons"], sec
    assert m["processes"]["router"]["ok"] and m["processes"]["router"]["exit_code"] == 0
    # the passwords were on no command line and are in no file of the run but its secrets
    assert seen["cmdlines"] == []
    for path in out.rglob("*"):
        if path.is_file() and SECRETS_DIR not in path.relative_to(out).parts:
            data = path.read_bytes()
            assert not any(pw.encode() in data for pw in seen["passwords"]), path
    assert procs_with(m.get("run_id", json.loads((out / "procs" / "launcher.json").read_text())["run_id"])) == []


def test_credentials_are_private_files_and_an_undisturbed_run_counts_nothing(tmp_path):
    ref = inprocess_run(tmp_path / "inprocess")
    out = tmp_path / "lockstep"
    envs: dict = {}

    def on_ready(run_id: str, endpoint: str) -> None:  # each process got its own file, not a password
        for pid, cmd, env in live_processes(environ=True):
            if run_id in cmd:
                entries = dict(e.split(b"=", 1) for e in env.split(b"\0") if b"=" in e)
                envs[cmd] = entries.get(ENV_VAR.encode(), b"").decode()

    m = run_multiprocess(scenario(), out, on_ready=on_ready, max_wall_s=RUN_TIMEOUT_S)
    same_run(ref, out)
    assert m["processes"]["router"]["security"]["denied_messages"] == 0
    assert m["processes"]["router"]["security"]["refused_sessions"] == 0
    folder = out / SECRETS_DIR
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    files = sorted(p.name for p in folder.iterdir())
    users = ["channel", "coordinator", "recorder", "launcher", *(v.id for v in scenario().vehicles)]
    signing = [f"signing-{u}.json" for u in ["channel", *(v.id for v in scenario().vehicles)]]  # signed beacons
    assert files == sorted(["zenoh-users.txt", "zenoh-acl.json5", *(f"zenoh-{u}.json" for u in users), *signing])
    for p in folder.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    own = {cmd.split(" --id ")[1].split()[0] if " --id " in cmd else cmd.split(" -m testbed ")[1].split()[0]: path
           for cmd, path in envs.items() if " -m testbed " in cmd}
    assert own.pop("router") == ""  # the router holds the users file and the ACL, no client credentials
    assert set(own) == {"channel", "coordinator", "recorder", *(v.id for v in scenario().vehicles)}, envs
    for name, path in own.items():
        assert path == str(folder / f"zenoh-{name}.json") and read_credentials(path)[0] == name
    bus = json.loads((out / "procs" / "bus.json").read_text())
    assert bus["secure"] is True and "password" not in json.dumps(bus)


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_insecure_run_works_says_the_bus_is_open_and_the_forgeries_then_win(tmp_path, capsys):
    ref = inprocess_run(tmp_path / "inprocess")
    s = scenario()
    clean = tmp_path / "insecure"
    m = run_multiprocess(s, clean, insecure=True, max_wall_s=RUN_TIMEOUT_S)
    same_run(ref, clean)
    assert "bus is OPEN" in capsys.readouterr().err
    assert m["processes"]["router"]["security"]["bus"] == "open"
    assert not list((clean / SECRETS_DIR).glob("zenoh-*"))  # no credentials; the beacons' signing keys only
    # the control of the tests above: on an open bus the same forgeries change the run
    attacker = Attacker()

    def on_ready(run_id: str, endpoint: str) -> None:
        z = attacker.join(endpoint, "nobody")
        assert z is not None
        attacker.flood(z, forgeries(run_id, s.n_steps))

    forged = tmp_path / "forged"
    try:
        run_multiprocess(s, forged, insecure=True, on_ready=on_ready, max_wall_s=RUN_TIMEOUT_S)
    finally:
        attacker.stop()
    assert (ref / "trajectories.csv").read_bytes() != (forged / "trajectories.csv").read_bytes()


def test_testbed_run_refuses_a_forged_cav1_beacon_from_outside(tmp_path):
    """The command line: a default ``testbed run`` and an outsider that finds the bus in
    ``procs/bus.json`` and forges cav1 beacons with the recorder's credentials until the run ends."""
    ref = inprocess_run(tmp_path / "inprocess")
    out = tmp_path / "cli"
    p = subprocess.Popen([sys.executable, "-m", "testbed", "run", SCENARIO, "--mode", "lockstep",
                          "--duration-s", f"{DURATION_S:g}", "--rerun", "none", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    attacker = Attacker()
    try:
        bus = wait_for_bus_json(out, p, timeout_s=60)
        assert attacker.join(bus["endpoint"], "nobody") is None
        z = attacker.join(bus["endpoint"], "recorder", *read_credentials(out / SECRETS_DIR / "zenoh-recorder.json"))
        assert z is not None
        beacons = [(key, payload) for key, payload in forgeries(bus["run_id"], scenario().n_steps) if "/tx/" in key]
        attacker.flood(z, beacons, rounds=None, pause_s=0.1)
        stdout, stderr = p.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        attacker.stop()
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, stderr
    same_run(ref, out)
    sec = security_of(out)
    assert sec["denied_messages"] > 0 and sec["refused_sessions"] >= 1, sec
    assert "WARNING: the router refused" in stderr


@pytest.mark.parametrize("text, expect", [
    ("x zenoh::net::routing::interceptor: Msg intercepted!\n" * 3, (3, 0)),
    ("\x1b[2mzenoh_transport::unicast::establishment::accept\x1b[0m\x1b[2m:\x1b[0m UsrPwd extension - Recv OpenSyn. "
     "Invalid password. at /root/x.rs:424.\n", (0, 1)),
    ("zenoh_transport::unicast::establishment::accept: New transport link accepted from a to b\n", (0, 0)),
])
def test_count_denials_reads_the_routers_log(text, expect):
    from testbed.bus.denials import count_denials

    got = count_denials(text)
    assert (got["denied_messages"], got["refused_sessions"]) == expect
