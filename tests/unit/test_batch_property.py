"""Property: on random scenarios the batch engine gives the in-process engine's numbers bit for bit.

Hypothesis draws a platoon of four CAVs behind a scripted leader (lossy-v2x's layout, 20 s), each
CAV with a random registered controller and random params within their bounds, random V2X and
fusion settings, a random channel (PDR, Bernoulli or Gilbert-Elliott drops, five latency kinds)
and a random seed; trajectories, metrics and controller internals must be equal (the fingerprints
of tests/fingerprint.py). A failing scenario is shrunk and printed as its ``--set`` overrides.
The first property runs the batch engine's numpy path (``kernel=False``) over every registered
model; the second, on draws of the same kind, forces the compiled kernel (testbed/engines/kernels.py)
on (``kernel=True``), which every built-in model has: each against the in-process engine. A broken
twin (IADM's array step one ulp off, a replacement without a kernel, so the batch takes the numpy
path) fails the same check.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fingerprint import of_result
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st
from test_registry import params_strategy

from testbed.engines import kernels
from testbed.engines.batch import run_batch
from testbed.engines.inprocess import run_inprocess
from testbed.config.scenario import ScenarioError, load_scenario
from vehicles import registry

BASE = "lossy-v2x"
CAVS = ("cav1", "cav2", "cav3", "cav4")


def _controller(vid: str, models=None):
    def overrides(params) -> list[str]:
        fields = dataclasses.asdict(params) if dataclasses.is_dataclass(params) else vars(params)
        return [f"vehicles.{vid}.controller.model={params.model}",
                *(f"vehicles.{vid}.controller.{k}={v!r}" for k, v in fields.items() if k != "model")]

    models = registry.models() if models is None else [registry.get(m) for m in models]
    return st.one_of(*(params_strategy(m) for m in models)).map(overrides)


LATENCY = st.one_of(
    st.floats(0.0, 0.5).map(lambda v: ["channel.latency.kind=constant", f"channel.latency.value_s={v!r}"]),
    st.tuples(st.floats(0.0, 0.2), st.floats(0.0, 0.3)).map(
        lambda a: ["channel.latency.kind=uniform", f"channel.latency.low_s={a[0]!r}",
                   f"channel.latency.high_s={a[0] + a[1]!r}"]),
    st.tuples(st.floats(0.0, 0.3), st.floats(0.0, 0.1)).map(
        lambda a: ["channel.latency.kind=normal", f"channel.latency.mean_s={a[0]!r}", f"channel.latency.std_s={a[1]!r}"]),
    st.tuples(st.floats(0.001, 0.3), st.floats(0.0, 0.1)).map(
        lambda a: ["channel.latency.kind=lognormal", f"channel.latency.mean_s={a[0]!r}",
                   f"channel.latency.std_s={a[1]!r}"]),
    st.tuples(st.floats(0.001, 0.3), st.floats(0.001, 0.1)).map(
        lambda a: ["channel.latency.kind=gamma", f"channel.latency.mean_s={a[0]!r}", f"channel.latency.std_s={a[1]!r}"]),
)
DROPS = st.one_of(
    st.just(["channel.drops.kind=bernoulli"]),
    st.floats(1.0, 6.0).map(lambda b: ["channel.drops.kind=gilbert_elliott", f"channel.drops.mean_burst_len={b!r}"]),
)
PER_CAV = st.tuples(st.sampled_from(["none", "constant_speed", "constant_accel"]),
                    st.sampled_from(["v2x_first", "sensor_first", "min"]))


@st.composite
def scenarios(draw, models=None) -> list[str]:
    ov = ["duration_s=20", f"seed={draw(st.integers(0, 10_000))}", f"channel.pdr.value={draw(st.floats(0.3, 1.0))!r}"]
    ov += draw(DROPS) + draw(LATENCY)
    for vid in CAVS:
        ov += draw(_controller(vid, models))
        extrapolation, policy = draw(PER_CAV)
        ov += [f"vehicles.{vid}.v2x.extrapolation={extrapolation}", f"vehicles.{vid}.fusion.policy={policy}"]
    return ov


def _both(overrides: list[str], kernel=None):
    try:
        s = load_scenario(BASE, overrides)
    except ScenarioError:
        reject()  # e.g. a PDR that no burst process of that mean length can give
    return of_result(run_inprocess(s)), of_result(run_batch([s], kernel=kernel)[0])


@settings(max_examples=25, deadline=None, derandomize=True,  # the same examples in every CI run
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(scenarios())
def test_batch_equals_inprocess_on_random_scenarios(overrides):
    """The numpy path (``kernel=False``) equals the in-process engine, every registered model."""
    inprocess, batch = _both(overrides, kernel=False)
    assert batch == inprocess, "batch != inprocess for --set " + " --set ".join(overrides)


@pytest.mark.skipif(not kernels.available(), reason="numba not installed (the numpy path is used)")
@settings(max_examples=15, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(scenarios())
def test_the_compiled_kernel_equals_inprocess_on_random_scenarios(overrides):
    """The compiled kernel (``kernel=True``: never the numpy path; every built-in model has one)
    equals the in-process engine."""
    inprocess, batch = _both(overrides, kernel=True)
    assert batch == inprocess, "batch (kernel) != inprocess for --set " + " --set ".join(overrides)


def test_a_broken_twin_fails_the_property(monkeypatch):
    """IADM's array step one ulp off: the replacement has no kernel, so the batch runs the numpy
    path, and its trajectories differ from the in-process engine's."""
    iadm = registry.get("iadm")

    def one_ulp_off(*args):
        out = dict(iadm.step_arrays(*args))
        out["speed_next_mps"] = np.nextafter(out["speed_next_mps"], np.inf)
        return out

    monkeypatch.setitem(registry._MODELS, "iadm", dataclasses.replace(iadm, step_arrays=one_ulp_off))
    inprocess, batch = _both(["duration_s=5"])
    assert batch["trajectories"] != inprocess["trajectories"]
