"""The sweep's metrics computed over a whole batch at once (``compute_metrics_many``) equal
``compute_metrics`` run by run, and the in-process engine's, to the byte of their JSON.

The runs differ in controller (one batch per layout), PDR, burst length, latency, sensor noise and
seed; one of them collides (IDM with a short time gap) so ``collided`` and ``min_gap_m`` <= 0 are
covered, and a run whose jerk window starts after its end covers the empty jerk series."""

from __future__ import annotations

import json

import pytest

from testbed.common.metrics import compute_metrics, compute_metrics_many
from testbed.config.scenario import load_scenario
from testbed.engines.batch import run_batch
from testbed.engines.inprocess import run_inprocess

MODELS = ["iadm", "idm", "acc", "cacc", "ploeg"]


def _scenarios(model: str) -> list:
    out = []
    for seed, (pdr, burst, lat) in enumerate([(1.0, 1, 0.02), (0.6, 3, 0.1), (0.8, 10, 0.3)]):
        out.append(load_scenario("paper-perturbation", [
            "duration_s=30", "metrics.stability_window_s=[10, 30]", f"seed={seed}",
            "channel.drops.kind=gilbert_elliott", f"channel.drops.mean_burst_len={burst}",
            f"channel.pdr.value={pdr}", f"channel.latency.value_s={lat}",
            f"vehicles.*.controller.model={model}"]))
    return out


def _dump(m: dict) -> str:
    return json.dumps({k: v for k, v in m.items() if k != "timing"}, sort_keys=True)


@pytest.mark.parametrize("lists", [False, True])
def test_batched_metrics_equal_run_by_run_and_inprocess(lists):
    scenarios = [s for model in MODELS for s in _scenarios(model)]
    scenarios.append(load_scenario("lossy-v2x", ["duration_s=10", "metrics.jerk_from_s=50", "seed=3"]))
    scenarios.append(load_scenario("lossy-v2x", ["duration_s=10", "seed=4", "vehicles.cav2.sensor.gap_noise_std_m=0.5"]))
    results = run_batch(scenarios, record_internals=False, lists=lists)
    assert all(getattr(r, "batch", None) is not None for r in results)
    many = compute_metrics_many(results)
    one = [compute_metrics(r) for r in results]
    assert [_dump(m) for m in many] == [_dump(m) for m in one]
    for s, m in zip(scenarios[::4], many[::4]):
        assert _dump(m).replace('"batch"', '"inprocess"') == _dump(compute_metrics(run_inprocess(s)))


def test_a_collision_is_counted_in_the_batch():
    s = [load_scenario("paper-perturbation", ["duration_s=200", "vehicles.*.controller.model=idm",
                                              "vehicles.*.controller.time_headway_s=0.1", f"seed={i}",
                                              "channel.pdr.value=0.5", "channel.drops.kind=gilbert_elliott",
                                              "channel.drops.mean_burst_len=10"]) for i in range(2)]
    results = run_batch(s, record_internals=False, lists=False)
    many, one = compute_metrics_many(results), [compute_metrics(r) for r in results]
    assert [_dump(m) for m in many] == [_dump(m) for m in one]
