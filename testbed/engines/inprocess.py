"""The in-process engine: one Python process steps every vehicle and every link, deterministically.

Each step k (t_k = k * step_s) has the same phases in every runner (lockstep mirrors them):

1. tx: every connected vehicle broadcasts a beacon of its state at t_k into each of its links;
2. deliver: each link hands the receiver the beacons due by t_k (newest per sender is kept);
3. sense: each vehicle's sensor reads the true snapshot at t_k (the channel process does this in
   the multi-process runners);
4. decide: every vehicle decides v(t_k + dt) on that same snapshot (no half-updated world);
5. integrate: all vehicles move to t_{k+1}.

Decisions are made and recorded for k = 0..N (N = duration / step); the state is integrated N times.
"""

from __future__ import annotations

import bisect
import math
import time
from dataclasses import dataclass

from channel.link import Link
from channel.seeding import Purpose, rng_for
from testbed.common.result import RunResult, VehicleTrace, record, true_leaders
from testbed.config.scenario import Scenario, time_at, vehicle_specs
from vehicles.kinematics import KinState, integrate
from vehicles.perception import NO_READING, Beacon, newest_beacons, sense_leader
from vehicles import attacks
from vehicles.vehicle import VehicleSpec, decide, initial_memory


def make_links(s: Scenario, specs: list[VehicleSpec]) -> dict[tuple[str, str], Link]:
    """One link per (connected sender, V2X-equipped receiver), seeded by the link's own names."""
    return {
        (a.id, b.id): Link(s.link_model(a.id, b.id), seed=s.seed, sender=a.id, receiver=b.id,
                           delays=s.jam_delays(a.id, b.id))
        for a in specs if a.connected
        for b in specs if b.id != a.id and b.v2x is not None
    }


@dataclass(frozen=True)
class StepView:
    """What step k did, for an observer (the recorder): read only, after the decisions are recorded.

    ``states``: the true states at t_k; ``sent``: the beacons broadcast at t_k in sending order;
    ``delivered``: per receiver, the beacons its links handed over at t_k; ``readings``: each
    vehicle's sensor reading; ``decisions`` each vehicle's ``Decision``; ``traces`` (last entry =
    step k) and ``links`` as the engine holds them.
    """

    k: int
    t_s: float
    states: dict[str, KinState]
    sent: list[Beacon]
    delivered: dict[str, list[Beacon]]
    readings: dict
    decisions: dict
    traces: dict[str, VehicleTrace]
    links: dict[tuple[str, str], Link]


def run_inprocess(s: Scenario, observer=None) -> RunResult:
    """Run ``s`` in this process. ``observer(StepView)``, if given, is called once per step after
    the decisions are recorded (it only reads: the numbers are the same with or without it)."""
    started = time.perf_counter()
    specs = vehicle_specs(s)
    dt = s.step_s
    n = s.n_steps
    states = {v.id: KinState(v.initial_position_m, v.initial_speed_mps, 0.0) for v in specs}
    stores: dict[str, dict[str, Beacon]] = {v.id: {} for v in specs}
    links = make_links(s, specs)
    inbound = {v.id: [(key, link) for key, link in links.items() if key[1] == v.id] for v in specs}
    outbound = {v.id: [(key, link) for key, link in links.items() if key[0] == v.id] for v in specs}
    rngs = {v.id: rng_for(s.seed, Purpose.SENSOR, v.id) for v in specs if v.sensor is not None}
    traces = {v.id: VehicleTrace() for v in specs}
    memory = {v.id: initial_memory(v) for v in specs}  # each controller's memory between steps
    attack_memory = {v.id: attacks.initial_memory(v, s.seed) for v in specs}  # what attackers keep
    times: list[float] = []
    for k in range(n + 1):
        t = time_at(k, dt)
        times.append(t)
        sent: list[Beacon] = []
        for spec in specs:  # 1. tx
            if spec.connected:
                out, attack_memory[spec.id] = attacks.transmit(spec, states[spec.id], k, t, attack_memory[spec.id],
                                                               stores[spec.id])
                own = states[spec.id].position_m  # the range is the radio's true distance, whatever a beacon claims
                for beacon in out:
                    sent.append(beacon)
                    for (_, rx), link in outbound[spec.id]:
                        distance = abs(states[rx].position_m - own)
                        link.send(beacon, gen_time_s=t, distance_m=distance)
        delivered: dict[str, list[Beacon]] = {}
        for spec in specs:  # 2. deliver
            got = [b for _, link in inbound[spec.id] for b in link.pop_due(t)]
            delivered[spec.id] = got
            if got:
                stores[spec.id] = newest_beacons(stores[spec.id], got)
        leaders = true_leaders(specs, states)
        decisions = {}
        readings = {}
        sensing = Sensing(specs, states)
        for spec in specs:  # 3. sense, 4. decide on the same snapshot
            readings[spec.id] = sensing.reading(spec, rngs.get(spec.id))
            decisions[spec.id] = decide(spec, states[spec.id], t, dt, readings[spec.id], stores[spec.id],
                                        memory[spec.id])
            memory[spec.id] = decisions[spec.id].memory
        for spec in specs:
            record(traces[spec.id], states[spec.id], decisions[spec.id], leaders[spec.id], dt)
        if observer is not None:
            observer(StepView(k, t, states, sent, delivered, readings, decisions, traces, links))
        if k < n:  # 5. integrate
            states = {
                spec.id: integrate(states[spec.id], decisions[spec.id].speed_next_mps, dt, s.integration)
                for spec in specs
            }
    return RunResult(s, "inprocess", times, traces, links, wall_s=time.perf_counter() - started)


def sense(spec: VehicleSpec, specs: list[VehicleSpec], states: dict[str, KinState], rng):
    """The sensor emulation: what ``spec``'s radar reads from the true snapshot (a scan over every
    other vehicle; ``Sensing`` gives the same readings for a whole step in O(N log N))."""
    if spec.sensor is None or spec.role == "scripted":
        return NO_READING
    others = (
        (states[o.id].position_m, states[o.id].speed_mps, o.length_m) for o in specs if o.id != spec.id
    )
    return sense_leader(states[spec.id].position_m, others, spec.sensor, rng)


class Sensing:
    """``sense`` for every vehicle of one snapshot, bit for bit, without the O(N) scan per vehicle.

    ``sense_leader`` picks, among the vehicles strictly ahead, the smallest gap
    ``fl(fl(position - length) - own)`` (the first in scenario order on ties). ``x -> fl(x - own)``
    is monotone, so that is the vehicle with the smallest ``a = fl(position - length)`` in the
    suffix of the position order beyond ``own``, unless the second smallest ``a`` there gives the
    same rounded gap (a tie, or two ``a`` within rounding): then, and whenever a position is not
    finite, the vehicle is read by the full scan. Either way ``sense_leader`` itself computes the
    reading and draws the noise, so the streams are the same.
    """

    def __init__(self, specs: list[VehicleSpec], states: dict[str, KinState]) -> None:
        self.specs, self.states = specs, states
        pos = [states[o.id].position_m for o in specs]
        self.fast = all(math.isfinite(p) for p in pos) and all(math.isfinite(o.length_m) for o in specs)
        if not self.fast:
            return
        order = sorted(range(len(specs)), key=pos.__getitem__)
        self.sorted_pos = [pos[i] for i in order]
        # per rank r: (smallest a over ranks >= r, its vehicle, second smallest a or None)
        self.suffix: list[tuple[float, int, float | None]] = [None] * len(order)  # type: ignore[list-item]
        a1 = j1 = a2 = None
        for r in range(len(order) - 1, -1, -1):
            i = order[r]
            a = pos[i] - specs[i].length_m
            if a1 is None or a < a1:
                a1, j1, a2 = a, i, a1
            elif a2 is None or a < a2:
                a2 = a
            self.suffix[r] = (a1, j1, a2)

    def reading(self, spec: VehicleSpec, rng):
        if spec.sensor is None or spec.role == "scripted":
            return NO_READING
        own = self.states[spec.id].position_m
        if self.fast:
            r = bisect.bisect_right(self.sorted_pos, own)  # the first rank strictly ahead (never itself)
            if r == len(self.sorted_pos):
                return sense_leader(own, (), spec.sensor, rng)
            a1, j1, a2 = self.suffix[r]
            if a2 is None or a2 - own > a1 - own:  # one vehicle has the smallest gap
                o = self.specs[j1]
                st = self.states[o.id]
                return sense_leader(own, ((st.position_m, st.speed_mps, o.length_m),), spec.sensor, rng)
        return sense(spec, self.specs, self.states, rng)
