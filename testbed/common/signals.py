"""SIGINT/SIGTERM as a flag (``StopSignal``), for every process of a run and for the viewers.

Here, below the processes and the recording, because both the processes (testbed/procs/) and the
viewer (testbed/record/viewer.py) wait on it.
"""

from __future__ import annotations

import signal
import time

POLL_S = 0.25  # the longest single wait of a loop that polls a StopSignal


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
            self.signum = signum

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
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
