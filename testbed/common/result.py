"""The shared vocabulary of every engine (in-process, batch, lockstep) and process: what a run
records per vehicle and step (``VehicleTrace``, ``INTERNAL_KEYS`` and ``record``, which live in
``testbed.common.trace`` so a vehicle process needs nothing else of this module), what a run returns
(``RunResult``), the true leaders of a snapshot, and the helpers that read traces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from testbed.common.trace import INTERNAL_KEYS, VehicleTrace, record  # noqa: F401  (re-exported)

if TYPE_CHECKING:
    from channel.link import Link
    from testbed.config.scenario import Scenario
    from vehicles.kinematics import KinState
    from vehicles.vehicle import VehicleSpec


@dataclass
class RunResult:
    scenario: Scenario
    mode: str
    times_s: list[float]
    traces: dict[str, VehicleTrace]
    links: dict[tuple[str, str], Link]
    wall_s: float = 0.0
    timing: dict | None = None  # real time: realtime_factor, step overruns, jitter (None: virtual time)
    events: list = field(default_factory=list)  # testbed.bus.messages.Event of the run (process lost, ...)


def true_leaders(specs: list[VehicleSpec], states: dict[str, KinState]):
    """For each vehicle: (id ahead, bumper gap, its speed) from the true snapshot, or Nones."""
    order = sorted(specs, key=lambda s: states[s.id].position_m)
    out: dict[str, tuple[str | None, float, float]] = {}
    for i, spec in enumerate(order):
        if i + 1 < len(order):
            ahead = order[i + 1]
            st, sa = states[spec.id], states[ahead.id]
            out[spec.id] = (ahead.id, sa.position_m - ahead.length_m - st.position_m, sa.speed_mps)
        else:
            out[spec.id] = (None, math.nan, math.nan)
    return out


def as_arrays(result: RunResult) -> dict[str, dict[str, np.ndarray]]:
    return {
        vid: {
            "position_m": np.asarray(tr.position_m), "speed_mps": np.asarray(tr.speed_mps),
            "accel_mps2": np.asarray(tr.accel_mps2), "gap_m": np.asarray(tr.gap_m),
            "leader_speed_mps": np.asarray(tr.leader_speed_mps),
        }
        for vid, tr in result.traces.items()
    }
