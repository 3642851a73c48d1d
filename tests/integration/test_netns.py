"""A real multi-host run on one machine: Linux network namespaces as hosts (docs/deploy.md).

Four namespaces ``v2xt-<random>-{router,hostA,hostB,ctl}`` stand for four machines on one private
/24 (10.231.<random>.0/24): a bridge in the router's namespace is the switch, and one veth pair per
other namespace is its cable. Nothing is created on the host's own interfaces; every link is made
inside the namespaces (``ip -n NS link add ... peer ... netns OTHER``).

* ``testbed router`` in the router namespace listens on its bridge address only;
* the vehicles are split across hostA and hostB, the channel and the coordinator run on ctl; every
  process is a Zenoh client of ``tcp/<router address>:7447``;
* a lockstep run of ``paper-platoon`` (30 s) equals the ``inprocess`` run exactly: trajectories.csv
  byte for byte, metrics.json apart from ``mode`` and ``timing``;
* the same over mutual TLS (``tls/<router address>:7447``) with the per-run certificates, passwords and
  ACL of ``testbed compose --tls``, after a client of another CA and one without a client certificate
  were refused.

Readiness is the router's ``router ready`` line and the coordinator's own wait for every liveliness
token; every wait is bounded. Teardown (also on failure) kills every process the test started,
deletes every namespace (which removes their links) and asserts that none is left.
Needs root and a working ``ip netns``; skipped with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from proctools import procs_with

from testbed.config.scenario import load_scenario

SCENARIO = "paper-platoon"
OVERRIDES = ["duration_s=30"]
PORT = 7447
READY_TIMEOUT_S = 30.0
RUN_TIMEOUT_S = 150.0
EXIT_TIMEOUT_S = 20.0
MAX_WALL_S = "140"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and p.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {p.stderr.strip()}")
    return p


def _skip_reason() -> str | None:
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "creating network namespaces and veth pairs needs root (CI runs as root)"
    if shutil.which("ip") is None:
        return "the `ip` tool (iproute2) is not installed"
    probe = f"v2xt-probe-{secrets.token_hex(3)}"
    p = _ip("netns", "add", probe, check=False)
    if p.returncode != 0:
        return f"`ip netns add` does not work here: {p.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


pytestmark = pytest.mark.skipif(bool(reason := _skip_reason()), reason=reason or "")


class Hosts:
    """Namespaces, links and processes of one test; ``close()`` removes all of them."""

    def __init__(self, tag: str, subnet: str, log_dir: Path) -> None:
        self.tag = tag  # "v2xt-<4 hex>": every namespace and link name contains its hex part
        self.token = tag.split("-", 1)[1]
        self.subnet = subnet  # e.g. "10.231.17"
        self.log_dir = log_dir
        self.namespaces: list[str] = []
        self.links: list[str] = []
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: list = []

    def ns(self, role: str) -> str:
        return f"{self.tag}-{role}"

    def build(self, roles: list[str]) -> dict[str, str]:
        """The router namespace (with the bridge) plus one namespace per role; their addresses."""
        hub = self.ns("router")
        for name in [hub, *(self.ns(r) for r in roles)]:
            _ip("netns", "add", name)
            self.namespaces.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        _ip("-n", hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", hub, "addr", "add", f"{self.subnet}.1/24", "dev", "br0")
        _ip("-n", hub, "link", "set", "br0", "up")
        addrs = {"router": f"{self.subnet}.1"}
        for i, role in enumerate(roles, start=2):
            near, far = f"v2x{self.token}s{i}", f"v2x{self.token}h{i}"  # switch side (router ns), host side
            _ip("-n", hub, "link", "add", near, "type", "veth", "peer", "name", far, "netns", self.ns(role))
            self.links += [f"{hub}:{near}", f"{self.ns(role)}:{far}"]
            _ip("-n", hub, "link", "set", near, "master", "br0")
            _ip("-n", hub, "link", "set", near, "up")
            _ip("-n", self.ns(role), "addr", "add", f"{self.subnet}.{i}/24", "dev", far)
            _ip("-n", self.ns(role), "link", "set", far, "up")
            addrs[role] = f"{self.subnet}.{i}"
        return addrs

    def start(self, name: str, role: str, argv: list[str], *, pipe_stdout: bool = False,
              env_extra: dict | None = None) -> subprocess.Popen:
        log = (self.log_dir / f"{name}.log").open("w", encoding="utf-8")
        self.logs.append(log)
        env = {k: v for k, v in os.environ.items() if not k.startswith("TESTBED_ZENOH_")}
        env.update(PYTHONUNBUFFERED="1", **(env_extra or {}))
        p = subprocess.Popen(["ip", "netns", "exec", self.ns(role), sys.executable, "-m", "testbed", *argv],
                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if pipe_stdout else log,
                             stderr=log, env=env, text=True, start_new_session=True)
        self.procs[name] = p
        return p

    def log_tail(self, name: str, n: int = 25) -> str:
        try:
            lines = (self.log_dir / f"{name}.log").read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(f"    {line}" for line in lines[-n:]) or "    (empty)"

    def all_logs(self) -> str:
        return "\n".join(f"--- {name} (rc {p.poll()}):\n{self.log_tail(name)}" for name, p in self.procs.items())

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        end = time.monotonic() + 10
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)
        for log in self.logs:
            log.close()
        for name in reversed(self.namespaces):  # deleting a namespace removes its veth ends
            _ip("netns", "del", name, check=False)

    def leftovers(self) -> list[str]:
        """Namespaces, host links or processes of this test that still exist."""
        left = [f"namespace {ns}" for ns in _ip("netns", "list", check=False).stdout.split()
                if ns.startswith(self.tag)]
        left += [f"host link {line.split(':')[1].strip()}" for line in _ip("-o", "link", check=False).stdout
                 .splitlines() if f"v2x{self.token}" in line]
        left += [f"process {pid}" for pid in procs_with(self.tag)]
        return left


@pytest.fixture
def hosts(tmp_path):
    tag = f"v2xt-{secrets.token_hex(2)}"
    logs = tmp_path / "logs"
    logs.mkdir()
    h = Hosts(tag, f"10.231.{secrets.randbelow(256)}", logs)
    try:
        yield h
    finally:
        h.close()
        left = h.leftovers()
        assert not left, f"left behind: {left}"


def read_lines(stream, sink: queue.Queue) -> None:
    for line in stream:
        sink.put(line)
    sink.put(None)


def wait_for_line(lines: queue.Queue, needle: str, timeout_s: float, proc: subprocess.Popen) -> str:
    end = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < end:
        try:
            line = lines.get(timeout=0.2)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        if line is None:
            break
        seen.append(line.rstrip())
        if needle in line:
            return line.strip()
    raise AssertionError(f"no {needle!r} line within {timeout_s:.0f} s (rc {proc.poll()}); stdout:\n"
                         + "\n".join(seen[-20:]))


# A client that tries to join the TLS router with the settings of a JSON file; exit 0: it joined.
_PROBE = """
import json, sys, zenoh
conf = zenoh.Config()
for key, value in json.load(open(sys.argv[1])).items():
    conf.insert_json5(key, json.dumps(value))
try:
    zenoh.open(conf).close()
except zenoh.ZError as exc:
    print("refused:", str(exc)[:200]); sys.exit(3)
print("joined")
"""


def _probe(hosts: Hosts, tmp_path: Path, name: str, router_ep: str, user: str, password: str, tls: dict) -> tuple[int, str]:
    """Open a client session from the ctl namespace with ``tls`` settings; (exit code, output)."""
    conf = {"mode": "client", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
            "connect/endpoints": [router_ep], "listen/endpoints": [], "connect/timeout_ms": 3000,
            "transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password,
            **{f"transport/link/tls/{k}": v for k, v in tls.items()}}
    path = tmp_path / f"probe-{name}.json"
    path.write_text(json.dumps(conf), encoding="utf-8")
    p = subprocess.run(["ip", "netns", "exec", hosts.ns("ctl"), sys.executable, "-c", _PROBE, str(path)],
                       capture_output=True, text=True, timeout=60)
    return p.returncode, p.stdout + p.stderr[-500:]


def _run_across(tmp_path: Path, hosts: Hosts, *, tls: bool) -> None:
    """paper-platoon (30 s) in lockstep across the namespaces equals the inprocess run; with ``tls``
    over mutual TLS with the per-run secrets of ``testbed compose --tls`` (and a client without the
    run CA's certificate, or without a client certificate, is refused first)."""
    run_id = f"netns-{hosts.tag}"
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    vids = [v.id for v in load_scenario(SCENARIO, OVERRIDES).vehicles]
    split = {"hostA": vids[: (len(vids) + 1) // 2], "hostB": vids[(len(vids) + 1) // 2:]}

    ref = tmp_path / "inprocess"
    p = subprocess.run([sys.executable, "-m", "testbed", "run", SCENARIO, "--mode", "inprocess", "--rerun",
                        "none", *sets, "--out", str(ref)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr

    out = tmp_path / "lockstep"
    # teardown (every process, namespace and link) is the ``hosts`` fixture's, also on failure
    addrs = hosts.build(["hostA", "hostB", "ctl"])
    router_ep = f"{'tls' if tls else 'tcp'}/{addrs['router']}:{PORT}"
    router_args = ["router", "--listen", router_ep]
    secrets_dir = tmp_path / "secrets"
    if tls:  # the per-run secrets, made as docs/deploy.md says; the router's SAN is its address
        g = subprocess.run([sys.executable, "-m", "testbed", "compose", SCENARIO, *sets, "--run-id", run_id,
                            "--tls", addrs["router"], "--secrets-dir", str(secrets_dir),
                            "-o", str(tmp_path / "project.yml")], capture_output=True, text=True, timeout=60)
        assert g.returncode == 0, g.stderr
        router_args += ["--auth-file", str(secrets_dir / "zenoh-users.txt"), "--acl",
                        str(secrets_dir / "zenoh-acl.json5"), "--tls", str(secrets_dir / "zenoh-tls-router.json")]
    router = hosts.start("router", "router", router_args, pipe_stdout=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=read_lines, args=(router.stdout, lines), daemon=True).start()
    ready = wait_for_line(lines, "router ready", READY_TIMEOUT_S, router)
    assert addrs["router"] in ready

    def own(user: str) -> dict:
        return {"TESTBED_ZENOH_CREDENTIALS": str(secrets_dir / f"zenoh-{user}.json")} if tls else {}

    if tls:
        from testbed.bus.tls import client_settings, run_tls

        cred = json.loads((secrets_dir / "zenoh-cav1.json").read_text(encoding="utf-8"))
        assert cred["tls"]["enable_mtls"] is True
        good = cred["tls"]
        rc, text = _probe(hosts, tmp_path, "valid", router_ep, "cav1", cred["password"], good)
        assert rc == 0, f"the probe with cav1's own file was refused:\n{text}"
        other = run_tls("another-run", [addrs["router"]], ["cav1"])  # a CA that is not this run's
        for name, settings in (("other-ca", client_settings(other.ca_pem, other.clients["cav1"])),
                               ("no-client-cert", {k: v for k, v in good.items()
                                                   if not k.startswith("connect_") and k != "enable_mtls"})):
            rc, text = _probe(hosts, tmp_path, name, router_ep, "cav1", cred["password"], settings)
            assert rc == 3 and "refused" in text, f"{name}: a client without the run CA's certificate joined:\n{text}"

    common = ["--scenario", SCENARIO, *sets, "--run-dir", str(out), "--run-id", run_id,
              "--connect", router_ep, "--max-wall-s", MAX_WALL_S]
    coordinator = hosts.start("coordinator", "ctl", ["coordinator", *common, "--mode", "lockstep"],
                              env_extra=own("coordinator"))
    hosts.start("channel", "ctl", ["channel", *common], env_extra=own("channel"))
    for host, ids in split.items():
        for vid in ids:
            hosts.start(vid, host, ["vehicle", *common, "--id", vid], env_extra=own(vid))
    try:
        rc = coordinator.wait(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the coordinator did not finish within {RUN_TIMEOUT_S:.0f} s:\n{hosts.all_logs()}")
    assert rc == 0, f"coordinator exited {rc}:\n{hosts.all_logs()}"
    for name, proc in hosts.procs.items():
        if name == "router":
            continue
        try:
            assert proc.wait(timeout=EXIT_TIMEOUT_S) == 0, f"{name} failed:\n{hosts.all_logs()}"
        except subprocess.TimeoutExpired:
            pytest.fail(f"{name} did not exit after the run was stopped:\n{hosts.all_logs()}")

    assert (ref / "trajectories.csv").read_bytes() == (out / "trajectories.csv").read_bytes()
    m_ref = json.loads((ref / "metrics.json").read_text(encoding="utf-8"))
    m_out = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert (m_ref.pop("mode"), m_out.pop("mode")) == ("inprocess", "lockstep")
    m_ref.pop("timing"), m_out.pop("timing")
    m_out.pop("processes", None), m_out.pop("faults", None)  # a launcher's account of its processes
    assert m_ref == m_out


def test_lockstep_across_namespaces_equals_inprocess(tmp_path, hosts):
    _run_across(tmp_path, hosts, tls=False)


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_lockstep_across_namespaces_over_mutual_tls_equals_inprocess(tmp_path, hosts):
    """The multi-host run of docs/deploy.md ("TLS between hosts"): per-run certificates, passwords and
    ACL from ``testbed compose --tls``, every process a client of ``tls/<router address>:7447``."""
    _run_across(tmp_path, hosts, tls=True)
