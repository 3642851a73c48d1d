"""Misbehaviour detection in the receiving vehicle (issue 17, item 4), as pure functions.

CONTRACT: ``MisbehaviourParams`` is a vehicle's ``misbehaviour:`` section (``VehicleSpec.misbehaviour``);
``enabled: false`` (the default) changes no number of any run. The detector's state between steps
travels in ``Decision.memory`` (vehicles/vehicle.py), so every engine threads it as it threads a
controller's memory.

Pure core: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

from vehicles._config import params


@params
class MisbehaviourParams:
    """The receiving vehicle's misbehaviour detection (off by default)."""

    enabled: bool = False
