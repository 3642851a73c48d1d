"""The run directory of docs/interface.md: scenario.yaml, metrics.json, trajectories.csv and their tidy
Parquet tables (testbed/common/tables.py); and the
atomic writes (``write_text_atomic``, ``write_json_atomic``) of every file another process or a
crash may catch half-written: the status files in ``procs/``, the scenario, a sweep's outputs."""

from __future__ import annotations

import csv
import json
import math
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # not imported at run time: every process uses the atomic writes and disk_full
    from testbed.common.result import RunResult

TRAJECTORY_COLUMNS = ("t_s", "vehicle", "position_m", "speed_mps", "accel_mps2", "gap_m", "source")


RUN_MARKERS = ("scenario.yaml", "metrics.json", "run.mcap")  # a folder holding one of these is a run directory


class OutDirError(ValueError):
    """``--out`` names a folder that cannot take a new run."""


def prepare_out(out: Path, *, force: bool = False) -> None:
    """Make ``out`` ready for a new run: a missing or empty folder is taken as it is. A non-empty one
    is refused, so no stale file of an older run stays beside the new ones, unless ``force`` and it
    is a run directory (it holds one of ``RUN_MARKERS``): then its contents are removed first. A
    non-empty folder that is not a run directory is never emptied."""
    import shutil

    if out.exists() and not out.is_dir():
        raise OutDirError(f"--out {out}: exists and is not a directory")
    if not out.exists() or not any(out.iterdir()):
        return
    if not force:
        raise OutDirError(f"--out {out}: the directory is not empty (an older run?); give a new directory, "
                          "or --force to replace the run in it")
    if not any((out / m).exists() for m in RUN_MARKERS):
        raise OutDirError(f"--out {out}: not empty and not a run directory (none of {', '.join(RUN_MARKERS)}): "
                          "--force only replaces a run; give a new directory")
    for child in out.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()


def default_out(scenario_name: str, root: Path = Path("runs")) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    return root / f"{scenario_name}-{stamp}"


def _num(x: float) -> str:
    """Shortest round-trip text of a float (so files compare bit for bit); empty for nan."""
    return "" if math.isnan(x) else repr(float(x))


def write_trajectories(result: RunResult, path: Path) -> None:
    """trajectories.csv; with misbehaviour detection in the run, the columns ``flagged`` and
    ``distrusted`` too (testbed.common.trace.detection_cells)."""
    from testbed.common.trace import DETECTION_COLUMNS, any_detection, detection_cells

    detected = any_detection(result.traces)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(TRAJECTORY_COLUMNS + (DETECTION_COLUMNS if detected else ()))
        for k, t in enumerate(result.times_s):
            for vid, tr in result.traces.items():
                row = (
                    _num(t), vid, _num(tr.position_m[k]), _num(tr.speed_mps[k]),
                    _num(tr.accel_mps2[k]), _num(tr.gap_m[k]), tr.source[k],
                )
                w.writerow(row + detection_cells(tr.detection[k]) if detected else row)


def write_json(data: dict, path: Path) -> None:
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def write_run(result: RunResult, metrics: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    from testbed.config.scenario import dump_yaml

    (out / "scenario.yaml").write_text(dump_yaml(result.scenario), encoding="utf-8")
    write_trajectories(result, out / "trajectories.csv")
    write_json(metrics, out / "metrics.json")
    from testbed.common.tables import write_run_tables  # pyarrow: imported only where a run is written

    write_run_tables(result, metrics, out)
    return out


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` via a rename: a reader sees the old file or the whole new
    one, never a part. The temporary file (``.<name>.<pid>.tmp`` beside it) is this process's own,
    so two processes writing the same file never write into one temporary."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` (NaN/inf allowed: an internal file read back by Python) via a rename."""
    write_text_atomic(path, json.dumps(data))


def disk_full(exc: OSError, where: Path | str | None) -> str | None:
    """The message for a full disk (or quota) while writing a run, naming the path and the free
    space; None for any other error."""
    import errno
    import shutil

    if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
        return None
    path = Path(exc.filename or where or ".")
    probe = next((q for q in (path, *path.parents) if q.exists()), Path("."))
    try:
        usage = shutil.disk_usage(probe)
        space = f"{usage.free / 2**20:.1f} MiB free of {usage.total / 2**20:.1f} MiB"
    except OSError:
        space = "free space unknown"
    return (f"no space left on the device writing {path} ({space}): the files written so far are kept; "
            f"free some space, then `testbed recover {where or path.parent}` makes the recording readable")

