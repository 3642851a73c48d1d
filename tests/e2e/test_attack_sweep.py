"""The built-in attack-detection sweep (scenarios/sweeps/attack-detection.yaml), cut to one attack (chosen by its label),
two controllers and one seed: its report puts detection off and on side by side."""

from __future__ import annotations

import json

from testbed.studies.sweep import run_sweep


def test_attack_sweep_report_shows_detection_off_and_on(tmp_path):
    out = run_sweep("attack-detection", tmp_path / "sw", jobs=1, quiet=True, seeds=1,
                    grid={"attack": ["offset-10"], "controller": ["iadm", "idm"]})
    assert out.status == 0
    report = (out.out / "report.md").read_text()
    assert "## Side by side: `detection`" in report
    head = next(line for line in report.splitlines() if line.startswith("| attack | controller |"))
    for col in ("collision rate detection=False", "collision rate detection=True", "min gap (m) detection=False",
                "min gap (m) detection=True", "time with TTC < 3 s (vehicle-s) detection=True",
                "detection TPR (trust) detection=True", "detection FPR (trust) detection=True"):
        assert col in head
    summary = json.loads((out.out / "summary.json").read_text())
    cells = {(c["labels"]["controller"], c["labels"]["detection"]): c for c in summary["cells"]}
    on, off = cells[("idm", True)], cells[("idm", False)]
    assert on["detection_fpr"]["mean"] == 0.0 and on["detection_tpr"]["mean"] > 0.3
    assert on["time_to_detect_s"]["mean"] == 0.1 and on["time_to_detect_s"]["undetected_runs"] == 0
    assert off["detection_tpr"]["mean"] is None  # nobody detects: no TPR
    assert on["min_gap_m"]["min"] > off["min_gap_m"]["min"] + 2.0  # IDM: 5.7 m vs 2.8 m
    assert on["ttc_below_3s_s"]["mean"] == 0.0 < off["ttc_below_3s_s"]["mean"]
    row = next(line for line in report.splitlines() if line.startswith("| offset-10 | idm |"))
    assert row.count("n/a") == 3  # TPR, FPR, time to detect without detection
