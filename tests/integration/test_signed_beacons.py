"""Signed beacons on a real run (issue #17 item 2): forgeries that reach the processes are dropped.

The router is ``insecure=True`` (no authentication, no ACL), so an outside Zenoh session on
127.0.0.1 reaches every key. Before tick 0 it publishes on ``tx/cav1``, for every step, a forged
cav1 beacon (a stopped car just ahead of cav2, the project's own encoder) unsigned, and the same
signed with a key of another CA under cav1's name: each an early copy with the real (sender,
sequence), which used to take the real beacon's place in the channel. During the run it replays
every real cav1 beacon it sees. The channel drops each and counts it by reason; no forged beacon
reaches a vehicle; the trajectories equal the in-process run's. The control: with
``security: {signing: off}`` the same early copies win again.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import orjson
import pytest
import zenoh
from test_bus_security import RUN_TIMEOUT_S, inprocess_run, same_run, scenario

from testbed.bus import keys, pki
from testbed.bus.credentials import SECRETS_DIR
from testbed.bus.messages import encode_beacon, split_step
from testbed.bus.zenoh_conf import client_config
from testbed.config.scenario import load_scenario
from testbed.engines.lockstep import run_multiprocess
from vehicles.perception import Beacon

BLOCK = zenoh.CongestionControl.BLOCK  # an outsider's puts all reach the router (DROP, put's default, may not)

REASONS = ("unsigned", "bad_signature", "unknown_signer", "expired", "replayed")


def fake(k: int) -> Beacon:
    return Beacon(sender="cav1", seq=k, gen_time_s=0.1 * k, position_m=-20.0, speed_mps=0.0, accel_mps2=-6.0,
                  length_m=5.0)


class Forger:
    """An outside session: early forged copies before tick 0, then a replay of each real cav1 beacon."""

    def __init__(self, n_steps: int) -> None:
        self.n_steps = n_steps
        self.other = pki.Signer.from_document(pki.signing_document(pki.run_pki("x", ["cav1"]), "cav1"), "cav1")
        self.z: zenoh.Session | None = None
        self.sent = {"unsigned": 0, "bad_signature": 0, "replayed": 0}
        self.lock = threading.Lock()

    def on_ready(self, run_id: str, endpoint: str) -> None:
        self.z = z = zenoh.open(client_config(endpoint, connect_timeout_ms=5000))
        tx = keys.tx(run_id, "cav1")
        for k in range(self.n_steps + 1):
            z.put(tx, encode_beacon(fake(k)), congestion_control=BLOCK)
            z.put(tx, encode_beacon(fake(k), self.other.sign(fake(k))), congestion_control=BLOCK)
        self.sent["unsigned"] += self.n_steps + 1
        self.sent["bad_signature"] += self.n_steps + 1

        seen: set[bytes] = set()

        def replay(sample: zenoh.Sample) -> None:
            # a lockstep vehicle's beacons travel in its step message (messages.split_step): each
            # signed one is sent again, unchanged, on its tx key
            parts = split_step(sample.payload.to_bytes(), "cav1") or ()
            for raw in [orjson.dumps(obj) for kind, obj in parts if kind == "tx"]:
                with self.lock:  # a real one, once
                    if b'"sig"' not in raw or raw in seen:
                        continue
                    seen.add(raw)
                    self.sent["replayed"] += 1
                z.put(tx, raw, congestion_control=BLOCK)

        self.sub = z.declare_subscriber(keys.step(run_id, "cav1"), replay)

    def close(self) -> None:
        if self.z is not None:
            self.sub.undeclare()
            self.z.close()


def test_forged_and_replayed_beacons_are_dropped_by_reason_and_change_nothing(tmp_path):
    ref = inprocess_run(tmp_path / "inprocess")
    s = scenario()
    out = tmp_path / "signed"
    forger = Forger(s.n_steps)
    try:
        m = run_multiprocess(s, out, insecure=True, on_ready=forger.on_ready, max_wall_s=RUN_TIMEOUT_S)
    finally:
        forger.close()
    same_run(ref, out)  # the forged early copies did not evict a single real beacon
    procs = m["processes"]
    assert m["processes"]["router"]["security"]["bus"] == "open"
    ch = procs["channel"]["signing"]
    n = s.n_steps + 1
    assert (ch["unsigned"], ch["bad_signature"]) == (n, n), ch
    assert 1 <= ch["replayed"] <= forger.sent["replayed"] and forger.sent["replayed"] >= n - 5, (ch, forger.sent)
    assert ch["unknown_signer"] == ch["expired"] == 0
    connected = [v.id for v in s.vehicles]
    assert ch["verified"] == len(connected) * n + ch["replayed"]
    for vid in connected:  # every vehicle signed each of its beacons; nothing forged reached one
        got = procs[vid]["signing"]
        assert got["signed"] == n and all(got[r] == 0 for r in REASONS), (vid, got)
        assert got["verified"] > 0
    dropped = json.loads((out / "procs" / "coordinator.json").read_text())["dropped"]["channel"]
    assert dropped["tx_unsigned"] == n and dropped["tx_bad_signature"] == n
    # only its own key in a vehicle's file; the run's certificates for everyone
    folder = out / SECRETS_DIR
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        [f"signing-{v}.json" for v in [*connected, "channel"]])
    for vid in connected:
        doc = pki.read_signing(folder / f"signing-{vid}.json")
        assert doc["user"] == vid and sorted(doc["certs"]) == sorted(connected) and "key_pem" in doc
    assert "key_pem" not in pki.read_signing(folder / "signing-channel.json")


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_signing_off_runs_and_the_early_copies_then_win(tmp_path):
    ref = inprocess_run(tmp_path / "inprocess")
    s = load_scenario("paper-platoon", ["duration_s=20", "security.signing=off"])
    clean = tmp_path / "off"
    m = run_multiprocess(s, clean, insecure=True, max_wall_s=RUN_TIMEOUT_S)
    same_run(ref, clean)
    assert not (clean / SECRETS_DIR).exists()  # insecure and unsigned: no secrets at all
    assert all("signing" not in p for p in m["processes"].values())
    forger = Forger(s.n_steps)
    forged = tmp_path / "forged"
    try:
        run_multiprocess(s, forged, insecure=True, on_ready=forger.on_ready, max_wall_s=RUN_TIMEOUT_S)
    finally:
        forger.close()
    assert (ref / "trajectories.csv").read_bytes() != (forged / "trajectories.csv").read_bytes()


@pytest.mark.parametrize("verify", [pytest.param("on_demand", marks=pytest.mark.long), "all"])  # (long: pytest -m long)
def test_realtime_vehicle_drops_forged_deliveries_by_reason(tmp_path, verify):
    """Real time, router ``insecure``: after the coordinator's start an outside session hands cav2
    forged deliveries on ``rx/cav2`` for the first half of the run (the channel's own message
    type), each step: a stopped cav1 just ahead, unsigned and signed with another CA's key, and a
    replay of every real delivery it sees. cav2 drops each beacon and counts it by reason: with
    ``security.verify: all`` every one; on demand (the default) every forgery (cav1's: the
    predecessor, which it reads) and every replay of cav1's beacons (of the senders it does not
    read, only those of their first beacons: testbed/procs/ondemand.py)."""
    from testbed.bus.messages import Delivery, decode_delivery, decode_start, encode_delivery

    s = load_scenario("paper-platoon", ["duration_s=12", f"security.verify={verify}"])
    other = pki.Signer.from_document(pki.signing_document(pki.run_pki("x", ["cav1"]), "cav1"), "cav1")
    sent = {"unsigned": 0, "bad_signature": 0, "replayed": 0, "replayed_cav1": 0}
    state: dict = {"t0": None, "stop": threading.Event(), "seen": set()}
    lock = threading.Lock()
    names = {v.id for v in s.vehicles}

    def on_ready(run_id: str, endpoint: str) -> None:
        z = state["z"] = zenoh.open(client_config(endpoint, connect_timeout_ms=5000))
        rx = keys.rx(run_id, "cav2")

        def on_start(sample: zenoh.Sample) -> None:
            m = decode_start(sample.payload.to_bytes())
            if m is not None and state["t0"] is None:
                state["t0"] = m[0]

        def on_rx(sample: zenoh.Sample) -> None:  # replay each real delivery (all signed) once, right away
            raw = sample.payload.to_bytes()
            d = decode_delivery(raw, names)
            with lock:
                if d is None or not d.auth or any(a is None for a in d.auth) or raw in state["seen"] \
                        or state["stop"].is_set() or state["t0"] is None:
                    return
                if time.time() - state["t0"] > s.duration_s / 2:
                    return
                state["seen"].add(raw)
                sent["replayed"] += len(d.beacons)
                sent["replayed_cav1"] += sum(b.sender == "cav1" for b in d.beacons)
            z.put(rx, raw, congestion_control=BLOCK)

        def forge() -> None:
            while not state["stop"].is_set():
                t0 = state["t0"]
                now = None if t0 is None else time.time() - t0
                if now is not None and now >= 0.0:  # from step 0's slot (a beacon before it is from the future)
                    if now > s.duration_s / 2:
                        return
                    k = max(0, int(now / s.step_s))
                    b = dataclasses.replace(fake(k), seq=10**6 + k)  # a sequence number cav1 never used
                    d = Delivery("cav2", (b, b), (0.0, 0.0), (b.gen_time_s + 0.05,) * 2, "receiver",
                                 (None, other.sign(b)))
                    z.put(rx, encode_delivery(d), congestion_control=BLOCK)
                    with lock:
                        sent["unsigned"] += 1
                        sent["bad_signature"] += 1
                state["stop"].wait(s.step_s)

        state["subs"] = [z.declare_subscriber(keys.start(run_id), on_start), z.declare_subscriber(rx, on_rx)]
        th = state["thread"] = threading.Thread(target=forge, daemon=True)
        th.start()

    out = tmp_path / "realtime"
    try:
        m = run_multiprocess(s, out, mode="realtime", insecure=True, on_ready=on_ready, max_wall_s=RUN_TIMEOUT_S)
    finally:
        state["stop"].set()
        if "thread" in state:
            state["thread"].join(timeout=10)
        for sub in state.get("subs", []):
            sub.undeclare()
        if "z" in state:
            state["z"].close()
    got = m["processes"]["cav2"]["signing"]
    assert sent["unsigned"] >= 10 and sent["replayed"] >= 10, sent
    assert got["unsigned"] == sent["unsigned"] and got["bad_signature"] == sent["bad_signature"], json.dumps([got, sent])
    if verify == "all":
        assert got["replayed"] == sent["replayed"] and got["skipped"] == 0, (got, sent)
    else:
        assert sent["replayed_cav1"] <= got["replayed"] < sent["replayed"] and got["skipped"] > 0, (got, sent)
    assert got["unknown_signer"] == got["expired"] == 0 and got["verified"] > 0, got
    assert m["platoon"]["collisions"] == 0
    for vid in names - {"cav2"}:  # nobody else was sent a forgery
        assert all(m["processes"][vid]["signing"][r] == 0 for r in REASONS), vid
