"""One vehicle's decision for one step, shared by every runner (in-process, lockstep, realtime).

``decide`` is the whole vehicle logic: fuse what the vehicle perceives, run its controller (the
registered model of its ``controller.model``: ``vehicles.registry``), return
the speed at t + dt and the controller internals for the recorder. It never sees another vehicle's
truth: the sensor reading and the beacons are its only inputs.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple, Union

from vehicles import misbehaviour, registry
from vehicles.kinematics import KinState
from vehicles.misbehaviour import Detection, DetectorState, MisbehaviourParams
from vehicles.perception import (
    Beacon,
    FusionParams,
    LeaderInput,
    SensorParams,
    SensorReading,
    V2XEstimate,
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
    misbehaviour: MisbehaviourParams = MisbehaviourParams()  # the receiver's detector (off by default)
    attacks: tuple = ()  # the attacks this vehicle carries out (vehicles.attacks; () : honest)


@dataclass(frozen=True, slots=True)
class Decision:
    speed_next_mps: float
    leader: LeaderInput
    internals: dict  # the controller's terms, for the recorder (floats and the bound term)
    memory: tuple = ()  # for the next step: the controller's memory (registry: ControllerModel.memory),
    # or with misbehaviour detection a ``Watched`` (the controller's memory and the detector's state)
    detection: Detection | None = None  # what the detector did this step (None: detection off)


class Watched(NamedTuple):
    """The memory of a vehicle with misbehaviour detection: its controller's and its detector's."""

    controller: tuple
    detector: DetectorState


def watching(spec: VehicleSpec) -> bool:
    """Whether ``spec`` runs the misbehaviour detector (enabled, a V2X receiver, not scripted)."""
    return spec.misbehaviour.enabled and spec.v2x is not None and not isinstance(spec.controller, ScriptedParams)


def initial_memory(spec: VehicleSpec) -> tuple:
    """The memory a vehicle starts with: its controller's (empty for models without one), with
    misbehaviour detection wrapped with the detector's empty state (``Watched``)."""
    c = spec.controller
    own = () if isinstance(c, ScriptedParams) else registry.get(c.model).initial_memory()
    return Watched(own, DetectorState()) if watching(spec) else own


def v2x_fresh(reading: SensorReading, estimate: V2XEstimate | None, fusion: FusionParams) -> bool:
    """Whether the controller follows a vehicle it has a fresh beacon of: an estimate that ``fuse``
    keeps (not dropped because the sensor sees a vehicle clearly closer than the V2X one)."""
    return estimate is not None and not (
        reading.detected and reading.gap_m < estimate.gap_m - fusion.association_tol_m)


def extra_inputs(model, state: KinState, reading: SensorReading, estimate: V2XEstimate | None,
                 fusion: FusionParams, memory: tuple) -> dict:
    """The declared extra inputs of an extended model (``registry.EXTRA_INPUTS``) and its memory."""
    fresh = v2x_fresh(reading, estimate, fusion)
    values = {
        "accel_mps2": state.accel_mps2,
        "leader_accel_mps2": estimate.accel_mps2 if fresh else float("nan"),
        "v2x_fresh": fresh,
    }
    return {**{key: values[key] for key in model.inputs}, "memory": memory}


def decide(
    spec: VehicleSpec,
    state: KinState,
    t_s: float,
    dt_s: float,
    reading: SensorReading,
    beacons: Mapping[str, Beacon],
    memory: tuple | None = None,
) -> Decision:
    """The vehicle's speed at ``t_s + dt_s`` from what it perceives at ``t_s``; ``memory`` is the
    vehicle's memory (``Decision.memory`` of the step before; None: ``initial_memory``).

    With misbehaviour detection (``watching``) the detector checks the beacon store first and the
    beacons of the senders it distrusts are left out of the V2X estimate, so ``fuse`` falls back to
    the sensor; the controller's memory is threaded as without it."""
    c = spec.controller
    if isinstance(c, ScriptedParams):
        speed = scripted_speed_mps(t_s + dt_s, spec.initial_speed_mps, c.profile)
        return Decision(speed, LeaderInput(float("inf"), None, "script"), {"bound": "script"})
    detection = None
    if watching(spec):
        watched = initial_memory(spec) if memory is None else memory
        own = misbehaviour.own_of(spec, state.position_m, dt_s)
        detector, detection = misbehaviour.step(watched.detector, spec.misbehaviour, beacons, reading, own, t_s)
        memory = watched.controller
        if detection.distrusted:
            beacons = {s: b for s, b in beacons.items() if s not in detection.distrusted}
    estimate = (
        v2x_estimate(beacons, state.position_m, t_s, spec.v2x) if spec.v2x is not None else None
    )
    leader = fuse(reading, estimate, sensor=spec.sensor, v2x=spec.v2x, fusion=spec.fusion)
    model = registry.get(c.model)
    if model.extended:
        memory = model.initial_memory() if memory is None else memory
        extra = extra_inputs(model, state, reading, estimate, spec.fusion, memory)
        terms = model.step(state.speed_mps, leader.s_fgap_m, leader.speed_mps, c, dt_s, extra)
        memory = terms.memory
    else:
        terms = model.step(state.speed_mps, leader.s_fgap_m, leader.speed_mps, c, dt_s)
        memory = ()
    internals = {key: getattr(terms, key) for key in model.internals}
    internals["bound"] = terms.bound
    if estimate is not None:
        internals["v2x_age_s"] = estimate.age_s
    if detection is not None:
        return Decision(terms.speed_next_mps, leader, internals, Watched(memory, detector), detection)
    return Decision(terms.speed_next_mps, leader, internals, memory)


def beacon_of(spec: VehicleSpec, state: KinState, seq: int, t_s: float) -> Beacon:
    """The beacon a connected vehicle broadcasts at ``t_s``."""
    return Beacon(
        sender=spec.id, seq=seq, gen_time_s=t_s, position_m=state.position_m,
        speed_mps=state.speed_mps, accel_mps2=state.accel_mps2, length_m=spec.length_m,
    )
