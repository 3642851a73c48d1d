"""A lean vehicle process (issue #13, item 3): with the launcher's plan (testbed/config/plan.py) a
vehicle builds its spec from plain data and imports neither pydantic, numpy, YAML, Rerun, MCAP nor
the scenario models; the spec it builds is the one the scenario gives, for every vehicle of every
built-in scenario; the plan file round-trips exactly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from testbed.config.plan import Plan, PlanError, dumps, loads, read_plan, write_plan
from testbed.config.scenario import builtin_names, load_scenario, plan_of, vehicle_specs

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("numpy", "pydantic", "pydantic_core", "yaml", "rerun", "mcap", "matplotlib",
         "testbed.config.scenario", "channel.models", "channel.link", "testbed.record.viewer")

# What ``testbed vehicle --plan`` runs before its session opens: the process parser, the options,
# the vehicle module and its steps from the plan; then what it has imported (numpy: really loaded,
# not just registered by vehicles._numpy), and the repr of every spec (repr tells 1 from 1.0).
CHILD = r"""
import json, sys
plans = json.loads(sys.argv[1])
from testbed.cli import build_parser, _proc_options
import testbed.procs.vehicle as vehicle
from vehicles._numpy import is_loaded
out = {}
for name, path in plans.items():
    args = build_parser("vehicle").parse_args(["vehicle", "--run-dir", "/nonexistent", "--run-id", "r",
                                               "--connect", "tcp/127.0.0.1:7447", "--id", "x", "--plan", path])
    plan = _proc_options(args).load_plan()
    out[name] = [repr(vehicle.Lockstep.for_plan(plan, vid).spec) for vid in plan.ids]
loaded = sorted(m for m in sys.argv[2].split(",")
                if (is_loaded(m) if m == "numpy" else m in sys.modules))
from vehicles._numpy import np
from vehicles.exact import pymin  # an array form: numpy loads on first use
before = is_loaded("numpy")
lazy_ok = not before and pymin(np.asarray([1.0, 3.0]), np.asarray([2.0, 2.0])).tolist() == [1.0, 2.0]     and is_loaded("numpy") and np is sys.modules["numpy"]
print(json.dumps({"specs": out, "loaded": loaded, "lazy_ok": lazy_ok}))
"""


@pytest.fixture(scope="module")
def child(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("plans")
    plans = {name: str(write_plan(plan_of(load_scenario(name)), folder / f"{name}.json")) for name in builtin_names()}
    proc = subprocess.run([sys.executable, "-P", "-c", CHILD, json.dumps(plans), ",".join(HEAVY)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_a_vehicle_with_a_plan_imports_nothing_heavy(child):
    assert child["loaded"] == []


def test_numpy_loads_when_an_array_form_is_used(child):
    assert child["lazy_ok"]


@pytest.mark.parametrize("name", builtin_names())
def test_the_spec_from_the_plan_is_the_scenarios(child, name):
    assert child["specs"][name] == [repr(v) for v in vehicle_specs(load_scenario(name))]


@pytest.mark.parametrize("name", builtin_names())
def test_the_plan_round_trips(tmp_path, name):
    s = load_scenario(name)
    plan = plan_of(s)
    back = read_plan(write_plan(plan, tmp_path / "plan.json"))
    assert back == plan and repr(back) == repr(plan)
    assert list(back.vehicles) == vehicle_specs(s)
    assert (back.step_s, back.n_steps, back.integration) == (s.step_s, s.n_steps, s.integration)


def test_a_plan_keeps_inf_and_nan_and_builds_only_vehicle_types():
    plan = plan_of(load_scenario("paper-platoon"))
    v = plan.vehicles[0]
    odd = Plan(plan.name, plan.step_s, plan.n_steps, plan.integration,
               (type(v)(**{**{f: getattr(v, f) for f in v.__dataclass_fields__}, "initial_position_m": float("inf")}),))
    assert loads(dumps(odd)).vehicles[0].initial_position_m == float("inf")
    text = dumps(plan).replace('"vehicles.vehicle:VehicleSpec"', '"os:getcwd"', 1)
    with pytest.raises(PlanError, match="os:getcwd"):
        loads(text)
    with pytest.raises(PlanError):
        loads(json.dumps({"format": "something else"}))


def test_the_plan_carries_each_vehicles_phase_in_the_step():
    """Real time: the i-th of N vehicles steps at step_s * (phase_start + phase_spread * i / N)
    after each step's instant (timing.phase_start_steps / phase_spread_steps), in scenario order;
    the plan file keeps the two, and a plan written before them reads back with the defaults."""
    s = load_scenario("paper-platoon")
    plan = plan_of(s)
    assert [round(plan.phase_s(vid), 12) for vid in plan.ids] == [0.01, 0.02, 0.03, 0.04, 0.05]
    tight = plan_of(load_scenario("paper-platoon", ["timing.phase_start_steps=0", "timing.phase_spread_steps=0"]))
    assert {tight.phase_s(vid) for vid in tight.ids} == {0.0}
    wide = loads(dumps(plan_of(load_scenario("paper-platoon", ["timing.phase_spread_steps=0.8"]))))
    assert (wide.phase_start_steps, wide.phase_spread_steps) == (0.1, 0.8)
    assert wide.phase_s("cav4") == pytest.approx(0.1 * (0.1 + 0.8 * 4 / 5))
    old = json.loads(dumps(plan))
    del old["phase_start_steps"], old["phase_spread_steps"]
    assert loads(json.dumps(old)) == plan
    with pytest.raises(KeyError):
        plan.phase_s("nobody")


def test_phases_past_the_step_are_refused_naming_the_field():
    with pytest.raises(Exception, match="phase_start_steps \\+ phase_spread_steps must be at most 0.9"):
        load_scenario("paper-platoon", ["timing.phase_start_steps=0.5", "timing.phase_spread_steps=0.5"])
    with pytest.raises(Exception, match="phase_spread_steps"):
        load_scenario("paper-platoon", ["timing.phase_spread_steps=1.5"])
