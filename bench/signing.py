"""``python -m bench signing``: what signed beacons cost (issue #17 item 2, docs/performance.md "### signing").

Per beacon, on this machine (one core, ``time.perf_counter_ns`` around each operation):

* ``sign``: ``pki.Signer.sign`` (the beacon's canonical bytes, ECDSA P-256 / SHA-256);
* ``verify``: ``pki.Verifier.check_signature`` (what the channel does per beacon it takes in);
* ``check``: ``pki.Verifier.check`` of a fresh beacon (window, replay memory, signature: what a
  vehicle does per delivered beacon), and ``decode``: ``decode_beacon_auth`` of the wire bytes.

Then, per N of the single-lane scenario (5, 20, 100 vehicles, IDM, 300 m V2X range), the beacons
a vehicle verifies per step (the in-process engine's deliveries, mean and max over receivers and
steps: the channel's range and losses decide it, not N - 1) and what that costs against the 0.1 s
step: a vehicle signs one and checks that many; the channel verifies N per step. Last, the wall
time of a short lockstep run of paper-platoon with signing on and off (the channel and every
vehicle verify, each in its own process), and lockstep runs of the N = 20 lane with
``security.verify`` ``on_demand`` and ``all``: a vehicle process's CPU per step (its own
``time.process_time`` over its steps) and the signatures it verified per step.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import lane_raw

STEP_S = 0.1
NS = (5, 20, 100)


def _quantiles(ns: list[int]) -> dict:
    us = np.array(ns, dtype=float) / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "n": int(us.size)}


def per_beacon(n_ops: int) -> dict:
    from testbed.bus import pki
    from testbed.bus.messages import decode_beacon_auth, encode_beacon
    from vehicles.perception import Beacon

    keys = pki.run_pki("bench", ["cav1", "cav2"])
    signer = pki.Signer.from_document(pki.signing_document(keys, "cav1"), "cav1")
    doc = pki.signing_document(keys, "cav2")
    verifier = pki.Verifier.from_document(doc, window_s=0.5)
    base = Beacon("cav1", 0, 0.0, 1234.5678, 24.987654321, -0.25, 5.0)
    beacons = [dataclasses.replace(base, seq=k, gen_time_s=k * STEP_S, position_m=base.position_m + k)
               for k in range(n_ops)]
    sign_ns, verify_ns, check_ns, decode_ns = [], [], [], []
    wires = []
    for b in beacons:
        t = time.perf_counter_ns()
        auth = signer.sign(b)
        sign_ns.append(time.perf_counter_ns() - t)
        wires.append(encode_beacon(b, auth))
    senders = frozenset({"cav1", "cav2"})
    decoded = []
    for w in wires:
        t = time.perf_counter_ns()
        got = decode_beacon_auth(w, senders)
        decode_ns.append(time.perf_counter_ns() - t)
        decoded.append(got)
    for b, a in decoded:
        t = time.perf_counter_ns()
        ok = verifier.check_signature(b, a)
        verify_ns.append(time.perf_counter_ns() - t)
        assert ok is None
    for b, a in decoded:
        t = time.perf_counter_ns()
        ok = verifier.check(b, a, b.gen_time_s + STEP_S)
        check_ns.append(time.perf_counter_ns() - t)
        assert ok is None
    return {"sign": _quantiles(sign_ns), "verify": _quantiles(verify_ns), "check": _quantiles(check_ns),
            "decode": _quantiles(decode_ns), "wire_bytes_signed": len(wires[0]),
            "wire_bytes_unsigned": len(encode_beacon(beacons[0]))}


def deliveries_per_step(n: int, duration_s: float) -> dict:
    """Beacons a vehicle is handed per step in the single lane of ``n`` (the in-process engine)."""
    from testbed.config.scenario import scenario_from_raw
    from testbed.engines.inprocess import run_inprocess

    s = scenario_from_raw(lane_raw(n, duration_s=duration_s))
    counts: list[int] = []

    def keep(view) -> None:
        counts.extend(len(got) for got in view.delivered.values())

    run_inprocess(s, observer=keep)
    return {"mean": float(statistics.fmean(counts)), "max": int(max(counts)), "receivers": n}


def lockstep_wall(duration_s: float) -> dict:
    """Wall time of a lockstep paper-platoon run with signing on and off (the same trajectories)."""
    from testbed.config.scenario import load_scenario
    from testbed.engines.lockstep import run_multiprocess

    out = {}
    for on in (True, False):
        s = load_scenario("paper-platoon", [f"duration_s={duration_s:g}", f"security.signing={'true' if on else 'false'}"])
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            m = run_multiprocess(s, Path(d) / "run", max_wall_s=300)
            out["on" if on else "off"] = {"wall_s": time.perf_counter() - t,
                                          "loop_realtime_factor": m.get("timing", {}).get("realtime_factor")}
            if on:
                same = Path(d) / "run" / "trajectories.csv"
                out["traj_on"] = same.read_bytes()
            else:
                out["same_trajectories"] = out.pop("traj_on") == (Path(d) / "run" / "trajectories.csv").read_bytes()
    return out


def vehicle_cpu(n: int, duration_s: float) -> dict:
    """Lockstep runs of the single lane of ``n`` with ``security.verify`` ``on_demand`` and ``all``:
    per vehicle step, the CPU of a vehicle process over its steps (its log's ``CPU ... over the
    steps``: ``time.process_time``, start-up excluded) and the signatures it verified (its final
    state's counts), and whether the two runs' trajectories are the same."""
    import json
    import re

    from testbed.config.scenario import scenario_from_raw
    from testbed.engines.lockstep import run_multiprocess

    out: dict = {}
    trajectories = {}
    for verify in ("on_demand", "all"):
        raw = lane_raw(n, duration_s=duration_s)
        raw["security"] = {"verify": verify}
        s = scenario_from_raw(raw)
        steps = s.n_steps + 1
        with tempfile.TemporaryDirectory() as d:
            run_dir = Path(d) / "run"
            t = time.perf_counter()
            run_multiprocess(s, run_dir, max_wall_s=900)
            wall = time.perf_counter() - t
            trajectories[verify] = (run_dir / "trajectories.csv").read_bytes()
            counts = json.loads((run_dir / "procs" / "coordinator.json").read_text())["signing"]
            cpu = {}
            for v in s.vehicles:
                m = re.search(r"CPU ([0-9.]+) s over the steps", (run_dir / "procs" / f"{v.id}.log").read_text())
                cpu[v.id] = float(m.group(1)) if m else math.nan
        followers = [v.id for v in s.vehicles if v.role != "scripted"]
        ms = sorted(cpu[v] / steps * 1e3 for v in followers)
        verified = [counts[v]["verified"] / steps for v in followers]
        skipped = [counts[v].get("skipped", 0) / steps for v in followers]
        out[verify] = {"vehicle_cpu_ms_per_step_median": ms[len(ms) // 2], "vehicle_cpu_ms_per_step_max": ms[-1],
                       "lead_cpu_ms_per_step": cpu["lead"] / steps * 1e3,
                       "verified_per_step_mean": statistics.fmean(verified),
                       "verified_per_step_max": max(verified),
                       "skipped_per_step_mean": statistics.fmean(skipped),
                       "lead_verified_per_step": counts["lead"]["verified"] / steps, "wall_s": wall,
                       "steps": steps}
    out["same_trajectories"] = trajectories["on_demand"] == trajectories["all"]
    out["n"] = n
    return out


def run(*, quick: bool, log=print) -> dict:
    load = os.getloadavg()
    log(f"   load avg {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores: figures rise with it)")
    pb = per_beacon(300 if quick else 3000)
    for op in ("sign", "verify", "check", "decode"):
        log(f"   {op:6s}: median {pb[op]['median_us']:.1f} us, p99 {pb[op]['p99_us']:.1f} us per beacon")
    log(f"   beacon on the wire: {pb['wire_bytes_signed']} B signed, {pb['wire_bytes_unsigned']} B unsigned")
    per_n = {}
    for n in NS:
        d = deliveries_per_step(n, 10.0 if quick else 30.0)
        vehicle_us = pb["sign"]["median_us"] + d["mean"] * (pb["check"]["median_us"] + pb["decode"]["median_us"])
        vehicle_max_us = pb["sign"]["p99_us"] + d["max"] * (pb["check"]["p99_us"] + pb["decode"]["p99_us"])
        channel_us = n * (pb["verify"]["median_us"] + pb["decode"]["median_us"])
        per_n[str(n)] = {"beacons_per_step_mean": d["mean"], "beacons_per_step_max": d["max"],
                         "vehicle_us_per_step": vehicle_us, "vehicle_fraction_of_step": vehicle_us / (STEP_S * 1e6),
                         "vehicle_worst_us_per_step": vehicle_max_us,
                         "vehicle_worst_fraction_of_step": vehicle_max_us / (STEP_S * 1e6),
                         "channel_us_per_step": channel_us, "channel_fraction_of_step": channel_us / (STEP_S * 1e6)}
        f = per_n[str(n)]
        log(f"   N = {n:3d}: {d['mean']:.1f} beacons/step/vehicle (max {d['max']}); vehicle "
            f"{vehicle_us / 1e3:.2f} ms/step = {100 * f['vehicle_fraction_of_step']:.1f} % of the 0.1 s step "
            f"(worst {100 * f['vehicle_worst_fraction_of_step']:.1f} %); channel {channel_us / 1e3:.2f} ms/step "
            f"= {100 * f['channel_fraction_of_step']:.1f} %")
    wall = lockstep_wall(10.0 if quick else 20.0)
    log(f"   lockstep paper-platoon: {wall['on']['wall_s']:.2f} s signed, {wall['off']['wall_s']:.2f} s unsigned "
        f"(same trajectories: {wall['same_trajectories']})")
    cpu = vehicle_cpu(20, 10.0 if quick else 30.0)
    for verify in ("on_demand", "all"):
        c = cpu[verify]
        log(f"   N = 20 lockstep, verify {verify:9s}: a follower's CPU {c['vehicle_cpu_ms_per_step_median']:.2f} ms "
            f"per step (median; max {c['vehicle_cpu_ms_per_step_max']:.2f}), {c['verified_per_step_mean']:.2f} "
            f"verifications per step (max {c['verified_per_step_max']:.2f}), {c['skipped_per_step_mean']:.2f} "
            f"skipped; the lead {c['lead_cpu_ms_per_step']:.2f} ms, {c['lead_verified_per_step']:.2f} verified")
    log(f"   (same trajectories: {cpu['same_trajectories']})")
    figures = {"load_avg_at_start": list(load), "step_s": STEP_S, "per_beacon": pb, "per_n": per_n,
               "lockstep_paper_platoon": wall, "verify_on_demand_n20": cpu}
    notes = ["per-step costs are per-beacon medians (worst: p99s) times the beacons a vehicle is handed per step "
             "in the in-process run of the single lane; a vehicle's 'check' includes the window and replay memory"]
    return {"figures": figures, "goals": {}, "notes": notes}


def table(result: dict) -> list[tuple[str, str]]:
    f = result["figures"]
    pb = f["per_beacon"]
    rows = [("sign, median / p99 per beacon", f"{pb['sign']['median_us']:.0f} / {pb['sign']['p99_us']:.0f} us"),
            ("verify, median / p99 per beacon", f"{pb['verify']['median_us']:.0f} / {pb['verify']['p99_us']:.0f} us")]
    for n, d in f["per_n"].items():
        rows.append((f"N = {n}: a vehicle's sign + checks per 0.1 s step",
                     f"{d['vehicle_us_per_step'] / 1e3:.2f} ms ({100 * d['vehicle_fraction_of_step']:.1f} %; "
                     f"{d['beacons_per_step_mean']:.1f} beacons)"))
    w = f["lockstep_paper_platoon"]
    rows.append(("lockstep paper-platoon wall, signed / unsigned", f"{w['on']['wall_s']:.1f} / {w['off']['wall_s']:.1f} s"))
    c = f.get("verify_on_demand_n20")
    if c:
        for verify in ("on_demand", "all"):
            rows.append((f"N = 20 lockstep, verify {verify}: a follower's CPU / verifications per step",
                         f"{c[verify]['vehicle_cpu_ms_per_step_median']:.2f} ms / "
                         f"{c[verify]['verified_per_step_mean']:.2f}"))
    return rows
