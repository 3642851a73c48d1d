"""Suite-wide: no process started by the tests is left behind.

Every process the suite starts inherits ``TESTBED_TEST_SESSION`` (set here, before any test runs);
at the end of the session no live process may still carry it in its environment.
"""

from __future__ import annotations

import os
import uuid

import pytest
from proctools import live_processes

MARK = "TESTBED_TEST_SESSION"
os.environ.setdefault(MARK, uuid.uuid4().hex)


def processes_of_this_session() -> list[tuple[int, str]]:
    """(pid, command line) of live processes (not zombies, not us) that carry this session's mark."""
    tag = f"{MARK}={os.environ[MARK]}".encode()
    return [(pid, cmd) for pid, cmd, env in live_processes(environ=True) if tag in env.split(b"\0")]


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind():
    yield
    left = [(pid, cmd) for pid, cmd in processes_of_this_session() if "pytest" not in cmd]
    assert left == [], f"processes left behind by the test suite: {left}"
