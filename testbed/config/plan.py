"""The run's plan: what a vehicle process needs of a scenario, as plain data.

A ``Plan`` holds the scenario's name, its time base (``step_s``, ``n_steps``, ``integration``) and
every vehicle's ``VehicleSpec`` (the scenario's ``plan_of`` builds it from the validated scenario).
The launcher writes it beside ``scenario.yaml`` (``procs/plan.json``) and starts each vehicle with
``--plan``: the vehicle rebuilds its spec with the dataclass constructors, without YAML, pydantic or
the scenario models (docs/multiprocess.md, "A lean vehicle process"). The values were validated when
the scenario was loaded; the file keeps them exactly (JSON floats round-trip bit for bit, ``inf`` and
``nan`` as JSON's ``Infinity`` / ``NaN``).

The file is typed JSON: each dataclass an object with a ``"type"`` (``module:Class``) and its
``"fields"``; a tuple a list. Only dataclasses of ``vehicles`` or of a registered controller's module
are built from it. No I/O besides ``write_plan`` / ``read_plan``.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from dataclasses import dataclass
from pathlib import Path

from testbed.config.names import CHANNEL
from vehicles import registry
from vehicles.vehicle import VehicleSpec

FORMAT = "v2x-testbed plan 1"
# security.verify (docs/security.md): a vehicle verifies what it reads, or "all" it is handed
VERIFY_MODES = ("on_demand", "all")
DEFAULT_VERIFY = "on_demand"
# real time (timing.phase_start_steps / phase_spread_steps, docs/multiprocess.md "Real time"): the
# vehicles take their steps spread evenly over this share of each step, from this far into it
DEFAULT_PHASE_START_STEPS = 0.1
DEFAULT_PHASE_SPREAD_STEPS = 0.5


class PlanError(ValueError):
    """A plan file that cannot be read back (another format, a type it may not build)."""


def channel_names(n_shards: int) -> tuple[str, ...]:
    """The channel processes of a run (their ``alive/<process>`` token and Zenoh user): ``channel``
    alone, or ``channel-0`` ... ``channel-<n-1>`` for a channel of ``n_shards`` > 1 shards."""
    return (CHANNEL,) if n_shards == 1 else tuple(f"{CHANNEL}-{i}" for i in range(n_shards))


def time_at(step: int, step_s: float) -> float:
    """Simulation time of step ``step``: computed, never accumulated, so every runner agrees."""
    return step * step_s


@dataclass(frozen=True)
class Plan:
    """What every vehicle process of a run gets from the scenario."""

    name: str  # the scenario's name
    step_s: float
    n_steps: int
    integration: str  # the kinematics' integration scheme (vehicles.kinematics.integrate)
    vehicles: tuple[VehicleSpec, ...]
    seed: int = 0  # the scenario's seed (the attackers' random streams: vehicles/attacks.py)
    signing: bool = True  # the vehicles sign their beacons and verify what comes in (docs/security.md)
    verify: str = DEFAULT_VERIFY  # signing on: one of VERIFY_MODES
    phase_start_steps: float = DEFAULT_PHASE_START_STEPS  # real time: the first vehicle's phase, in steps
    phase_spread_steps: float = DEFAULT_PHASE_SPREAD_STEPS  # real time: the vehicles' phases span this, in steps

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(v.id for v in self.vehicles)

    def phase_s(self, vehicle_id: str) -> float:
        """Real time: how long after each step's instant t_k vehicle ``vehicle_id`` takes its step
        (the i-th of N vehicles, in scenario order: ``step_s * (phase_start_steps +
        phase_spread_steps * i / N)``), so the vehicles do not all wake at one instant. Its inputs
        are those of t_k whenever it runs (docs/multiprocess.md, "Real time"). KeyError if the plan
        has no such vehicle."""
        ids = self.ids
        if vehicle_id not in ids:
            raise KeyError(vehicle_id)
        return self.step_s * (self.phase_start_steps + self.phase_spread_steps * ids.index(vehicle_id) / len(ids))

    def spec(self, vehicle_id: str) -> VehicleSpec:
        """The spec of ``vehicle_id`` (KeyError if the plan has no such vehicle)."""
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise KeyError(vehicle_id)


def _encode(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        cls = type(value)
        return {"type": f"{cls.__module__}:{cls.__qualname__}",
                "fields": {f.name: _encode(getattr(value, f.name)) for f in dataclasses.fields(value)}}
    if isinstance(value, tuple):
        return [_encode(x) for x in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise PlanError(f"a plan holds dataclasses, tuples, numbers, strings and None, not {type(value).__name__}")


def _buildable(module: str) -> bool:
    return module == "vehicles" or module.startswith("vehicles.") or \
        module in {m.params.__module__ for m in registry.models()}


def _decode(value):
    if isinstance(value, list):
        return tuple(_decode(x) for x in value)
    if isinstance(value, dict):
        module, _, name = str(value.get("type", "")).partition(":")
        if not _buildable(module):
            raise PlanError(f"type {value.get('type')!r}: not a dataclass of vehicles or of a registered controller")
        cls = importlib.import_module(module)
        for part in name.split("."):
            cls = getattr(cls, part, None)
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            raise PlanError(f"type {value.get('type')!r}: not a dataclass")
        return cls(**{key: _decode(v) for key, v in value["fields"].items()})
    return value


def dumps(plan: Plan) -> str:
    body = {"format": FORMAT, "name": plan.name, "step_s": plan.step_s, "n_steps": plan.n_steps,
            "integration": plan.integration, "vehicles": [_encode(v) for v in plan.vehicles],
            "signing": bool(plan.signing), "verify": str(plan.verify), "seed": int(plan.seed),
            "phase_start_steps": float(plan.phase_start_steps), "phase_spread_steps": float(plan.phase_spread_steps)}
    return json.dumps(body, indent=1) + "\n"


def loads(text: str) -> Plan:
    data = json.loads(text)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise PlanError(f"not a plan of format {FORMAT!r}")
    vehicles = tuple(_decode(v) for v in data["vehicles"])
    if not all(isinstance(v, VehicleSpec) for v in vehicles):
        raise PlanError("vehicles: every entry must be a VehicleSpec")
    return Plan(name=data["name"], step_s=float(data["step_s"]), n_steps=int(data["n_steps"]),
                integration=str(data["integration"]), vehicles=vehicles, signing=data.get("signing", True) is True,
                verify=_verify(data.get("verify", DEFAULT_VERIFY)), seed=int(data.get("seed", 0)),
                phase_start_steps=float(data.get("phase_start_steps", DEFAULT_PHASE_START_STEPS)),
                phase_spread_steps=float(data.get("phase_spread_steps", DEFAULT_PHASE_SPREAD_STEPS)))


def _verify(value) -> str:
    if value not in VERIFY_MODES:
        raise PlanError(f"verify: 'on_demand' or 'all', got {value!r}")
    return value


def write_plan(plan: Plan, path: Path) -> Path:
    """Write ``plan`` to ``path`` (whole or not at all: written beside it, then renamed)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps(plan), encoding="utf-8")
    tmp.replace(path)
    return path


def read_plan(path: Path) -> Plan:
    return loads(Path(path).read_text(encoding="utf-8"))
