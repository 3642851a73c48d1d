"""The live processes of this machine, read from /proc (shared by tests/conftest.py and the tests
that check that a run leaves no process behind)."""

from __future__ import annotations

import os
from pathlib import Path


def live_processes(*, environ: bool = False) -> list[tuple[int, str, bytes]]:
    """(pid, command line, environment block or b"") of every live process but zombies and us."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            state = Path(f"/proc/{entry}/stat").read_text().split(") ", 1)[1][0]
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            env = Path(f"/proc/{entry}/environ").read_bytes() if environ else b""
        except OSError:
            continue
        if state != "Z":
            found.append((int(entry), cmd, env))
    return found


def procs_with(text: str) -> list[int]:
    """Pids of live processes whose command line contains ``text``."""
    return [pid for pid, cmd, _ in live_processes() if text in cmd]
