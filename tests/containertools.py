"""The container runtime for the ``container`` tests: Debian's podman (runc), a Debian base image made
with debootstrap (no Docker Hub here), the project image, podman's Docker-compatible API on a unix
socket, and the real Compose v2 binary (PyPI ``compose-go``) talking to it. docs/deploy.md,
"Building without Docker Hub", is the same recipe for people.

Nothing here skips: a missing tool or a runtime that cannot start fails the test with the reason.
"""

from __future__ import annotations

import http.client
import importlib.util
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

BASE_IMAGE = "localhost/v2x-testbed-base:bookworm"
SUITE = "bookworm"
# runc, not crun (crun fails on these machines' cgroups); no default ulimits (podman's nofile default
# is refused here). A file of our own, so the host's /etc/containers/containers.conf is not needed.
CONTAINERS_CONF = """[containers]
default_ulimits = []

[engine]
runtime = "runc"
"""
TOOLS = ("podman", "runc", "debootstrap")


def require_tools() -> None:
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        pytest.fail(f"container tests need {', '.join(missing)} (Debian: apt-get install podman runc debootstrap "
                    "slirp4netns fuse-overlayfs uidmap; .ci/run installs them)")


def podman_env(folder: Path) -> dict:
    conf = folder / "containers.conf"
    conf.write_text(CONTAINERS_CONF, encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "DOCKER_"))}
    env["CONTAINERS_CONF"] = str(conf)
    return env


def run(argv: list[str], env: dict, *, timeout: float, cwd: Path | None = None, check: bool = True,
        what: str = "") -> subprocess.CompletedProcess:
    p = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)
    if check and p.returncode != 0:
        pytest.fail(f"{what or ' '.join(argv[:3])} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def image_exists(name: str, env: dict) -> bool:
    return run(["podman", "image", "exists", name], env, timeout=60, check=False).returncode == 0


def debian_mirror() -> str:
    """The Debian mirror apt already uses on this machine (deb822 or one-line sources)."""
    for path in (Path("/etc/apt/sources.list.d/debian.sources"), Path("/etc/apt/sources.list")):
        if path.is_file():
            for line in path.read_text(encoding="utf-8").splitlines():
                words = line.split()
                if words[:1] == ["URIs:"] and len(words) > 1:
                    return words[1]
                if words[:1] == ["deb"] and len(words) > 2:
                    return next(w for w in words[1:] if "://" in w)
    pytest.fail("no Debian mirror in /etc/apt/sources.list(.d): debootstrap needs one")


def ensure_base_image(env: dict, work: Path) -> tuple[str, float]:
    """``BASE_IMAGE`` (Debian 12 minbase + python3, python3-venv, python3-pip), made once with
    debootstrap; the seconds it took (0 when it was there). The machine's extra CA certificates
    (``/usr/local/share/ca-certificates``) go in with it, so pip inside a build trusts what the host
    trusts: that is the machine's set-up, not the project's."""
    if image_exists(BASE_IMAGE, env):
        return BASE_IMAGE, 0.0
    started = time.monotonic()
    rootfs = work / "rootfs"
    run(["debootstrap", "--variant=minbase", SUITE, str(rootfs), debian_mirror()], env, timeout=1200,
        what="debootstrap")
    extra = Path("/usr/local/share/ca-certificates")
    certs = sorted(extra.glob("*.crt")) if extra.is_dir() else []
    (rootfs / "usr/local/share/ca-certificates").mkdir(parents=True, exist_ok=True)
    for c in certs:
        shutil.copy(c, rootfs / "usr/local/share/ca-certificates" / c.name)
    script = ("export DEBIAN_FRONTEND=noninteractive; apt-get update -qq && apt-get install -y -qq "
              "--no-install-recommends python3 python3-venv python3-pip ca-certificates && update-ca-certificates "
              "&& apt-get clean && rm -rf /var/lib/apt/lists/*")
    run(["chroot", str(rootfs), "/bin/bash", "-c", script], env, timeout=1200, what="apt-get in the base rootfs")
    tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
    imp = subprocess.run(["podman", "import", "--change", "ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt", "-",
                          BASE_IMAGE], stdin=tar.stdout, capture_output=True, text=True, env=env, timeout=600)
    tar.stdout.close()
    tar.wait(timeout=60)
    if imp.returncode != 0:
        pytest.fail(f"podman import of the base image failed: {imp.stderr[-2000:]}")
    shutil.rmtree(rootfs, ignore_errors=True)
    return BASE_IMAGE, time.monotonic() - started


def build_image(root: Path, tag: str, base: str, env: dict) -> float:
    """``podman build --build-arg BASE=base -t tag root``; the seconds it took."""
    started = time.monotonic()
    run(["podman", "build", "--network", "host", "--build-arg", f"BASE={base}", "-t", tag, str(root)], env,
        timeout=1800, what="podman build")
    return time.monotonic() - started


def compose_bin() -> Path:
    """The real Compose v2 binary inside the compose-go package (its Python shim always exits 0)."""
    spec = importlib.util.find_spec("compose")
    assert spec is not None and spec.submodule_search_locations, \
        "the compose-go package (test extra) is not installed: pip install -e '.[test]'"
    binary = Path(list(spec.submodule_search_locations)[0]) / "docker-compose"
    assert binary.is_file() and os.access(binary, os.X_OK), f"no Compose v2 binary at {binary}"
    return binary


def _ping(sock: Path) -> bool:
    class Conn(http.client.HTTPConnection):
        def connect(self):
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            self.sock.settimeout(2)
            self.sock.connect(str(sock))

    try:
        c = Conn("localhost", timeout=2)
        c.request("GET", "/_ping")
        ok = c.getresponse().status == 200
        c.close()
        return ok
    except OSError:
        return False


class PodmanService:
    """``podman system service`` on a unix socket of our own (the Docker API compose talks to); ready
    once ``/_ping`` answers. A context manager: stopped (SIGTERM, then SIGKILL) on exit."""

    def __init__(self, folder: Path, env: dict) -> None:
        self.sock = folder / "podman.sock"
        self.log = (folder / "podman-service.log").open("w", encoding="utf-8")
        self.proc = subprocess.Popen(["podman", "system", "service", "--time=0", f"unix://{self.sock}"],
                                     stdout=self.log, stderr=subprocess.STDOUT, env=env)
        self.env = dict(env, DOCKER_HOST=f"unix://{self.sock}", DOCKER_BUILDKIT="0")
        deadline = time.monotonic() + 60
        while not (self.sock.exists() and _ping(self.sock)):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                pytest.fail(f"podman system service did not start: {Path(self.log.name).read_text()[-2000:]}")
            time.sleep(0.1)  # polling the socket: the API's answer is the readiness signal

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.log.close()

    def __enter__(self) -> PodmanService:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
