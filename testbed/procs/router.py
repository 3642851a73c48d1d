"""``testbed router``: a standalone Zenoh router for runs whose processes are not started by ``testbed run``.

It listens exactly on the ``--listen`` endpoints (default ``tcp/127.0.0.1:7447``; give the host's
own address, or ``tcp/0.0.0.0:7447`` inside a container, to serve other hosts), with multicast and
gossip scouting off, optional ``usrpwd`` authentication (``--auth-file``: ``user:password`` lines)
and an optional Zenoh access-control file (``--acl FILE``: a JSON5 ``access_control`` object,
docs/deploy.md). It prints ``router ready on EP ...`` once listening and runs until SIGINT/SIGTERM
(exit 0) or ``--max-wall-s``; with ``--run-id RUN`` also until that run is over (``RunWatch``: every
process of the run that came has left), so that a ``docker compose up``
whose services all end returns by itself.
"""

from __future__ import annotations

import json
import sys
import time

import zenoh

from testbed.bus import keys
from testbed.bus.zenoh_conf import session_config
from testbed.common.signals import POLL_S, StopSignal
from testbed.procs import log

NAME = "router"


class RunWatch:
    """The liveliness tokens of one run (``alive/<process>``), as seen by the router's own session.

    ``over`` once a process of the run has been seen and none is left: no process leaves a healthy run
    before its end (the coordinator waits for every one before the first step, and the recorder
    leaves last, after draining, so nothing in flight is lost); a run whose processes fail before it
    starts is over too once the last of them has gone.
    """

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self.alive: set[str] = set()
        self.seen = False
        self._sub = session.liveliness().declare_subscriber(keys.alive(run_id), self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        who = keys.last(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(who)
            self.seen = True
        else:
            self.alive.discard(who)

    @property
    def over(self) -> bool:
        return self.seen and not self.alive

    def close(self) -> None:
        self._sub.undeclare()


def main(*, listen: list[str], connect: list[str] = (), auth_file: str | None = None, acl_file: str | None = None,
         max_wall_s: float | None = None, run_id: str | None = None) -> int:
    stop = StopSignal().install()
    try:
        if run_id is not None:
            keys.alive(run_id)  # a run id that is no key chunk: ValueError, a bad configuration
        conf = session_config("router", listen=listen, connect=connect, auth_file=auth_file)
        if acl_file is not None:
            with open(acl_file, encoding="utf-8") as fh:
                conf.insert_json5("access_control", fh.read())
    except (ValueError, OSError, zenoh.ZError) as exc:
        log(NAME, f"bad configuration: {exc}")
        return 2
    why = "wall-clock limit reached"
    try:
        with zenoh.open(conf) as session:
            watch = RunWatch(session, run_id) if run_id is not None else None
            print(f"router ready on {' '.join(listen)}", flush=True)
            end = None if max_wall_s is None else time.monotonic() + max_wall_s
            while end is None or time.monotonic() < end:
                if stop.wait(POLL_S if end is None else min(POLL_S, max(0.0, end - time.monotonic()))):
                    why = "stopped"
                    break
                if watch is not None and watch.over:
                    why = f"run {run_id} is over: every process of it has left"
                    break
            if watch is not None:
                watch.close()
    except zenoh.ZError as exc:
        log(NAME, f"zenoh: {exc}")
        return 1
    log(NAME, why)
    return 0


if __name__ == "__main__":
    sys.exit(main(listen=json.loads(sys.argv[1]) if len(sys.argv) > 1 else ["tcp/127.0.0.1:7447"]))
