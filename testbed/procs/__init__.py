"""Layer 6, the single processes of the multi-process runners (``testbed vehicle``, ``testbed
channel``, ``testbed coordinator``, ``testbed recorder``, ``testbed router``). They may import the
pure core and every layer below (config, common, bus, engines, record); a process module never
imports another one: what two of them share lives here, in ``busio.py`` or in ``ghost.py``.

Shared plumbing: an inbox fed by Zenoh callbacks (a ``queue.Queue``, so every wait has a timeout),
signal handling that turns SIGINT/SIGTERM into a clean stop (``testbed.common.signals``), a watch
on the parent process, and reliable, blocking, express publishers. ``busio.py``: the ``Bus`` the
vehicle's and the channel's step logic run over, and its Zenoh adapter.
"""

from __future__ import annotations

import os
import queue
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from testbed.common.rundir import disk_full
from testbed.common.signals import POLL_S, StopSignal, received

STEP_TIMEOUT_S = 30.0  # a process gives up when nothing it waits for comes for this long
CONNECT_TIMEOUT_S = 30.0


class ProcessExit(Exception):
    """Leave the main loop with ``code`` (0: stopped by a signal, 1: failure)."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class Inbox:
    """Items from Zenoh callbacks, with deadlines, signals and a parent watch.

    Callers put items of their own shape on ``q`` (the vehicle and the channel ``busio.Item``s,
    through ``busio.feeder``).
    """

    def __init__(self, *, max_wall_s: float, step_timeout_s: float = STEP_TIMEOUT_S) -> None:
        self.q: queue.Queue = queue.Queue()
        self.deadline = time.monotonic() + max_wall_s
        self.step_timeout_s = step_timeout_s
        self.parent = os.getppid()
        self.stop = StopSignal()

    @property
    def signalled(self) -> int | None:
        return self.stop.signum

    def install_signals(self) -> None:
        self.stop.install()

    def check(self, what: str) -> None:
        """Raise ProcessExit on a signal, the wall-clock limit or a dead parent (for loops that can
        go on without waiting on the inbox, e.g. a channel stepping only ghosts)."""
        if self.signalled is not None:
            raise ProcessExit(0, f"stopped by signal {self.signalled}")
        if time.monotonic() > self.deadline:
            raise ProcessExit(1, f"run wall-clock limit reached while {what}")
        if os.getppid() != self.parent:
            raise ProcessExit(1, "the launcher is gone")

    def get_until(self, wall_unix_s: float, what: str):
        """The next item, or None once the wall clock reaches ``wall_unix_s`` (real-time loops)."""
        while True:
            self.check(f"waiting for {what}")
            left = wall_unix_s - time.time()
            if left <= 0:
                return None
            try:
                return self.q.get(timeout=min(left, POLL_S))
            except queue.Empty:
                continue

    def get(self, what: str) -> tuple[str, bytes]:
        """The next item; raises ProcessExit on a signal, a dead parent or a timeout."""
        waited_since = time.monotonic()
        while True:
            self.check(f"waiting for {what}")
            if time.monotonic() - waited_since > self.step_timeout_s:
                raise ProcessExit(1, f"nothing for {self.step_timeout_s:.0f} s while waiting for {what}")
            try:
                return self.q.get(timeout=POLL_S)
            except queue.Empty:
                continue


@dataclass(frozen=True)
class ProcOptions:
    """What every single process of a run is started with (``testbed vehicle|channel|coordinator|recorder``)."""

    run_dir: Path
    run_id: str
    connect: tuple[str, ...]
    listen: tuple[str, ...] = ()
    scenario: str | None = None  # a path or built-in name; None: ``run_dir/scenario.yaml``
    plan: Path | None = None  # a vehicle's plan (testbed/config/plan.py); None: from the scenario
    overrides: tuple[str, ...] = ()
    user: str | None = None
    password: str | None = None
    mode: str = "lockstep"
    max_wall_s: float = 600.0
    step_timeout_s: float = STEP_TIMEOUT_S
    extra: dict = field(default_factory=dict)

    def load_scenario(self):
        from testbed.config.scenario import load_scenario

        if self.scenario is not None:
            return load_scenario(self.scenario, list(self.overrides))
        return load_scenario(str(Path(self.run_dir) / "scenario.yaml"))

    def load_plan(self):
        """The run's ``Plan``: read from ``plan`` (the launcher's, plain data: no YAML, no pydantic),
        else built from the scenario (``load_scenario``: compose, a process started by hand)."""
        if self.plan is not None:
            from testbed.config.plan import read_plan

            return read_plan(self.plan)
        from testbed.config.scenario import plan_of

        return plan_of(self.load_scenario())

    def credentials(self) -> tuple[str | None, str | None]:
        """``--user``/``--password`` if given, else the file ``$TESTBED_ZENOH_CREDENTIALS`` names
        (``testbed run`` gives each process its own: testbed/bus/credentials.py), else none."""
        from testbed.bus.credentials import from_environment

        if self.user is not None or self.password is not None:
            return self.user, self.password
        try:
            found = from_environment()
        except ValueError as exc:
            raise ProcessExit(2, str(exc)) from None
        return (None, None) if found is None else found

    def tls(self) -> dict | None:
        """The ``tls`` settings of ``$TESTBED_ZENOH_CREDENTIALS`` (a TLS run's client certificate, key
        and run CA: testbed/bus/tls.py), else none; a ``tls/`` endpoint without them is an error."""
        from testbed.bus.credentials import tls_from_environment

        try:
            tls = tls_from_environment()
        except ValueError as exc:
            raise ProcessExit(2, str(exc)) from None
        if tls is None and any(ep.startswith("tls/") for ep in self.connect):
            raise ProcessExit(2, "a tls/ endpoint needs a credentials file with TLS settings in "
                                 "$TESTBED_ZENOH_CREDENTIALS (`testbed compose --tls`)")
        return tls

    def open_session(self) -> zenoh.Session:
        from testbed.bus.zenoh_conf import session_config

        if received() is not None:  # a stop while the process was starting: do not connect at all
            raise ProcessExit(0, f"stopped by signal {received()} before connecting")
        user, password = self.credentials()
        tls = self.tls()
        # retry for a while if the router is not up yet (compose starts services in any order)
        return zenoh.open(session_config("client", connect=self.connect, listen=self.listen,
                                         user=user, password=password, tls=tls,
                                         connect_timeout_ms=int(1000 * min(CONNECT_TIMEOUT_S, self.max_wall_s))))


def run_main(name: str, body, run_dir: Path | None = None) -> int:
    """Run ``body()`` (returns the exit code) turning Zenoh errors, ProcessExit and a full disk
    (writing into ``run_dir``) into exit codes."""
    try:
        code = body()
    except OSError as exc:
        message = disk_full(exc, run_dir)
        if message is None:
            raise
        log(name, message)
        return 1
    except zenoh.ZError as exc:
        if received() is not None:  # stopped while connecting: a clean stop, not a failure
            log(name, f"stopped by signal {received()} while connecting")
            return 0
        log(name, f"zenoh: {exc}")
        return 1
    except ProcessExit as exc:
        log(name, exc.reason)
        return exc.code
    return code


def sleep_until(wall_unix_s: float, spin_s: float = 0.0002) -> None:
    """Sleep until the wall clock reads ``wall_unix_s``: ``time.sleep`` then a short spin (sub-ms).

    The spin yields the GIL at every turn (``sleep(0)``): a bare busy loop would hold it for the
    interpreter's whole switch interval (5 ms) and delay the Zenoh callback threads by as much.
    """
    left = wall_unix_s - time.time()
    if left > spin_s:
        time.sleep(left - spin_s)
    while time.time() < wall_unix_s:
        time.sleep(0)


def publisher(session: zenoh.Session, key: str, *, remote_only: bool = False) -> zenoh.Publisher:
    """Reliable, blocking (never drops on congestion), express (no batching delay); ``remote_only``:
    not delivered to this session's own subscribers."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, express=True,
        reliability=zenoh.Reliability.RELIABLE,
        allowed_destination=zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY,
    )


def log(name: str, text: str) -> None:
    print(f"[{name}] {text}", file=sys.stderr, flush=True)
