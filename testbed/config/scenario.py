"""Scenarios: a strict typed model loaded from YAML, ``--set`` overrides, staged validation.

Stages (as ``testbed validate`` runs them): YAML parse -> schema (unknown keys are errors, every value
checked against its range) -> semantics (ids unique, references resolve, the run is well formed).
Every error names the field by its dotted path, with list items of ``vehicles`` named by their id,
e.g. ``vehicles.cav2.controller.aggressiveness: Input should be greater than 0 (got -1)``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_serializer, model_validator

from channel.models import DropsModel, LatencyModel, LinkModel, PdrModel
from channel.shards import MAX_SHARDS, Partition, partition
from testbed.config.names import PROCESS_NAMES
# (time_at re-exported: the engines' time base)
from testbed.config.plan import (DEFAULT_PHASE_SPREAD_STEPS, DEFAULT_PHASE_START_STEPS, DEFAULT_VERIFY,  # noqa: F401
                                 Plan, channel_names, time_at)
from testbed.config.yamlsource import LocatedError, Source, YamlSyntaxError, builtins, load, read_mapping
from vehicles import registry
from vehicles import attacks as attack_models
from vehicles.misbehaviour import MisbehaviourParams
from vehicles.perception import FusionParams, SensorParams, V2XParams
from vehicles.scripted import ScriptedParams
from vehicles.vehicle import VehicleSpec

ROLES = ("scripted", "cav", "human")
# every registered controller model (vehicles/registry.py) and the scripted profile, by controller.model
CONTROLLER_TYPES = {**{m.name: m.params for m in registry.models()}, "scripted": ScriptedParams}
Controller = Annotated[Union[tuple(CONTROLLER_TYPES.values())], Field(discriminator="model")]  # noqa: UP007
ID_PATTERN = r"^[A-Za-z][A-Za-z0-9_-]{0,31}$"  # ids become Zenoh key chunks: no '/', '*', '$', '?'


class ScenarioError(LocatedError):
    """A scenario that cannot run; ``problems`` are 'field.path: what is wrong' lines, ``where``
    the file and line of each where known (``lines()`` for a person)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def connected_of(role: Any, connected: Any) -> bool:
    """Whether a vehicle has a radio: ``connected`` if given, else every role but ``human``."""
    return role != "human" if connected is None else bool(connected)


class VehicleConfig(_Strict):
    id: Annotated[str, Field(pattern=ID_PATTERN)]
    role: Literal["scripted", "cav", "human"]
    connected: bool | None = None  # default: scripted and cav True, human False
    length_m: Annotated[float, Field(gt=0, le=30)] = 5.0
    initial_position_m: Annotated[float, Field(ge=-1e6, le=1e6)]
    initial_speed_mps: Annotated[float, Field(ge=0, le=100)]
    controller: Controller
    sensor: SensorParams | None = SensorParams()
    v2x: V2XParams | None = V2XParams()
    fusion: FusionParams = FusionParams()
    misbehaviour: MisbehaviourParams = MisbehaviourParams()  # the receiver's detector (vehicles/misbehaviour.py)

    @property
    def is_connected(self) -> bool:
        return connected_of(self.role, self.connected)


class MetricsConfig(_Strict):
    """Which vehicles are the platoon, its reference ('vehicle 1' of eqs. 33-34) and the windows."""

    platoon: list[str] | None = None  # default: every cav, in the order listed
    reference: str | None = None  # default: the first of the platoon
    window_s: tuple[float, float] | None = None  # speed/gap error window; default: the whole run
    jerk_from_s: Annotated[float, Field(ge=0)] = 20.0  # the paper evaluates jerk from 20 s
    gap_error: Literal["reference", "equilibrium"] = "reference"
    stability_window_s: tuple[float, float] | None = None  # string stability; default: whole run


class LinkOverride(_Strict):
    """Per-link fields merged over ``channel.default`` (see docs/channel.md)."""

    sender: str
    receiver: str
    model: LinkModel


class ChannelConfig(_Strict):
    """The link models and, multi-process runs only, how many channel processes share the
    receivers (``shards``, docs/multiprocess.md "A sharded channel": shard i decides the links and
    sensor readings of the receivers whose start position is in its interval; ``shard_boundaries_m``
    the ``shards - 1`` boundaries, default: the vehicles split as evenly as possible). The in-process
    and batch engines have one channel and ignore both; so does the numbers' outcome (bit for bit)."""

    default: LinkModel = LinkModel()
    links: tuple[LinkOverride, ...] = ()
    shards: Annotated[int, Field(ge=1, le=MAX_SHARDS)] = 1
    shard_boundaries_m: tuple[Annotated[float, Field(ge=-1e6, le=1e6)], ...] | None = None

    @model_serializer(mode="wrap")
    def _unsharded_as_before(self, handler):
        """One shard (the default) dumps exactly as before the field existed: ``scenario.yaml`` and
        every id derived from the resolved scenario (a sweep's cell id) stay byte for byte the same."""
        data = handler(self)
        if isinstance(data, dict):
            if data.get("shards") == 1:
                data.pop("shards")
            if data.get("shard_boundaries_m", ()) is None:
                data.pop("shard_boundaries_m")
        return data


FAULT_ACTIONS = ("kill", "stop", "pause")  # SIGKILL; SIGTERM (a clean early stop); SIGSTOP, SIGCONT after pause_s
FAULT_TARGETS = ("channel", "recorder")  # and every vehicle id; not the coordinator, which drives the run


class Fault(_Strict):
    """A fault injected on purpose in a multi-process run (docs/reliability.md): part of the
    experiment, so the run still exits 0; the launcher fires it once the run reaches ``at_s`` and
    records it in ``metrics.json`` (``processes``). In-process and batch runs have no processes."""

    process: str  # a vehicle id, "channel" or "recorder"
    action: Literal["kill", "stop", "pause"]
    at_s: Annotated[float, Field(ge=0, le=1e6)]
    pause_s: Annotated[float, Field(gt=0, le=3600)] | None = None  # pause only: how long SIGSTOPped


class TimingConfig(_Strict):
    """Real-time fidelity limits (docs/multiprocess.md, "Timing fidelity"): a realtime run whose
    figures exceed any of them is marked ``timing_degraded`` in metrics.json (a warning; exit 3
    under ``testbed run --strict-timing``). ``null`` leaves a figure unchecked. Virtual-time modes
    (inprocess, lockstep, batch) have no timing verdict and ignore this section. Besides the limits,
    ``phase_start_steps`` / ``phase_spread_steps``: when the real-time vehicles take their steps
    (docs/multiprocess.md, "Realtime"; the numbers do not depend on them).

    Defaults: 1 ms of step jitter and of applied-latency error is 1 % of the paper's 100 ms delay
    (the goal figures of issue 13); at most 0.1 % of vehicle steps overrun their step (the goal at
    100 vehicles); at most 1 % of deliveries late (the share the p99 limits already allow above
    their limit); at most 1 % of a sensing vehicle's steps decided without its sensor reading
    (the channel sends it once every truth of the step is in; a vehicle waits half a step).
    """

    max_step_jitter_p99_s: Annotated[float, Field(gt=0, le=60)] | None = 1e-3  # p99 |step start - slot|
    max_latency_error_p99_s: Annotated[float, Field(gt=0, le=60)] | None = 1e-3  # worst link, p99 |applied - drawn|
    max_step_overrun_fraction: Annotated[float, Field(ge=0, le=1)] | None = 1e-3  # of vehicle steps
    max_late_delivery_fraction: Annotated[float, Field(ge=0, le=1)] | None = 1e-2  # of delivered beacons
    # of the steps of vehicles that await a sensor reading: decided without it (it came too late)
    max_sensor_missed_fraction: Annotated[float, Field(ge=0, le=1)] | None = 1e-2
    # when the vehicles take their steps: the i-th of N at t_k + step_s * (start + spread * i / N)
    # (testbed.config.plan.Plan.phase_s); spread 0: all at one instant. The numbers do not depend on it
    phase_start_steps: Annotated[float, Field(ge=0, le=0.9)] = DEFAULT_PHASE_START_STEPS
    phase_spread_steps: Annotated[float, Field(ge=0, le=0.9)] = DEFAULT_PHASE_SPREAD_STEPS

    @model_validator(mode="after")
    def _phases_within_a_step(self):
        if self.phase_start_steps + self.phase_spread_steps > 0.9:
            raise ValueError(f"phase_start_steps + phase_spread_steps must be at most 0.9 (got "
                             f"{self.phase_start_steps} + {self.phase_spread_steps}): the last vehicle's "
                             "messages of the next step must reach the channel and back before it begins")
        return self


class SecurityConfig(_Strict):
    """The security of a multi-process run's messages (docs/security.md). ``signing``: every vehicle
    signs its beacons (ECDSA P-256 with a run CA's short-lived certificate) and every receiver
    verifies them; ``false`` (YAML ``off`` is false too) takes the cost out of a study. ``verify``
    (signing on): ``on_demand`` (the default) a vehicle checks the signature of a beacon only when
    its step reads it, ``all`` every beacon it is handed, as it comes in (the same trajectories, bit
    for bit: testbed/procs/ondemand.py; ``all`` costs a check per sender in range per step, which
    100 vehicles on two cores cannot pay: docs/performance.md, "### signing", "### scale"). The in-process and batch engines have no bus
    and ignore it."""

    signing: bool = True
    verify: Literal["on_demand", "all"] = DEFAULT_VERIFY


Attacker = Annotated[Union[attack_models.ATTACK_TYPES], Field(discriminator="kind")]  # noqa: UP007


class Scenario(_Strict):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
    description: str = ""
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    step_s: Annotated[float, Field(gt=0, le=10)] = 0.1
    duration_s: Annotated[float, Field(gt=0, le=1e6)] = 200.0
    integration: Literal["ballistic", "euler", "semi_implicit"] = "ballistic"
    vehicles: Annotated[list[VehicleConfig], Field(min_length=1, max_length=10_000)]
    metrics: MetricsConfig = MetricsConfig()
    channel: ChannelConfig = ChannelConfig()
    faults: tuple[Fault, ...] = ()
    attackers: tuple[Attacker, ...] = ()  # attacks carried out in the run (vehicles/attacks.py, docs/security.md)
    timing: TimingConfig = TimingConfig()  # realtime only: fidelity limits, the vehicles' phases
    security: SecurityConfig = SecurityConfig()  # multi-process only: signed beacons
    # the largest run accepted (duration_s / step_s): more is a mistake (a 1e-9 s step), not an
    # experiment, unless raised on purpose (``testbed validate|run --force``); it travels with
    # scenario.yaml to every process of the run
    max_steps: Annotated[int, Field(ge=1, le=2**63 - 1)] = 10_000_000

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s / self.step_s))

    def vehicle(self, vid: str) -> VehicleConfig:
        return next(v for v in self.vehicles if v.id == vid)

    @property
    def platoon(self) -> list[str]:
        return self.metrics.platoon or [v.id for v in self.vehicles if v.role == "cav"]

    @property
    def reference(self) -> str | None:
        return self.metrics.reference or (self.platoon[0] if self.platoon else None)

    def link_model(self, sender: str, receiver: str) -> LinkModel:
        """The link's model: its override or the default, with the windows of the jams that drop
        its packets added to its outages (a jammed packet is an outage: vehicles/attacks.py)."""
        model = self.channel.default
        for o in self.channel.links:
            if o.sender == sender and o.receiver == receiver:
                model = o.model
                break
        jams = attack_models.jam_windows(self.attackers, sender, receiver) if self.attackers else ()
        return dataclasses.replace(model, outages_s=tuple(model.outages_s) + jams) if jams else model

    def jam_delays(self, sender: str, receiver: str) -> tuple[tuple[float, float, float], ...]:
        """(from_s, until_s, delay_s) of the jams that delay the link's packets (channel/link.py)."""
        return attack_models.jam_delays(self.attackers, sender, receiver) if self.attackers else ()


# ---------------------------------------------------------------- loading and overrides
def builtin_names() -> list[str]:
    return builtins()


def read_raw(source: str) -> tuple[dict, Path | None]:
    """The raw mapping of a scenario given as a path or a built-in name, and its folder."""
    raw, folder, _ = read_source(source)
    return raw, folder


def read_source(source: str) -> tuple[dict, Path | None, Source]:
    """``read_raw`` and the YAML's ``Source`` (errors name the file and line: testbed/config/yamlsource.py)."""
    raw, folder, src = read_mapping(source, "scenario", ScenarioError)
    # YAML anchors and merge keys share one object between vehicles: copy them apart so an
    # override of one vehicle never changes another.
    return json.loads(json.dumps(raw, default=str)), folder, src


def _parse_value(text: str, path: str) -> Any:
    """A ``--set`` value read as YAML under a scenario file's bounds (testbed/config/yamlsource.py:
    an alias bomb or a recursive alias is refused, a scalar PyYAML cannot construct is not YAML);
    text that is not YAML is the string itself."""
    try:
        return load(text, f"--set {path}")[0]
    except YamlSyntaxError as exc:
        if exc.what.startswith("not valid YAML"):
            return text
        raise ScenarioError([f"{path}: {exc.what}"]) from None


def _controller_switch(node: dict, new_model: Any, path: str, notes: list[str]) -> None:
    """Setting ``controller.model`` keeps only the fields the new model also has."""
    cls = CONTROLLER_TYPES.get(new_model) if isinstance(new_model, str) else None
    if cls is None or node.get("model", None) == new_model:
        return
    allowed = {f.name for f in dataclasses.fields(cls)}
    dropped = sorted(k for k in node if k not in allowed)
    for key in dropped:
        del node[key]
    if dropped:
        notes.append(f"{path}: model changed to {new_model}; dropped fields it does not have: "
                     f"{', '.join(dropped)}")


def _children(node: Any, key: str, path: str) -> list[Any]:
    """The list items a path component names: an id, an index or '*'."""
    if key == "*":
        return list(node)
    if key.lstrip("-").isascii() and key.lstrip("-").isdigit() and -len(node) <= int(key) < len(node):
        return [node[int(key)]]
    hits = [item for item in node if isinstance(item, dict) and item.get("id") == key]
    if not hits:
        ids = [str(item.get("id")) for item in node if isinstance(item, dict)]
        raise ScenarioError([f"{path}: no item with id {key!r} (known: {', '.join(ids)})"])
    return hits


def _receives(vehicle: Any) -> bool:
    """Whether a raw vehicle entry drives on the beacons it receives (connected, not scripted): the
    vehicles ``vehicles.*.misbehaviour...`` means (``validate`` refuses a detector on the others)."""
    if not isinstance(vehicle, dict):
        return True  # (left for the model's own error)
    controller = vehicle.get("controller")
    if vehicle.get("role") == "scripted" or (isinstance(controller, dict) and controller.get("model") == "scripted"):
        return False
    return connected_of(vehicle.get("role"), vehicle.get("connected"))


def apply_override(raw: dict, assignment: str, notes: list[str] | None = None) -> dict:
    """Apply one ``--set PATH=VALUE``; list items are addressed by id, index or '*'."""
    notes = [] if notes is None else notes
    if "=" not in assignment:
        raise ScenarioError([f"--set {assignment!r}: expected PATH=VALUE"])
    path, text = assignment.split("=", 1)
    keys = path.strip().split(".")
    if not all(keys):
        raise ScenarioError([f"--set {assignment!r}: empty component in path {path!r}"])
    value = _parse_value(text, path.strip())
    out = copy.deepcopy(raw)
    nodes: list[Any] = [out]
    for depth, key in enumerate(keys[:-1]):
        here = ".".join(keys[: depth + 1])
        nxt: list[Any] = []
        for node in nodes:
            if isinstance(node, list):
                items = _children(node, key, here)
                if key == "*" and keys[0] == "vehicles" and depth == 1 and keys[2:3] == ["misbehaviour"]:
                    items = [v for v in items if _receives(v)]  # the detector of every V2X receiver
                nxt.extend(items)
            elif isinstance(node, dict):
                if node.get(key) is None:
                    node[key] = {}
                nxt.append(node[key])
            else:
                raise ScenarioError([f"{here}: cannot descend into a {type(node).__name__}"])
        nodes = nxt
    last = keys[-1]
    switching = last == "model" and keys[-2:-1] == ["controller"]
    wild_controller = keys[:3] == ["vehicles", "*", "controller"] and len(keys) == 4
    for node in nodes:
        if not isinstance(node, dict):
            raise ScenarioError([f"{path}: the parent is not a mapping of fields"])
        if wild_controller and node.get("model") == "scripted" and value != "scripted":
            continue  # 'vehicles.*.controller...' means every driven (non-scripted) vehicle
        if switching:
            _controller_switch(node, value, path, notes)
        node[last] = value
    return out


def _loc_path(loc: tuple, raw: Any) -> str:
    """A pydantic error location as a dotted path, vehicles named by id, union tags removed."""
    parts: list[str] = []
    node = raw
    for item in loc:
        if isinstance(item, int):
            label = str(item)
            if isinstance(node, list) and 0 <= item < len(node):
                node = node[item]
                if isinstance(node, dict) and isinstance(node.get("id"), str):
                    label = node["id"]
            parts.append(label)
            continue
        if isinstance(node, dict) and item in node:
            node = node[item]
            parts.append(str(item))
        elif isinstance(node, dict) and item not in node and str(item) in _UNION_TAGS:
            continue  # a discriminated-union tag, not a field
        else:
            parts.append(str(item))
            node = None
    return ".".join(parts) or "scenario"


def _kinds(union: Any) -> set[str]:
    """The ``kind`` tags of a discriminated union of channel models (channel/models.py)."""
    members = typing.get_args(typing.get_args(union)[0])
    return {f.default for m in members for f in dataclasses.fields(m) if f.name == "kind"}


# Tags of the discriminated unions (controller models, channel model kinds): pydantic puts them in
# error locations, but they are not fields the user wrote.
_UNION_TAGS = set(CONTROLLER_TYPES).union(*(_kinds(u) for u in (PdrModel, DropsModel, LatencyModel)),
                                          attack_models.KINDS)


def _format_errors(exc: ValidationError, raw: dict) -> list[str]:
    problems = []
    for err in exc.errors():
        where = _loc_path(tuple(err["loc"]), raw)
        msg = err["msg"]
        if err["type"] in ("extra_forbidden", "unexpected_keyword_argument"):
            msg = "unknown field (not allowed here)"
        elif err["type"] == "union_tag_not_found":
            tag = err.get("ctx", {}).get("discriminator", "kind").strip("'")
            allowed = ", ".join(CONTROLLER_TYPES) if tag == "model" else "see docs/channel.md"
            where, msg = f"{where}.{tag}", f"missing (allowed: {allowed})"
        elif "input" in err and not isinstance(err["input"], (dict, list)):
            msg = f"{msg} (got {err['input']!r})"
        problems.append(f"{where}: {msg}")
    return problems


# The link model's fields, and the kind a model written without one gets: LinkModel's defaults.
LINK_FIELDS = tuple(f.name for f in dataclasses.fields(LinkModel))
DEFAULT_KINDS = {key: getattr(LinkModel(), key).kind for key in ("pdr", "drops", "latency")}


def _kind(node: Any) -> Any:
    return node.get("kind") if isinstance(node, dict) else None


def _channel_shorthand(channel: dict) -> None:
    """``channel.pdr`` is short for ``channel.default.pdr`` (docs/interface.md's example); where both
    are given, the shorthand is merged over the default's mapping (so ``--set channel.pdr.value=0.6``
    changes the value of whatever PDR model the scenario has); a shorthand of another ``kind``
    replaces the default's model."""
    if not any(k in channel for k in LINK_FIELDS):
        return
    default = channel.setdefault("default", {})
    if not isinstance(default, dict):
        return
    for key in LINK_FIELDS:
        if key in channel:
            short, full = channel.pop(key), default.get(key)
            # merged over channel.default.<key>, the shorthand's keys winning
            same_kind = isinstance(short, dict) and short.get("kind", None) in (None, _kind(full))
            default[key] = {**full, **short} if isinstance(full, dict) and same_kind else short


def _default_kinds(channel: dict) -> None:
    """A channel model written without ``kind`` (e.g. ``--set channel.default.pdr.value=0.8`` on a
    scenario that had no ``pdr``) gets the field's default kind."""
    links = channel.get("links")
    for model in [channel.get("default")] + (links if isinstance(links, list) else []):
        if isinstance(model, dict):
            for key, kind in DEFAULT_KINDS.items():
                if isinstance(model.get(key), dict) and "kind" not in model[key]:
                    model[key]["kind"] = kind


def _merge_links(channel: dict) -> None:
    """``channel.links`` items are partial: merge each over ``channel.default`` field by field."""
    if not isinstance(channel.get("links"), list):
        return
    default = channel.get("default")
    merged = []
    for item in channel["links"]:
        if not isinstance(item, dict):
            merged.append(item)
            continue
        fields = {k: v for k, v in item.items() if k not in ("sender", "receiver")}
        base = copy.deepcopy(default) if isinstance(default, dict) else {}
        merged.append({"sender": item.get("sender"), "receiver": item.get("receiver"),
                       "model": {**base, **fields}})
    channel["links"] = merged


def _resolve_files(node: Any, folder: Path) -> None:
    """Relative empirical-latency files are relative to the scenario file's folder."""
    if isinstance(node, dict):
        if node.get("kind") == "empirical" and isinstance(node.get("file"), str):
            if not Path(node["file"]).is_absolute():
                node["file"] = str(folder / node["file"])
        for v in node.values():
            _resolve_files(v, folder)
    elif isinstance(node, list):
        for v in node:
            _resolve_files(v, folder)


def prepare_raw(raw: dict, folder: Path | None) -> dict:
    """A copy of ``raw`` with the channel shorthands expanded, kinds defaulted, per-link overrides
    merged over the default and relative files resolved, ready for schema validation."""
    out = copy.deepcopy(raw)
    channel = out.get("channel")
    if isinstance(channel, dict):
        _channel_shorthand(channel)
        _default_kinds(channel)
        _merge_links(channel)
        if folder is not None:
            _resolve_files(channel, folder)
    return out


MAX_STEPS = 10_000_000  # the default of Scenario.max_steps


def check_semantics(s: Scenario) -> list[str]:
    problems: list[str] = []
    ids = [v.id for v in s.vehicles]
    for vid in ids:
        if vid.lower() in PROCESS_NAMES:
            problems.append(f"vehicles.{vid}.id: {vid!r} is the name of a process of the run "
                            f"({', '.join(PROCESS_NAMES)}): choose another id")
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        problems.append(f"vehicles: duplicate id(s) {', '.join(dupes)}")
    steps = s.duration_s / s.step_s
    if steps > s.max_steps:
        problems.append(f"duration_s: {s.duration_s:g} s in steps of {s.step_s:g} s is {steps:.3g} steps, more than "
                        f"{s.max_steps:,} (max_steps): raise step_s or shorten duration_s, or --force "
                        "(validate, run) if you mean it")
    elif abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        problems.append(f"duration_s: must be a whole number of step_s ({s.step_s}), got {s.duration_s}")
    for v in s.vehicles:
        scripted = v.controller.model == "scripted"
        if (v.role == "scripted") != scripted:
            want = "scripted" if v.role == "scripted" else " or ".join(registry.names())
            problems.append(f"vehicles.{v.id}.controller.model: role {v.role} needs {want}, "
                            f"got {v.controller.model}")
        if not scripted and v.controller.model in registry.names():
            check = registry.get(v.controller.model).problems
            for problem in (check(v.controller, s.step_s) if check is not None else ()):
                problems.append(f"vehicles.{v.id}.controller.{problem}")
        if v.misbehaviour.enabled and (scripted or not v.is_connected):
            why = ("is scripted: it drives its profile and uses no beacon" if scripted else
                   "is not connected: it receives no beacon")
            problems.append(f"vehicles.{v.id}.misbehaviour.enabled: {v.id} {why}, so a detector would check "
                            "nothing (vehicles.*.misbehaviour... sets only the connected, driven vehicles)")
        if v.role == "human" and v.sensor is None:
            problems.append(f"vehicles.{v.id}.sensor: a human-driven vehicle needs a sensor (its eyes)")
    by_pos = sorted(s.vehicles, key=lambda v: v.initial_position_m)
    for back, front in zip(by_pos, by_pos[1:]):
        if front.initial_position_m - front.length_m - back.initial_position_m < 0:
            problems.append(f"vehicles.{back.id}.initial_position_m: overlaps {front.id} at t=0")
    m = s.metrics
    known = set(ids)
    if m.platoon is not None and len(set(m.platoon)) != len(m.platoon):
        problems.append(f"metrics.platoon: a vehicle is listed twice: {m.platoon}")
    for vid in m.platoon or []:
        if vid not in known:
            problems.append(f"metrics.platoon: unknown vehicle {vid!r} (known: {', '.join(ids)})")
    if m.reference is not None and m.reference not in s.platoon:
        problems.append(f"metrics.reference: {m.reference!r} is not in the platoon {s.platoon}")
    for name in ("window_s", "stability_window_s"):
        w = getattr(m, name)
        if w is not None and not (0 <= w[0] < w[1] <= s.duration_s + 1e-9):
            problems.append(f"metrics.{name}: need 0 <= start < end <= duration_s ({s.duration_s}), "
                            f"got {list(w)}")
    for i, o in enumerate(s.channel.links):
        for end in ("sender", "receiver"):
            if getattr(o, end) not in known:
                problems.append(f"channel.links.{i}.{end}: unknown vehicle {getattr(o, end)!r}")
    for i, a in enumerate(s.attackers):
        for field, what in attack_models.problems(a, ids):
            problems.append(f"attackers.{i}.{field}: {what}")
        if attack_models.is_insider(a) and a.vehicle in known and not s.vehicle(a.vehicle).is_connected:
            problems.append(f"attackers.{i}.vehicle: {a.vehicle!r} is not connected: its radio sends nothing to lie with")
    fakes = [f for a in s.attackers if a.kind == "sybil" for f in attack_models.sybil_ids(a)]
    for fake in sorted({f for f in fakes if fakes.count(f) > 1}):
        problems.append(f"attackers: the sybil identity {fake!r} is used by two attacks")
    for i, f in enumerate(s.faults):
        if f.process not in known and f.process not in FAULT_TARGETS:
            problems.append(f"faults.{i}.process: {f.process!r} is no process a fault can hit (a vehicle: "
                            f"{', '.join(ids)}; or {', '.join(FAULT_TARGETS)}; the coordinator drives the run)")
        if f.at_s > s.duration_s:
            problems.append(f"faults.{i}.at_s: {f.at_s:g} s is after the end of the run ({s.duration_s:g} s)")
        if (f.action == "pause") != (f.pause_s is not None):
            problems.append(f"faults.{i}.pause_s: " + ("a pause needs pause_s (how long, in s)" if f.action == "pause"
                                                       else f"only a pause has pause_s, not a {f.action}"))
    seen = [(f.process, f.action) for f in s.faults if f.action != "pause"]
    for proc in sorted({p for p, _ in seen if sum(1 for q, _ in seen if q == p) > 1}):
        problems.append(f"faults: {proc!r} is killed or stopped more than once")
    problems += _shard_problems(s, ids)
    return problems


def _shard_problems(s: Scenario, ids: list[str]) -> list[str]:
    """``channel.shards`` / ``channel.shard_boundaries_m``: a partition that can be made, and what a
    sharded channel does not do yet (a fault on the channel: no takeover of a lost shard)."""
    c = s.channel
    if c.shards == 1:
        return [] if c.shard_boundaries_m is None else [
            "channel.shard_boundaries_m: only with channel.shards > 1 (one shard has no boundary)"]
    problems = []
    if c.shards > len(ids):
        return [f"channel.shards: at most one shard per vehicle: 1..{min(len(ids), MAX_SHARDS)}, got {c.shards}"]
    try:
        channel_partition(s)
    except ValueError as exc:
        field = "shard_boundaries_m" if c.shard_boundaries_m is not None else "shards"
        problems.append(f"channel.{field}: {exc}")
    taken = sorted(set(ids) & {n.lower() for n in channel_names(c.shards)})
    for vid in taken:
        problems.append(f"vehicles.{vid}.id: {vid!r} is the name of a channel shard process: choose another id")
    for i, f in enumerate(s.faults):
        if f.process == "channel":
            problems.append(f"faults.{i}.process: with channel.shards > 1 there is no process 'channel' (the shards "
                            f"are {', '.join(channel_names(c.shards))}; a lost shard is not handled yet)")
    return problems


def channel_partition(s: Scenario) -> Partition:
    """The receivers (every vehicle: its ``rx`` carries its sensor reading) split over
    ``channel.shards`` by their start positions (channel/shards.py); ValueError if it cannot be."""
    return partition([v.id for v in s.vehicles], [v.initial_position_m for v in s.vehicles], s.channel.shards,
                     s.channel.shard_boundaries_m)


def load_scenario(source: str, overrides: list[str] = (), notes: list[str] | None = None) -> Scenario:
    """Read, override, validate. Raises ScenarioError naming every bad field, with the file and
    line it is written on (or the ``--set`` that wrote it)."""
    raw, folder, src = read_source(source)
    try:
        for assignment in overrides:
            raw = apply_override(raw, assignment, notes)
        return scenario_from_raw(raw, folder)
    except ScenarioError as exc:
        raise ScenarioError(exc.problems, src.locate(exc.problems, list(overrides))) from None


def coerced_values(raw: Any, validated: Any, loc: tuple = ()) -> list[tuple[tuple, str]]:
    """(location, what) of every value the lax schema validation silently changed in kind.

    pydantic's lax mode turns ``true`` into 1 (or 1.0) for a number field and ``1`` into true for
    a flag: a typo would run as another experiment. ``raw`` is the input and ``validated`` the
    validated model's ``model_dump()``, walked together; a location missing from either side
    (union tags, defaults) is skipped. Integers for float fields are fine, and so are numeric
    strings: PyYAML (YAML 1.1) reads ``1e-2`` or ``1e3`` as a string, which pydantic parses.
    """
    if isinstance(raw, dict) and isinstance(validated, dict):
        return [hit for key, value in raw.items() if key in validated
                for hit in coerced_values(value, validated[key], (*loc, key))]
    if isinstance(raw, (list, tuple)) and isinstance(validated, (list, tuple)) and len(raw) == len(validated):
        return [hit for i, (a, b) in enumerate(zip(raw, validated)) for hit in coerced_values(a, b, (*loc, i))]
    number = (int, float)
    if isinstance(raw, bool) and not isinstance(validated, bool) and isinstance(validated, number):
        return [(loc, f"expected a number, got {str(raw).lower()}")]
    if isinstance(validated, bool) and not isinstance(raw, bool):
        return [(loc, f"expected true or false, got {raw!r}")]
    return []


def scenario_from_raw(raw: dict, folder: Path | None = None) -> Scenario:
    prepared = prepare_raw(raw, folder)
    try:
        scenario = Scenario.model_validate(prepared)
    except ValidationError as exc:
        raise ScenarioError(_format_errors(exc, prepared)) from None
    coerced = coerced_values(prepared, scenario.model_dump())
    if coerced:
        raise ScenarioError([f"{_loc_path(loc, prepared)}: {what}" for loc, what in coerced])
    problems = check_semantics(scenario)
    if problems:
        raise ScenarioError(problems)
    return scenario


def resolved_dict(s: Scenario) -> dict:
    """The fully resolved scenario (defaults filled in), as written to ``scenario.yaml``."""
    data = s.model_dump(mode="json")
    data["channel"]["links"] = [
        {"sender": o["sender"], "receiver": o["receiver"], **o["model"]} for o in data["channel"]["links"]
    ]
    return data


def dump_yaml(s: Scenario) -> str:
    return yaml.safe_dump(resolved_dict(s), sort_keys=False, allow_unicode=True)


def vehicle_specs(s: Scenario) -> list[VehicleSpec]:
    return [
        VehicleSpec(
            id=v.id, role=v.role, connected=v.is_connected, length_m=v.length_m,
            initial_position_m=v.initial_position_m, initial_speed_mps=v.initial_speed_mps,
            controller=v.controller, sensor=v.sensor,
            v2x=v.v2x if v.is_connected else None, fusion=v.fusion, misbehaviour=v.misbehaviour,
            attacks=tuple(a for a in s.attackers if attack_models.is_insider(a) and a.vehicle == v.id),
        )
        for v in s.vehicles
    ]


def plan_of(s: Scenario) -> Plan:
    """What the vehicle processes of a run of ``s`` need of it, as plain data (testbed/config/plan.py)."""
    return Plan(name=s.name, step_s=s.step_s, n_steps=s.n_steps, integration=s.integration,
                vehicles=tuple(vehicle_specs(s)), signing=s.security.signing,
                verify=s.security.verify, seed=s.seed, phase_start_steps=s.timing.phase_start_steps,
                phase_spread_steps=s.timing.phase_spread_steps)

