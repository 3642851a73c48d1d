"""``testbed paper``: the paper's case study for IADM and IDM, its tables and figures, and an honest
check of each of its claims (holds / fails, with the measured number).

Every number comes from the same engine and metrics as ``testbed run``; the claims are checked on
the model as written (docs/model.md), never on a model tuned to make them true.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from testbed.common.result import RunResult

from testbed.common.metrics import compute_metrics, jerk_mps3
from testbed.common.rundir import write_json, write_run
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess
from vehicles.scripted import scripted_speed_mps

PAPER_TABLES = {  # Tables 3 and 4 of the paper
    "speed_error": {"iadm": {"l1": 1205.0, "l2": 47.0}, "idm": {"l1": 2897.0, "l2": 105.0}},
    "gap_error": {"iadm": {"l1": 782.0, "l2": 39.0}, "idm": {"l1": 4714.0, "l2": 152.0}},
}
IDM = ["vehicles.*.controller.model=idm"]
# Alternative readings of the paper's ambiguities, run on paper-platoon with IADM (docs/model.md).
VARIANTS = {
    "speed_equal_tol_0.1": ["vehicles.*.controller.speed_equal_tol_mps=0.1"],
    "decel_limit_b_max": ["vehicles.*.controller.decel_limit=b_max"],
    "constant_speed_extrapolation": ["vehicles.*.v2x.extrapolation=constant_speed"],
    "constrained_dec_binding": ["vehicles.*.controller.constrained_when=dec_binding"],
    "sensor_first": ["vehicles.*.fusion.policy=sensor_first"],
    "euler_positions": ["integration=euler"],
}
# "No jerk in steady states": the upstream vehicle's uniform-speed and constant-acceleration periods
# come from its profile (``leader_phases``); each is entered SETTLE_S after it begins, the time a
# change of state takes to pass down the four CAVs and die out (the jerk decays geometrically; with
# 5 s the last CAV still shows 0.06 m/s3 after the 80 s change, with 10 s under 0.001 m/s3).
SETTLE_S = 10.0
STEADY_JERK_TOL_MPS3 = 0.05
EQUILIBRIUM_TOL_M = 0.5
LOCAL_DECAY = 0.05  # local stability: the last 2 s deviate by at most 5 % of the peak deviation
FREE_ROAD_TOL_MPS = 1e-9  # eq. 4 says v -> v^freeflow: "reached" up to floating-point rounding


@dataclass(frozen=True)
class Claim:
    id: str
    claim: str  # the paper's words, short
    measured: str
    holds: bool


@dataclass(frozen=True)
class Phase:
    """One state of the upstream vehicle's profile: 'uniform', 'accel' or 'decel' over [start_s, end_s]."""

    kind: str
    start_s: float
    end_s: float
    speed_from_mps: float
    speed_to_mps: float


def upstream_id(result: RunResult) -> str:
    """The vehicle ahead of the platoon's first vehicle at t = 0 (the paper's upstream vehicle)."""
    return result.traces[result.scenario.platoon[0]].leader[0]


def leader_phases(scenario, vid: str) -> list[Phase]:
    """The uniform-speed and constant-acceleration periods of scripted vehicle ``vid``'s profile."""
    v = scenario.vehicle(vid)
    profile, speed, t, end_run = v.controller.profile, v.initial_speed_mps, 0.0, scenario.duration_s
    phases: list[Phase] = []

    def add(kind, a, b, v0, v1):
        if b > a + 1e-9:
            phases.append(Phase(kind, a, b, v0, v1))

    for i, ramp in enumerate(profile):
        add("uniform", t, ramp.start_s, speed, speed)
        stop = profile[i + 1].start_s if i + 1 < len(profile) else end_run
        reach = ramp.start_s + abs(ramp.target_mps - speed) / ramp.accel_mps2
        t = min(reach, stop)
        to = ramp.target_mps if reach <= stop else scripted_speed_mps(t, v.initial_speed_mps, profile)
        add("accel" if ramp.target_mps > speed else "decel", ramp.start_s, t, speed, to)
        speed = to
    add("uniform", t, end_run, speed, speed)
    return phases


def steady_windows(scenario, vid: str, settle_s: float = SETTLE_S, from_s: float = 0.0):
    """Each phase of ``vid`` from ``settle_s`` after its start to its end, from ``from_s`` on."""
    out = []
    for ph in leader_phases(scenario, vid):
        a = max(ph.start_s + settle_s, from_s)
        if ph.end_s > a:
            out.append((a, ph.end_s))
    return out


def _run(name: str, overrides: list[str], out: Path) -> tuple[RunResult, dict]:
    scenario = load_scenario(name, overrides)
    result = run_inprocess(scenario)
    metrics = compute_metrics(result)
    write_run(result, metrics, out)
    return result, metrics


def _max_abs_jerk_in(result: RunResult, vid: str, windows) -> float:
    times = np.asarray(result.times_s)[1:]
    jerk = jerk_mps3(np.asarray(result.traces[vid].accel_mps2), result.scenario.step_s)
    mask = np.zeros_like(times, dtype=bool)
    for a, b in windows:
        mask |= (times >= a - 1e-9) & (times <= b + 1e-9)
    return float(np.abs(jerk[mask]).max())


def _at(result: RunResult, vid: str, t_s: float) -> tuple[float, float]:
    """(true gap, speed) of ``vid`` at ``t_s``."""
    k = int(round(t_s / result.scenario.step_s))
    return result.traces[vid].gap_m[k], result.traces[vid].speed_mps[k]


def _cavs(result: RunResult) -> list[str]:
    return list(result.scenario.platoon)


def claims_errors_below_idm(m_iadm: dict, m_idm: dict) -> list[Claim]:
    out = []
    p_ia, p_id = m_iadm["platoon"], m_idm["platoon"]
    for kind, label, table in (("speed_error", "speed", 3), ("gap_error", "gap", 4)):
        a1, a2, d1, d2 = (p_ia[f"{kind}_l1"], p_ia[f"{kind}_l2"], p_id[f"{kind}_l1"], p_id[f"{kind}_l2"])
        out.append(Claim(f"{kind}_below_idm", f"IADM {label} errors (l1, l2) are below IDM's (Table {table})",
                         f"IADM l1 {a1:.0f} vs IDM {d1:.0f}; l2 {a2:.1f} vs {d2:.1f}", a1 < d1 and a2 < d2))
    return out


def _jerks(m: dict) -> dict[str, float]:
    return {v: m["vehicles"][v]["max_abs_jerk_mps3"] for v in m["platoon"]["vehicles"]}


def claim_jerk_below_1(m: dict) -> Claim:
    jerks = _jerks(m)
    return Claim("jerk_below_1", "IADM jerk is below 1 m/s3 (from 20 s on) for every CAV",
                 "max |jerk| " + ", ".join(f"{v} {j:.3f}" for v, j in jerks.items()), max(jerks.values()) < 1.0)


def claim_jerk_largest_first(m: dict) -> Claim:
    jerks = _jerks(m)
    worst, first = max(jerks, key=jerks.get), m["platoon"]["vehicles"][0]
    return Claim("jerk_largest_first", "the first vehicle of the platoon shows the largest jerk",
                 f"largest at {worst} ({jerks[worst]:.3f} m/s3); first is {first}", worst == first)


def claim_no_jerk_in_steady_states(result: RunResult, settle_s: float = SETTLE_S) -> Claim:
    s = result.scenario
    wins = steady_windows(s, upstream_id(result), settle_s, s.metrics.jerk_from_s)
    steady = {v: _max_abs_jerk_in(result, v, wins) for v in _cavs(result)}
    return Claim("no_jerk_in_steady_states",
                 "IADM shows jerk only at changes of traffic state, none in uniform-speed or constant-"
                 f"acceleration states (|jerk| < {STEADY_JERK_TOL_MPS3} m/s3 in the upstream vehicle's "
                 f"steady periods from its profile, each entered {settle_s:g} s after it begins: "
                 f"{', '.join(f'{a:g}-{b:g}' for a, b in wins)} s)",
                 "max |jerk| there " + ", ".join(f"{v} {j:.3g}" for v, j in steady.items()),
                 max(steady.values()) < STEADY_JERK_TOL_MPS3)


def claim_string_stability(m: dict) -> Claim:
    ss = m["platoon"]["string_stability"]
    return Claim("string_stability", "IADM is string stable: the disturbance does not grow along the "
                 "platoon (peak speed-deviation ratio <= 1)",
                 "ratios " + ", ".join(f"{r:.3f}" for r in ss["speed_peak_ratio"]), ss["stable"])


def equilibrium_after(result: RunResult) -> tuple[float, dict[str, float]]:
    """The equilibrium the platoon should return to after the disturbance, from the scenario: the
    upstream vehicle's final profile speed and each CAV's dynamic-equilibrium gap s^0 + v dt
    (eqs. 23-28)."""
    s = result.scenario
    v_eq = leader_phases(s, upstream_id(result))[-1].speed_to_mps
    return v_eq, {v: s.vehicle(v).controller.standstill_gap_m + v_eq * s.step_s for v in _cavs(result)}


def claim_local_stability(result: RunResult) -> Claim:
    s = result.scenario
    t0 = s.metrics.stability_window_s[0] if s.metrics.stability_window_s else 0.0
    v_eq, g_eq = equilibrium_after(result)
    times = np.asarray(result.times_s)
    win = times >= t0 - 1e-9
    tail = times >= times[-1] - 2.0 + 1e-9
    rows, ok = [], True
    for v in _cavs(result):
        sp, gp = np.asarray(result.traces[v].speed_mps), np.asarray(result.traces[v].gap_m)
        dv, dg = np.abs(sp - v_eq), np.abs(gp - g_eq[v])
        pv, ev, pg, eg = dv[win].max(), dv[tail].max(), dg[win].max(), dg[tail].max()
        ok &= bool(ev <= LOCAL_DECAY * pv and eg <= LOCAL_DECAY * pg)
        rows.append(f"{v} speed {pv:.3f}->{ev:.2g} m/s, gap {pg:.2f}->{eg:.2f} m (gap {gp[win][0]:.2f} m "
                    f"at {t0:g} s, {gp[-1]:.2f} m at the end)")
    return Claim("local_stability", "IADM is locally stable: after the disturbance (from "
                 f"{t0:g} s) each CAV's speed and gap return to the equilibrium, v = {v_eq:g} m/s "
                 f"(the upstream vehicle's final speed) and s^0 + v dt = {next(iter(g_eq.values())):g} m "
                 f"(eqs. 23-28); the deviation in the last 2 s is at most {LOCAL_DECAY:.0%} of its peak",
                 f"|deviation| from {v_eq:g} m/s and the equilibrium gap, peak -> last 2 s: " + "; ".join(rows), ok)


def claim_static_equilibrium(result: RunResult, vid: str = "cav1") -> Claim:
    s0 = result.scenario.vehicle(vid).controller.standstill_gap_m
    gap_end, v_end = result.traces[vid].gap_m[-1], result.traces[vid].speed_mps[-1]
    return Claim("static_equilibrium", f"at a standstill the CAV keeps s0 = {s0} m (eqs. 18-22)",
                 f"final gap {gap_end:.3f} m at {v_end:.3g} m/s", abs(gap_end - s0) < 0.05 and v_end < 0.01)


def claim_dynamic_equilibrium(result: RunResult) -> Claim:
    s = result.scenario
    dt = s.step_s
    ends = [ph.end_s - dt for ph in leader_phases(s, upstream_id(result)) if ph.kind == "uniform" and ph.start_s > 0]
    eq = []
    for t in ends:
        for v in _cavs(result)[1:]:
            gap, speed = _at(result, v, t)
            eq.append((t, v, gap, s.vehicle(v).controller.standstill_gap_m + speed * dt))
    worst = max(eq, key=lambda e: abs(e[2] - e[3]))
    return Claim("dynamic_equilibrium", "in a uniform-speed state the gap is s0 + v dt (eqs. 23-28; "
                 f"within {EQUILIBRIUM_TOL_M} m at the ends of the upstream vehicle's uniform periods, "
                 f"t = {', '.join(f'{t:g}' for t in ends)} s)",
                 f"worst: {worst[1]} at {worst[0]:g} s gap {worst[2]:.2f} m vs {worst[3]:.2f} m",
                 all(abs(g - e) <= EQUILIBRIUM_TOL_M for _, _, g, e in eq))


def claim_free_road(result: RunResult, other_free_gap: RunResult, vid: str = "cav1") -> Claim:
    """Eqs. 3-4 and 10: with nothing ahead the CAV reaches v^freeflow and stays there (a -> 0), and
    its acceleration does not depend on s^fgap: ``other_free_gap`` is the same run with another
    ``fusion.free_gap`` (so another s^fgap), and must end at the same speed."""
    vf = result.scenario.vehicle(vid).controller.free_flow_speed_mps
    v_end, v_other = result.traces[vid].speed_mps[-1], other_free_gap.traces[vid].speed_mps[-1]
    a_end = result.traces[vid].accel_mps2[-2]
    ok = abs(v_end - vf) <= FREE_ROAD_TOL_MPS and abs(v_other - vf) <= FREE_ROAD_TOL_MPS
    return Claim("free_road", f"on a free road the CAV reaches the free-flow speed {vf:g} m/s and its "
                 f"acceleration goes to 0 (eqs. 3-4), whatever s^fgap (eq. 10): within {FREE_ROAD_TOL_MPS:g} "
                 f"m/s at the end, with s^fgap = min and max of the ranges",
                 f"final speed {vf:g} - {vf - v_end:.3g} m/s (a {a_end:.2g} m/s2); with the other s^fgap "
                 f"{vf:g} - {vf - v_other:.3g} m/s", ok)


def claim_no_collision(metrics: dict[str, dict]) -> Claim:
    col = {k: m["platoon"]["collisions"] for k, m in metrics.items()}
    return Claim("no_collision", "IADM keeps a positive gap: no collision",
                 ", ".join(f"{k} {c}" for k, c in col.items()), all(c == 0 for c in col.values()))


def check_claims(runs: dict[str, tuple[RunResult, dict]]) -> list[Claim]:
    (ia, mia), (_, mid) = runs["iadm"], runs["idm"]
    (pa, mpa) = runs["iadm_perturbation"]
    return [
        *claims_errors_below_idm(mia, mid),
        claim_jerk_below_1(mia),
        claim_jerk_largest_first(mia),
        claim_no_jerk_in_steady_states(ia),
        claim_string_stability(mpa),
        claim_local_stability(pa),
        claim_static_equilibrium(runs["stop"][0]),
        claim_dynamic_equilibrium(ia),
        claim_free_road(runs["free_road"][0], runs["free_road_max_range"][0]),
        claim_no_collision({k: runs[k][1] for k in ("iadm", "iadm_perturbation", "stop")}),
    ]


def tables(runs) -> dict:
    out = {}
    for kind in ("speed_error", "gap_error"):
        ours = {m: {n: runs[m][1]["platoon"][f"{kind}_{n}"] for n in ("l1", "l2")} for m in ("iadm", "idm")}
        out[kind] = {
            "ours": ours,
            "paper": PAPER_TABLES[kind],
            "ratio_iadm_idm": {n: ours["iadm"][n] / ours["idm"][n] for n in ("l1", "l2")},
            "paper_ratio_iadm_idm": {
                n: PAPER_TABLES[kind]["iadm"][n] / PAPER_TABLES[kind]["idm"][n] for n in ("l1", "l2")
            },
        }
    return out


def render_markdown(tab: dict, claims: list[Claim], variants: dict, figures: list[str]) -> str:
    lines = ["# The paper's case study, reproduced", "",
             "IADM vs IDM on `paper-platoon` (Table 1, our reconstruction of the upstream profile) and "
             "`paper-perturbation`, the model as written (docs/model.md). Errors over the platoon's "
             "followers relative to the platoon leader (eqs. 33-34).", ""]
    for kind, title in (("speed_error", "Table 3: speed error"), ("gap_error", "Table 4: gap error")):
        t = tab[kind]
        lines += [f"## {title}", "", "| model | l1 (ours) | l1 (paper) | l2 (ours) | l2 (paper) |",
                  "|---|---|---|---|---|"]
        for m in ("iadm", "idm"):
            lines.append(f"| {m.upper()} | {t['ours'][m]['l1']:.0f} | {t['paper'][m]['l1']:.0f} | "
                         f"{t['ours'][m]['l2']:.1f} | {t['paper'][m]['l2']:.0f} |")
        r, pr = t["ratio_iadm_idm"], t["paper_ratio_iadm_idm"]
        lines += [f"| IADM/IDM | {r['l1']:.3f} | {pr['l1']:.3f} | {r['l2']:.3f} | {pr['l2']:.3f} |", ""]
    lines += ["## The paper's claims", "", "| id | claim | measured | verdict |", "|---|---|---|---|"]
    lines += [f"| `{c.id}` | {c.claim} | {c.measured} | {'holds' if c.holds else '**fails**'} |"
              for c in claims]
    lines += ["", "## Alternative readings (IADM on paper-platoon)", "",
              "| variant | speed l1 | speed l2 | gap l1 | gap l2 | min gap (m) | max jerk (m/s3) |",
              "|---|---|---|---|---|---|---|"]
    for name, p in variants.items():
        lines.append(f"| {name} | {p['speed_error_l1']:.0f} | {p['speed_error_l2']:.1f} | "
                     f"{p['gap_error_l1']:.0f} | {p['gap_error_l2']:.1f} | {p['min_gap_m']:.2f} | "
                     f"{p['max_abs_jerk_mps3']:.3f} |")
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def _search(grid: str) -> dict:
    from testbed.studies.readings import GRIDS, search_readings

    return search_readings(PAPER_TABLES, GRIDS[grid])


def run_paper(out: Path, readings: str | None = None, *, quiet: bool = False) -> int:
    """``readings``: None, or the grid of ``testbed.studies.readings`` to search ('full' or 'small');
    ``quiet``: no progress line (none is shown either when stderr is not a terminal)."""
    from testbed.progress import StepsProgress

    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    specs = {
        "iadm": ("paper-platoon", []), "idm": ("paper-platoon", IDM),
        "iadm_perturbation": ("paper-perturbation", []), "idm_perturbation": ("paper-perturbation", IDM),
        "stop": ("stop", []), "free_road": ("free-road", []),
        "free_road_max_range": ("free-road", ["vehicles.*.fusion.free_gap=max_range"]),
    }
    progress = StepsProgress("testbed paper", len(specs) + len(VARIANTS) + 1 + bool(readings), quiet=quiet)

    def step(name: str, work):
        progress.start(name)
        done = work()
        progress.done()
        return done

    try:
        runs, variants = {}, {}
        for key, (name, ov) in specs.items():  # each lambda is called at once, inside its turn of the loop
            runs[key] = step(key, lambda: _run(name, ov, out / "runs" / key))  # noqa: B023
        for name, ov in VARIANTS.items():
            run_dir = out / "runs" / f"variant-{name}"
            variants[name] = step(f"variant {name}", lambda: _run("paper-platoon", ov, run_dir))[1]["platoon"]  # noqa: B023
        claims = check_claims(runs)
        tab = tables(runs)
        from testbed.studies.figures import paper_figures

        figures = step("figures", lambda: paper_figures({k: r for k, (r, _) in runs.items()}, out))
        res = step(f"readings ({readings} grid)", lambda: _search(readings)) if readings else None
    finally:
        progress.close()
    doc = {"tables": tab, "claims": [asdict(c) for c in claims], "variants": variants, "figures": figures}
    md = render_markdown(tab, claims, variants, figures)
    if res is not None:
        from testbed.studies.readings import READINGS_KEPT, render_readings

        doc["readings"] = res.pop("readings")[:READINGS_KEPT]
        doc["readings_search"] = {**res, "grid": readings}
        md += "\n".join(render_readings({**res, "readings": doc["readings"]})) + "\n"
        best = doc["readings"][0]
        print(f"readings: nearest {best['distance']:.3f} (mean relative error), default "
              f"{res['default']['distance']:.3f} (rank {res['default_rank'] + 1} of {res['scored']}); "
              f"{res['runs']} runs in {res['wall_s']:.0f} s")
    write_json(doc, out / "paper.json")
    (out / "paper.md").write_text(md, encoding="utf-8")
    for c in claims:
        print(f"{'holds' if c.holds else 'FAILS':5}  {c.id}: {c.measured}")
    t3 = tab["speed_error"]["ours"]
    print(f"Table 3 (ours): IADM l1 {t3['iadm']['l1']:.0f} l2 {t3['iadm']['l2']:.1f}; "
          f"IDM l1 {t3['idm']['l1']:.0f} l2 {t3['idm']['l2']:.1f}")
    print(f"paper: {out / 'paper.md'} ({time.perf_counter() - started:.1f} s)")
    sys.stdout.flush()
    return 0

