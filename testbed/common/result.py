"""The shared vocabulary of every engine (in-process, batch, lockstep) and process: what a run
records per vehicle and step (``VehicleTrace``, ``INTERNAL_KEYS``), what a run returns
(``RunResult``), the true leaders of a snapshot, and the helpers that fill and read traces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from channel.link import Link
from testbed.config.scenario import Scenario
from vehicles import registry
from vehicles.kinematics import KinState
from vehicles.vehicle import VehicleSpec

INTERNAL_KEYS = registry.internal_keys()  # every registered controller's internals, each once


@dataclass
class VehicleTrace:
    """Per-step record of one vehicle, one entry per decision step k = 0..N."""

    position_m: list[float] = field(default_factory=list)
    speed_mps: list[float] = field(default_factory=list)
    accel_mps2: list[float] = field(default_factory=list)  # the decision at t_k: (v_{k+1} - v_k)/dt
    gap_m: list[float] = field(default_factory=list)  # true bumper-to-bumper gap (nan: none ahead)
    leader: list[str | None] = field(default_factory=list)  # true vehicle ahead
    leader_speed_mps: list[float] = field(default_factory=list)  # its true speed (nan: none)
    source: list[str] = field(default_factory=list)  # controller input source
    bound: list[str] = field(default_factory=list)  # which term bound the decision (the model's bounds)
    internals: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in INTERNAL_KEYS})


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


def record(trace: VehicleTrace, state: KinState, decision, leader, dt: float) -> None:
    trace.position_m.append(state.position_m)
    trace.speed_mps.append(state.speed_mps)
    trace.accel_mps2.append((decision.speed_next_mps - state.speed_mps) / dt)
    trace.leader.append(leader[0])
    trace.gap_m.append(leader[1])
    trace.leader_speed_mps.append(leader[2])
    trace.source.append(decision.leader.source)
    trace.bound.append(decision.internals.get("bound", ""))
    for key in INTERNAL_KEYS:
        trace.internals[key].append(decision.internals.get(key, math.nan))


def as_arrays(result: RunResult) -> dict[str, dict[str, np.ndarray]]:
    return {
        vid: {
            "position_m": np.asarray(tr.position_m), "speed_mps": np.asarray(tr.speed_mps),
            "accel_mps2": np.asarray(tr.accel_mps2), "gap_m": np.asarray(tr.gap_m),
            "leader_speed_mps": np.asarray(tr.leader_speed_mps),
        }
        for vid, tr in result.traces.items()
    }
