"""Shared configuration of the core's frozen parameter dataclasses.

Parameters are plain frozen dataclasses (``@params``) whose ranges are annotated-types constraints
(``Annotated[float, Ge(0), Le(20)]``, the vocabulary pydantic reads), so importing or building one
needs no pydantic: a vehicle process that gets its parameters from the run's
plan (``testbed.config.plan``) stays lean. A scenario's pydantic models take them as fields (unknown
keys are errors, through ``__pydantic_config__``; every range is checked and the error names the
field); one built by hand is checked by its ``__post_init__`` against the same annotated ranges and
literals (a ValueError naming the field); ``checked(cls, **fields)`` validates one as a scenario
does (a ``pydantic.ValidationError``). Nothing here does I/O.
"""

from __future__ import annotations

import functools
import typing
from dataclasses import dataclass

from annotated_types import Ge, Gt, Le, Lt  # noqa: F401  (re-exported: the constraints of every params field)

STRICT = {"extra": "forbid"}  # pydantic's ConfigDict, as the plain dict it is: unknown keys are errors

T = typing.TypeVar("T")


_BOUNDS = ((Ge, "ge", ">=", lambda x, b: x >= b), (Gt, "gt", ">", lambda x, b: x > b),
           (Le, "le", "<=", lambda x, b: x <= b), (Lt, "lt", "<", lambda x, b: x < b))


def _rules(cls: type) -> tuple:
    """Per field: (name, allowed literals or None, ((symbol, bound, test), ...)) from its annotation."""
    rules = []
    for name, hint in typing.get_type_hints(cls, include_extras=True).items():
        literals, bounds = None, []
        if typing.get_origin(hint) is typing.Annotated:
            base, *metas = typing.get_args(hint)
            for meta in metas:
                for kind, attr, symbol, test in _BOUNDS:
                    if isinstance(meta, kind):
                        bounds.append((symbol, getattr(meta, attr), test))
            hint = base
        if typing.get_origin(hint) is typing.Literal:
            literals = typing.get_args(hint)
        if literals is not None or bounds:
            rules.append((name, literals, tuple(bounds)))
    return tuple(rules)


def _check(self) -> None:
    """``__post_init__`` of every ``@params`` class: the annotated ranges and literals, so one built
    by hand is refused as a scenario would refuse it (ValueError naming the class and the field)."""
    cls = type(self)
    rules = cls.__dict__.get("_params_rules")
    if rules is None:
        rules = _rules(cls)
        type.__setattr__(cls, "_params_rules", rules)
    for name, literals, bounds in rules:
        value = getattr(self, name)
        if literals is not None and value not in literals:
            raise ValueError(f"{cls.__name__}.{name}: {value!r} is not one of {', '.join(map(repr, literals))}")
        for symbol, bound, test in bounds:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not test(value, bound):
                raise ValueError(f"{cls.__name__}.{name}: {value!r} is not a number {symbol} {bound}")


@typing.dataclass_transform(frozen_default=True)
def params(cls: type[T]) -> type[T]:
    """A frozen dataclass of parameters that pydantic validates strictly wherever a scenario holds it;
    built by hand, its ``__post_init__`` checks the same annotated ranges and literals."""
    cls.__pydantic_config__ = STRICT
    own = cls.__dict__.get("__post_init__")  # a class's own check (e.g. ramps in order) runs after the ranges

    def __post_init__(self) -> None:
        _check(self)
        if own is not None:
            own(self)

    cls.__post_init__ = __post_init__
    return dataclass(frozen=True)(cls)


@functools.lru_cache(maxsize=None)
def _adapter(cls: type):
    from pydantic import TypeAdapter

    return TypeAdapter(cls)


def checked(cls: type[T], /, **fields) -> T:
    """``cls(**fields)`` validated as a scenario validates it (``pydantic.ValidationError`` naming the field)."""
    return _adapter(cls).validate_python(fields)
