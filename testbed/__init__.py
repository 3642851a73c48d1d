"""v2x-testbed: a Zenoh-based multi-process V2X emulation testbed for CAV platoons (README.md).

The adapters around the pure core (vehicles/, channel/: models with no I/O, which import nothing
of testbed/), in layers; a module imports only from its own layer or a lower one
(tests/unit/test_layers.py checks it), lowest first:

1. ``config``: the scenario and its YAML;
2. ``common``: the vocabulary of a run (result, metrics, run directory, stop signal);
3. ``bus``: Zenoh keys, message formats, session configuration, access control;
4. ``engines``: in-process, batch, and the lockstep launcher;
5. ``record``: recording (MCAP), viewing (Rerun), replay, report;
6. ``procs``: the single processes of a multi-process run;
7. ``studies``: paper, readings, sweeps and their reports;
8. ``deploy``: Docker Compose;
9. ``api`` (the Python API: ``run``, ``sweep``, ``load``; docs/api.md), ``cli``, ``_entry`` (the
   command's entry point) and ``__main__``: the command line, on top of everything.

This module (``version``) and ``progress`` (progress bars) import nothing of testbed/ and may be
imported from any layer. The API's names are re-exported here on first use (``testbed.run``,
``testbed.sweep``, ``testbed.load``, ...; ``__getattr__``), so ``import testbed`` stays cheap: a
vehicle process imports testbed.* without pandas, pyarrow, pydantic or numpy.
"""

from __future__ import annotations


def version() -> str:
    """The installed distribution's version (``testbed --version``, the image tag of ``testbed compose``)."""
    from importlib import metadata

    try:
        return metadata.version("v2x-testbed")
    except metadata.PackageNotFoundError:  # a source tree on sys.path that was never installed
        return "0+unknown"


# the Python API (testbed/api.py), imported on first use of one of its names
API_NAMES = frozenset({"run", "sweep", "load", "Run", "Sweep", "RunError"})
__all__ = ["version", *sorted(API_NAMES)]


def __getattr__(name: str):
    if name in API_NAMES:
        from testbed import api  # the one upward import: lazy (tests/unit/test_layers.py, LAZY)

        return getattr(api, name)
    raise AttributeError(f"module 'testbed' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *API_NAMES})
