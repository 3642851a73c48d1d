"""The image and ``docker compose up``, run for real (``pytest -m container``; .ci/run runs them).

The image is built from ./Dockerfile on a Debian base made with debootstrap (``ARG BASE``: no Docker
Hub here) with Debian's podman, and a generated compose file of a shortened paper-platoon is brought
up by the real Compose v2 binary against podman's Docker-compatible API: every service starts, the
run ends, ``up`` returns by itself with 0 and every service exited 0, and the recording in the
``runs`` volume is complete, readable by the standard MCAP reader and equal to an in-process run.
Then ``--profile viewer up viewer`` serves it and leaves it byte for byte as it was, and a second
``up`` on the finished run fails (non-zero) without touching it.

Podman 4.3 runs healthchecks from systemd timers, which these machines lack: the test runs the
router's healthcheck itself (``podman healthcheck run``) until it passes, as docs/deploy.md says.
"""

from __future__ import annotations

import hashlib
import json
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from containertools import (PodmanService, build_image, compose_bin, ensure_base_image, podman_env,
                            require_tools, run)
from mcap.reader import make_reader

from testbed import version
from testbed.common.metrics import compute_metrics
from testbed.config.scenario import load_scenario
from testbed.engines.inprocess import run_inprocess

pytestmark = pytest.mark.container

ROOT = Path(__file__).resolve().parents[2]
IMAGE = f"v2x-testbed:{version()}"  # what `testbed compose` names by default
PROJECT = "v2xct"
RUN_ID = "ct-paper-platoon"
SHORT = ["duration_s=30"]
IDS = ("lead", "cav1", "cav2", "cav3", "cav4")
UP_TIMEOUT_S = 300


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


class Compose:
    def __init__(self, folder: Path, env: dict) -> None:
        self.folder, self.env = folder, env

    def __call__(self, *args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
        return run([str(compose_bin()), "-p", PROJECT, *args], self.env, cwd=self.folder, timeout=timeout,
                   check=check, what=f"docker compose {' '.join(args)}")

    def up(self, *args: str) -> tuple[subprocess.CompletedProcess, float]:
        """``docker compose up ARGS`` attached, the router's healthcheck run beside it; (result, seconds)."""
        done = threading.Event()

        def health() -> None:
            while not done.is_set():
                p = run(["podman", "healthcheck", "run", f"{PROJECT}-router-1"], self.env, timeout=30, check=False)
                if p.returncode == 0:
                    return
                done.wait(0.5)

        t = threading.Thread(target=health, daemon=True)
        t.start()
        started = time.monotonic()
        try:
            p = self("up", *args, timeout=UP_TIMEOUT_S, check=False)
        finally:
            done.set()
            t.join(timeout=40)
        return p, time.monotonic() - started

    def exit_codes(self, *profile: str) -> dict[str, int]:
        p = self(*profile, "ps", "-a", "--format", "json")
        rows = [json.loads(line) for line in p.stdout.splitlines() if line.strip()]
        if len(rows) == 1 and isinstance(rows[0], list):
            rows = rows[0]
        return {r["Service"]: r["ExitCode"] for r in rows}

    def volume(self) -> Path:
        p = run(["podman", "volume", "inspect", f"{PROJECT}_runs", "--format", "{{.Mountpoint}}"], self.env,
                timeout=60)
        return Path(p.stdout.strip())


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """The image built, podman's API up, the compose file generated; the first ``up`` done."""
    require_tools()
    work = tmp_path_factory.mktemp("container")
    env = podman_env(work)
    info = run(["podman", "info", "--format", "{{.Host.OCIRuntime.Name}}"], env, timeout=120, check=False)
    if info.returncode != 0:
        pytest.fail(f"podman cannot start here: {info.stderr[-2000:]}")
    assert info.stdout.strip() == "runc", info.stdout
    base, base_s = ensure_base_image(env, work)
    build_s = build_image(ROOT, IMAGE, base, env)
    folder = work / "project"
    folder.mkdir()
    port = _free_port()
    gen = subprocess.run([sys.executable, "-m", "testbed", "compose", "paper-platoon", *(a for o in SHORT for a in ("--set", o)),
                          "--run-id", RUN_ID, "--router-port", str(port), "-o", str(folder / "docker-compose.yml")],
                         capture_output=True, text=True, timeout=60)
    assert gen.returncode == 0, gen.stderr
    with PodmanService(work, env) as service:
        compose = Compose(folder, service.env)
        compose("down", "-t", "10", "-v", check=False)  # a project left by an interrupted earlier run
        try:
            up, up_s = compose.up("--abort-on-container-failure")
            yield {"compose": compose, "up": up, "up_s": up_s, "base_s": base_s, "build_s": build_s,
                   "codes": compose.exit_codes(), "run_dir": compose.volume() / RUN_ID}
        finally:
            compose("--profile", "viewer", "down", "-t", "10", "-v", check=False, timeout=180)
    print(f"\ncontainer timings: base image {base_s:.0f} s, image build {build_s:.0f} s, compose up {up_s:.1f} s")


def test_compose_up_runs_the_platoon_and_returns_by_itself(project):
    up = project["up"]
    assert up.returncode == 0, up.stdout[-4000:] + up.stderr[-2000:]
    codes = project["codes"]
    assert set(codes) == {"router", "coordinator", "channel", "recorder", *(f"vehicle-{v}" for v in IDS)}, codes
    assert all(c == 0 for c in codes.values()), codes
    assert "is over: every process of it has left" in up.stdout + up.stderr  # the router left by itself


def test_the_recording_in_the_volume_is_complete_and_equals_inprocess(project):
    run_dir = project["run_dir"]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["mode"] == "lockstep" and metrics["duration_s"] == 30.0
    with (run_dir / "run.mcap").open("rb") as fh:  # the standard reader: the file has its summary
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    for v in IDS:
        assert counts[f"/truth/{v}"] == 301, (v, counts.get(f"/truth/{v}"))
        assert f"/tx/{v}" in topics
    assert {f"/state/{v}" for v in IDS[1:]} <= topics
    assert "/run/summary" in topics
    reference = compute_metrics(run_inprocess(load_scenario("paper-platoon", SHORT)))
    assert {k: v for k, v in metrics.items() if k not in ("timing", "mode")} == \
        {k: v for k, v in reference.items() if k not in ("timing", "mode")}


def test_the_viewer_profile_afterwards_leaves_the_recording_byte_identical(project):
    compose, run_dir = project["compose"], project["run_dir"]
    before = _hashes(run_dir)
    started = run(["podman", "inspect", "--format", "{{.State.StartedAt}}", f"{PROJECT}-recorder-1"],
                  compose.env, timeout=60).stdout
    compose("--profile", "viewer", "up", "-d", "viewer", timeout=180)
    deadline, status = time.monotonic() + 90, None
    while time.monotonic() < deadline and status != 200:
        try:
            with urllib.request.urlopen("http://127.0.0.1:9090/", timeout=2) as resp:
                status = resp.status
        except OSError:
            time.sleep(0.5)  # polling the published port: the viewer's answer is the readiness signal
    logs = compose("--profile", "viewer", "logs", "viewer").stdout
    assert status == 200, logs
    assert "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy" in logs  # docs/deploy.md
    compose("--profile", "viewer", "stop", "-t", "10", "viewer", timeout=120)
    assert compose.exit_codes("--profile", "viewer")["viewer"] == 0
    after = run(["podman", "inspect", "--format", "{{.State.StartedAt}}", f"{PROJECT}-recorder-1"],
                compose.env, timeout=60).stdout
    assert after == started, "up viewer started the recorder again"
    assert _hashes(run_dir) == before


def test_a_second_up_on_the_finished_run_fails_and_keeps_it(project):
    compose, run_dir = project["compose"], project["run_dir"]
    before = _hashes(run_dir)
    up, _ = compose.up("--abort-on-container-failure")
    assert up.returncode != 0
    assert "holds a finished run (metrics.json): a run is never overwritten" in up.stdout + up.stderr
    codes = compose.exit_codes()
    assert codes["coordinator"] == 2, codes
    # The recorder refuses the run directory too (2), unless compose stopped it first (the coordinator's
    # 2 aborts the project, maybe while the recorder is still importing): then it stops cleanly (0),
    # as every other service does on compose's SIGTERM, never by the signal (143; testbed._entry).
    # (Its log line may not reach `up`'s output before the abort, so the code alone is checked.)
    assert codes["recorder"] in (0, 2), codes
    failed = sorted(name for name, c in codes.items() if c != 0 and name not in ("coordinator", "recorder"))
    assert not failed, (json.dumps(codes), up.stdout[-4000:] + up.stderr[-2000:],
                        {name: compose("logs", name, check=False).stdout[-3000:] for name in failed})
    assert _hashes(run_dir) == before
