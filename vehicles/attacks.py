"""Attacker models (issue 17, item 3): what an attacking vehicle's radio transmits, as pure functions.

CONTRACT (the engines call only this; its internals may grow):

* ``Attack`` (one union member per kind, each a ``@params`` dataclass with ``kind``, ``vehicle`` (the
  attacker: an insider with a valid certificate), ``from_s`` and ``until_s``) is what a scenario's
  ``attackers:`` entry holds; ``VehicleSpec.attacks`` are the attacks a vehicle carries out.
* ``initial_memory(spec, seed)`` is the attack state a vehicle starts with (its random streams,
  what it froze or recorded); ``transmit(spec, state, seq, t_s, memory, store)`` returns the
  beacons its radio sends at ``t_s`` (the honest ``beacon_of`` when no attack is active) and the
  memory for the next step. ``store`` is what the attacker has received (replay).
* ``malicious(specs, sender, t_s)`` is the ground truth: whether beacons that claim ``sender``
  and were generated at ``t_s`` are (possibly) made by an attacker.

Pure core: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Literal

from vehicles._config import Ge, Gt, Le, params
from vehicles.kinematics import KinState
from vehicles.perception import Beacon


@params
class ConstantPositionOffset:
    """VeReMi's constant position offset: the beacons' position is the true one plus ``offset_m``."""

    kind: Literal["constant_position_offset"]
    vehicle: str  # the attacker (an insider: its beacons stay validly signed)
    offset_m: Annotated[float, Ge(-1e4), Le(1e4)] = 0.0
    from_s: Annotated[float, Ge(0), Le(1e6)] = 0.0
    until_s: Annotated[float, Gt(0)] = math.inf  # the attack ends before this time (inf: never)


ATTACK_TYPES = (ConstantPositionOffset,)  # by ``kind``: the scenario's ``attackers:`` union


def active(attack, t_s: float) -> bool:
    """Whether ``attack`` acts on what is generated at ``t_s`` (from_s <= t_s < until_s)."""
    return attack.from_s <= t_s < attack.until_s


def initial_memory(spec, seed: int) -> tuple:
    """The attack state a vehicle starts with (empty for an honest vehicle)."""
    return ()


def transmit(spec, state: KinState, seq: int, t_s: float, memory: tuple,
             store: Mapping[str, Beacon]) -> tuple[list[Beacon], tuple]:
    """The beacons ``spec``'s radio sends at ``t_s`` and its attack memory for the next step."""
    from vehicles.vehicle import beacon_of

    beacon = beacon_of(spec, state, seq, t_s)
    for a in spec.attacks:
        if active(a, t_s) and a.kind == "constant_position_offset":
            beacon = Beacon(beacon.sender, beacon.seq, beacon.gen_time_s, beacon.position_m + a.offset_m,
                            beacon.speed_mps, beacon.accel_mps2, beacon.length_m)
    return [beacon], memory


def malicious(specs: Sequence, sender: str, t_s: float) -> bool:
    """Ground truth: beacons claiming ``sender`` generated at ``t_s`` may be an attacker's."""
    return any(a.vehicle == sender and active(a, t_s) for spec in specs for a in spec.attacks)
