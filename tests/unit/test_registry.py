"""The controller registry: every registered model's two forms are one model.

* contract: each model's params carry its tag, its scalar step returns ``speed_next_mps``, ``bound``
  (one of ``bounds``) and every name of ``internals``; the scenario schema, the batch engine's bound
  names and the recorded columns follow the registry;
* field coverage: every field of a model's params is read by both forms: perturbing it moves the
  scalar output and the array output (on the same inputs), and they stay bit-equal;
* twins: on random inputs, over random params within their bounds, the array step equals the
  scalar step bit for bit (the failing case shrunk and printed by hypothesis).

The whole-run property test (random scenarios, batch == inprocess) is tests/unit/test_batch_property.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from testbed.engines.batch import BOUND_NAMES
from testbed.common.result import INTERNAL_KEYS
from testbed.config.scenario import CONTROLLER_TYPES, ScenarioError, load_scenario
from vehicles import registry

MODELS = registry.models()
DT = 0.1


def _inputs(n: int, seed: int):
    """Speeds, fused gaps and leader speeds spanning every branch: free road, close leaders, equal
    speeds (the 16a/16b switch), negative radicands, standstill."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.0, 30.0, n)
    gap = np.concatenate([rng.uniform(0.0, 10.0, n // 4), rng.uniform(0.0, 300.0, n - n // 4)])
    leader = rng.uniform(0.0, 30.0, n)
    equal = rng.random(n) < 0.15
    leader[equal] = speed[equal] + rng.uniform(-0.05, 0.05, equal.sum())
    leader = np.maximum(leader, 0.0)
    speed[rng.random(n) < 0.05] = 0.0
    near = rng.random(n) < 0.08  # near a 1 s time gap at 25 m/s: the fine gap modes of SUMO's ACC/CACC
    speed[near], leader[near] = 25.0, 25.0 + rng.uniform(-0.1, 0.1, near.sum())
    gap[near] = rng.uniform(24.5, 27.5, near.sum())
    tight = rng.random(n) < 0.06  # a slower car under a metre past SUMO's minGap: SUMO's safety cap binds
    speed[tight] = rng.uniform(4, 9, tight.sum())
    leader[tight], gap[tight] = speed[tight] * rng.uniform(0.2, 0.9, tight.sum()), rng.uniform(2.6, 3.3, tight.sum())
    has = rng.random(n) < 0.85
    gap[~has] = np.where(rng.random((~has).sum()) < 0.5, np.inf, 250.0)
    return speed, gap, leader, has


def _extra(model, n: int, start: int = 0) -> dict:
    """Random extra inputs and memory of an extended model (registry.EXTRA_INPUTS), as arrays: the
    entries start..start+n of one fixed draw, so element i is the same whatever the slice."""
    rng = np.random.default_rng(3)
    N = 4096
    values = {"accel_mps2": rng.uniform(-5, 3, N), "v2x_fresh": rng.random(N) < 0.6,
              "leader_accel_mps2": rng.uniform(-5, 3, N)}
    values["leader_accel_mps2"][~values["v2x_fresh"]] = np.nan  # as the engines give it
    out = {key: values[key][start:start + n] for key in model.inputs}
    out["memory"] = tuple((np.where(rng.random(N) < 0.5, 0.0, 1.0) if init in (0.0, 1.0) else
                           rng.uniform(-1, 1, N))[start:start + n] for _, init in model.memory)
    return out


def _scalar_extra(ex: dict, i: int) -> dict:
    return {k: (tuple(float(m[i]) for m in v) if k == "memory" else v[i].item()) for k, v in ex.items()}


def _scalar(model, params, speed, gap, leader, has, start: int = 0) -> list[tuple]:
    out = []
    ex = _extra(model, len(speed), start) if model.extended else None
    for i in range(len(speed)):
        args = (float(speed[i]), float(gap[i]), float(leader[i]) if has[i] else None, params, DT)
        if ex is None:
            t, mem = model.step(*args), ()
        else:
            t = model.step(*args, _scalar_extra(ex, i))
            mem = t.memory
        out.append((t.speed_next_mps, t.bound, *(getattr(t, k) for k in model.internals), *mem))
    return out


def _arrays(model, rows, speed, gap, leader, has) -> list[tuple]:
    args = (speed[None], gap[None], leader[None], has[None], model.arrays(rows), DT)
    if model.extended:
        ex = {k: (tuple(m[None] for m in v) if k == "memory" else v[None])
              for k, v in _extra(model, len(speed)).items()}
        got = model.step_arrays(*args, ex)
        mem = got["memory"]
    else:
        got, mem = model.step_arrays(*args), ()
    return [(float(got["speed_next_mps"][0, i]), model.bounds[got["bound"][0, i]],
             *(float(got[k][0, i]) for k in model.internals), *(float(m[0, i]) for m in mem))
            for i in range(len(speed))]


def _same(a: list[tuple], b: list[tuple]) -> bool:
    return all(x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
               for ra, rb in zip(a, b) for x, y in zip(ra, rb))


def _bounds_of(field) -> tuple[float, float, bool, bool]:
    lo, hi, lo_open, hi_open = -1e9, 1e9, False, False
    for m in field.metadata:
        if hasattr(m, "gt"):
            lo, lo_open = float(m.gt), True
        if hasattr(m, "ge"):
            lo = float(m.ge)
        if hasattr(m, "lt"):
            hi, hi_open = float(m.lt), True
        if hasattr(m, "le"):
            hi = float(m.le)
    return lo, hi, lo_open, hi_open


def _fields(model) -> dict:
    """Every params field but the tag, as pydantic reads it (annotation, constraints, default)."""
    from pydantic.fields import FieldInfo

    hints = typing.get_type_hints(model.params, include_extras=True)
    return {f.name: FieldInfo.from_annotated_attribute(hints[f.name], f.default)
            for f in dataclasses.fields(model.params) if f.name != "model"}


def _other_value(field):
    """A valid value of ``field`` other than its default: every other literal, or a float moved well."""
    if typing.get_origin(field.annotation) is typing.Literal:
        return [v for v in typing.get_args(field.annotation) if v != field.default]
    lo, hi, _, _ = _bounds_of(field)
    d = float(field.default)
    for cand in (d * 1.7 + 0.3, d * 0.4, (d + hi) / 2, (d + lo) / 2 if lo > -1e9 else d - 1.0):
        if lo < cand < hi and cand != d:
            return [cand]
    raise AssertionError(f"no other value for {field}")


# ---------------------------------------------------------------- contract
def test_the_builtin_models_are_registered_in_order():
    assert registry.names()[:2] == ["iadm", "idm"]
    assert INTERNAL_KEYS == registry.internal_keys()
    assert INTERNAL_KEYS[:4] == ("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps")
    assert BOUND_NAMES == (*registry.bound_names(), "script")
    assert set(CONTROLLER_TYPES) == {*registry.names(), "scripted"}


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_a_scalar_step_returns_what_the_model_declares(model):
    speed, gap, leader, has = _inputs(300, 1)
    seen = set()
    ex = _extra(model, 300) if model.extended else None
    for i in range(300):
        args = (float(speed[i]), float(gap[i]), float(leader[i]) if has[i] else None, model.params(), DT)
        if ex is None:
            t = model.step(*args)
        else:
            t = model.step(*args, _scalar_extra(ex, i))
            assert len(t.memory) == len(model.memory) and all(isinstance(m, float) for m in t.memory)
        assert t.bound in model.bounds
        seen.add(t.bound)
        for key in model.internals:
            assert isinstance(getattr(t, key), float), key
    assert len(seen) >= 2  # the inputs reach several branches


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_the_scenario_takes_every_registered_model(model):
    s = load_scenario("paper-platoon", [f"vehicles.*.controller.model={model.name}"])
    assert {v.controller.model for v in s.vehicles if v.role == "cav"} == {model.name}


def test_an_unregistered_model_is_refused_naming_the_registered_ones():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", ["vehicles.cav1.controller.model=nosuch"])
    assert any("iadm" in p and "idm" in p for p in exc.value.problems), exc.value.problems


def test_registering_needs_a_tag_and_distinct_internals():
    m = registry.get("idm")
    with pytest.raises(ValueError, match="model = 'other'"):
        registry.ControllerModel("other", m.params, m.step, m.arrays, m.step_arrays, m.internals, m.bounds)
    with pytest.raises(ValueError, match="distinct"):
        registry.ControllerModel("idm", m.params, m.step, m.arrays, m.step_arrays, ("bound",), m.bounds)
    with pytest.raises(ValueError, match="registered twice"):
        registry.register(registry.ControllerModel("idm", m.params, m.step, m.arrays, m.step_arrays,
                                                   m.internals[:2], m.bounds))


# ---------------------------------------------------------------- field coverage
FIELD_CASES = [(m, name, value) for m in MODELS for name, f in _fields(m).items() for value in _other_value(f)]


@pytest.mark.parametrize("model, name, value", FIELD_CASES, ids=lambda x: getattr(x, "name", str(x)))
def test_every_params_field_moves_both_forms(model, name, value):
    speed, gap, leader, has = _inputs(2000, 7)
    base, moved = model.params(), model.params(**{name: value})
    s0, s1 = _scalar(model, base, speed, gap, leader, has), _scalar(model, moved, speed, gap, leader, has)
    a0, a1 = _arrays(model, [[base] * len(speed)], speed, gap, leader, has), \
        _arrays(model, [[moved] * len(speed)], speed, gap, leader, has)
    assert not _same(s0, s1), f"{model.name}.{name}={value!r} does not change the scalar step"
    assert not _same(a0, a1), f"{model.name}.{name}={value!r} is ignored by the array step"
    assert _same(s1, a1), f"{model.name}.{name}={value!r}: the two forms differ"


def test_a_broken_twin_is_caught():
    """An array step that ignores a field (here IDM's time headway) fails the coverage check."""
    m = registry.get("idm")

    def ignores_headway(rows):
        p = m.arrays(rows)
        return type(p)(**{**p.__dict__, "time_headway_s": np.full_like(p.time_headway_s, 0.1)})

    broken = dataclasses.replace(m, arrays=ignores_headway)
    speed, gap, leader, has = _inputs(2000, 7)
    moved = m.params(time_headway_s=1.0)
    a0 = _arrays(broken, [[m.params()] * len(speed)], speed, gap, leader, has)
    a1 = _arrays(broken, [[moved] * len(speed)], speed, gap, leader, has)
    assert _same(a0, a1) and not _same(_scalar(m, moved, speed, gap, leader, has), a1)


# ---------------------------------------------------------------- twins on random params
def params_strategy(model):
    parts = {}
    for name, f in _fields(model).items():
        if typing.get_origin(f.annotation) is typing.Literal:
            parts[name] = st.sampled_from(typing.get_args(f.annotation))
        else:
            lo, hi, lo_open, hi_open = _bounds_of(f)
            parts[name] = st.floats(min_value=max(lo, -1e3), max_value=min(hi, 1e3), exclude_min=lo_open,
                                    exclude_max=hi_open, allow_nan=False)
    return st.fixed_dictionaries(parts).map(lambda kw: model.params(**kw))


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_the_array_step_equals_the_scalar_step_on_random_params(model):
    speed, gap, leader, has = _inputs(200, 11)

    @settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(params_strategy(model), min_size=1, max_size=4))
    def check(params_set):
        rows = [[params_set[i % len(params_set)] for i in range(len(speed))]]
        scalar = [row for i, p in enumerate(rows[0])
                  for row in _scalar(model, p, speed[i:i + 1], gap[i:i + 1], leader[i:i + 1], has[i:i + 1], i)]
        assert _same(scalar, _arrays(model, rows, speed, gap, leader, has))

    check()


# ---------------------------------------------------------------- a model from another package
PLUGIN = '''
"""A model of another package: IDM under another name, registered through the entry point."""
import dataclasses
from typing import Literal
from pydantic.dataclasses import dataclass as pdataclass
from vehicles import idm
from vehicles._config import STRICT
from vehicles.registry import ControllerModel, register


@pdataclass(frozen=True, config=STRICT)
class CopyParams:
    model: Literal["idm_copy"] = "idm_copy"
    time_headway_s: float = 1.0


def _as_idm(p):
    return idm.IDMParams(time_headway_s=p.time_headway_s)


def step(speed, gap, leader, p, dt):
    return idm.idm_step(speed, gap, leader, _as_idm(p), dt)


def arrays(rows):
    return idm.IDMArrays.of([[_as_idm(p) for p in row] for row in rows])


register(ControllerModel("idm_copy", CopyParams, step, arrays, idm.idm_step_arrays,
                         idm.MODEL.internals, idm.MODEL.bounds))
'''

PROBE = '''
import json
from fingerprint import of_result
from testbed.engines.batch import run_batch
from testbed.engines.inprocess import run_inprocess
from testbed.config.scenario import load_scenario
mine = load_scenario("paper-platoon", ["duration_s=20", "vehicles.cav2.controller.model=idm_copy"])
same = load_scenario("paper-platoon", ["duration_s=20", "vehicles.cav2.controller.model=idm",
                                       "vehicles.cav2.controller.time_headway_s=1.0"])
a, b, c = of_result(run_inprocess(mine)), of_result(run_batch([mine])[0]), of_result(run_inprocess(same))
print(json.dumps({"model": mine.vehicle("cav2").controller.model, "batch_equal": a == b,
                  "as_idm": a["trajectories"] == c["trajectories"]}))
'''


def test_a_model_of_another_package_runs_in_every_engine_by_its_entry_point(tmp_path):
    """Registering through the ``v2x_testbed.controllers`` entry point is all a model needs: the
    scenario takes it, the in-process and batch engines run it (and agree)."""
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "idm_copy_pkg.py").write_text(PLUGIN, encoding="utf-8")
    dist = tmp_path / "idm_copy_pkg-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: idm-copy-pkg\nVersion: 0.1\n", encoding="utf-8")
    (dist / "entry_points.txt").write_text("[v2x_testbed.controllers]\nidm_copy = idm_copy_pkg\n", encoding="utf-8")
    tests = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "PYTHONPATH": f"{tmp_path}:{tests}"})
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout.strip().splitlines()[-1]) == {"model": "idm_copy", "batch_equal": True, "as_idm": True}
