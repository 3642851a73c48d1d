"""A full output disk (issue #19): a clear error naming the path and the free space, never a
traceback; once there is space again, ``testbed recover`` makes the recording readable.

The disk is a 3 MiB tmpfs in a mount namespace of this test's own (``unshare --mount``, as root,
as .ci/run runs), 2 MiB of it taken by a filler file; the run fills the rest. The checks run inside
the namespace (the tmpfs goes with it) and print what the test asserts.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.faults  # run by .ci/run (pytest -m faults), not in the default suite

SCRIPT = textwrap.dedent("""
    set -u
    D="$1"; PY="$2"
    mount -t tmpfs -o size=3m tmpfs "$D" || exit 99
    head -c 2097152 /dev/zero > "$D/filler"
    "$PY" -m testbed run paper-platoon --mode lockstep --rerun none --out "$D/run" > "$D/../run.out" 2>&1
    echo "run-rc=$?"
    rm "$D/filler"
    "$PY" -m testbed recover "$D/run" > "$D/../recover.out" 2>&1
    echo "recover-rc=$?"
    "$PY" -c "from mcap.reader import make_reader; print('summary', make_reader(open('$D/run/run.mcap', 'rb')).get_summary() is not None)"
    echo "--- run"; cat "$D/../run.out"; echo "--- recover"; cat "$D/../recover.out"
""")


def test_a_full_disk_is_a_clear_error_and_the_recording_is_recovered_afterwards(tmp_path):
    if shutil.which("unshare") is None:
        pytest.fail("this test needs unshare (util-linux) and root to mount a tmpfs")
    disk = tmp_path / "disk"
    disk.mkdir()
    p = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", SCRIPT, "sh", str(disk),
                        sys.executable], capture_output=True, text=True, timeout=600)
    out = p.stdout
    assert p.returncode != 99 and "run-rc=" in out, f"could not mount a tmpfs here (root needed): {p.stderr}{out}"
    run_out = out.split("--- run")[1].split("--- recover")[0]
    assert "run-rc=1" in out, out
    assert "no space left on the device writing" in run_out and "MiB free of 3.0 MiB" in run_out, run_out
    assert "Traceback" not in run_out, run_out
    assert "recover-rc=0" in out and "summary True" in out, out
    recover_out = out.split("--- recover")[1]
    assert "rewritten with one from the" in recover_out and "complete: false" in recover_out, recover_out
