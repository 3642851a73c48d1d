"""Suite-wide: no process started by the tests is left behind.

Every process the suite starts inherits ``TESTBED_TEST_SESSION`` (set here, before any test runs);
at the end of the session no live process may still carry it in its environment.
"""

from __future__ import annotations

import os
import uuid

import pytest
from proctools import live_processes
from reduced_sweep import run_reduced
from terminal import on_a_terminal

MARK = "TESTBED_TEST_SESSION"
os.environ.setdefault(MARK, uuid.uuid4().hex)


def processes_of_this_session() -> list[tuple[int, str]]:
    """(pid, command line) of live processes (not zombies, not us) that carry this session's mark."""
    tag = f"{MARK}={os.environ[MARK]}".encode()
    return [(pid, cmd) for pid, cmd, env in live_processes(environ=True) if tag in env.split(b"\0")]


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind():
    yield
    left = [(pid, cmd) for pid, cmd in processes_of_this_session() if "pytest" not in cmd]
    assert left == [], f"processes left behind by the test suite: {left}"


@pytest.fixture(scope="session")
def paper_on_a_terminal(tmp_path_factory):
    """One ``testbed paper --out DIR`` (14 runs and the figures, the suite's dearest single command),
    run once as a person runs it: stderr on a pseudo-terminal (the progress bar), stdout on a pipe.
    tests/e2e/test_cli.py reads its files and stdout, tests/e2e/test_progress.py what the terminal showed.
    Returns (DIR, the CompletedProcess: ``stderr`` is what the terminal showed)."""
    cwd = tmp_path_factory.mktemp("paper")
    out = cwd / "paper"
    return out, on_a_terminal(["paper", "--out", str(out)], cwd)


@pytest.fixture(scope="session")
def reduced_sweep(tmp_path_factory):
    """The reduced sweep of tests/reduced_sweep.py, run once for the suite through the command line
    (``--jobs 2``): tests/e2e/test_sweep.py checks its files and progress bar, test_parquet_tables.py
    its tables, test_dask_sweep.py compares the Dask executor's results.csv with it.
    Returns (the folder of ``reduced.yaml``, the sweep's folder, the CompletedProcess)."""
    return run_reduced(tmp_path_factory.mktemp("sweep"))
