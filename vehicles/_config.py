"""Shared configuration of the core's frozen parameter dataclasses.

Parameters are plain frozen dataclasses (``@params``) whose ranges are annotated-types constraints
(``Annotated[float, Ge(0), Le(20)]``, the vocabulary pydantic reads), so importing or building one
needs neither pydantic nor any check: a vehicle process that gets its parameters from the run's
plan (``testbed.config.plan``) stays lean. They are validated once, when a scenario is loaded: the
scenario's pydantic models take them as fields (unknown keys are errors, through
``__pydantic_config__``; every range is checked and the error names the field). ``checked(cls,
**fields)`` validates one built by hand the same way. Nothing here does I/O.
"""

from __future__ import annotations

import functools
import typing
from dataclasses import dataclass

from annotated_types import Ge, Gt, Le  # noqa: F401  (re-exported: the constraints of every params field)

STRICT = {"extra": "forbid"}  # pydantic's ConfigDict, as the plain dict it is: unknown keys are errors

T = typing.TypeVar("T")


@typing.dataclass_transform(frozen_default=True)
def params(cls: type[T]) -> type[T]:
    """A frozen dataclass of parameters that pydantic validates strictly wherever a scenario holds it."""
    cls.__pydantic_config__ = STRICT
    return dataclass(frozen=True)(cls)


@functools.lru_cache(maxsize=None)
def _adapter(cls: type):
    from pydantic import TypeAdapter

    return TypeAdapter(cls)


def checked(cls: type[T], /, **fields) -> T:
    """``cls(**fields)`` validated as a scenario validates it (``pydantic.ValidationError`` naming the field)."""
    return _adapter(cls).validate_python(fields)
