"""The paper's metrics and ours, as pure functions of a finished run's per-step arrays.

Definitions (docs/model.md, "Metrics"):
- speed error of follower j at sample i: v_ref(t_i) - v_j(t_i), ref = the platoon's reference
  ("vehicle 1" of the paper), followers = the platoon without the reference; eq. 33:
  l1 = sum_j sum_i |e|; eq. 34: l2 = sum_j sqrt(sum_i e^2); samples t_i in ``metrics.window_s``.
- gap error (the paper does not define it): 'reference' (default) g_ref - g_j, the same form as the
  speed error; 'equilibrium' g_j - (s^0 + v_j dt), the distance from IADM's dynamic equilibrium gap.
- jerk: the difference of the per-step acceleration, from ``metrics.jerk_from_s`` on.
- TTC: gap / (v - v_leader) where the vehicle closes in; None if it never does.
- time below a TTC threshold (``ttc_exposure_s``, the time exposed TTC of Minderhoud & Bovy 2001):
  the samples whose TTC is below the threshold, or whose gap is <= 0 (a collision), times dt.
- string stability: over ``stability_window_s``, each platoon vehicle's peak |v(t) - v(t_start)|
  divided by that of the vehicle ahead of it at t_start; stable if no ratio exceeds 1.
"""

from __future__ import annotations

import math

import numpy as np

from channel.link import finished_links
from testbed.common.result import RunResult, as_arrays
from vehicles import attacks as attack_models
from vehicles.misbehaviour import SCORED, TRUST
from vehicles.perception import SOURCES

STABILITY_TOL = 1e-9
TTC_THRESHOLD_S = 3.0  # the sweep's "time-to-collision below 3 s"


def _f(x) -> float | None:
    """A JSON-safe float: None for nan/inf."""
    x = float(x)
    return x if math.isfinite(x) else None


def window_mask(times: np.ndarray, window: tuple[float, float] | None) -> np.ndarray:
    if window is None:
        return np.ones_like(times, dtype=bool)
    return (times >= window[0] - 1e-9) & (times <= window[1] + 1e-9)


def jerk_mps3(accel: np.ndarray, dt: float) -> np.ndarray:
    return np.diff(accel) / dt


def ttc_s(gap_m: np.ndarray, speed_mps: np.ndarray, leader_speed_mps: np.ndarray) -> np.ndarray:
    """Time to collision per sample: gap / (v - v_leader) where the gap is positive and the vehicle
    closes in, inf elsewhere (no leader: a nan gap)."""
    has_gap = np.isfinite(gap_m)
    closing = speed_mps - leader_speed_mps
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(has_gap & (closing > 0) & (gap_m > 0), gap_m / closing, np.inf)


def ttc_exposure_s(gap_m: np.ndarray, speed_mps: np.ndarray, leader_speed_mps: np.ndarray, dt_s: float,
                   threshold_s: float = TTC_THRESHOLD_S) -> float:
    """Time with TTC below ``threshold_s`` (a gap <= 0 counts as TTC 0): the count of such samples
    times ``dt_s``."""
    exposed = (ttc_s(gap_m, speed_mps, leader_speed_mps) < threshold_s) | (np.isfinite(gap_m) & (gap_m <= 0))
    return float(np.count_nonzero(exposed)) * dt_s


def peak_deviation_mps(speed_mps: np.ndarray) -> float:
    """The largest |v(t) - v(t_0)| of a speed series (t_0 its first sample)."""
    return float(np.abs(speed_mps - speed_mps[0]).max())


def peak_ratio(peak_mps: float, peak_ahead_mps: float) -> float:
    """A vehicle's peak speed deviation over the one ahead of it: 0 / 0 is 0, x / 0 is inf."""
    if peak_ahead_mps > 0:
        return peak_mps / peak_ahead_mps
    return 0.0 if peak_mps == 0 else math.inf


def vehicle_metrics(trace, arr: dict[str, np.ndarray], times: np.ndarray, dt: float,
                    jerk_from_s: float) -> dict:
    gap = arr["gap_m"]
    has_gap = np.isfinite(gap)
    ttc = ttc_s(gap, arr["speed_mps"], arr["leader_speed_mps"])
    j_mask = times[1:] >= jerk_from_s - 1e-9
    jerk = jerk_mps3(arr["accel_mps2"], dt)[j_mask]
    counts = {src: 0 for src in SOURCES}
    for src in trace.source[:-1]:  # each decision holds for one step; the last one is not applied
        if src in counts:
            counts[src] += 1
    return {
        "min_gap_m": _f(gap[has_gap].min()) if has_gap.any() else None,
        "min_ttc_s": _f(ttc.min()) if np.isfinite(ttc).any() else None,
        "max_abs_accel_mps2": _f(np.abs(arr["accel_mps2"][:-1]).max()) if len(times) > 1 else 0.0,
        "max_abs_jerk_mps3": _f(np.abs(jerk).max()) if jerk.size else 0.0,
        "rms_jerk_mps3": _f(np.sqrt(np.mean(jerk**2))) if jerk.size else 0.0,
        "time_by_source_s": {src: round(c * dt, 9) for src, c in counts.items()},
        "collided": bool((gap[has_gap] <= 0).any()),
    }


def vehicle_metrics_rows(gap: np.ndarray, speed: np.ndarray, leader_speed: np.ndarray, accel: np.ndarray,
                         source_codes: np.ndarray, source_names: tuple, times: np.ndarray, dt: float,
                         jerk_from_s: float) -> list[dict]:
    """``vehicle_metrics`` of one vehicle in many runs at once: each argument an ``(runs, steps)``
    array (``source_codes`` index ``source_names``), one dict per run, the same numbers: the same
    element-wise operations, and each row's reductions over the same contiguous values (min and max
    are exact in any order; a row's sum is numpy's pairwise sum of that row, as of the 1-D series)."""
    R = gap.shape[0]
    has_gap = np.isfinite(gap)
    any_gap = has_gap.any(axis=1).tolist()
    min_gap = np.where(has_gap, gap, math.inf).min(axis=1).tolist()
    ttc = ttc_s(gap, speed, leader_speed)
    any_ttc = np.isfinite(ttc).any(axis=1).tolist()
    min_ttc = ttc.min(axis=1).tolist()
    n1 = len(times)
    max_acc = np.abs(accel[:, :-1]).max(axis=1).tolist() if n1 > 1 else [0.0] * R
    j_mask = times[1:] >= jerk_from_s - 1e-9
    jerk = np.ascontiguousarray((np.diff(accel, axis=1) / dt)[:, j_mask])
    if jerk.shape[1]:
        max_jerk = np.abs(jerk).max(axis=1).tolist()
        rms_jerk = np.sqrt(np.mean(jerk**2, axis=1)).tolist()
    else:
        max_jerk = rms_jerk = [0.0] * R
    codes = source_codes[:, :-1]  # each decision holds for one step; the last one is not applied
    counts = {src: np.count_nonzero(codes == source_names.index(src), axis=1).tolist()
              if src in source_names else [0] * R for src in SOURCES}
    collided = ((gap <= 0) & has_gap).any(axis=1).tolist()
    return [{
        "min_gap_m": _f(min_gap[r]) if any_gap[r] else None,
        "min_ttc_s": _f(min_ttc[r]) if any_ttc[r] else None,
        "max_abs_accel_mps2": _f(max_acc[r]),
        "max_abs_jerk_mps3": _f(max_jerk[r]),
        "rms_jerk_mps3": _f(rms_jerk[r]),
        "time_by_source_s": {src: round(counts[src][r] * dt, 9) for src in SOURCES},
        "collided": bool(collided[r]),
    } for r in range(R)]


def compute_metrics_many(results: list[RunResult]) -> list[dict]:
    """``compute_metrics`` of each result, the per-vehicle part computed at once over the runs of
    one batch of the batch engine (``result.batch``: ``testbed.engines.batch.BatchView``; the runs
    of the batch that ``results`` holds); any other result one by one. The same dicts."""
    vehicles: list[dict | None] = [None] * len(results)
    groups: dict[int, list[int]] = {}
    for i, res in enumerate(results):
        view = getattr(res, "batch", None)
        if view is not None:
            groups.setdefault(id(view.arrays), []).append(i)
    for idx in groups.values():
        view0 = results[idx[0]].batch
        rows = np.array([results[i].batch.row for i in idx], dtype=np.intp)
        s = results[idx[0]].scenario
        times = np.asarray(results[idx[0]].times_s)
        a = view0.arrays
        per_vehicle = {}
        for c, vid in enumerate(view0.ids):
            # (runs, steps) copies of column c: contiguous rows, as the 1-D series are
            per_vehicle[vid] = vehicle_metrics_rows(
                a["gap_m"][rows, c], a["speed_mps"][rows, c], a["leader_speed_mps"][rows, c],
                a["accel_mps2"][rows, c], a["source"][rows, c], view0.source_names, times, s.step_s,
                s.metrics.jerk_from_s)
        for j, i in enumerate(idx):
            if results[i].scenario.metrics.jerk_from_s != s.metrics.jerk_from_s:
                continue  # computed one by one below
            vehicles[i] = {vid: per_vehicle[vid][j] for vid in view0.ids}
    return [compute_metrics(res, vehicles=v) for res, v in zip(results, vehicles)]


def errors_l1_l2(errors: list[np.ndarray]) -> tuple[float, float]:
    """Eqs. 33-34 over followers' error series."""
    l1 = sum(float(np.abs(e).sum()) for e in errors)
    l2 = sum(float(np.sqrt((e**2).sum())) for e in errors)
    return l1, l2


def string_stability(result: RunResult, arrays, times: np.ndarray) -> dict:
    s = result.scenario
    mask = window_mask(times, s.metrics.stability_window_s)
    start = int(np.argmax(mask))
    leaders_at_start = {vid: tr.leader[start] for vid, tr in result.traces.items()}

    def peak(vid: str) -> float:
        return peak_deviation_mps(arrays[vid]["speed_mps"][mask])

    ratios = []
    for vid in s.platoon:
        ahead = leaders_at_start.get(vid)
        if ahead is None:
            continue
        ratios.append(peak_ratio(peak(vid), peak(ahead)))
    return {
        "speed_peak_ratio": [_f(r) for r in ratios],
        "stable": bool(all(r <= 1 + STABILITY_TOL for r in ratios)),
    }


def platoon_ttc_exposure_s(result: RunResult, threshold_s: float = TTC_THRESHOLD_S) -> float:
    """``ttc_exposure_s`` summed over the platoon's vehicles (vehicle-seconds)."""
    arrays = as_arrays(result)
    return sum(ttc_exposure_s(arrays[v]["gap_m"], arrays[v]["speed_mps"], arrays[v]["leader_speed_mps"],
                              result.scenario.step_s, threshold_s) for v in result.scenario.platoon)


def worst_peak_ratio(ratios: list[float | None]) -> float | None:
    """The largest of ``string_stability``'s ratios; None if there is none or one is None (inf)."""
    if not ratios or any(r is None for r in ratios):
        return None
    return max(ratios)


def compute_metrics(result: RunResult, *, vehicles: dict | None = None) -> dict:
    """metrics.json of a finished run; ``vehicles``: its per-vehicle metrics if already computed
    (``compute_metrics_many``)."""
    s = result.scenario
    dt = s.step_s
    times = np.asarray(result.times_s)
    arrays = as_arrays(result)
    if vehicles is None:
        vehicles = {
            vid: vehicle_metrics(result.traces[vid], arrays[vid], times, dt, s.metrics.jerk_from_s)
            for vid in result.traces
        }
    platoon, ref = s.platoon, s.reference
    followers = [v for v in platoon if v != ref]
    mask = window_mask(times, s.metrics.window_s)
    speed_err = [arrays[ref]["speed_mps"][mask] - arrays[j]["speed_mps"][mask] for j in followers]
    if s.metrics.gap_error == "reference":
        gap_err = [arrays[ref]["gap_m"][mask] - arrays[j]["gap_m"][mask] for j in followers]
    else:
        gap_err = []
        for j in followers:
            c = s.vehicle(j).controller
            eq = c.standstill_gap_m + arrays[j]["speed_mps"][mask] * dt
            gap_err.append(arrays[j]["gap_m"][mask] - eq)
    s_l1, s_l2 = errors_l1_l2(speed_err)
    g_l1, g_l2 = errors_l1_l2([np.nan_to_num(e) for e in gap_err])
    gaps = [vehicles[v]["min_gap_m"] for v in platoon if vehicles[v]["min_gap_m"] is not None]
    jerks = [vehicles[v]["max_abs_jerk_mps3"] for v in platoon]
    out = {
        "scenario": s.name,
        "mode": result.mode,
        "seed": s.seed,
        "step_s": dt,
        "duration_s": s.duration_s,
        "platoon": {
            "vehicles": list(platoon),
            "reference": ref,
            "speed_error_l1": s_l1,
            "speed_error_l2": s_l2,
            "gap_error_l1": g_l1,
            "gap_error_l2": g_l2,
            "collisions": sum(1 for v in vehicles.values() if v["collided"]),
            "min_gap_m": min(gaps) if gaps else None,
            "max_abs_jerk_mps3": max((j for j in jerks if j is not None), default=None if jerks else 0.0),
            "string_stability": string_stability(result, arrays, times),
        },
        "vehicles": vehicles,
        "channel": {"links": {f"{a}->{b}": link.stats().to_json() for (a, b), link in result.links.items()}},
        "timing": {
            "wall_s": result.wall_s,
            "realtime_factor": (s.duration_s / result.wall_s) if result.wall_s > 0 else None,
            "step_overrun_count": 0,
            "step_jitter_p99_s": 0.0,
            **(result.timing or {}),
        },
    }
    if s.attackers or any(v.misbehaviour.enabled for v in s.vehicles):
        out["attacks"] = attack_list(s)
        out["misbehaviour"] = misbehaviour_metrics(result)
    return out


# ---------------------------------------------------------------- attacks and misbehaviour detection
def attack_list(s) -> list[dict]:
    """The run's attacks as ground truth: kind, attacker, window [from_s, until_s) (None: no end) and
    the attack's own parameters."""
    out = []
    for a in s.attackers:
        rest = {k: v for k, v in _plain(a).items() if k not in ("kind", "vehicle", "from_s", "until_s")}
        out.append({"kind": a.kind, "attacker": a.vehicle, "from_s": float(a.from_s), "until_s": _f(a.until_s),
                    "params": rest})
    return out


def _plain(v):
    """An attack parameter as JSON data (a jam's links are dataclasses; inf is None)."""
    import dataclasses

    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    return _f(v) if isinstance(v, float) else v


def _rates(c: dict) -> dict:
    pos, neg = c["tp"] + c["fn"], c["fp"] + c["tn"]
    return {**c, "tpr": c["tp"] / pos if pos else None, "fpr": c["fp"] / neg if neg else None}


def misbehaviour_metrics(result: RunResult) -> dict:
    """Per receiving vehicle with detection and per detector (``vehicles.misbehaviour.SCORED``; ``trust``:
    the sender distrusted after the beacon): TP/FP/TN/FN over the beacons it checked, each labelled by
    the run's attacks (``vehicles.attacks.made_by``, whose union is ``malicious``) at its generation time, TPR, FPR, and ``time_to_detect_s`` per attack
    whose beacons it checked (by its index in metrics.json's ``attacks``: the first step time at which it flagged a
    beacon of that attack (``attacks.made_by``: the attacker's lies, its sybil ids, a replay's victim),
    less the attack's start; None: never). ``total``: the counts
    summed over the receivers, and per attack the earliest detection by any receiver."""
    s = result.scenario
    times = result.times_s
    labels = [(str(i), a) for i, a in enumerate(s.attackers)]
    per: dict[str, dict] = {}
    for vid, tr in result.traces.items():
        steps = getattr(tr, "detection", [])
        if not any(d is not None for d in steps):
            continue
        counts = {det: {"tp": 0, "fp": 0, "tn": 0, "fn": 0} for det in SCORED}
        first: dict[str, dict[str, float | None]] = {det: {} for det in SCORED}
        for k, d in enumerate(steps):
            if d is None:
                continue
            for v in d.verdicts:
                # the attacks that may have made this beacon (their union: ``attacks.malicious``)
                made = [(name, a) for name, a in labels if attack_models.made_by(a, v.sender, v.gen_time_s)]
                truth = bool(made)
                flagged = set(v.flags) | ({TRUST} if v.distrusted else set())
                for det in SCORED:
                    hit = det in flagged
                    counts[det]["tp" if truth and hit else "fn" if truth else "fp" if hit else "tn"] += 1
                for name, a in made:
                    for det in SCORED:
                        got = first[det].get(name)
                        if det in flagged and got is None:
                            first[det][name] = round(times[k] - a.from_s, 9)
                        else:
                            first[det].setdefault(name, None)
        per[vid] = {det: {**_rates(counts[det]), "time_to_detect_s": first[det]} for det in SCORED}
    total = {}
    for det in SCORED:
        c = {key: sum(per[v][det][key] for v in per) for key in ("tp", "fp", "tn", "fn")}
        ttd: dict[str, float | None] = {}
        for v in per:
            for name, t in per[v][det]["time_to_detect_s"].items():
                old = ttd.get(name)
                ttd[name] = t if old is None else (old if t is None else min(old, t))
        total[det] = {**_rates(c), "time_to_detect_s": ttd}
    return {"vehicles": per, "total": total}


# ---------------------------------------------------------------- real-time fidelity (docs/multiprocess.md)
# Each checked figure of ``timing`` and the scenario's ``timing`` limit it is held to.
TIMING_LIMITS = {
    "step_jitter_p99_s": "max_step_jitter_p99_s",
    "latency_error_p99_s": "max_latency_error_p99_s",
    "step_overrun_fraction": "max_step_overrun_fraction",
    "late_delivery_fraction": "max_late_delivery_fraction",
    "sensor_missed_fraction": "max_sensor_missed_fraction",
}


def run_links(items: list[dict], received: dict[str, tuple[dict | None, dict | None]]) -> dict:
    """The links of a finished multi-process run (``channel.link.finished_links``) from the channel's
    final stats ``items`` and ``received``: per receiving vehicle, the ``latency_errors`` and
    ``late_deliveries`` of its final state, each by sender (None: not measured)."""
    errors: dict[tuple[str, str], list[float]] = {}
    late: dict[tuple[str, str], int] = {}
    for vid, (errors_by_sender, late_by_sender) in received.items():
        for sender, xs in (errors_by_sender or {}).items():
            errors[(sender, vid)] = xs
        for sender, count in (late_by_sender or {}).items():
            late[(sender, vid)] = count
    return finished_links(items, errors, late_deliveries=late)


def link_fidelity(links: dict[str, dict]) -> dict:
    """From metrics.json's ``channel.links``: the worst link's applied-latency error p99 (and which
    link), and the late deliveries summed over the links that counted them, as a fraction of their
    delivered beacons. A figure nobody measured is None (no errors measured; no link counted late
    deliveries, as before the channel reported them)."""
    errors = {name: link["latency_error_p99_s"] for name, link in links.items()
              if link.get("latency_error_p99_s") is not None}
    worst = max(errors, key=errors.get) if errors else None
    counted = [link for link in links.values() if link.get("late_deliveries") is not None]
    late = sum(int(link["late_deliveries"]) for link in counted) if counted else None
    delivered = sum(int(link.get("delivered") or 0) for link in counted)
    return {
        "latency_error_p99_s": None if worst is None else errors[worst],
        "latency_error_worst_link": worst,
        "late_deliveries": late,
        "late_delivery_fraction": None if late is None else (late / delivered if delivered else 0.0),
    }


def sensor_fidelity(missed: dict[str, int | None], steps: int) -> dict:
    """From each vehicle's final ``sensor_missed`` (None: it awaits no reading, or its process was
    lost and its final state is a ghost's), over ``steps`` steps per vehicle: the steps decided
    without the sensor reading the vehicle waited for, summed, and as a fraction of the steps of
    the vehicles that counted them (None when none did)."""
    counted = [int(x) for x in missed.values() if x is not None]
    if not counted:
        return {"sensor_missed": None, "sensor_missed_fraction": None}
    return {"sensor_missed": sum(counted), "sensor_missed_fraction": sum(counted) / (len(counted) * steps)}


def timing_violations(figures: dict, limits: dict) -> list[dict]:
    """The figures that exceed their limit, in ``TIMING_LIMITS`` order: ``[{"figure", "value",
    "limit_name", "limit"}]``. A figure or a limit that is None is not checked; equal to its limit
    is within it."""
    out = []
    for figure, limit_name in TIMING_LIMITS.items():
        value, limit = figures.get(figure), limits.get(limit_name)
        if value is not None and limit is not None and value > limit:
            out.append({"figure": figure, "value": value, "limit_name": limit_name, "limit": limit})
    return out


def violation_text(v: dict) -> str:
    """One violation for a person: seconds in ms, fractions in %."""
    def fmt(x: float) -> str:
        return f"{x * 1e3:.3g} ms" if v["figure"].endswith("_s") else f"{x * 100:.3g} %"
    return f"{v['figure']} {fmt(v['value'])} exceeds timing.{v['limit_name']} {fmt(v['limit'])}"
