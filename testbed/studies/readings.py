"""``testbed paper --readings``: which reading of the paper's ambiguities comes nearest to its eight
numbers (Tables 3-4: speed and gap error, l1 and l2, IADM and IDM)?

The search runs the combinations of the discrete switches of docs/model.md on ``paper-platoon`` with
the batch engine (``testbed.engines.batch.run_batch``, bit-identical to the in-process engine), then the
nearest readings again over a small grid of upstream-vehicle profiles (the paper gives the seven
states, not their periods or the acceleration). The distance of a reading is the mean relative
error over the eight numbers, ``mean_k |ours_k - paper_k| / paper_k``.

The switches split into those of both models (perception, integration, the metrics), those of IADM
and those of IDM; the IADM numbers depend only on the shared and IADM switches, the IDM numbers only
on the shared and IDM ones, so each run is made once and every full combination is scored from them.

This is evidence, not tuning: whatever it finds, the scenarios keep the paper's literal reading.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from testbed.common.metrics import window_mask, errors_l1_l2
from testbed.config.scenario import load_scenario
from testbed.engines.batch import run_batch

SCENARIO = "paper-platoon"
# name: (override path, values; the first is the default reading)
SHARED = {
    "extrapolation": ("vehicles.*.v2x.extrapolation", ("none", "constant_speed", "constant_accel")),
    "policy": ("vehicles.*.fusion.policy", ("v2x_first", "sensor_first", "min")),
    "integration": ("integration", ("ballistic", "euler", "semi_implicit")),
    "lead_connected": ("vehicles.lead.connected", ("true", "false")),
}
IADM_SWITCHES = {
    "decel_sign": ("vehicles.*.controller.decel_sign", ("negative", "positive")),
    "negative_radicand": ("vehicles.*.controller.negative_radicand", ("zero", "ignore")),
    "iadm_decel_limit": ("vehicles.*.controller.decel_limit", ("none", "b_max")),
    "speed_equal_tol_mps": ("vehicles.*.controller.speed_equal_tol_mps", ("0", "0.1")),
    "constrained_when": ("vehicles.*.controller.constrained_when", ("detected", "dec_binding")),
}
FREE_GAP = ("vehicles.*.fusion.free_gap", ("min_range", "max_range", "infinite"))  # shared, see _run_model_sets
IDM_SWITCHES = {"idm_decel_limit": ("vehicles.*.controller.decel_limit", ("none", "b_max"))}
# metric readings, computed from the same run: the gap error's definition, the samples summed
METRIC_SWITCHES = {"gap_error": ("reference", "equilibrium"), "window_s": ("0-200", "20-200")}
WINDOWS = {"0-200": None, "20-200": (20.0, 200.0)}
# Upstream profile grid: the first uniform period u1, the 25 and 15 m/s periods u2, u3 (the 20 m/s
# period takes the rest, at least 10 s) and one acceleration magnitude for the three ramps.
PROFILE_GRID = {"u1_s": (10.0, 20.0, 30.0), "u2_s": (20.0, 40.0, 60.0), "u3_s": (20.0, 30.0, 40.0),
                "accel_mps2": (0.25, 0.5, 1.0)}
RECONSTRUCTED = {"u1_s": 20.0, "u2_s": 40.0, "u3_s": 30.0, "accel_mps2": 0.5}  # docs/model.md
READINGS_KEPT = 50  # readings written to paper.json, nearest first
TOP_K = 5  # readings of the first stage re-run over the profile grid
KEYS = [(kind, model, n) for kind in ("speed_error", "gap_error") for model in ("iadm", "idm")
        for n in ("l1", "l2")]


@dataclass(frozen=True)
class Grid:
    shared: dict
    iadm: dict
    idm: dict
    profiles: dict
    top_k: int


FULL = Grid(SHARED, IADM_SWITCHES, IDM_SWITCHES, PROFILE_GRID, TOP_K)
# A reduced grid for the default test suite (seconds): two switches, four profiles.
SMALL = Grid({"extrapolation": SHARED["extrapolation"]}, {"decel_sign": IADM_SWITCHES["decel_sign"]},
             IDM_SWITCHES, {"u1_s": (20.0,), "u2_s": (40.0,), "u3_s": (30.0, 40.0), "accel_mps2": (0.5, 1.0)}, 1)
GRIDS = {"full": FULL, "small": SMALL}


def profile_overrides(u1_s: float, u2_s: float, u3_s: float, accel_mps2: float) -> list[str] | None:
    """The upstream vehicle's ramps for the given periods (15 -> 25 -> 15 -> 20 m/s); None if the
    last (20 m/s) period would be shorter than 10 s."""
    r1, r2, r3 = 10.0 / accel_mps2, 10.0 / accel_mps2, 5.0 / accel_mps2
    starts = (u1_s, u1_s + r1 + u2_s, u1_s + r1 + u2_s + r2 + u3_s)
    if 200.0 - (starts[2] + r3) < 10.0 - 1e-9:
        return None
    return [f"vehicles.lead.controller.profile.{i}.{f}={v:g}" for i, t in enumerate(starts)
            for f, v in (("start_s", t), ("accel_mps2", accel_mps2))]


def profiles(grid: dict) -> list[dict]:
    out = []
    for values in itertools.product(*grid.values()):
        p = dict(zip(grid, values))
        if profile_overrides(**p) is not None:
            out.append(p)
    return out


def _combos(switches: dict) -> list[dict]:
    return [dict(zip(switches, vals)) for vals in itertools.product(*(v for _, v in switches.values()))]


def _overrides(switches: dict, choice: dict) -> list[str]:
    return [f"{switches[k][0]}={v}" for k, v in choice.items()]


def table_numbers(result, gap_error: str, window) -> dict:
    """The four numbers of Tables 3-4 for one model's run (eqs. 33-34, as ``compute_metrics``)."""
    s = result.scenario
    times = np.asarray(result.times_s)
    mask = window_mask(times, window)
    ref = s.reference
    followers = [v for v in s.platoon if v != ref]
    speed = {v: np.asarray(result.traces[v].speed_mps)[mask] for v in s.platoon}
    gap = {v: np.asarray(result.traces[v].gap_m)[mask] for v in s.platoon}
    if gap_error == "reference":
        g_err = [gap[ref] - gap[j] for j in followers]
    else:
        g_err = [gap[j] - (s.vehicle(j).controller.standstill_gap_m + speed[j] * s.step_s) for j in followers]
    s1, s2 = errors_l1_l2([speed[ref] - speed[j] for j in followers])
    g1, g2 = errors_l1_l2([np.nan_to_num(e) for e in g_err])
    return {"speed_error": {"l1": s1, "l2": s2}, "gap_error": {"l1": g1, "l2": g2}}


def distance(ours: dict, paper: dict) -> float:
    """Mean relative error over the eight numbers."""
    return float(np.mean([abs(ours[k][m][n] - paper[k][m][n]) / paper[k][m][n] for k, m, n in KEYS]))


def _free_steps(result) -> int:
    return sum(sum(1 for src in result.traces[v].source[:-1] if src == "free") for v in result.scenario.platoon)


def _run_model_sets(jobs: list[tuple[str, tuple, tuple, tuple, list[str]]]) -> dict:
    """Run each (model, profile, shared, model switches, overrides) job with the batch engine; per
    job and ``free_gap`` reading every metric reading's four numbers. ``fusion.free_gap`` only acts
    on a decision with no vehicle ahead: a run without one is the same run for each free_gap value
    (aliased); a run with one is re-run with each other value."""
    path, values = FREE_GAP

    def numbers_of(results):
        return [{(g, w): table_numbers(r, g, WINDOWS[w]) for g in METRIC_SWITCHES["gap_error"]
                 for w in METRIC_SWITCHES["window_s"]} for r in results]

    results = run_batch([load_scenario(SCENARIO, ov) for *_, ov in jobs], record_internals=False, lists=False)
    out, again = {}, []
    for (model, prof, sk, mk, ov), r, nums in zip(jobs, results, numbers_of(results)):
        out[(model, (prof, sk + (("free_gap", values[0]),), mk))] = nums
        if _free_steps(r):
            again += [(model, (prof, sk + (("free_gap", v),), mk), ov + [f"{path}={v}"]) for v in values[1:]]
        else:
            out.update({(model, (prof, sk + (("free_gap", v),), mk)): nums for v in values[1:]})
    if again:
        more = run_batch([load_scenario(SCENARIO, ov) for *_, ov in again], record_internals=False, lists=False)
        out.update({(m, k): nums for (m, k, _), nums in zip(again, numbers_of(more))})
    out["_runs"] = len(jobs) + len(again)
    return out


def _score(numbers: dict, paper: dict, shared_keys, iadm_keys, idm_keys, profile_key) -> list[dict]:
    out = []
    for s, a, b in itertools.product(shared_keys, iadm_keys, idm_keys):
        ia, idm = numbers[("iadm", (profile_key, s, a))], numbers[("idm", (profile_key, s, b))]
        for g, w in ia:
            ours = {k: {"iadm": ia[(g, w)][k], "idm": idm[(g, w)][k]} for k in ("speed_error", "gap_error")}
            out.append({"switches": {**dict(s), **dict(a), **dict(b), "gap_error": g, "window_s": w},
                        "profile": dict(profile_key), "ours": ours, "distance": distance(ours, paper)})
    return out


def search_readings(paper: dict, grid: Grid = FULL) -> dict:
    """Stage 1: every switch combination on the reconstructed profile. Stage 2: the ``top_k``
    nearest switch sets of stage 1 (and the default one) over the profile grid."""
    started = time.perf_counter()
    key = lambda d: tuple(d.items())  # noqa: E731
    shared, ia_sw, idm_sw = _combos(grid.shared), _combos(grid.iadm), _combos(grid.idm)
    recon = key(RECONSTRUCTED)

    def jobs_for(prof, s_list, a_list, b_list):
        pov = profile_overrides(**dict(prof))
        jobs = [("iadm", prof, key(s), key(a), pov + _overrides(grid.shared, s) + _overrides(grid.iadm, a))
                for s in s_list for a in a_list]
        jobs += [("idm", prof, key(s), key(b), pov + _overrides(grid.shared, s) + _overrides(grid.idm, b)
                  + ["vehicles.*.controller.model=idm"]) for s in s_list for b in b_list]
        return jobs

    def with_free_gap(s_list):
        return [key(s) + (("free_gap", v),) for s in s_list for v in FREE_GAP[1]]

    numbers = _run_model_sets(jobs_for(recon, shared, ia_sw, idm_sw))
    runs = numbers.pop("_runs")
    stage1 = _score(numbers, paper, with_free_gap(shared), [key(a) for a in ia_sw], [key(b) for b in idm_sw], recon)
    stage1.sort(key=lambda r: r["distance"])
    picked, seen = [], set()
    default = ({**{k: v[1][0] for k, v in grid.shared.items()}, "free_gap": FREE_GAP[1][0]},
               {k: v[1][0] for k, v in grid.iadm.items()},
               {k: v[1][0] for k, v in grid.idm.items()})
    for r in stage1:
        sw = r["switches"]
        trio = tuple(key({k: sw[k] for k in part}) for part in ({**grid.shared, "free_gap": 0}, grid.iadm, grid.idm))
        if trio not in seen:
            seen.add(trio)
            picked.append(trio)
        if len(picked) >= grid.top_k:
            break
    default_trio = tuple(key(d) for d in default)
    if default_trio not in seen:
        picked.append(default_trio)
    stage2: list[dict] = []
    jobs = []
    for prof in (key(p) for p in profiles(grid.profiles)):
        if prof == recon:
            continue
        for s, a, b in picked:
            jobs += jobs_for(prof, [{k: v for k, v in s if k != "free_gap"}], [dict(a)], [dict(b)])
    jobs = list({j[:4]: j for j in jobs}.values())
    if jobs:
        more = _run_model_sets(jobs)
        runs += more.pop("_runs")
        numbers.update(more)
        for prof in {k[0] for (_, k) in more}:
            for s, a, b in picked:
                stage2 += _score(numbers, paper, [s], [a], [b], prof)
    readings = sorted(stage1 + stage2, key=lambda r: r["distance"])
    default_sw = {**default[0], **default[1], **default[2], "gap_error": "reference", "window_s": "0-200"}
    rank = next(i for i, r in enumerate(readings)
                if r["switches"] == default_sw and r["profile"] == RECONSTRUCTED)
    return {"readings": readings, "default_rank": rank, "default": readings[rank], "runs": runs,
            "scored": len(readings), "wall_s": time.perf_counter() - started,
            "distance": "mean over the eight numbers of |ours - paper| / paper",
            "switches": {**{k: list(v[1]) for k, v in {**grid.shared, "free_gap": FREE_GAP, **grid.iadm,
                                                         **grid.idm}.items()},
                         **{k: list(v) for k, v in METRIC_SWITCHES.items()}},
            "profiles": grid.profiles, "top_k": grid.top_k}


def _switch_text(r: dict, defaults: dict) -> str:
    diff = [f"{k}={v}" for k, v in r["switches"].items() if defaults.get(k) != v]
    prof = r["profile"]
    if prof != RECONSTRUCTED:
        diff.append("profile u={u1_s:g}/{u2_s:g}/{u3_s:g} s a={accel_mps2:g}".format(**prof))
    return ", ".join(diff) or "the default (literal) reading"


def render_readings(res: dict, n: int = 10) -> list[str]:
    defaults = res["default"]["switches"]
    lines = ["## Which reading did the authors use? (`--readings`)", "",
             f"{res['runs']} runs with the batch engine, {res['scored']} readings scored in "
             f"{res['wall_s']:.0f} s: every combination of the switches on the reconstructed profile, "
             f"then the {res['top_k']} nearest switch sets (and the default) over a grid of upstream "
             "profiles (first uniform period / 25 m/s period / 15 m/s period, one acceleration for the "
             f"three ramps). Distance: {res['distance']}. Each row lists what differs from the default.", "",
             "| rank | reading | speed l1 IADM / IDM | speed l2 | gap l1 | gap l2 | distance |",
             "|---|---|---|---|---|---|---|"]
    rows = list(enumerate(res["readings"][:n]))
    if res["default_rank"] >= n:
        rows.append((res["default_rank"], res["default"]))
    for i, r in rows:
        o = r["ours"]
        cells = [f"{o[k]['iadm'][m]:.0f} / {o[k]['idm'][m]:.0f}"
                 for k in ("speed_error", "gap_error") for m in ("l1", "l2")]
        lines.append(f"| {i + 1} | {_switch_text(r, defaults)} | {' | '.join(cells)} | {r['distance']:.3f} |")
    lines.append("| paper | | 1205 / 2897 | 47 / 105 | 782 / 4714 | 39 / 152 | 0 |")
    best = res["readings"][0]
    lines += ["", f"The nearest reading is still {best['distance']:.1%} off on average (the default: "
              f"{res['default']['distance']:.1%}, rank {res['default_rank'] + 1}). `fusion.free_gap` acts "
              "only with no vehicle ahead: runs that never had one are not re-run for it. Rows with the "
              "same numbers differ only in switches that did not act. The defaults stay the literal "
              "reading.", ""]
    return lines
