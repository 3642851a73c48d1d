"""v2x-testbed: a Zenoh-based multi-process V2X emulation testbed for CAV platoons (README.md)."""

from __future__ import annotations


def version() -> str:
    """The installed distribution's version (``testbed --version``, the image tag of ``testbed compose``)."""
    from importlib import metadata

    try:
        return metadata.version("v2x-testbed")
    except metadata.PackageNotFoundError:  # a source tree on sys.path that was never installed
        return "0+unknown"
