"""Benchmark 1, engine: vehicle-steps per second of the ``inprocess`` and batch engines beside SUMO.

A single lane of N = 4, 100, 1000 vehicles (a scripted lead and N - 1 IDM followers at equilibrium
spacing, no V2X: the pure engine), 200 s at 0.1 s. The same lane runs in Eclipse SUMO (the plain
``sumo`` binary, start-up subtracted, and ``libsumo`` in this process); the ratio ours / SUMO is
reported per N. Then 1,000 replicas of ``paper-platoon`` (seeds 0..999) in the batch engine, as a
sweep calls it, and of ``cacc-platoon`` and ``ploeg-platoon`` (SUMO's CACC, Ploeg's CACC: the
controllers with a memory). The batch engine runs twice per figure: with its compiled kernel
(``testbed.engines.kernels``, numba; the goals are its figures) and with the numpy path; the
kernel's compile or cache-load time is timed apart (once per process; numba's cache keeps the
compiled code between processes), and so is each run's CPU time beside its wall time (the machine
may be shared: the load average is in the JSON).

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
        "replicas": 1000, "replica_repeats": 3, "controller_replicas": 1000, "sumo_repeats": 3}
QUICK = {"ns": (4, 100, 1000), "duration_s": 10.0, "inprocess_max_vehicle_steps": 30_000,
         "replicas": 100, "replica_repeats": 1, "controller_replicas": 20, "sumo_repeats": 1}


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


def _kernel_load(run_batch) -> dict:
    """numba's import, the kernel's self-check and its compile (or cache load), timed once."""
    import os

    from testbed.config.scenario import load_scenario

    started = time.perf_counter()
    try:
        from testbed.engines import kernels
    except Exception as exc:  # noqa: BLE001
        return {"available": False, "why": f"{type(exc).__name__}: {exc}"}
    imported = time.perf_counter()
    ok = kernels.available()
    checked = time.perf_counter()
    if not ok:
        return {"available": False, "why": "numba missing or its tanh / pow differ from Python's here",
                "import_s": imported - started}
    run_batch([load_scenario("paper-platoon", ["duration_s=1"])], kernel=True)  # compiles or loads the cache
    run_batch([bench_lane(2, 1.0)], kernel=True)
    for name in CONTROLLER_SCENARIOS:
        run_batch([load_scenario(name, ["duration_s=1"])], kernel=True)
    done = time.perf_counter()
    return {"available": True, "import_s": imported - started, "check_s": checked - imported,
            "compile_or_cache_load_s": done - checked, "numba": getattr(kernels.numba, "__version__", None),
            "cache_dir": os.environ.get("NUMBA_CACHE_DIR")}


def bench_lane(n: int, duration_s: float):
    return lane_scenario(n, connected=False, duration_s=duration_s)


def _timed(run_batch, scenarios, kernel) -> tuple[float, float]:
    started, cpu = time.perf_counter(), time.process_time()
    run_batch(scenarios, record_internals=False, lists=False, kernel=kernel)
    return time.perf_counter() - started, time.process_time() - cpu


def _batch(run_batch, n: int, duration_s: float, kernel: bool = True) -> dict:
    s = bench_lane(n, duration_s)
    wall, cpu = _timed(run_batch, [s], kernel)
    vs = n * (s.n_steps + 1)
    return {"n": n, "duration_s": duration_s, "steps_measured": s.n_steps + 1, "kernel": kernel, "wall_s": wall,
            "cpu_s": cpu, "vehicle_steps": vs, "vehicle_steps_per_s": vs / wall, "vehicle_steps_per_cpu_s": vs / cpu}


CONTROLLER_SCENARIOS = ("cacc-platoon", "ploeg-platoon")  # replicas of each, kernel and numpy path


def _replicas(run_batch, count: int, kernel: bool = True, scenario: str = "paper-platoon", repeats: int = 1) -> dict:
    """``count`` replicas of ``scenario`` (seeds 0..count-1) in one ``run_batch`` call, ``repeats``
    times: the figures are the fastest run's (as SUMO's binary, ``timeit``), every wall time kept."""
    from testbed.config.scenario import load_scenario

    base = load_scenario(scenario)
    scenarios = [base.model_copy(update={"seed": i}) for i in range(count)]
    runs = [_timed(run_batch, scenarios, kernel) for _ in range(max(1, repeats))]
    wall, cpu = min(runs)
    vs = count * len(base.vehicles) * (base.n_steps + 1)
    return {"scenario": scenario, "replicas": count, "vehicles": len(base.vehicles), "steps": base.n_steps + 1,
            "kernel": kernel, "wall_s": wall, "cpu_s": cpu, "walls_s": [w for w, _ in runs],
            "vehicle_steps": vs, "vehicle_steps_per_s": vs / wall, "vehicle_steps_per_cpu_s": vs / cpu,
            "load_avg": _load()}


def _controller_replicas(run_batch, count: int, use_kernel: bool, log) -> dict:
    """``CONTROLLER_SCENARIOS`` x ``count`` replicas, the numpy path and (where it runs) the kernel."""
    out = {}
    for name in CONTROLLER_SCENARIOS:
        row = {"numpy": _replicas(run_batch, count, kernel=False, scenario=name)}
        row["kernel"] = _replicas(run_batch, count, scenario=name) if use_kernel else None
        k = row["kernel"]
        log(f"  engine: {count} x {name} in batch: kernel "
            f"{'n/a' if k is None else format(k['vehicle_steps_per_s'], ',.0f')}, numpy path "
            f"{row['numpy']['vehicle_steps_per_s']:,.0f} veh-steps/s (load {_load()})")
        out[name] = row
    return out


def _with_threads(n: int, f, *args):
    """``f(run_batch, ...)`` with a batch's replicas on ``n`` threads (``TESTBED_BATCH_THREADS``: as
    many sub-batches, each stepped by the kernel in a thread of its own), after a warm-up run."""
    import os

    from testbed.engines.kernels import THREADS_ENV

    before = os.environ.get(THREADS_ENV)
    os.environ[THREADS_ENV] = str(n)
    try:
        from testbed.config.scenario import load_scenario

        args[0]([load_scenario("paper-platoon", ["duration_s=1"])] * 2, kernel=True)  # the threads' first run
        return f(*args)
    finally:
        if before is None:
            os.environ.pop(THREADS_ENV, None)
        else:
            os.environ[THREADS_ENV] = before


def _load() -> list[float] | None:
    import os

    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _best(*runs) -> float | None:
    """The highest vehicle-steps/s of the runs measured (None where none was)."""
    figures = [r["vehicle_steps_per_s"] for r in runs if r is not None]
    return max(figures) if figures else None


def _ratio(a, b):
    return a / b if a is not None and b else None


def run(*, quick: bool, log=print) -> dict:
    cfg = QUICK if quick else FULL
    run_batch, batch_error = _batch_engine()
    notes = [] if batch_error is None else [batch_error]
    if sumo.available() is None:
        notes.append("SUMO not installed (pip install -e '.[bench]'): SUMO figures not available")
    kernel = None
    if run_batch is not None:
        kernel = _kernel_load(run_batch)
        if kernel["available"]:
            log(f"  engine: batch kernel: numba import {kernel['import_s']:.2f} s, check {kernel['check_s']:.2f} s, "
                f"compile or cache load {kernel['compile_or_cache_load_s']:.2f} s")
        else:
            notes.append(f"batch kernel not available ({kernel['why']}): the numpy path's figures only")
    use_kernel = bool(kernel and kernel["available"])
    rows = []
    for n in cfg["ns"]:
        row = {"n": n}
        row["inprocess"] = _inprocess(n, cfg["duration_s"], cfg["inprocess_max_vehicle_steps"])
        log(f"  engine N={n}: inprocess {row['inprocess']['vehicle_steps_per_s']:,.0f} veh-steps/s")
        if run_batch is not None:
            try:
                row["batch_numpy"] = _batch(run_batch, n, cfg["duration_s"], kernel=False)
                row["batch"] = _batch(run_batch, n, cfg["duration_s"]) if use_kernel else row["batch_numpy"]
                log(f"  engine N={n}: batch {row['batch']['vehicle_steps_per_s']:,.0f} veh-steps/s "
                    f"(kernel {use_kernel}; numpy path {row['batch_numpy']['vehicle_steps_per_s']:,.0f}; "
                    f"load {_load()})")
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
    replicas = replicas_numpy = replicas_threads = None
    if run_batch is not None:
        try:
            replicas_numpy = _replicas(run_batch, cfg["replicas"], kernel=False)
            replicas = (_replicas(run_batch, cfg["replicas"], repeats=cfg["replica_repeats"]) if use_kernel
                        else replicas_numpy)
            if use_kernel:
                replicas_threads = _with_threads(2, _replicas, run_batch, cfg["replicas"], True, "paper-platoon",
                                                 cfg["replica_repeats"])
                log(f"  engine: {cfg['replicas']} x paper-platoon, kernel on 2 threads: "
                    f"{replicas_threads['vehicle_steps_per_s']:,.0f} veh-steps/s (load {_load()})")
            log(f"  engine: {cfg['replicas']} x paper-platoon in batch: "
                f"{replicas['vehicle_steps_per_s']:,.0f} veh-steps/s (cpu {replicas['cpu_s']:.2f} s of "
                f"{replicas['wall_s']:.2f} s; numpy path {replicas_numpy['vehicle_steps_per_s']:,.0f}; load {_load()})")
        except Exception as exc:  # noqa: BLE001
            notes.append(f"batch replicas failed: {type(exc).__name__}: {exc}")
    controllers = None
    if run_batch is not None:
        try:
            controllers = _controller_replicas(run_batch, cfg["controller_replicas"], use_kernel, log)
        except Exception as exc:  # noqa: BLE001
            notes.append(f"batch replicas of {', '.join(CONTROLLER_SCENARIOS)} failed: {type(exc).__name__}: {exc}")
    big = rows[-1]
    goals = {
        "batch_vs_sumo_n1000": goal(f"batch engine >= 3x SUMO's plain binary at N = {big['n']}",
                                    "ratio batch / sumo binary", 3.0, higher_is_better=True,
                                    value=big["ratio"]["batch_over_sumo_binary"]),
        "batch_replicas": goal(f"batch engine >= 10 M vehicle-steps/s over {cfg['replicas']} replicas of "
                               "paper-platoon on the machine's 2 cores (the better of 1 and 2 threads)",
                               "vehicle-steps/s", 10e6, higher_is_better=True,
                               value=_best(replicas, replicas_threads)),
    }
    return {"figures": {"config": cfg, "kernel": kernel, "lanes": rows, "paper_platoon_replicas": replicas,
                        "paper_platoon_replicas_numpy": replicas_numpy,
                        "paper_platoon_replicas_2_threads": replicas_threads,
                        "controller_replicas": controllers, "load_avg_end": _load()},
            "goals": goals, "notes": notes}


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
        bn = (row.get("batch_numpy") or {}).get("vehicle_steps_per_s")
        if bn is not None and bn != b:
            out.append((f"N={n} batch numpy path (no kernel) veh-steps/s", _k(bn)))
    rep = f.get("paper_platoon_replicas")
    out.append((f"{f['config']['replicas']} x paper-platoon, batch veh-steps/s",
                _k(None if rep is None else rep["vehicle_steps_per_s"])))
    rn = f.get("paper_platoon_replicas_numpy")
    if rn is not None and rn is not rep and rep is not None:
        out.append((f"{f['config']['replicas']} x paper-platoon, batch numpy path / per CPU-second with the kernel",
                    f"{_k(rn['vehicle_steps_per_s'])} / {_k(rep['vehicle_steps_per_cpu_s'])}"))
    rt = f.get("paper_platoon_replicas_2_threads")
    if rt is not None:
        out.append((f"{f['config']['replicas']} x paper-platoon, batch kernel on 2 threads veh-steps/s",
                    _k(rt["vehicle_steps_per_s"])))
    for name, row in (f.get("controller_replicas") or {}).items():
        kv = (row.get("kernel") or {}).get("vehicle_steps_per_s")
        out.append((f"{f['config']['controller_replicas']} x {name}, batch kernel / numpy path veh-steps/s",
                    f"{_k(kv)} / {_k(row['numpy']['vehicle_steps_per_s'])}"))
    k = f.get("kernel") or {}
    if k.get("available"):
        out.append(("batch kernel: numba import / check / compile or cache load",
                    f"{k['import_s']:.2f} / {k['check_s']:.2f} / {k['compile_or_cache_load_s']:.2f} s"))
    return out


def _k(x) -> str:
    return "n/a" if x is None else (f"{x / 1e6:.2f} M" if x >= 1e6 else f"{x / 1e3:.1f} k")


def _x(x) -> str:
    return "n/a" if x is None else f"{x:.3g}x"
