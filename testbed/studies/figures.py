"""The paper's Figs. 4-14 as PNG files, drawn with matplotlib (headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from testbed.common.metrics import jerk_mps3  # noqa: E402
from testbed.common.result import RunResult  # noqa: E402


def _series(r: RunResult, vid: str, what: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(r.times_s)
    tr = r.traces[vid]
    dt = r.scenario.step_s
    if what == "jerk":
        return t[1:], jerk_mps3(np.asarray(tr.accel_mps2), dt)
    if what == "speed_error":
        ref = r.scenario.reference
        return t, np.asarray(r.traces[ref].speed_mps) - np.asarray(tr.speed_mps)
    return t, np.asarray(getattr(tr, what))


LABELS = {"speed_mps": "speed (m/s)", "gap_m": "gap (m)", "accel_mps2": "acceleration (m/s²)",
          "jerk": "jerk (m/s³)", "speed_error": "speed error (m/s)"}


def _panel(ax, r: RunResult, what: str, vehicles: list[str], title: str) -> None:
    for vid in vehicles:
        t, y = _series(r, vid, what)
        ax.plot(t, y, label=vid, lw=1.2)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(LABELS[what])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _save(fig, out: Path, name: str, names: list[str]) -> None:
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    names.append(name)


def paper_figures(runs: dict[str, RunResult], out: Path) -> list[str]:
    """Write fig04..fig14 into ``out``; returns the file names."""
    names: list[str] = []
    ia, idm = runs["iadm"], runs["idm"]
    pa = runs["iadm_perturbation"]
    platoon = ia.scenario.platoon
    everyone = [v.id for v in ia.scenario.vehicles]
    followers = [v for v in platoon if v != ia.scenario.reference]
    single = [
        ("fig04_speed_iadm.png", ia, "speed_mps", everyone, "Fig. 4: speed, IADM"),
        ("fig05_gap_iadm.png", ia, "gap_m", platoon, "Fig. 5: gap, IADM"),
        ("fig06_accel_iadm.png", ia, "accel_mps2", platoon, "Fig. 6: acceleration, IADM"),
        ("fig07_jerk_iadm.png", ia, "jerk", platoon, "Fig. 7: jerk, IADM"),
        ("fig08_speed_perturbation_iadm.png", pa, "speed_mps", everyone,
         "Fig. 8: speed with the disturbance, IADM"),
        ("fig09_speed_error_perturbation_iadm.png", pa, "speed_error", followers,
         "Fig. 9: speed error with the disturbance, IADM"),
        ("fig10_gap_perturbation_iadm.png", pa, "gap_m", platoon, "Fig. 10: gap with the disturbance, IADM"),
        ("fig11_speed_idm.png", idm, "speed_mps", everyone, "Fig. 11: speed, IDM"),
    ]
    for name, r, what, vehicles, title in single:
        fig, ax = plt.subplots(figsize=(8, 4))
        _panel(ax, r, what, vehicles, title)
        _save(fig, out, name, names)
    for name, what, title in (("fig12_speed_error_iadm_idm.png", "speed_error", "Fig. 12: speed error"),
                              ("fig14_jerk_iadm_idm.png", "jerk", "Fig. 14: jerk")):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
        _panel(axes[0], ia, what, followers if what == "speed_error" else platoon, f"{title}, IADM")
        _panel(axes[1], idm, what, followers if what == "speed_error" else platoon, f"{title}, IDM")
        _save(fig, out, name, names)
    first = platoon[0]
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for r, label in ((ia, "IADM"), (idm, "IDM")):
        t = np.asarray(r.times_s)
        tr = r.traces[first]
        axes[0].plot(t, tr.accel_mps2, label=label)
        axes[1].plot(t, tr.gap_m, label=label)
        axes[2].plot(t, np.asarray(tr.leader_speed_mps) - np.asarray(tr.speed_mps), label=label)
    for ax, lab in zip(axes, ("acceleration (m/s²)", "relative gap (m)", "relative speed (m/s)")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_title(f"Fig. 13: first following CAV ({first}), IADM vs IDM", fontsize=10)
    axes[2].set_xlabel("time (s)")
    _save(fig, out, "fig13_first_follower_iadm_idm.png", names)
    return sorted(names)
