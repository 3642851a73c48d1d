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

``testbed run`` calls it after a multi-process run whose recording needs it; the CLI prints the notes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from testbed.common.metrics import compute_metrics
from testbed.common.rundir import write_json, write_trajectories
from testbed.record.mcap_io import McapWriter, read_mcap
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
    """A recording without its summary, or a recording and no metrics.json."""
    mcap = Path(run_dir) / "run.mcap"
    if not mcap.is_file():
        return False
    if not (Path(run_dir) / "metrics.json").is_file():
        return True
    with mcap.open("rb") as fh:  # the footer and summary only (cheap), not the messages
        try:
            return make_reader(fh).get_summary() is None
        except Exception:  # noqa: BLE001 - any failure of the indexed reader: a truncated file
            return True


def recover_run(run_dir: Path) -> Recovered:
    run_dir = Path(run_dir)
    mcap = run_dir / "run.mcap"
    if not mcap.is_file():
        raise ReportError(f"{mcap}: no recording to recover")
    read = read_mcap(mcap)
    out = Recovered()
    if read.recovered:
        truncated = run_dir / TRUNCATED
        if truncated.exists():
            raise ReportError(f"{truncated} exists already: {mcap} was recovered before and is truncated again; "
                              "nothing was changed")
        os.replace(mcap, truncated)
        writer = McapWriter(mcap)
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
        if not (run_dir / "trajectories.csv").exists():
            write_trajectories(result, run_dir / "trajectories.csv")
        write_json(metrics, run_dir / "metrics.json")
        out.wrote_metrics = True
        out.steps_recorded = last + 1
        out.notes.append(f"{run_dir}: trajectories.csv and metrics.json (complete: false) rebuilt from the recording: "
                         f"steps 0..{last} of 0..{n} (t = {result.times_s[-1]:g} s); "
                         f"{n - last} step(s) lost")
    if not out.notes:
        out.notes.append(f"{run_dir}: nothing to recover (run.mcap has its summary, metrics.json is there)")
    return out
