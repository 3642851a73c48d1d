"""Benchmark 2, lockstep: real-time factor of ``paper-platoon`` across processes.

``testbed.engines.lockstep.run_multiprocess(paper-platoon, mode="lockstep")``: a coordinator, the channel and
five vehicle processes over Zenoh on 127.0.0.1. Reported: simulated time over the tick loop's wall
time (``metrics.timing.loop_s``), the same over the whole run including start-up and the run
directory, and the per-tick time. ``--quick`` runs 50 s of the scenario instead of 200 s.

Beside the wall-clock figures, which a shared machine moves by a factor of several, each run
reports what its processes cost per tick over the middle half of the tick loop (``CpuSampler``:
``/proc/<pid>/task/*/stat`` and ``status`` every 0.1 s): CPU time (ms per tick) and context
switches (per tick), by process. Those move far less with the load, and are what a change to the
processes is judged by first (docs/performance.md, "lockstep").
"""

from __future__ import annotations

import json
import os
import tempfile
import time
import uuid
from pathlib import Path

from bench.common import Sampler, goal, procs_of_run

HZ = os.sysconf("SC_CLK_TCK")

NAME = "lockstep"
FULL = {"duration_s": 200.0, "repeats": 2}
QUICK = {"duration_s": 50.0, "repeats": 1}


def _cost(pid: int) -> tuple[float, int] | None:
    """(CPU seconds, context switches) over every thread of ``pid``; None once it is gone."""
    cpu, switches = 0.0, 0
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for t in tasks:
        try:
            stat = Path(f"/proc/{pid}/task/{t}/stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            cpu += (int(fields[11]) + int(fields[12])) / HZ
            for line in Path(f"/proc/{pid}/task/{t}/status").read_text().splitlines():
                if line.startswith(("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches")):
                    switches += int(line.split()[1])
        except (OSError, ValueError, IndexError):
            continue
    return cpu, switches


class CpuSampler(Sampler):
    """Every ``every_s``, the CPU time and context switches of each process of run ``run_id``; ``per_tick``
    divides what each spent over the middle half of the tick loop (found from a vehicle's CPU: the
    samples in which it was busy) by the ticks in that window."""

    def __init__(self, run_id: str, every_s: float = 0.1) -> None:
        super().__init__(every_s)
        self.run_id = run_id
        self.samples: list[tuple[float, dict[str, tuple[float, int]]]] = []
        self.names: dict[int, str] = {}

    def sample(self) -> None:
        if len(self.samples) % 10 == 0:  # the processes start over the first second or two
            self.names.update(procs_of_run(self.run_id))
        snap = {}
        for pid, name in self.names.items():
            got = _cost(pid)
            if got is not None:
                snap[name] = got
        self.samples.append((time.time(), snap))

    def per_tick(self, loop_start_unix_s: float, loop_s: float, ticks: int) -> dict | None:
        """Each process's CPU time (ms) and context switches per tick over the middle half of the
        tick loop (from ``loop_start_unix_s``, the coordinator's ``run_start`` event, for ``loop_s``)."""
        xs = [x for x in self.samples if loop_start_unix_s + loop_s / 4 <= x[0] <= loop_start_unix_s + 3 * loop_s / 4]
        if len(xs) < 4:
            return None
        (ta, a), (tb, b) = xs[0], xs[-1]
        n = (tb - ta) * ticks / loop_s
        out = {name: {"cpu_ms": round(1e3 * (c - a.get(name, (0.0, 0))[0]) / n, 3),
                      "switches": round((k - a.get(name, (0.0, 0))[1]) / n, 1)}
               for name, (c, k) in sorted(b.items())}
        out["total"] = {"cpu_ms": round(sum(v["cpu_ms"] for v in out.values()), 3),
                        "switches": round(sum(v["switches"] for v in out.values()), 1)}
        return {"ticks_in_window": round(n), "by_process": out}


def _one(duration_s: float) -> dict:
    from testbed.engines.lockstep import run_multiprocess
    from testbed.config.scenario import load_scenario

    s = load_scenario("paper-platoon", [f"duration_s={duration_s:g}"])
    run_id = f"bench-lockstep-{uuid.uuid4().hex[:8]}"
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp, CpuSampler(run_id) as sampler:
        started = time.perf_counter()
        metrics = run_multiprocess(s, Path(tmp), mode="lockstep", run_id=run_id)
        wall = time.perf_counter() - started
        events = [json.loads(line) for line in (Path(tmp) / "events.jsonl").read_text().splitlines() if line]
    timing = metrics["timing"]
    loop_s = timing.get("loop_s")
    ticks = s.n_steps + 1
    return {"duration_s": s.duration_s, "ticks": ticks, "processes": len(s.vehicles) + 2,
            "loop_s": loop_s, "startup_s": timing.get("startup_s"), "total_wall_s": wall,
            "realtime_factor_loop": s.duration_s / loop_s if loop_s else None,
            "realtime_factor_total": s.duration_s / wall, "tick_ms": 1e3 * loop_s / ticks if loop_s else None,
            "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            "cost_per_tick": sampler.per_tick(next(e["wall_unix_s"] for e in events if e["kind"] == "run_start"),
                                              loop_s, ticks) if loop_s else None}


def run(*, quick: bool, log=print) -> dict:
    cfg = QUICK if quick else FULL
    runs = []
    for i in range(cfg["repeats"]):
        r = _one(cfg["duration_s"])
        cost = (r["cost_per_tick"] or {}).get("by_process", {}).get("total")
        log(f"  lockstep run {i + 1}: {r['realtime_factor_loop']:.1f}x (loop), "
            f"{r['realtime_factor_total']:.1f}x with start-up, {r['tick_ms']:.2f} ms/tick"
            + (f"; {cost['cpu_ms']:.2f} ms CPU and {cost['switches']:.0f} context switches per tick "
               f"(load {r['load_avg_1min'][0]:.1f})" if cost else ""))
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
