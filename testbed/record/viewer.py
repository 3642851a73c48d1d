"""The ``--rerun`` targets, and the Rerun web viewer served through the ``rerun`` CLI on 127.0.0.1.

``--rerun MODE`` takes exactly one value (``parse_rerun``):

* ``none``: no Rerun at all (the MCAP is still written);
* ``save`` (default): ``run.rrd`` in the run directory;
* ``spawn``: a native viewer (``rerun`` on a free port) where there is a display, plus ``run.rrd``;
  without a display (no ``$DISPLAY`` / ``$WAYLAND_DISPLAY``) it falls back to ``save`` with a note;
* a URL (``rerun+http://HOST:PORT/proxy``): connect, i.e. stream to a running viewer or server, plus
  ``run.rrd``; the older two-word form ``--rerun connect URL`` is still taken, with a note
  (``cli.deprecated_rerun_connect``);
* ``serve``: starts ``rerun --serve-web --bind 127.0.0.1`` (gRPC and HTTP on free loopback ports),
  prints the web viewer's URL, streams to it, plus ``run.rrd``.

``rr.serve_grpc`` and ``rr.serve_web_viewer`` are never used: they bind every interface.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path

MODES = ("none", "save", "spawn", "serve")  # or a URL: connect
URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
HOST = "127.0.0.1"
READY_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class RerunTarget:
    mode: str = "save"
    url: str | None = None  # connect: the viewer's gRPC proxy URL

    def value(self) -> str:
        """The ``--rerun`` value that gives this target back (``parse_rerun``)."""
        return self.url if self.mode == "connect" else self.mode


def parse_rerun(value: str) -> RerunTarget:
    """The ``--rerun`` value -> a target; ``ValueError`` with the allowed forms otherwise."""
    if value in MODES:
        return RerunTarget(value)
    if value.startswith(URL_SCHEMES) and len(value) > len(value.split("//", 1)[0]) + 2:
        return RerunTarget("connect", value)
    raise ValueError(f"--rerun {value!r}: allowed none, save, spawn, serve, or a viewer's URL to connect to "
                     "(e.g. rerun+http://127.0.0.1:9876/proxy)")


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_cli() -> str:
    """The ``rerun`` binary itself (the ``rerun`` script of a venv is a Python wrapper that starts it as
    a child: stopping the wrapper would leave the server running)."""
    try:
        import rerun_cli as pkg

        binary = Path(pkg.__file__).parent / "rerun"
        if binary.is_file():
            return str(binary)
    except ImportError:
        pass
    here = Path(sys.executable).parent / "rerun"
    found = str(here) if here.exists() else shutil.which("rerun")
    if not found:
        raise RuntimeError("the rerun CLI is not installed (pip install rerun-sdk)")
    return found


def resolve(target: RerunTarget, notes: list[str]) -> RerunTarget:
    """``spawn`` without a display becomes ``save`` (with a note)."""
    if target.mode == "spawn" and not has_display():
        notes.append("--rerun spawn: no display ($DISPLAY / $WAYLAND_DISPLAY unset); saving run.rrd instead "
                     "(open it later with `rerun run.rrd`, or use --rerun serve for the web viewer)")
        return RerunTarget("save")
    return target


def attach(rec, target: RerunTarget, rrd: Path | None) -> None:
    """Give the ``rerun.RecordingStream`` ``rec`` its sinks: ``rrd`` (unless None) and, for spawn/connect, a viewer."""
    import rerun as rr

    sinks = []
    if target.mode == "spawn":
        port = _free_port()
        rec.spawn(port=port, connect=False, hide_welcome_screen=True)
        sinks.append(rr.GrpcSink(f"rerun+http://{HOST}:{port}/proxy"))
    elif target.mode == "connect":
        sinks.append(rr.GrpcSink(target.url))
    if rrd is not None:
        sinks.append(rr.FileSink(str(rrd)))
    if sinks:
        rec.set_sinks(*sinks)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.2):
            return True
    except OSError:
        return False


class WebViewer:
    """``rerun --serve-web`` bound to 127.0.0.1 (optionally loading ``paths``); a context manager.

    ``url`` is the web viewer's address (it reads from ``grpc_url``); an SDK streams to ``grpc_url``.
    ``bind``, the ports and ``url_host`` are for a container (``testbed viewer`` in compose: bound
    inside its own network namespace, published on the host's 127.0.0.1, which the URLs name).
    """

    def __init__(self, paths: tuple[Path, ...] = (), *, log: Path | None = None, bind: str = HOST,
                 grpc_port: int | None = None, http_port: int | None = None, url_host: str = HOST) -> None:
        self.grpc_port, self.http_port = grpc_port or _free_port(), http_port or _free_port()
        while self.http_port == self.grpc_port:
            self.http_port = _free_port()
        self.grpc_url = f"rerun+http://{url_host}:{self.grpc_port}/proxy"
        self.url = f"http://{url_host}:{self.http_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"
        argv = [rerun_cli(), "--serve-web", "--bind", bind, "--port", str(self.grpc_port),
                "--web-viewer-port", str(self.http_port), *map(str, paths)]
        self._log = open(log, "w", encoding="utf-8") if log else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT)
        try:
            self._wait_ready()
        except BaseException:
            self.close()
            raise

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"rerun --serve-web exited with status {self.proc.returncode}")
            if _port_open(self.grpc_port):
                try:
                    with urllib.request.urlopen(f"http://{HOST}:{self.http_port}/", timeout=1) as resp:
                        if resp.status == 200:
                            return
                except OSError:
                    pass
            time.sleep(0.05)  # polling a port: there is no readiness signal to wait on
        raise RuntimeError(f"rerun --serve-web not ready after {READY_TIMEOUT_S:.0f} s")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._log is not subprocess.DEVNULL:
            self._log.close()

    def __enter__(self) -> WebViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_for_interrupt(what: str, stop=None) -> None:
    """Block until Ctrl-C / SIGTERM (serve: keep the viewer up after the run). ``stop``: a
    ``testbed.common.signals.StopSignal`` already installed (a signal it caught before returns at once);
    None: one is installed for the wait and the old handlers are put back after it."""
    import signal

    from testbed.common.signals import StopSignal

    old = None
    if stop is None:
        old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        stop = StopSignal().install()  # a flag, not an Event: Event.set in a handler can deadlock
    if stop.signum is not None:
        return
    print(f"{what}; Ctrl-C to stop", flush=True)
    try:
        stop.wait()
    finally:
        for sig, handler in (old or {}).items():
            signal.signal(sig, handler)


# ---------------------------------------------------------------- testbed viewer
