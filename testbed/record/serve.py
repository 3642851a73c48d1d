"""``testbed viewer RUN``: a finished run's recording in the Rerun web viewer (docs/recording.md).

Apart from testbed/record/viewer.py (the viewers themselves) because it replays a run recorded
without Rerun, and the replay uses the viewers.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from testbed.common.signals import StopSignal
from testbed.record.replay import replay
from testbed.record.viewer import HOST, WebViewer, wait_for_interrupt


def finished_recording(run: Path) -> Path | None:
    """The ``.rrd`` to show for ``run`` (a run directory or an ``.rrd``) once its recording is
    finished, else None. A run directory is finished when its recorder wrote ``procs/recorder.json``
    (its last act) or, for an in-process run, ``metrics.json``."""
    if run.suffix == ".rrd":
        return run if run.is_file() else None
    multiprocess = (run / "procs").is_dir()
    done = (run / "procs" / "recorder.json").is_file() if multiprocess else (run / "metrics.json").is_file()
    return (run / "run.rrd") if done else None


def serve_run(run: Path, *, bind: str = HOST, http_port: int | None = None, grpc_port: int | None = None,
              url_host: str = HOST, wait_s: float = 3600.0) -> int:
    """``testbed viewer RUN``: wait (at most ``wait_s``) for the run's recording to be finished, then
    serve it read-only in the web viewer until SIGINT/SIGTERM (exit 0). A run recorded without Rerun
    (no ``run.rrd``) is shown from its ``run.mcap``, converted into a temporary file outside the run."""
    stop = StopSignal().install()
    end = time.monotonic() + wait_s
    rrd = finished_recording(run)
    if rrd is None:
        print(f"[viewer] waiting for the recording of {run} to finish", flush=True)
    while rrd is None:
        if stop.wait(min(0.25, max(0.0, end - time.monotonic()))):
            return 0
        if time.monotonic() >= end:
            print(f"[viewer] {run}: no finished recording after {wait_s:.0f} s", file=sys.stderr, flush=True)
            return 1
        rrd = finished_recording(run)
    with tempfile.TemporaryDirectory(prefix="testbed-viewer-") as tmp:
        if not rrd.is_file():
            mcap = rrd.with_suffix(".mcap")
            if not mcap.is_file():
                print(f"[viewer] {run}: neither run.rrd nor run.mcap", file=sys.stderr, flush=True)
                return 1
            rrd = replay(mcap, save=Path(tmp) / "replay.rrd", notes=[])
        with WebViewer((rrd,), bind=bind, http_port=http_port, grpc_port=grpc_port, url_host=url_host) as viewer:
            print(f"[viewer] {rrd} in the Rerun web viewer: {viewer.url}", flush=True)
            wait_for_interrupt("[viewer] serving", stop)
    return 0
