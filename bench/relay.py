"""Benchmark 5, channel relay: messages per second through the channel process, against raw Zenoh.

Both sides run in one benchmark run on the same router (hosted in this process on
``tcp/127.0.0.1:<free port>``, scouting off, as ``testbed run`` hosts it):

* **raw**: a publisher process puts small payloads (a beacon's JSON, ~150 bytes) as fast as it can
  with the testbed's publisher settings (reliable, blocking, express) to a subscriber process that
  counts them: the physical limit of two Python processes on this router;
* **channel**: the real ``testbed channel`` process in real-time mode, started with its usual flags,
  and a coordinator-like ``start`` message from here. A sender process publishes beacons on
  ``tx/lead`` at an offered rate (stepped up in stages), the channel applies the default ideal link
  (fixed 100 ms latency) and publishes each on ``rx/cav1``, where a receiver process checks the
  timing of every delivery: |arrival - (t0 + generation time) - drawn latency| <= 1 ms is on time.
  The figure is the highest rate of on-time deliveries at a stage with >= 99 % on time.

The workers are ``python -m bench.relay worker ...`` (role pub/sub/beacons/deliveries); readiness is a
liveliness token, never a sleep.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

from bench.common import goal

NAME = "relay"
FULL = {"raw_seconds": 5.0, "stage_seconds": 4.0, "rates": (500, 1000, 2000, 3000, 4000, 5000, 6000, 8000)}
QUICK = {"raw_seconds": 2.0, "stage_seconds": 2.0, "rates": (500, 2000, 8000)}
ON_TIME_S = 1e-3
ON_TIME_FRACTION = 0.99
PAYLOAD = json.dumps({"v": 1, "type": "beacon", "sender": "lead", "seq": 123456, "gen_time_s": 12.3,
                      "position_m": 1234.5678, "speed_mps": 15.25, "accel_mps2": 0.5, "length_m": 5.0},
                     separators=(",", ":")).encode()
LEAD_S = 0.5  # the start message schedules t0 this far ahead


# ---------------------------------------------------------------- workers (separate processes)
def _session(ep: str):
    import zenoh

    from testbed.bus.zenoh_conf import client_config

    return zenoh.open(client_config(ep, connect_timeout_ms=10_000))


def _publisher(session, key: str):
    from testbed.procs import publisher

    return publisher(session, key)


def worker_raw_sub(ep: str, tag: str, key: str, seconds: float, out: Path) -> int:
    lock = threading.Lock()
    stamps = {"n": 0, "first": None, "last": None}

    def cb(_sample) -> None:
        now = time.perf_counter()
        with lock:
            stamps["n"] += 1
            if stamps["first"] is None:
                stamps["first"] = now
            stamps["last"] = now

    with _session(ep) as z, z.declare_subscriber(key, cb), z.liveliness().declare_token(f"bench/{tag}/alive/sub"):
        end = time.monotonic() + seconds + 30.0
        while time.monotonic() < end:
            time.sleep(0.05)
            with lock:
                if stamps["last"] is not None and time.perf_counter() - stamps["last"] > 1.0:
                    break
    with lock:
        span = (stamps["last"] - stamps["first"]) if stamps["n"] > 1 else None
        out.write_text(json.dumps({"received": stamps["n"], "span_s": span,
                                   "msgs_per_s": (stamps["n"] - 1) / span if span else None}))
    return 0


def worker_raw_pub(ep: str, tag: str, key: str, seconds: float, settings: str = "testbed") -> int:
    """``settings``: 'testbed' (reliable, blocking, express: what every process uses) or 'default'
    (Zenoh's defaults: batching allowed)."""
    with _session(ep) as z, (_publisher(z, key) if settings == "testbed" else z.declare_publisher(key)) as pub:
        end = time.perf_counter() + seconds
        sent = 0
        while time.perf_counter() < end:
            for _ in range(100):
                pub.put(PAYLOAD)
            sent += 100
        print(json.dumps({"sent": sent}), flush=True)
    return 0


def worker_beacons(ep: str, run_id: str, t0: float, rates: list[int], stage_s: float) -> int:
    """Publish beacons of 'lead' on tx/lead at each offered rate for ``stage_s``, paced by the clock."""
    from testbed.bus import keys
    from testbed.bus.messages import encode_beacon
    from vehicles.perception import Beacon

    with _session(ep) as z, _publisher(z, keys.tx(run_id, "lead")) as pub:
        while time.time() < t0:
            time.sleep(0.001)
        sent = []
        for stage, rate in enumerate(rates):
            begin = time.time()
            count = int(rate * stage_s)
            for i in range(count):
                due = begin + i / rate
                while time.time() < due:  # pace; yield the GIL
                    time.sleep(0)
                gen = time.time() - t0
                pub.put(encode_beacon(Beacon("lead", stage * 10_000_000 + i, gen, 100.0 + gen, 15.0, 0.0, 5.0)))
            sent.append(count)
            time.sleep(0.3)  # let the stage drain (100 ms latency) before the next
        print(json.dumps({"sent": sent}), flush=True)
    return 0


def worker_deliveries(ep: str, run_id: str, t0: float, stages: int, total_s: float, out: Path) -> int:
    """Receive deliveries on rx/cav1; per stage: count and the applied - drawn latency errors."""
    from testbed.bus import keys
    from testbed.bus.messages import decode_delivery

    lock = threading.Lock()
    errors: list[list[float]] = [[] for _ in range(stages)]
    arrivals: list[list[float]] = [[] for _ in range(stages)]

    def cb(sample) -> None:
        now = time.time()
        m = decode_delivery(sample.payload.to_bytes(), {"lead"})
        if m is None:
            return
        # the channel publishes each bundle at its beacons' due time (--delivery timed): this
        # receiver does not hold, so a beacon's error is its arrival against t0 + its due time
        with lock:
            for beacon, due_s in zip(m.beacons, m.due_s):
                stage = beacon.seq // 10_000_000
                if 0 <= stage < stages:
                    errors[stage].append(now - (t0 + due_s))
                    arrivals[stage].append(now)

    with _session(ep) as z, z.declare_subscriber(keys.rx(run_id, "cav1"), cb), \
            z.liveliness().declare_token(f"bench/{run_id}/alive/receiver"):
        while time.time() < t0 + total_s + 1.0:
            time.sleep(0.05)
    with lock:
        out.write_text(json.dumps({"errors": errors, "arrivals": arrivals}))
    return 0


# ---------------------------------------------------------------- the benchmark
def _spawn(args: list[str], log_path: Path) -> subprocess.Popen:
    fh = log_path.open("w")
    try:
        return subprocess.Popen([sys.executable, "-m", "bench.relay", "worker", *args], stdout=fh,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                cwd=str(Path(__file__).resolve().parent.parent))
    finally:
        fh.close()


def _wait_token(z, key: str, procs: list[subprocess.Popen], timeout_s: float = 60.0) -> None:
    """Until the liveliness token ``key`` is up (or a worker died, or the timeout)."""
    seen = threading.Event()
    with z.liveliness().declare_subscriber(key, lambda s: seen.set(), history=True):
        end = time.monotonic() + timeout_s
        while not seen.wait(0.05):
            if time.monotonic() > end:
                raise RuntimeError(f"no liveliness token {key} after {timeout_s:.0f} s")
            for p in procs:
                if p.poll() is not None:
                    raise RuntimeError(f"a worker exited early (status {p.returncode}): {p.args}")


def _reap(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def _raw(z, ep: str, seconds: float, tmp: Path, settings: str = "testbed") -> dict:
    tag = f"raw-{settings}-{uuid.uuid4().hex[:8]}"
    key = f"bench/{tag}/data"
    procs = []
    try:
        procs.append(_spawn(["sub", ep, tag, key, str(seconds), str(tmp / "raw.json")], tmp / "raw-sub.log"))
        _wait_token(z, f"bench/{tag}/alive/sub", procs)
        procs.append(_spawn(["pub", ep, tag, key, str(seconds), settings], tmp / "raw-pub.log"))
        for p in procs:
            p.wait(timeout=seconds + 60)
    finally:
        _reap(procs)
    return {**json.loads((tmp / "raw.json").read_text()), "publisher": settings}


def _channel_scenario(duration_s: float):
    from testbed.config.scenario import scenario_from_raw

    return scenario_from_raw({
        "name": "bench-relay", "step_s": 0.1, "duration_s": round(duration_s, 1),
        "vehicles": [
            {"id": "lead", "role": "scripted", "connected": True, "initial_position_m": 100.0,
             "initial_speed_mps": 15.0, "controller": {"model": "scripted"}},
            {"id": "cav1", "role": "cav", "connected": True, "initial_position_m": 0.0,
             "initial_speed_mps": 15.0, "controller": {"model": "idm"}},
        ],
    })


def _channel(z, ep: str, cfg: dict, tmp: Path, window_s: float | None = None) -> dict:
    """The channel stages; ``window_s``: the channel's ``--timed-window-s`` (None: its default)."""
    from testbed.procs.channel import TIMED_WINDOW_S

    tmp = tmp / ("channel" if window_s is None else f"channel-window-{window_s:g}")
    tmp.mkdir()
    from testbed.bus import keys
    from testbed.bus.messages import encode_ctl, encode_start
    from testbed.config.scenario import dump_yaml

    rates = list(cfg["rates"])
    stage_s = cfg["stage_seconds"]
    total_s = len(rates) * (stage_s + 0.3) + 0.5
    s = _channel_scenario(total_s + 0.5)
    run_dir = tmp / "channel-run"
    (run_dir / "procs").mkdir(parents=True)
    (run_dir / "scenario.yaml").write_text(dump_yaml(s))
    run_id = f"bench-relay-{uuid.uuid4().hex[:8]}"
    procs = []
    try:
        ch_log = (tmp / "channel.log").open("w")
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "testbed", "channel", "--run-dir", str(run_dir), "--run-id", run_id,
             "--connect", ep, "--mode", "realtime", "--delivery", "timed", "--max-wall-s", f"{total_s + 90:.0f}", "--step-timeout-s", "60",
             *([] if window_s is None else ["--timed-window-s", repr(window_s)])],
            stdout=ch_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=dict(os.environ, PYTHONUNBUFFERED="1")))
        ch_log.close()
        _wait_token(z, keys.alive(run_id, "channel"), procs)
        t0 = time.time() + 3.0  # the workers' start-up fits in the lead
        procs.append(_spawn(["deliveries", ep, run_id, repr(t0), str(len(rates)), str(total_s),
                             str(tmp / "deliveries.json")], tmp / "receiver.log"))
        _wait_token(z, f"bench/{run_id}/alive/receiver", procs)
        with z.declare_publisher(keys.start(run_id)) as pub_start, z.declare_publisher(keys.ctl(run_id)) as pub_ctl:
            pub_start.put(encode_start(t0, "realtime"))
            procs.append(_spawn(["beacons", ep, run_id, repr(t0), ",".join(map(str, rates)), str(stage_s)],
                                tmp / "sender.log"))
            procs[2].wait(timeout=total_s + 120)
            procs[1].wait(timeout=total_s + 60)
            pub_ctl.put(encode_ctl("stop", "bench done"))
            procs[0].wait(timeout=30)
    finally:
        _reap(procs)
    data = json.loads((tmp / "deliveries.json").read_text())
    stages = []
    for rate, errs, arr in zip(rates, data["errors"], data["arrivals"]):
        sent = int(rate * stage_s)
        on_time = sum(1 for e in errs if abs(e) <= ON_TIME_S)
        abs_sorted = sorted(abs(e) for e in errs)
        p99 = abs_sorted[min(len(abs_sorted) - 1, int(0.99 * len(abs_sorted)))] if abs_sorted else None
        stages.append({"offered_per_s": rate, "sent": sent, "delivered": len(errs), "on_time": on_time,
                       "on_time_fraction": on_time / sent if sent else None,
                       "on_time_per_s": on_time / stage_s, "latency_error_p99_s": p99})
    good = [st for st in stages if (st["on_time_fraction"] or 0) >= ON_TIME_FRACTION]
    best = max((st["on_time_per_s"] for st in good), default=0.0)
    return {"stages": stages, "max_on_time_per_s": best, "stage_seconds": stage_s,
            "timed_window_s": TIMED_WINDOW_S if window_s is None else window_s}


def run(*, quick: bool, log=print) -> dict:
    import zenoh

    from testbed.bus.zenoh_conf import endpoint, free_port, router_config

    cfg = QUICK if quick else FULL
    ep = endpoint(free_port())
    with tempfile.TemporaryDirectory(prefix="bench-relay-") as tmpdir, zenoh.open(router_config(ep)) as z:
        tmp = Path(tmpdir)
        raw = _raw(z, ep, cfg["raw_seconds"], tmp)
        log(f"  relay raw zenoh pub/sub (testbed publisher): {raw['msgs_per_s'] or 0:,.0f} msgs/s")
        raw_default = _raw(z, ep, cfg["raw_seconds"], tmp, settings="default")
        log(f"  relay raw zenoh pub/sub (default publisher, batching): {raw_default['msgs_per_s'] or 0:,.0f} msgs/s")
        chan = _channel(z, ep, cfg, tmp)
        for st in chan["stages"]:
            log(f"  relay channel offered {st['offered_per_s']}/s: {st['on_time_fraction']:.1%} on time, "
                f"error p99 {1e3 * (st['latency_error_p99_s'] or 0):.2f} ms")
        # the same with one message per due time (--timed-window-s 0): what the window buys (not
        # in --quick)
        chan0 = None if quick else _channel(z, ep, cfg, tmp, window_s=0.0)
        for st in (chan0 or {}).get("stages", []):
            log(f"  relay channel, no window, offered {st['offered_per_s']}/s: {st['on_time_fraction']:.1%} on time, "
                f"error p99 {1e3 * (st['latency_error_p99_s'] or 0):.2f} ms")
    ratio = chan["max_on_time_per_s"] / raw["msgs_per_s"] if raw.get("msgs_per_s") else None
    goals = {"relay_ratio": goal("channel relays >= 0.5x raw Zenoh pub/sub with correct timing (<= 1 ms)",
                                 "ratio channel / raw", 0.5, higher_is_better=True, value=ratio)}
    return {"figures": {"config": cfg, "raw": raw, "raw_default_publisher": raw_default, "channel": chan, **({"channel_no_window": chan0} if chan0 else {}), "ratio": ratio,
                        "on_time_s": ON_TIME_S, "on_time_fraction_needed": ON_TIME_FRACTION},
            "goals": goals, "notes": []}


def table(result: dict) -> list[tuple[str, str]]:
    f = result["figures"]
    raw = f["raw"].get("msgs_per_s")
    rawd = f.get("raw_default_publisher", {}).get("msgs_per_s")
    return [("raw Zenoh pub/sub, 2 processes via the router (testbed publisher / Zenoh default)",
             " / ".join("n/a" if x is None else f"{x:,.0f} msgs/s" for x in (raw, rawd))),
            ("channel relay, on time (<= 1 ms) at >= 99 %", f"{f['channel']['max_on_time_per_s']:,.0f} msgs/s"),
            *([("channel relay with one message per due time (--timed-window-s 0)",
                f"{f['channel_no_window']['max_on_time_per_s']:,.0f} msgs/s")] if "channel_no_window" in f else []),
            ("ratio channel / raw", "n/a" if f["ratio"] is None else f"{f['ratio']:.3f}")]


def worker_main(argv: list[str]) -> int:
    role, rest = argv[0], argv[1:]
    if role == "sub":
        ep, tag, key, seconds, out = rest
        return worker_raw_sub(ep, tag, key, float(seconds), Path(out))
    if role == "pub":
        ep, tag, key, seconds, settings = rest
        return worker_raw_pub(ep, tag, key, float(seconds), settings)
    if role == "beacons":
        ep, run_id, t0, rates, stage_s = rest
        return worker_beacons(ep, run_id, float(t0), [int(r) for r in rates.split(",")], float(stage_s))
    if role == "deliveries":
        ep, run_id, t0, stages, total_s, out = rest
        return worker_deliveries(ep, run_id, float(t0), int(stages), float(total_s), Path(out))
    raise SystemExit(f"unknown worker role {role!r}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m bench.relay")
    p.add_argument("what", choices=["worker"])
    p.add_argument("rest", nargs=argparse.REMAINDER)
    a = p.parse_args()
    sys.exit(worker_main(a.rest))
