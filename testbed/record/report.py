"""``testbed report RUN``: the metrics of a finished run, from its run directory or from an .mcap alone.

From an .mcap the run is rebuilt from what was recorded, not read back from the summary:

* the scenario from ``/run/scenario``; per step k and vehicle the ``/state`` message (true state,
  decision acceleration, input source, bound, internals); the true leaders and gaps from the true
  positions (``true_leaders``, as the coordinator does);
* the links from the last final ``/channel/stats`` (real time: with the latency errors of the
  vehicles' final states);
* ``compute_metrics`` on that ``RunResult``; ``mode`` and ``timing`` (wall-clock facts, not in the
  stream) come from ``/run/summary``.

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

from channel.link import finished_links
from testbed.engine import INTERNAL_KEYS, RunResult, VehicleTrace, true_leaders
from testbed.metrics import compute_metrics
from testbed.record.mcap_io import read_mcap
from testbed.scenario import scenario_from_raw, time_at, vehicle_specs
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
    errors = {}
    for vid in vids:
        for sender, xs in (states[vid].get(n, {}).get("latency_errors") or {}).items():
            errors[(sender, vid)] = xs
    links = finished_links((final or stats or {}).get("links", []), errors)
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


def summary_lines(m: dict) -> list[str]:
    p = m["platoon"]
    lines = [f"{m['scenario']} ({m['mode']}, seed {m['seed']}): {m['duration_s']:g} s in steps of {m['step_s']:g} s",
             f"platoon {', '.join(p['vehicles'])}: speed error l1 {p['speed_error_l1']:.3f} l2 {p['speed_error_l2']:.3f}; "
             f"gap error l1 {p['gap_error_l1']:.3f} l2 {p['gap_error_l2']:.3f}",
             f"min gap {p['min_gap_m']} m; collisions {p['collisions']}; max |jerk| {p['max_abs_jerk_mps3']:.3f} m/s^3; "
             f"string stable {p['string_stability']['stable']}"]
    for name, link in m["channel"]["links"].items():
        lat = link["latency_s"]
        lines.append(f"  {name}: pdr {link['pdr']}, sent {link['sent']}, delivered {link['delivered']}, "
                     f"latency p99 {lat['p99']} s")
    return lines
