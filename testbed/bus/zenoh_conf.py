"""Zenoh configurations of a run: explicit endpoints, no multicast or gossip scouting (docs/deploy.md).

Defaults are loopback only: ``testbed run`` hosts the run's router on ``tcp/127.0.0.1:<free port>``
and every process of the run is a client of that one endpoint. Across hosts (docs/deploy.md) the
endpoints are given explicitly (``--connect`` / ``--listen``); nothing ever listens anywhere it was
not told to, and nothing joins multicast.

Authentication is Zenoh's own ``usrpwd``: a client passes ``user``/``password``; a router checks
them against a dictionary file of ``user:password`` lines (``auth_file``). Across hosts the link
is TLS (``tls/HOST:PORT`` endpoints and ``tls`` settings: testbed/bus/tls.py), mutual: the router
checks each client's certificate against the run CA, each client the router's name and certificate.

Zenoh's shared-memory transport is off. Zenoh 1.10 turns it on by default with a "transport
optimisation" that moves every message above 3 KiB into a 16 MiB pool in /dev/shm, one pool per
sending process, mapped whole by every receiver: a real-time vehicle at N = 20 (its bundles pass
3 KiB, and so does its final state) held 82 MiB RSS instead of 46, the coordinator one pool per
vehicle, and 100 vehicles could ask /dev/shm (RAM; 64 MiB in a default container) for 1.6 GB
(docs/performance.md, "scale"). ``shared_memory=True`` turns it back on for a study of it.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Sequence

import zenoh

LOOPBACK = "127.0.0.1"
DEFAULT_PORT = 7447
PROTOCOLS = ("tcp/", "udp/", "quic/", "tls/", "unixsock-stream/")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def endpoint(port: int, host: str = LOOPBACK) -> str:
    return f"tcp/{host}:{port}"


def check_endpoint(ep: str) -> str:
    """``ep`` if it looks like a Zenoh locator (``tcp/HOST:PORT``, ...), else ValueError naming it."""
    if not isinstance(ep, str) or not ep.startswith(PROTOCOLS) or ":" not in ep.split("/", 1)[1]:
        raise ValueError(f"endpoint {ep!r}: expected PROTOCOL/HOST:PORT, e.g. tcp/{LOOPBACK}:{DEFAULT_PORT}")
    return ep


def session_config(mode: str, *, connect: Sequence[str] = (), listen: Sequence[str] = (),
                   user: str | None = None, password: str | None = None,
                   auth_file: str | None = None, connect_timeout_ms: int | None = None,
                   tls: dict | None = None, shared_memory: bool = False) -> zenoh.Config:
    """A session that listens exactly on ``listen`` and connects exactly to ``connect``; ``tls``: its
    ``transport/link/tls`` settings (testbed/bus/tls.py), for ``tls/`` endpoints; ``shared_memory``:
    Zenoh's shared-memory transport (off: see the module's docstring)."""
    if mode not in ("router", "client", "peer"):
        raise ValueError(f"mode {mode!r}: allowed router, client, peer")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    if (user is None) != (password is None):
        raise ValueError("authentication needs both a user and a password")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if auth_file is not None:
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(auth_file)))
    for key, value in (tls or {}).items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return conf


def router_config(listen: str, **kw) -> zenoh.Config:
    """The run's hub: a router listening on ``listen``, connecting nowhere."""
    return session_config("router", listen=[listen], **kw)


def client_config(connect: str | Sequence[str], **kw) -> zenoh.Config:
    """A process of the run: a client of the hub(s), listening nowhere unless told to."""
    eps = [connect] if isinstance(connect, str) else list(connect)
    return session_config("client", connect=eps, **kw)
