"""The ``testbed`` command's entry point (``[project.scripts]`` and ``python -m testbed``).

A process of a run (a compose service, or one started by the launcher) catches SIGINT/SIGTERM before
anything heavy is imported (``testbed.common.signals.install_early``), so a stop that comes while it
is still starting is a clean exit 0, as later; once its main has returned, its exit code is kept
(a SIGTERM during the interpreter's shutdown is ignored). Everything else is ``testbed.cli``.
"""

from __future__ import annotations

import sys

# the roles whose main installs a StopSignal on every path (it takes over an early signal)
PROCESS_ROLES = frozenset({"vehicle", "channel", "coordinator", "recorder", "router", "viewer"})


def main() -> int:
    role = len(sys.argv) > 1 and sys.argv[1] in PROCESS_ROLES
    if role:
        from testbed.common.signals import install_early

        install_early()
    from testbed.cli import main as cli_main

    code = cli_main()
    if role:  # its exit code is decided: a SIGTERM in the interpreter's shutdown must not turn it into -15
        import signal

        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return code
