"""SUMO's own ACC and CACC on a scenario's platoon, through libsumo: the reference trajectories.

``sumo_platoon(scenario, "ACC" | "CACC", tau_s)`` builds the single lane of ``bench/sumo.py``,
inserts the scenario's vehicles at their exact initial front-bumper positions and speeds, drives
the scripted vehicle along its profile (``vehicle.setSpeed`` with speed mode 0 before every step:
its speed at t_{k+1} is ``scripted_speed_mps(t_{k+1})``, as in ``vehicles/vehicle.py``), lets
every other vehicle follow with SUMO's ``carFollowModel`` at SUMO's default parameters except
``tau`` (and whatever ``params`` sets), and returns per vehicle the samples t_k = k step_s,
k = 0..N. Deterministic: sigma 0, speedDev 0, speedFactor 1, no insertion checks.

Matching our engines:

* step length = action step length = the scenario's ``step_s``;
* positions: ``integration="ballistic"`` (SUMO ``--step-method.ballistic``: x += (v + v') dt / 2,
  our default) or ``"semi_implicit"`` (SUMO's default "Euler" update, which moves by the *new*
  speed: x += v' dt). Our ``euler`` (x += v dt) has no SUMO counterpart and is refused;
* ``accel_mps2`` is the decision at t_k, (v_{k+1} - v_k) / dt, as ``testbed.common.result.record``
  writes it (one extra SUMO step gives the last one);
* with ``model="CACC"`` the scripted vehicle's vType is CACC too: SUMO's CACC runs its CACC law
  only behind a CACC predecessor (``speedGapControl``: otherwise it runs the ACC law), and the
  scripted vehicle is connected in ``paper-platoon``. ``leader_model`` overrides it.

Not shipped (``bench/`` is not in the wheel): libsumo is in the ``bench`` extra only.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from bench.sumo import available, write_lane
from testbed.config.scenario import Scenario, time_at, vehicle_specs
from vehicles.scripted import scripted_speed_mps

MODELS = ("ACC", "CACC")
INTEGRATIONS = {"ballistic": "true", "semi_implicit": "false"}  # ours -> SUMO --step-method.ballistic
OFFSET_M = 10.0  # every vehicle is inserted OFFSET_M further down the lane (its tail on the lane)
LANE_SPEED_MPS = 40.0  # the lane's limit; the followers' desired speed is their vType maxSpeed
DEFAULT_DESIRED_SPEED_MPS = 25.0  # used when a follower's controller has no free_flow_speed_mps


def _attrs(values: dict) -> str:
    return " ".join(f'{k}="{v:.17g}"' if isinstance(v, float) else f'{k}="{v}"' for k, v in values.items())


def _desired_speed_mps(controller) -> float:
    return float(getattr(controller, "free_flow_speed_mps", DEFAULT_DESIRED_SPEED_MPS))


def write_routes(s: Scenario, folder: Path, model: str, tau_s: float, params: dict | None,
                 leader_model: str | None = None, step_s: float | None = None) -> Path:
    """``platoon.rou.xml``: one vType per vehicle (its length and desired speed), SUMO's ``model``,
    deciding every ``step_s`` (the scenario's by default)."""
    specs = vehicle_specs(s)
    lines = ["<routes>", '  <route id="r" edges="e"/>']
    for v in specs:
        scripted = v.role == "scripted"
        attrs = {
            "id": f"t_{v.id}", "carFollowModel": (leader_model or model) if scripted else model,
            "tau": float(tau_s), "length": float(v.length_m), "actionStepLength": float(step_s or s.step_s),
            "sigma": 0.0, "speedFactor": 1.0, "speedDev": 0.0,
            "maxSpeed": LANE_SPEED_MPS if scripted else _desired_speed_mps(v.controller),
        }
        attrs.update(params or {})
        lines.append(f"  <vType {_attrs(attrs)}/>")
    for v in sorted(specs, key=lambda v: -v.initial_position_m):  # front-most first
        lines.append(
            f'  <vehicle id="{v.id}" type="t_{v.id}" route="r" depart="0" departLane="0" '
            f'departPos="{v.initial_position_m + OFFSET_M:.17g}" departSpeed="{v.initial_speed_mps:.17g}" '
            f'insertionChecks="none"/>')
    lines.append("</routes>")
    path = folder / "platoon.rou.xml"
    path.write_text("\n".join(lines) + "\n")
    return path


def sumo_platoon(s: Scenario, model: str, tau_s: float, params: dict | None = None, *,
                 integration: str | None = None, step_s: float | None = None,
                 leader_model: str | None = None) -> dict[str, dict[str, np.ndarray]]:
    """SUMO's ``model`` ("ACC" or "CACC") at time gap ``tau_s`` on ``s``'s vehicles and profile.

    ``params``: extra vType attributes (SUMO names, e.g. ``{"minGap": 2.0}``); ``integration``:
    "ballistic" or "semi_implicit" (default: the scenario's); ``step_s``: another step length (the
    scenario's by default; the profile and duration stay). Returns ``{vehicle id: {"t_s",
    "position_m", "speed_mps", "accel_mps2", "gap_m", "collisions"}}`` (arrays of N + 1 samples;
    positions as in the scenario, front bumpers; ``gap_m`` bumper to bumper to the vehicle ahead in
    the scenario's order, NaN for the front-most; ``collisions`` SUMO's own count per step, the
    same array for every vehicle). Raises RuntimeError without SUMO (``pip install -e '.[bench]'``).
    """
    if model not in MODELS:
        raise ValueError(f"model: {model!r}; allowed: {', '.join(MODELS)}")
    method = integration or s.integration
    if method not in INTEGRATIONS:
        raise ValueError(f"integration: {method!r} has no SUMO counterpart; allowed: {', '.join(INTEGRATIONS)}")
    home = available()
    try:
        import libsumo
    except ImportError:
        libsumo = None
    if home is None or libsumo is None:
        raise RuntimeError("SUMO is not installed: pip install -e '.[bench]' (eclipse-sumo and libsumo)")
    dt = float(step_s or s.step_s)
    n = int(round(s.duration_s / dt))
    specs = vehicle_specs(s)
    order = [v.id for v in sorted(specs, key=lambda v: -v.initial_position_m)]
    scripted = [v for v in specs if v.role == "scripted"]
    if any(v.role == "human" for v in specs):
        raise ValueError("sumo_platoon: human-driven vehicles have no SUMO counterpart here")
    length = {v.id: v.length_m for v in specs}
    span = max(v.initial_position_m for v in specs) + OFFSET_M
    lane_m = span + max(LANE_SPEED_MPS, *(v.initial_speed_mps for v in specs)) * s.duration_s + 1000.0
    with tempfile.TemporaryDirectory(prefix="sumo-platoon-") as tmp:
        folder = Path(tmp)
        net = write_lane(folder, home, length_m=lane_m, speed_mps=LANE_SPEED_MPS)
        routes = write_routes(s, folder, model, tau_s, params, leader_model, dt)
        libsumo.start([
            str(Path(home) / "bin" / "sumo"), "-n", str(net), "-r", str(routes),
            "--begin", "0", "--step-length", f"{dt:.17g}",
            "--default.action-step-length", f"{dt:.17g}",
            "--step-method.ballistic", INTEGRATIONS[method],
            "--time-to-teleport", "-1", "--collision.action", "warn",
            "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
            "--seed", "0",
        ])
        try:
            pos = np.full((n + 2, len(order)), math.nan)
            speed = np.full((n + 2, len(order)), math.nan)
            collisions = np.zeros(n + 2, dtype=int)
            libsumo.simulationStep()  # inserts every vehicle at t = 0 (depart 0)
            for v in scripted:
                libsumo.vehicle.setSpeedMode(v.id, 0)
            for k in range(n + 2):
                for j, vid in enumerate(order):
                    pos[k, j] = libsumo.vehicle.getLanePosition(vid) - OFFSET_M
                    speed[k, j] = libsumo.vehicle.getSpeed(vid)
                if k == n + 1:
                    break
                t_next = time_at(k + 1, dt)
                for v in scripted:
                    libsumo.vehicle.setSpeed(
                        v.id, scripted_speed_mps(t_next, v.initial_speed_mps, v.controller.profile))
                libsumo.simulationStep()
                collisions[k + 1] = libsumo.simulation.getCollidingVehiclesNumber()
        finally:
            libsumo.close()
    t = np.array([time_at(k, dt) for k in range(n + 1)])
    out: dict[str, dict[str, np.ndarray]] = {}
    for j, vid in enumerate(order):
        gap = (pos[:n + 1, j - 1] - length[order[j - 1]] - pos[:n + 1, j]) if j else np.full(n + 1, math.nan)
        out[vid] = {
            "t_s": t, "position_m": pos[:n + 1, j], "speed_mps": speed[:n + 1, j],
            "accel_mps2": (speed[1:, j] - speed[:-1, j]) / dt, "gap_m": gap,
            "collisions": collisions[:n + 1],
        }
    return {vid: out[vid] for vid in (v.id for v in specs)}
