"""``testbed.engines.inprocess.Sensing`` (a step's sensor emulation in O(N log N)) equals ``sense`` (the full
scan per vehicle) bit for bit, noise draws included, also where gaps tie or round equal."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from channel.seeding import Purpose, rng_for
from testbed.config.scenario import load_scenario, vehicle_specs
from testbed.engines.inprocess import Sensing, run_inprocess, sense
from vehicles.kinematics import KinState


def _specs(lengths: list[float]):
    cav = next(v for v in vehicle_specs(load_scenario("paper-platoon")) if v.role == "cav")
    return [dataclasses.replace(cav, id=f"v{i}", length_m=length) for i, length in enumerate(lengths)]


def _same_readings(specs, positions, speeds, seed: int) -> int:
    """Assert every vehicle's reading is the same both ways (with twin noise streams); the number
    of vehicles that detected something."""
    states = {o.id: KinState(p, v, 0.0) for o, p, v in zip(specs, positions, speeds)}
    sensing = Sensing(specs, states)
    detected = 0
    for o in specs:
        want = sense(o, specs, states, rng_for(seed, Purpose.SENSOR, o.id))
        got = sensing.reading(o, rng_for(seed, Purpose.SENSOR, o.id))
        assert (got.detected, got.gap_m, got.speed_mps) == (want.detected, want.gap_m, want.speed_mps) or (
            math.isnan(want.gap_m) and math.isnan(got.gap_m)), (o.id, got, want)
        detected += want.detected
    return detected


@pytest.mark.parametrize("seed", range(40))
def test_random_snapshots_with_ties_read_the_same(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 60))
    # positions on a coarse grid (equal positions happen) and lengths that make equal a = p - L
    positions = (rng.integers(0, 40, n) * 2.5).astype(float).tolist()
    lengths = rng.choice([2.5, 5.0, 4.3, 7.5], n).tolist()
    speeds = rng.uniform(0, 30, n).tolist()
    detected = _same_readings(_specs(lengths), positions, speeds, seed)
    assert detected > 0


def _rounding_tie(own: float, length: float) -> tuple[float, float]:
    """Two front positions p1 < p2 whose a = p - length differ but whose gaps fl(a - own) are equal:
    a near 5 m (a fine grid) and own near -100 m, so the gap (~105 m) has a coarser grid than a."""
    p = 5.0 + length
    for _ in range(64):
        q = float(np.nextafter(p, math.inf))
        if q - length != p - length and q - length - own == p - length - own:
            return p, q
        p = q
    raise AssertionError("no rounding tie found")


def test_gaps_that_round_equal_fall_back_to_the_scan():
    own, length = -100.3, 5.0  # a gap of ~105.3 m: within the 150 m range
    p1, p2 = _rounding_tie(own, length)
    specs = _specs([length] * 3)
    # listed: own, the farther (p2) first, then the nearer by a (p1): the scan keeps the first listed
    positions, speeds = [own, p2, p1], [20.0, 21.0, 22.0]
    states = {o.id: KinState(p, v, 0.0) for o, p, v in zip(specs, positions, speeds)}
    reading = Sensing(specs, states).reading(specs[0], None)
    assert reading.speed_mps == 21.0  # the first listed of the two equal gaps, as the scan
    assert _same_readings(specs, positions, speeds, 7) >= 1


def test_a_non_finite_position_reads_by_the_scan():
    specs = _specs([5.0] * 4)
    positions = [0.0, 30.0, math.nan, 60.0]
    assert _same_readings(specs, positions, [10.0] * 4, 3) >= 1


def test_a_large_lane_runs_the_same_as_the_scan(monkeypatch):
    from bench.common import lane_scenario  # noqa: PLC0415 - the benchmark's lane

    s = lane_scenario(60, connected=False, duration_s=5.0)
    fast = run_inprocess(s)
    import testbed.engines.inprocess as engine

    class ScanOnly(engine.Sensing):
        def reading(self, spec, rng):
            return engine.sense(spec, self.specs, self.states, rng)

    monkeypatch.setattr(engine, "Sensing", ScanOnly)
    slow = run_inprocess(s)
    for vid in fast.traces:
        assert fast.traces[vid].speed_mps == slow.traces[vid].speed_mps
        assert fast.traces[vid].source == slow.traces[vid].source
