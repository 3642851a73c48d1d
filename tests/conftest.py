"""Suite-wide: no process started by the tests is left behind.

Every process the suite starts inherits ``TESTBED_TEST_SESSION`` (set here, before any test runs);
at the end of the session no live process may still carry it in its environment.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest

MARK = "TESTBED_TEST_SESSION"
os.environ.setdefault(MARK, uuid.uuid4().hex)


def processes_of_this_session() -> list[tuple[int, str]]:
    """(pid, command line) of live processes (not zombies, not us) that carry this session's mark."""
    tag = f"{MARK}={os.environ[MARK]}".encode()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            env = Path(f"/proc/{entry}/environ").read_bytes()
            state = Path(f"/proc/{entry}/stat").read_text().split(") ", 1)[1][0]
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if tag in env.split(b"\0") and state != "Z":
            found.append((int(entry), cmd))
    return found


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind():
    yield
    left = [(pid, cmd) for pid, cmd in processes_of_this_session() if "pytest" not in cmd]
    assert left == [], f"processes left behind by the test suite: {left}"
