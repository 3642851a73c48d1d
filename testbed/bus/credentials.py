"""The per-run secrets of a multi-process run: one Zenoh user and password per process.

``testbed run --mode lockstep|realtime`` writes them into ``RUN_DIR/secrets/`` (mode 0700) before
starting anything (docs/security.md):

* ``zenoh-users.txt``: the router's ``usrpwd`` dictionary, one ``user:password`` line per process;
* ``zenoh-acl.json5``: the router's access-control list (testbed/bus/access.py);
* ``zenoh-<user>.json``: one process's own credentials, ``{"v": 1, "user": ..., "password": ...}``
  and, for a TLS run, ``"tls"``: its client certificate, key and the run CA (testbed/bus/tls.py);
* ``zenoh-tls-router.json``, ``zenoh-tls-ca.pem`` (TLS runs): the router's certificate and key, the CA's.

``testbed compose`` writes the same files into the compose project's ``secrets/`` (``write_secrets``).

Every file is mode 0600 and created exclusively (an existing one is an error, never overwritten).
A process gets the path of its own file in ``TESTBED_ZENOH_CREDENTIALS`` (``ENV_VAR``): the password
is never on a command line (``/proc/PID/cmdline`` is readable by every user), in a log, in
``scenario.yaml`` or in ``metrics.json``. The folder is the place for later per-run secrets too
(a run CA, the vehicles' signing keys: issue #17 item 2), each in a file of its own.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

SECRETS_DIR = "secrets"
USERS_FILE = "zenoh-users.txt"
ACL_FILE = "zenoh-acl.json5"
ENV_VAR = "TESTBED_ZENOH_CREDENTIALS"
PASSWORD_BYTES = 24  # 192 bits from secrets.token_urlsafe


@dataclass(frozen=True)
class RunSecrets:
    """Where one run's secrets are; ``credentials(user)`` is the file a process is given."""

    folder: Path

    @property
    def users_file(self) -> Path:
        return self.folder / USERS_FILE

    @property
    def acl_file(self) -> Path:
        return self.folder / ACL_FILE

    def credentials(self, user: str) -> Path:
        return self.folder / f"zenoh-{user}.json"


TLS_ROUTER_FILE = "zenoh-tls-router.json"  # the router's transport/link/tls (testbed/bus/tls.py)
TLS_CA_FILE = "zenoh-tls-ca.pem"  # the run CA's certificate (public: for tools that check the router)


def _write_private(path: Path, text: str, mode: int = 0o600) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.chmod(path, mode)  # whatever the umask


write_private = _write_private  # for the other per-run secrets (testbed/bus/pki.py)


def write_secrets(folder: Path, run_id: str, vehicle_ids: list[str], *, extra_users: tuple[str, ...] = (),
                  tls_hosts: tuple[str, ...] = (), file_mode: int = 0o600, header: str = "",
                  shards: dict[str, tuple[str, ...]] | None = None) -> RunSecrets:
    """Fresh passwords for every process of the run (and ``extra_users``), the router's dictionary
    and ACL, into ``folder`` (made 0700; files ``file_mode``, created exclusively: an existing file is
    an error). With ``tls_hosts`` (the router's addresses or names): a run CA, the router's
    certificate for them (``zenoh-tls-router.json``) and a client certificate per process, inline in
    that process's credentials file under ``tls`` (testbed/bus/tls.py). ``shards``: a sharded
    channel's processes (users among ``extra_users``) and each one's receivers, for the ACL
    (testbed/bus/access.py)."""
    from testbed.bus.access import acl, users

    names = [*users(vehicle_ids), *extra_users]
    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    rs = RunSecrets(folder)
    passwords = {u: secrets.token_urlsafe(PASSWORD_BYTES) for u in names}
    tls = None
    if tls_hosts:
        from testbed.bus.tls import client_settings, router_settings, run_tls

        tls = run_tls(run_id, list(tls_hosts), names)
    _write_private(rs.users_file, "".join(f"{u}:{pw}\n" for u, pw in passwords.items()), file_mode)
    _write_private(rs.acl_file, header + json.dumps(acl(run_id, vehicle_ids, extra_users=extra_users,
                                                        shards=shards), indent=2) + "\n", file_mode)
    for u, pw in passwords.items():
        obj = {"v": 1, "user": u, "password": pw}
        if tls is not None:
            obj["tls"] = client_settings(tls.ca_pem, tls.clients[u])
        _write_private(rs.credentials(u), json.dumps(obj) + "\n", file_mode)
    if tls is not None:
        _write_private(folder / TLS_ROUTER_FILE, json.dumps(router_settings(tls)) + "\n", file_mode)
        _write_private(folder / TLS_CA_FILE, tls.ca_pem.decode("ascii"), file_mode)
    return rs


def write_run_secrets(run_dir: Path, run_id: str, vehicle_ids: list[str], *,
                      extra_users: tuple[str, ...] = (),
                      shards: dict[str, tuple[str, ...]] | None = None) -> RunSecrets:
    """Fresh passwords for every process of the run (and ``extra_users``, e.g. the launcher, and a
    sharded channel's processes: ``shards``, each one's receivers), the router's dictionary and
    ACL, in ``run_dir/secrets`` (0700; files 0600)."""
    return write_secrets(Path(run_dir) / SECRETS_DIR, run_id, vehicle_ids, extra_users=(*extra_users, *(shards or {})),
                         shards=shards or None)


def read_credentials(path: str | os.PathLike) -> tuple[str, str]:
    """``(user, password)`` from a credentials file; ValueError naming the file (never the password)."""
    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
        user, password = obj["user"], obj["password"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"credentials file {path}: not readable as {{\"user\", \"password\"}} "
                         f"({type(exc).__name__})") from None
    if not (isinstance(user, str) and isinstance(password, str) and user and password):
        raise ValueError(f"credentials file {path}: user and password must be non-empty strings")
    return user, password


def read_tls(path: str | os.PathLike) -> dict | None:
    """The ``tls`` settings of a credentials file (a client's ``transport/link/tls``), or None."""
    from testbed.bus.tls import check_settings

    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"credentials file {path}: not readable ({type(exc).__name__})") from None
    tls = obj.get("tls") if isinstance(obj, dict) else None
    return None if tls is None else check_settings(tls, f"credentials file {path}")


def tls_from_environment(environ=os.environ) -> dict | None:
    """The ``tls`` settings of the file ``$TESTBED_ZENOH_CREDENTIALS`` names, or None."""
    path = environ.get(ENV_VAR)
    return None if not path else read_tls(path)


def from_environment(environ=os.environ) -> tuple[str, str] | None:
    """The credentials named by ``$TESTBED_ZENOH_CREDENTIALS``, or None when it is unset."""
    path = environ.get(ENV_VAR)
    return None if not path else read_credentials(path)
