"""What the recorder derives from the stream: complete steps with true gaps, and events.

* ``Steps`` gathers the ``/state`` records of each step k; once every vehicle's state of k is in,
  it gives the step with each vehicle's true leader and bumper gap (``true_leaders`` on the true
  positions, as the coordinator and the in-process engine compute them).
* ``EventDeriver`` turns the stream into events (``testbed.bus.messages.Event`` kinds):
  ``fallback_sensor`` / ``fallback_v2x`` when a vehicle's controller input goes from V2X (or fused)
  to its sensor and back; ``controller_fallback`` / ``controller_resume`` when a controller's
  degraded-mode flag (``registry.fallback_keys()``: CACC on its ACC law, Ploeg degraded, without
  fresh V2X from the predecessor) goes to 1 and back to 0; ``burst_start`` / ``burst_end`` when a link's delivered sequence numbers
  jump (the first lost beacon's generation time starts the burst, the next delivered one ends it;
  a beacon overtaken by a later one shows as a burst that the late one does not undo);
  ``collision`` the first step a vehicle's true gap is <= 0.
"""

from __future__ import annotations

import math
import time

from testbed.bus.messages import Event, encode_event
from testbed.common.result import true_leaders
from testbed.config.scenario import time_at, vehicle_specs
from testbed.record.topics import Record, ns
from vehicles import registry
from vehicles.kinematics import KinState

V2X_SOURCES = ("v2x", "fused")


class Steps:
    """Collects states per step k; ``add`` returns the completed steps (in order) as they complete."""

    def __init__(self, scenario) -> None:
        self.specs = vehicle_specs(scenario)
        self.ids = [v.id for v in self.specs]
        self.known = frozenset(self.ids)
        self.pending: dict[int, dict[str, dict]] = {}
        self.next_k = 0

    def add(self, state: dict) -> list[tuple[int, dict[str, dict], dict]]:
        """``state``: a decoded ``/state`` message. Returns [(k, states by id, leaders by id)]."""
        k = state["k"]
        if k < self.next_k:
            return []
        self.pending.setdefault(k, {})[state["vehicle"]] = state
        done = []
        while len(self.pending.get(self.next_k, ())) == len(self.ids):
            k_done = self.next_k
            states = self.pending.pop(k_done)
            snap = {vid: KinState(st["position_m"], st["speed_mps"], 0.0) for vid, st in states.items()}
            done.append((k_done, states, true_leaders(self.specs, snap)))
            self.next_k += 1
        return done


class EventDeriver:
    """``consume(record)`` returns the ``/events`` records it derives from that record."""

    def __init__(self, scenario) -> None:
        self.dt = scenario.step_s
        self.n_steps = scenario.n_steps  # a sender's own beacons are numbered by step: 0..n_steps
        self.steps = Steps(scenario)
        self.source: dict[str, str] = {}
        self.max_seq: dict[tuple[str, str], int] = {}
        self.collided: set[str] = set()
        self.fallback_keys = registry.fallback_keys()
        self.degraded: dict[str, bool] = {}

    def _event(self, kind: str, t_s: float, subject: str, detail: str) -> Record:
        return Record("/events", "v2x.Event", ns(t_s), encode_event(Event(kind, t_s, time.time(), subject, detail)))

    def consume(self, r: Record) -> list[Record]:
        if r.topic.startswith("/state/"):
            return self._state(r.obj())
        if r.topic.startswith("/rx/"):
            return self._rx(r.obj())
        return []

    def _state(self, st: dict) -> list[Record]:
        out = []
        vid, src, k = st.get("vehicle"), st.get("source"), st.get("k")
        if vid not in self.steps.known or not isinstance(k, int) or isinstance(k, bool) or k < 0:
            return out  # a forged or foreign state (recorded as it came, but no events from it)
        prev = self.source.get(vid)
        if prev in V2X_SOURCES and src == "sensor":
            out.append(self._event("fallback_sensor", st["t_s"], vid, f"controller input {prev} -> sensor"))
        elif prev == "sensor" and src in V2X_SOURCES:
            out.append(self._event("fallback_v2x", st["t_s"], vid, f"controller input sensor -> {src}"))
        self.source[vid] = src
        if self.fallback_keys:
            internals = st.get("internals") or {}
            now = any(internals.get(key) == 1.0 for key in self.fallback_keys)
            if now != self.degraded.get(vid, False):
                kind = "controller_fallback" if now else "controller_resume"
                out.append(self._event(kind, st["t_s"], vid, "no fresh V2X from the predecessor" if now
                                       else "fresh V2X from the predecessor again"))
            self.degraded[vid] = now
        for k, _states, leaders in self.steps.add(st):
            for who, (ahead, gap, _) in leaders.items():
                if ahead is not None and gap <= 0 and who not in self.collided:
                    self.collided.add(who)
                    out.append(self._event("collision", time_at(k, self.dt), who,
                                           f"true gap {gap:.3f} m to {ahead}"))
        return out

    def _rx(self, m: dict) -> list[Record]:
        link = (m["sender"], m["receiver"])
        seq = m["beacon"]["seq"]
        if not 0 <= seq <= self.n_steps:  # not in the sender's sequence (a flood copy, a forgery): no loss count
            return []
        last = self.max_seq.get(link)
        if last is not None and seq <= last:
            return []
        self.max_seq[link] = seq
        if last is None or seq == last + 1:
            return []
        lost = seq - last - 1
        name = f"{link[0]}->{link[1]}"
        return [self._event("burst_start", time_at(last + 1, self.dt), name,
                            f"{lost} beacon{'s' if lost > 1 else ''} lost (seq {last + 1}..{seq - 1})"),
                self._event("burst_end", m["t_s"], name, f"seq {seq} delivered after {lost} lost")]


def finite(x) -> float:
    return float(x) if x is not None and math.isfinite(float(x)) else math.nan
