"""``testbed replay RUN.mcap``: a recording into Rerun, with the live run's entity paths and blueprint.

The records are fed, in file order, to the same ``RerunSink`` the live run used (the events the
recorder derived are in the file, right after the record they came from), under the run's own
recording id, so a replayed run looks exactly like the live one. ``--save OUT.rrd`` (default
``<RUN>-replay.rrd`` next to the .mcap), ``--spawn`` (a native viewer; needs a display) or
``--serve`` (the web viewer on 127.0.0.1; prints the URL, serves until Ctrl-C). A truncated .mcap
(a killed recorder) is read through the recovery path, with a note.
"""

from __future__ import annotations

from pathlib import Path

from testbed.record.mcap_io import read_mcap
from testbed.record.report import scenario_of
from testbed.record.rerun_sink import RerunSink, recording
from testbed.record.viewer import RerunTarget, WebViewer, attach, has_display, wait_for_interrupt


def default_out(mcap: Path) -> Path:
    return Path(mcap).with_name(Path(mcap).stem + "-replay.rrd")


def replay(mcap: Path, *, save: Path | None = None, spawn: bool = False, serve: bool = False,
           notes: list[str] | None = None, hold: bool = True) -> Path | str:
    """Replay ``mcap``; returns the .rrd written or the web viewer's URL (serve)."""
    notes = [] if notes is None else notes
    read = read_mcap(mcap)
    if read.recovered:
        notes.append(f"{mcap}: no summary section (the recorder was killed?): recovered "
                     f"{len(read.records)} messages up to the first incomplete record")
    s, head = scenario_of(read.records)
    rec = recording(head["run_id"])
    viewer = None
    if serve:
        viewer = WebViewer()
        attach(rec, RerunTarget("connect", viewer.grpc_url), save)
        out: Path | str = viewer.url
    elif spawn:
        if not has_display():
            raise RuntimeError("--spawn needs a display ($DISPLAY / $WAYLAND_DISPLAY); use --save or --serve")
        attach(rec, RerunTarget("spawn"), save)
        out = save or "spawned viewer"
    else:
        out = save or default_out(mcap)
        attach(rec, RerunTarget("save"), out)
    try:
        sink = RerunSink(rec, s, flush_every_s=1e9)
        for r in read.records:
            sink.consume(r)
        sink.close()
        if viewer is not None:
            wait_for_interrupt(f"replaying {mcap} in the Rerun web viewer at {viewer.url}")
    finally:
        if viewer is not None:
            viewer.close()
    return out
