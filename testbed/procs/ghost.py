"""A ghost: a vehicle whose process is lost, stepped on by the channel (or, when the channel is
lost too, by the coordinator) with its own controller on its own sensor and no V2X.

What the channel and coordinator processes share about ghosts, so neither imports the other.
"""

from __future__ import annotations

import dataclasses

from testbed.bus.messages import State
from testbed.common.result import INTERNAL_KEYS
from testbed.config.scenario import time_at
from vehicles.kinematics import KinState
from vehicles.misbehaviour import MisbehaviourParams
from vehicles.perception import NO_READING
from vehicles.vehicle import decide

# A token can be reported gone before the last messages its process sent are taken from the inbox
# (different callback threads): wait this long before the vehicle is stepped as a ghost.
GONE_GRACE_S = 0.05


def ghost_spec(spec):
    """A vehicle whose process is lost: its own controller on its own sensor, no V2X in or out (so no
    misbehaviour detection either: its memory is its controller's alone)."""
    return dataclasses.replace(spec, connected=False, v2x=None, misbehaviour=MisbehaviourParams())


def ghost_state(spec, st: KinState, k: int, dt: float, n: int, reading, memories: dict | None = None) -> State:
    """One step of a lost vehicle (``spec`` from ``ghost_spec``) at step k from its true state
    ``st``: its own controller on ``reading`` (None: nothing read), no V2X; the ``state`` message
    (``by: ghost``) with the speed it decided for k + 1. ``memories``: the ghosts' controller memories
    by id, kept here from step to step; a ghost starts from its model's initial memory (the lost
    process's own memory is gone with it)."""
    t = time_at(k, dt)
    memories = {} if memories is None else memories
    decision = decide(spec, st, t, dt, NO_READING if reading is None else reading, {}, memories.get(spec.id))
    memories[spec.id] = decision.memory
    return State(spec.id, k, t, st.position_m, st.speed_mps, (decision.speed_next_mps - st.speed_mps) / dt,
                 decision.leader.source, decision.internals.get("bound", ""),
                 {key: decision.internals.get(key, float("nan")) for key in INTERNAL_KEYS}, by="ghost",
                 final=k == n, speed_next_mps=decision.speed_next_mps)
