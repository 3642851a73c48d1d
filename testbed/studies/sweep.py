"""Sweeps: a base scenario x a grid of overrides x seeds; resumable; results.csv, summary.json, report.md.

``testbed sweep SWEEP.yaml`` (docs/sweeps.md) expands the sweep into *cells* (one combination of
override values) and *runs* (a cell on one seed), runs them in chunks of cells on the local cores
(``concurrent.futures`` with spawned processes) or on a Dask cluster, with the batch engine by
default (``testbed.engines.batch``: the replicas of a chunk are stepped together as arrays), and writes

* ``cells/<cell>.json``: the finished runs of one cell, written atomically as soon as its chunk is
  done; a re-run of the same sweep into the same folder skips every cell found there;
* ``results.csv``: one row per run: the cell, its labels, the seed and the metrics of
  ``metrics.json`` flattened (``timing`` and ``mode`` left out, so the file is the same whatever
  executor or engine produced it);
* ``metrics.parquet`` and ``links.parquet``: the same runs as tidy tables (testbed/common/tables.py,
  docs/recording.md "Tables"): one row per run x (vehicle x) metric, one per run x link; the
  statistics below and the report are computed from ``metrics.parquet``;
* ``summary.json``: per cell, the collision rate with its Wilson 95 % interval, min-gap quantiles,
  speed-error l1/l2 mean and spread, max jerk and the share of time on sensor fallback;
* ``report.md`` with heatmaps and line plots (PNG files beside it) and a generated text of findings.

Exit status: 0 ok, 1 failed or interrupted (re-run to resume), 2 bad input.
"""

from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from testbed.config.scenario import (
    LINK_FIELDS,
    Scenario,
    ScenarioError,
    apply_override,
    coerced_values,
    read_raw,
    scenario_from_raw,
    vehicle_specs,
)
from testbed.common.rundir import write_text_atomic
from testbed.common.tables import LINKS_FILE, METRICS_FILE, flatten, param_column
from testbed.config.yamlsource import LocatedError, builtins, read_mapping
from testbed.studies.sweep_report import check_report, report_layout, write_report
from testbed.studies.sweep_spec import DEFINITIONS, DETECTION_DEFINITIONS, SweepSpec, label_text, wilson_interval

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
ENGINES = ("batch", "inprocess")
# the largest default chunk: the batch engine's cost per run falls with the replicas stepped
# together (numpy's per-call overhead is per step, not per replica) down to ~400-500 of
# paper-perturbation (docs/performance.md, "sweep"); a chunk of 512 runs takes ~0.8 GB
MAX_RUNS_PER_CHUNK = 512
MIN_GAP_QUANTILES = (("min", 0.0), ("p05", 5.0), ("p50", 50.0), ("p95", 95.0), ("max", 100.0))



class SweepError(LocatedError):
    """A sweep that cannot run; ``problems`` are 'entry: what is wrong' lines, ``where`` the file
    and line of each where known (``lines()`` for a person)."""


def builtin_sweeps() -> list[str]:
    return builtins("sweeps")


def _loc(loc: tuple) -> str:
    out = ""
    for item in loc:
        if isinstance(item, int):
            out += f"[{item}]"
        else:
            out += ("." if out else "") + str(item)
    return (out or "sweep").replace("cases", "list")


def _normalise_grid(raw: dict) -> None:
    """``{PATH: [values]}`` grid entries are short for ``{path: PATH, values: [values]}``."""
    grid = raw.get("grid")
    if isinstance(grid, list):
        for i, entry in enumerate(grid):
            if isinstance(entry, dict) and len(entry) == 1 and not set(entry) & {"path", "values", "name"}:
                (path, values), = entry.items()
                grid[i] = {"path": path, "values": values}


def read_sweep(source: str | dict, *, grid: dict[str, list] | None = None,
               seeds: int | list[int] | None = None) -> tuple[SweepSpec, Path | None]:
    """The validated sweep spec of a file, a built-in sweep name or a sweep given as a mapping (the
    YAML's content), and the file's folder (None for a built-in or a mapping).

    ``grid`` ({dimension name: values}) replaces those dimensions' values, ``seeds`` the seeds
    (``reduce_sweep``). ``SweepError`` problems name the file and the line (testbed/config/yamlsource.py)."""
    if isinstance(source, dict):
        raw = json.loads(json.dumps(source))  # a copy, in plain JSON kinds as from YAML
        return _validate_sweep(reduce_sweep(raw, grid, seeds)), None
    raw, folder, src = read_mapping(source, "sweep", SweepError, subdir="sweeps")
    try:
        return _validate_sweep(reduce_sweep(raw, grid, seeds)), folder
    except SweepError as exc:
        raise SweepError(exc.problems, src.locate(exc.problems)) from None


def reduce_sweep(raw: dict, grid: dict[str, list] | None, seeds: int | list[int] | None) -> dict:
    """The raw sweep with the values of the dimensions named in ``grid`` (a grid entry's name, or
    its path where it has none; ``penetration``) replaced, and its seeds replaced by ``seeds``."""
    if grid:
        _normalise_grid(raw)
        entries = raw.get("grid") if isinstance(raw.get("grid"), list) else []
        names = {(e.get("name") or e.get("path")): e for e in entries if isinstance(e, dict)}
        if raw.get("penetration") is not None:
            names.setdefault("penetration", None)
        for name, values in grid.items():
            if name not in names:
                raise SweepError([f"grid: no dimension {name!r} in sweep {raw.get('name')!r} "
                                  f"(its dimensions: {', '.join(map(str, names)) or 'none'})"])
            if names[name] is None:
                raw["penetration"] = list(values)
            elif isinstance(names[name].get("labels"), list) and all(v in names[name]["labels"] for v in values):
                entry = names[name]  # values chosen by their labels
                picked = [entry["labels"].index(v) for v in values]
                entry["values"] = [entry["values"][j] for j in picked]
                entry["labels"] = [entry["labels"][j] for j in picked]
            else:
                names[name]["values"] = list(values)
                names[name].pop("labels", None)
    if seeds is not None:
        raw["seeds"] = seeds if isinstance(seeds, int) else list(seeds)
    return raw


def _validate_sweep(raw: dict) -> SweepSpec:
    _normalise_grid(raw)
    try:
        spec = SweepSpec.model_validate(raw)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            msg = "unknown field (not allowed here)" if err["type"] == "extra_forbidden" else err["msg"]
            msg = msg.removeprefix("Value error, ")
            if ("input" in err and not isinstance(err["input"], (dict, list)) and err["type"] != "extra_forbidden"
                    and err["type"] != "value_error"):
                msg = f"{msg} (got {err['input']!r})"
            loc = tuple(x for x in err["loc"] if x not in ("int", "list[int]", "list[constrained-int]"))
            problems.append(f"{_loc(loc)}: {msg}")
        raise SweepError(sorted(set(problems), key=problems.index)) from None
    coerced = coerced_values(raw, spec.model_dump(by_alias=True))
    if coerced:
        raise SweepError([f"{_loc(loc)}: {what}" for loc, what in coerced])
    if not spec.grid and not spec.cases:
        raise SweepError(["grid: empty: give at least one grid entry (or a non-empty list)"])
    return spec


# ---------------------------------------------------------------- expansion into cells
@dataclass(frozen=True)
class Entry:
    """Where an override comes from, for error messages: 'grid[2]', 'list[0]', 'set', 'penetration'."""

    where: str
    path: str
    index: int | None = None  # the value's index in its entry


@dataclass
class Cell:
    labels: dict[str, Any]
    overrides: list[tuple[Entry, Any]]
    raw: dict | None = None
    scenario: Scenario | None = None
    problems: list[str] = field(default_factory=list)
    cell_id: str = ""
    folder: str | None = None  # the base scenario's folder (relative files)
    seeds: list[int] = field(default_factory=list)


def _dims(spec: SweepSpec) -> list[tuple[str, list[tuple[list[tuple[Entry, Any]], Any]]]]:
    """The sweep's dimensions: (name, [(overrides of that choice, label value)])."""
    dims = []
    used: set[str] = set()
    for i, g in enumerate(spec.grid):
        name = g.name or g.path
        if name in used:
            raise SweepError([f"grid[{i}].name: dimension {name!r} is used twice (give a distinct name)"])
        used.add(name)
        labels = g.labels or g.values
        dims.append((name, [([(Entry(f"grid[{i}]", g.path, j), v)], label)
                            for j, (v, label) in enumerate(zip(g.values, labels))]))
    if spec.cases:
        dims.append(("case", [([(Entry(f"list[{i}]", p, 0), v) for p, v in case.items()], i)
                              for i, case in enumerate(spec.cases)]))
    if spec.penetration is not None:
        dims.append(("penetration", [([(Entry("penetration", "penetration", j), p)], p)
                                     for j, p in enumerate(spec.penetration)]))
    return dims


def _value_text(value: Any) -> str:
    """A YAML text that ``apply_override``'s parser reads back as ``value``."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10**9, allow_unicode=True).strip()
    if text.endswith("\n..."):
        text = text[:-4].strip()
    elif text.endswith("..."):
        text = text[:-3].strip()
    return text


def _apply(raw: dict, entry: Entry, value: Any, notes: list[str]) -> dict:
    if entry.path == "penetration":
        return _set_penetration(raw, value)
    text = _value_text(value)
    if yaml.safe_load(text) != value:
        raise ScenarioError([f"{entry.path}: value {value!r} cannot be written as an override"])
    return apply_override(raw, f"{entry.path}={text}", notes)


def _set_penetration(raw: dict, share: float) -> dict:
    """Connect the first round(share x n) CAVs (in the order listed), disconnect the others."""
    if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0.0 <= share <= 1.0:
        raise ScenarioError([f"penetration: a share of connected CAVs in [0, 1], got {share!r}"])
    out = copy.deepcopy(raw)
    cavs = [v for v in out.get("vehicles", []) if isinstance(v, dict) and v.get("role") == "cav"]
    keep = math.floor(share * len(cavs) + 0.5)
    for i, v in enumerate(cavs):
        v["connected"] = i < keep
    return out


def _norm_path(path: str) -> list[str]:
    parts = path.split(".")
    if len(parts) > 1 and parts[0] == "channel" and parts[1] in LINK_FIELDS:
        parts.insert(1, "default")
    return parts


def _related(entry_path: str, problem: str, ids: list[str]) -> bool:
    """Does a scenario problem ('a.b.c: message') concern the field an entry sets?"""
    loc = problem.split(":", 1)[0].strip().split(" ")[0]
    a, b = _norm_path(entry_path), _norm_path(loc)
    if entry_path == "penetration":
        return b[:1] == ["penetration"] or (b[:1] == ["vehicles"] and len(b) > 2 and b[2] in ("connected", "v2x"))
    n = min(len(a), len(b))
    for x, y in zip(a[:n], b[:n]):
        if x != y and not (x == "*" and y in ids) and not (y == "*" and x in ids):
            return False
    return True


def _path_problem(problem: str) -> bool:
    return ("unknown field" in problem or "no item with id" in problem or "cannot descend" in problem
            or "parent is not a mapping" in problem or "empty component" in problem)


def expand(spec: SweepSpec, folder: Path | None) -> tuple[list[Cell], list[Cell], list[str], str]:
    """Every cell validated: (runnable cells, skipped infeasible cells, notes, base scenario name).

    Raises SweepError naming the entry for an unknown path, a bad value or (with
    ``infeasible: error``) an infeasible combination."""
    source = spec.scenario
    if folder is not None and (folder / source).is_file():
        source = str(folder / source)
    try:
        base_raw, base_folder = read_raw(source)
    except ScenarioError as exc:
        raise SweepError([f"scenario: {p}" for p in exc.lines()]) from None
    base_name = str(base_raw.get("name", source))
    ids = [str(v.get("id")) for v in base_raw.get("vehicles", []) if isinstance(v, dict)]
    set_entries = [(Entry("set", p, None), v) for p, v in spec.set.items()]
    dims = _dims(spec)
    notes: list[str] = []
    cells: list[Cell] = []
    for combo in itertools.product(*(choices for _, choices in dims)):
        labels = {name: label for (name, _), (_, label) in zip(dims, combo)}
        overrides = set_entries + [o for choice, _ in combo for o in choice]
        cell = Cell(labels, overrides)
        raw = base_raw
        try:
            for entry, value in overrides:
                raw = _apply(raw, entry, value, notes)
            cell.raw = raw
            cell.scenario = scenario_from_raw(raw, base_folder)
        except ScenarioError as exc:
            cell.problems = exc.problems
        cells.append(cell)
    _check_cells(spec, cells, dims, ids, base_name)
    ok = [c for c in cells if not c.problems]
    skipped = [c for c in cells if c.problems]
    for c in ok:
        c.cell_id = cell_id(c.scenario, spec.seed_list)
        c.folder = str(base_folder) if base_folder is not None else None
        c.seeds = spec.seed_list
    return ok, skipped, sorted(set(notes), key=notes.index), base_name


def _check_cells(spec, cells: list[Cell], dims, ids: list[str], base_name: str) -> None:
    """Turn cell problems into errors naming the entry; what is left is an infeasible combination."""
    errors: list[str] = []
    everywhere = set.intersection(*(set(c.problems) for c in cells)) if cells else set()
    for problem in sorted(everywhere):
        if _path_problem(problem):
            continue
        related = [(e, v) for e, v in cells[0].overrides if _related(e.path, problem, ids)]
        if not related:
            errors.append(f"scenario {base_name} with set: {problem} (in every cell)")
            continue
        e, v = related[-1]
        if e.where == "set":
            errors.append(f"set.{e.path}: {v!r}: {problem}")
        elif e.where.startswith("list"):
            errors.append(f"{e.where}.{e.path}: {v!r}: {problem}")
        else:
            errors.append(f"{e.where}.values[{e.index}]: {v!r}: {problem}")
    failing_values: dict[tuple[str, int], list[bool]] = {}
    for c in cells:
        for e, _ in c.overrides:
            if e.index is not None:
                hit = any(_related(e.path, p, ids) for p in c.problems if p not in everywhere)
                failing_values.setdefault((e.where, e.index), []).append(hit)
    always = {key for key, fails in failing_values.items() if all(fails)}
    for c in cells:
        for problem in c.problems:
            if problem in everywhere and not _path_problem(problem):
                continue
            related = [(e, v) for e, v in c.overrides if _related(e.path, problem, ids)]
            if _path_problem(problem):
                where = related[-1][0] if related else None
                if where is not None:
                    errors.append(f"{where.where}.path: no field {where.path!r} in scenario {base_name} "
                                  f"({problem})" if where.where.startswith("grid")
                                  else f"{where.where}.{where.path}: no such field in scenario "
                                       f"{base_name} ({problem})")
                else:
                    errors.append(f"cell {label_text(c.labels)}: {problem}")
                continue
            bad = [(e, v) for e, v in related if (e.where, e.index) in always]
            for e, v in bad[-1:]:
                if e.where.startswith("list"):
                    errors.append(f"{e.where}.{e.path}: {v!r}: {problem}")
                else:
                    errors.append(f"{e.where}.values[{e.index}]: {v!r}: {problem}")
            if not bad and spec.infeasible == "error":
                errors.append(f"cell {label_text(c.labels)}: infeasible combination: {problem} "
                              "(set 'infeasible: skip' to leave such cells out)")
    if errors:
        raise SweepError(sorted(set(errors), key=errors.index))


def cell_id(s: Scenario, seeds: list[int]) -> str:
    """A stable id of a cell: its fully resolved scenario (seed aside) and its seeds."""
    data = s.model_dump(mode="json")
    data.pop("seed", None)
    text = json.dumps({"scenario": data, "seeds": seeds}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


# ---------------------------------------------------------------- running (in the workers)
def sensor_fallback_share(s: Scenario, metrics: dict) -> float | None:
    """Share of the decision time of the platoon's V2X-equipped vehicles spent on the sensor."""
    specs = {v.id: v for v in vehicle_specs(s)}
    vids = [v for v in s.platoon if specs[v].v2x is not None and specs[v].role != "scripted"]
    total = sum(sum(metrics["vehicles"][v]["time_by_source_s"].values()) for v in vids)
    sensor = sum(metrics["vehicles"][v]["time_by_source_s"]["sensor"] for v in vids)
    return sensor / total if total > 0 else None


def run_chunk(cells: list[dict], engine: str) -> list[dict]:
    """Run the cells of one chunk (every seed of each); returns {cell_id, rows} per cell.

    This is what a worker process (or a Dask worker) runs: pure computation, no file I/O."""
    from testbed.engines.batch import run_batch, unbatchable
    from testbed.engines.inprocess import run_inprocess
    from testbed.common.metrics import compute_metrics_many, platoon_ttc_exposure_s, worst_peak_ratio

    scenarios, owners = [], []
    for i, c in enumerate(cells):
        folder = Path(c["folder"]) if c["folder"] else None
        base = scenario_from_raw(c["raw"], folder)
        for seed in c["seeds"]:
            scenarios.append(base.model_copy(update={"seed": seed}))
            owners.append(i)
    if engine == "batch" and not any(unbatchable(s) for s in scenarios):
        results = run_batch(scenarios, record_internals=False, lists=False)
    else:  # attackers and detection run in process (the batch engine does not step them)
        results = [run_inprocess(s) for s in scenarios]
    out = [{"cell_id": c["cell_id"], "rows": []} for c in cells]
    for s, res, i, metrics in zip(scenarios, results, owners, compute_metrics_many(results)):
        row = {"seed": s.seed, **flatten({k: v for k, v in metrics.items() if k not in ("mode", "timing")})}
        row["sensor_fallback_share"] = sensor_fallback_share(s, metrics)
        row["ttc_below_3s_s"] = platoon_ttc_exposure_s(res)
        row["max_speed_peak_ratio"] = worst_peak_ratio(metrics["platoon"]["string_stability"]["speed_peak_ratio"])
        out[i]["rows"].append(row)
    return out


def chunks(cells: list[Cell], runs_per_chunk: int) -> list[list[Cell]]:
    """Cells grouped by layout (so a chunk is one array batch), then cut into chunks."""
    from testbed.engines.batch import layout_key

    groups: dict[tuple, list[Cell]] = {}
    for c in cells:
        groups.setdefault(layout_key(c.scenario), []).append(c)
    out = []
    for group in groups.values():
        part: list[Cell] = []
        runs = 0
        for c in group:
            part.append(c)
            runs += len(c.seeds)
            if runs >= runs_per_chunk:
                out.append(part)
                part, runs = [], 0
        if part:
            out.append(part)
    return out


def _payload(cells: list[Cell]) -> list[dict]:
    return [{"cell_id": c.cell_id, "raw": c.raw, "folder": c.folder, "seeds": c.seeds} for c in cells]


# ---------------------------------------------------------------- executors
class LocalExecutor:
    """Chunks over spawned processes (``jobs`` of them); ``jobs=1`` runs them in this process."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs

    def run(self, work: list[list[dict]], engine: str, done) -> None:
        if self.jobs <= 1 or len(work) <= 1:
            for payload in work:
                done(run_chunk(payload, engine))
            return
        pool = ProcessPoolExecutor(max_workers=min(self.jobs, len(work)), mp_context=get_context("spawn"))
        try:
            pending = {pool.submit(run_chunk, payload, engine) for payload in work}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    done(fut.result())
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Chunks on a Dask distributed cluster: an existing scheduler, or a local one on 127.0.0.1."""

    def __init__(self, address: str | None = None, local_workers: int | None = None) -> None:
        self.address, self.local_workers = address, local_workers

    def run(self, work: list[list[dict]], engine: str, done) -> None:
        try:
            from distributed import Client, LocalCluster, as_completed
        except ImportError:
            raise SweepError(["--dask: needs the dask extra: pip install -e '.[dask]'"]) from None
        cluster = None
        if self.local_workers is not None:
            # every listener on loopback: the scheduler's HTTP routes (it opens them even with the
            # dashboard off) on a free port, no dashboard, workers and nannies on 127.0.0.1
            cluster = LocalCluster(n_workers=self.local_workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None, worker_dashboard_address=None,
                                   scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"})
        try:
            with Client(cluster if cluster is not None else self.address) as client:
                futures = [client.submit(run_chunk, payload, engine, pure=False) for payload in work]
                try:
                    for fut in as_completed(futures):
                        done(fut.result())
                finally:
                    client.cancel(futures)
        finally:
            if cluster is not None:
                cluster.close()


# ---------------------------------------------------------------- results on disk
def _load_cell(path: Path, c: Cell) -> list[dict] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if data.get("cell_id") != c.cell_id or [r.get("seed") for r in data.get("rows", [])] != c.seeds:
        return None
    return data["rows"]


def _csv_text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_results_csv(cells: list[Cell], rows_by_cell: dict[str, list[dict]], dims: list[str], path: Path):
    columns: dict[str, None] = {}
    for c in cells:
        for row in rows_by_cell[c.cell_id]:
            for key in row:
                if key != "seed":
                    columns.setdefault(key, None)
    header = ["cell", *dims, "seed", *columns]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    # _csv_text by exact type (one dict look-up per value); any other type through _csv_text itself
    fast = {float: float.__repr__, str: str, int: int.__repr__, type(None): lambda _: "",
            bool: lambda b: "true" if b else "false"}
    get = fast.get
    for c in cells:
        labels = [_csv_text(c.labels[d]) for d in dims]
        for row in rows_by_cell[c.cell_id]:
            values = [row.get(k) for k in columns]
            w.writerow([c.cell_id, *labels, row["seed"], *((get(type(v)) or _csv_text)(v) for v in values)])
    write_text_atomic(path, buf.getvalue())


def _table_runs(cells: list[Cell], rows_by_cell: dict[str, list[dict]], dims: list[str]):
    """(key columns, flat row) per run: cell_id, one column per dimension (``param_column``), seed."""
    return [({"cell_id": c.cell_id, **{param_column(d): c.labels[d] for d in dims}, "seed": row["seed"]}, row)
            for c in cells for row in rows_by_cell[c.cell_id]]


def write_tables(cells: list[Cell], rows_by_cell: dict[str, list[dict]], dims: list[str], out: Path) -> None:
    """metrics.parquet and links.parquet of every run (no per-run trajectories: a sweep's workers
    keep no per-step lists)."""
    from testbed.common.tables import links_table, metrics_table, write_parquet

    runs, keys = _table_runs(cells, rows_by_cell, dims), ["cell_id", *map(param_column, dims), "seed"]
    write_parquet(metrics_table(runs, keys=keys), out / METRICS_FILE)
    write_parquet(links_table(runs, keys=keys), out / LINKS_FILE)


def read_rows(path: Path, cells: list[Cell]) -> dict[str, list[dict]]:
    """Each cell's runs as metric rows ({"seed", flat metric key: value}) read back from the sweep's
    metrics.parquet, in the cell's seed order."""
    import pyarrow.parquet as pq

    from testbed.common.tables import read_metric_rows

    if not cells:
        return {}
    table = pq.read_table(path)
    keys = [c for c in table.column_names if c not in ("vehicle", "metric", "value", "unit")]
    i_cell, i_seed = keys.index("cell_id"), keys.index("seed")
    by_run = {(run[i_cell], run[i_seed]): row for run, row in read_metric_rows(table).items()}
    return {c.cell_id: [{"seed": seed, **by_run.get((c.cell_id, seed), {})} for seed in c.seeds] for c in cells}


# ---------------------------------------------------------------- summary statistics
def _mean_std(values: list[float]) -> dict[str, float | None]:
    vals = np.asarray([v for v in values if v is not None], dtype=float)
    if vals.size == 0:
        return {"mean": None, "std": None, "n": 0}
    std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
    return {"mean": float(vals.mean()), "std": std, "n": int(vals.size)}


def cell_summary(c: Cell, rows: list[dict]) -> dict:
    n = len(rows)
    collided = sum(1 for r in rows if (r.get("platoon.collisions") or 0) > 0)
    gaps = np.asarray([r["platoon.min_gap_m"] for r in rows if r.get("platoon.min_gap_m") is not None])
    quant = ({k: float(np.percentile(gaps, q)) for k, q in MIN_GAP_QUANTILES} if gaps.size
             else {k: None for k, _ in MIN_GAP_QUANTILES})
    jerk = [r.get("platoon.max_abs_jerk_mps3") for r in rows]
    jerk = [j for j in jerk if j is not None]
    stable = [r.get("platoon.string_stability.stable") for r in rows]
    ratios = [r["max_speed_peak_ratio"] for r in rows if r.get("max_speed_peak_ratio") is not None]
    return {
        "cell": c.cell_id,
        "labels": c.labels,
        "overrides": {e.path: v for e, v in c.overrides},
        "runs": n,
        "collision_rate": {"value": collided / n if n else None, "ci95": list(wilson_interval(collided, n)),
                           "collided_runs": collided},
        "min_gap_m": {**quant, **_mean_std(gaps.tolist())},
        "speed_error_l1": _mean_std([r.get("platoon.speed_error_l1") for r in rows]),
        "speed_error_l2": _mean_std([r.get("platoon.speed_error_l2") for r in rows]),
        "gap_error_l1": _mean_std([r.get("platoon.gap_error_l1") for r in rows]),
        "max_abs_jerk_mps3": {"max": max(jerk) if jerk else None, **_mean_std(jerk)},
        "sensor_fallback_share": _mean_std([r.get("sensor_fallback_share") for r in rows]),
        "ttc_below_3s_s": _mean_std([r.get("ttc_below_3s_s") for r in rows]),
        "max_speed_peak_ratio": {"max": max(ratios) if ratios else None, **_mean_std(ratios),
                                 "unbounded_runs": sum(1 for r in rows if "max_speed_peak_ratio" in r
                                                    and r["max_speed_peak_ratio"] is None)},
        "string_stable_rate": (sum(1 for s in stable if s) / n) if n else None,
        **detection_summary(rows),
    }


TTD_PREFIX = "misbehaviour.total.trust.time_to_detect_s."


def detection_summary(rows: list[dict]) -> dict:
    """The detection statistics of ``DETECTION_DEFINITIONS`` ({} when no run has detection metrics)."""
    if not any("misbehaviour.total.trust.tp" in r for r in rows):
        return {}
    ttd, undetected = [], 0
    for r in rows:
        times = [v for k, v in r.items() if k.startswith(TTD_PREFIX)]
        if any(t is None for t in times):
            undetected += 1
        elif times:
            ttd.append(max(times))
    return {"detection_tpr": _mean_std([r.get("misbehaviour.total.trust.tpr") for r in rows]),
            "detection_fpr": _mean_std([r.get("misbehaviour.total.trust.fpr") for r in rows]),
            "time_to_detect_s": {**_mean_std(ttd), "undetected_runs": undetected}}


def pooled_summaries(cells: list[Cell], rows_by_cell: dict[str, list[dict]], by: list[str]) -> list[dict]:
    """``cell_summary`` of the runs of every cell that shares the values of ``by``, one per combination
    (in cell order), labelled by ``by`` alone, with the count of cells pooled."""
    groups: dict[str, tuple[dict, list[Cell]]] = {}
    for c in cells:
        labels = {d: c.labels[d] for d in by}
        groups.setdefault(json.dumps(labels), (labels, []))[1].append(c)
    out = []
    for labels, members in groups.values():
        rows = [r for c in members for r in rows_by_cell[c.cell_id]]
        cs = cell_summary(Cell(labels, []), rows)
        del cs["cell"], cs["overrides"]
        out.append({**cs, "cells": len(members)})
    return out


# ---------------------------------------------------------------- the command
@dataclass
class SweepOutcome:
    status: int
    out: Path
    computed_cells: int = 0
    wall_s: float = 0.0


def run_sweep(source: str | dict, out: Path | None = None, *, jobs: int | None = None, engine: str = "batch",
              executor=None, quiet: bool = False, runs_per_chunk: int | None = None,
              grid: dict[str, list] | None = None, seeds: int | list[int] | None = None) -> SweepOutcome:
    """Validate, expand, run what is not done yet, write the outputs. SweepError on bad input.

    ``source``, ``grid`` and ``seeds`` as ``read_sweep``; ``out`` None: ``runs/sweep-<name>``, or
    with ``grid`` or ``seeds``, ``runs/sweep-<name>-<digest of them>`` (``default_sweep_out``)."""
    started = time.perf_counter()
    if engine not in ENGINES:
        raise SweepError([f"--engine: {engine!r}: allowed {', '.join(ENGINES)}"])
    spec, folder = read_sweep(source, grid=grid, seeds=seeds)
    cells, skipped, notes, base_name = expand(spec, folder)
    problems = check_report(spec, [dim for dim, _ in _dims(spec)])
    if problems:
        raise SweepError(problems)
    seeds = spec.seed_list
    out = Path(out) if out is not None else default_sweep_out(spec.name, grid, seeds)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    log = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr))
    for note in notes:
        log(f"note: {note}")
    rows_by_cell: dict[str, list[dict]] = {}
    for c in cells:
        rows = _load_cell(out / "cells" / f"{c.cell_id}.json", c)
        if rows is not None:
            rows_by_cell[c.cell_id] = rows
    todo = [c for c in cells if c.cell_id not in rows_by_cell]
    jobs = jobs or os.cpu_count() or 1
    total_runs = len(cells) * len(seeds)
    todo_runs = len(todo) * len(seeds)
    log(f"sweep {spec.name}: {len(cells)} cells x {len(seeds)} seeds = {total_runs} runs on {base_name}"
        + (f"; {len(skipped)} infeasible cells skipped" if skipped else "")
        + (f"; {len(cells) - len(todo)} cells already done" if len(todo) < len(cells) else ""))
    if runs_per_chunk is None:
        runs_per_chunk = max(len(seeds), min(MAX_RUNS_PER_CHUNK, math.ceil(todo_runs / max(1, 4 * jobs))))
    work_cells = chunks(todo, runs_per_chunk)
    by_id = {c.cell_id: c for c in cells}
    computed = 0
    from tqdm import tqdm

    bar = tqdm(total=total_runs, initial=total_runs - todo_runs, unit="run", file=sys.stderr,
               disable=quiet, mininterval=0.5, dynamic_ncols=True, desc=spec.name)

    def done(results: list[dict]) -> None:
        nonlocal computed
        for res in results:
            c = by_id[res["cell_id"]]
            write_text_atomic(out / "cells" / f"{c.cell_id}.json", json.dumps(
                {"cell_id": c.cell_id, "labels": c.labels, "seeds": seeds, "rows": res["rows"]},
                allow_nan=False))
            rows_by_cell[c.cell_id] = res["rows"]
            computed += 1
            bar.update(len(res["rows"]))

    executor = executor or LocalExecutor(jobs)
    status = EXIT_OK
    try:
        executor.run([_payload(w) for w in work_cells], engine, done)
    except KeyboardInterrupt:
        bar.close()
        log(f"sweep {spec.name}: interrupted; {len(rows_by_cell)} of {len(cells)} cells are done "
            f"(in {out / 'cells'}); run the same command again to resume")
        return SweepOutcome(EXIT_FAILED, out, computed, time.perf_counter() - started)
    except SweepError:
        bar.close()
        raise
    except Exception as exc:  # noqa: BLE001 - any failed chunk: keep what is done, say what failed
        bar.close()
        log(f"sweep {spec.name}: a chunk failed: {type(exc).__name__}: {exc}; "
            f"{len(rows_by_cell)} of {len(cells)} cells are done; fix and re-run to resume")
        return SweepOutcome(EXIT_FAILED, out, computed, time.perf_counter() - started)
    bar.close()
    dims = list(cells[0].labels) if cells else []
    write_results_csv(cells, rows_by_cell, dims, out / "results.csv")
    write_tables(cells, rows_by_cell, dims, out)
    rows_by_cell = read_rows(out / METRICS_FILE, cells)  # the statistics and the report read the table
    summaries = [cell_summary(c, rows_by_cell[c.cell_id]) for c in cells]
    run_s = time.perf_counter() - started
    summary = {
        "sweep": spec.name, "scenario": base_name, "engine": engine, "seeds": seeds,
        "dims": {d: _dim_values(cells, skipped, d) for d in dims},
        "runs": total_runs, "cells": summaries,
        "skipped": [{"labels": c.labels, "problems": c.problems} for c in skipped],
        "definitions": {**DEFINITIONS, **(DETECTION_DEFINITIONS if any("detection_tpr" in cs for cs in summaries)
                                          else {})},
    }
    compare, _, _ = report_layout(spec, summary["dims"])
    if spec.report.overview is not None and compare is not None:
        by = [compare, spec.report.overview.x]
        summary["pooled"] = {"by": by, "over": [d for d in dims if d not in by],
                             "cells": pooled_summaries(cells, rows_by_cell, by)}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    write_report(spec, summary, out, run_s=run_s, computed_cells=computed)
    wall = time.perf_counter() - started
    log(f"sweep {spec.name}: {total_runs} runs ({computed} cells computed now) in {wall:.1f} s; "
        f"results in {out}")
    return SweepOutcome(status, out, computed, wall)


def default_sweep_out(name: str, grid: dict | None = None, seeds: int | list[int] | None = None) -> Path:
    """``runs/sweep-<name>``; a reduced sweep (``grid`` or ``seeds`` given) gets a folder of its own,
    ``runs/sweep-<name>-<8 hex digits of the reduction>``, so it never writes over the full sweep's outputs."""
    if not grid and seeds is None:
        return Path("runs") / f"sweep-{name}"
    text = json.dumps({"grid": {k: list(v) for k, v in (grid or {}).items()},
                       "seeds": seeds if seeds is None or isinstance(seeds, int) else list(seeds)},
                      sort_keys=True, default=str)
    return Path("runs") / f"sweep-{name}-{hashlib.sha256(text.encode('utf-8')).hexdigest()[:8]}"


def _dim_values(cells: list[Cell], skipped: list[Cell], dim: str) -> list:
    seen: list = []
    for c in cells + skipped:
        if c.labels[dim] not in seen:
            seen.append(c.labels[dim])
    return seen


# ---------------------------------------------------------------- command line
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``testbed sweep`` on an argparse subparsers object."""
    p = subparsers.add_parser("sweep", help="run a grid of scenarios (overrides x seeds), resumable",
                              description="Run a sweep: a base scenario x a grid of overrides x seeds "
                                          "(docs/sweeps.md). A re-run into the same --out skips "
                                          "finished cells.")
    p.add_argument("sweep", help="a sweep file or a built-in sweep name (e.g. comm-reliability)")
    p.add_argument("--out", type=Path, help="output folder (default runs/sweep-<name>)")
    p.add_argument("--jobs", type=int, help="local worker processes (default: the number of cores)")
    p.add_argument("--engine", choices=ENGINES, default="batch",
                   help="batch (default: replicas stepped together as arrays) or inprocess")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--dask", metavar="SCHEDULER_ADDRESS", help="run on this Dask scheduler")
    where.add_argument("--dask-local", type=int, metavar="N",
                       help="start a local Dask cluster of N workers on 127.0.0.1 and run on it")
    p.add_argument("--quiet", action="store_true", help="no progress bar or notes")
    p.set_defaults(handler=cmd_sweep)
    return p


def cmd_sweep(args) -> int:
    if args.jobs is not None and args.jobs < 1:
        print(f"testbed sweep: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.dask_local is not None and args.dask_local < 1:
        print(f"testbed sweep: --dask-local must be >= 1, got {args.dask_local}", file=sys.stderr)
        return EXIT_BAD_INPUT
    executor = None
    if args.dask is not None or args.dask_local is not None:
        executor = DaskExecutor(args.dask, args.dask_local)
    try:
        outcome = run_sweep(args.sweep, args.out, jobs=args.jobs, engine=args.engine,
                            executor=executor, quiet=args.quiet)
    except SweepError as exc:
        print("sweep error:", file=sys.stderr)
        for problem in exc.lines():
            print(f"  {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return outcome.status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="testbed")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
