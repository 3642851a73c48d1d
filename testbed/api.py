"""The Python API: ``testbed.run``, ``testbed.sweep``, ``testbed.load`` (docs/api.md).

What ``testbed run`` and ``testbed sweep`` do, callable from a notebook or a script, returning the
run's (or sweep's) tidy tables as pandas data frames::

    import testbed
    r = testbed.run("paper-platoon", overrides={"duration_s": 20})
    r.metrics.head()

The command line (testbed/cli.py) is a thin layer over this module: ``testbed run`` calls
``scenario_of``, ``prepare_run_dir`` and ``execute``, the three steps ``run`` takes, and ``testbed
sweep`` and ``sweep`` both call ``testbed.studies.sweep.run_sweep``. Errors are the command's:
``ScenarioError`` / ``SweepError`` naming the file, the line and the field with its range,
``OutDirError`` for an output folder that cannot take a run, ``RunError`` for a run that failed.

pandas is needed only to read the tables as data frames (``Run.metrics`` and the like): it is the
``api`` extra (``pip install 'v2x-testbed[api]'``), imported on first use with an error naming the
extra; ``Run.table`` gives the same tables as ``pyarrow.Table`` without it.

Top layer, beside the CLI (tests/unit/test_layers.py); ``import testbed`` does not import it:
``testbed/__init__.py`` re-exports its names on first use.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from testbed.common.rundir import OutDirError, default_out, prepare_out
from testbed.common.tables import LINKS_FILE, METRICS_FILE, TRAJECTORIES_FILE

if TYPE_CHECKING:  # the heavy imports only for the type checker
    import pandas
    import pyarrow

    from testbed.config.scenario import Scenario
    from testbed.record.viewer import RerunTarget, WebViewer

__all__ = ["Run", "Sweep", "RunError", "OutDirError", "run", "sweep", "load", "scenario_of", "prepare_run_dir",
           "execute"]

MODES = ("inprocess", "lockstep", "realtime")
FORCED_MAX_STEPS = 2**63 - 1  # force=True: no size limit (the scenario's max_steps)
PANDAS_HINT = "pip install 'v2x-testbed[api]' (or pip install pandas)"

Log = Callable[[str], None]
Overrides = Mapping[str, Any] | Sequence[str] | None


class RunError(RuntimeError):
    """A run or sweep that started and failed (``testbed run`` / ``testbed sweep`` exit 1): a lost
    process of a multi-process run, a failed chunk of a sweep, an interrupted sweep."""


def stderr_log(line: str) -> None:
    """The default ``log``: a line on standard error, as the command line prints its notes."""
    print(line, file=sys.stderr)


# ---------------------------------------------------------------- the result objects
def _pandas():
    try:
        import pandas
    except ImportError:  # pragma: no cover - pandas is installed with the test extra
        raise ImportError(f"reading the tables as data frames needs pandas: {PANDAS_HINT}; "
                          "without it, .table(name) gives them as pyarrow tables") from None
    return pandas


def _read_table(folder: Path, name: str) -> pyarrow.Table:
    import pyarrow.parquet as pq

    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such table (a run or sweep from before the Parquet tables? "
                                "docs/recording.md, \"Tables\")")
    return pq.read_table(path)


@dataclass(frozen=True, eq=False)
class _Tables:
    """Tables read from a folder's Parquet files on first use and kept."""

    path: Path
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    def table(self, name: str) -> pyarrow.Table:
        """The table ``name`` (``"metrics"``, ``"links"``, ``"trajectories"`` for a run) as a
        ``pyarrow.Table``: no pandas needed."""
        return _read_table(self.path, f"{name}.parquet")

    def _frame(self, file: str) -> pandas.DataFrame:
        if file not in self._cache:
            _pandas()
            self._cache[file] = _read_table(self.path, file).to_pandas()
        return self._cache[file]


@dataclass(frozen=True, eq=False)
class Run(_Tables):
    """A finished run directory (docs/interface.md), its tables read from its Parquet files
    (docs/recording.md, "Tables") on first use.

    ``trajectories``: one row per vehicle per step (``t_s`` s, ``position_m`` m, ``speed_mps`` m/s,
    ``accel_mps2`` m/s^2, ``gap_m`` m, ``leader_speed_mps`` m/s, ``source``, ...); ``metrics``: one
    row per metric (``vehicle`` null) and per vehicle x metric, a float64 ``value`` in ``unit``;
    ``links``: one row per directed V2X link, its realised statistics (``pdr``, ``latency_p99_s``,
    ...). Each a pandas DataFrame (the ``api`` extra)."""

    @property
    def run_dir(self) -> Path:
        """The run directory."""
        return self.path

    @property
    def metrics(self) -> pandas.DataFrame:
        """metrics.parquet: run x (vehicle x) metric, ``value`` (float64) in ``unit``."""
        return self._frame(METRICS_FILE)

    @property
    def trajectories(self) -> pandas.DataFrame:
        """trajectories.parquet: one row per vehicle per step."""
        return self._frame(TRAJECTORIES_FILE)

    @property
    def links(self) -> pandas.DataFrame:
        """links.parquet: one row per directed V2X link (its realised statistics)."""
        return self._frame(LINKS_FILE)

    @cached_property
    def metrics_json(self) -> dict[str, Any]:
        """metrics.json as a dict (nested, as docs/interface.md describes it)."""
        return json.loads((self.path / "metrics.json").read_text(encoding="utf-8"))

    @property
    def mcap(self) -> Path:
        """run.mcap: every message of the run (Foxglove and ``testbed replay`` read it)."""
        return self.path / "run.mcap"

    @property
    def rrd(self) -> Path | None:
        """run.rrd, the Rerun recording (written with ``rerun="save"`` and the other viewer targets), or None."""
        path = self.path / "run.rrd"
        return path if path.is_file() else None

    def web_viewer(self) -> WebViewer:
        """The run's recording in the Rerun web viewer, served on 127.0.0.1 (``rerun --serve-web``;
        no display needed): open its ``url`` in a browser (or an IFrame in a notebook), ``close()``
        it when done (it is a context manager). A run recorded with ``rerun="none"`` is shown from
        its run.mcap, converted into a temporary .rrd outside the run directory. The viewer is
        also stopped when the interpreter exits (a notebook's kernel shut down leaves none behind)."""
        import atexit

        from testbed.record.viewer import WebViewer

        rrd = self.rrd
        if rrd is None:
            import tempfile

            from testbed.record.replay import replay

            rrd = replay(self.mcap, save=Path(tempfile.mkdtemp(prefix="testbed-view-")) / "replay.rrd", notes=[])
        viewer = WebViewer((rrd,))
        atexit.register(viewer.close)  # close() is idempotent: a viewer closed before is left alone
        return viewer

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r})"


@dataclass(frozen=True, eq=False)
class Sweep(_Tables):
    """A sweep's output folder (docs/sweeps.md), its tables read from its Parquet files on first use.

    ``metrics``: one row per run x (vehicle x) metric, the run's keys first (``cell_id``, one column
    per dimension, e.g. ``controller``, ``pdr``, then ``seed``); ``links``: one row per run x link.
    Each a pandas DataFrame (the ``api`` extra). A sweep keeps no per-step trajectories."""

    @property
    def sweep_dir(self) -> Path:
        """The sweep's output folder."""
        return self.path

    @property
    def metrics(self) -> pandas.DataFrame:
        """metrics.parquet: run x (vehicle x) metric, the sweep's dimensions as key columns."""
        return self._frame(METRICS_FILE)

    @property
    def links(self) -> pandas.DataFrame:
        """links.parquet: one row per run x directed V2X link."""
        return self._frame(LINKS_FILE)

    @cached_property
    def summary(self) -> dict[str, Any]:
        """summary.json: per cell, the collision rate with its Wilson 95 % interval, min-gap
        quantiles (m), ... (docs/sweeps.md), and each cell's ``overrides``."""
        return json.loads((self.path / "summary.json").read_text(encoding="utf-8"))

    @property
    def report(self) -> Path:
        """report.md, with its figures beside it."""
        return self.path / "report.md"

    def __repr__(self) -> str:
        return f"Sweep({str(self.path)!r})"


def load(path: str | Path) -> Run | Sweep:
    """An existing run directory (it holds metrics.json) as a ``Run``, or a sweep's folder (it holds
    summary.json) as a ``Sweep``; ``FileNotFoundError`` for anything else."""
    path = Path(path)
    if (path / "summary.json").is_file():
        return Sweep(path)
    if (path / "metrics.json").is_file():
        return Run(path)
    raise FileNotFoundError(f"{path}: neither a run directory (metrics.json) nor a sweep's folder (summary.json)")


# ---------------------------------------------------------------- one run, step by step
def override_text(value: Any) -> str:
    """The ``--set`` text of an override value: a string as it is (the command line's text, parsed
    as YAML), anything else as YAML flow text that reads back as the value."""
    import yaml

    if isinstance(value, str):
        return value
    text = yaml.safe_dump(value, default_flow_style=True, width=10**9, allow_unicode=True).strip()
    for end in ("\n...", "..."):
        if text.endswith(end):
            return text[: -len(end)].strip()
    return text


def override_list(overrides: Overrides) -> list[str]:
    """``overrides`` as ``--set`` assignments: a mapping ``{dotted path: value}`` or a sequence of
    ``"PATH=VALUE"`` strings (as ``--set`` takes them)."""
    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        return [f"{path}={override_text(value)}" for path, value in overrides.items()]
    if isinstance(overrides, str):
        raise TypeError(f"overrides: a mapping {{path: value}} or a list of 'PATH=VALUE' strings, got {overrides!r}")
    return list(overrides)


def scenario_of(scenario: str | Path | Scenario, overrides: Overrides = None, *, force: bool = False,
                log: Log = stderr_log) -> Scenario:
    """The validated scenario of a built-in name, a YAML path or a loaded ``Scenario``, with
    ``overrides`` applied (``--set``'s dotted paths: vehicles by id, ``*`` for every driven vehicle).

    ``force``: accept a run of more than the scenario's ``max_steps`` steps. Notes (e.g. a
    controller switch dropping fields) go to ``log`` as ``note: ...`` lines. Raises
    ``ScenarioError`` naming the file, line and field (or the override that wrote it)."""
    from testbed.config.scenario import Scenario, apply_override, load_scenario, resolved_dict, scenario_from_raw

    assignments = override_list(overrides)
    if force:  # an absurd size on purpose: the limit goes with scenario.yaml
        assignments.append(f"max_steps={FORCED_MAX_STEPS}")
    notes: list[str] = []
    if isinstance(scenario, Scenario):  # no file to name: a problem names the field
        raw = resolved_dict(scenario)
        for assignment in assignments:
            raw = apply_override(raw, assignment, notes)
        s = scenario_from_raw(raw) if assignments else scenario
    else:
        s = load_scenario(str(scenario), assignments, notes)
    for note in notes:
        log(f"note: {note}")
    return s


def prepare_run_dir(out: str | Path | None, scenario_name: str, *, force: bool = False) -> Path:
    """The run directory to write: ``out``, or ``runs/<scenario>-<UTC timestamp>`` under the current
    directory (as ``testbed run`` without ``--out``). A new or empty folder is taken; a non-empty one
    raises ``OutDirError``, unless ``force`` and it holds a run: then that run's files are removed."""
    path = Path(out) if out is not None else default_out(scenario_name)
    prepare_out(path, force=force)
    return path


def rerun_target(rerun: str, log: Log = stderr_log) -> RerunTarget:
    """``rerun`` (``none``, ``save``, ``spawn`` or a viewer's URL) as a target; ``spawn`` without a
    display becomes ``save`` with a note. ``ValueError`` for anything else (``serve`` is the command
    line's: it keeps a web viewer up until Ctrl-C)."""
    from testbed.record.viewer import parse_rerun, resolve

    target = parse_rerun(rerun)
    notes: list[str] = []
    target = resolve(target, notes)
    for note in notes:
        log(f"note: {note}")
    return target


def execute(s: Scenario, out: Path, *, mode: str = "inprocess", target: RerunTarget | None = None,
            connect: str | None = None, external: Sequence[str] = (), quiet: bool = True,
            insecure: bool = False, log: Log = stderr_log) -> tuple[dict[str, Any], float]:
    """Run ``s`` into the prepared run directory ``out``: (metrics.json as a dict, wall time in s).

    ``mode``: ``inprocess`` (one process, virtual time), ``lockstep`` (one OS process per vehicle
    over Zenoh, virtual time) or ``realtime`` (the same on the wall clock); ``connect``, ``external``,
    ``quiet`` and ``insecure`` as ``testbed run``'s flags (multi-process modes). A multi-process run that fails
    raises ``RunError`` after its recording is made readable; KeyboardInterrupt (SIGINT/SIGTERM)
    propagates once every child process is stopped."""
    from testbed.record.viewer import RerunTarget

    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: allowed {', '.join(MODES)}")
    target = target if target is not None else RerunTarget("none")
    if mode == "inprocess":
        return _run_recorded_inprocess(s, out, target)
    from testbed.engines.lockstep import LockstepError, run_multiprocess

    try:
        metrics = run_multiprocess(s, out, mode=mode, connect=connect, external=tuple(external),
                                   rerun=target.value(), quiet=quiet, insecure=insecure)
    except LockstepError as exc:
        salvage(out, log)
        raise RunError(f"{mode} run failed: {exc}") from exc
    salvage(out, log)  # a recorder killed by a declared fault left run.mcap without its summary
    return metrics, metrics["timing"]["wall_s"]


def _run_recorded_inprocess(s: Scenario, out: Path, target: RerunTarget) -> tuple[dict, float]:
    """``inprocess`` with its recording: run.mcap always, Rerun per ``target``; the run directory."""
    from testbed.common.metrics import compute_metrics
    from testbed.common.rundir import write_run
    from testbed.engines.inprocess import run_inprocess
    from testbed.record.recording import InprocessObserver, Recording

    run_id = "".join(c if c.isalnum() or c in "-_." else "-" for c in out.name) or "run"
    rec = Recording(s, out, run_id, "inprocess", target)
    try:
        observer = InprocessObserver(rec, s, run_id)
        result = run_inprocess(s, observer=observer)
        metrics = compute_metrics(result)
        observer.finish(metrics)
    finally:
        rec.close()
    write_run(result, metrics, out)
    return metrics, result.wall_s


def salvage(out: Path, log: Log = stderr_log) -> None:
    """After a multi-process run: ``testbed recover`` if its recording or run directory needs it."""
    from testbed.record.recover import needs_recovery, recover_run
    from testbed.record.report import ReportError

    try:
        if needs_recovery(out):
            for note in recover_run(out).notes:
                log(f"testbed run: recovered: {note}")
    except (ReportError, OSError, ValueError) as exc:
        log(f"testbed run: the recording could not be recovered: {exc}")


def run(scenario: str | Path | Scenario, mode: str = "inprocess", overrides: Overrides = None,
        out: str | Path | None = None, *, force: bool = False, rerun: str = "save", connect: str | None = None,
        external: Sequence[str] = (), quiet: bool = True, insecure: bool = False, log: Log = stderr_log) -> Run:
    """Run one scenario, as ``testbed run``, and return its run directory as a ``Run``.

    Args:
        scenario: a built-in name (``"paper-platoon"``), a path to a YAML file, or a ``Scenario``.
        mode: ``"inprocess"`` (default; one process, as fast as possible), ``"lockstep"`` or
            ``"realtime"`` (one OS process per vehicle over Zenoh on 127.0.0.1; docs/multiprocess.md).
        overrides: ``{dotted path: value}`` as ``--set`` takes them (``{"duration_s": 5,
            "channel.pdr.value": 0.6, "vehicles.*.controller.model": "idm", "seed": 3}``), or a
            list of ``"PATH=VALUE"`` strings.
        out: the run directory; None: ``runs/<scenario>-<UTC timestamp>`` under the current
            directory, as the command line. A non-empty folder is refused (``OutDirError``).
        force: replace the run already in ``out`` (its files are removed first), and accept a run
            of more than ``max_steps`` steps.
        rerun: ``"save"`` (default, as the command line: run.rrd beside run.mcap), ``"none"``
            (run.mcap only), ``"spawn"`` (a native viewer, or ``save`` without a display) or a
            viewer's URL to stream to.
        connect, external, quiet, insecure: ``--connect``, ``--external``, ``--quiet``, ``--insecure``
            of the multi-process modes (insecure: the run's router without authentication and
            access control; docs/security.md).
        log: where notes go (default: standard error, as the command line).

    Raises ``ScenarioError`` (file, line, field, range), ``OutDirError``, ``ValueError`` for a bad
    ``mode`` or ``rerun``, ``RunError`` for a multi-process run that failed."""
    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: allowed {', '.join(MODES)}")
    from testbed.record.viewer import parse_rerun

    if parse_rerun(rerun).mode == "serve":
        raise ValueError("rerun 'serve' keeps a web viewer up until Ctrl-C: use `testbed run --rerun serve`, "
                         "or rerun='save' and open run.rrd (docs/api.md)")
    s = scenario_of(scenario, overrides, force=force, log=log)
    target = rerun_target(rerun, log)
    path = prepare_run_dir(out, s.name, force=force)
    execute(s, path, mode=mode, target=target, connect=connect, external=external, quiet=quiet,
            insecure=insecure, log=log)
    return Run(path)


# ---------------------------------------------------------------- a sweep
def sweep(sweep: str | Path | Mapping[str, Any], out: str | Path | None = None, *, workers: int | None = None,
          engine: str = "batch", grid: Mapping[str, Sequence[Any]] | None = None,
          seeds: int | Sequence[int] | None = None, dask: str | None = None, dask_local: int | None = None,
          quiet: bool = False) -> Sweep:
    """Run a sweep, as ``testbed sweep``, and return its output folder as a ``Sweep``.

    Args:
        sweep: a built-in sweep name (``"comm-reliability"``), a path to a sweep YAML file, or a
            sweep as a mapping (the YAML's content; a relative ``scenario`` path is taken from the
            current directory).
        out: the output folder; None: ``runs/sweep-<name>`` as the command line, or, with ``grid``
            or ``seeds`` given, ``runs/sweep-<name>-<digest of them>`` (a reduced sweep never
            writes over the full one's outputs). A folder holding finished cells of the same
            sweep is resumed: those cells are not run again.
        workers: local worker processes (default: the number of cores).
        engine: ``"batch"`` (default: the replicas of a chunk stepped together) or ``"inprocess"``.
        grid: ``{dimension name: values}``: run only these values of the sweep's dimensions (e.g.
            ``{"pdr": [1.0, 0.6], "burst": [3]}``); a name not in the sweep is a ``SweepError``.
        seeds: a count N (seeds 0..N-1) or a list of seeds instead of the sweep's.
        dask, dask_local: a Dask scheduler's address, or a local Dask cluster of N workers.
        quiet: no progress bar and notes on standard error.

    Raises ``SweepError`` naming the file, line and entry; ``RunError`` if a chunk failed or the
    sweep was interrupted (the finished cells are kept: call again to resume)."""
    from testbed.studies.sweep import DaskExecutor, SweepError, run_sweep

    if workers is not None and workers < 1:
        raise SweepError([f"workers: must be >= 1, got {workers}"])
    if dask_local is not None and dask_local < 1:
        raise SweepError([f"dask_local: must be >= 1, got {dask_local}"])
    executor = DaskExecutor(dask, dask_local) if dask is not None or dask_local is not None else None
    source: Any = dict(sweep) if isinstance(sweep, Mapping) else str(sweep)
    outcome = run_sweep(source, None if out is None else Path(out), jobs=workers, engine=engine,
                        executor=executor, quiet=quiet, grid=grid, seeds=seeds)
    if outcome.status != 0:
        raise RunError(f"sweep into {outcome.out} failed or was interrupted ({outcome.computed_cells} cells "
                       "computed); the finished cells are kept: call it again to resume")
    return Sweep(outcome.out)
