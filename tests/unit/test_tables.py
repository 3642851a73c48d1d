"""The tidy tables' pure parts (testbed/common/tables.py): names, units, types, and missing values
(None, NaN, +-inf) through a Parquet file and pandas.read_parquet, as docs/recording.md "Tables" says."""

from __future__ import annotations

import math

import pandas as pd
import pyarrow.parquet as pq
import pytest

from testbed.common import tables


def _write_read(table, tmp_path):
    path = tmp_path / "t.parquet"
    tables.write_parquet(table, path)
    return pq.read_table(path), pd.read_parquet(path)


def test_missing_and_infinite_values_round_trip_as_documented(tmp_path):
    flat = {"platoon.min_gap_m": None, "platoon.speed_error_l1": math.nan, "vehicles.cav1.min_ttc_s": math.inf,
            "vehicles.cav1.min_gap_m": -math.inf, "vehicles.cav1.collided": True, "platoon.collisions": 2}
    table = tables.metrics_table([({"scenario": "x", "mode": "inprocess", "seed": 3}, flat)])
    arrow, df = _write_read(table, tmp_path)
    assert arrow.column("value").null_count == 2  # None and NaN are null, not NaN
    by = {(v, m): x for v, m, x in zip([None if pd.isna(v) else v for v in df.vehicle], df.metric, df.value)}
    assert math.isnan(by[(None, "platoon.min_gap_m")]) and math.isnan(by[(None, "platoon.speed_error_l1")])
    assert by[("cav1", "min_ttc_s")] == math.inf and by[("cav1", "min_gap_m")] == -math.inf
    assert by[("cav1", "collided")] == 1.0 and by[(None, "platoon.collisions")] == 2.0
    assert df.vehicle.isna().sum() == 3  # run-level metrics: vehicle null
    assert str(df.value.dtype) == "float64" and str(df.seed.dtype) == "int64"


def test_read_metric_rows_inverts_the_metrics_table():
    flat = {"platoon.min_gap_m": 1.5, "vehicles.cav1.time_by_source_s.v2x": 2.0, "timing.clock_offset_s.cav1": 0.001,
            "max_speed_peak_ratio": None}
    rows = tables.read_metric_rows(tables.metrics_table([({"seed": 0}, flat)]))
    assert rows == {(0,): flat}


def test_names_units_and_skipped_keys():
    assert tables.split_metric("vehicles.cav1.time_by_source_s.v2x") == ("cav1", "time_by_source_s.v2x")
    assert tables.split_metric("timing.clock_offset_s.cav2") == ("cav2", "timing.clock_offset_s")
    assert tables.split_metric("platoon.speed_error_l1") == (None, "platoon.speed_error_l1")
    for key in ("scenario", "seed", "mode", "channel.links.a->b.pdr", "platoon.reference", "timing.limits.x"):
        assert tables.split_metric(key) is None
    assert [tables.unit_of(m) for m in ("min_gap_m", "max_abs_jerk_mps3", "max_abs_accel_mps2", "time_by_source_s.v2x",
                                        "collided", "platoon.collisions", "platoon.speed_error_l2",
                                        "sensor_fallback_share", "ttc_below_3s_s")] == [
        "m", "m/s^3", "m/s^2", "s", "bool", "count", "m/s", "1", "s"]
    assert tables.link_column(["latency_s", "p99"]) == "latency_p99_s"
    assert tables.link_column(["lost", "range"]) == "lost_range"
    assert tables.link_column(["burst_hist"]) == "burst_hist_json"
    assert tables.param_column("pdr") == "param.pdr" and tables.param_column("controller") == "controller"


def test_links_split_sender_and_receiver_and_keep_counts_integer(tmp_path):
    flat = {"channel.links.a-b->c.sent": 10, "channel.links.a-b->c.pdr": None, "channel.links.a-b->c.late_deliveries": None,
            "channel.links.c->a-b.sent": 0, "channel.links.c->a-b.pdr": 1.0, "channel.links.c->a-b.late_deliveries": None}
    arrow, df = _write_read(tables.links_table([({"seed": 1}, flat)]), tmp_path)
    assert list(zip(df.sender, df.receiver)) == [("a-b", "c"), ("c", "a-b")]
    assert str(arrow.schema.field("late_deliveries").type) == "int64"  # a count, even with no value
    assert str(arrow.schema.field("pdr").type) == "double" and arrow.column("pdr").null_count == 1


@pytest.mark.parametrize("values,want", [([1, 2], "int64"), ([1, 0.5], "double"), (["a", None], "string"),
                                         ([True, False], "bool"), ([[1, 2], 3], "string"), ([None], "double")])
def test_key_columns_are_typed_by_their_values(values, want):
    assert str(tables._column(values).type) == want
