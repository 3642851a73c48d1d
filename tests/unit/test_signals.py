"""SIGINT/SIGTERM handling of the processes (testbed/procs): the handler must never take a lock.

Python runs a signal handler in the main thread between two bytecodes, possibly while that thread
holds a lock. A handler that put an item on the inbox queue deadlocked the channel process when
SIGTERM landed inside ``Queue.get`` (the queue's mutex held); the launcher then had to SIGKILL it.
Each check runs in a child interpreter with a timeout, so a regression fails instead of hanging.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

CHILD_TIMEOUT_S = 30


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=CHILD_TIMEOUT_S)


def test_a_signal_while_the_inbox_lock_is_held_stops_the_inbox_cleanly():
    p = _run("""
        import os, signal
        from testbed.procs import Inbox, ProcessExit
        inbox = Inbox(max_wall_s=60)
        inbox.install_signals()
        with inbox.q.mutex:  # what Queue.get holds while it runs
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10_000):  # the handler runs in here, the mutex held
                pass
            assert inbox.signalled == signal.SIGTERM
        try:
            inbox.get("anything")
        except ProcessExit as exc:
            print("exit", exc.code, exc.reason)
    """)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "exit 0 stopped by signal 15"


def test_stop_signal_wait_returns_on_a_signal_or_the_timeout():
    p = _run("""
        import os, signal, threading, time
        from testbed.common.signals import StopSignal
        stop = StopSignal().install()
        t = time.monotonic()
        print("timeout", stop.wait(0.3), round(time.monotonic() - t, 1))
        threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()
        t = time.monotonic()
        print("signal", stop.wait(20), stop.signum, time.monotonic() - t < 5)
    """)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split("\n")[:2] == ["timeout False 0.3", "signal True 2 True"]


def test_the_viewer_wait_returns_at_once_on_a_signal_caught_before_it():
    from testbed.common.signals import StopSignal
    from testbed.record.viewer import wait_for_interrupt

    stop = StopSignal()  # as the recorder's inbox holds it: a SIGTERM came during rec.close()
    stop.signum = 15
    wait_for_interrupt("the run is over", stop)  # returns; before, a fresh flag waited for a second signal
