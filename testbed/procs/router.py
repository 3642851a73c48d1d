"""``testbed router``: a standalone Zenoh router for runs whose processes are not started by ``testbed run``.

It listens exactly on the ``--listen`` endpoints (default ``tcp/127.0.0.1:7447``; give the host's
own address, or ``tcp/0.0.0.0:7447`` inside a container, to serve other hosts), with multicast and
gossip scouting off, optional ``usrpwd`` authentication (``--auth-file``: ``user:password`` lines)
and an optional Zenoh access-control file (``--acl FILE``: a JSON5 ``access_control`` object,
docs/deploy.md). It prints ``router ready on EP ...`` once listening and runs until SIGINT/SIGTERM
(exit 0) or ``--max-wall-s``.
"""

from __future__ import annotations

import json
import sys

import zenoh

from testbed.procs import StopSignal, log
from testbed.zenoh_conf import session_config

NAME = "router"


def main(*, listen: list[str], connect: list[str] = (), auth_file: str | None = None, acl_file: str | None = None,
         max_wall_s: float | None = None) -> int:
    stop = StopSignal().install()
    try:
        conf = session_config("router", listen=listen, connect=connect, auth_file=auth_file)
        if acl_file is not None:
            with open(acl_file, encoding="utf-8") as fh:
                conf.insert_json5("access_control", fh.read())
    except (ValueError, OSError, zenoh.ZError) as exc:
        log(NAME, f"bad configuration: {exc}")
        return 2
    try:
        with zenoh.open(conf):
            print(f"router ready on {' '.join(listen)}", flush=True)
            stop.wait(max_wall_s)
    except zenoh.ZError as exc:
        log(NAME, f"zenoh: {exc}")
        return 1
    log(NAME, "stopped" if stop.signum is not None else "wall-clock limit reached")
    return 0


if __name__ == "__main__":
    sys.exit(main(listen=json.loads(sys.argv[1]) if len(sys.argv) > 1 else ["tcp/127.0.0.1:7447"]))
