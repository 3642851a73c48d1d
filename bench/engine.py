"""Benchmark 1, engine: vehicle-steps per second of the ``inprocess`` and batch engines beside SUMO.

A single lane of N = 4, 100, 1000 vehicles (a scripted lead and N - 1 IDM followers at equilibrium
spacing, no V2X: the pure engine), 200 s at 0.1 s. The same lane runs in Eclipse SUMO (the plain
``sumo`` binary, start-up subtracted, and ``libsumo`` in this process); the ratio ours / SUMO is
reported per N. Then 1,000 replicas of ``paper-platoon`` (seeds 0..999) in the batch engine, as a
sweep calls it.

A vehicle-step is one vehicle advanced by one step (ours: N x (steps + 1) decisions). The in-process
engine is a Python loop over vehicles (~35 us per vehicle-step), so at large N it is timed over fewer
steps (``steps_measured``, at most ``inprocess_max_vehicle_steps``): the per-step cost does not change
along the run.
"""

from __future__ import annotations

import time

from bench import sumo
from bench.common import goal, lane_scenario

NAME = "engine"
FULL = {"ns": (4, 100, 1000), "duration_s": 200.0, "inprocess_max_vehicle_steps": 300_000,
        "replicas": 1000, "sumo_repeats": 3}
QUICK = {"ns": (4, 100, 1000), "duration_s": 10.0, "inprocess_max_vehicle_steps": 30_000,
         "replicas": 100, "sumo_repeats": 1}


def _inprocess(n: int, duration_s: float, max_vehicle_steps: int) -> dict:
    from testbed.engines.inprocess import run_inprocess

    steps_full = int(round(duration_s / 0.1))
    steps = min(steps_full, max(2, max_vehicle_steps // n))  # a Python loop: cap the work
    s = lane_scenario(n, connected=False, duration_s=steps * 0.1)
    started = time.perf_counter()
    run_inprocess(s)
    wall = time.perf_counter() - started
    vs = n * (s.n_steps + 1)
    return {"n": n, "duration_s": s.duration_s, "steps_measured": s.n_steps + 1, "wall_s": wall,
            "vehicle_steps": vs, "vehicle_steps_per_s": vs / wall}


def _batch_engine():
    try:
        from testbed.engines.batch import run_batch
    except Exception as exc:  # noqa: BLE001 - another engineer's module: report, never fail
        return None, f"testbed.engines.batch not available: {type(exc).__name__}: {exc}"
    return run_batch, None


def _batch(run_batch, n: int, duration_s: float) -> dict:
    s = lane_scenario(n, connected=False, duration_s=duration_s)
    started = time.perf_counter()
    run_batch([s], record_internals=False, lists=False)
    wall = time.perf_counter() - started
    vs = n * (s.n_steps + 1)
    return {"n": n, "duration_s": duration_s, "steps_measured": s.n_steps + 1, "wall_s": wall,
            "vehicle_steps": vs, "vehicle_steps_per_s": vs / wall}


def _replicas(run_batch, count: int) -> dict:
    from testbed.config.scenario import load_scenario

    base = load_scenario("paper-platoon")
    scenarios = [base.model_copy(update={"seed": i}) for i in range(count)]
    started = time.perf_counter()
    run_batch(scenarios, record_internals=False, lists=False)
    wall = time.perf_counter() - started
    vs = count * len(base.vehicles) * (base.n_steps + 1)
    return {"replicas": count, "vehicles": len(base.vehicles), "steps": base.n_steps + 1, "wall_s": wall,
            "vehicle_steps": vs, "vehicle_steps_per_s": vs / wall}


def _ratio(a, b):
    return a / b if a is not None and b else None


def run(*, quick: bool, log=print) -> dict:
    cfg = QUICK if quick else FULL
    run_batch, batch_error = _batch_engine()
    notes = [] if batch_error is None else [batch_error]
    if sumo.available() is None:
        notes.append("SUMO not installed (pip install -e '.[bench]'): SUMO figures not available")
    rows = []
    for n in cfg["ns"]:
        row = {"n": n}
        row["inprocess"] = _inprocess(n, cfg["duration_s"], cfg["inprocess_max_vehicle_steps"])
        log(f"  engine N={n}: inprocess {row['inprocess']['vehicle_steps_per_s']:,.0f} veh-steps/s")
        if run_batch is not None:
            try:
                row["batch"] = _batch(run_batch, n, cfg["duration_s"])
                log(f"  engine N={n}: batch {row['batch']['vehicle_steps_per_s']:,.0f} veh-steps/s")
            except Exception as exc:  # noqa: BLE001
                row["batch"] = None
                notes.append(f"batch engine failed at N={n}: {type(exc).__name__}: {exc}")
        row["sumo_binary"] = sumo.run_binary(n, duration_s=cfg["duration_s"], repeats=cfg["sumo_repeats"])
        row["libsumo"] = sumo.run_libsumo(n, duration_s=cfg["duration_s"])
        sb = row["sumo_binary"].get("vehicle_steps_per_s")
        ls = row["libsumo"].get("vehicle_steps_per_s")
        if sb is not None:
            log(f"  engine N={n}: sumo binary {sb:,.0f}, libsumo {ls:,.0f} veh-steps/s")
            if row["sumo_binary"]["figure_from"] != "wall clock - start-up":
                notes.append(f"N={n}: SUMO's run is mostly start-up ({row['sumo_binary']['startup_s']:.2f} s of "
                             f"{row['sumo_binary']['wall_s']:.2f} s): its figure is SUMO's own UPS")
        b = (row.get("batch") or {}).get("vehicle_steps_per_s")
        row["ratio"] = {"inprocess_over_sumo_binary": _ratio(row["inprocess"]["vehicle_steps_per_s"], sb),
                        "batch_over_sumo_binary": _ratio(b, sb),
                        "inprocess_over_libsumo": _ratio(row["inprocess"]["vehicle_steps_per_s"], ls),
                        "batch_over_libsumo": _ratio(b, ls)}
        rows.append(row)
    replicas = None
    if run_batch is not None:
        try:
            replicas = _replicas(run_batch, cfg["replicas"])
            log(f"  engine: {cfg['replicas']} x paper-platoon in batch: "
                f"{replicas['vehicle_steps_per_s']:,.0f} veh-steps/s")
        except Exception as exc:  # noqa: BLE001
            notes.append(f"batch replicas failed: {type(exc).__name__}: {exc}")
    big = rows[-1]
    goals = {
        "batch_vs_sumo_n1000": goal(f"batch engine >= 3x SUMO's plain binary at N = {big['n']}",
                                    "ratio batch / sumo binary", 3.0, higher_is_better=True,
                                    value=big["ratio"]["batch_over_sumo_binary"]),
        "batch_replicas": goal(f"batch engine >= 10 M vehicle-steps/s over {cfg['replicas']} replicas of "
                               "paper-platoon", "vehicle-steps/s", 10e6, higher_is_better=True,
                               value=None if replicas is None else replicas["vehicle_steps_per_s"]),
    }
    return {"figures": {"config": cfg, "lanes": rows, "paper_platoon_replicas": replicas}, "goals": goals,
            "notes": notes}


def table(result: dict) -> list[tuple[str, str]]:
    """(figure, value) rows for the summary table."""
    f = result["figures"]
    out = []
    for row in f["lanes"]:
        n = row["n"]
        sb = row["sumo_binary"].get("vehicle_steps_per_s")
        ls = row["libsumo"].get("vehicle_steps_per_s")
        b = (row.get("batch") or {}).get("vehicle_steps_per_s")
        out.append((f"N={n} veh-steps/s: inprocess / batch / SUMO binary / libsumo",
                    " / ".join(_k(x) for x in (row["inprocess"]["vehicle_steps_per_s"], b, sb, ls))))
        r = row["ratio"]
        out.append((f"N={n} ratio batch/SUMO binary, inprocess/SUMO binary",
                    f"{_x(r['batch_over_sumo_binary'])}, {_x(r['inprocess_over_sumo_binary'])}"))
    rep = f.get("paper_platoon_replicas")
    out.append((f"{f['config']['replicas']} x paper-platoon, batch veh-steps/s",
                _k(None if rep is None else rep["vehicle_steps_per_s"])))
    return out


def _k(x) -> str:
    return "n/a" if x is None else (f"{x / 1e6:.2f} M" if x >= 1e6 else f"{x / 1e3:.1f} k")


def _x(x) -> str:
    return "n/a" if x is None else f"{x:.3g}x"
