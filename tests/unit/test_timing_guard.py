"""The real-time fidelity guard as pure code (docs/multiprocess.md, "Timing fidelity"): the figures of
a run's links, the verdict (figures + the scenario's ``timing`` limits -> violations), the line and
warnings a person reads, and the exit status of ``testbed run --strict-timing``."""

from __future__ import annotations

import argparse

import pytest

from testbed.cli import EXIT_OK, EXIT_TIMING_DEGRADED, _timing_verdict
from testbed.common.metrics import TIMING_LIMITS, link_fidelity, sensor_fidelity, timing_violations, violation_text
from testbed.config.scenario import TimingConfig, load_scenario
from testbed.record.report import fidelity_line, summary_lines, timing_warnings

DEFAULTS = {name: getattr(TimingConfig(), name) for name in TIMING_LIMITS.values()}  # the limits, as metrics.json has them
WITHIN = {"step_jitter_p99_s": 0.0004, "latency_error_p99_s": 0.0009, "step_overrun_fraction": 0.0,
          "late_delivery_fraction": 0.005, "sensor_missed_fraction": 0.004}


def test_defaults_are_the_goal_figures_of_a_100_ms_study():
    assert DEFAULTS == {"max_step_jitter_p99_s": 1e-3, "max_latency_error_p99_s": 1e-3,
                        "max_step_overrun_fraction": 1e-3, "max_late_delivery_fraction": 1e-2,
                        "max_sensor_missed_fraction": 1e-2}
    assert load_scenario("paper-platoon").timing == TimingConfig()
    # not limits: when the vehicles take their steps (Plan.phase_s), 10 % to 60 % into each step
    assert (TimingConfig().phase_start_steps, TimingConfig().phase_spread_steps) == (0.1, 0.5)


def test_within_every_limit_no_violation():
    assert timing_violations(WITHIN, DEFAULTS) == []


def test_equal_to_the_limit_is_within_it():
    at = {"step_jitter_p99_s": 1e-3, "latency_error_p99_s": 1e-3, "step_overrun_fraction": 1e-3,
          "late_delivery_fraction": 1e-2, "sensor_missed_fraction": 1e-2}
    assert timing_violations(at, DEFAULTS) == []


def test_each_figure_over_its_limit_is_named_with_value_and_limit():
    # issue 13's N = 20 figures: 3.7 ms jitter, 12.4 ms latency error; 0.5 % overruns, 2 % late
    figures = {"step_jitter_p99_s": 0.0037, "latency_error_p99_s": 0.0124, "step_overrun_fraction": 0.005,
               "late_delivery_fraction": 0.02, "sensor_missed_fraction": 0.955}
    got = timing_violations(figures, DEFAULTS)
    assert got == [
        {"figure": "step_jitter_p99_s", "value": 0.0037, "limit_name": "max_step_jitter_p99_s", "limit": 1e-3},
        {"figure": "latency_error_p99_s", "value": 0.0124, "limit_name": "max_latency_error_p99_s", "limit": 1e-3},
        {"figure": "step_overrun_fraction", "value": 0.005, "limit_name": "max_step_overrun_fraction",
         "limit": 1e-3},
        {"figure": "late_delivery_fraction", "value": 0.02, "limit_name": "max_late_delivery_fraction",
         "limit": 1e-2},
        {"figure": "sensor_missed_fraction", "value": 0.955, "limit_name": "max_sensor_missed_fraction",
         "limit": 1e-2},
    ]
    assert violation_text(got[0]) == "step_jitter_p99_s 3.7 ms exceeds timing.max_step_jitter_p99_s 1 ms"
    assert violation_text(got[3]) == "late_delivery_fraction 2 % exceeds timing.max_late_delivery_fraction 1 %"
    assert violation_text(got[4]) == "sensor_missed_fraction 95.5 % exceeds timing.max_sensor_missed_fraction 1 %"


def test_sensor_fidelity_counts_the_vehicles_that_await_readings():
    # an N = 25 run on two cores whose channel fell behind: 192 of 201 steps without a reading
    # (cav1), a vehicle without a sensor (lead: None) and a ghost's final state (cav3: None)
    got = sensor_fidelity({"lead": None, "cav1": 192, "cav2": 4, "cav3": None}, 201)
    assert got == {"sensor_missed": 196, "sensor_missed_fraction": 196 / 402}
    assert [v["figure"] for v in timing_violations({**WITHIN, **got}, DEFAULTS)] == ["sensor_missed_fraction"]
    assert sensor_fidelity({"lead": None}, 201) == {"sensor_missed": None, "sensor_missed_fraction": None}
    assert sensor_fidelity({"cav1": 0}, 201) == {"sensor_missed": 0, "sensor_missed_fraction": 0.0}


def test_a_22_s_latency_error_alone_degrades_the_run():
    got = timing_violations({**WITHIN, "latency_error_p99_s": 22.0}, DEFAULTS)
    assert [v["figure"] for v in got] == ["latency_error_p99_s"]
    assert violation_text(got[0]) == "latency_error_p99_s 2.2e+04 ms exceeds timing.max_latency_error_p99_s 1 ms"


def test_an_unmeasured_figure_or_a_null_limit_is_not_checked():
    figures = {**WITHIN, "step_jitter_p99_s": 0.5, "late_delivery_fraction": None}
    limits = {**DEFAULTS, "max_step_jitter_p99_s": None, "max_late_delivery_fraction": 0.0}
    assert timing_violations(figures, limits) == []
    assert timing_violations({}, DEFAULTS) == []


def test_scenario_limits_reach_the_verdict():
    s = load_scenario("paper-platoon", ["timing.max_step_jitter_p99_s=1e-9", "timing.max_latency_error_p99_s=null"])
    got = timing_violations({**WITHIN, "latency_error_p99_s": 5.0}, s.timing.model_dump())
    assert [(v["figure"], v["limit"]) for v in got] == [("step_jitter_p99_s", 1e-9)]


def _link(delivered: int, err: float | None, late: int | None = None, with_late: bool = True) -> dict:
    out = {"sent": delivered, "delivered": delivered, "latency_error_p99_s": err}
    if with_late:
        out["late_deliveries"] = late
    return out


def test_link_fidelity_worst_link_and_late_fraction():
    links = {"lead->cav1": _link(100, 0.0002, 1), "cav1->cav2": _link(300, 0.004, 5), "cav2->cav3": _link(0, None, 0)}
    assert link_fidelity(links) == {"latency_error_p99_s": 0.004, "latency_error_worst_link": "cav1->cav2",
                                    "late_deliveries": 6, "late_delivery_fraction": 6 / 400}


def test_link_fidelity_before_late_deliveries_are_counted():
    # today's LinkStats have no late_deliveries; a link that has it but says None did not count either
    links = {"lead->cav1": _link(100, 0.0002, with_late=False), "cav1->cav2": _link(50, None, None)}
    assert link_fidelity(links) == {"latency_error_p99_s": 0.0002, "latency_error_worst_link": "lead->cav1",
                                    "late_deliveries": None, "late_delivery_fraction": None}
    assert link_fidelity({}) == {"latency_error_p99_s": None, "latency_error_worst_link": None,
                                 "late_deliveries": None, "late_delivery_fraction": None}


def _metrics(mode: str, figures: dict, limits: dict = DEFAULTS) -> dict:
    timing = {"wall_s": 3.0, "realtime_factor": 1.0, "step_overrun_count": 2, **figures,
              "latency_error_worst_link": "cav1->cav2", "late_deliveries": None, "limits": limits}
    m = {"mode": mode, "timing": timing}
    if mode == "realtime":
        violations = timing_violations(timing, limits)
        m.update(timing_degraded=bool(violations), timing_violations=violations)
    return m


def test_fidelity_line_and_warnings():
    m = _metrics("realtime", {**WITHIN, "step_jitter_p99_s": 0.0037, "late_delivery_fraction": None})
    line = fidelity_line(m)
    assert line.startswith("timing fidelity DEGRADED: step jitter p99 3.7 ms (OVER limit 1.0 ms);")
    assert "latency error p99 0.9 ms on cav1->cav2 (limit 1.0 ms)" in line
    assert "late deliveries not counted (limit 1 %)" in line
    assert "sensor readings missed" not in line  # a run from before they were counted
    late_sensor = _metrics("realtime", {**WITHIN, "sensor_missed": 192, "sensor_missed_fraction": 0.955})
    assert fidelity_line(late_sensor).endswith("; sensor readings missed 192 = 95.5 % (OVER limit 1 %)")
    assert timing_warnings(m) == ["WARNING: timing degraded: step_jitter_p99_s 3.7 ms exceeds "
                                  "timing.max_step_jitter_p99_s 1 ms"]
    ok = _metrics("realtime", WITHIN)
    assert fidelity_line(ok).startswith("timing fidelity ok:") and timing_warnings(ok) == []
    assert fidelity_line(_metrics("lockstep", WITHIN)) is None  # virtual time: no verdict


@pytest.mark.parametrize("mode, figures, strict, code, warned", [
    ("realtime", {**WITHIN, "latency_error_p99_s": 0.02}, False, EXIT_OK, True),
    ("realtime", {**WITHIN, "latency_error_p99_s": 0.02}, True, EXIT_TIMING_DEGRADED, True),
    ("realtime", WITHIN, True, EXIT_OK, False),
    ("lockstep", {**WITHIN, "latency_error_p99_s": 0.02}, True, EXIT_OK, False),
])
def test_exit_status_of_the_verdict(capsys, mode, figures, strict, code, warned):
    args = argparse.Namespace(strict_timing=strict, mode=mode)
    assert _timing_verdict(args, _metrics(mode, figures)) == code
    err = capsys.readouterr().err
    assert ("WARNING: timing degraded: latency_error_p99_s 20 ms exceeds timing.max_latency_error_p99_s 1 ms"
            in err) is warned
    assert EXIT_TIMING_DEGRADED == 3


def test_report_summary_shows_the_verdict():
    m = _metrics("realtime", {**WITHIN, "step_overrun_fraction": 0.01})
    m.update(scenario="x", seed=0, duration_s=1.0, step_s=0.1, vehicles={}, channel={"links": {}},
             platoon={"vehicles": [], "speed_error_l1": 0.0, "speed_error_l2": 0.0, "gap_error_l1": 0.0,
                      "gap_error_l2": 0.0, "min_gap_m": None, "collisions": 0, "max_abs_jerk_mps3": 0.0,
                      "string_stability": {"speed_peak_ratio": [1.0, None], "stable": False}})
    lines = summary_lines(m)
    assert any("(speed peak ratios 1.000-inf)" in line for line in lines)
    assert lines[-1].startswith("timing fidelity DEGRADED:") and "overruns 2 = 1 % (OVER limit 0.1 %)" in lines[-1]


def test_run_links_carries_latency_errors_and_late_deliveries():
    from channel.link import LinkStats, link_stats_to_wire
    from testbed.common.metrics import run_links

    q = {"mean": 0.1, "p50": 0.1, "p99": 0.1, "max": 0.1}
    st = LinkStats(sent=2, delivered=2, lost_range=0, lost_outage=0, lost_loss=0, pdr=1.0, burst_hist={},
                   mean_burst_len=None, max_burst_len=0, latency_s=q, latency_drawn_s=q, aoi_s=q)
    wire = {"sender": "lead", "receiver": "cav1", "stats": link_stats_to_wire(st)}
    links = run_links([wire], {"cav1": ({"lead": [0.001, -0.003]}, {"lead": 1}), "cav2": (None, None)})
    stats = links[("lead", "cav1")].stats()
    assert stats.delivered == 2 and stats.latency_error_p99_s == pytest.approx(0.00298)
    assert stats.late_deliveries == 1
