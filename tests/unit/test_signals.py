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


def test_a_signal_before_the_process_installs_its_handler_is_kept_and_ends_it_cleanly():
    """``testbed._entry`` catches a stop during a process's seconds of imports; the process's own
    StopSignal takes it over and the process leaves with 0 before connecting (it was exit 143)."""
    p = _run("""
        import os, signal
        from testbed.common.signals import install_early, received, StopSignal
        install_early()
        os.kill(os.getpid(), signal.SIGTERM)  # while "importing"
        print("received", received())
        from testbed.procs import Inbox, ProcessExit, ProcOptions, run_main
        inbox = Inbox(max_wall_s=60)
        inbox.install_signals()
        print("inbox", inbox.signalled)
        later = StopSignal().install()  # only the first install takes the early signal over
        print("later", later.signum)
        opts = ProcOptions(run_dir="/nonexistent", run_id="r", connect=("tcp/127.0.0.1:1",))
        print("code", run_main("cav1", lambda: opts.open_session() and 1))
    """)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split("\n")[:4] == ["received 15", "inbox 15", "later None", "code 0"], p.stdout
    assert "[cav1] stopped by signal 15 before connecting" in p.stdout + p.stderr


def test_the_entry_point_installs_the_early_handler_for_process_roles_only():
    p = _run("""
        import signal, sys
        import testbed._entry as entry
        import testbed.cli
        testbed.cli.main = lambda: 0  # the role's work is not the point here
        for argv in (["testbed", "vehicle"], ["testbed", "run"]):
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            sys.argv = argv
            entry.main()
            print(argv[1], signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL)
    """)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["vehicle", "True", "run", "False"]
