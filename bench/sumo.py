"""Eclipse SUMO on the benchmarks' single lane: the same N vehicles, IDM, 0.1 s steps.

Built in a temp dir from plain XML (``netconvert`` from one straight edge), no network. Two ways to
run it, both timed by the wall clock:

* ``run_binary``: the plain ``sumo`` binary as a subprocess (``--no-step-log --duration-log.disable``);
  its start-up (loading the net and routes, a run that ends at the first step) is timed separately
  and subtracted;
* ``run_libsumo``: SUMO as a library in this process, stepped with ``simulationStep()``; the
  vehicles on the road are counted every step, so the vehicle-step count is measured, not assumed.

Both use the same vehicle type as our IDM (``vehicles/idm.py`` defaults: a = b = 1.5 m/s2,
s0 = 2 m, T = 0.1 s, delta = 4, v0 = 25 m/s, 5 m cars) at the same equilibrium spacing. The lead
drives freely up to 20 m/s instead of our scripted profile (the plain binary has no script input);
the work per vehicle-step is the same car-following update.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from pathlib import Path

from bench.common import LENGTH_M, SPEED_MPS, spacing_m


def available() -> str | None:
    """SUMO_HOME of the installed ``eclipse-sumo`` wheel, or None (``pip install -e '.[bench]'``)."""
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        return None
    home = getattr(sumo, "SUMO_HOME", None)
    return home if home and (Path(home) / "bin" / "sumo").exists() else None


def _env(home: str) -> dict:
    return dict(os.environ, SUMO_HOME=home)


def write_lane(folder: Path, home: str, *, length_m: float, speed_mps: float = 40.0) -> Path:
    """``lane.net.xml`` in ``folder``: one straight single-lane edge ``e`` of ``length_m`` (netconvert)."""
    (folder / "lane.nod.xml").write_text(
        f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{length_m:.1f}" y="0"/></nodes>\n')
    (folder / "lane.edg.xml").write_text(
        f'<edges><edge id="e" from="a" to="b" numLanes="1" speed="{speed_mps:g}"/></edges>\n')
    subprocess.run([str(Path(home) / "bin" / "netconvert"), "--node-files", "lane.nod.xml",
                    "--edge-files", "lane.edg.xml", "-o", "lane.net.xml", "--no-turnarounds", "true",
                    "--no-warnings", "true"],
                   cwd=folder, env=_env(home), check=True, capture_output=True, timeout=120)
    return folder / "lane.net.xml"


def build(n: int, folder: Path, home: str, *, duration_s: float, step_s: float) -> Path:
    """Net, routes and a .sumocfg for ``n`` vehicles on one lane; returns the config path."""
    from vehicles.idm import IDMParams

    p = IDMParams()
    spacing = spacing_m("idm")
    length = (n - 1) * spacing + 25.0 * duration_s + 1000.0  # nobody reaches the end
    write_lane(folder, home, length_m=length)
    common = (f'carFollowModel="IDM" accel="{p.max_accel_mps2}" decel="{p.max_decel_mps2}" '
              f'emergencyDecel="9" tau="{p.time_headway_s}" minGap="{p.standstill_gap_m}" '
              f'delta="{p.accel_exponent}" length="{LENGTH_M}" speedFactor="1" speedDev="0" sigma="0"')
    lines = ['<routes>',
             f'  <vType id="idm" {common} maxSpeed="{p.free_flow_speed_mps}"/>',
             f'  <vType id="lead" {common} maxSpeed="20"/>',
             '  <route id="r" edges="e"/>']
    for i in range(n):  # the lead first (front-most), followers behind it at equilibrium spacing
        pos = (n - 1 - i) * spacing + LENGTH_M
        vid, vtype = ("lead", "lead") if i == 0 else (f"v{i}", "idm")
        lines.append(f'  <vehicle id="{vid}" type="{vtype}" route="r" depart="0" departPos="{pos:.4f}" '
                     f'departSpeed="{SPEED_MPS}" departLane="0" insertionChecks="none"/>')
    lines.append('</routes>')
    (folder / "lane.rou.xml").write_text("\n".join(lines) + "\n")
    (folder / "lane.sumocfg").write_text(f"""<configuration>
  <input><net-file value="lane.net.xml"/><route-files value="lane.rou.xml"/></input>
  <time><begin value="0"/><end value="{duration_s:g}"/><step-length value="{step_s:g}"/></time>
  <processing><time-to-teleport value="-1"/><collision.action value="warn"/></processing>
  <report><no-step-log value="true"/><duration-log.disable value="true"/><no-warnings value="true"/></report>
</configuration>
""")
    return folder / "lane.sumocfg"


def _time_binary(home: str, cfg: Path, end_s: float) -> float:
    started = time.perf_counter()
    subprocess.run([str(Path(home) / "bin" / "sumo"), "-c", cfg.name, "--end", f"{end_s:g}"],
                   cwd=cfg.parent, env=_env(home), check=True, capture_output=True, timeout=1800)
    return time.perf_counter() - started


def run_binary(n: int, *, duration_s: float, step_s: float = 0.1, repeats: int = 1) -> dict:
    """The plain ``sumo`` binary: best of ``repeats`` wall times, start-up (a 1-step run) subtracted."""
    home = available()
    if home is None:
        return {"available": False}
    with tempfile.TemporaryDirectory(prefix="bench-sumo-") as tmp:
        cfg = build(n, Path(tmp), home, duration_s=duration_s, step_s=step_s)
        startup = min(_time_binary(home, cfg, step_s) for _ in range(repeats))
        wall = min(_time_binary(home, cfg, duration_s) for _ in range(repeats))
        own = _self_reported(home, cfg)
    steps = int(round(duration_s / step_s))
    loop = wall - startup
    # Where the run is mostly start-up, wall - start-up is within the noise: use SUMO's own figure.
    # SUMO prints no UPS when its loop took under a millisecond (a quick run of 4 vehicles): then the
    # wall clock with start-up is the only figure left (a lower bound).
    reliable = loop > 0.5 * startup
    ups = own.get("ups")
    if reliable:
        per_s, source = n * steps / loop, "wall clock - start-up"
    elif isinstance(ups, float) and ups > 0:
        per_s, source = ups, "SUMO's own UPS (run mostly start-up)"
    else:
        per_s, source = n * steps / wall, "wall clock with start-up (run mostly start-up, SUMO printed no UPS)"
    return {"available": True, "n": n, "steps": steps, "wall_s": wall, "startup_s": startup, "loop_s": loop,
            "vehicle_steps": n * steps, "vehicle_steps_per_s": per_s,
            "figure_from": source,
            "vehicle_steps_per_s_incl_startup": n * steps / wall, "self_reported": own}


def _self_reported(home: str, cfg: Path) -> dict:
    """SUMO's own performance log (``--duration-log.statistics``): UPS = vehicle updates per second of
    the simulation loop alone, and the vehicles inserted and still running at the end."""
    out = subprocess.run([str(Path(home) / "bin" / "sumo"), "-c", cfg.name, "--duration-log.disable", "false",
                          "--duration-log.statistics", "true"],
                         cwd=cfg.parent, env=_env(home), capture_output=True, text=True, timeout=1800,
                         check=False).stdout
    got = {}
    for key, name in ((" UPS:", "ups"), (" Duration:", "duration"), (" Inserted:", "inserted"),
                      (" Running:", "running")):
        line = next((ln for ln in out.splitlines() if ln.startswith(key)), None)
        if line is not None:
            val = line.split(":", 1)[1].strip()
            try:
                got[name] = float(val[:-1]) if val.endswith("s") and name == "duration" else float(val)
            except ValueError:
                got[name] = val
    if "duration" in got:
        got["duration_s"] = got.pop("duration")
    return got


def run_libsumo(n: int, *, duration_s: float, step_s: float = 0.1) -> dict:
    """SUMO as a library (``libsumo``), stepped from Python; vehicles counted every step."""
    home = available()
    try:
        import libsumo
    except ImportError:
        return {"available": False}
    if home is None:
        return {"available": False}
    steps = int(round(duration_s / step_s))
    with tempfile.TemporaryDirectory(prefix="bench-libsumo-") as tmp:
        cfg = build(n, Path(tmp), home, duration_s=duration_s, step_s=step_s)
        old = os.getcwd()
        os.chdir(tmp)
        try:
            started = time.perf_counter()
            libsumo.start(["sumo", "-c", cfg.name])
            startup = time.perf_counter() - started
            counted = 0
            t_loop = time.perf_counter()
            for _ in range(steps):
                libsumo.simulationStep()
                counted += libsumo.vehicle.getIDCount()
            loop = time.perf_counter() - t_loop
            libsumo.close()
        finally:
            os.chdir(old)
    return {"available": True, "n": n, "steps": steps, "startup_s": startup, "loop_s": loop,
            "vehicle_steps": counted, "vehicle_steps_per_s": counted / loop if loop > 0 else None}
