"""``testbed report RUN``: the metrics of a finished run, from its run directory or from an .mcap alone.

From an .mcap the run is rebuilt from what was recorded, not read back from the summary:

* the scenario from ``/run/scenario``; per step k and vehicle the ``/state`` message (true state,
  decision acceleration, input source, bound, internals); the true leaders and gaps from the true
  positions (``true_leaders``, as the coordinator does);
* the links from the last final ``/channel/stats`` (real time: with the latency errors of the
  vehicles' final states);
* ``compute_metrics`` on that ``RunResult``; ``mode``, ``timing`` and the realtime verdict
  ``timing_degraded`` / ``timing_violations`` (wall-clock facts, not in the stream) come from
  ``/run/summary``.

The result is compared with the recorded summary (the run's ``metrics.json``) and the report says
whether they are equal. A truncated file (a killed recorder) goes the recovery path; if it ends
before the last step, the metrics are those of the steps 0..K that every vehicle completed, and the
report says so.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from testbed.common.metrics import TIMING_LIMITS, compute_metrics, run_links, violation_text
from testbed.bus.messages import detection_of
from testbed.common.result import INTERNAL_KEYS, RunResult, VehicleTrace, true_leaders
from testbed.config.scenario import scenario_from_raw, time_at, vehicle_specs
from testbed.record.mcap_io import read_mcap
from vehicles.attacks import identities
from vehicles.kinematics import KinState


class ReportError(Exception):
    """The input cannot be reported on (not a run directory or an .mcap of a run)."""


@dataclass
class Report:
    metrics: dict
    source: str  # "metrics.json" or "mcap"
    notes: list[str] = field(default_factory=list)
    equal_to_summary: bool | None = None  # mcap: recomputed == recorded summary (None: no summary)
    recovered: bool = False
    complete: bool = True


def scenario_of(records) -> tuple[object, dict]:
    for r in records:
        if r.topic == "/run/scenario":
            obj = r.obj()
            return scenario_from_raw(yaml.safe_load(obj["yaml"])), obj
    raise ReportError("no /run/scenario message: not a recording of a v2x-testbed run")


def rebuild(read) -> tuple[RunResult, dict | None, int]:
    """The ``RunResult`` of a recording, its summary metrics (or None) and the last complete step."""
    s, head = scenario_of(read.records)
    specs = vehicle_specs(s)
    vids = [v.id for v in specs]
    states: dict[str, dict[int, dict]] = {vid: {} for vid in vids}
    stats = final = summary = None
    for r in read.records:
        if r.topic.startswith("/state/"):
            m = r.obj()
            if m["vehicle"] in states:
                states[m["vehicle"]][m["k"]] = m
        elif r.topic == "/channel/stats":
            stats = r.obj()
            if stats.get("final"):
                final = stats
        elif r.topic == "/run/summary":
            summary = r.obj()["metrics"]
    n = s.n_steps
    last = -1
    while last < n and all(last + 1 in states[vid] for vid in vids):
        last += 1
    if last < 0:
        raise ReportError("the recording holds no complete step")
    if last < n:
        s = s.model_copy(update={"duration_s": time_at(last, s.step_s)})
    traces = {vid: VehicleTrace() for vid in vids}
    known = set(vids).union(*identities(specs).values())  # the senders a detector can name (sybil ids too)
    for k in range(last + 1):
        snap = {vid: KinState(states[vid][k]["position_m"], states[vid][k]["speed_mps"], 0.0) for vid in vids}
        leaders = true_leaders(specs, snap)
        for vid in vids:
            m, tr = states[vid][k], traces[vid]
            tr.position_m.append(m["position_m"])
            tr.speed_mps.append(m["speed_mps"])
            tr.accel_mps2.append(m["accel_mps2"])
            tr.leader.append(leaders[vid][0])
            tr.gap_m.append(leaders[vid][1])
            tr.leader_speed_mps.append(leaders[vid][2])
            tr.source.append(m["source"])
            tr.bound.append(m["bound"])
            for key in INTERNAL_KEYS:
                x = m["internals"].get(key)
                tr.internals[key].append(math.nan if x is None else x)
            tr.detection.append(detection_of(m, known))  # misbehaviour detection (None: off)
    finals = {vid: states[vid].get(n, {}) for vid in vids}
    links = run_links((final or stats or {}).get("links", []),
                      {vid: (m.get("latency_errors"), m.get("late_deliveries")) for vid, m in finals.items()})
    mode = (summary or {}).get("mode") or head.get("mode", "unknown")
    times = [time_at(k, s.step_s) for k in range(last + 1)]
    return RunResult(s, mode, times, traces, links), summary, last


def from_mcap(path: Path) -> Report:
    read = read_mcap(path)
    rep = Report({}, "mcap", recovered=read.recovered)
    if read.recovered:
        rep.notes.append(f"{path}: no summary section (the recorder was killed?): read through the recovery "
                         f"path, {len(read.records)} messages up to the first incomplete record")
    result, summary, last = rebuild(read)
    metrics = compute_metrics(result)
    n = scenario_of(read.records)[1]["n_steps"]
    rep.complete = last == n
    if not rep.complete:
        rep.notes.append(f"partial: the recording ends at step {last} of {n} (t = {result.times_s[-1]:g} s); "
                         f"the metrics are those of steps 0..{last}")
    if summary is not None:
        metrics["timing"] = summary.get("timing", metrics["timing"])
        for key in ("timing_degraded", "timing_violations"):  # wall-clock facts, like timing
            if key in summary:
                metrics[key] = summary[key]
        rep.equal_to_summary = metrics == summary
        if rep.equal_to_summary:
            rep.notes.append("recomputed from the recorded states and channel stats: equal to the run's "
                             "metrics.json (recorded summary)")
        else:
            diff = sorted(k for k in set(metrics) | set(summary) if metrics.get(k) != summary.get(k))
            rep.notes.append(f"recomputed metrics DIFFER from the recorded summary in: {', '.join(diff)}")
    else:
        rep.notes.append("no recorded summary: timing is unknown (wall_s 0)")
    rep.metrics = metrics
    return rep


def report(path: Path) -> Report:
    """A run directory (its ``metrics.json``, else its ``run.mcap``) or an .mcap file."""
    path = Path(path)
    if path.is_dir():
        if (path / "metrics.json").is_file():
            return Report(json.loads((path / "metrics.json").read_text(encoding="utf-8")), "metrics.json",
                          [f"read {path / 'metrics.json'}"])
        if (path / "run.mcap").is_file():
            return from_mcap(path / "run.mcap")
        raise ReportError(f"{path}: neither metrics.json nor run.mcap: not a run directory")
    if path.is_file():
        return from_mcap(path)
    raise ReportError(f"{path}: no such run directory or .mcap file")


def _num(x, fmt: str, unit: str = "", none: str = "-") -> str:
    return none if x is None else f"{x:{fmt}}{unit}"


def _ms(x) -> str:
    return _num(None if x is None else 1000.0 * x, ".1f", " ms")


def _ratio_range(ratios: list) -> str:
    """'lo-hi' of string-stability ratios; a None ratio is infinite (x / 0: a vehicle ahead that never moved)."""
    finite = [r for r in ratios if r is not None]
    lo = f"{min(finite):.3f}" if finite else "inf"
    hi = "inf" if len(finite) < len(ratios) else f"{max(finite):.3f}"
    return f"{lo}-{hi}"


def summary_lines(m: dict) -> list[str]:
    """The metrics of a run for a person: rounded, with units (``--json`` gives every digit)."""
    p = m["platoon"]
    ratios = p["string_stability"]["speed_peak_ratio"]
    lines = [f"{m['scenario']} ({m['mode']}, seed {m['seed']}): {m['duration_s']:g} s in steps of {m['step_s']:g} s",
             f"platoon {', '.join(p['vehicles'])}",
             f"  speed error  l1 {p['speed_error_l1']:.1f} m/s  l2 {p['speed_error_l2']:.2f} m/s",
             f"  gap error    l1 {p['gap_error_l1']:.1f} m    l2 {p['gap_error_l2']:.2f} m",
             f"  min gap {_num(p['min_gap_m'], '.2f', ' m')}; collisions {p['collisions']}; "
             f"max |jerk| {p['max_abs_jerk_mps3']:.3f} m/s^3; string stable "
             f"{'yes' if p['string_stability']['stable'] else 'no'}"
             + (f" (speed peak ratios {_ratio_range(ratios)})" if ratios else ""),
             f"{'vehicle':<10} {'min gap':>9} {'min TTC':>9} {'max |a|':>12} {'max |jerk|':>12}  "
             "time on v2x / sensor / fused / free"]
    for vid, v in m["vehicles"].items():
        src = v["time_by_source_s"]
        lines.append(f"{vid:<10} {_num(v['min_gap_m'], '.2f', ' m'):>9} {_num(v['min_ttc_s'], '.1f', ' s'):>9} "
                     f"{v['max_abs_accel_mps2']:>7.2f} m/s2 {v['max_abs_jerk_mps3']:>7.3f} m/s3  "
                     + " / ".join(f"{src[k]:.1f}" for k in ("v2x", "sensor", "fused", "free")) + " s"
                     + ("  COLLIDED" if v["collided"] else ""))
    links = m["channel"]["links"]
    if links:
        lines.append(f"{'link':<16} {'sent':>6} {'delivered':>9} {'PDR':>6} {'max burst':>9} {'latency p50':>12} "
                     f"{'p99':>10} {'max':>10}" + ("  applied-drawn p99" if any(
                         link.get("latency_error_p99_s") is not None for link in links.values()) else ""))
    for name, link in links.items():
        lat, err = link["latency_s"], link.get("latency_error_p99_s")
        lines.append(f"{name:<16} {link['sent']:>6} {link['delivered']:>9} {_num(link['pdr'], '.3f'):>6} "
                     f"{link['max_burst_len']:>9} {_ms(lat['p50']):>12} {_ms(lat['p99']):>10} {_ms(lat['max']):>10}"
                     + (f"  {_ms(err)}" if err is not None else ""))
    timing = m.get("timing") or {}
    if timing.get("wall_s") is not None:
        lines.append(f"wall {timing['wall_s']:.2f} s, {_num(timing.get('realtime_factor'), '.1f', 'x')} real time"
                     + (f", step overruns {timing['step_overrun_count']}, step jitter p99 "
                        f"{_ms(timing.get('step_jitter_p99_s'))}" if "step_overrun_count" in timing else ""))
    line = fidelity_line(m)
    if line is not None:
        lines.append(line)
    return lines


def fidelity_line(m: dict) -> str | None:
    """A realtime run's timing fidelity in one line, each figure with its limit and the verdict
    (None for a run without a verdict: inprocess, lockstep, or a realtime run from before it)."""
    if "timing_degraded" not in m:
        return None
    t = m["timing"]
    limits = t.get("limits") or {}
    bad = {v["figure"] for v in m.get("timing_violations") or []}

    def part(label: str, figure: str, text: str) -> str:
        limit = limits.get(TIMING_LIMITS[figure])
        unit_ms = figure.endswith("_s")
        lim = "unchecked" if limit is None else (_ms(limit) if unit_ms else f"{100 * limit:.3g} %")
        return f"{label} {text} ({'OVER ' if figure in bad else ''}limit {lim})"

    def pct(x) -> str:
        return "-" if x is None else f"{100 * x:.3g} %"

    worst = t.get("latency_error_worst_link")
    parts = [part("step jitter p99", "step_jitter_p99_s", _ms(t.get("step_jitter_p99_s"))),
             part("overruns", "step_overrun_fraction",
                  f"{t.get('step_overrun_count')} = {pct(t.get('step_overrun_fraction'))}"),
             part("latency error p99", "latency_error_p99_s",
                  _ms(t.get("latency_error_p99_s")) + (f" on {worst}" if worst else "")),
             part("late deliveries", "late_delivery_fraction",
                  "not counted" if t.get("late_deliveries") is None
                  else f"{t['late_deliveries']} = {pct(t.get('late_delivery_fraction'))}")]
    if "sensor_missed" in t:  # (a run from before it was counted has no such figure)
        parts.append(part("sensor readings missed", "sensor_missed_fraction",
                          "not counted" if t["sensor_missed"] is None
                          else f"{t['sensor_missed']} = {pct(t.get('sensor_missed_fraction'))}"))
    verdict = "DEGRADED" if m["timing_degraded"] else "ok"
    return f"timing fidelity {verdict}: " + "; ".join(parts)


def timing_warnings(m: dict) -> list[str]:
    """One WARNING line per exceeded limit of a realtime run (none: within every limit, or no verdict)."""
    return [f"WARNING: timing degraded: {violation_text(v)}" for v in m.get("timing_violations") or []]
