"""The sweep file (docs/sweeps.md) as pydantic models, and what the sweep (testbed/studies/sweep.py)
and its report (testbed/studies/sweep_report.py) both use: the statistics' definitions, the Wilson
interval, a cell's label text (their outputs are written with testbed/common/rundir.py's
write_text_atomic). Below both, so neither imports the other's internals and the report does not
import the sweep.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Z95 = 1.959963984540054  # two-sided 95 % normal quantile
DIM_NAME = r"^[A-Za-z][A-Za-z0-9_.*-]{0,63}$"


# ---------------------------------------------------------------- the sweep file
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


class GridEntry(_Strict):
    """One axis of the cartesian grid: a scenario field by dotted path and its values; ``labels``
    (optional, one distinct short text per value) name the values in the cells, results.csv and the
    report instead of the values themselves (a whole attacker entry, say)."""

    path: Annotated[str, Field(min_length=1)]
    values: Annotated[list[Any], Field(min_length=1)]
    name: Annotated[str, Field(pattern=DIM_NAME)] | None = None
    labels: list[Annotated[str, Field(min_length=1, max_length=64)]] | None = None

    @model_validator(mode="after")
    def _labels_match(self):
        if self.labels is not None:
            if len(self.labels) != len(self.values):
                raise ValueError(f"labels: {len(self.labels)} labels for {len(self.values)} values (one per value)")
            if len(set(self.labels)) != len(self.labels):
                raise ValueError(f"labels: each label once, got {self.labels}")
        return self


class HeatmapSpec(_Strict):
    x: str
    y: str
    metrics: Annotated[list[str], Field(min_length=1)] = ["collision_rate", "speed_error_l1"]


class LineSpec(_Strict):
    x: str
    hue: str | None = None
    metrics: Annotated[list[str], Field(min_length=1)] = ["collision_rate", "speed_error_l1",
                                                         "min_gap_m", "sensor_fallback_share"]


class OverviewSpec(_Strict):
    """One figure: each metric against ``x``, one line per value of the compared dimension, the runs
    of every other dimension pooled."""

    x: str
    metrics: Annotated[list[str], Field(min_length=1)] = ["collision_rate", "min_gap_m", "ttc_below_3s_s",
                                                         "max_speed_peak_ratio"]


class ReportSpec(_Strict):
    heatmap: HeatmapSpec | None = None
    line: LineSpec | None = None
    overview: OverviewSpec | None = None  # needs a compared dimension (``compare`` or the controller)
    compare: str | None = None  # the dimension whose values the findings compare (e.g. controller)
    # metrics in one table, a column per value of the compared dimension, a row per cell of the others
    side_by_side: Annotated[list[str], Field(min_length=1)] | None = None


class SweepSpec(_Strict):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
    description: str = ""
    scenario: Annotated[str, Field(min_length=1)]  # a built-in name or a path (relative to the sweep)
    set: dict[str, Any] = {}  # overrides applied to every cell
    grid: list[GridEntry] = []
    cases: list[Annotated[dict[str, Any], Field(min_length=1)]] = Field(default=[], alias="list")
    penetration: list[Annotated[float, Field(ge=0.0, le=1.0)]] | None = None
    seeds: Any = 1  # a count N (seeds 0..N-1) or a list of seeds; checked by _check_seeds
    infeasible: Literal["error", "skip"] = "error"
    report: ReportSpec = ReportSpec()

    @field_validator("seeds")
    @classmethod
    def _check_seeds(cls, v):
        def is_int(x):
            return isinstance(x, int) and not isinstance(x, bool)

        if is_int(v):
            if not 1 <= v <= 1_000_000:
                raise ValueError(f"a count of seeds must be in 1..1000000 (got {v})")
            return v
        if not isinstance(v, list) or not v:
            raise ValueError(f"give a count of seeds or a non-empty list of seeds (got {v!r})")
        bad = [x for x in v if not is_int(x) or not 0 <= x <= 2**63 - 1]
        if bad:
            raise ValueError(f"seeds must be integers in 0..2**63-1 (got {bad[0]!r})")
        if len(set(v)) != len(v):
            raise ValueError(f"listed twice: {sorted({x for x in v if v.count(x) > 1})}")
        return v

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


DEFINITIONS = {
    "collision_rate": "share of runs with at least one platoon collision (platoon.collisions > 0); "
                      "ci95: Wilson score interval",
    "min_gap_m": "quantiles (numpy linear) and mean/std over runs of platoon.min_gap_m",
    "speed_error_l1": "mean and sample std (ddof=1) over runs of platoon.speed_error_l1 (eq. 33)",
    "speed_error_l2": "mean and sample std over runs of platoon.speed_error_l2 (eq. 34)",
    "max_abs_jerk_mps3": "max, mean and std over runs of platoon.max_abs_jerk_mps3",
    "sensor_fallback_share": "per run: sensor time / decision time summed over the platoon's "
                             "V2X-equipped vehicles; mean and std over runs",
    "ttc_below_3s_s": "per run: the time with time-to-collision below 3 s (a gap <= 0 counting as 0), "
                      "summed over the platoon's vehicles (vehicle-seconds; metrics.ttc_exposure_s); "
                      "mean and std over runs",
    "max_speed_peak_ratio": "per run: the largest of platoon.string_stability.speed_peak_ratio (each "
                            "vehicle's peak |v - v(t_start)| in the stability window over its "
                            "predecessor's; > 1: the disturbance grows); max, mean and std over runs, "
                            "unbounded_runs: runs with a ratio over a zero peak",
    "string_stable_rate": "share of runs with platoon.string_stability.stable",
}
DETECTION_DEFINITIONS = {  # added to a summary whose runs have misbehaviour detection (docs/misbehaviour.md)
    "detection_tpr": "per run: misbehaviour.total.trust.tpr (the share of the attackers' beacons after "
                     "which their sender was distrusted, over every receiver with detection); mean and std over runs",
    "detection_fpr": "per run: misbehaviour.total.trust.fpr (the share of honest beacons after which their "
                     "sender was distrusted); mean and std over runs",
    "time_to_detect_s": "per run: the largest over the attacks of misbehaviour.total.trust.time_to_detect_s "
                        "(the first distrust by any receiver after the attack's start); runs with an attack "
                        "never detected are left out and counted as undetected_runs; mean and std over runs",
}


def label_text(labels: dict) -> str:
    return "{" + ", ".join(f"{k}={v}" for k, v in labels.items()) + "}"


