"""A full output disk (issue #19): the recording survives it by itself, and the run says so.

The disk is an 8 MiB tmpfs in a mount namespace of this test's own (``unshare --mount``, as root,
as .ci/run runs), 2.5 MiB of it taken by a filler file and 4 MiB by the recorder's space reserve
(``run.mcap.reserve``, testbed/record/mcap_io.py); the run fills the rest. With the disk still
full, run.mcap opens in the standard MCAP reader (summary, every message readable) without
``testbed recover``; the run exits 1, the recorder saying how many steps of the run it recorded.
The checks run inside the namespace (the tmpfs goes with it) and print what the test asserts.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.faults  # run by .ci/run (pytest -m faults), not in the default suite

CHECK = textwrap.dedent("""
    import json, sys
    from mcap.reader import make_reader
    with open(sys.argv[1], "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        n = sum(1 for _ in reader.iter_messages())
        k = [m.sequence for _s, c, m in reader.iter_messages(topics=["/state/cav4"])]
    print("check=" + json.dumps({"summary": summary is not None, "messages": n,
                                 "counted": summary.statistics.message_count, "cav4_steps": k[-1] + 1 if k else 0,
                                 "cav4_in_order": k == list(range(len(k)))}))
""")

SCRIPT = textwrap.dedent("""
    set -u
    D="$1"; PY="$2"; CHECK="$3"
    mount -t tmpfs -o size=8m tmpfs "$D" || exit 99
    head -c 2621440 /dev/zero > "$D/filler"
    "$PY" -m testbed run paper-platoon --mode lockstep --rerun none --out "$D/run" > "$D/../run.out" 2>&1
    echo "run-rc=$?"
    echo "free-kib=$(df -k --output=avail "$D" | tail -1)"
    "$PY" -c "$CHECK" "$D/run/run.mcap" 2>&1
    echo "reserve-left=$(test -e "$D/run/run.mcap.reserve" && echo yes || echo no)"
    echo "recorder-json=$(cat "$D/run/procs/recorder.json" 2>/dev/null | tr -d '\\n')"
    echo "--- run"; cat "$D/../run.out"; echo "--- recorder"; cat "$D/run/procs/recorder.log"
""")


def test_a_full_disk_leaves_a_standard_mcap_and_says_how_much_was_recorded(tmp_path):
    if shutil.which("unshare") is None:
        pytest.fail("this test needs unshare (util-linux) and root to mount a tmpfs")
    disk = tmp_path / "disk"
    disk.mkdir()
    p = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", SCRIPT, "sh", str(disk),
                        sys.executable, CHECK], capture_output=True, text=True, timeout=600)
    out = p.stdout
    assert p.returncode != 99 and "run-rc=" in out, f"could not mount a tmpfs here (root needed): {p.stderr}{out}"
    run_out = out.split("--- run")[1].split("--- recorder")[0]
    recorder_log = out.split("--- recorder")[1]
    assert "run-rc=1" in out, out  # the recording is not the whole run: the run fails, and says why
    assert "recorder: exited with status 1" in run_out and "Traceback" not in run_out + recorder_log, out
    check = json.loads(out.split("check=")[1].splitlines()[0])  # the standard reader, no recover run
    assert check["summary"] and check["messages"] == check["counted"] > 0 and check["cav4_in_order"], check
    assert "reserve-left=no" in out, out
    full = json.loads(out.split("recorder-json=")[1].splitlines()[0])["disk_full"]
    assert 0 < full["steps_recorded"] < full["steps_seen"] == full["n_steps"] == 2001, full
    assert check["cav4_steps"] >= full["steps_recorded"], (check, full)
    said = f"steps 0..{full['steps_recorded'] - 1} recorded of the 2001 steps run"
    assert said in run_out, run_out  # testbed run prints it (the recover notes)
    assert f"it holds steps 0..{full['steps_recorded'] - 1} of the 2001 steps seen" in recorder_log, recorder_log
    assert "no space left on the device writing" in recorder_log and "MiB free of 8.0 MiB" in recorder_log
    print(out)
