"""Shared pieces of the benchmarks: the machine description, JSON results, the single-lane scenario,
a periodic sampler in a thread (``Sampler``) and one of the resident memory of a run's child
processes.

Pure helpers: no benchmark runs here. Every figure a benchmark writes goes through ``write_result``,
which stamps it with ``machine()`` (CPU, cores, RAM, OS, Python, package versions, git commit) so a
number is never separated from where it was measured.
"""

from __future__ import annotations

import abc
import json
import math
import os
import platform
import subprocess
import sys
import threading
import time
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
PACKAGES = ("numpy", "eclipse-zenoh", "rerun-sdk", "pydantic", "eclipse-sumo", "libsumo")


# ---------------------------------------------------------------- machine description
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _ram_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _version(pkg: str) -> str | None:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def machine() -> dict:
    """Where a figure was measured: hardware, OS, interpreter, package versions, code version."""
    dirty = _git("status", "--porcelain", "--untracked-files=no")
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "ram_gib": _ram_gib(),
        "os": f"{platform.system()} {platform.release()}",
        "distro": _distro(),
        "python": platform.python_version(),
        "versions": {pkg: _version(pkg) for pkg in PACKAGES},
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(dirty) if dirty is not None else None,
        "load_avg_1_5_15": load,
    }


def _distro() -> str | None:
    try:
        for line in Path("/etc/os-release").read_text().splitlines():
            if line.startswith("PRETTY_NAME="):
                return line.split("=", 1)[1].strip('"')
    except OSError:
        pass
    return None


# ---------------------------------------------------------------- results
def _clean(x):
    """JSON-safe: NaN/inf become None (a figure that could not be measured)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def write_result(out_dir: Path, name: str, *, quick: bool, figures: dict, goals: dict, wall_s: float,
                 notes: list[str] = ()) -> Path:
    """Write ``<out_dir>/<name>.json``: figures, goals, the machine, and how it was run."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = {
        "benchmark": name, "quick": quick, "written_unix_s": time.time(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "wall_s": wall_s,
        "figures": figures, "goals": goals, "notes": list(notes), "machine": machine(),
        "argv": sys.argv,
    }
    path = out_dir / f"{name}.json"
    from testbed.common.rundir import write_text_atomic

    write_text_atomic(path, json.dumps(_clean(data), indent=2) + "\n")
    return path


def goal(description: str, figure: str, target: float, *, higher_is_better: bool, value: float | None) -> dict:
    """One goal of issue #8 beside the figure it is judged on (met: None when not measured)."""
    met = None if value is None else (value >= target if higher_is_better else value <= target)
    return {"goal": description, "figure": figure, "target": target, "value": value, "met": met,
            "higher_is_better": higher_is_better}


# ---------------------------------------------------------------- the single-lane scenario
LENGTH_M = 5.0
SPEED_MPS = 15.0
LEAD_PROFILE = [  # the paper-platoon lead: 15 -> 25 -> 15 -> 20 m/s
    {"start_s": 20, "target_mps": 25, "accel_mps2": 0.5},
    {"start_s": 80, "target_mps": 15, "accel_mps2": 0.5},
    {"start_s": 130, "target_mps": 20, "accel_mps2": 0.5},
]
IADM_GAP_M = 15.0  # paper-platoon's spacing (20 m fronts, 5 m cars)


def idm_equilibrium_gap_m(speed_mps: float, p) -> float:
    """IDM (eq. 32) at rest relative to an equal-speed leader: 1 - (v/v0)^delta = (s_safe/s)^2."""
    s_safe = p.standstill_gap_m + max(0.0, speed_mps * p.time_headway_s)
    free = 1.0 - (speed_mps / p.free_flow_speed_mps) ** p.accel_exponent
    return s_safe / math.sqrt(free)


def lane_raw(n: int, *, model: str = "idm", connected: bool = True, duration_s: float = 200.0,
             step_s: float = 0.1, seed: int = 0, name: str | None = None) -> dict:
    """A single lane: a scripted lead (the paper's profile) and ``n - 1`` followers of ``model``,
    all at 15 m/s, spaced at the followers' equilibrium (IDM) or paper-platoon's 20 m (IADM)."""
    from vehicles.idm import IDMParams

    if n < 1:
        raise ValueError("n must be >= 1")
    gap = idm_equilibrium_gap_m(SPEED_MPS, IDMParams()) if model == "idm" else IADM_GAP_M
    spacing = gap + LENGTH_M
    controller = {"model": model, "max_accel_mps2": 1.5, "max_decel_mps2": 1.5, "free_flow_speed_mps": 25.0}
    vehicles = [{
        "id": "lead", "role": "scripted", "connected": connected, "length_m": LENGTH_M,
        "initial_position_m": round((n - 1) * spacing, 6), "initial_speed_mps": SPEED_MPS,
        "controller": {"model": "scripted", "profile": LEAD_PROFILE},
        **({} if connected else {"v2x": None}),
    }]
    for i in range(1, n):
        vehicles.append({
            "id": f"v{i}", "role": "cav", "connected": connected, "length_m": LENGTH_M,
            "initial_position_m": round((n - 1 - i) * spacing, 6), "initial_speed_mps": SPEED_MPS,
            "controller": dict(controller), "sensor": {"range_m": 150.0},
            **({"v2x": {"range_m": 300.0, "timeout_s": 0.5, "extrapolation": "constant_speed"}}
               if connected else {"v2x": None}),
        })
    return {
        "name": name or f"lane-{model}-{n}{'' if connected else '-nov2x'}",
        "description": f"bench: single lane, scripted lead + {n - 1} {model} followers",
        "seed": seed, "step_s": step_s, "duration_s": duration_s, "vehicles": vehicles,
        "metrics": {"platoon": [v["id"] for v in vehicles[1:]] or None},
    }


def lane_scenario(n: int, **kw):
    """``lane_raw`` validated by the scenario model (testbed.config.scenario), as a ``Scenario``."""
    from testbed.config.scenario import scenario_from_raw

    raw = lane_raw(n, **kw)
    if n == 1:
        raw.pop("metrics")
    return scenario_from_raw(raw)


def spacing_m(model: str = "idm") -> float:
    from vehicles.idm import IDMParams

    return (idm_equilibrium_gap_m(SPEED_MPS, IDMParams()) if model == "idm" else IADM_GAP_M) + LENGTH_M


# ---------------------------------------------------------------- process memory
def _rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def _mem_kib(pid: int) -> dict[str, int] | None:
    """VmRSS, PSS and USS of ``pid`` in KiB (``/proc/PID/smaps_rollup``): RSS counts every shared page
    (the interpreter, zenoh's and numpy's libraries) in full in each process; PSS shares them out
    among the processes that map them; USS (private clean + dirty) is what this process alone holds,
    the memory one more vehicle really costs."""
    rss = _rss_kib(pid)
    if rss is None:
        return None
    out = {"rss": rss}
    try:
        lines = Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
        fields = dict(line.split(":", 1) for line in lines if line[:1].isupper())  # not the address line
        kib = lambda key: int(fields[key].split()[0])  # noqa: E731
        out["pss"] = kib("Pss")
        out["uss"] = kib("Private_Clean") + kib("Private_Dirty")
    except (OSError, ValueError, KeyError):
        pass
    return out


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def procs_of_run(run_id: str) -> dict[int, str]:
    """pid -> process name ('channel', 'coordinator', or the vehicle id) of a run's children."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        argv = _cmdline(int(entry))
        if run_id not in argv or "testbed" not in argv:
            continue
        i = argv.index("testbed")
        role = argv[i + 1] if i + 1 < len(argv) else "?"
        if role == "vehicle" and "--id" in argv:
            role = f"vehicle:{argv[argv.index('--id') + 1]}"
        out[int(entry)] = role
    return out


class Sampler(abc.ABC):
    """Calls ``sample()`` in a daemon thread while entered (``with``): once at ``__enter__``, then
    ``every_s`` after the end of each (a wait on the stop event, which ``__exit__`` sets, so it ends
    the wait at once); ``__exit__`` then waits up to 5 s for a sample under way."""

    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @abc.abstractmethod
    def sample(self) -> None:
        """One sample, taken in the sampler's thread."""

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.every_s)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class RssSampler(Sampler):
    """Samples VmRSS, PSS and USS (``_mem_kib``) of every process of run ``run_id`` every ``every_s``
    in a thread; keeps the peak of each per process (``peak_kib``: VmRSS; ``peak_pss_kib``,
    ``peak_uss_kib``)."""

    def __init__(self, run_id: str, every_s: float = 1.0) -> None:
        super().__init__(every_s)
        self.run_id = run_id
        self.peak_kib: dict[str, int] = {}
        self.peak_pss_kib: dict[str, int] = {}
        self.peak_uss_kib: dict[str, int] = {}

    def sample(self) -> None:
        for pid, name in procs_of_run(self.run_id).items():
            mem = _mem_kib(pid)
            if mem is None:
                continue
            for key, peaks in (("rss", self.peak_kib), ("pss", self.peak_pss_kib), ("uss", self.peak_uss_kib)):
                if key in mem and mem[key] > peaks.get(name, 0):
                    peaks[name] = mem[key]

    def summary(self) -> dict:
        veh = sorted(v for k, v in self.peak_kib.items() if k.startswith("vehicle:"))
        mib = lambda kib: round(kib / 1024, 1)  # noqa: E731

        def median(peaks: dict[str, int]):
            values = sorted(v for k, v in peaks.items() if k.startswith("vehicle:"))
            return mib(values[len(values) // 2]) if values else None

        return {
            "vehicle_rss_mib_median": mib(veh[len(veh) // 2]) if veh else None,
            "vehicle_rss_mib_max": mib(veh[-1]) if veh else None,
            "vehicle_pss_mib_median": median(self.peak_pss_kib),  # the vehicles' share of shared pages
            "vehicle_uss_mib_median": median(self.peak_uss_kib),  # what one more vehicle costs
            "vehicle_processes_sampled": len(veh),
            "channel_rss_mib": mib(self.peak_kib["channel"]) if "channel" in self.peak_kib else None,
            "coordinator_rss_mib": mib(self.peak_kib["coordinator"]) if "coordinator" in self.peak_kib else None,
            "total_rss_mib": mib(sum(self.peak_kib.values())) if self.peak_kib else None,
        }

