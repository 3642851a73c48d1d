"""The claim checks of ``testbed paper`` (testbed/studies/paper.py): each one holds where the property holds
and FAILS, with its measured number, on a model or setting for which it does not (IDM, a broken or
harsher IADM setting, a wrong window). The runs are real engine runs of the paper's scenarios."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from testbed.common.metrics import compute_metrics
from testbed.common.result import RunResult
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess
from testbed.studies import paper as P


def _run(name: str, *overrides: str):
    r = run_inprocess(load_scenario(name, list(overrides)))
    return r, compute_metrics(r)


@pytest.fixture(scope="module")
def runs():
    return {
        "iadm": _run("paper-platoon"), "idm": _run("paper-platoon", *P.IDM),
        "iadm_k3": _run("paper-platoon", "vehicles.*.controller.aggressiveness=3"),
        "iadm_pert": _run("paper-perturbation"), "idm_pert": _run("paper-perturbation", *P.IDM),
        "iadm_pert_tol": _run("paper-perturbation", "vehicles.*.controller.speed_equal_tol_mps=0.1"),
        "stop": _run("stop"), "stop_idm": _run("stop", *P.IDM),
        "stop_hard": _run("stop", "vehicles.cav1.controller.decel_limit=b_max",
                          "vehicles.lead.controller.profile.0.accel_mps2=8"),
        "free": _run("free-road"), "free_max": _run("free-road", "vehicles.*.fusion.free_gap=max_range"),
        "free_idm": _run("free-road", *P.IDM),
        "free_idm_max": _run("free-road", *P.IDM, "vehicles.*.fusion.free_gap=max_range"),
    }


def _number(text: str, after: str) -> float:
    return float(text.split(after, 1)[1].split()[0].rstrip(",;"))


def test_leader_phases_come_from_the_profile():
    s = load_scenario("paper-perturbation")
    ph = P.leader_phases(s, "lead")
    assert [(p.kind, p.start_s, p.end_s, p.speed_to_mps) for p in ph] == [
        ("uniform", 0, 20, 15), ("accel", 20, 40, 25), ("uniform", 40, 80, 25), ("decel", 80, 100, 15),
        ("uniform", 100, 130, 15), ("accel", 130, 140, 20), ("uniform", 140, 150, 20),
        ("decel", 150, 152, 15), ("accel", 152, 154, 20), ("uniform", 154, 200, 20)]
    assert P.steady_windows(s, "lead", 10.0, 20.0) == [(30, 40), (50, 80), (90, 100), (110, 130), (164, 200)]
    moved = load_scenario("paper-platoon", ["vehicles.lead.controller.profile.1.start_s=70"])
    assert (70.0, 90.0) in [(p.start_s, p.end_s) for p in P.leader_phases(moved, "lead")]


def test_errors_below_idm_holds_for_iadm_and_fails_with_the_models_swapped(runs):
    (_, mia), (_, mid) = runs["iadm"], runs["idm"]
    assert all(c.holds for c in P.claims_errors_below_idm(mia, mid))
    swapped = P.claims_errors_below_idm(mid, mia)
    assert [c.holds for c in swapped] == [False, False]
    assert _number(swapped[0].measured, "IADM l1") == pytest.approx(mid["platoon"]["speed_error_l1"], abs=0.5)


def test_jerk_below_1_fails_for_idm_and_a_harsher_k(runs):
    assert P.claim_jerk_below_1(runs["iadm"][1]).holds
    for key, worst in (("idm", 1.812), ("iadm_k3", 20.904)):
        c = P.claim_jerk_below_1(runs[key][1])
        assert not c.holds and max(runs[key][1]["vehicles"][v]["max_abs_jerk_mps3"] for v in
                                   runs[key][1]["platoon"]["vehicles"]) == pytest.approx(worst, abs=1e-3)


def test_jerk_largest_first_fails_when_the_last_cav_jerks_most(runs):
    assert P.claim_jerk_largest_first(runs["iadm"][1]).holds
    c = P.claim_jerk_largest_first(runs["iadm_k3"][1])
    assert not c.holds and c.measured.startswith("largest at cav4 (20.904")


def test_no_jerk_in_steady_states_fails_for_idm_and_for_a_window_without_settling(runs):
    ia = runs["iadm"][0]
    c = P.claim_no_jerk_in_steady_states(ia)
    assert c.holds and f"entered {P.SETTLE_S:g} s after" in c.claim
    assert _number(c.measured, "cav4") < 1e-3
    idm = P.claim_no_jerk_in_steady_states(runs["idm"][0])
    assert not idm.holds and _number(idm.measured, "cav4") == pytest.approx(0.0719, abs=1e-4)
    for settle, cav4 in ((0.0, 0.261), (5.0, 0.0582)):  # windows reaching into the transitions
        w = P.claim_no_jerk_in_steady_states(ia, settle)
        assert not w.holds and _number(w.measured, "cav4") == pytest.approx(cav4, abs=1e-3)


def test_string_stability_fails_when_the_disturbance_grows(runs):
    assert P.claim_string_stability(runs["iadm_pert"][1]).holds
    c = P.claim_string_stability(runs["iadm_pert_tol"][1])
    assert not c.holds and max(runs["iadm_pert_tol"][1]["platoon"]["string_stability"]["speed_peak_ratio"]) > 1


def test_local_stability_checks_speed_and_gap_against_the_scenarios_equilibrium(runs):
    pa = runs["iadm_pert"][0]
    v_eq, g_eq = P.equilibrium_after(pa)
    assert v_eq == 20.0 and g_eq["cav2"] == pytest.approx(2.0 + 20.0 * 0.1)
    c = P.claim_local_stability(pa)
    # the model as written: the speed returns to 20 m/s, the gap stays ~15 m off s^0 + v dt
    assert not c.holds
    assert "cav1 speed 4.263->" in c.measured and "gap 16.60->16.60 m" in c.measured
    # the equilibrium follows the scenario: a disturbance that ends at 18 m/s moves it
    moved = load_scenario("paper-perturbation", ["vehicles.lead.controller.profile.4.target_mps=18"])
    assert P.equilibrium_after(run_inprocess(moved))[0] == 18.0
    # IDM as well: its speed is still 0.0075 m/s off at the end, its gap 3.3 m off
    idm = P.claim_local_stability(runs["idm_pert"][0])
    assert not idm.holds and "cav1 speed 4.676->0.0075 m/s" in idm.measured


def _synthetic(pa: RunResult, gap_converges: bool) -> RunResult:
    """``pa``'s scenario with made-up traces that return to (20 m/s, 4 m) after 150 s (or not in gap)."""
    t = np.asarray(pa.times_s)
    decay = np.where(t < 150, 0.0, np.exp(-(t - 150) / 5.0) * np.sin(np.clip(t - 150, 0, None)) + 0.0)
    traces = {}
    for v in pa.scenario.platoon:
        gap = 4.0 + 3.0 * decay if gap_converges else 4.0 + 3.0 * decay + np.where(t < 150, 0, 2.0)
        traces[v] = SimpleNamespace(speed_mps=20.0 - 4.0 * decay, gap_m=gap, leader=pa.traces[v].leader)
    return RunResult(pa.scenario, "synthetic", pa.times_s, traces, {})


def test_local_stability_holds_where_speed_and_gap_converge(runs):
    pa = runs["iadm_pert"][0]
    assert P.claim_local_stability(_synthetic(pa, True)).holds
    c = P.claim_local_stability(_synthetic(pa, False))
    assert not c.holds and "cav1 speed 2.979->0.00024 m/s, gap 4.23->2.00 m" in c.measured


def test_static_equilibrium_fails_for_idm(runs):
    assert P.claim_static_equilibrium(runs["stop"][0]).holds
    c = P.claim_static_equilibrium(runs["stop_idm"][0])
    assert not c.holds and c.measured.startswith("final gap 1.555 m")


def test_dynamic_equilibrium_fails_as_written_and_holds_on_equilibrium_traces(runs):
    ia = runs["iadm"][0]
    c = P.claim_dynamic_equilibrium(ia)
    assert not c.holds and "t = 79.9, 129.9, 199.9 s" in c.claim and "gap 22.43 m vs 4.50 m" in c.measured
    traces = {}
    for v in ia.scenario.platoon:
        sp = np.asarray(ia.traces[v].speed_mps)
        traces[v] = SimpleNamespace(speed_mps=sp, gap_m=2.0 + sp * 0.1, leader=ia.traces[v].leader)
    assert P.claim_dynamic_equilibrium(RunResult(ia.scenario, "synthetic", ia.times_s, traces, {})).holds


def test_free_road_tells_iadm_from_idm(runs):
    c = P.claim_free_road(runs["free"][0], runs["free_max"][0])
    assert c.holds
    assert abs(runs["free"][0].traces["cav1"].speed_mps[-1] - 25.0) < 1e-12
    idm = P.claim_free_road(runs["free_idm"][0], runs["free_idm_max"][0])
    assert not idm.holds
    # IDM stops short of v^freeflow, by an amount that depends on s^fgap (eq. 10 does not hold)
    v_min, v_max = (runs[k][0].traces["cav1"].speed_mps[-1] for k in ("free_idm", "free_idm_max"))
    assert 25.0 - v_min == pytest.approx(5.53e-3, rel=1e-2) and 25.0 - v_max == pytest.approx(1.42e-3, rel=1e-2)
    assert "25 - 0.00553 m/s" in idm.measured


def test_no_collision_fails_when_the_cav_cannot_brake_hard_enough(runs):
    assert P.claim_no_collision({"stop": runs["stop"][1], "iadm": runs["iadm"][1]}).holds
    c = P.claim_no_collision({"stop_hard": runs["stop_hard"][1]})
    assert not c.holds and c.measured == "stop_hard 2"
    min_gap = runs["stop_hard"][1]["platoon"]["min_gap_m"]
    assert min_gap < 0 and not math.isnan(min_gap)
