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
PROFILE_VAR = "TESTBED_PROFILE_DIR"  # run_main: profile each process's main thread into this folder


class ProcessExit(Exception):
    """Leave the main loop with ``code`` (0: stopped by a signal, 1: failure)."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class Fifo(queue.Queue):
    """The inbox queue: a ``queue.Queue`` whose ``put`` wakes a waiting ``take`` only for an item the
    consumer needs now, so a process is not woken once per message (each wake-up is a context
    switch and a GIL hand-over, and on a busy machine a wait for a core: docs/performance.md,
    "lockstep").

    Items of a ``quiet`` kind never wake it (they are taken with the next item that does, or at the
    poll timeout); items of a ``counted`` kind wake it once ``want`` of them came since it began to
    wait (``take(timeout, want)``); any other item wakes it at once. With the defaults (nothing quiet
    or counted) it is a plain ``queue.Queue``. An item's kind is ``item.kind`` (``busio.Item``) or
    ``item[0]`` (a tuple).
    """

    def __init__(self, *, quiet=(), counted=()) -> None:
        super().__init__()
        self.quiet = frozenset(quiet)
        self.counted = frozenset(counted)
        self._want = 1
        self._counted_in = 0
        self._woke = False
        self._every = False  # the consumer waits for any item (``take(..., every=True)``)

    def put(self, item, block: bool = True, timeout: float | None = None) -> None:
        with self.mutex:
            if self._append(item):
                self._woke = True
                self.not_empty.notify()

    def put_many(self, items) -> None:
        """``put`` each of ``items`` in order under one lock, with at most one wake-up (the parts of
        one ``step`` message: ``busio.step_feeder``)."""
        with self.mutex:
            wake = False
            for item in items:
                wake = self._append(item) or wake  # (every item appended and counted)
            if wake:
                self._woke = True
                self.not_empty.notify()

    def _append(self, item) -> bool:
        """Queue ``item`` (the mutex held): True if it should wake the consumer (any item when it
        waits for every one; else not a quiet one, nor a counted one before ``want`` of them came)."""
        self.queue.append(item)
        self.unfinished_tasks += 1
        if self._every:
            return True
        kind = item[0] if type(item) is tuple else getattr(item, "kind", None)
        if kind in self.quiet:
            return False
        if kind in self.counted:
            self._counted_in += 1
            return self._counted_in >= self._want
        return True

    def take(self, timeout: float, want: int = 1, every: bool = False):
        """The next item: at once if one is queued, else after waiting (at most ``timeout``) for a
        waking item (``want``: counted items to wait for; ``every``: any item wakes it).
        ``queue.Empty`` if none came."""
        with self.not_empty:
            if not self.queue:
                self._want, self._counted_in, self._woke, self._every = max(1, want), 0, False, every
                end = time.monotonic() + timeout
                while not self._woke:
                    left = end - time.monotonic()
                    if left <= 0:
                        break
                    self.not_empty.wait(left)
                self._want, self._every = 1, False
                if not self.queue:
                    raise queue.Empty
            return self.queue.popleft()

    def take_arrived_by(self, wall_unix_s: float):
        """The next item if it arrived by ``wall_unix_s`` (its ``arrived_unix_s``: a ``busio.Item``),
        else None; never waits."""
        with self.mutex:
            if self.queue and self.queue[0].arrived_unix_s <= wall_unix_s:
                return self.queue.popleft()
        return None


class Inbox:
    """Items from Zenoh callbacks, with deadlines, signals and a parent watch.

    Callers put items of their own shape on ``q`` (the vehicle and the channel ``busio.Item``s,
    through ``busio.feeder``). ``quiet`` / ``counted``: kinds that do not wake the process at once
    (``Fifo``); ``expect(n)``: the next wait needs ``n`` counted items before it is worth waking.
    """

    def __init__(self, *, max_wall_s: float, step_timeout_s: float = STEP_TIMEOUT_S, quiet=(), counted=()) -> None:
        self.q: Fifo = Fifo(quiet=quiet, counted=counted)
        self.deadline = time.monotonic() + max_wall_s
        self.step_timeout_s = step_timeout_s
        self.parent = os.getppid()
        self.stop = StopSignal()
        self.want = 1

    @property
    def signalled(self) -> int | None:
        return self.stop.signum

    def install_signals(self) -> None:
        self.stop.install()

    def expect(self, n: int) -> None:
        """A hint for the next wait: ``n`` counted items must come before anything can be done."""
        self.want = n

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
        """The next item that arrived by ``wall_unix_s``, or None once the wall clock reaches it with
        none such queued (real-time loops; any item wakes this wait, quiet ones too: a deadline's
        caller sorts everything that came before it). A deadline that has passed still returns
        what arrived by it, at once: a loop running behind (a busy channel) takes its input in
        arrival order and judges it by its arrival, as ``tests/fakebus.py`` does; returning None
        instead made the channel send one bundle per beacon while it was behind, which kept it
        behind (docs/performance.md, "scale")."""
        while True:
            self.check(f"waiting for {what}")
            left = wall_unix_s - time.time()
            if left <= 0:
                return self.q.take_arrived_by(wall_unix_s)
            try:
                return self.q.take(min(left, POLL_S), every=True)
            except queue.Empty:
                continue

    def get(self, what: str) -> tuple[str, bytes]:
        """The next item; raises ProcessExit on a signal, a dead parent or a timeout."""
        waited_since = time.monotonic()
        want, self.want = self.want, 1
        while True:
            self.check(f"waiting for {what}")
            if time.monotonic() - waited_since > self.step_timeout_s:
                raise ProcessExit(1, f"nothing for {self.step_timeout_s:.0f} s while waiting for {what}")
            try:
                return self.q.take(POLL_S, want)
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
    (writing into ``run_dir``) into exit codes.

    ``$TESTBED_PROFILE_DIR`` (a study of the processes' costs, docs/performance.md "lockstep"):
    ``body`` runs under cProfile (its main thread's CPU time only) and the profile goes to ``DIR/<name>.prof``."""
    prof_dir = os.environ.get(PROFILE_VAR)
    if prof_dir:
        import cProfile

        profile, plain = cProfile.Profile(time.thread_time), body  # CPU, not the waits

        def body():
            try:
                return profile.runcall(plain)
            finally:
                Path(prof_dir).mkdir(parents=True, exist_ok=True)
                profile.dump_stats(str(Path(prof_dir) / f"{name}.prof"))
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
