"""Every built-in scenario gives the numbers recorded in tests/fingerprints.json, in all three engines.

Before and after moving code, all of them: ``pytest -m "" tests/e2e/test_fingerprints.py`` (the
default suite runs three of the lockstep ones, ``-m long`` the other seven).

The guard of every refactor (tests/fingerprint.py): in-process and batch compare trajectories,
metrics and controller internals; a lockstep run (one process per vehicle over Zenoh) its run
directory's trajectories.csv and metrics.json, against the in-process fingerprint.
"""

from __future__ import annotations

import json

import pytest
from fingerprint import FILE, compute, of_run_dir

from testbed.config.scenario import builtin_names, load_scenario
from testbed.engines.lockstep import run_multiprocess

RECORDED = json.loads(FILE.read_text(encoding="utf-8"))


def test_every_builtin_scenario_has_a_fingerprint():
    assert sorted(RECORDED) == builtin_names()


@pytest.mark.parametrize("name", sorted(RECORDED))
def test_inprocess_and_batch_give_the_recorded_numbers(name):
    assert compute(name) == RECORDED[name]


# In the default suite, lockstep runs the three built-ins that take least time and between them
# reach the attackers, a stop and the free road; parts of two more equal in-process in lockstep
# there too (tests/integration/test_multiprocess.py: paper-platoon's first 60 s through the CLI,
# lossy-v2x's first 20 s under malformed payloads), and a platoon of every model
# (test_models_multiprocess.py). Every built-in runs in lockstep in the `long` stage of .ci/run
# (pytest -m long).
QUICK_LOCKSTEP = ("attack-demo", "free-road", "stop")


@pytest.mark.parametrize("name", [n if n in QUICK_LOCKSTEP else pytest.param(n, marks=pytest.mark.long)
                                  for n in sorted(RECORDED)])
def test_lockstep_gives_the_recorded_numbers(name, tmp_path):
    run_multiprocess(load_scenario(name), tmp_path / "run", mode="lockstep", rerun="none")
    want = RECORDED[name]["inprocess"]
    assert of_run_dir(tmp_path / "run") == {"trajectories": want["trajectories"], "metrics": want["metrics"]}
