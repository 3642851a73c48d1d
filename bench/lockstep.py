"""Benchmark 2, lockstep: real-time factor of ``paper-platoon`` across processes.

``testbed.engines.lockstep.run_multiprocess(paper-platoon, mode="lockstep")``: a coordinator, the channel and
five vehicle processes over Zenoh on 127.0.0.1. Reported: simulated time over the tick loop's wall
time (``metrics.timing.loop_s``), the same over the whole run including start-up and the run
directory, and the per-tick time. ``--quick`` runs 50 s of the scenario instead of 200 s.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bench.common import goal

NAME = "lockstep"
FULL = {"duration_s": 200.0, "repeats": 2}
QUICK = {"duration_s": 50.0, "repeats": 1}


def _one(duration_s: float) -> dict:
    from testbed.engines.lockstep import run_multiprocess
    from testbed.config.scenario import load_scenario

    s = load_scenario("paper-platoon", [f"duration_s={duration_s:g}"])
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
        started = time.perf_counter()
        metrics = run_multiprocess(s, Path(tmp), mode="lockstep")
        wall = time.perf_counter() - started
    timing = metrics["timing"]
    loop_s = timing.get("loop_s")
    ticks = s.n_steps + 1
    return {"duration_s": s.duration_s, "ticks": ticks, "processes": len(s.vehicles) + 2,
            "loop_s": loop_s, "startup_s": timing.get("startup_s"), "total_wall_s": wall,
            "realtime_factor_loop": s.duration_s / loop_s if loop_s else None,
            "realtime_factor_total": s.duration_s / wall, "tick_ms": 1e3 * loop_s / ticks if loop_s else None}


def run(*, quick: bool, log=print) -> dict:
    cfg = QUICK if quick else FULL
    runs = []
    for i in range(cfg["repeats"]):
        r = _one(cfg["duration_s"])
        log(f"  lockstep run {i + 1}: {r['realtime_factor_loop']:.1f}x (loop), "
            f"{r['realtime_factor_total']:.1f}x with start-up, {r['tick_ms']:.2f} ms/tick")
        runs.append(r)
    best = max(runs, key=lambda r: r["realtime_factor_loop"] or 0.0)
    return {"figures": {"config": cfg, "runs": runs, "best": best},
            "goals": {"lockstep_rtf": goal("paper-platoon in lockstep >= 100x real time", "real-time factor (loop)",
                                           100.0, higher_is_better=True, value=best["realtime_factor_loop"])},
            "notes": []}


def table(result: dict) -> list[tuple[str, str]]:
    b = result["figures"]["best"]
    return [("paper-platoon lockstep real-time factor (loop / incl. start-up)",
             f"{b['realtime_factor_loop']:.1f}x / {b['realtime_factor_total']:.1f}x"),
            ("lockstep time per tick", f"{b['tick_ms']:.2f} ms ({b['processes']} processes)")]
