"""Benchmark 3, realtime fidelity: step jitter and the channel's applied-latency error at 10 Hz.

The single lane (a scripted lead and N - 1 IADM CAVs, V2X with the default ideal channel: no loss,
a fixed 100 ms latency) runs in ``--mode realtime`` for N = 5, 20, 50 vehicles. From the run's
``metrics.json``:

* step jitter: ``timing.step_jitter_p99_s``, the p99 over every vehicle and step of |start of step k
  - its wall-clock slot t0 + k dt|;
* applied-latency error: per link ``latency_error_p99_s`` (p99 of |release - (t0 + due time)|,
  measured by the receiving vehicle, which holds each beacon of the channel's bundle until its due
  time on its own clock: receiver-owned timing, docs/channel.md); reported as the worst link and
  the median link; and the late deliveries (a bundle that came after a beacon's due time);
* step overruns (``step_overrun_count``) and the real-time factor, for context.

N = 20 runs once more with ``security: {signing: off}`` (the full bench), so what signing costs the
timing is measured beside the default (signed) run, and once with ``security: {verify: all}``
(signed, each vehicle checking every beacon it is handed, not only what its decisions read: the
default ``on_demand``).

Each run also records the peak RSS of its processes (``bench.common.RssSampler``).
"""

from __future__ import annotations

import statistics
import tempfile
import uuid
from pathlib import Path

from bench.common import RssSampler, goal, lane_scenario
from testbed.config.plan import DEFAULT_VERIFY  # the scenario's default (security.verify)

NAME = "realtime"
FULL = {"ns": (5, 20, 50), "duration_s": 30.0, "unsigned_ns": (20,), "verify_all_ns": (20,)}
QUICK = {"ns": (5, 20), "duration_s": 6.0, "unsigned_ns": (), "verify_all_ns": ()}


def run_realtime(n: int, duration_s: float, *, model: str = "iadm", signing: bool = True,
                 verify: str = DEFAULT_VERIFY) -> dict:
    """One real-time run of the single lane; the timing figures of its metrics.json."""
    from testbed.config.scenario import SecurityConfig
    from testbed.engines.lockstep import run_multiprocess

    s = lane_scenario(n, model=model, connected=True, duration_s=duration_s, name=f"bench-rt-{n}")
    s = s.model_copy(update={"security": SecurityConfig(signing=signing, verify=verify)})
    run_id = f"bench-rt-{n}-{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp, RssSampler(run_id) as rss:
        try:
            metrics = run_multiprocess(s, Path(tmp), mode="realtime", run_id=run_id)
        except Exception as exc:  # noqa: BLE001 - a run that cannot keep up is a result, not a crash
            return {"n": n, "signing": signing, "verify": verify, "duration_s": duration_s, "ok": False, "error": f"{type(exc).__name__}: {exc}"[:500],
                    "rss": rss.summary()}
    timing = metrics["timing"]
    errs = [lk.get("latency_error_p99_s") for lk in metrics["channel"]["links"].values()]
    errs = sorted(e for e in errs if e is not None)
    delivered = sum(lk.get("delivered", 0) for lk in metrics["channel"]["links"].values())
    steps = n * (s.n_steps + 1)
    overruns = timing.get("step_overrun_count")
    return {
        "n": n, "signing": signing, "verify": verify, "duration_s": duration_s, "ok": True, "steps": steps,
        "step_jitter_p99_s": timing.get("step_jitter_p99_s"), "step_jitter_max_s": timing.get("step_jitter_max_s"),
        "step_overrun_count": overruns,
        "step_overrun_fraction": None if overruns is None else overruns / steps,
        "realtime_factor": timing.get("realtime_factor"),
        "latency_error_p99_s_worst_link": errs[-1] if errs else None,
        "latency_error_p99_s_median_link": statistics.median(errs) if errs else None,
        "links_with_deliveries": len(errs), "delivered": delivered,
        "late_deliveries": timing.get("late_deliveries"), "late_delivery_fraction": timing.get("late_delivery_fraction"),
        "sensor_missed": timing.get("sensor_missed"), "sensor_missed_fraction": timing.get("sensor_missed_fraction"),
        "timing_degraded": metrics.get("timing_degraded", False),
        "startup_s": timing.get("startup_s"), "rss": rss.summary(),
    }


def run(*, quick: bool, log=print) -> dict:
    cfg = QUICK if quick else FULL
    rows = []
    runs = ([(n, True, DEFAULT_VERIFY) for n in cfg["ns"]] + [(n, False, DEFAULT_VERIFY) for n in cfg["unsigned_ns"]]
            + [(n, True, "all") for n in cfg.get("verify_all_ns", ())])
    for n, signing, verify in runs:
        r = run_realtime(n, cfg["duration_s"], signing=signing, verify=verify)
        n = _label(n, signing, verify)
        if r["ok"]:
            log(f"  realtime N={n}: jitter p99 {1e3 * r['step_jitter_p99_s']:.2f} ms, latency error p99 "
                f"(worst link) {_ms(r['latency_error_p99_s_worst_link'])}, overruns {r['step_overrun_count']}, "
                f"late deliveries {r['late_deliveries']}")
        else:
            log(f"  realtime N={n}: failed: {r['error'][:200]}")
        rows.append(r)
    at20 = next((r for r in rows if r["n"] == 20 and r["ok"] and r["signing"] and r["verify"] == DEFAULT_VERIFY),
                None)
    goals = {
        "jitter_n20": goal("step jitter p99 < 1 ms at N = 20", "step_jitter_p99_s", 1e-3, higher_is_better=False,
                           value=None if at20 is None else at20["step_jitter_p99_s"]),
        "latency_error_n20": goal("channel applied-latency error p99 < 1 ms at N = 20 (worst link)",
                                  "latency_error_p99_s", 1e-3, higher_is_better=False,
                                  value=None if at20 is None else at20["latency_error_p99_s_worst_link"]),
    }
    return {"figures": {"config": cfg, "runs": rows}, "goals": goals, "notes": []}


def _label(n, signing: bool, verify: str) -> str:
    return f"{n} unsigned" if not signing else (f"{n} verify {verify}" if verify != DEFAULT_VERIFY else str(n))


def _ms(x) -> str:
    return "n/a" if x is None else f"{1e3 * x:.2f} ms"


def table(result: dict) -> list[tuple[str, str]]:
    out = []
    for r in result["figures"]["runs"]:
        n = _label(r["n"], r.get("signing", True), r["verify"])
        if not r["ok"]:
            out.append((f"realtime N={n}", "failed: " + r["error"][:80]))
            continue
        value = (f"{_ms(r['step_jitter_p99_s'])} / {_ms(r['latency_error_p99_s_worst_link'])}, "
                 f"{_ms(r['latency_error_p99_s_median_link'])} / {r['step_overrun_count']} / "
                 f"{'n/a' if r.get('late_deliveries') is None else r['late_deliveries']}")
        out.append((f"realtime N={n}: jitter p99 / latency error p99 (worst, median link) / overruns / "
                     "late deliveries", value))
    return out
