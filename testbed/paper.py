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

from testbed.engine import RunResult, run_inprocess
from testbed.metrics import compute_metrics, jerk_mps3
from testbed.rundir import write_json, write_run
from testbed.scenario import load_scenario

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
# Windows inside the upstream vehicle's steady states (uniform speed or constant acceleration),
# away from the transitions, where the paper says IADM shows no jerk.
STEADY_WINDOWS_S = ((25.0, 38.0), (55.0, 78.0), (85.0, 98.0), (115.0, 128.0), (165.0, 198.0))
STEADY_JERK_TOL_MPS3 = 0.05
EQUILIBRIUM_TIMES_S = (79.9, 129.9, 199.9)  # ends of the 25, 15 and 20 m/s uniform states
EQUILIBRIUM_TOL_M = 0.5


@dataclass(frozen=True)
class Claim:
    id: str
    claim: str  # the paper's words, short
    measured: str
    holds: bool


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
        mask |= (times >= a) & (times <= b)
    return float(np.abs(jerk[mask]).max())


def _gap_at(result: RunResult, vid: str, t_s: float) -> tuple[float, float]:
    """(true gap, speed) of ``vid`` at ``t_s``."""
    k = int(round(t_s / result.scenario.step_s))
    return result.traces[vid].gap_m[k], result.traces[vid].speed_mps[k]


def check_claims(runs: dict[str, tuple[RunResult, dict]]) -> list[Claim]:
    (ia, mia), (_, mid) = runs["iadm"], runs["idm"]
    (pa, mpa) = runs["iadm_perturbation"]
    (st, _), (fr, _) = runs["stop"], runs["free_road"]
    cavs = mia["platoon"]["vehicles"]
    claims: list[Claim] = []
    p_ia, p_id = mia["platoon"], mid["platoon"]
    for kind, label in (("speed_error", "speed"), ("gap_error", "gap")):
        a1, a2, d1, d2 = (p_ia[f"{kind}_l1"], p_ia[f"{kind}_l2"], p_id[f"{kind}_l1"], p_id[f"{kind}_l2"])
        claims.append(Claim(
            f"{kind}_below_idm", f"IADM {label} errors (l1, l2) are below IDM's (Table {3 if label == 'speed' else 4})",
            f"IADM l1 {a1:.0f} vs IDM {d1:.0f}; l2 {a2:.1f} vs {d2:.1f}", a1 < d1 and a2 < d2))
    jerks = {v: mia["vehicles"][v]["max_abs_jerk_mps3"] for v in cavs}
    worst = max(jerks, key=jerks.get)
    claims.append(Claim("jerk_below_1", "IADM jerk is below 1 m/s3 (from 20 s on) for every CAV",
                        "max |jerk| " + ", ".join(f"{v} {j:.3f}" for v, j in jerks.items()),
                        max(jerks.values()) < 1.0))
    claims.append(Claim("jerk_largest_first", "the first vehicle of the platoon shows the largest jerk",
                        f"largest at {worst} ({jerks[worst]:.3f} m/s3); first is {cavs[0]}",
                        worst == cavs[0]))
    steady = {v: _max_abs_jerk_in(ia, v, STEADY_WINDOWS_S) for v in cavs}
    claims.append(Claim("no_jerk_in_steady_states",
                        "IADM shows jerk only at changes of traffic state, none in uniform-speed or "
                        f"constant-acceleration states (|jerk| < {STEADY_JERK_TOL_MPS3} m/s3 in "
                        f"{', '.join(f'{a:g}-{b:g}' for a, b in STEADY_WINDOWS_S)} s)",
                        "max |jerk| there " + ", ".join(f"{v} {j:.3g}" for v, j in steady.items()),
                        max(steady.values()) < STEADY_JERK_TOL_MPS3))
    ss = mpa["platoon"]["string_stability"]
    claims.append(Claim("string_stability", "IADM is string stable: the disturbance does not grow "
                        "along the platoon (peak speed-deviation ratio <= 1)",
                        "ratios " + ", ".join(f"{r:.3f}" for r in ss["speed_peak_ratio"]), ss["stable"]))
    local = []
    times = np.asarray(pa.times_s)
    win = (times >= 150) & (times <= 200)
    for v in cavs:
        dev = np.abs(np.asarray(pa.traces[v].speed_mps)[win] - 20.0)
        local.append((v, float(dev.max()), float(dev[-20:].max())))
    claims.append(Claim("local_stability", "IADM is locally stable: speed fluctuations after the "
                        "disturbance decay (last 2 s below 5 % of the peak)",
                        "peak -> last 2 s: " + ", ".join(f"{v} {p:.3f}->{e:.4f}" for v, p, e in local),
                        all(e <= 0.05 * p for _, p, e in local)))
    s0 = st.scenario.vehicle("cav1").controller.standstill_gap_m
    gap_end, v_end = st.traces["cav1"].gap_m[-1], st.traces["cav1"].speed_mps[-1]
    claims.append(Claim("static_equilibrium", f"at a standstill the CAV keeps s0 = {s0} m (eqs. 18-22)",
                        f"final gap {gap_end:.3f} m at {v_end:.3g} m/s",
                        abs(gap_end - s0) < 0.05 and v_end < 0.01))
    dt = ia.scenario.step_s
    eq = []
    for t in EQUILIBRIUM_TIMES_S:
        for v in cavs[1:]:
            gap, speed = _gap_at(ia, v, t)
            eq.append((t, v, gap, s0 + speed * dt))
    worst_eq = max(eq, key=lambda e: abs(e[2] - e[3]))
    claims.append(Claim("dynamic_equilibrium", "in a uniform-speed state the gap is s0 + v dt "
                        f"(eqs. 23-28; within {EQUILIBRIUM_TOL_M} m at t = "
                        f"{', '.join(map(str, EQUILIBRIUM_TIMES_S))} s)",
                        f"worst: {worst_eq[1]} at {worst_eq[0]} s gap {worst_eq[2]:.2f} m vs "
                        f"{worst_eq[3]:.2f} m", all(abs(g - e) <= EQUILIBRIUM_TOL_M for _, _, g, e in eq)))
    vf = fr.scenario.vehicle("cav1").controller.free_flow_speed_mps
    v_free = fr.traces["cav1"].speed_mps[-1]
    claims.append(Claim("free_road", f"on a free road the CAV reaches the free-flow speed {vf} m/s (eq. 4)",
                        f"final speed {v_free:.4f} m/s", abs(v_free - vf) < 0.01))
    col = {k: m["platoon"]["collisions"] for k, (_, m) in runs.items()}
    claims.append(Claim("no_collision", "IADM keeps a positive gap: no collision",
                        ", ".join(f"{k} {c}" for k, c in col.items() if k.startswith("iadm") or k in ("stop",)),
                        all(c == 0 for k, c in col.items() if k.startswith("iadm") or k == "stop")))
    return claims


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


def run_paper(out: Path) -> int:
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    specs = {
        "iadm": ("paper-platoon", []), "idm": ("paper-platoon", IDM),
        "iadm_perturbation": ("paper-perturbation", []), "idm_perturbation": ("paper-perturbation", IDM),
        "stop": ("stop", []), "free_road": ("free-road", []),
    }
    runs = {key: _run(name, ov, out / "runs" / key) for key, (name, ov) in specs.items()}
    variants = {
        name: _run("paper-platoon", ov, out / "runs" / f"variant-{name}")[1]["platoon"]
        for name, ov in VARIANTS.items()
    }
    claims = check_claims(runs)
    tab = tables(runs)
    from testbed.figures import paper_figures

    figures = paper_figures({k: r for k, (r, _) in runs.items()}, out)
    write_json({"tables": tab, "claims": [asdict(c) for c in claims], "variants": variants,
                "figures": figures}, out / "paper.json")
    (out / "paper.md").write_text(render_markdown(tab, claims, variants, figures), encoding="utf-8")
    for c in claims:
        print(f"{'holds' if c.holds else 'FAILS':5}  {c.id}: {c.measured}")
    t3 = tab["speed_error"]["ours"]
    print(f"Table 3 (ours): IADM l1 {t3['iadm']['l1']:.0f} l2 {t3['iadm']['l2']:.1f}; "
          f"IDM l1 {t3['idm']['l1']:.0f} l2 {t3['idm']['l2']:.1f}")
    print(f"paper: {out / 'paper.md'} ({time.perf_counter() - started:.1f} s)")
    sys.stdout.flush()
    return 0

