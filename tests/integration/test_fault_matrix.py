"""The fault-injection matrix (issue #19): each process kind x {SIGKILL, SIGSTOP for 2 s}, declared
in the scenario (``faults:``), through ``testbed run`` as a user runs it (lockstep, real processes on
127.0.0.1). Every cell: exit 0 (the fault is part of the experiment), the fault and every process's
exit in metrics.json, a kill reported lost within 1 s and a pause not at all, no collision (a
fallback exists for each: a ghost, the sensor), and a
run.mcap the standard MCAP reader opens (after a killed recorder: rewritten by ``testbed recover``,
which ``testbed run`` calls). Malformed input per process kind is in test_multiprocess.py
(``test_malformed_payloads_are_dropped_and_counted``) and test_faults.py (control payloads).

The coordinator's row (it cannot be a declared fault: it drives the run) is fired from the test
through the launcher's ``on_ready`` hook: its SIGKILL is in test_recover.py; here a SIGSTOP of 2 s
(the run completes, exit 0, nothing lost) and malformed input on each key it takes in (``state/*``,
``channel/stats``, liveliness ``alive/*``): counted in procs/coordinator.json and dropped, exit 0,
every step recorded.

The router's row (a local run's router is a child of the launcher; it cannot be a declared fault) is
fired the same way: a SIGKILL fails the run within 1 s naming the router, every child reaped and the
recording made readable; a SIGSTOP of 2 s changes nothing (trajectories equal the in-process run's);
garbage bytes on its port and a wrong-password session are refused, counted, and the run goes on.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import orjson
import pytest
import zenoh
from mcap.reader import make_reader
from proctools import StateSubscription, procs_with

from testbed.bus import keys
from testbed.bus.zenoh_conf import client_config
from testbed.config.scenario import load_scenario
from testbed.engines.lockstep import run_multiprocess

BLOCK = zenoh.CongestionControl.BLOCK  # an outsider's puts all reach the router (DROP, put's default, may not)

pytestmark = pytest.mark.faults  # run by .ci/run (pytest -m faults), not in the default suite

DURATION_S, AT_S = 12, 4.0


@pytest.mark.parametrize("process", ["cav2", "channel", "recorder"])
@pytest.mark.parametrize("action", ["kill", "pause"])
def test_a_declared_fault_runs_to_the_end(tmp_path, process, action):
    fault = f"{{process: {process}, action: {action}, at_s: {AT_S}" + (", pause_s: 2.0}" if action == "pause" else "}")
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", "paper-platoon", "--mode", "lockstep", "--rerun",
                        "none", "--duration-s", str(DURATION_S), "--set", f"faults=[{fault}]", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert [(f["process"], f["action"]) for f in m["faults"]] == [(process, action)]
    assert AT_S <= m["faults"][0]["fired_at_s"] < AT_S + 1.0
    o = m["processes"][process]
    assert o["ok"] and o["exit_code"] == (-signal.SIGKILL if action == "kill" else 0), o
    assert all(x["ok"] and x["exit_code"] == 0 for name, x in m["processes"].items() if name != process)
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 0
    with (out / "run.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    truths = {summary.channels[c].topic: count for c, count in summary.statistics.channel_message_counts.items()}
    n = DURATION_S * 10 + 1
    if process == "recorder" and action == "kill":
        # up to the kill, less the chunk in progress (at most FLUSH_EVERY_S = 1 s of wall clock, which a
        # fast lockstep run may fill with all of its first seconds): fewer than the run's, maybe none
        assert truths.get("/truth/cav1", 0) < n and (out / "run.truncated.mcap").is_file()
    else:
        assert truths["/truth/cav1"] == n
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    lost = [e for e in events if e["kind"] == "process_lost"]
    if action == "kill":  # every process kind's loss is reported within 1 s (liveliness)
        assert [e["subject"] for e in lost] == [process], lost
        assert 0.0 <= lost[0]["wall_unix_s"] - m["faults"][0]["wall_unix_s"] < 1.0, lost
    else:  # a 2 s pause is not a loss (Zenoh's lease is longer)
        assert lost == [], lost
    if process == "cav2" and action == "kill":  # its ghost drove on
        # lost at the tick the coordinator waited for: the one before the truth that fired the fault, or later
        assert [e["subject"] for e in lost] == ["cav2"] and AT_S - 0.1 - 1e-9 <= lost[0]["t_s"] < AT_S + 1.0, lost


# --- the coordinator's row -------------------------------------------------------------------------
# The coordinator drives the run, so a fault on it cannot be declared (``faults:`` refuses it); these
# cells fire it from the test, through the launcher's ``on_ready`` hook, as test_recover.py kills it.

IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]
PAUSE_S = 2.0


def _coordinator_pid(run_id: str) -> int:
    return next(p for p in procs_with(run_id) if b"testbed\0coordinator\0" in Path(f"/proc/{p}/cmdline").read_bytes())


def _at_state(k_at: int, act, sessions: list, t: dict, *, then: tuple = (), before=None, credentials=None):
    """An on_ready hook: ``act(run_id, session)`` once, from the callback of cav4's state of ``k_at``;
    ``then``: more ``(k, act)``, each once, at cav4's state of k (after the one before); ``before``:
    ``before(run_id, endpoint)`` first (before tick 0); ``credentials()``: (user, password) of the
    watching session on a secure bus."""
    steps = [(k_at, act), *then]

    def on_ready(run_id: str, endpoint: str) -> None:
        t["endpoint"] = endpoint
        if before is not None:
            before(run_id, endpoint)
        user, password = (None, None) if credentials is None else credentials()
        z = zenoh.open(client_config(endpoint, user=user, password=password))
        sessions.append(z)
        t["run"] = run_id

        def on_state(m) -> None:
            t["last"] = (m.k, time.time())
            if not steps or m.k < steps[0][0]:
                return
            k, do = steps.pop(0)
            if "fired" not in t:
                t["fired"], t["fired_unix_s"], t["k"] = time.monotonic(), time.time(), m.k
            t.setdefault("done", []).append(m.k)
            do(run_id, z)

        t["sub"] = StateSubscription(z, run_id, on_state, IDS, "cav4")

    return on_ready


def _pause_for(pause_s: float, pid_of, on_resume, t: dict):
    """An ``_at_state`` action: SIGSTOP the process ``pid_of(run_id)`` names and SIGCONT it
    ``pause_s`` later, just after ``on_resume()``; the timer is ``t["timer"]`` (join it)."""
    def resume(pid: int) -> None:
        on_resume()
        os.kill(pid, signal.SIGCONT)

    def pause(run_id: str, _z) -> None:
        pid = pid_of(run_id)
        os.kill(pid, signal.SIGSTOP)
        timer = threading.Timer(pause_s, resume, (pid,))
        timer.daemon = True
        timer.start()
        t["timer"] = timer

    return pause


def _run(s, out: Path, on_ready, sessions: list, t: dict, *, insecure: bool = True) -> dict:
    t0 = time.monotonic()
    try:
        return run_multiprocess(s, out, on_ready=on_ready, max_wall_s=180, insecure=insecure)
    finally:
        t["wall_s"] = time.monotonic() - t0
        t.get("sub") and t["sub"].undeclare()
        for z in sessions:
            z.close()


def _assert_complete(out: Path, m: dict, n: int) -> None:
    """Exit 0 of every process, nothing lost, no collision, and a run.mcap the standard reader opens
    with every step of every vehicle."""
    assert all(o["ok"] and o["exit_code"] == 0 for o in m["processes"].values()), m["processes"]
    assert m["platoon"]["collisions"] == 0 and m["platoon"]["min_gap_m"] > 0
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert [e for e in events if e["kind"] == "process_lost"] == []
    with (out / "run.mcap").open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        truths = sum(1 for _s, c, _m in reader.iter_messages(topics=["/truth/cav4"]))
    assert truths == n


def test_a_coordinator_paused_for_2_s_holds_nothing_up_and_the_run_completes(tmp_path):
    s = load_scenario("paper-platoon", [f"duration_s={DURATION_S}"])
    out, sessions, t = tmp_path / "run", [], {}

    def on_resume() -> None:
        t["at_resume"] = t["last"]  # the newest state of cav4 when the coordinator goes on

    pause = _pause_for(PAUSE_S, _coordinator_pid, on_resume, t)
    m = _run(s, out, _at_state(int(AT_S * 10), pause, sessions, t), sessions, t)
    t["timer"].join()
    _assert_complete(out, m, DURATION_S * 10 + 1)
    info = json.loads((out / "procs" / "coordinator.json").read_text())
    assert info["lost"] == {} and info["final_stats"] is True
    # lockstep's barrier is the channel's: the ticks went on while the coordinator was stopped
    assert t["at_resume"][0] > t["k"], (t["k"], t["at_resume"])
    assert m["timing"]["loop_s"] >= PAUSE_S - 0.5  # and the coordinator took them in once it went on
    print(f"coordinator paused {PAUSE_S} s at tick {t['k']}: cav4 at tick {t['at_resume'][0]} on the resume, "
          f"its last state {t['last'][1] - t['fired_unix_s']:.2f} s after the pause began; run wall "
          f"{t['wall_s']:.2f} s, loop {m['timing']['loop_s']:.2f} s")


def _stats(**fields) -> bytes:
    return orjson.dumps({"v": 1, "type": "stats", **fields})


# what a foreign session puts on each key the coordinator subscribes to (state/*, channel/stats)
BAD_STATES = [("cav2", b"\xff\xfe not json"), ("cav2", b'{"v": 1, "type": "state", "vehicle": "cav2"}'),
              ("cav2", b'{"v": 2, "type": "state"}'), ("ghost9", b'{"v": 1, "type": "state", "vehicle": "ghost9"}'),
              ("cav2", b'{"v": 1, "type": "state", "vehicle": "cav3", "k": 1}')]
BAD_STATS = {
    "undecodable": b"\x00\x01\x02",
    "no_links": _stats(k=1, final=False, dropped={}),
    "no_final": _stats(k=1, links=[], dropped={}),
    "final_not_bool": _stats(k=1, final="yes", links=[], dropped={}),
    "bad_link_items": _stats(k=1, final=False, links=[1, "x", {"sender": "cav1"}], dropped={}),
    "bad_final_links": _stats(k=1, final=True, links=[{"sender": "cav1", "receiver": "cav2", "stats": "x"}],
                              dropped={}),
}


def _step(vehicle: str, parts, **kw) -> bytes:
    return json.dumps({"v": 1, "type": "step", "vehicle": vehicle, "parts": parts, **kw}).encode()


# a lockstep vehicle's step message (state, truth, beacons in one): each one counted once by the
# coordinator, which takes only its state part (``step_malformed`` when it does not split)
BAD_STEPS = [("cav2", b"\x00\x01"), ("cav2", _step("cav3", [])), ("cav2", _step("cav2", "parts")),
             ("cav2", _step("cav2", [{"v": 1, "type": "rx"}])), ("cav2", _step("cav2", [7])),
             ("cav2", _step("cav2", [{"v": 1, "type": "state"}] * 2)),
             ("cav2", _step("cav2", [{"v": 1, "type": "state", "vehicle": "cav3", "k": 1}])),
             ("cav2", _step("cav2", [{"v": 1, "type": "state", "vehicle": "cav2", "k": "1"}])),
             ("cav2", json.dumps({"v": 2, "type": "step", "vehicle": "cav2", "parts": []}).encode())]


@pytest.mark.parametrize("what", ["state", "step", *BAD_STATS])
def test_malformed_input_to_the_coordinator_is_counted_and_dropped(tmp_path, what):
    s = load_scenario("paper-platoon", [f"duration_s={DURATION_S}"])
    out, sessions, t = tmp_path / "run", [], {}
    if what == "state":
        batch = [(keys.state, who, payload) for who, payload in BAD_STATES]
    elif what == "step":
        batch = [(keys.step, who, payload) for who, payload in BAD_STEPS]
    else:
        batch = [(lambda run, _who: keys.stats(run), "", BAD_STATS[what])]

    def inject(run_id: str, z) -> None:
        for key, who, payload in batch:
            z.put(key(run_id, who), payload, congestion_control=BLOCK)

    m = _run(s, out, _at_state(int(AT_S * 10), inject, sessions, t), sessions, t)
    _assert_complete(out, m, DURATION_S * 10 + 1)
    dropped = json.loads((out / "procs" / "coordinator.json").read_text())["dropped"]["coordinator"]
    assert sum(dropped.values()) == len(batch), dropped
    links = m["channel"]["links"]  # the channel's real final stats, not a forged one
    assert links and all(x["sent"] == DURATION_S * 10 + 1 for x in links.values()), links


@pytest.mark.parametrize("name", ["cav2", "channel", "nobody"])
def test_a_foreign_liveliness_token_that_comes_and_goes_is_no_loss(tmp_path, name):
    """A foreign session declares ``alive/<name>`` (a vehicle's, the channel's, or nobody's) during the
    run and undeclares it a tick later: the real process's own token is still there, so nothing is lost."""
    s = load_scenario("paper-platoon", [f"duration_s={DURATION_S}"])
    out, sessions, t = tmp_path / "run", [], {}

    def forge(run_id: str, z) -> None:
        t["token"] = z.liveliness().declare_token(keys.alive(run_id, name))

    def unforge(_run_id: str, _z) -> None:
        t["token"].undeclare()

    k = int(AT_S * 10)
    m = _run(s, out, _at_state(k, forge, sessions, t, then=((k + 20, unforge),)), sessions, t)
    assert len(t["done"]) == 2  # declared and undeclared while the run went on
    _assert_complete(out, m, DURATION_S * 10 + 1)


# --- the router's row -------------------------------------------------------------------------------
# A local run's Zenoh router is a child of the launcher (``python -m testbed router --run-id RUN``); a
# fault on it cannot be declared either (every session of the run goes through it). These cells fire
# it from the test as the coordinator's row does; its pid from the process list (its command line has
# ``testbed router`` and the run id).


def _router_pid(run_id: str) -> int:
    return next(p for p in procs_with(run_id) if b"testbed\0router\0" in Path(f"/proc/{p}/cmdline").read_bytes())


def test_a_killed_router_fails_the_run_fast_and_keeps_what_was_recorded(tmp_path):
    from testbed.api import salvage
    from testbed.engines.lockstep import LockstepError

    s = load_scenario("paper-platoon", [f"duration_s={DURATION_S}"])
    out, sessions, t = tmp_path / "run", [], {}

    def kill(run_id: str, _z) -> None:
        t["pid"] = _router_pid(run_id)
        t["kill_unix_s"] = time.time()
        os.kill(t["pid"], signal.SIGKILL)

    with pytest.raises(LockstepError, match=r"router: killed by signal 9") as err:
        _run(s, out, _at_state(int(AT_S * 10), kill, sessions, t), sessions, t)
    t["reaped_unix_s"] = time.time()
    launcher = json.loads((out / "procs" / "launcher.json").read_text())
    seen_s = launcher["failure"]["wall_unix_s"] - t["kill_unix_s"]
    print(f"router killed at tick {t['k']}: failed {seen_s:.3f} s after the kill, every child "
          f"reaped {t['reaped_unix_s'] - t['kill_unix_s']:.2f} s after it; run wall {t['wall_s']:.2f} s; "
          f"exit codes {launcher['exit_codes']}\n{err.value}")
    assert 0.0 <= seen_s < 1.0, seen_s
    assert t["wall_s"] < 30.0, t["wall_s"]  # fails fast: no readiness or step timeout
    assert launcher["exit_codes"]["router"] == -signal.SIGKILL
    assert all(code is not None for code in launcher["exit_codes"].values()), launcher["exit_codes"]
    assert procs_with(t["run"]) == []  # every child stopped and reaped
    salvage(out)  # what `testbed run` does after a failed run
    with (out / "run.mcap").open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None
        truths = sum(1 for _s, _c, _m in reader.iter_messages(topics=["/truth/cav4"]))
    assert truths >= 1, truths
    m = json.loads((out / "metrics.json").read_text())
    print(f"recorded {truths} truths of cav4 (killed at its state {t['k']}); metrics.json "
          f"{'rebuilt from run.mcap' if 'recovered_from' in m else 'the coordinator s, marked incomplete'}")
    assert m["complete"] is False, m
    if "recovered_from" in m:  # the coordinator was stopped first: rebuilt from run.mcap up to the loss
        assert 1 <= m["steps_recorded"] <= t["k"] + 5 and m["n_steps"] == DURATION_S * 10 + 1, m
    else:  # the coordinator saw every token go at the kill and finished alone, every vehicle a ghost:
        # the launcher marks its metrics.json as not the run's
        assert m["incomplete"].startswith("router: killed by signal 9"), m
        assert not m["processes"]["router"]["ok"] and m["processes"]["router"]["exit_code"] == -signal.SIGKILL


def test_a_router_paused_for_2_s_pauses_the_run_and_changes_nothing(tmp_path):
    """SIGSTOP of the router for 2 s, then SIGCONT: shorter than Zenoh's lease (10 s), so every session
    survives; lockstep just waits. Exit 0, nothing lost, every step recorded, the trajectories and
    metrics those of an undisturbed (in-process) run."""
    from testbed.common.metrics import compute_metrics
    from testbed.common.rundir import write_run
    from testbed.engines.inprocess import run_inprocess

    s = load_scenario("paper-platoon", [f"duration_s={DURATION_S}"])
    ref_result = run_inprocess(s)
    ref = write_run(ref_result, compute_metrics(ref_result), tmp_path / "inprocess")
    out, sessions, t = tmp_path / "run", [], {}

    def on_resume() -> None:
        t["resumed_unix_s"] = time.time()

    pause = _pause_for(PAUSE_S, _router_pid, on_resume, t)
    m = _run(s, out, _at_state(int(AT_S * 10), pause, sessions, t), sessions, t)
    t["timer"].join()
    _assert_complete(out, m, DURATION_S * 10 + 1)
    assert m["processes"]["router"]["ok"] and m["processes"]["router"]["exit_code"] == 0
    assert (ref / "trajectories.csv").read_bytes() == (out / "trajectories.csv").read_bytes()
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (ref, out))
    for x in (ma, mb):
        for key in ("mode", "timing", "processes", "faults"):
            x.pop(key, None)
    assert ma == mb
    # the run waited for the router: cav4's last state came after the resume
    assert t["last"][1] > t["resumed_unix_s"], (t["last"], t["resumed_unix_s"])
    assert m["timing"]["loop_s"] >= PAUSE_S - 0.5, m["timing"]
    print(f"router paused {PAUSE_S} s at tick {t['k']}: cav4's last state {t['last'][1] - t['resumed_unix_s']:.2f} s "
          f"after the resume; run wall {t['wall_s']:.2f} s, loop {m['timing']['loop_s']:.2f} s")


GARBAGE = [b"\x00" * 64, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n", os.urandom(4096), b"\xff" * 3]


def _send_garbage(endpoint: str) -> int:
    """Raw TCP clients on the router's port, each sending bytes that are no Zenoh frame; how many."""
    import socket

    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    for payload in GARBAGE:
        with socket.create_connection((host, int(port)), timeout=2.0) as sock:
            sock.sendall(payload)
    return len(GARBAGE)


def test_garbage_and_wrong_credentials_at_the_router_are_refused_and_the_run_goes_on(tmp_path):
    """On the default (authenticated) bus: a Zenoh session with a wrong password (before tick 0) and raw
    TCP clients sending garbage bytes (before tick 0 and at a tick): the router refuses them, counts
    the refused session (metrics.json ``processes.router.security``), does not crash; exit 0, every
    step recorded."""
    from testbed.bus.credentials import SECRETS_DIR, read_credentials

    s = load_scenario("paper-platoon", [f"duration_s={DURATION_S}"])
    out, sessions, t = tmp_path / "run", [], {}

    def before(_run_id: str, endpoint: str) -> None:
        t["garbage"] = _send_garbage(endpoint)
        try:
            zenoh.open(client_config(endpoint, user="cav1", password="not-the-password", connect_timeout_ms=1500))
            t["wrong_credentials"] = "accepted"
        except zenoh.ZError:
            t["wrong_credentials"] = "refused"

    def garbage(_run_id: str, _z) -> None:
        t["garbage"] += _send_garbage(t["endpoint"])

    def recorder_credentials():  # another process's credentials: it may read every key
        return read_credentials(out / SECRETS_DIR / "zenoh-recorder.json")

    m = _run(s, out, _at_state(int(AT_S * 10), garbage, sessions, t, before=before, credentials=recorder_credentials),
             sessions, t, insecure=False)
    assert t["wrong_credentials"] == "refused" and t["garbage"] == 2 * len(GARBAGE)
    _assert_complete(out, m, DURATION_S * 10 + 1)
    router = m["processes"]["router"]
    assert router["ok"] and router["exit_code"] == 0, router
    sec = router["security"]
    assert sec["bus"] == "authenticated" and sec["refused_sessions"] >= 1 and sec["refused_reasons"], sec
    log = (out / "procs" / "router.log").read_text()
    assert "panicked" not in log and "Traceback" not in log
    print(f"router security: {sec}; {t['garbage']} garbage connections; run wall {t['wall_s']:.2f} s")
