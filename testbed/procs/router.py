"""``testbed router``: a standalone Zenoh router for runs whose processes are not started by ``testbed run``.

It listens exactly on the ``--listen`` endpoints (default ``tcp/127.0.0.1:7447``; give the host's
own address, or ``tcp/0.0.0.0:7447`` inside a container, to serve other hosts), with multicast and
gossip scouting off, optional ``usrpwd`` authentication (``--auth-file``: ``user:password`` lines)
and an optional Zenoh access-control file (``--acl FILE``: a JSON5 ``access_control`` object,
docs/deploy.md); ``--tls FILE`` (``zenoh-tls-router.json`` from ``testbed compose --tls``) gives
it its certificate for ``tls/`` endpoints, and mutual TLS: a client without a certificate of the
run CA is refused at the handshake. It prints ``router ready on EP ...`` once listening and runs until SIGINT/SIGTERM
(exit 0) or ``--max-wall-s``; with ``--run-id RUN`` also until that run is over (``RunWatch``: every
process of the run that came has left), so that a ``docker compose up``
whose services all end returns by itself.

With ``log_denials`` (``python -m testbed router --log-denials``, what ``testbed run``
starts) the router also logs, through Zenoh's own log on stdout, one ``Msg intercepted!`` line per
message its access-control list dropped and one line per session refused by ``usrpwd``;
``count_denials`` reads them back (docs/security.md, "What is counted"). Zenoh 1.10 names the user
and key of a denial only at the trace level of its ``access_control`` module, which also logs two
lines for every *permitted* message, so the default counts only.
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from testbed.bus import keys
from testbed.bus.denials import DENIALS_LOG, count_denials  # noqa: F401  (count_denials: re-exported)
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


def read_tls_file(path: str) -> dict:
    """The router's ``transport/link/tls`` settings from ``--tls FILE`` (``zenoh-tls-router.json``)."""
    import json

    from testbed.bus.tls import check_settings

    try:
        with open(path, encoding="utf-8") as fh:
            obj = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ValueError(f"--tls {path}: not readable as JSON ({type(exc).__name__})") from None
    return check_settings(obj, f"--tls {path}")


def main(*, listen: list[str], connect: list[str] = (), auth_file: str | None = None, acl_file: str | None = None,
         max_wall_s: float | None = None, run_id: str | None = None, log_denials: bool = False,
         tls_file: str | None = None) -> int:
    stop = StopSignal().install()
    if log_denials:
        zenoh.init_log_from_env_or(DENIALS_LOG)
    try:
        if run_id is not None:
            keys.alive(run_id)  # a run id that is no key chunk: ValueError, a bad configuration
        tls = None if tls_file is None else read_tls_file(tls_file)
        if tls is None and any(ep.startswith("tls/") for ep in [*listen, *connect]):
            raise ValueError("a tls/ endpoint needs --tls FILE (the router's certificate: `testbed compose --tls`)")
        conf = session_config("router", listen=listen, connect=connect, auth_file=auth_file, tls=tls)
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


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m testbed.procs.router",
                                description="The run's Zenoh router (what `testbed run` starts; `testbed router` is the "
                                            "same for compose and multi-host runs).")
    p.add_argument("--listen", action="append", required=True, metavar="EP")
    p.add_argument("--connect", action="append", default=[], metavar="EP")
    p.add_argument("--auth-file")
    p.add_argument("--acl", dest="acl_file")
    p.add_argument("--max-wall-s", type=float)
    p.add_argument("--run-id")
    p.add_argument("--tls", dest="tls_file", metavar="FILE")
    p.add_argument("--log-denials", action="store_true",
                   help="log every message the ACL drops and every refused session (count_denials reads them)")
    return p


if __name__ == "__main__":
    sys.exit(main(**vars(_parser().parse_args())))
