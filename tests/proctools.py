"""The live processes of this machine, read from /proc (shared by tests/conftest.py and the tests
that check that a run leaves no process behind), and the wait for a run's ``procs/bus.json``."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

BUS_POLL_S = 0.02  # the stdlib has no file-creation wait (no inotify): a short poll, only here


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


def wait_for_bus_json(out: Path, proc: subprocess.Popen | None, timeout_s: float) -> dict:
    """The parsed ``out/procs/bus.json`` of a multi-process run (``run_id``, ``endpoint``,
    ``secure``): the launcher writes it (testbed/engines/lockstep.py, ``write_json_atomic``) once the
    bus is up (its router started, or the endpoint it was given), before it starts the run's other
    processes. It is written via a rename, so once the
    file exists it is whole: a file that is not JSON is an error here, not a file being written.

    Waits at most ``timeout_s``; fails (AssertionError naming the file) if ``proc``, the process
    that runs the launcher (None: the launcher runs in this process), exits first (with its exit
    code) or the time passes."""
    bus = Path(out) / "procs" / "bus.json"
    deadline = time.monotonic() + timeout_s
    while not bus.exists():
        if proc is not None and proc.poll() is not None and not bus.exists():  # it may write, then exit
            raise AssertionError(f"{bus} never written: the run's process (pid {proc.pid}) exited "
                                 f"first, exit code {proc.returncode}")
        if time.monotonic() >= deadline:
            running = "" if proc is None else f" (pid {proc.pid} still running)"
            raise AssertionError(f"{bus} not written within {timeout_s:g} s{running}")
        time.sleep(BUS_POLL_S)
    text = bus.read_text(encoding="utf-8")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise AssertionError(f"{bus} is not JSON ({exc}): {text[:200]!r}") from None


class StateSubscription:
    """``on_state(State)`` for every vehicle state of a run however it travels: on ``state/<id>``
    (real time, a ghost's) or as the state part of a lockstep vehicle's ``step/<id>``; states that
    do not decode are left out. ``undeclare()`` ends it (both subscribers)."""

    def __init__(self, z, run_id: str, on_state, vehicles, vehicle: str = "*") -> None:
        from testbed.bus import keys
        from testbed.bus.messages import decode_state, split_step

        names = set(vehicles)

        def callback(sample) -> None:
            who, raw = keys.last(sample.key_expr), sample.payload.to_bytes()
            if str(sample.key_expr).split("/")[2] == "step":
                parts = [obj for kind, obj in split_step(raw, who) or () if kind == "state"]
            else:
                parts = [raw]
            for part in parts:
                m = decode_state(part, names)
                if m is not None:
                    on_state(m)

        self.subs = [z.declare_subscriber(key(run_id, vehicle), callback) for key in (keys.state, keys.step)]

    def undeclare(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.subs = []
