"""Benchmark 4, scale: the largest N that runs in real time at 10 Hz, and RSS per vehicle process.

The real-time single lane of ``bench.realtime`` (scripted lead + N - 1 IADM CAVs, ideal V2X) is run
for N up a ladder; a run passes when it completes with step overruns (a step that ends more than
one step after its slot: ``timing.step_overrun_count``) under 0.1 % of all vehicle-steps. The
ladder stops at the first N that fails; the figure is the largest N that passed. Peak VmRSS of every
process of each run is sampled from /proc while it runs. The goal is judged on the default
configuration (``security: {verify: on_demand}``: a vehicle checks the signature of only the
beacons its decision reads); a second ladder (N = 50 up) runs the same lane with ``verify: all``,
every beacon a vehicle is handed checked.

Jitter and latency error are reported per N; the ladder's pass criterion is the overruns alone,
and a second goal, issue #13's full one, is the largest N (from the bottom) that also kept the
channel's applied-latency error p99 under 2 ms on its worst link; a third, the vehicles' RSS.
"""

from __future__ import annotations

from bench.common import goal
from bench.realtime import DEFAULT_VERIFY, run_realtime

NAME = "scale"
# verify_all_ns: a second ladder with ``security: {verify: all}`` (a vehicle checks the signature of
# every beacon it is handed, not only of those its decision reads: docs/security.md), from where it gets hard
FULL = {"ns": (10, 25, 50, 75, 100, 150), "duration_s": 20.0, "verify_all_ns": (50, 75, 100, 150)}
QUICK = {"ns": (10, 25), "duration_s": 5.0, "verify_all_ns": ()}
MAX_OVERRUN_FRACTION = 1e-3
# issue #13's scale goal also asks the channel's applied-latency error p99 (worst link) < 2 ms: the
# largest N (from the bottom of the ladder) that passed and also kept it is a second goal
CHANNEL_ON_TIME_S = 2e-3
MAX_VEHICLE_RSS_MIB = 40.0  # issue #13: RSS per vehicle process (median of peaks)


def _ladder(ns, duration_s: float, verify: str, log) -> tuple[list[dict], int | None, int | None]:
    """Run the lane at each N of ``ns`` until one fails: the rows, the largest N passed and the
    largest N (of an unbroken run from the bottom) whose channel was also on time."""
    rows, largest, largest_on_time = [], None, None
    for n in ns:
        r = run_realtime(n, duration_s, verify=verify)
        r["passed"] = bool(r["ok"] and r["step_overrun_fraction"] is not None
                           and r["step_overrun_fraction"] < MAX_OVERRUN_FRACTION)
        err = r.get("latency_error_p99_s_worst_link")
        r["channel_on_time"] = bool(r["passed"] and err is not None and err < CHANNEL_ON_TIME_S)
        if r["channel_on_time"] and largest_on_time == (rows[-1]["n"] if rows else None):
            largest_on_time = n
        rss = r["rss"]["vehicle_rss_mib_median"]
        log(f"  scale N={n}{'' if verify == DEFAULT_VERIFY else ' verify ' + verify}: {'pass' if r['passed'] else 'FAIL'}"
            + (f", overruns {r['step_overrun_count']} of {r['steps']}" if r["ok"] else f" ({r['error'][:120]})")
            + f", vehicle RSS {rss} MiB")
        rows.append(r)
        if not r["passed"]:
            break
        largest = n
    return rows, largest, largest_on_time


def run(*, quick: bool, log=print) -> dict:
    cfg = QUICK if quick else FULL
    rows, largest, largest_on_time = _ladder(cfg["ns"], cfg["duration_s"], DEFAULT_VERIFY, log)
    all_rows, all_largest, _ = _ladder(cfg.get("verify_all_ns", ()), cfg["duration_s"], "all", log)
    rss_values = [r["rss"]["vehicle_rss_mib_median"] for r in rows if r["rss"]["vehicle_rss_mib_median"]]
    rss = max(rss_values) if rss_values else None  # the worst N's median of peaks
    # the goal is judged on the default configuration (verify: on_demand); verify: all is reported beside it
    goals = {"scale_n": goal("100 vehicles in real time at 10 Hz with < 0.1 % step overruns",
                             "largest N passed", 100, higher_is_better=True, value=largest),
             "scale_n_on_time": goal("100 vehicles in real time at 10 Hz with < 0.1 % step overruns and "
                                     "latency error p99 < 2 ms (worst link)", "largest N passed and on time",
                                     100, higher_is_better=True, value=largest_on_time or 0),  # 0: no N
             "vehicle_rss": goal(f"RSS per vehicle process <= {MAX_VEHICLE_RSS_MIB:.0f} MiB (median of peaks, "
                                 "the worst N of the ladder)", "vehicle RSS MiB", MAX_VEHICLE_RSS_MIB,
                                 higher_is_better=False, value=rss)}
    return {"figures": {"config": cfg, "runs": rows + all_rows, "largest_n": largest,
                        "largest_n_channel_on_time": largest_on_time,
                        "ladder_top_passed": largest == cfg["ns"][-1],
                        "largest_n_verify_all": all_largest,
                        "vehicle_rss_mib": rss},
            "goals": goals, "notes": [] if largest != cfg["ns"][-1] else
            [f"every N of the ladder passed: the limit is above {largest}"]}


def table(result: dict) -> list[tuple[str, str]]:
    f = result["figures"]
    top = f["largest_n"]
    out = [("largest N in real time (< 0.1 % overruns)",
            "none" if top is None else (f">= {top}" if f["ladder_top_passed"] else str(top))),
           (f"largest N also with the channel's latency error p99 < {CHANNEL_ON_TIME_S * 1e3:.0f} ms",
            "none" if f.get("largest_n_channel_on_time") is None else str(f["largest_n_channel_on_time"])),
           ("largest N with verify all (< 0.1 % overruns; its ladder from N = 50)",
            "not run" if not f["config"].get("verify_all_ns") else
            "none" if f.get("largest_n_verify_all") is None else str(f["largest_n_verify_all"])),
           ("RSS per vehicle process (median of peaks)",
            "n/a" if f["vehicle_rss_mib"] is None else f"{f['vehicle_rss_mib']:.0f} MiB")]
    for r in f["runs"]:
        label = f"scale N={r['n']}" + ("" if r["verify"] == DEFAULT_VERIFY else f" verify {r['verify']}")
        if r["ok"]:
            out.append((f"{label}: overruns / jitter p99 / latency error p99 (worst link)",
                        f"{r['step_overrun_count']} of {r['steps']} / {1e3 * r['step_jitter_p99_s']:.2f} ms / "
                        + ("n/a" if r["latency_error_p99_s_worst_link"] is None
                           else f"{1e3 * r['latency_error_p99_s_worst_link']:.1f} ms")))
        else:
            out.append((label, "failed: " + r["error"][:80]))
    return out
