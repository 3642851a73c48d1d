"""A scripted vehicle: a piecewise speed profile of holds and constant-acceleration ramps."""

from __future__ import annotations

from typing import Annotated, Literal


from vehicles._config import Ge, Gt, Le, params


@params
class Ramp:
    """From ``start_s`` on, change speed at ``accel_mps2`` (magnitude) until ``target_mps``, then hold."""

    start_s: Annotated[float, Ge(0)]
    target_mps: Annotated[float, Ge(0), Le(100)]
    accel_mps2: Annotated[float, Gt(0), Le(20)]


@params
class ScriptedParams:
    """A vehicle that follows ``profile`` from its initial speed, ignoring everything around it."""

    model: Literal["scripted"] = "scripted"
    profile: tuple[Ramp, ...] = ()

    def __post_init__(self) -> None:
        starts = [r.start_s for r in self.profile]
        if starts != sorted(starts):
            raise ValueError("profile: ramps must be in order of start_s")


def scripted_speed_mps(t_s: float, initial_speed_mps: float, profile: tuple[Ramp, ...]) -> float:
    """Speed at ``t_s``: start at the initial speed; each ramp moves toward its target at its
    acceleration from its start time until the target is reached or the next ramp starts."""
    speed = initial_speed_mps
    for i, ramp in enumerate(profile):
        if t_s <= ramp.start_s:
            break
        end_s = profile[i + 1].start_s if i + 1 < len(profile) else float("inf")
        elapsed = min(t_s, end_s) - ramp.start_s
        delta = ramp.target_mps - speed
        change = ramp.accel_mps2 * elapsed
        speed = ramp.target_mps if abs(delta) <= change else speed + (change if delta > 0 else -change)
    return speed
