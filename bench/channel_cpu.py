"""The real-time channel's CPU per step over the fake bus (no Zenoh), at N vehicles.

``python bench/channel_cpu.py 20 50 100`` (from the repository; it uses tests/fakebus.py):
the bench's single lane (scripted lead + N-1 IADM CAVs) with lossy-v2x's link (range 300 m,
PDR 0.8, Gilbert-Elliott bursts, lognormal latency, reorder false), 3 s at 10 Hz. The vehicles'
truths and beacons of an in-process run are fed to ``Realtime`` as they would arrive (truths 1 ms
after each slot, beacons 2 ms after, spread over 1 ms), and the process CPU time of ``run``
(decoding, link fates, bundles, encoding, sensing, final stats) is divided by the steps; the final
stats (once per run) are timed apart. Not a test: a figure for docs/performance.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the fake bus
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fakebus import inprocess_steps, realtime_arrivals  # noqa: E402

from testbed.config.scenario import scenario_from_raw  # noqa: E402
from testbed.procs import run_main  # noqa: E402
from testbed.procs import channel as channel_proc  # noqa: E402

T0 = 2000.0
LOSSY = {"default": {"range_m": 300, "pdr": {"kind": "constant", "value": 0.8},
                     "drops": {"kind": "gilbert_elliott", "mean_burst_len": 3},
                     "latency": {"kind": "lognormal", "mean_s": 0.1, "std_s": 0.03}, "reorder": False}}


def lane(n: int, duration_s: float = 3.0, channel: dict | None = None):
    from bench.common import lane_raw

    raw = lane_raw(n, model="iadm", duration_s=duration_s)
    raw["channel"] = channel or LOSSY
    return scenario_from_raw(raw)


def cpu_per_step(n: int, **kw) -> dict:
    s = lane(n)
    _, views = inprocess_steps(s)
    bus = realtime_arrivals(s, views, T0)
    ch = channel_proc.Realtime(s, **kw)
    spent = {}
    stats_payload = ch.stats_payload

    def timed_stats(k, final):
        final_ = final
        c = time.process_time()
        out = stats_payload(k, final=final_)
        if final_:
            spent["s"] = time.process_time() - c
        return out

    ch.stats_payload = timed_stats
    c0 = time.process_time()
    assert run_main(channel_proc.NAME, partial(ch.run, bus)) == 0
    total = time.process_time() - c0
    steps = s.n_steps + 1
    return {"n": n, "links": len(ch.links), "steps": steps,
            "cpu_per_step_ms": (total - spent["s"]) / steps * 1e3, "final_stats_s": spent["s"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("n", type=int, nargs="+")
    ap.add_argument("--per-link", action="store_true", help="today's per-link path (vectorised=False)")
    args = ap.parse_args()
    import inspect
    kw = {"vectorised": False} if args.per_link else {}
    if "vectorised" not in inspect.signature(channel_proc.Realtime).parameters:
        kw = {}
    for n in args.n:
        print(cpu_per_step(n, **kw), flush=True)


if __name__ == "__main__":
    main()
