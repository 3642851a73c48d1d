"""The controller registry: every car-following model in one place, known to every engine by its name.

A model is one module that holds, side by side, its parameters (one frozen dataclass with a
``model: Literal["<name>"]`` tag and units in the field names), its scalar step, its array step,
the internals it records and the names of the terms that can bind its decision, and registers them
here as a ``ControllerModel`` (``vehicles/iadm.py`` and ``vehicles/idm.py`` are the examples;
``docs/adding-a-model.md`` walks through a new one). Registering is all it takes:

* the scenario schema (``testbed.scenario``) takes ``controller.model: <name>`` with its params;
* the vehicle's decision (``vehicles.vehicle.decide``: the in-process engine, the vehicle and
  channel processes) calls ``step``;
* the batch engine groups the vehicles of each model and calls ``step_arrays`` on them;
* the recording and the traces carry ``internals`` (``internal_keys()``, the union in order) and
  the ``bound`` names (``bound_names()``).

Models outside this package register through the ``v2x_testbed.controllers`` entry-point group
(each entry point a module that calls ``register`` when imported).

The contract of the two forms, checked for every registered model by the tests
(``tests/unit/test_registry.py``: every params field moves both outputs; random inputs give the same
bits): ``step(speed_mps, s_fgap_m, leader_speed_mps | None, params, dt_s)`` returns an object with
``speed_next_mps``, ``bound`` (one of ``bounds``) and an attribute per name in ``internals``;
``step_arrays(speed, s_fgap, leader_speed, has_leader, arrays, dt_s)`` does the same elementwise
on float arrays (``has_leader`` False where the scalar gets ``None``) and returns a dict of arrays,
``bound`` as codes into ``bounds``; ``arrays(rows)`` turns a 2-D list of params (replicas x
vehicles) into what ``step_arrays`` takes (``field_arrays`` does the usual part).

The optional extension, for models that need more than the gap and the speeds (IDM and IADM
declare nothing and keep the plain contract): ``inputs`` names extra inputs out of
``EXTRA_INPUTS``, ``memory`` declares a per-vehicle memory, a tuple of (name, initial float) carried
from one step to the next. A model that declares either takes one more argument, ``extra``: a dict
holding each declared input and ``"memory"`` (the tuple of the memory's values: floats in ``step``,
(replicas x vehicles) arrays in ``step_arrays``), and returns the new memory too (``terms.memory``,
a tuple of floats; ``out["memory"]``, a tuple of arrays). The engines keep the memory between
steps, starting from ``initial_memory()``. ``fallback`` names the internal (1.0 or 0.0) that says the
controller runs degraded (CACC on its ACC law without fresh V2X, ...): the recording derives
``controller_fallback`` / ``controller_resume`` events from its changes.

Pure: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from vehicles._numpy import np

BUILTIN = ("vehicles.iadm", "vehicles.idm", "vehicles.acc", "vehicles.cacc", "vehicles.ploeg")  # imported first, in this order (the recording's key order)
ENTRY_POINTS = "v2x_testbed.controllers"

# What a model may declare in ``inputs`` (scalar form: a float or a bool; array form: arrays).
EXTRA_INPUTS = {
    "accel_mps2": "own acceleration over the last step, (v_k - v_{k-1}) / dt (0 at the start)",
    "leader_accel_mps2": "the acceleration the V2X beacon of the vehicle followed carries (nan where "
                         "v2x_fresh is False)",
    "v2x_fresh": "the controller follows a vehicle it has a fresh beacon of: a V2X estimate within the "
                 "timeout that fusion keeps (no sensed vehicle clearly closer)",
}


@dataclass(frozen=True)
class ControllerModel:
    """One registered car-following model (see the module docstring for the contract)."""

    name: str  # the scenario's controller.model
    params: type  # its parameters: a frozen dataclass (vehicles._config.params) with model: Literal[name]
    step: Callable[..., Any]
    arrays: Callable[[Sequence[Sequence[Any]]], Any]
    step_arrays: Callable[..., dict]
    internals: tuple[str, ...]  # the terms recorded each step (floats), besides 'bound'
    bounds: tuple[str, ...]  # what may bind a decision: the values of the scalar's bound
    summary: str = ""  # one line for help texts and docs
    inputs: tuple[str, ...] = ()  # extra inputs, out of EXTRA_INPUTS (the extension: module docstring)
    memory: tuple[tuple[str, float], ...] = ()  # per-vehicle memory: (name, initial value)
    fallback: str | None = None  # the internal that is 1.0 while the controller runs degraded
    # the problems of its parameters at a step length (``(params, step_s) -> ['field: why', ...]``):
    # a scenario's checks name them (e.g. a discretisation that is unstable at that step)
    problems: Callable[[Any, float], list[str]] | None = None

    @property
    def extended(self) -> bool:
        """Whether ``step`` / ``step_arrays`` take the ``extra`` argument."""
        return bool(self.inputs or self.memory)

    def initial_memory(self) -> tuple[float, ...]:
        return tuple(float(v) for _, v in self.memory)

    def __post_init__(self) -> None:
        tag = getattr(self.params, "__dataclass_fields__", {}).get("model")
        if tag is None or tag.default != self.name:
            raise ValueError(f"controller {self.name!r}: its params need a field model = {self.name!r}")
        if "bound" in self.internals or len(set(self.internals)) != len(self.internals):
            raise ValueError(f"controller {self.name!r}: internals must be distinct and not 'bound'")
        unknown = [x for x in self.inputs if x not in EXTRA_INPUTS]
        if unknown:
            raise ValueError(f"controller {self.name!r}: unknown inputs {unknown} (known: {', '.join(EXTRA_INPUTS)})")
        if self.fallback is not None and self.fallback not in self.internals:
            raise ValueError(f"controller {self.name!r}: its fallback must be one of its internals")


_MODELS: dict[str, ControllerModel] = {}
_loaded = False


def register(model: ControllerModel) -> ControllerModel:
    """Add ``model``; a second model of the same name is an error (unless it is the same entry)."""
    old = _MODELS.get(model.name)
    if old is not None and old != model:
        raise ValueError(f"controller {model.name!r} is registered twice")
    _MODELS[model.name] = model
    return model


def _load() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for name in BUILTIN:
        importlib.import_module(name)
    for ep in metadata.entry_points(group=ENTRY_POINTS):
        ep.load()


def models() -> list[ControllerModel]:
    """Every registered model: the built-ins first, in ``BUILTIN`` order (whatever order they were
    imported in), then the others in the order they registered."""
    _load()
    first = [m for m in _MODELS.values() if m.params.__module__ in BUILTIN]
    first.sort(key=lambda m: BUILTIN.index(m.params.__module__))
    return first + [m for m in _MODELS.values() if m not in first]


def get(name: str) -> ControllerModel:
    _load()
    try:
        return _MODELS[name]
    except KeyError:
        raise KeyError(f"no controller model {name!r} (registered: {', '.join(_MODELS)})") from None


def names() -> list[str]:
    return [m.name for m in models()]


def _union(seqs) -> tuple[str, ...]:
    out: list[str] = []
    for seq in seqs:
        out += [x for x in seq if x not in out]
    return tuple(out)


def internal_keys() -> tuple[str, ...]:
    """Every model's internals, in registration order, each once: the recorded columns."""
    return _union(m.internals for m in models())


def bound_names() -> tuple[str, ...]:
    """Every model's bound names, in registration order, each once."""
    return _union(m.bounds for m in models())


def fallback_keys() -> tuple[str, ...]:
    """The internals that flag a degraded controller (``ControllerModel.fallback``), each once."""
    return _union((m.fallback,) for m in models() if m.fallback is not None)


def field_arrays(params: Sequence[Sequence[object]]) -> dict[str, np.ndarray]:
    """``params[r][c]`` (frozen dataclasses of one type) -> {field: (R, C) array}: floats, or object
    arrays for text fields (compare them with ``==``)."""
    shape = (len(params), len(params[0]))
    out = {}
    for name in type(params[0][0]).__dataclass_fields__:
        values = [[getattr(p, name) for p in row] for row in params]
        arr = np.array(values, dtype=object if isinstance(values[0][0], str) else float)
        out[name] = arr.reshape(shape)
    return out
