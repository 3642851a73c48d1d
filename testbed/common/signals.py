"""SIGINT/SIGTERM as a flag (``StopSignal``), for every process of a run and for the viewers.

Here, below the processes and the recording, because both the processes (testbed/procs/) and the
viewer (testbed/record/viewer.py) wait on it.
"""

from __future__ import annotations

import signal
import time

POLL_S = 0.25  # the longest single wait of a loop that polls a StopSignal


_EARLY: "StopSignal | None" = None  # installed by ``install_early`` before a process's heavy imports
_RECEIVED: int | None = None  # the first SIGINT/SIGTERM any StopSignal of this process caught


def received() -> int | None:
    """The first signal any ``StopSignal`` of this process caught (None: none yet)."""
    return _RECEIVED


def install_early() -> None:
    """Catch SIGINT/SIGTERM from the very start of a process of a run (``testbed._entry``), before its
    seconds of imports (numpy, pydantic, zenoh, rerun): the first ``StopSignal.install()`` after it
    takes over a signal that came in the meantime. Without it, a container stopped while the process
    was still importing died of the signal (exit 143) instead of stopping cleanly (exit 0)."""
    global _EARLY
    _EARLY = StopSignal().install()


class StopSignal:
    """SIGINT/SIGTERM as a flag that the loops poll (every wait here has a timeout of at most ``POLL_S``).

    The handler only stores the signal number. A handler that takes a lock (``Queue.put``,
    ``Event.set``) deadlocks when the signal lands while the main thread holds that same lock: Python
    runs handlers in the main thread between bytecodes, e.g. inside ``Queue.get`` with the queue's
    mutex held (seen: a channel process hung on SIGTERM about once in fifteen runs until SIGKILLed).
    """

    def __init__(self) -> None:
        self.signum: int | None = None

    def install(self) -> "StopSignal":
        def handler(signum, _frame):
            global _RECEIVED
            self.signum = signum
            if _RECEIVED is None:
                _RECEIVED = signum

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        global _EARLY
        early, _EARLY = _EARLY, None
        if early is not None and early is not self and self.signum is None:
            self.signum = early.signum  # a signal before this handler was in place
        return self

    def wait(self, timeout_s: float | None = None) -> bool:
        """Sleep until a signal (True) or ``timeout_s`` (False; None: no limit)."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while self.signum is None:
            left = POLL_S if end is None else min(POLL_S, end - time.monotonic())
            if left <= 0:
                return False
            time.sleep(left)
        return True
