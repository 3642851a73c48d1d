"""``python -m testbed ARGV`` with its stderr on a pseudo-terminal (what a person at a terminal sees),
its stdout captured on a pipe (shared by tests/conftest.py and tests/e2e/test_progress.py)."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
import threading


def on_a_terminal(argv: list[str], cwd, *, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``python -m testbed ARGV`` with stderr on a 120-column pseudo-terminal: the result's
    ``stderr`` is what the terminal showed, its ``stdout`` what went to the pipe."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    p = subprocess.Popen([sys.executable, "-m", "testbed", *argv], stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=slave, cwd=cwd)
    os.close(slave)
    out: list[bytes] = []
    reader = threading.Thread(target=lambda: out.append(p.stdout.read()), daemon=True)
    reader.start()
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed its end
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    code = p.wait(timeout=timeout)
    reader.join(timeout=timeout)
    p.stdout.close()
    return subprocess.CompletedProcess(p.args, code, b"".join(out).decode("utf-8", "replace"),
                                       b"".join(chunks).decode("utf-8", "replace"))
