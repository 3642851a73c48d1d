"""The sweep's safety and string-stability metrics (testbed/common/metrics.py), hand-computed."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from testbed.common.metrics import (TTC_THRESHOLD_S, peak_deviation_mps, peak_ratio, platoon_ttc_exposure_s,
                                    ttc_exposure_s, ttc_s, worst_peak_ratio)

NAN, INF = math.nan, math.inf
# samples: closing at 5 m/s on 10 m (TTC 2 s); closing at 0; touching (gap 0); no leader; opening;
# overlapping (gap -1); closing at 5 m/s on 15 m (TTC exactly 3 s); closing at 2 m/s on 5 m (2.5 s)
GAP = np.array([10.0, 10.0, 0.0, NAN, 5.0, -1.0, 15.0, 5.0])
V = np.array([20.0, 15.0, 20.0, 20.0, 10.0, 20.0, 20.0, 14.0])
V_LEAD = np.array([15.0, 15.0, 10.0, NAN, 12.0, 10.0, 15.0, 12.0])


def test_ttc_where_closing_on_a_positive_gap_else_inf():
    assert ttc_s(GAP, V, V_LEAD).tolist() == [2.0, INF, INF, INF, INF, INF, 3.0, 2.5]


def test_ttc_exposure_counts_samples_below_the_threshold_and_collisions():
    assert TTC_THRESHOLD_S == 3.0
    # below 3 s: samples 0 (2 s) and 7 (2.5 s); gap <= 0: samples 2 and 5; sample 6 (exactly 3 s) not
    assert ttc_exposure_s(GAP, V, V_LEAD, 0.1) == 4 * 0.1
    assert ttc_exposure_s(GAP, V, V_LEAD, 0.1, threshold_s=2.5) == pytest.approx(0.3, abs=1e-15)
    assert ttc_exposure_s(GAP, V, V_LEAD, 0.5, threshold_s=3.5) == 2.5  # sample 6 too: 5 x 0.5
    assert ttc_exposure_s(GAP[[1, 3, 4]], V[[1, 3, 4]], V_LEAD[[1, 3, 4]], 0.1) == 0.0


def test_platoon_exposure_sums_the_platoon_vehicles_only():
    def trace(gap, v, lead):
        return SimpleNamespace(position_m=np.zeros(len(gap)), speed_mps=v, accel_mps2=np.zeros(len(gap)),
                               gap_m=gap, leader_speed_mps=lead)

    result = SimpleNamespace(
        scenario=SimpleNamespace(step_s=0.1, platoon=["a", "b"]),
        traces={"lead": trace(GAP, V, V_LEAD),  # not in the platoon: not counted
                "a": trace(GAP, V, V_LEAD),  # 4 samples
                "b": trace(GAP[:2], V[:2], V_LEAD[:2])})  # 1 sample
    assert platoon_ttc_exposure_s(result) == pytest.approx(0.5, abs=1e-15)
    assert platoon_ttc_exposure_s(result, threshold_s=1.0) == pytest.approx(0.2, abs=1e-15)  # the gaps <= 0


def test_peak_deviation_and_ratios():
    assert peak_deviation_mps(np.array([20.0, 19.0, 15.5, 18.0, 21.0])) == 4.5
    assert peak_deviation_mps(np.array([20.0, 20.0])) == 0.0
    assert peak_ratio(3.0, 4.5) == pytest.approx(2.0 / 3.0, rel=1e-15)
    assert peak_ratio(6.0, 4.0) == 1.5  # amplified: string unstable
    assert peak_ratio(0.0, 0.0) == 0.0 and peak_ratio(1.0, 0.0) == INF


def test_worst_peak_ratio():
    assert worst_peak_ratio([0.5, 1.2, 0.9]) == 1.2
    assert worst_peak_ratio([0.5, None]) is None  # an inf ratio, written as null
    assert worst_peak_ratio([]) is None
