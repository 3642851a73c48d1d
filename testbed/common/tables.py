"""Tidy (long-format) tables of a run and of a sweep, written as Parquet (docs/recording.md, "Tables").

Pure table building from what a run already produced (its ``RunResult`` and ``metrics.json``) or
from a sweep's flattened rows; the only I/O is ``write_parquet``. Three tables:

* metrics: one row per run x vehicle x metric (a run-level metric has vehicle null), one float64
  ``value`` column and a ``unit`` column, so a plotting library takes it as it is;
* trajectories: one row per vehicle per step;
* links: one row per run x directed V2X link, the channel's realised statistics.

Missing values: a metric nobody could compute (``null`` in metrics.json) and a quantity that does
not exist (no vehicle ahead: NaN in the engine, an empty cell in trajectories.csv) are Parquet nulls
(pandas shows NaN / None); an infinite value stays +-inf.
"""

from __future__ import annotations

import functools
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

METRICS_FILE = "metrics.parquet"
TRAJECTORIES_FILE = "trajectories.parquet"
LINKS_FILE = "links.parquet"

# metrics.json keys that say which run this is, not what it measured (they become key columns)
RUN_KEYS = ("scenario", "mode", "seed", "step_s", "duration_s")
# not a number, or not a measurement: names, lists (JSON text once flattened), the launcher's records
SKIPPED = frozenset({"platoon.vehicles", "platoon.reference", "platoon.string_stability.speed_peak_ratio",
                     "timing.latency_error_worst_link", "timing_violations", "processes", "faults"})
SKIPPED_PREFIXES = ("channel.", "timing.limits.", "processes.", "faults.")
PER_VEHICLE_RUN_DICTS = ("timing.clock_offset_s",)  # run-level dicts keyed by vehicle id

UNIT_SUFFIXES = (("_mps3", "m/s^3"), ("_mps2", "m/s^2"), ("_mps", "m/s"), ("_m", "m"), ("_s", "s"))
UNITS = {  # metrics whose name carries no unit suffix
    "collided": "bool", "platoon.string_stability.stable": "bool", "timing_degraded": "bool",
    "platoon.collisions": "count", "timing.step_overrun_count": "count", "timing.late_deliveries": "count",
    "timing.sensor_missed": "count",
    "platoon.speed_error_l1": "m/s", "platoon.speed_error_l2": "m/s",
    "platoon.gap_error_l1": "m", "platoon.gap_error_l2": "m",
}
DIMENSIONLESS = "1"  # fractions, ratios, shares

# link statistics that are counts: int64 even where every run has them null
LINK_INT_COLUMNS = frozenset({"sent", "delivered", "max_burst_len", "lost_range", "lost_outage", "lost_loss",
                              "late_deliveries"})


# ---------------------------------------------------------------- plain values
_COMPACT = json.JSONEncoder(separators=(",", ":")).encode  # json.dumps(value, separators=(",", ":"))


def flatten(metrics: dict, prefix: str = "") -> dict[str, Any]:
    """metrics.json as one flat row: nested keys joined by '.', lists and histograms as JSON text."""
    out: dict[str, Any] = {}
    _flatten_into(out, metrics, prefix)
    return out


def _flatten_into(out: dict[str, Any], metrics: dict, prefix: str) -> None:
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and key != "burst_hist":
            _flatten_into(out, value, name + ".")
        elif isinstance(value, (list, dict)):
            out[name] = _COMPACT(value)
        else:
            out[name] = value


def number(x: Any) -> float | None:
    """A metric value as float64: bools 1.0 / 0.0, None and NaN null, +-inf kept."""
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x


@functools.lru_cache(maxsize=65536)
def unit_of(metric: str) -> str:
    """The unit of a metric name: ``UNITS``, else the last unit suffix of a dotted component
    (``time_by_source_s.v2x``: s), else dimensionless ``"1"``."""
    if metric in UNITS:
        return UNITS[metric]
    for part in reversed(metric.split(".")):
        for suffix, unit in UNIT_SUFFIXES:
            if part.endswith(suffix):
                return unit
    return DIMENSIONLESS


@functools.lru_cache(maxsize=65536)  # a pure function of the key: a sweep asks it once per run for the same keys
def split_metric(key: str) -> tuple[str | None, str] | None:
    """A flat metrics key as (vehicle or None, metric name); None for a key that is no metric."""
    if key in RUN_KEYS or key in SKIPPED or key.startswith(SKIPPED_PREFIXES):
        return None
    if key.startswith("vehicles."):
        _, vid, metric = key.split(".", 2)  # vehicle ids hold no '.' (ID_PATTERN)
        return vid, metric
    for prefix in PER_VEHICLE_RUN_DICTS:
        if key.startswith(prefix + "."):
            return key[len(prefix) + 1:], prefix
    return None, key


def metric_items(flat: dict[str, Any]) -> list[tuple[str | None, str, float | None]]:
    """(vehicle, metric, value) of one run's flat row; text values (names, lists) are left out."""
    out = []
    for key, value in flat.items():
        where = split_metric(key)
        if where is None or isinstance(value, str):
            continue
        out.append((*where, number(value)))
    return out


def link_column(path: list[str]) -> str:
    """The column of a link statistic's path in ``LinkStats.to_json``: ``latency_s.p50`` ->
    ``latency_p50_s``, ``lost.range`` -> ``lost_range``, ``burst_hist`` -> ``burst_hist_json``."""
    if path == ["burst_hist"]:
        return "burst_hist_json"
    if len(path) == 1:
        return path[0]
    parent, child = "_".join(path[:-1]), path[-1]
    for suffix, _ in UNIT_SUFFIXES:
        if parent.endswith(suffix):
            return f"{parent[:-len(suffix)]}_{child}{suffix}"
    return f"{parent}_{child}"


@functools.lru_cache(maxsize=65536)
def _link_key(key: str) -> tuple[tuple[str, str], str] | None:
    """((sender, receiver), column) of a flat ``channel.links.<a->b>.*`` key; None for another key."""
    if not key.startswith("channel.links."):
        return None
    name, _, rest = key[len("channel.links."):].partition(".")
    sender, _, receiver = name.partition("->")  # ids hold no '>'
    return (sender, receiver), link_column(rest.split("."))


def link_items(flat: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    """{(sender, receiver): {column: value}} from a flat row's ``channel.links.<a->b>.*`` keys."""
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for key, value in flat.items():
        where = _link_key(key)
        if where is not None:
            link, column = where
            out.setdefault(link, {})[column] = value
    return out


# ---------------------------------------------------------------- Arrow columns
def _column(values: list, name: str = ""):
    """An Arrow array of one column's values, typed by what they are: bool, int64, float64 (NaN
    null), string; an all-null column is int64 for a known count, else float64; anything else
    (lists, mappings, a mix of text and numbers) as JSON text."""
    import pyarrow as pa

    kinds = set(map(type, values)) - {type(None)}
    if kinds and kinds <= _PLAIN:  # the same choices as below, decided from the exact types in one pass
        if kinds == {bool}:
            return pa.array(values, type=pa.bool_())
        if kinds == {int}:
            return pa.array(values, type=pa.int64())
        if kinds == {float}:  # number(): NaN null; from_pandas makes NaN null, the same values
            return pa.array(values, type=pa.float64(), from_pandas=True)
        if kinds == {str}:
            return pa.array(values, type=pa.string())
    present = [v for v in values if v is not None]
    if not present:
        return pa.array(values, type=pa.int64() if name in LINK_INT_COLUMNS else pa.float64())
    if all(isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.bool_())
    if all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.int64())
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.array([number(v) for v in values], type=pa.float64())
    if all(isinstance(v, str) for v in present):
        return pa.array(values, type=pa.string())
    return pa.array([None if v is None else json.dumps(v, separators=(",", ":")) for v in values],
                    type=pa.string())


_PLAIN = frozenset({bool, int, float, str})


def _table(columns: dict[str, list], types: dict | None = None):
    import pyarrow as pa

    types = types or {}
    return pa.table({name: (pa.array(vals, type=types[name]) if name in types else _column(vals, name))
                     for name, vals in columns.items()})


def param_column(dim: str) -> str:
    """A sweep dimension's column: its name, or ``param.<name>`` where that is another column of the
    sweep's tables (``RESERVED``; e.g. a dimension ``pdr`` beside the links' realised ``pdr``)."""
    return f"param.{dim}" if dim in RESERVED else dim


METRICS_COLUMNS = ("vehicle", "metric", "value", "unit")
LINK_COLUMNS = ("sent", "delivered", "pdr", "mean_burst_len", "max_burst_len", "burst_hist_json", "lost_range",
                "lost_outage", "lost_loss", "latency_mean_s", "latency_p50_s", "latency_p99_s", "latency_max_s",
                "aoi_mean_s", "aoi_p99_s", "aoi_max_s", "latency_error_p99_s", "late_deliveries")
TRAJECTORY_COLUMNS = ("t_s", "step", "vehicle", "position_m", "speed_mps", "accel_mps2", "gap_m",
                      "leader_speed_mps", "leader", "source", "bound")
RESERVED = frozenset({"cell_id", "seed", "scenario", "mode", "sender", "receiver", *METRICS_COLUMNS,
                      *LINK_COLUMNS, *TRAJECTORY_COLUMNS})


def metrics_table(runs: list[tuple[dict[str, Any], dict[str, Any]]], *, keys: list[str] | None = None):
    """The long metrics table of ``runs``: (key columns of the run, its flat metrics row) each; one
    row per run x metric (vehicle null) and per run x vehicle x metric, in the row's key order.
    ``keys``: the key columns (default: those of the first run; give them for an empty table)."""
    import pyarrow as pa

    keys = keys if keys is not None else (list(runs[0][0]) if runs else [])
    cols: dict[str, list] = {k: [] for k in keys} | {c: [] for c in METRICS_COLUMNS}
    vehicles, metrics, values, units = (cols[c] for c in METRICS_COLUMNS)
    for run_keys, flat in runs:
        items = metric_items(flat)
        for k in keys:
            cols[k].extend([run_keys[k]] * len(items))
        for vehicle, metric, value in items:
            vehicles.append(vehicle)
            metrics.append(metric)
            values.append(value)
            units.append(unit_of(metric))
    return _table(cols, {"vehicle": pa.string(), "metric": pa.string(), "value": pa.float64(),
                         "unit": pa.string()})


def links_table(runs: list[tuple[dict[str, Any], dict[str, Any]]], *, keys: list[str] | None = None):
    """One row per run x link: the run's key columns, sender, receiver, then the link's statistics
    (``link_column`` names; a statistic one run lacks is null there)."""
    import pyarrow as pa

    keys = keys if keys is not None else (list(runs[0][0]) if runs else [])
    stats: list[tuple[dict, str, str, dict]] = []
    columns: dict[str, None] = {}
    for run_keys, flat in runs:
        for (sender, receiver), values in link_items(flat).items():
            stats.append((run_keys, sender, receiver, values))
            columns.update(dict.fromkeys(values))
    cols: dict[str, list] = {k: [r[0][k] for r in stats] for k in keys}
    cols["sender"] = [r[1] for r in stats]
    cols["receiver"] = [r[2] for r in stats]
    for c in columns:  # a statistic named like a key column (one new in channel/link.py): link.<name>
        cols[f"link.{c}" if c in cols else c] = [r[3].get(c) for r in stats]
    return _table(cols, {"sender": pa.string(), "receiver": pa.string(), "pdr": pa.float64()})


TRAJECTORY_FLOATS = ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps")


def trajectories_table(result, run_keys: dict[str, Any]):
    """One row per step per vehicle (the rows of trajectories.csv, in its order): the run's key
    columns, ``t_s``, ``step``, ``vehicle``, position, speed, decision acceleration, the true gap to
    and speed of the vehicle ahead (null: none), ``leader``, the controller input ``source`` and
    ``bound`` (which term bound the decision; empty where the model has none); with misbehaviour
    detection in the run, ``flagged`` and ``distrusted`` (as in trajectories.csv)."""
    import pyarrow as pa

    n, vids = len(result.times_s), list(result.traces)
    cols: dict[str, Any] = {k: [v] * (n * len(vids)) for k, v in run_keys.items()}
    cols["t_s"] = [number(t) for t in result.times_s for _ in vids]
    cols["step"] = [k for k in range(n) for _ in vids]
    cols["vehicle"] = vids * n
    for name in TRAJECTORY_FLOATS:
        series = {vid: getattr(result.traces[vid], name) for vid in vids}
        cols[name] = [number(series[vid][k]) for k in range(n) for vid in vids]
    cols["leader"] = [result.traces[vid].leader[k] for k in range(n) for vid in vids]
    cols["source"] = [result.traces[vid].source[k] for k in range(n) for vid in vids]
    cols["bound"] = [result.traces[vid].bound[k] for k in range(n) for vid in vids]
    types = {"t_s": pa.float64(), "step": pa.int64(), "vehicle": pa.string(), "leader": pa.string(),
             "source": pa.string(), "bound": pa.string(), **{c: pa.float64() for c in TRAJECTORY_FLOATS}}
    from testbed.common.trace import DETECTION_COLUMNS, any_detection, detection_cells

    if any_detection(result.traces):  # misbehaviour detection: what it flagged and distrusted per step
        cells = [detection_cells(result.traces[vid].detection[k]) for k in range(n) for vid in vids]
        for i, name in enumerate(DETECTION_COLUMNS):
            cols[name] = [c[i] for c in cells]
            types[name] = pa.string()
    return _table(cols, types)


# ---------------------------------------------------------------- a run, a sweep
def run_keys(metrics: dict) -> dict[str, Any]:
    """The key columns of a single run's tables: scenario, mode, seed."""
    return {"scenario": metrics.get("scenario"), "mode": metrics.get("mode"), "seed": metrics.get("seed")}


def run_tables(result, metrics: dict) -> dict[str, Any]:
    """{file name: Arrow table} of one run (its ``RunResult`` and ``metrics.json``)."""
    keys, flat = run_keys(metrics), flatten(metrics)
    return {METRICS_FILE: metrics_table([(keys, flat)]), TRAJECTORIES_FILE: trajectories_table(result, keys),
            LINKS_FILE: links_table([(keys, flat)])}


def write_parquet(table, path: Path) -> None:
    """Write ``table`` to ``path`` (zstd) via a rename: a reader sees the old file or the new one."""
    import pyarrow.parquet as pq

    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)


def write_run_tables(result, metrics: dict, out: Path) -> list[Path]:
    """metrics.parquet, trajectories.parquet, links.parquet of one run into ``out``."""
    paths = []
    for name, table in run_tables(result, metrics).items():
        write_parquet(table, Path(out) / name)
        paths.append(Path(out) / name)
    return paths


def read_metric_rows(table) -> dict[tuple, dict[str, Any]]:
    """The inverse of ``metrics_table`` for the metrics: {run key values: {flat key: value}}
    (vehicle metrics as ``vehicles.<id>.<metric>``), in the table's order; values are floats or None."""
    data = table.to_pydict()
    keys = [c for c in table.column_names if c not in METRICS_COLUMNS]
    out: dict[tuple, dict[str, Any]] = {}
    for i in range(table.num_rows):
        run = tuple(data[k][i] for k in keys)
        vehicle, metric = data["vehicle"][i], data["metric"][i]
        if vehicle is None:
            flat_key = metric
        elif metric in PER_VEHICLE_RUN_DICTS:
            flat_key = f"{metric}.{vehicle}"
        else:
            flat_key = f"vehicles.{vehicle}.{metric}"
        out.setdefault(run, {})[flat_key] = data["value"][i]
    return out
