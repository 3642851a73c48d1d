"""The report of a sweep (``report.md`` + PNG plots, a generated text of the findings), docs/sweeps.md.

Split from testbed/studies/sweep.py, which runs the sweep and calls ``write_report`` with the summary.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from testbed.common.rundir import write_text_atomic
from testbed.studies.sweep_spec import (DEFINITIONS, Z95, HeatmapSpec, LineSpec, OverviewSpec, SweepSpec,
                                        label_text, wilson_interval)


@dataclass(frozen=True)
class PlotMetric:
    label: str
    lower_is_better: bool


PLOT_METRICS = {
    "collision_rate": PlotMetric("collision rate", True),
    "speed_error_l1": PlotMetric("speed error l1 (m/s)", True),
    "speed_error_l2": PlotMetric("speed error l2 (m/s)", True),
    "gap_error_l1": PlotMetric("gap error l1 (m)", True),
    "min_gap_m": PlotMetric("min gap (m)", False),
    "max_abs_jerk_mps3": PlotMetric("max |jerk| (m/s3)", True),
    "sensor_fallback_share": PlotMetric("share of time on sensor fallback", True),
    "ttc_below_3s_s": PlotMetric("time with TTC < 3 s (vehicle-s)", True),
    "max_speed_peak_ratio": PlotMetric("largest peak speed deviation ratio", True),
    "string_stable_rate": PlotMetric("string-stable share of runs", False),
    "detection_tpr": PlotMetric("detection TPR (trust)", False),
    "detection_fpr": PlotMetric("detection FPR (trust)", True),
    "time_to_detect_s": PlotMetric("time to detect (s)", True),
}
FINDINGS_METRICS = ("collision_rate", "speed_error_l1", "min_gap_m", "ttc_below_3s_s", "max_speed_peak_ratio",
                    "max_abs_jerk_mps3", "sensor_fallback_share")


def metric_value(cs: dict, name: str) -> tuple[float | None, float | None, float | None]:
    """(value, 95 % low, 95 % high) of one cell summary: Wilson for rates, mean +- z s/sqrt(n)."""
    if name == "collision_rate":
        c = cs["collision_rate"]
        return c["value"], c["ci95"][0], c["ci95"][1]
    if name == "string_stable_rate":
        v, n = cs["string_stable_rate"], cs["runs"]
        if v is None:
            return None, None, None
        lo, hi = wilson_interval(round(v * n), n)
        return v, lo, hi
    m = cs[name]
    if m.get("mean") is None:
        return None, None, None
    half = Z95 * m["std"] / math.sqrt(m["n"]) if m["n"] > 1 else 0.0
    return m["mean"], m["mean"] - half, m["mean"] + half


def _fmt(x: float | None) -> str:
    if x is None:
        return "n/a"
    if x == 0:
        return "0"
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) >= 1:
        return f"{x:.2f}"
    return f"{x:.3g}"


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def report_layout(spec: SweepSpec, dims: dict[str, list]) -> tuple[str | None, HeatmapSpec | None, LineSpec | None]:
    """The compared dimension, the heatmap and the line plot: the sweep's own, else chosen."""
    r = spec.report
    compare = r.compare
    if compare is None:
        paths = {(g.name or g.path): g.path for g in spec.grid}
        compare = next((d for d in dims if paths.get(d, "").endswith("controller.model")), None)
    numeric = [d for d, vals in dims.items() if len(vals) > 1 and all(_is_number(v) for v in vals)]
    heat = r.heatmap
    if heat is None and len(numeric) >= 2:
        heat = HeatmapSpec(x=numeric[1], y=numeric[0])
    line = r.line
    if line is None and numeric:
        line = LineSpec(x=numeric[0], hue=compare if compare != numeric[0] else None)
    return compare, heat, line


def check_report(spec: SweepSpec, dims: list[str]) -> list[str]:
    problems = []
    r = spec.report
    for where, names in (("report.heatmap", [r.heatmap.x, r.heatmap.y] if r.heatmap else []),
                         ("report.line", [r.line.x] + ([r.line.hue] if r.line and r.line.hue else [])
                          if r.line else []),
                         ("report.compare", [r.compare] if r.compare else [])):
        for name in names:
            if name not in dims:
                problems.append(f"{where}: no dimension {name!r} (dimensions: {', '.join(dims)})")
    if r.overview is not None:
        if r.overview.x not in dims:
            problems.append(f"report.overview: no dimension {r.overview.x!r} (dimensions: {', '.join(dims)})")
        paths = [g.path for g in spec.grid]
        if r.compare is None and not any(p.endswith("controller.model") for p in paths):
            problems.append("report.overview: needs report.compare (no dimension sets controller.model)")
        elif r.overview.x == (r.compare or next((g.name or g.path for g in spec.grid
                                                 if g.path.endswith("controller.model")), None)):
            problems.append("report.overview: x is the compared dimension")
    for where, spec_part in (("report.heatmap.metrics", r.heatmap), ("report.line.metrics", r.line),
                             ("report.overview.metrics", r.overview)):
        for m in (spec_part.metrics if spec_part else []):
            if m not in PLOT_METRICS:
                problems.append(f"{where}: unknown metric {m!r} (allowed: {', '.join(PLOT_METRICS)})")
    for m in r.side_by_side or []:
        if m not in PLOT_METRICS:
            problems.append(f"report.side_by_side: unknown metric {m!r} (allowed: {', '.join(PLOT_METRICS)})")
    if r.side_by_side and r.compare is None and not any(g.path.endswith("controller.model") for g in spec.grid):
        problems.append("report.side_by_side: needs report.compare (no dimension sets controller.model)")
    return problems


def side_by_side_text(metrics: list[str], summaries: list[dict], dims: dict[str, list], compare: str) -> list[str]:
    """One markdown table: a row per combination of the other dimensions, per metric a column for each
    value of ``compare`` (mean, or the rate, of the cell; n/a where a cell has no such statistic)."""
    others = [d for d in dims if d != compare]
    values = dims[compare]
    table = _lookup(summaries)
    head = others + [f"{PLOT_METRICS[m].label} {compare}={v}" for m in metrics for v in values]
    text = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for combo in itertools.product(*(dims[d] for d in others)):
        labels = dict(zip(others, combo))
        cells = [_find(table, {**labels, compare: v}) for v in values]
        if all(c is None for c in cells):
            continue
        row = [str(x) for x in combo]
        for m in metrics:
            for c in cells:
                row.append("n/a" if c is None or m not in c else _fmt(metric_value(c, m)[0]))
        text.append("| " + " | ".join(row) + " |")
    return text


def _facets(dims: dict[str, list], used: list[str], max_files: int = 8):
    """(row dim, col dim, [fixed labels of each file]) for the dims not in ``used``."""
    rest = [d for d in dims if d not in used and len(dims[d]) > 0]
    row = rest[0] if rest else None
    col = rest[1] if len(rest) > 1 else None
    extra = rest[2:]
    files = [dict(zip(extra, combo)) for combo in itertools.product(*(dims[d] for d in extra))]
    return row, col, files[:max_files]


def _lookup(summaries: list[dict]) -> dict[tuple, dict]:
    return {tuple(sorted((k, json.dumps(v)) for k, v in cs["labels"].items())): cs for cs in summaries}


def _find(table, labels: dict) -> dict | None:
    return table.get(tuple(sorted((k, json.dumps(v)) for k, v in labels.items())))


def _plot_heatmaps(heat: HeatmapSpec, dims, summaries, out: Path, plt) -> list[str]:
    table = _lookup(summaries)
    row, col, files = _facets(dims, [heat.x, heat.y])
    rows_v = dims[row] if row else [None]
    cols_v = dims[col] if col else [None]
    names = []
    for metric in heat.metrics:
        for fixed in files:
            fig, axes = plt.subplots(len(rows_v), len(cols_v), squeeze=False,
                                     figsize=(3.4 * len(cols_v) + 1.2, 2.9 * len(rows_v) + 0.6))
            grids = []
            for i, rv in enumerate(rows_v):
                for j, cv in enumerate(cols_v):
                    m = np.full((len(dims[heat.y]), len(dims[heat.x])), np.nan)
                    for a, yv in enumerate(dims[heat.y]):
                        for b, xv in enumerate(dims[heat.x]):
                            labels = {**fixed, heat.x: xv, heat.y: yv}
                            if row:
                                labels[row] = rv
                            if col:
                                labels[col] = cv
                            cs = _find(table, labels)
                            v = metric_value(cs, metric)[0] if cs else None
                            m[a, b] = np.nan if v is None else v
                    grids.append((i, j, rv, cv, m))
            finite = np.concatenate([g[4][np.isfinite(g[4])] for g in grids] + [np.zeros(0)])
            vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
            if vmax <= vmin:
                vmax = vmin + (1.0 if vmin == 0 else abs(vmin) * 0.01)
            for i, j, rv, cv, m in grids:
                ax = axes[i][j]
                im = ax.imshow(m, origin="lower", aspect="auto", vmin=vmin, vmax=vmax, cmap="viridis")
                ax.set_xticks(range(len(dims[heat.x])), [str(v) for v in dims[heat.x]])
                ax.set_yticks(range(len(dims[heat.y])), [str(v) for v in dims[heat.y]])
                ax.set_xlabel(heat.x)
                ax.set_ylabel(heat.y)
                title = ", ".join(f"{d}={v}" for d, v in ((row, rv), (col, cv)) if d)
                ax.set_title(title or metric, fontsize=9)
                for a in range(m.shape[0]):
                    for b in range(m.shape[1]):
                        if np.isfinite(m[a, b]):
                            light = (m[a, b] - vmin) / (vmax - vmin) > 0.6
                            ax.text(b, a, _fmt(float(m[a, b])), ha="center", va="center", fontsize=7,
                                    color="black" if light else "white")
                        else:
                            ax.text(b, a, "skipped", ha="center", va="center", fontsize=6, color="grey")
            fig.colorbar(im, ax=axes, shrink=0.8, label=PLOT_METRICS[metric].label)
            suffix = "".join(f"_{k}-{v}" for k, v in fixed.items())
            fig.suptitle(f"{PLOT_METRICS[metric].label}" + (f" ({label_text(fixed)})" if fixed else ""))
            name = _safe_name(f"heatmap_{metric}{suffix}.png")
            fig.savefig(out / name, dpi=90)
            plt.close(fig)
            names.append(name)
    return names


def _safe_name(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name)


def _plot_lines(line: LineSpec, dims, summaries, out: Path, plt) -> list[str]:
    table = _lookup(summaries)
    used = [line.x] + ([line.hue] if line.hue else [])
    row, col, files = _facets(dims, used)
    rows_v = dims[row] if row else [None]
    cols_v = dims[col] if col else [None]
    hues = dims[line.hue] if line.hue else [None]
    xs = dims[line.x]
    names = []
    for metric in line.metrics:
        for fixed in files:
            fig, axes = plt.subplots(len(rows_v), len(cols_v), squeeze=False, sharex=True, sharey=True,
                                     figsize=(3.4 * len(cols_v) + 0.8, 2.6 * len(rows_v) + 0.8))
            for i, rv in enumerate(rows_v):
                for j, cv in enumerate(cols_v):
                    ax = axes[i][j]
                    for h in hues:
                        pts = []
                        for xv in xs:
                            labels = {**fixed, line.x: xv}
                            for d, v in ((line.hue, h), (row, rv), (col, cv)):
                                if d:
                                    labels[d] = v
                            cs = _find(table, labels)
                            val = metric_value(cs, metric) if cs else (None, None, None)
                            if val[0] is not None:
                                pts.append((float(xv), *val))
                        if not pts:
                            continue
                        pts.sort()
                        x, v, lo, hi = (np.array(a, dtype=float) for a in zip(*pts))
                        ax.plot(x, v, marker="o", ms=3, label=str(h) if h is not None else metric)
                        ax.fill_between(x, lo, hi, alpha=0.25)
                    title = ", ".join(f"{d}={v}" for d, v in ((row, rv), (col, cv)) if d)
                    ax.set_title(title, fontsize=9)
                    ax.grid(alpha=0.3)
                    if i == len(rows_v) - 1:
                        ax.set_xlabel(line.x)
                    if j == 0:
                        ax.set_ylabel(PLOT_METRICS[metric].label, fontsize=8)
            handles, labels_ = axes[0][0].get_legend_handles_labels()
            if handles:
                fig.legend(handles, labels_, loc="upper right", title=line.hue)
            fig.suptitle(f"{PLOT_METRICS[metric].label}: mean with 95 % band"
                         + (f" ({label_text(fixed)})" if fixed else ""))
            suffix = "".join(f"_{k}-{v}" for k, v in fixed.items())
            name = _safe_name(f"line_{metric}_vs_{line.x}{suffix}.png")
            fig.savefig(out / name, dpi=90)
            plt.close(fig)
            names.append(name)
    return names


def overview_table(overview: OverviewSpec, compare: str, dims: dict[str, list], pooled: list[dict]) -> list[dict]:
    """The overview figure's data: per metric, per value of ``compare``, per ``x`` the pooled value
    with its 95 % interval and the runs and cells behind it (points without a value left out)."""
    table = _lookup(pooled)
    rows = []
    for metric in overview.metrics:
        for h in dims[compare]:
            for xv in dims[overview.x]:
                cs = _find(table, {compare: h, overview.x: xv})
                if cs is None:
                    continue
                v, lo, hi = metric_value(cs, metric)
                if v is None:
                    continue
                rows.append({"metric": metric, compare: h, overview.x: xv, "value": v, "ci95_low": lo,
                             "ci95_high": hi, "runs": cs["runs"], "cells": cs["cells"]})
    return rows


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()} for r in rows)
    return buf.getvalue()


def _plot_overview(overview: OverviewSpec, compare: str, rows: list[dict], over: list[str], out: Path,
                   plt) -> tuple[str, str]:
    """One panel per metric, one line per value of ``compare``; drawn from ``rows`` alone, which
    are written beside it as CSV."""
    base = _safe_name(f"overview_{compare}_vs_{overview.x}")
    n = len(overview.metrics)
    ncols = min(n, 2)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, squeeze=False, sharex=True, figsize=(5.2 * ncols, 3.4 * nrows + 0.6))
    for k, metric in enumerate(overview.metrics):
        ax = axes[k // ncols][k % ncols]
        hues = list(dict.fromkeys(r[compare] for r in rows if r["metric"] == metric))
        for h in hues:
            pts = sorted((float(r[overview.x]), r["value"], r["ci95_low"], r["ci95_high"]) for r in rows
                         if r["metric"] == metric and r[compare] == h)
            x, v, lo, hi = (np.array(a, dtype=float) for a in zip(*pts))
            ax.plot(x, v, marker="o", ms=3, label=str(h))
            ax.fill_between(x, lo, hi, alpha=0.2)
        if metric == "max_speed_peak_ratio":
            ax.axhline(1.0, color="grey", lw=0.8, ls="--")  # above 1 the disturbance grows
        ax.set_title(PLOT_METRICS[metric].label, fontsize=10)
        ax.set_ylabel(PLOT_METRICS[metric].label, fontsize=8)
        ax.grid(alpha=0.3)
        if k // ncols == nrows - 1:
            ax.set_xlabel(overview.x)
    for k in range(n, nrows * ncols):
        axes[k // ncols][k % ncols].set_visible(False)
    handles, labels_ = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels_, loc="upper right", title=compare)
    fig.suptitle(f"{compare} against {overview.x}: mean with 95 % band, runs pooled over "
                 + (", ".join(over) if over else "nothing"), fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.9, 0.95))
    fig.savefig(out / f"{base}.png", dpi=90)
    plt.close(fig)
    write_text_atomic(out / f"{base}.csv", _csv(rows))
    return f"{base}.png", f"{base}.csv"


def _overview_text(overview: OverviewSpec, compare: str, dims: dict[str, list], rows: list[dict],
                   over: list[str]) -> list[str]:
    """The overview's numbers as one markdown table per metric (rows: compared values, columns: x)."""
    text = []
    xs = dims[overview.x]
    by = {(r["metric"], json.dumps(r[compare]), json.dumps(r[overview.x])): r for r in rows}
    for metric in overview.metrics:
        text += [f"**{PLOT_METRICS[metric].label}** (mean [95 %]; runs pooled over {', '.join(over)})", "",
                 f"| {compare} | " + " | ".join(f"{overview.x}={x}" for x in xs) + " |",
                 "|" + "---|" * (len(xs) + 1)]
        for h in dims[compare]:
            cells = []
            for x in xs:
                r = by.get((metric, json.dumps(h), json.dumps(x)))
                cells.append("n/a" if r is None else
                             f"{_fmt(r['value'])} [{_fmt(r['ci95_low'])}, {_fmt(r['ci95_high'])}]")
            text.append(f"| {h} | " + " | ".join(cells) + " |")
        text.append("")
    counts = {}
    for r in rows:
        counts.setdefault(r[overview.x], set()).add((r["runs"], r["cells"]))
    text.append("Runs (cells) per point: " + "; ".join(
        f"{overview.x}={x}: " + ", ".join(f"{n} ({c})" for n, c in sorted(counts[x])) for x in xs if x in counts)
        + ".")
    return text


def _pairs(summaries: list[dict], compare: str, a: Any, b: Any):
    """Cells of ``a`` and ``b`` that agree on every other dimension."""
    table = _lookup(summaries)
    for cs in summaries:
        if cs["labels"].get(compare) != a:
            continue
        other = _find(table, {**cs["labels"], compare: b})
        if other is not None:
            yield cs, other


def _others(labels: dict, compare: str) -> str:
    return ", ".join(f"{k}={v}" for k, v in labels.items() if k != compare)


def findings(summaries: list[dict], dims: dict[str, list], compare: str | None,
             skipped: list[dict]) -> list[str]:
    """Short generated text: what the numbers show, whichever way they point."""
    lines: list[str] = []
    runs = sum(cs["runs"] for cs in summaries)
    collided = sum(cs["collision_rate"]["collided_runs"] for cs in summaries)
    lines.append(f"{runs} runs in {len(summaries)} cells; {collided} runs had a platoon collision"
                 + (f"; {len(skipped)} cells were skipped as infeasible "
                    f"(e.g. {label_text(skipped[0]['labels'])}: {skipped[0]['problems'][0]})"
                    if skipped else "") + ".")
    if compare:
        lines.extend(_per_value_text(summaries, dims, compare))
    if compare and len(dims.get(compare, [])) >= 2:
        a = dims[compare][0]
        for b in dims[compare][1:]:
            lines.extend(_compare_text(summaries, compare, a, b))
    numeric = [d for d, vals in dims.items() if len(vals) > 1 and all(_is_number(v) for v in vals)]
    groups = dims.get(compare, [None]) if compare else [None]
    for d in numeric:
        for metric in ("speed_error_l1", "collision_rate", "min_gap_m", "ttc_below_3s_s", "max_speed_peak_ratio",
                       "max_abs_jerk_mps3", "sensor_fallback_share"):
            parts = []
            for g in groups:
                means = []
                for v in (dims[d][0], dims[d][-1]):
                    vals = [metric_value(cs, metric)[0] for cs in summaries if cs["labels"][d] == v
                            and (g is None or cs["labels"][compare] == g)]
                    vals = [x for x in vals if x is not None]
                    means.append(float(np.mean(vals)) if vals else None)
                if None not in means:
                    parts.append(f"{g + ' ' if isinstance(g, str) else ''}{_fmt(means[0])} -> {_fmt(means[1])}")
            if parts:
                lines.append(f"{PLOT_METRICS[metric].label} from {d}={dims[d][0]} to {d}={dims[d][-1]} "
                             f"(mean over the other dimensions): " + "; ".join(parts) + ".")
    lines.extend(_identical_text(summaries, dims))
    worst = max(summaries, key=lambda cs: (metric_value(cs, "sensor_fallback_share")[0] or 0.0), default=None)
    if worst is not None and (metric_value(worst, "sensor_fallback_share")[0] or 0) > 0:
        lines.append(f"The largest share of time on sensor fallback, "
                     f"{_fmt(metric_value(worst, 'sensor_fallback_share')[0])}, is at "
                     f"{label_text(worst['labels'])}.")
    return lines


def _per_value_text(summaries: list[dict], dims: dict[str, list], compare: str) -> list[str]:
    """Per value of the compared dimension: its collisions (how many cells, the worst) and its
    string stability, whichever way they point."""
    out = []
    for v in dims.get(compare, []):
        own = [cs for cs in summaries if cs["labels"].get(compare) == v]
        if not own:
            continue
        runs = sum(cs["runs"] for cs in own)
        collided = sum(cs["collision_rate"]["collided_runs"] for cs in own)
        bad = [cs for cs in own if cs["collision_rate"]["collided_runs"] > 0]
        text = f"**{v}**: {collided} of {runs} runs collided"
        if bad:
            worst = max(bad, key=lambda cs: cs["collision_rate"]["value"])
            text += (f", in {len(bad)} of {len(own)} cells; the most at {_others(worst['labels'], compare)}: "
                     f"{worst['collision_rate']['collided_runs']} of {worst['runs']} runs")
        n_stable = sum(round(cs["string_stable_rate"] * cs["runs"]) for cs in own
                       if cs["string_stable_rate"] is not None)
        text += f". String stable in {n_stable} of {runs} runs"
        ratios = [cs["max_speed_peak_ratio"]["max"] for cs in own if cs["max_speed_peak_ratio"]["max"] is not None]
        if ratios:
            worst = max(own, key=lambda cs: cs["max_speed_peak_ratio"]["max"] or -math.inf)
            text += (f"; the largest peak speed deviation ratio is {_fmt(max(ratios))} "
                     f"(at {_others(worst['labels'], compare)})")
        unbounded = sum(cs["max_speed_peak_ratio"]["unbounded_runs"] for cs in own)
        if unbounded:
            text += f"; {unbounded} runs have a ratio over a zero peak (unbounded)"
        out.append(text + ".")
    return out


def _identical_text(summaries: list[dict], dims: dict[str, list]) -> list[str]:
    """Values of a dimension that change nothing: every paired cell has the same statistics."""
    out = []
    keys = ("collision_rate", "min_gap_m", "speed_error_l1", "speed_error_l2", "max_abs_jerk_mps3",
            "sensor_fallback_share", "ttc_below_3s_s", "max_speed_peak_ratio")
    for d, values in dims.items():
        for a, b in itertools.pairwise(values):
            pairs = list(_pairs(summaries, d, a, b))
            if pairs and all(all(ca[k] == cb[k] for k in keys) for ca, cb in pairs):
                out.append(f"{d}={a} and {d}={b} give identical results in all {len(pairs)} paired cells "
                           "(the cells that exist for both values).")
    return out


def _compare_text(summaries, compare, a, b) -> list[str]:
    out = []
    pairs = list(_pairs(summaries, compare, a, b))
    if not pairs:
        return [f"No cells of {compare}={a} and {compare}={b} can be paired."]
    for metric in FINDINGS_METRICS:
        pm = PLOT_METRICS[metric]
        a_better, b_better, equal, a_sig, b_sig = [], [], 0, 0, 0
        for ca, cb in pairs:
            va, la, ha = metric_value(ca, metric)
            vb, lb, hb = metric_value(cb, metric)
            if va is None or vb is None:
                continue
            if va == vb:
                equal += 1
                continue
            a_wins = (va < vb) == pm.lower_is_better
            disjoint = ha < lb or hb < la
            (a_better if a_wins else b_better).append((ca, cb, va, vb))
            if disjoint:
                if a_wins:
                    a_sig += 1
                else:
                    b_sig += 1
        n = len(a_better) + len(b_better) + equal
        if n == 0:
            continue
        direction = "lower" if pm.lower_is_better else "higher"
        text = (f"**{pm.label}** ({direction} is better): {a} is better in {len(a_better)} of {n} paired "
                f"cells ({a_sig} with disjoint 95 % intervals), {b} in {len(b_better)} ({b_sig} disjoint)"
                + (f", equal in {equal}" if equal else "") + ".")
        if b_better:
            ca, cb, va, vb = max(b_better, key=lambda t: abs(t[2] - t[3]))
            text += (f" {a} is NOT better in {len(b_better)} cells; the widest gap is at "
                     f"{_others(ca['labels'], compare)}: {_fmt(va)} vs {_fmt(vb)}.")
        mean_a = np.mean([metric_value(ca, metric)[0] for ca, _ in pairs
                          if metric_value(ca, metric)[0] is not None] or [np.nan])
        mean_b = np.mean([metric_value(cb, metric)[0] for _, cb in pairs
                          if metric_value(cb, metric)[0] is not None] or [np.nan])
        text += f" Mean over the paired cells: {a} {_fmt(float(mean_a))}, {b} {_fmt(float(mean_b))}."
        out.append(text)
    return out


class _Figures:
    """pyplot's ``subplots`` and ``close`` without pyplot: a ``matplotlib.figure.Figure`` of no
    backend (``savefig`` draws PNG with Agg). So a report drawn inside a notebook (``testbed.sweep``,
    docs/api.md) neither switches the kernel's backend to Agg nor shows its figures there."""

    FIGURE_KW = ("figsize", "dpi", "layout", "constrained_layout")

    @classmethod
    def subplots(cls, nrows: int = 1, ncols: int = 1, **kw):
        from matplotlib.figure import Figure

        fig = Figure(**{k: kw.pop(k) for k in cls.FIGURE_KW if k in kw})
        return fig, fig.subplots(nrows, ncols, **kw)

    @staticmethod
    def close(fig) -> None:
        """Nothing to do: no pyplot keeps the figure."""


def write_report(spec: SweepSpec, summary: dict, out: Path, *, run_s: float, computed_cells: int) -> None:
    """report.md and its PNG files (matplotlib figures outside pyplot: ``_Figures``)."""
    plt = _Figures
    dims, summaries = summary["dims"], summary["cells"]
    compare, heat, line = report_layout(spec, dims)
    for old in out.glob("*.png"):
        old.unlink()
    heat_png = _plot_heatmaps(heat, dims, summaries, out, plt) if heat and summaries else []
    line_png = _plot_lines(line, dims, summaries, out, plt) if line and summaries else []
    for old in out.glob("overview_*.csv"):
        old.unlink()
    pooled = summary.get("pooled")
    overview = spec.report.overview if pooled and compare else None
    over_rows = overview_table(overview, compare, dims, pooled["cells"]) if overview else []
    over_files = _plot_overview(overview, compare, over_rows, pooled["over"], out, plt) if over_rows else None
    text = [f"# Sweep `{spec.name}`", ""]
    if spec.description:
        text += [spec.description.strip(), ""]
    text += [(f"Base scenario `{summary['scenario']}`, engine `{summary['engine']}`, "
              f"{summary['runs']} runs ({len(summaries)} cells x {len(summary['seeds'])} seeds); "
              f"{computed_cells} cells computed in this invocation, {run_s:.1f} s before the report."),
             "", "Dimensions: " + "; ".join(f"`{d}` = {', '.join(str(v) for v in vals)}"
                                           for d, vals in dims.items()) + ".", "",
             "## Findings", ""]
    text += [f"- {line_}" for line_ in findings(summaries, dims, compare, summary["skipped"])]
    if over_files:
        png, data = over_files
        text += ["", "## Overview", "",
                 (f"Each metric against `{overview.x}`, one line per `{compare}`, the runs of "
                  f"{', '.join(f'`{d}`' for d in pooled['over'])} pooled (the statistics of the pooled "
                  f"runs, as for a cell); the numbers drawn are in [{data}]({data})."), "",
                 f"![{png}]({png})", ""]
        text += _overview_text(overview, compare, dims, over_rows, pooled["over"])
    side = spec.report.side_by_side
    if side and compare:
        text += ["", f"## Side by side: `{compare}`", "",
                 f"Per cell of the other dimensions, each metric for every value of `{compare}` (cell means; "
                 "rates for the collision rate; n/a: the cell has no such statistic).", ""]
        text += side_by_side_text(side, summaries, dims, compare)
    if heat_png:
        text += ["", "## Heatmaps", "", (f"`{heat.y}` (rows) x `{heat.x}` (columns); the colour scale is "
                                         "shared by the panels of one figure."), ""]
        text += [f"![{name}]({name})" for name in heat_png]
    if line_png:
        text += ["", "## Line plots", "", ("Mean per cell with its 95 % band (Wilson for rates, "
                                           "mean +- 1.96 s / sqrt(n) otherwise)."), ""]
        text += [f"![{name}]({name})" for name in line_png]
    text += ["", "## Cells", "",
             "| " + " | ".join(dims) + " | collision rate [95 %] | speed error l1 mean (std) "
             "| min gap p05 / p50 (m) | TTC < 3 s mean (vehicle-s) | max peak ratio | max jerk (m/s3) "
             "| sensor share |",
             "|" + "---|" * (len(dims) + 7)]
    for cs in summaries:
        cr = cs["collision_rate"]
        se = cs["speed_error_l1"]
        mg = cs["min_gap_m"]
        text.append("| " + " | ".join(str(cs["labels"][d]) for d in dims)
                    + f" | {_fmt(cr['value'])} [{_fmt(cr['ci95'][0])}, {_fmt(cr['ci95'][1])}]"
                    + f" | {_fmt(se['mean'])} ({_fmt(se['std'])}) | {_fmt(mg['p05'])} / {_fmt(mg['p50'])}"
                    + f" | {_fmt(cs['ttc_below_3s_s']['mean'])} | {_fmt(cs['max_speed_peak_ratio']['max'])}"
                    + f" | {_fmt(cs['max_abs_jerk_mps3']['max'])} | {_fmt(cs['sensor_fallback_share']['mean'])} |")
    if summary["skipped"]:
        text += ["", "## Skipped (infeasible) cells", ""]
        text += [f"- {label_text(c['labels'])}: {'; '.join(c['problems'])}" for c in summary["skipped"]]
    definitions = summary.get("definitions", DEFINITIONS)
    text += ["", "Definitions: " + "; ".join(f"`{k}`: {v}" for k, v in definitions.items()) + ".", ""]
    write_text_atomic(out / "report.md", "\n".join(text))
