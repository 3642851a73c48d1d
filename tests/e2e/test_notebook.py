"""examples/reliability.ipynb runs top to bottom in a real Jupyter kernel (nbclient), so it never rots.

Not skipped when the kernel cannot start: nbclient, nbformat and ipykernel are in the test extra,
and a kernel that does not come up is a failure. The notebook runs in a folder of its own (its
``runs/`` lands there); its Rerun web viewer is checked to be gone once the kernel is shut down.
"""

from __future__ import annotations

import re
import socket
import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[2] / "examples" / "reliability.ipynb"
BUDGET_S = 120.0  # about 30 s on 2 cores (docs/api.md); far above that, the notebook grew


def outputs(nb, kind: str) -> list[dict]:
    return [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs if o.output_type == kind]


def port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
def test_reliability_notebook_runs_top_to_bottom(tmp_path):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")  # stored without outputs
    client = NotebookClient(nb, timeout=180, kernel_name="python3", startup_timeout=60,
                            resources={"metadata": {"path": str(tmp_path)}})
    started = time.perf_counter()
    client.execute()  # raises CellExecutionError on any failing cell, RuntimeError if no kernel starts
    wall_s = time.perf_counter() - started
    assert wall_s < BUDGET_S, f"the notebook took {wall_s:.0f} s"
    assert not outputs(nb, "error")
    figures = [o for o in outputs(nb, "display_data") if "image/png" in o.get("data", {})]
    assert len(figures) == 1  # collisions and min gap against PDR, one figure
    sweeps = list((tmp_path / "runs").glob("sweep-comm-reliability-*"))
    assert len(sweeps) == 1 and (sweeps[0] / "metrics.parquet").is_file()
    runs = list((tmp_path / "runs").glob("paper-perturbation-*"))
    assert len(runs) == 1 and (runs[0] / "run.rrd").is_file()
    text = "".join(o.get("text", "") for o in outputs(nb, "stream"))
    url = re.search(r"Rerun web viewer: (http://127\.0\.0\.1:(\d+)/\S+)", text)
    assert url, text
    assert not port_open(int(url.group(2)))  # the kernel's exit stopped the viewer
