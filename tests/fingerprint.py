"""Fingerprints of every built-in scenario's outputs in every engine, to prove a refactor changes no number.

``fingerprints.json`` (beside this file) holds, per built-in scenario, the SHA-256 of its
``trajectories.csv``, of its ``metrics.json`` without ``timing`` and ``mode`` (and the launcher's ``processes`` and ``faults``), and (in-process and
batch) of its controller internals, as the engines gave them when the file was written.
the controller internals include which term bound each decision. ``tests/e2e/test_fingerprints.py`` recomputes them in the in-process, batch and lockstep engines
and compares. Regenerate only for a change that is meant to change numbers, and say so in its
commit: ``python tests/fingerprint.py --write``.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FILE = HERE / "fingerprints.json"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def metrics_sha(metrics: dict) -> str:
    kept = {k: v for k, v in metrics.items() if k not in ("timing", "mode", "processes", "faults")}
    return _sha(json.dumps(kept, sort_keys=True, allow_nan=False).encode())


def trajectories_sha(result) -> str:
    from testbed.common.rundir import write_trajectories

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.csv"
        write_trajectories(result, path)
        return _sha(path.read_bytes())


# The internals recorded when this file was first written (IADM's and IDM's). Every built-in's
# internals are recorded for every vehicle (NaN where its model is not the vehicle's), so a column
# of a model registered since counts only where it holds a number: a new model moves no old entry.
V1_KEYS = ("s_fgap_m", "s_safe_m", "s_net_m", "fspeed_mps", "v_acc_mps", "v_dec_mps", "a_comf_mps2",
           "b_comf_mps2")


def _counted(key: str, values) -> bool:
    return key in V1_KEYS or any(x == x for x in values)


def internals_sha(result) -> str:
    rows = {vid: {"bound": [str(b) for b in tr.bound],
                  **{k: [repr(float(x)) for x in list(v)] for k, v in sorted(tr.internals.items())
                     if _counted(k, v)}}
            for vid, tr in result.traces.items()}
    return _sha(json.dumps(rows, sort_keys=True).encode())


def of_result(result) -> dict:
    from testbed.common.metrics import compute_metrics

    return {"trajectories": trajectories_sha(result), "metrics": metrics_sha(compute_metrics(result)),
            "internals": internals_sha(result)}


def of_run_dir(run_dir: Path) -> dict:
    return {"trajectories": _sha((run_dir / "trajectories.csv").read_bytes()),
            "metrics": metrics_sha(json.loads((run_dir / "metrics.json").read_text(encoding="utf-8")))}


def compute(name: str) -> dict[str, dict]:
    """The fingerprints of built-in scenario ``name`` in the in-process and batch engines."""
    from testbed.engines.batch import run_batch, unbatchable
    from testbed.engines.inprocess import run_inprocess
    from testbed.config.scenario import load_scenario

    s = load_scenario(name)
    out = {"inprocess": of_result(run_inprocess(s))}
    if unbatchable(s) is None:  # attackers and detection: the batch engine refuses them (in process only)
        out["batch"] = of_result(run_batch([s])[0])
    return out


def main(argv: list[str]) -> int:
    from testbed.config.scenario import builtin_names

    if argv != ["--write"]:
        print(__doc__)
        return 2
    out = {name: compute(name) for name in builtin_names()}
    FILE.write_text(json.dumps(out, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {FILE}: {len(out)} scenarios")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
