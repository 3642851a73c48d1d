"""The one atomic write of the run directory, the sweeps and the benchmarks (testbed/common/rundir.py)."""

from __future__ import annotations

import json
import math
import os

from testbed.common.rundir import write_json_atomic, write_text_atomic


def test_text_replaces_the_whole_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "scenario.yaml"
    path.write_text("old: 1\n" * 1000, encoding="utf-8")
    write_text_atomic(path, "seed: 7\nnote: é\n")
    assert path.read_text(encoding="utf-8") == "seed: 7\nnote: é\n"
    assert sorted(os.listdir(tmp_path)) == ["scenario.yaml"]


def test_a_failed_rename_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "launcher.json"
    write_json_atomic(path, {"k": 1})

    def fail(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", fail)
    try:
        write_json_atomic(path, {"k": 2})
    except OSError:
        pass
    assert json.loads(path.read_text(encoding="utf-8")) == {"k": 1}
    # the temporary is this process's own, beside the file
    assert (tmp_path / f".launcher.json.{os.getpid()}.tmp").exists()


def test_json_allows_nan_for_internal_status_files(tmp_path):
    path = tmp_path / "coordinator.json"
    write_json_atomic(path, {"max_wall_s": math.inf, "lag_s": math.nan, "n": 3})
    back = json.loads(path.read_text(encoding="utf-8"))
    assert back["n"] == 3 and back["max_wall_s"] == math.inf and math.isnan(back["lag_s"])
