"""``testbed recover RUN``: what a failed or cut-short run leaves, made readable (docs/reliability.md).

A recorder killed with SIGKILL (or a whole run killed) leaves a ``run.mcap`` without its summary
section, which the standard MCAP readers refuse; a run whose coordinator was lost leaves no
``trajectories.csv`` or ``metrics.json``. ``recover_run``:

1. reads ``run.mcap`` (the recovery path: sequentially, up to the first incomplete record); if it
   had no summary, keeps the original as ``run.truncated.mcap`` and writes ``run.mcap`` anew from
   every record read, with its summary, so any MCAP reader opens it (nothing is overwritten: the
   original is renamed, and a second recovery refuses to rename over it);
2. if the run directory has no ``metrics.json``, rebuilds the run from the recorded states up to the
   last step every vehicle completed and writes ``trajectories.csv`` and ``metrics.json`` with
   ``complete: false``, ``steps_recorded`` and ``n_steps`` (what was lost is in the numbers).

A recorder that met a full disk closed run.mcap itself, from its space reserve (testbed/record/mcap_io.py):
nothing to rewrite; the notes say how many steps it holds (``disk_full`` in procs/recorder.json). A
reserve file a killed recorder left behind is deleted first (it is free space for the rewrite), and a
rebuild of the metrics that finds no space is a note, not an error (the recording is readable as it is).

``testbed run`` calls it after a multi-process run whose recording needs it; the CLI prints the notes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from testbed.common.metrics import compute_metrics
from testbed.common.rundir import disk_full, write_json, write_trajectories
from testbed.record.mcap_io import McapWriter, read_mcap, reserve_path
from testbed.record.report import ReportError, rebuild, scenario_of

TRUNCATED = "run.truncated.mcap"


@dataclass
class Recovered:
    notes: list[str] = field(default_factory=list)
    rewrote_mcap: bool = False
    wrote_metrics: bool = False
    steps_recorded: int | None = None
    n_steps: int | None = None


def needs_recovery(run_dir: Path) -> bool:
    """A recording without its summary, or a recording and no metrics.json, or one its recorder closed
    on a full disk (nothing to rewrite: the notes say how much it holds)."""
    mcap = Path(run_dir) / "run.mcap"
    if not mcap.is_file():
        return False
    if reserve_path(mcap).is_file() or closed_on_full_disk(run_dir) is not None:
        return True
    if not (Path(run_dir) / "metrics.json").is_file():
        return True
    with mcap.open("rb") as fh:  # the footer and summary only (cheap), not the messages
        try:
            return make_reader(fh).get_summary() is None
        except Exception:  # noqa: BLE001 - any failure of the indexed reader: a truncated file
            return True


def closed_on_full_disk(run_dir: Path) -> dict | None:
    """``disk_full`` of procs/recorder.json: its recorder closed run.mcap on a full disk (None: it did not)."""
    try:
        d = json.loads((Path(run_dir) / "procs" / "recorder.json").read_text(encoding="utf-8")).get("disk_full")
    except (OSError, ValueError, AttributeError):
        return None
    return d if isinstance(d, dict) and isinstance(d.get("steps_recorded"), int) else None


def _note_full_disk(run_dir: Path, out: Recovered) -> None:
    """A note on a recording its recorder closed on a full disk: how many steps it holds."""
    d = closed_on_full_disk(run_dir)
    if d is not None:
        out.steps_recorded = d["steps_recorded"]
        out.notes.append(f"{run_dir / 'run.mcap'}: closed by its recorder on a full disk, from its space reserve "
                         f"(complete, with its summary): steps 0..{d['steps_recorded'] - 1} recorded of the "
                         f"{d.get('steps_seen')} steps run ({d.get('n_steps')} in the scenario)")


def recover_run(run_dir: Path) -> Recovered:
    run_dir = Path(run_dir)
    mcap = run_dir / "run.mcap"
    if not mcap.is_file():
        raise ReportError(f"{mcap}: no recording to recover")
    out = Recovered()
    reserve = reserve_path(mcap)
    if reserve.is_file():  # its recorder was killed: the space it kept is free space now
        reserve.unlink()
        out.notes.append(f"{reserve}: the space reserve of a recorder that did not finish, deleted")
    _note_full_disk(run_dir, out)
    read = read_mcap(mcap)
    if read.recovered:
        truncated = run_dir / TRUNCATED
        if truncated.exists():
            raise ReportError(f"{truncated} exists already: {mcap} was recovered before and is truncated again; "
                              "nothing was changed")
        os.replace(mcap, truncated)
        writer = McapWriter(mcap, reserve_bytes=0)  # no reserve: the space is what the rewrite needs
        try:
            for r in read.records:
                writer.write(r)
        finally:
            writer.close()
        out.rewrote_mcap = True
        why = f" ({read.stopped_at})" if read.stopped_at else ""
        out.notes.append(f"{mcap}: had no summary section (its writer was killed); rewritten with one from the "
                         f"{len(read.records)} messages read up to the first incomplete record{why}; the original "
                         f"is kept as {truncated}")
    if not (run_dir / "metrics.json").is_file():
        n = scenario_of(read.records)[1]["n_steps"]
        out.n_steps = n
        try:
            result, _summary, last = rebuild(read)
        except ReportError as exc:
            out.notes.append(f"{run_dir}: no trajectories or metrics: {exc}")
            return out
        metrics = compute_metrics(result)
        metrics.update({"complete": last == n, "steps_recorded": last + 1, "n_steps": n + 1,
                        "recovered_from": "run.mcap"})
        try:
            if not (run_dir / "trajectories.csv").exists():
                write_trajectories(result, run_dir / "trajectories.csv")
            write_json(metrics, run_dir / "metrics.json")
        except OSError as exc:
            message = disk_full(exc, run_dir)
            if message is None:
                raise
            (run_dir / "trajectories.csv").unlink(missing_ok=True)  # not half a file
            out.notes.append(f"trajectories.csv and metrics.json not rebuilt: {message}")
            return out
        out.wrote_metrics = True
        out.steps_recorded = last + 1
        out.notes.append(f"{run_dir}: trajectories.csv and metrics.json (complete: false) rebuilt from the recording: "
                         f"steps 0..{last} of 0..{n} (t = {result.times_s[-1]:g} s); "
                         f"{n - last} step(s) lost")
    if not out.notes:
        out.notes.append(f"{run_dir}: nothing to recover (run.mcap has its summary, metrics.json is there)")
    return out
