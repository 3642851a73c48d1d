"""What a run records per vehicle and step (``VehicleTrace``, ``INTERNAL_KEYS``) and ``record``,
which fills it: plain lists and floats, no numpy, so a vehicle process keeps its own trace without
loading the rest of ``testbed.common.result`` (which re-exports all three)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from vehicles import registry
from vehicles.kinematics import KinState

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
    # what the misbehaviour detector did (vehicles.misbehaviour.Detection; None: detection off)
    detection: list = field(default_factory=list)


def record(trace: VehicleTrace, state: KinState, decision, leader, dt: float) -> None:
    trace.position_m.append(state.position_m)
    trace.speed_mps.append(state.speed_mps)
    trace.accel_mps2.append((decision.speed_next_mps - state.speed_mps) / dt)
    trace.leader.append(leader[0])
    trace.gap_m.append(leader[1])
    trace.leader_speed_mps.append(leader[2])
    trace.source.append(decision.leader.source)
    trace.bound.append(decision.internals.get("bound", ""))
    internals = decision.internals
    for key in INTERNAL_KEYS:
        trace.internals[key].append(internals.get(key, math.nan))
    trace.detection.append(decision.detection)


DETECTION_COLUMNS = ("flagged", "distrusted")  # trajectories' columns when a vehicle runs detection


def detection_cells(detection) -> tuple[str, str]:
    """A step's ``Detection`` as text: ``flagged`` (``sender:check+check`` per flagged beacon, ``;``
    between senders) and ``distrusted`` (sender ids, ``;`` between); both empty for None."""
    if detection is None:
        return "", ""
    flagged = ";".join(f"{v.sender}:{'+'.join(v.flags)}" for v in detection.verdicts if v.flags)
    return flagged, ";".join(detection.distrusted)


def any_detection(traces) -> bool:
    """Whether any of ``traces`` (VehicleTrace by id) recorded a detector's step."""
    return any(d is not None for tr in traces.values() for d in getattr(tr, "detection", ()))
