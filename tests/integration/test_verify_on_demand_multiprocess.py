"""Verify on demand across processes (``security.verify``, testbed/procs/ondemand.py): a lockstep
run of paper-platoon with ``on_demand`` (the default) and with ``all`` gives the in-process
trajectories and metrics bit for bit, and forged beacons of cav2's predecessor are dropped and
counted in both.

The channel drops a forged beacon before it keeps it (tests/integration/test_signed_beacons.py), so
to reach a vehicle a forgery has to be in its ``rx`` bundle: cav2 is started by the test
(``external``) as a real ``testbed vehicle`` process whose bundle decoder is wrapped to put, into
every bundle the channel hands it, two forged cav1 beacons of that step (a stopped car 10 m
behind the real cav1, nearer to cav2): one unsigned, one signed with another CA's key under cav1's
name. cav2 reads cav1 every step (its predecessor), so on demand it verifies them and drops them,
as when it verifies everything.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

from proctools import wait_for_bus_json
from test_bus_security import RUN_TIMEOUT_S, inprocess_run, same_run

from testbed.bus.credentials import SECRETS_DIR
from testbed.bus.pki import ENV_VAR as SIGNING_VAR
from testbed.config.scenario import load_scenario
from testbed.engines.lockstep import STEP_TIMEOUT_S, run_multiprocess

REASONS = ("unsigned", "bad_signature", "unknown_signer", "expired", "replayed")

WRAPPED_VEHICLE = r"""
import sys
import testbed.procs.vehicle as vehicle
from testbed.bus import pki
from testbed.bus.messages import Rx
from vehicles.perception import Beacon

other = pki.Signer.from_document(pki.signing_document(pki.run_pki("x", ["cav1"]), "cav1"), "cav1")
decode_rx = vehicle.decode_rx

def forged(payload, senders):
    m = decode_rx(payload, senders)
    if m is None:
        return m
    real = [b for b in m.beacons if b.sender == "cav1"]
    x = real[-1].position_m - 10.0 if real else 0.0
    fake = Beacon("cav1", 10**6 + m.k, 0.1 * m.k, x, 0.0, -6.0, 5.0)
    return Rx(m.receiver, m.k, (fake, fake) + m.beacons, m.reading, (None, other.sign(fake)) + tuple(m.auth))

vehicle.decode_rx = forged
from testbed._entry import main
sys.exit(main())
"""


class WrappedCav2:
    """Starts the wrapped cav2 once the launcher has written the run's bus.json (its endpoint);
    ``close`` raises the wait's failure, if it failed, in the test's thread."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.proc: subprocess.Popen | None = None
        self.error: AssertionError | None = None
        self.thread = threading.Thread(target=self._start, daemon=True)
        self.thread.start()

    def _start(self) -> None:
        try:  # the launcher is run_multiprocess, in this process: no process of its own to watch
            info = wait_for_bus_json(self.out, None, timeout_s=60)
        except AssertionError as exc:
            self.error = exc
            return
        argv = [sys.executable, "-P", "-c", WRAPPED_VEHICLE, "vehicle", "--run-dir", str(self.out),
                "--run-id", info["run_id"], "--connect", info["endpoint"], "--mode", "lockstep",
                "--max-wall-s", f"{RUN_TIMEOUT_S + 30:.0f}", "--step-timeout-s", f"{STEP_TIMEOUT_S:g}",
                "--id", "cav2", "--plan", str(self.out / "procs" / "plan.json")]
        log = (self.out / "procs" / "cav2-wrapped.log").open("w")
        env = {"PATH": "/usr/bin:/bin", SIGNING_VAR: str(self.out / SECRETS_DIR / "signing-cav2.json"),
               "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env)

    def close(self) -> int | None:
        self.thread.join(timeout=70)
        if self.error is not None:
            raise self.error
        if self.proc is None:
            return None
        try:
            return self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def run(tmp_path: Path, verify: str) -> tuple[Path, dict]:
    s = load_scenario("paper-platoon", ["duration_s=20", f"security.verify={verify}"])
    out = tmp_path / verify
    cav2 = WrappedCav2(out)
    try:
        m = run_multiprocess(s, out, insecure=True, external=("cav2",), max_wall_s=RUN_TIMEOUT_S)
    finally:
        rc = cav2.close()
    assert rc == 0, (out / "procs" / "cav2-wrapped.log").read_text()[-3000:]
    return out, m


def test_on_demand_and_all_give_the_same_run_and_drop_the_predecessors_forgeries(tmp_path):
    ref = inprocess_run(tmp_path / "inprocess")
    n = 201  # rx bundles of cav2 (steps 0..200), two forgeries in each
    got = {}
    for verify in ("on_demand", "all"):
        out, m = run(tmp_path, verify)
        same_run(ref, out)  # bit for bit: trajectories.csv and metrics.json
        # every vehicle's counts, from their final states (cav2, external, is not in metrics' processes)
        found = json.loads((out / "procs" / "coordinator.json").read_text())["signing"]
        got[verify] = {vid: found[vid] for vid in ("lead", "cav1", "cav2", "cav3", "cav4")}
        assert m["processes"]["cav3"]["signing"] == got[verify]["cav3"]
        c = got[verify]["cav2"]
        assert (c["unsigned"], c["bad_signature"]) == (n, n), (verify, c)  # every forgery dropped, counted
        assert c["unknown_signer"] == c["expired"] == c["replayed"] == 0, (verify, c)
        for vid in ("lead", "cav1", "cav3", "cav4"):
            assert all(got[verify][vid][r] == 0 for r in REASONS), (verify, vid)
    for vid, on in got["on_demand"].items():
        every = got["all"][vid]
        assert every["skipped"] == 0
        assert on["verified"] + on["skipped"] == every["verified"], vid  # each delivered beacon: one or the other
    # cav2 verifies its predecessor's 200 delivered beacons and a sender's first ones; cav4 is last
    # (everyone is ahead of it) but reads cav3 only; the lead (scripted) reads nothing
    assert got["on_demand"]["cav2"]["verified"] < 0.5 * got["all"]["cav2"]["verified"]
    assert got["on_demand"]["lead"]["verified"] < 0.1 * got["all"]["lead"]["verified"]
    print({vid: (c["verified"], c["skipped"]) for vid, c in got["on_demand"].items()})
