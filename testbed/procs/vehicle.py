"""``testbed vehicle``: one vehicle of a multi-process run, in its own OS process.

It never sees another vehicle's truth: its inputs are the beacons and sensor readings the channel
hands it. Per step k (the phases of testbed/engines/inprocess.py) it publishes its true state at t_k on
``truth/<id>`` and, if connected, its beacon on ``tx/<id>``, then decides on what it got for k
with ``vehicles.vehicle.decide``, integrates, and publishes what it did on ``state/<id>``.

* lockstep: after the coordinator's ``start``, step k's truth and beacon go out as soon as step
  k-1 is done; the channel's ``rx/<id>`` message of k (delivered beacons + sensor reading, sent
  once the channel holds every vehicle's truth of k) is awaited: that is the tick barrier.
* realtime: step k starts at the wall-clock slot ``t0 + k * step_s`` of the coordinator's ``start``
  message; beacons arrive one by one on ``rx/<id>`` at their due time and are stored as they come;
  the sensor reading of k is awaited on ``sensor/<id>`` up to half a step (else: no reading this
  step, counted). Each state carries the step's lateness against its slot and its busy time; the
  final one carries the applied - drawn latency of every beacon received.

A ``ctl`` stop from the coordinator ends the process with 0, an abort with 1; an input that does
not decode, names another vehicle, or is stale or a duplicate is dropped and counted. The step
logic (``Lockstep``, ``Realtime``) runs over a ``Bus`` (testbed/procs/busio.py) with the topics
``truth``, ``tx`` and ``state``; ``main`` is the thin Zenoh adapter around it.
"""

from __future__ import annotations

import math

from testbed.bus import keys
from testbed.bus.keys import COORDINATOR
from testbed.bus.messages import (State, Truth, decode_delivery, decode_rx, decode_sensor, decode_start,
                                  encode_beacon, encode_state, encode_truth)
from testbed.common.trace import INTERNAL_KEYS, VehicleTrace, record
from testbed.config.plan import Plan, time_at
from testbed.procs import Inbox, ProcOptions, log, publisher, run_main
from testbed.procs.busio import Bus, Item, ZenohBus, check_coordinator, feeder, gone_feeder, on_ctl, wait_stop
from vehicles.kinematics import KinState, integrate
from vehicles.perception import NO_READING, newest_beacons
from vehicles.vehicle import Decision, VehicleSpec, beacon_of, decide, initial_memory

NO_LEADER = (None, math.nan, math.nan)
SENSOR_WAIT_STEPS = 0.5  # real time: how long (in steps) a vehicle waits for its sensor reading


def state_of(vehicle_id: str, k: int, t: float, trace: VehicleTrace, **kw) -> State:
    """The ``State`` message of the last step recorded in ``trace`` (the engine's record)."""
    return State(vehicle_id, k, t, trace.position_m[-1], trace.speed_mps[-1], trace.accel_mps2[-1],
                 trace.source[-1], trace.bound[-1], {key: trace.internals[key][-1] for key in INTERNAL_KEYS}, **kw)


class VehicleSteps:
    """What both modes share: the vehicle's true state, its record, its beacon store, the count of
    dropped inputs, and the publishing of truth, beacon and state."""

    def __init__(self, spec: VehicleSpec, senders: frozenset[str], step_s: float, n_steps: int,
                 integration: str) -> None:
        self.spec = spec
        self.senders = senders  # the vehicles whose beacons may come in
        self.step_s, self.n_steps, self.integration = step_s, n_steps, integration
        self.state = KinState(spec.initial_position_m, spec.initial_speed_mps, 0.0)
        self.trace = VehicleTrace()
        self.store: dict = {}  # the newest beacon per sender
        self.memory = initial_memory(spec)  # the controller's memory (modes, filters), step to step
        self.dropped = 0

    @classmethod
    def for_plan(cls, plan: Plan, vehicle_id: str):
        """The steps of vehicle ``vehicle_id`` of ``plan`` (KeyError if there is none)."""
        return cls(plan.spec(vehicle_id), frozenset(plan.ids), plan.step_s, plan.n_steps, plan.integration)

    @classmethod
    def for_scenario(cls, s, vehicle_id: str):
        """The steps of vehicle ``vehicle_id`` of the scenario ``s`` (KeyError if there is none)."""
        from testbed.config.scenario import plan_of

        return cls.for_plan(plan_of(s), vehicle_id)

    def take_ctl(self, payload: bytes) -> None:
        if not on_ctl(payload):
            self.dropped += 1

    def send(self, bus: Bus, k: int) -> float:
        """Publish the truth at t_k and, if connected, the beacon of step k; returns t_k."""
        t = time_at(k, self.step_s)
        st = self.state
        bus.put("truth", encode_truth(Truth(self.spec.id, k, st.position_m, st.speed_mps, st.accel_mps2)))
        if self.spec.connected:
            bus.put("tx", encode_beacon(beacon_of(self.spec, st, k, t)))
        return t

    def decide(self, t: float, reading) -> Decision:
        """Decide on ``reading`` and the beacon store at t, and record the step."""
        decision = decide(self.spec, self.state, t, self.step_s, reading, self.store, self.memory)
        self.memory = decision.memory
        record(self.trace, self.state, decision, NO_LEADER, self.step_s)
        return decision

    def advance(self, k: int, decision: Decision) -> None:
        """Integrate to t_{k+1} (not after the last step)."""
        if k < self.n_steps:
            self.state = integrate(self.state, decision.speed_next_mps, self.step_s, self.integration)


class Lockstep(VehicleSteps):
    """A vehicle in lockstep: the channel's ``rx`` of step k is the barrier of step k."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.early: dict[tuple[str, int], object] = {}  # messages of a later step, kept until it comes

    def wait_for(self, bus: Bus, kind: str, k: int):
        """The ``start`` (k = 0) or the ``rx`` of step k; anything else is sorted or dropped."""
        if (kind, k) in self.early:
            return self.early.pop((kind, k))
        while True:
            item = bus.get(f"{kind} {k}")
            got_kind, payload = item.kind, item.payload
            check_coordinator(bus, item)
            if got_kind == "ctl":
                self.take_ctl(payload)
                continue
            if got_kind == "start":
                msg, got_k = decode_start(payload), 0
                if msg is None:
                    got_k = None
            elif got_kind == "rx":
                msg = decode_rx(payload, self.senders)
                if msg is not None and msg.receiver != self.spec.id:
                    msg = None
                got_k = None if msg is None else msg.k
            else:
                self.dropped += 1  # a real-time message in a lockstep run
                continue
            if got_k is None:
                self.dropped += 1
            elif got_kind == kind and got_k == k:
                return msg
            elif got_k > k:
                self.early[(got_kind, got_k)] = msg
            else:
                self.dropped += 1  # a duplicate or a stale message

    def step(self, bus: Bus, k: int) -> None:
        """Step k: truth and beacon out, the channel's ``rx`` of k in, decide, ``state`` out, integrate."""
        t = self.send(bus, k)
        rx = self.wait_for(bus, "rx", k)
        if rx.beacons:
            self.store = newest_beacons(self.store, rx.beacons)
        decision = self.decide(t, rx.reading)
        bus.put("state", encode_state(state_of(self.spec.id, k, t, self.trace, final=k == self.n_steps,
                                               speed_next_mps=decision.speed_next_mps)))
        self.advance(k, decision)

    def run(self, bus: Bus) -> int:
        """The whole run: the coordinator's start, every step, then the wait for its stop."""
        self.wait_for(bus, "start", 0)
        for k in range(self.n_steps + 1):  # the channel's rx of k is the barrier: no tick message per step
            self.step(bus, k)
        log(self.spec.id, f"done: {self.n_steps + 1} steps, {self.dropped} messages dropped")
        wait_stop(bus)
        return 0


class Realtime(VehicleSteps):
    """A vehicle in real time: step k at the wall-clock slot ``t0 + t_k``; beacons stored as they come."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.t0: float | None = None  # the wall time of step 0 (the coordinator's start)
        self.errors: dict[str, list[float]] = {}  # per sender: applied - drawn latency of each beacon
        self.readings: dict[int, object] = {}  # sensor readings by step, not yet used
        self.missed_sensor = 0
        self.lates: list[float] = []  # per step: how late it began against its slot

    def take(self, bus: Bus, item: Item) -> None:
        """Sort one inbox item."""
        kind, payload = item.kind, item.payload
        check_coordinator(bus, item)
        if kind == "ctl":
            self.take_ctl(payload)
        elif kind == "rx":
            m = decode_delivery(payload, self.senders)
            if m is None or m.receiver != self.spec.id:
                self.dropped += 1
                return
            self.store.update(newest_beacons(self.store, m.beacons))
            if self.t0 is not None:
                for beacon, drawn in zip(m.beacons, m.drawn_latency_s):
                    applied = item.arrived_unix_s - (self.t0 + beacon.gen_time_s)
                    self.errors.setdefault(beacon.sender, []).append(applied - drawn)
        elif kind == "sensor":
            m = decode_sensor(payload)
            if m is None or m[0] != self.spec.id:
                self.dropped += 1
            else:
                self.readings[m[1]] = m[2]
        elif kind == "start":
            m = decode_start(payload)
            if m is None:
                self.dropped += 1
            elif self.t0 is None:
                self.t0 = m[0]
        else:
            self.dropped += 1

    def step(self, bus: Bus, k: int) -> None:
        """Step k: sort what comes in until its slot, truth and beacon out, wait for its sensor
        reading (up to ``SENSOR_WAIT_STEPS``), decide, ``state`` out, integrate."""
        dt = self.step_s
        slot = self.t0 + time_at(k, dt)
        while True:  # until the slot: keep sorting what comes in
            item = bus.get_until(slot - 0.002, f"step {k}")
            if item is None:
                break
            self.take(bus, item)
        bus.sleep_until(slot)
        began = bus.now()
        self.lates.append(began - slot)
        t = self.send(bus, k)
        if self.spec.sensor is not None and self.spec.role != "scripted":
            wait_end = slot + SENSOR_WAIT_STEPS * dt
            while k not in self.readings:
                item = bus.get_until(wait_end, f"sensor reading {k}")
                if item is None:
                    self.missed_sensor += 1
                    break
                self.take(bus, item)
        reading = self.readings.pop(k, NO_READING)
        for old in [j for j in self.readings if j < k]:
            del self.readings[old]
        decision = self.decide(t, reading)
        final = k == self.n_steps
        bus.put("state", encode_state(state_of(
            self.spec.id, k, t, self.trace, lateness_s=began - slot, busy_s=bus.now() - began, final=final,
            latency_errors=self.errors if final else None, speed_next_mps=decision.speed_next_mps)))
        self.advance(k, decision)

    def run(self, bus: Bus) -> int:
        """The whole run: wait for the coordinator's start, every step on its slot, then the wait for its stop."""
        while self.t0 is None:
            self.take(bus, bus.get("the coordinator's start"))
        for k in range(self.n_steps + 1):
            self.step(bus, k)
        lates = self.lates
        log(self.spec.id, f"done: {self.n_steps + 1} real-time steps, {self.dropped} messages dropped, "
                          f"{self.missed_sensor} sensor readings late or missing; step lateness p50 "
                          f"{sorted(lates)[len(lates) // 2] * 1e3:.3f} ms, max {max(lates) * 1e3:.3f} ms")
        wait_stop(bus)
        return 0


def main(opts: ProcOptions, vehicle_id: str) -> int:
    plan = opts.load_plan()  # --plan: plain data (no YAML, no pydantic); else from the scenario
    if vehicle_id not in plan.ids:
        log(vehicle_id, f"no vehicle {vehicle_id!r} in the scenario (have: {', '.join(plan.ids)})")
        return 2
    steps = (Realtime if opts.mode == "realtime" else Lockstep).for_plan(plan, vehicle_id)
    inbox = Inbox(max_wall_s=opts.max_wall_s, step_timeout_s=opts.step_timeout_s)
    inbox.install_signals()

    def body() -> int:
        with opts.open_session() as session, \
                session.declare_subscriber(keys.start(opts.run_id), feeder(inbox, "start")), \
                session.declare_subscriber(keys.rx(opts.run_id, vehicle_id), feeder(inbox, "rx")), \
                session.declare_subscriber(keys.sensor(opts.run_id, vehicle_id), feeder(inbox, "sensor")), \
                session.declare_subscriber(keys.ctl(opts.run_id), feeder(inbox, "ctl")), \
                session.liveliness().declare_subscriber(keys.alive(opts.run_id, COORDINATOR), gone_feeder(inbox)), \
                publisher(session, keys.truth(opts.run_id, vehicle_id)) as pub_truth, \
                publisher(session, keys.tx(opts.run_id, vehicle_id)) as pub_tx, \
                publisher(session, keys.state(opts.run_id, vehicle_id)) as pub_state, \
                session.liveliness().declare_token(keys.alive(opts.run_id, vehicle_id)):
            return steps.run(ZenohBus(inbox, {"truth": pub_truth, "tx": pub_tx, "state": pub_state}))

    return run_main(vehicle_id, body)
