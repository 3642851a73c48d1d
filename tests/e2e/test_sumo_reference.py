"""SUMO 1.28's own ACC and CACC on paper-platoon (issue #15, item 5): the reference our ports must meet.

``bench.sumo_models.sumo_platoon`` drives SUMO through libsumo on paper-platoon's vehicles and
scripted profile, at SUMO's default parameters except tau, time gaps 0.6 s and 1.0 s. Here:

* SUMO's trajectories are sane and reproducible: the scripted vehicle follows its profile exactly,
  positions follow the integration asked for, nobody collides, and the followers settle at SUMO's
  equilibrium gap minGap + tau v in the leader's uniform phases below the desired speed;
* ``compare`` (max / RMS speed and gap differences per vehicle) tells runs apart: SUMO against SUMO
  with another step length or position update fails the bound;
* ``test_ours_match_sumo``: our ``acc`` / ``cacc`` (vehicles/acc.py, vehicles/cacc.py) on
  paper-platoon with V2X without delay against SUMO, within ``BOUND``. It fails, naming the
  missing module, until those models are registered.

Skipped only where SUMO is not installed (``pip install -e '.[test,bench]'``: eclipse-sumo and
libsumo 1.28 from PyPI).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.sumo import available

try:
    import libsumo  # noqa: F401  (the Python binding is its own wheel, not part of eclipse-sumo)
    HAVE_SUMO = available() is not None
except ImportError:
    HAVE_SUMO = False

if not HAVE_SUMO:
    pytest.skip("SUMO is not installed (pip install -e '.[test,bench]')", allow_module_level=True)

from bench.sumo_models import sumo_platoon  # noqa: E402
from testbed.config.scenario import load_scenario  # noqa: E402
from vehicles.scripted import scripted_speed_mps  # noqa: E402

TAUS_S = (0.6, 1.0)
MODELS = ("ACC", "CACC")
FOLLOWERS = ("cav1", "cav2", "cav3", "cav4")
# SUMO's passenger-car defaults (MSVehicleType / SUMOVTypeParameter), written out so that a SUMO
# release that changes one shows up here and not as a silent drift of the reference.
SUMO_DEFAULTS = {"minGap": 2.5, "accel": 2.6, "decel": 4.5, "emergencyDecel": 9.0}
MIN_GAP_M = SUMO_DEFAULTS["minGap"]
# The leader's uniform phases below the followers' desired speed (25 m/s), and when they end.
UNIFORM_ENDS_S = (130.0, 200.0)
# A literal port of SUMO's law, fed the true leader state at the same step, reproduces SUMO to
# rounding; this bound is what test_ours_match_sumo holds our acc and cacc to.
BOUND = {"speed_max_mps": 1e-6, "gap_max_m": 1e-5}
# Where our port is not SUMO to rounding, the measured difference, bounded and explained (docs/model.md,
# "SUMO comparison"): CACC at 0.6 s agrees exactly until cav2's first step under SUMO's safety cap
# (t = 90.5 s, both cap there); from the next step on cav2 differs by up to 0.0038 m/s (rms 1e-4)
# and its followers by less. The cause is not found yet (SUMO 1.28's C++ was not at hand).
KNOWN = {("CACC", 0.6): {"speed_max_mps": 0.005, "gap_max_m": 0.001}}


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper-platoon")


@pytest.fixture(scope="module")
def runs(scenario):
    """Every (model, tau) once: about 0.8 s each."""
    return {(m, tau): sumo_platoon(scenario, m, tau, SUMO_DEFAULTS) for m in MODELS for tau in TAUS_S}


def compare(ours: dict, sumo: dict) -> dict:
    """Per vehicle of both runs: max and RMS |speed difference| and |gap difference| over the
    samples at the times both have (``t_s``; without it, both on the same grid).

    Returns ``{id: {"speed_max_mps", "speed_rms_mps", "gap_max_m", "gap_rms_m", "samples"}}``; the
    gap terms are NaN for a vehicle with no one ahead.
    """
    out = {}
    for vid in sorted(set(ours) & set(sumo)):
        a, b = ours[vid], sumo[vid]
        ia, ib = _common_samples(a, b)
        report = {"samples": len(ia)}
        for key, name, unit in (("speed_mps", "speed", "mps"), ("gap_m", "gap", "m")):
            diff = np.asarray(a[key], dtype=float)[ia] - np.asarray(b[key], dtype=float)[ib]
            diff = diff[~np.isnan(diff)]
            report[f"{name}_max_{unit}"] = float(np.max(np.abs(diff))) if diff.size else math.nan
            report[f"{name}_rms_{unit}"] = float(np.sqrt(np.mean(diff**2))) if diff.size else math.nan
        out[vid] = report
    return out


def _common_samples(a: dict, b: dict) -> tuple[np.ndarray, np.ndarray]:
    n_a, n_b = len(a["speed_mps"]), len(b["speed_mps"])
    if "t_s" not in a or "t_s" not in b:
        assert n_a == n_b, f"no t_s and {n_a} != {n_b} samples: cannot align"
        return np.arange(n_a), np.arange(n_b)
    ta, tb = np.asarray(a["t_s"]), np.asarray(b["t_s"])
    ib = np.searchsorted(tb, ta).clip(0, len(tb) - 1)
    hit = np.abs(tb[ib] - ta) < 1e-9
    return np.flatnonzero(hit), ib[hit]


def within(report: dict, bound: dict = BOUND) -> list[str]:
    """The vehicles and terms of ``report`` over ``bound`` ('' list: all within)."""
    return [f"{vid}.{key}={r[key]:.3g} > {limit:g}" for vid, r in report.items()
            for key, limit in bound.items() if not r[key] <= limit and not math.isnan(r[key])]


# ---------------------------------------------------------------- SUMO's own runs are sane
def test_the_reference_is_sumo_1_28():
    """The bounds and facts here are SUMO 1.28's (the bench extra asks for >= 1.20): another
    release is another reference, to be checked before the versions are moved."""
    from importlib import metadata

    assert (metadata.version("eclipse-sumo"), metadata.version("libsumo")) == ("1.28.0", "1.28.0")


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("tau", TAUS_S)
def test_scripted_vehicle_follows_its_profile_exactly(runs, scenario, model, tau):
    lead = scenario.vehicle("lead")
    want = [scripted_speed_mps(t, lead.initial_speed_mps, lead.controller.profile)
            for t in runs[model, tau]["lead"]["t_s"]]
    assert np.array_equal(runs[model, tau]["lead"]["speed_mps"], np.array(want))
    assert runs[model, tau]["lead"]["speed_mps"][-1] == 20.0 and len(want) == scenario.n_steps + 1


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("tau", TAUS_S)
def test_no_collision_and_insertion_exact(runs, scenario, model, tau):
    r = runs[model, tau]
    for v in scenario.vehicles:
        assert r[v.id]["position_m"][0] == v.initial_position_m and r[v.id]["speed_mps"][0] == v.initial_speed_mps
    assert max(int(r[vid]["collisions"].max()) for vid in r) == 0
    min_gap = min(float(np.min(r[vid]["gap_m"])) for vid in FOLLOWERS)
    # ACC brakes gently (at most 2.0 m/s2 here) and closes to 10.6 m at tau 0.6; CACC at tau 1.0
    # brakes its initial 2.5 m spacing error at SUMO's emergency deceleration (9 m/s2) in one step.
    assert min_gap > 10.0
    assert min(float(r[vid]["accel_mps2"].min()) for vid in FOLLOWERS) >= -SUMO_DEFAULTS["emergencyDecel"] - 1e-9


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("tau", TAUS_S)
def test_followers_settle_at_sumos_equilibrium_gap(runs, model, tau):
    """gap -> minGap + tau v_leader at the end of the 15 m/s (100-130 s) and 20 m/s (140-200 s)
    phases. CACC reaches it to rounding; ACC's gap-closing law (0.04 /s2 on the spacing error)
    is still closing: 0.02-0.39 m over it, behind."""
    r = runs[model, tau]
    worst_gap_m, worst_speed_mps = 0.0, 0.0
    for end_s in UNIFORM_ENDS_S:
        k = int(round(end_s / 0.1))
        v_lead = r["lead"]["speed_mps"][k]
        for vid in FOLLOWERS:
            err = r[vid]["gap_m"][k] - (MIN_GAP_M + tau * v_lead)
            if model == "ACC":
                assert err > 0.0, (vid, end_s, err)  # closing from behind, never overshooting
            worst_gap_m = max(worst_gap_m, abs(err))
            worst_speed_mps = max(worst_speed_mps, abs(r[vid]["speed_mps"][k] - v_lead))
    if model == "CACC":
        assert worst_gap_m < 1e-9 and worst_speed_mps < 1e-9
    else:
        assert worst_gap_m < 0.4 and worst_speed_mps < 0.05


@pytest.mark.parametrize("model", MODELS)
def test_at_the_desired_speed_the_gap_does_not_close(runs, model):
    """At 80 s the leader has held 25 m/s, the followers' desired speed, for 40 s: SUMO caps their
    speed there, so cav1 cannot catch up (as IADM at v^freeflow: docs/model.md)."""
    k = 800
    for tau in TAUS_S:
        r = runs[model, tau]
        assert r["cav1"]["speed_mps"][k] == 25.0
        assert r["cav1"]["gap_m"][k] - (MIN_GAP_M + tau * 25.0) > 1.5


def test_positions_follow_the_integration_asked_for(scenario):
    """Ballistic (our default): x' = x + (v + v') dt / 2; SUMO's default ("Euler"): x' = x + v' dt,
    our semi_implicit."""
    for method, moved in (("ballistic", lambda v: 0.05 * (v[1:] + v[:-1])), ("semi_implicit", lambda v: 0.1 * v[1:])):
        r = sumo_platoon(scenario, "CACC", 1.0, SUMO_DEFAULTS, integration=method)
        for vid in ("lead", *FOLLOWERS):
            x, v = r[vid]["position_m"], r[vid]["speed_mps"]
            assert np.max(np.abs(np.diff(x) - moved(v))) < 1e-9, (method, vid)
    with pytest.raises(ValueError, match="no SUMO counterpart"):
        sumo_platoon(scenario, "ACC", 1.0, integration="euler")


def test_reproducible_bit_for_bit(runs, scenario):
    again = sumo_platoon(scenario, "CACC", 0.6, SUMO_DEFAULTS)
    for vid, arrays in runs["CACC", 0.6].items():
        for key, values in arrays.items():
            assert np.array_equal(values, again[vid][key], equal_nan=True), (vid, key)
    assert compare(again, runs["CACC", 0.6])["cav4"]["speed_max_mps"] == 0.0


def test_the_time_gap_is_tau(runs):
    """The parameter reaches SUMO: tau 0.6 and 1.0 settle 0.4 s x 20 m/s = 8 m apart."""
    diff = runs["CACC", 1.0]["cav2"]["gap_m"][-1] - runs["CACC", 0.6]["cav2"]["gap_m"][-1]
    assert abs(diff - 8.0) < 1e-9


# ---------------------------------------------------------------- the comparison can fail
def test_compare_reports_sumo_against_itself_as_equal(runs):
    report = compare(runs["ACC", 1.0], runs["ACC", 1.0])
    assert set(report) == {"lead", *FOLLOWERS} and report["cav1"]["samples"] == 2001
    assert within(report) == [] and math.isnan(report["lead"]["gap_max_m"])


@pytest.mark.parametrize("model", MODELS)
def test_compare_fails_another_step_or_position_update(runs, scenario, model):
    """SUMO at 0.05 s steps (compared at the 0.1 s samples) or with its Euler update instead of
    ballistic is not SUMO at 0.1 s ballistic by ``BOUND``, by orders of magnitude."""
    ref = runs[model, 1.0]
    for variant in ({"step_s": 0.05}, {"integration": "semi_implicit"}):
        other = sumo_platoon(scenario, model, 1.0, SUMO_DEFAULTS, **variant)
        report = compare(other, ref)
        assert report["cav1"]["samples"] == 2001
        over = within(report)
        assert over, variant
        worst_gap_m = max(r["gap_max_m"] for vid, r in report.items() if vid != "lead")
        assert worst_gap_m > 1000 * BOUND["gap_max_m"], (variant, worst_gap_m)


# ---------------------------------------------------------------- ours against SUMO (the port)
# Our models, once vehicles/acc.py and vehicles/cacc.py are registered: paper-platoon with every
# CAV's controller replaced by the model at its defaults (SUMO's) and the time gap tau, V2X
# without delay (SUMO reads its leader's state directly). Set TIME_GAP_FIELD to the port's name.
OUR_MODELS = {"ACC": ("acc", "vehicles.acc"), "CACC": ("cacc", "vehicles.cacc")}
TIME_GAP_FIELD = "time_gap_s"


def our_overrides(name: str, tau: float) -> list[str]:
    """The ``--set`` list: each CAV's whole controller replaced (so no IADM field such as
    max_accel_mps2 = 1.5 is carried over), latency 0."""
    return [f"vehicles.{vid}.controller={{model: {name}, {TIME_GAP_FIELD}: {tau}}}" for vid in FOLLOWERS] + [
        "channel.default.latency.value_s=0"]


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("tau", TAUS_S)
def test_ours_match_sumo(runs, model, tau):
    from testbed.common.result import as_arrays
    from testbed.engines.inprocess import run_inprocess
    from vehicles import registry

    name, module = OUR_MODELS[model]
    if name not in registry.names():
        pytest.fail(f"{module} is missing: the scenario schema has no controller.model {name!r} "
                    f"(registered: {', '.join(registry.names())}); this test compares it with SUMO's {model}")
    s = load_scenario("paper-platoon", our_overrides(name, tau))
    ours = as_arrays(run_inprocess(s))
    for vid in ours:
        ours[vid]["t_s"] = np.array([k * s.step_s for k in range(s.n_steps + 1)])
    report = compare(ours, runs[model, tau])
    print(f"\n{model} tau={tau}: " + "; ".join(
        f"{vid} speed max {r['speed_max_mps']:.3g} rms {r['speed_rms_mps']:.3g} m/s, "
        f"gap max {r['gap_max_m']:.3g} rms {r['gap_rms_m']:.3g} m" for vid, r in report.items()))
    assert within(report, KNOWN.get((model, tau), BOUND)) == []
    if (model, tau) in KNOWN:  # the known difference is real (not a stale bound hiding a fix)
        assert within(report) != []


def test_our_overrides_replace_the_whole_controller():
    """The override shape, on a model that exists (idm): every CAV gets the new model at its own
    defaults with the time gap set, the scripted vehicle stays scripted, the latency is 0."""
    before = ["vehicles.*.controller.max_accel_mps2=3.0"]  # an IADM field that IDM also has
    ours = [o.replace("{model: acc, time_gap_s", "{model: idm, time_headway_s") for o in our_overrides("acc", 0.6)]
    s = load_scenario("paper-platoon", before + ours)
    for vid in FOLLOWERS:
        c = s.vehicle(vid).controller
        assert (c.model, c.time_headway_s, c.max_accel_mps2) == ("idm", 0.6, 1.5)  # IDM's default, not 3.0
    assert s.vehicle("lead").controller.model == "scripted"
    assert s.channel.default.latency.value_s == 0.0
