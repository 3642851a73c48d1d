"""One vehicle's decision for one step, shared by every runner (in-process, lockstep, realtime).

``decide`` is the whole vehicle logic: fuse what the vehicle perceives, run its controller (the
registered model of its ``controller.model``: ``vehicles.registry``), return
the speed at t + dt and the controller internals for the recorder. It never sees another vehicle's
truth: the sensor reading and the beacons are its only inputs.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Union

from vehicles import registry
from vehicles.kinematics import KinState
from vehicles.perception import (
    Beacon,
    FusionParams,
    LeaderInput,
    SensorParams,
    SensorReading,
    V2XParams,
    fuse,
    v2x_estimate,
)
from vehicles.scripted import ScriptedParams, scripted_speed_mps

ControllerParams = Union[tuple(m.params for m in registry.models()) + (ScriptedParams,)]  # noqa: UP007


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    """Everything fixed about one vehicle for a run."""

    id: str
    role: str  # 'scripted', 'cav' or 'human'
    connected: bool  # sends beacons and (with v2x params) receives them
    length_m: float
    initial_position_m: float
    initial_speed_mps: float
    controller: ControllerParams
    sensor: SensorParams | None
    v2x: V2XParams | None  # None: no V2X receiver
    fusion: FusionParams


@dataclass(frozen=True, slots=True)
class Decision:
    speed_next_mps: float
    leader: LeaderInput
    internals: dict  # the controller's terms, for the recorder (floats and the bound term)


def decide(
    spec: VehicleSpec,
    state: KinState,
    t_s: float,
    dt_s: float,
    reading: SensorReading,
    beacons: Mapping[str, Beacon],
) -> Decision:
    """The vehicle's speed at ``t_s + dt_s`` from what it perceives at ``t_s``."""
    c = spec.controller
    if isinstance(c, ScriptedParams):
        speed = scripted_speed_mps(t_s + dt_s, spec.initial_speed_mps, c.profile)
        return Decision(speed, LeaderInput(float("inf"), None, "script"), {"bound": "script"})
    estimate = (
        v2x_estimate(beacons, state.position_m, t_s, spec.v2x) if spec.v2x is not None else None
    )
    leader = fuse(reading, estimate, sensor=spec.sensor, v2x=spec.v2x, fusion=spec.fusion)
    model = registry.get(c.model)
    terms = model.step(state.speed_mps, leader.s_fgap_m, leader.speed_mps, c, dt_s)
    internals = {key: getattr(terms, key) for key in model.internals}
    internals["bound"] = terms.bound
    if estimate is not None:
        internals["v2x_age_s"] = estimate.age_s
    return Decision(terms.speed_next_mps, leader, internals)


def beacon_of(spec: VehicleSpec, state: KinState, seq: int, t_s: float) -> Beacon:
    """The beacon a connected vehicle broadcasts at ``t_s``."""
    return Beacon(
        sender=spec.id, seq=seq, gen_time_s=t_s, position_m=state.position_m,
        speed_mps=state.speed_mps, accel_mps2=state.accel_mps2, length_m=spec.length_m,
    )
