"""numpy for the array forms of vehicles/*, loaded on first use.

Each model keeps its scalar and array forms side by side in one module; only the array forms (the
batch engine's, the channel's sensing) use numpy. ``np`` here is numpy itself once anything touches
it, but importing a model does not load it (``importlib.util.LazyLoader``): a vehicle process, which
runs the scalar forms only, never pays numpy's ~13 MiB. If numpy is already imported, ``np`` is that
module. The numbers are numpy's own either way.
"""

from __future__ import annotations

import importlib.util
import sys
import typing


def lazy_module(name: str):
    """The module ``name``, from ``sys.modules`` if imported, else one that imports itself on first
    attribute access (registered in ``sys.modules``, so every later ``import name`` shares it)."""
    module = sys.modules.get(name)
    if module is not None:
        return module
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"no module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module


def is_loaded(name: str) -> bool:
    """Whether ``name`` has really been imported (not just registered lazily)."""
    module = sys.modules.get(name)
    return module is not None and not isinstance(module, importlib.util._LazyModule)


if typing.TYPE_CHECKING:
    import numpy as np
else:
    np = lazy_module("numpy")
