"""Scenario loading, validation and ``--set`` overrides (testbed/config/scenario.py).

Every bad input must raise ScenarioError whose message names the field by its dotted path, vehicles
named by their id (``vehicles.cav2.controller.aggressiveness``), and says what is allowed.
"""

from __future__ import annotations

import copy
from importlib import resources

import pytest
import yaml

from testbed.config.scenario import (
    ScenarioError,
    apply_override,
    builtin_names,
    dump_yaml,
    load_scenario,
    read_raw,
    scenario_from_raw,
)
from vehicles.iadm import IADMParams
from vehicles.idm import IDMParams
from vehicles.scripted import ScriptedParams

PLATOON_IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]


def _problems(exc: pytest.ExceptionInfo) -> list[str]:
    err = exc.value
    assert isinstance(err, ScenarioError)
    assert err.problems, "a ScenarioError must carry at least one problem line"
    assert str(err) == "\n".join(err.lines())  # each problem with the file and line (or --set) it comes from
    return err.problems


def _line_for(problems: list[str], path: str) -> str:
    """The problem line about field ``path`` ('path: what is wrong')."""
    hits = [p for p in problems if p.startswith(f"{path}:")]
    assert hits, f"no problem names {path!r}: {problems}"
    return hits[0]


def _raw() -> dict:
    return read_raw("paper-platoon")[0]


# ---------------------------------------------------------------- schema: unknown keys, ranges, types
SCHEMA_CASES = [
    # id, --set overrides, field path the message must name, words it must contain
    ("unknown-top-level-key", ["colour=red"], "colour", ["unknown field"]),
    ("unknown-vehicle-key", ["vehicles.cav2.wheels=4"], "vehicles.cav2.wheels", ["unknown field"]),
    ("unknown-controller-key", ["vehicles.cav2.controller.turbo=1"],
     "vehicles.cav2.controller.turbo", ["unknown field"]),
    ("unknown-sensor-key", ["vehicles.cav3.sensor.fov_deg=90"], "vehicles.cav3.sensor.fov_deg",
     ["unknown field"]),
    ("step-zero", ["step_s=0"], "step_s", ["greater than 0", "got 0"]),
    ("duration-negative", ["duration_s=-5"], "duration_s", ["greater than 0", "got -5"]),
    ("aggressiveness-negative", ["vehicles.cav2.controller.aggressiveness=-1"],
     "vehicles.cav2.controller.aggressiveness", ["greater than 0", "got -1"]),
    ("aggressiveness-too-large", ["vehicles.cav2.controller.aggressiveness=101"],
     "vehicles.cav2.controller.aggressiveness", ["less than or equal to 100", "got 101"]),
    ("initial-speed-negative", ["vehicles.cav1.initial_speed_mps=-5"],
     "vehicles.cav1.initial_speed_mps", ["greater than or equal to 0", "got -5"]),
    ("sensor-range-zero", ["vehicles.cav3.sensor.range_m=0"], "vehicles.cav3.sensor.range_m",
     ["greater than 0"]),
    ("v2x-timeout-zero", ["vehicles.cav4.v2x.timeout_s=0"], "vehicles.cav4.v2x.timeout_s",
     ["greater than 0"]),
    ("string-for-float-controller", ["vehicles.cav2.controller.max_accel_mps2=fast"],
     "vehicles.cav2.controller.max_accel_mps2", ["valid number", "'fast'"]),
    ("string-for-float-top", ["step_s=fast"], "step_s", ["valid number", "'fast'"]),
    ("float-for-int-seed", ["seed=1.5"], "seed", ["valid integer", "1.5"]),
    ("seed-negative", ["seed=-1"], "seed", ["greater than or equal to 0"]),
    ("fusion-policy-enum", ["vehicles.cav2.fusion.policy=bogus"], "vehicles.cav2.fusion.policy",
     ["'v2x_first'", "'sensor_first'", "'min'", "'bogus'"]),
    ("extrapolation-enum", ["vehicles.cav1.v2x.extrapolation=spline"],
     "vehicles.cav1.v2x.extrapolation", ["'none'", "'constant_speed'", "'constant_accel'"]),
    ("integration-enum", ["integration=rk4"], "integration",
     ["'ballistic'", "'euler'", "'semi_implicit'"]),
    ("role-enum", ["vehicles.cav2.role=robot"], "vehicles.cav2.role",
     ["'scripted'", "'cav'", "'human'"]),
    ("gap-error-enum", ["metrics.gap_error=absolute"], "metrics.gap_error",
     ["'reference'", "'equilibrium'"]),
    # what pydantic's lax mode would silently convert: true -> 1.0, 1 -> true
    ("bool-for-float", ["duration_s=true"], "duration_s", ["expected a number", "got true"]),
    ("bool-for-int", ["seed=false"], "seed", ["expected a number", "got false"]),
    ("bool-for-float-in-channel", ["channel.pdr.value=true"], "channel.default.pdr.value",
     ["expected a number", "got true"]),
    ("int-for-bool", ["vehicles.cav1.connected=1"], "vehicles.cav1.connected",
     ["expected true or false", "got 1"]),
    # the realtime fidelity limits (timing:): seconds > 0 and at most 60, fractions in [0, 1]
    ("timing-jitter-zero", ["timing.max_step_jitter_p99_s=0"], "timing.max_step_jitter_p99_s",
     ["greater than 0", "got 0"]),
    ("timing-latency-error-too-large", ["timing.max_latency_error_p99_s=61"], "timing.max_latency_error_p99_s",
     ["less than or equal to 60", "got 61"]),
    ("timing-overrun-fraction-above-one", ["timing.max_step_overrun_fraction=1.5"],
     "timing.max_step_overrun_fraction", ["less than or equal to 1", "got 1.5"]),
    ("timing-late-fraction-negative", ["timing.max_late_delivery_fraction=-0.1"],
     "timing.max_late_delivery_fraction", ["greater than or equal to 0", "got -0.1"]),
    ("timing-string", ["timing.max_step_jitter_p99_s=fast"], "timing.max_step_jitter_p99_s",
     ["valid number", "'fast'"]),
    ("timing-bool", ["timing.max_step_overrun_fraction=true"], "timing.max_step_overrun_fraction",
     ["expected a number", "got true"]),
    ("timing-unknown-key", ["timing.max_jitter_s=0.001"], "timing.max_jitter_s", ["unknown field"]),
]


@pytest.mark.parametrize("overrides, path, words", [c[1:] for c in SCHEMA_CASES],
                         ids=[c[0] for c in SCHEMA_CASES])
def test_schema_error_names_field_and_what_is_allowed(overrides, path, words):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", overrides)
    line = _line_for(_problems(exc), path)
    for word in words:
        assert word in line, f"{word!r} missing from {line!r}"


def test_unknown_controller_model_lists_the_models():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", ["vehicles.cav2.controller.model=pid"])
    (line,) = [p for p in _problems(exc) if p.startswith("vehicles.cav2.controller")]
    assert "'pid'" in line and "model" in line
    for tag in ("'iadm'", "'idm'", "'scripted'"):
        assert tag in line


def test_missing_required_field_is_named():
    raw = _raw()
    del raw["vehicles"][2]["initial_speed_mps"]
    with pytest.raises(ScenarioError) as exc:
        scenario_from_raw(raw)
    assert "required" in _line_for(_problems(exc), "vehicles.cav2.initial_speed_mps").lower()


def test_all_schema_errors_reported_at_once():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", ["step_s=0", "vehicles.cav3.controller.aggressiveness=-1",
                                        "vehicles.lead.wheels=4"])
    problems = _problems(exc)
    for path in ("step_s", "vehicles.cav3.controller.aggressiveness", "vehicles.lead.wheels"):
        _line_for(problems, path)
    assert len(problems) == 3


def test_schema_errors_from_a_file_name_vehicles_by_id(tmp_path):
    raw = _raw()
    raw["vehicles"][3]["controller"]["aggressiveness"] = 0  # cav3
    raw["vehicles"][4]["sensor"]["range_m"] = -1  # cav4
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(raw), encoding="utf-8")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(str(f))
    problems = _problems(exc)
    assert "greater than 0" in _line_for(problems, "vehicles.cav3.controller.aggressiveness")
    assert "greater than 0" in _line_for(problems, "vehicles.cav4.sensor.range_m")


def test_security_signing_defaults_on_and_yaml_off_is_false(tmp_path):
    """``security: {signing: off}`` (YAML 1.1's ``off`` is the boolean false) turns signed beacons off;
    the section is strict like the rest, and a resolved scenario keeps it."""
    assert load_scenario("paper-platoon").security.signing is True
    text = yaml.safe_dump(_raw(), sort_keys=False) + "security: {signing: off}\n"
    f = tmp_path / "unsigned.yaml"
    f.write_text(text, encoding="utf-8")
    s = load_scenario(str(f))
    assert s.security.signing is False
    assert yaml.safe_load(dump_yaml(s))["security"] == {"signing": False, "verify": "on_demand"}
    f.write_text(yaml.safe_dump(_raw(), sort_keys=False) + "security: {signing: maybe, keys: 3}\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(str(f))
    problems = _problems(exc)
    assert _line_for(problems, "security.signing") and _line_for(problems, "security.keys")


# ---------------------------------------------------------------- semantics
SEMANTIC_CASES = [
    ("duplicate-ids", ["vehicles.cav3.id=cav2"], "vehicles", ["duplicate", "cav2"]),
    ("duration-not-multiple-of-step", ["duration_s=200.05"], "duration_s",
     ["whole number of step_s", "0.1", "200.05"]),
    ("cav-with-scripted-model", ["vehicles.cav2.controller.model=scripted"],
     "vehicles.cav2.controller.model", ["role cav needs iadm or idm", "scripted"]),
    ("scripted-with-iadm-model", ["vehicles.lead.controller.model=iadm"],
     "vehicles.lead.controller.model", ["role scripted needs scripted", "iadm"]),
    # cav2's front bumper at 58 m is ahead of cav1's rear bumper (60 - 5 = 55 m): they overlap.
    ("overlap-at-t0", ["vehicles.cav2.initial_position_m=58"], "vehicles.cav2.initial_position_m",
     ["overlaps cav1", "t=0"]),
    ("human-without-sensor", ["vehicles.cav4.role=human", "vehicles.cav4.sensor=null"],
     "vehicles.cav4.sensor", ["human", "sensor"]),
    ("platoon-unknown-id", ["metrics.platoon=[cav1, ghost]"], "metrics.platoon",
     ["'ghost'", "known: lead, cav1, cav2, cav3, cav4"]),
    ("reference-not-in-platoon", ["metrics.reference=lead"], "metrics.reference",
     ["'lead'", "not in the platoon", "cav1"]),
    ("window-past-the-end", ["metrics.window_s=[0, 300]"], "metrics.window_s",
     ["0 <= start < end <= duration_s", "200.0", "300"]),
    ("window-reversed", ["metrics.window_s=[50, 20]"], "metrics.window_s", ["start < end"]),
    ("stability-window-negative", ["metrics.stability_window_s=[-1, 10]"],
     "metrics.stability_window_s", ["0 <= start"]),
    ("window-outside-shortened-run", ["duration_s=20", "metrics.stability_window_s=[150, 200]"],
     "metrics.stability_window_s", ["duration_s (20.0)"]),
]


@pytest.mark.parametrize("overrides, path, words", [c[1:] for c in SEMANTIC_CASES],
                         ids=[c[0] for c in SEMANTIC_CASES])
def test_semantic_error_names_field(overrides, path, words):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", overrides)
    line = _line_for(_problems(exc), path)
    for word in words:
        assert word in line, f"{word!r} missing from {line!r}"


def test_touching_vehicles_at_t0_are_allowed():
    # cav2 front at 55 m, cav1 rear at 60 - 5 = 55 m: bumper to bumper, gap exactly 0, no overlap
    s = load_scenario("paper-platoon", ["vehicles.cav2.initial_position_m=55"])
    assert s.vehicle("cav2").initial_position_m == 55.0


def test_channel_link_with_unknown_vehicle():
    raw = _raw()
    raw["channel"] = {"links": [{"sender": "lead", "receiver": "ghost"}]}
    with pytest.raises(ScenarioError) as exc:
        scenario_from_raw(raw)
    assert "'ghost'" in _line_for(_problems(exc), "channel.links.0.receiver")


# ---------------------------------------------------------------- reading files and names
def test_yaml_that_does_not_parse(tmp_path):
    f = tmp_path / "broken.yaml"
    f.write_text("name: x\nvehicles: [unclosed\n  - id: a\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(str(f))
    (line,) = _problems(exc)
    assert line.startswith("scenario:") and "not valid YAML" in line


@pytest.mark.parametrize("text", ["- a\n- b\n", "just a string\n", ""], ids=["list", "scalar", "empty"])
def test_top_level_not_a_mapping(tmp_path, text):
    f = tmp_path / "s.yaml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(str(f))
    (line,) = _problems(exc)
    assert line == "scenario: the top level must be a mapping of fields"


def test_unknown_scenario_name_lists_builtins():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("no-such-scenario")
    (line,) = _problems(exc)
    assert "'no-such-scenario'" in line and "neither a file nor a built-in" in line
    for name in builtin_names():
        assert name in line


def test_builtin_names():
    names = builtin_names()
    assert names == sorted(names)
    assert {"paper-platoon", "paper-perturbation", "stop", "free-road"} <= set(names)


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_validates_and_round_trips(name):
    s = load_scenario(name)
    assert s.name == name
    assert s.n_steps * s.step_s == pytest.approx(s.duration_s)
    again = scenario_from_raw(yaml.safe_load(dump_yaml(s)))
    assert again == s


def test_paper_platoon_contents():
    s = load_scenario("paper-platoon")
    assert [v.id for v in s.vehicles] == PLATOON_IDS
    assert [v.initial_position_m for v in s.vehicles] == [80.0, 60.0, 40.0, 20.0, 0.0]
    assert all(v.initial_speed_mps == 15.0 for v in s.vehicles)
    assert (s.step_s, s.duration_s, s.n_steps, s.seed) == (0.1, 200.0, 2000, 0)
    assert s.platoon == ["cav1", "cav2", "cav3", "cav4"] and s.reference == "cav1"
    assert isinstance(s.vehicle("lead").controller, ScriptedParams)
    for vid in s.platoon:
        c = s.vehicle(vid).controller
        assert isinstance(c, IADMParams)
        assert (c.max_accel_mps2, c.max_decel_mps2, c.free_flow_speed_mps, c.aggressiveness) == (
            1.5, 1.5, 25.0, 1.0)


def test_round_trip_paper_platoon_equals_original():
    s = load_scenario("paper-platoon")
    text = dump_yaml(s)
    again = scenario_from_raw(yaml.safe_load(text))
    assert again == s
    assert dump_yaml(again) == text  # and the text is a fixed point


def test_round_trip_with_channel_link_override():
    raw = _raw()
    raw["channel"] = {"links": [{"sender": "lead", "receiver": "cav1",
                                 "pdr": {"kind": "constant", "value": 0.9}}]}
    s = scenario_from_raw(raw)
    assert s.link_model("lead", "cav1").pdr.value == 0.9
    assert s.link_model("cav1", "cav2") == s.channel.default
    assert scenario_from_raw(yaml.safe_load(dump_yaml(s))) == s


# ---------------------------------------------------------------- --set overrides
@pytest.mark.parametrize("assignment, key, value, kind", [
    ("seed=7", "seed", 7, int),
    ("step_s=0.05", "step_s", 0.05, float),
    ("duration_s=20", "duration_s", 20, int),
    ("description=hello world", "description", "hello world", str),
    ("integration=euler", "integration", "euler", str),
])
def test_override_values_are_parsed(assignment, key, value, kind):
    raw = _raw()
    before = copy.deepcopy(raw)
    out = apply_override(raw, assignment)
    assert out[key] == value and type(out[key]) is kind
    assert raw == before, "apply_override must not change its input"


def test_override_seed_through_load_scenario():
    s = load_scenario("paper-platoon", ["seed=7", "step_s=0.05", "duration_s=10"])
    assert s.seed == 7 and isinstance(s.seed, int)
    assert (s.step_s, s.duration_s, s.n_steps) == (0.05, 10.0, 200)


def test_override_value_may_contain_equals_sign():
    out = apply_override(_raw(), "description=a=b")
    assert out["description"] == "a=b"


def test_override_vehicle_by_id_changes_only_that_vehicle():
    base = load_scenario("paper-platoon")
    s = load_scenario("paper-platoon", ["vehicles.cav3.initial_speed_mps=12.5"])
    assert s.vehicle("cav3").initial_speed_mps == 12.5
    for vid in ("lead", "cav1", "cav2", "cav4"):
        assert s.vehicle(vid) == base.vehicle(vid)


def test_override_unknown_id_names_it_and_lists_known():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", ["vehicles.cav9.initial_speed_mps=1"])
    (line,) = _problems(exc)
    assert line.startswith("vehicles.cav9:")
    assert "'cav9'" in line and "known: lead, cav1, cav2, cav3, cav4" in line


@pytest.mark.parametrize("index, vid", [("0", "lead"), ("1", "cav1"), ("4", "cav4"), ("-1", "cav4")])
def test_override_vehicle_by_index(index, vid):
    s = load_scenario("paper-platoon", [f"vehicles.{index}.length_m=4.5"])
    assert [v.id for v in s.vehicles if v.length_m == 4.5] == [vid]


def test_wildcard_model_idm_switches_every_cav_and_leaves_lead():
    base = load_scenario("paper-platoon")
    notes: list[str] = []
    s = load_scenario("paper-platoon", ["vehicles.*.controller.model=idm"], notes)
    assert s.vehicle("lead") == base.vehicle("lead")
    assert isinstance(s.vehicle("lead").controller, ScriptedParams)
    assert len(s.vehicle("lead").controller.profile) == 3
    for vid in ("cav1", "cav2", "cav3", "cav4"):
        c = s.vehicle(vid).controller
        assert isinstance(c, IDMParams)
        # the fields IDM shares with the YAML's IADM controller are kept
        assert (c.max_accel_mps2, c.max_decel_mps2, c.free_flow_speed_mps) == (1.5, 1.5, 25.0)
        assert s.vehicle(vid).sensor == base.vehicle(vid).sensor
    assert notes == []  # the built-in's controllers only have fields IDM also has


def test_wildcard_applies_to_non_controller_fields_of_every_vehicle():
    s = load_scenario("paper-platoon", ["vehicles.*.sensor.range_m=120"])
    assert [v.sensor.range_m for v in s.vehicles] == [120.0] * 5


def test_switching_model_drops_fields_and_notes_it():
    notes: list[str] = []
    s = load_scenario("paper-platoon", ["vehicles.cav2.controller.aggressiveness=2",
                                        "vehicles.cav2.controller.decel_sign=positive",
                                        "vehicles.cav2.controller.model=idm"], notes)
    assert isinstance(s.vehicle("cav2").controller, IDMParams)
    assert isinstance(s.vehicle("cav1").controller, IADMParams)
    (note,) = notes
    assert note.startswith("vehicles.cav2.controller.model:")
    assert "idm" in note and "aggressiveness" in note and "decel_sign" in note
    assert "max_accel_mps2" not in note  # kept: IDM has it


def test_switching_to_the_same_model_drops_nothing():
    notes: list[str] = []
    s = load_scenario("paper-platoon", ["vehicles.cav2.controller.aggressiveness=2",
                                        "vehicles.cav2.controller.model=iadm"], notes)
    assert notes == [] and s.vehicle("cav2").controller.aggressiveness == 2.0


def test_builtin_uses_anchor_merges():
    """Precondition of the next test: the built-in shares one controller mapping between CAVs."""
    text = resources.files("scenarios").joinpath("paper-platoon.yaml").read_text("utf-8")
    assert "<<: *cav" in text
    plain = yaml.safe_load(text)
    assert plain["vehicles"][1]["controller"] is plain["vehicles"][2]["controller"]


def test_override_one_anchor_merged_vehicle_leaves_the_others():
    """Regression: `vehicles.cav1.controller.aggressiveness=0.5` must not reach cav2 via `<<: *cav`."""
    s = load_scenario("paper-platoon", ["vehicles.cav1.controller.aggressiveness=0.5"])
    assert s.vehicle("cav1").controller.aggressiveness == 0.5
    for vid in ("cav2", "cav3", "cav4"):
        assert s.vehicle(vid).controller.aggressiveness == 1.0
    # the same on the raw level: read_raw hands out unshared mappings
    raw = apply_override(_raw(), "vehicles.cav1.controller.aggressiveness=0.5")
    assert [v["controller"].get("aggressiveness") for v in raw["vehicles"][1:]] == [0.5, None, None, None]


def test_override_model_of_one_anchor_merged_vehicle():
    s = load_scenario("paper-platoon", ["vehicles.cav3.controller.model=idm"])
    assert [type(s.vehicle(v).controller) for v in ("cav1", "cav2", "cav3", "cav4")] == [
        IADMParams, IADMParams, IDMParams, IADMParams]


@pytest.mark.parametrize("assignment", ["vehicles..x=1", ".seed=1", "seed.=1", "=5"])
def test_override_empty_path_component(assignment):
    with pytest.raises(ScenarioError) as exc:
        apply_override(_raw(), assignment)
    (line,) = _problems(exc)
    assert "empty component" in line and repr(assignment) in line


@pytest.mark.parametrize("assignment", ["seed", "vehicles.cav1.length_m"])
def test_override_without_equals(assignment):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", [assignment])
    (line,) = _problems(exc)
    assert "expected PATH=VALUE" in line and repr(assignment) in line


def test_override_into_a_scalar():
    with pytest.raises(ScenarioError) as exc:
        apply_override(_raw(), "name.x=1")
    (line,) = _problems(exc)
    assert line.startswith("name.x:") and "not a mapping" in line


def test_override_creates_missing_sections():
    # neither the lead's `fusion` nor the top-level `channel` is in the YAML: --set creates them
    s = load_scenario("paper-platoon", ["vehicles.lead.fusion.policy=min", "channel.default.range_m=250"])
    assert s.vehicle("lead").fusion.policy == "min"
    assert s.vehicle("cav1").fusion.policy == "v2x_first"
    assert s.channel.default.range_m == 250.0
    assert s.link_model("cav1", "cav2").range_m == 250.0


@pytest.mark.parametrize("assignment, get, value", [
    ("channel.default.pdr.value=0.8", lambda m: m.pdr.value, 0.8),
    ("channel.default.latency.value_s=0.05", lambda m: m.latency.value_s, 0.05),
])
def test_override_one_field_of_a_defaulted_channel_model(assignment, get, value):
    """Setting one field of a defaulted tagged union (no `kind` given) keeps the default kind."""
    s = load_scenario("paper-platoon", [assignment])
    assert get(s.channel.default) == value
    assert get(s.link_model("cav1", "cav2")) == value


# ---------------------------------------------------------------- regressions of bugs found in review
def test_interface_md_channel_override_example():
    s = load_scenario("paper-platoon", ["channel.pdr.value=0.8", "vehicles.cav2.controller.model=idm"])
    assert s.link_model("cav1", "cav2").pdr.value == 0.8


def test_controller_without_model_lists_the_models():
    raw = _raw()
    raw["vehicles"][2]["controller"] = {"aggressiveness": 2.0}
    with pytest.raises(ScenarioError) as exc:
        scenario_from_raw(raw)
    line = _line_for(_problems(exc), "vehicles.cav2.controller.model")
    assert "iadm" in line and "idm" in line


def test_platoon_listing_a_vehicle_twice_is_an_error():
    raw = _raw()
    raw["metrics"]["platoon"] = ["cav1", "cav2", "cav2"]
    with pytest.raises(ScenarioError) as exc:
        scenario_from_raw(raw)
    assert "metrics.platoon" in str(exc.value) and "twice" in str(exc.value)


def test_channel_shorthand_merges_over_the_default():
    s = load_scenario("lossy-v2x", ["channel.pdr.value=0.6"])
    assert s.channel.default.pdr.value == 0.6
    assert s.channel.default.drops.mean_burst_len == 3  # the rest of the default is kept
    s2 = load_scenario("lossy-v2x", ["channel.latency={kind: constant, value_s: 0.05}"])
    assert s2.channel.default.latency.value_s == 0.05


@pytest.mark.parametrize("assignment, key, value", [("step_s=1e-2", "step_s", 0.01), ("duration_s=2e2", "duration_s", 200.0)])
def test_exponent_notation_is_a_number(assignment, key, value):
    # PyYAML (YAML 1.1) reads 1e-2 as a string; it is still the number it reads as
    assert getattr(load_scenario("paper-platoon", [assignment]), key) == value


def test_wildcard_misbehaviour_is_set_on_the_receivers_only_and_a_detector_that_checks_nothing_is_refused():
    s = load_scenario("mixed-traffic", ["vehicles.*.misbehaviour.enabled=true", "vehicles.*.misbehaviour.noise_sigmas=3"])
    on = {v.id: (v.misbehaviour.enabled, v.misbehaviour.noise_sigmas) for v in s.vehicles}
    assert on == {"lead": (False, 4.0), "cav1": (True, 3.0), "cav2": (True, 3.0), "human1": (False, 4.0),
                  "cav4": (True, 3.0)}
    connected_human = load_scenario("mixed-traffic", ["vehicles.human1.connected=true",
                                                      "vehicles.*.misbehaviour.enabled=true"])
    assert connected_human.vehicle("human1").misbehaviour.enabled  # it receives: its detector checks
    for vid, why in (("lead", "is scripted"), ("human1", "is not connected")):
        with pytest.raises(ScenarioError) as e:
            load_scenario("mixed-traffic", [f"vehicles.{vid}.misbehaviour.enabled=true"])
        assert f"vehicles.{vid}.misbehaviour.enabled: {vid} {why}" in str(e.value)
