"""``testbed vehicle``: one vehicle of a multi-process run, in its own OS process.

It never sees another vehicle's truth: its inputs are the beacons and sensor readings the channel
hands it. Per step k (the phases of testbed/engines/inprocess.py) it publishes its true state at t_k
(a truth) and, if connected, its beacon, then decides on what it got for k with
``vehicles.vehicle.decide``, integrates, and publishes what it did (its state). The state of k and
the truth and beacons of k + 1 go out together, as one ``step/<id>`` message
(``messages.encode_step``: one publication a step instead of three; its receivers split it into
the messages of ``state/<id>``, ``truth/<id>`` and ``tx/<id>``, which other programs may publish
apart); step 0's truth and beacon go out alone, the last state alone, in a ``step`` message each.

* lockstep: after the coordinator's ``start``, step k's truth and beacon go out as soon as step
  k-1 is done; the channel's ``rx/<id>`` message of k (delivered beacons + sensor reading, sent
  once the channel holds every vehicle's truth of k) is awaited: that is the tick barrier.
* realtime: the lockstep order on the wall clock. Step k starts at the slot ``t0 + t_k + phase_s``
  (``t0`` from the coordinator's ``start``; ``phase_s``: ``Plan.phase_s``, the vehicles spread over
  part of each step so they do not all wake at one instant) and ends by publishing the truth and
  beacon of step k + 1 (their inputs, the integrated state and the store, are complete then), so
  the channel has every vehicle's inputs of a step, and the vehicles their sensor readings and
  bundles, most of a step before it begins; step 0's go out at ``t0 - step_s + phase_s``. Whatever
  the phase, a step decides on the inputs of t_k (the beacons due by t_k, the sensor reading of
  t_k), so a run on time has the lockstep numbers (but for the channel's range judgement on the
  receivers' newest truths: docs/multiprocess.md, "Realtime"). Beacons come on ``rx/<id>`` in ``Delivery``
  bundles, each with its due time (the channel's delivery time on the run's clock). With the
  channel's ``receiver`` timing (the default) a bundle comes as soon as the channel decided its
  beacons' fates, and each beacon is held in a heap and released at ``t0 + due`` on this
  process's clock (the inbox wait ends ``RELEASE_WAKE_S`` before the next due time or at the next
  slot, whichever is first; the rest to a due time is one plain sleep). With ``timed`` delivery
  (the channel publishes at the due time) a beacon is released when it comes. A beacon that
  arrives after its due time is released at once and counted late, per sender. The controller at
  step k decides on the beacons released with due time <= t_k (+ ``DUE_EPS_S``), as the
  in-process engine's ``pop_due(t_k)``: one released later, even during step k's wait for its
  sensor reading, waits for step k + 1. A beacon taken in twice, or carrying this vehicle's own
  id, is dropped and counted. The sensor reading of k is awaited on ``sensor/<id>`` up to half a
  step after the slot (else: no reading this step, counted). Each state carries the step's
  lateness against its slot and its busy time; the final one carries, per sender, the applied -
  due latency of every beacon (applied: release wall time - (t0 + generation time)) and the number
  of late ones.

Signed beacons (``security.signing``, docs/security.md): with its signing file
(``$TESTBED_SIGNING_KEYS``) the vehicle signs each beacon it sends and checks the beacons it is
handed (``pki.Verifier``: signature of the run CA's certificate, freshness window on the run's
clock, replays) before its controller reads them; its final state carries the counts. With
``security.verify: on_demand`` (the default) a beacon is prechecked (signed, certified, fresh) as
it comes in and its signature (and replay) checked only when the step reads it, before the
decision (testbed/procs/ondemand.py: the same trajectories as ``all``, which checks each as it
comes in); the counts add ``skipped``, the beacons never read.

A ``ctl`` stop from the coordinator ends the process with 0, an abort with 1; an input that does
not decode, names another vehicle, or is stale or a duplicate is dropped and counted. The step
logic (``Lockstep``, ``Realtime``) runs over a ``Bus`` (testbed/procs/busio.py) with the topic
``step``; ``main`` is the thin Zenoh adapter around it.
"""

from __future__ import annotations

import heapq
import math
import time

from channel.due import DUE_EPS_S
from testbed.bus import keys
from testbed.bus.keys import COORDINATOR
from testbed.bus.messages import (State, Truth, decode_delivery, decode_rx, decode_sensor, decode_start,
                                  encode_beacon, encode_state, encode_step, encode_truth)
from testbed.common.trace import INTERNAL_KEYS, VehicleTrace, record
from testbed.config.plan import DEFAULT_VERIFY, Plan, time_at
from testbed.procs import Inbox, ProcOptions, log, publisher, run_main
from testbed.procs.busio import Bus, Item, ZenohBus, check_coordinator, feeder, gone_feeder, on_ctl, wait_stop
from testbed.procs.ondemand import MODES, OnDemand, needs_all
from vehicles.kinematics import KinState, integrate
from vehicles.perception import NO_READING, Beacon, newest_beacons
from vehicles import attacks
from vehicles.vehicle import Decision, VehicleSpec, decide, initial_memory

NO_LEADER = (None, math.nan, math.nan)
SENSOR_WAIT_STEPS = 0.5  # real time: how long (in steps) a vehicle waits for its sensor reading
# real time: the inbox wait before a held beacon's due time ends this early, the rest is one plain
# sleep (no spin): with a fixed latency every receiver's beacons fall due at one instant, and a
# timed wait on the inbox costs more to wake from than a sleep, and a spin holds a core the other
# receivers need at that instant (docs/performance.md, "realtime")
RELEASE_WAKE_S = 0.001


def state_of(vehicle_id: str, k: int, t: float, trace: VehicleTrace, **kw) -> State:
    """The ``State`` message of the last step recorded in ``trace`` (the engine's record)."""
    return State(vehicle_id, k, t, trace.position_m[-1], trace.speed_mps[-1], trace.accel_mps2[-1],
                 trace.source[-1], trace.bound[-1], {key: trace.internals[key][-1] for key in INTERNAL_KEYS},
                 detection=trace.detection[-1], **kw)


class VehicleSteps:
    """What both modes share: the vehicle's true state, its record, its beacon store, the count of
    dropped inputs, and the publishing of truth, beacon and state."""

    def __init__(self, spec: VehicleSpec, senders: frozenset[str], step_s: float, n_steps: int,
                 integration: str, *, signer=None, verifier=None, seed: int = 0, verify: str = DEFAULT_VERIFY) -> None:
        self.spec = spec
        self.signer = signer  # testbed.bus.pki.Signer: signs this vehicle's beacons (None: signing off)
        self.verifier = verifier  # testbed.bus.pki.Verifier: checks the beacons that come in (None: off)
        self.signed = 0
        self.senders = senders  # the vehicles whose beacons may come in
        self.step_s, self.n_steps, self.integration = step_s, n_steps, integration
        self.state = KinState(spec.initial_position_m, spec.initial_speed_mps, 0.0)
        self.trace = VehicleTrace()
        self.store: dict = {}  # the newest beacon per sender
        self.memory = initial_memory(spec)  # the controller's memory (modes, filters), step to step
        self.attack_memory = attacks.initial_memory(spec, seed)  # an attacker's state (vehicles/attacks.py)
        # a replaying attacker keeps its victims' signatures to send their beacons again unchanged
        self.replay_victims = frozenset(a.victim for a in spec.attacks if a.kind == "replay")
        self.replay_keep_s = max((a.delay_s for a in spec.attacks if a.kind == "replay"), default=0.0) + 1.0
        self.victim_auth: dict[tuple[str, int], tuple[float, object]] = {}  # (sender, seq) -> (gen time, auth)
        self.dropped = 0
        if verify not in MODES:
            raise ValueError(f"verify: one of {', '.join(MODES)}, got {verify!r}")
        # security.verify on_demand: beacons prechecked as they come in, their signatures checked
        # only when the step reads them (testbed/procs/ondemand.py); None: each checked as it comes in
        self.ondemand = OnDemand.of(spec, verifier, self.keep_victim_auth) \
            if verifier is not None and verify == "on_demand" and not needs_all(spec) else None

    @classmethod
    def for_plan(cls, plan: Plan, vehicle_id: str, **kw):
        """The steps of vehicle ``vehicle_id`` of ``plan`` (KeyError if there is none); ``kw``: its
        ``signer`` and ``verifier`` (signed beacons); ``verify``: the plan's unless given."""
        kw.setdefault("verify", plan.verify)
        return cls(plan.spec(vehicle_id), frozenset(plan.ids), plan.step_s, plan.n_steps, plan.integration,
                   seed=plan.seed, **kw)

    @classmethod
    def for_scenario(cls, s, vehicle_id: str, **kw):
        """The steps of vehicle ``vehicle_id`` of the scenario ``s`` (KeyError if there is none)."""
        from testbed.config.scenario import plan_of

        return cls.for_plan(plan_of(s), vehicle_id, **kw)

    def take_ctl(self, payload: bytes) -> None:
        if not on_ctl(payload):
            self.dropped += 1

    def outgoing(self, k: int) -> tuple[float, list[tuple[str, bytes]]]:
        """t_k and what goes out at step k, encoded, in order: ``(topic, payload)`` of the truth at
        t_k and, if connected, of each beacon (an attacker's extras included, vehicles/attacks.py)."""
        t = time_at(k, self.step_s)
        st = self.state
        out = [("truth", encode_truth(Truth(self.spec.id, k, st.position_m, st.speed_mps, st.accel_mps2)))]
        if self.spec.connected:
            sent, self.attack_memory = attacks.transmit(self.spec, st, k, t, self.attack_memory, self.store)
            for beacon in sent:
                if self.signer is None:
                    out.append(("tx", encode_beacon(beacon)))
                elif beacon.sender != self.spec.id and (beacon.sender, beacon.seq) in self.victim_auth:
                    # a replay: the victim's beacon with the victim's own signature, as it came in
                    out.append(("tx", encode_beacon(beacon, self.victim_auth[(beacon.sender, beacon.seq)][1])))
                else:
                    out.append(("tx", encode_beacon(beacon, self.signer.sign(beacon))))
                    self.signed += 1
            if self.victim_auth:
                self.victim_auth = {key: v for key, v in self.victim_auth.items() if v[0] >= t - self.replay_keep_s}
        return t, out

    def keep_victim_auth(self, beacon, auth) -> None:
        """A replaying attacker's record of a victim's signature (its beacons are sent again later)."""
        if auth is not None and beacon.sender in self.replay_victims:
            self.victim_auth[(beacon.sender, beacon.seq)] = (beacon.gen_time_s, auth)

    def accept(self, beacons, auth, now_s: float) -> list:
        """The ``beacons`` (with their ``auth``, per beacon) that pass the verifier at run-clock time
        ``now_s``; all of them when signing is off. The others are counted by reason. (Verify on
        demand: ``take_on_demand``.)"""
        verifier = self.verifier
        if verifier is None:
            return list(beacons)
        if not auth:
            auth = (None,) * len(beacons)
        out = []
        for b, a in zip(beacons, auth):
            if verifier.check(b, a, now_s) is None:
                out.append(b)
                if self.replay_victims:
                    self.keep_victim_auth(b, a)
        return out

    def take_on_demand(self, beacons, auth, now_s: float) -> None:
        """Verify on demand: the ``beacons`` handed over at run-clock ``now_s`` prechecked and due
        into the store at once (lockstep), their signatures left until a step reads them."""
        od = self.ondemand
        store = self.store
        for b, a in zip(beacons, auth or (None,) * len(beacons)):
            p = od.arrive(b, a, now_s)
            if p is not None:
                store = od.due(store, p)
        self.store = store

    def signing_counts(self) -> dict | None:
        """The final state's ``signing``: beacons signed, verified, dropped by reason, and skipped
        (never read, so never verified: verify on demand) (None: off)."""
        if self.verifier is None and self.signer is None:
            return None
        counts = {"signed": self.signed}
        if self.verifier is not None:
            counts.update(self.verifier.counts)
            counts["skipped"] = 0 if self.ondemand is None else self.ondemand.counts()["skipped"]
        return counts

    def decide(self, t: float, reading) -> Decision:
        """Decide on ``reading`` and the beacon store at t, and record the step (verify on demand:
        the beacons the step reads are verified first)."""
        if self.ondemand is not None:
            self.store = self.ondemand.settle(self.store, self.state.position_m, t)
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
        """Step k (its truth and beacon already out): the channel's ``rx`` of k in, decide, integrate,
        then one ``step`` message out: the ``state`` of k with the truth and beacons of k + 1."""
        t = time_at(k, self.step_s)
        rx = self.wait_for(bus, "rx", k)
        if rx.beacons:
            if self.ondemand is not None:
                self.take_on_demand(rx.beacons, rx.auth, t)
            else:
                got = self.accept(rx.beacons, rx.auth, t)
                if got:
                    self.store = newest_beacons(self.store, got)
        decision = self.decide(t, rx.reading)
        final = k == self.n_steps
        parts = [encode_state(state_of(self.spec.id, k, t, self.trace, final=final,
                                       speed_next_mps=decision.speed_next_mps,
                                       signing=self.signing_counts() if final else None))]
        self.advance(k, decision)
        if not final:
            parts += [payload for _, payload in self.outgoing(k + 1)[1]]
        bus.put("step", encode_step(self.spec.id, parts))

    def run(self, bus: Bus) -> int:
        """The whole run: the coordinator's start, every step, then the wait for its stop."""
        self.wait_for(bus, "start", 0)
        cpu0 = time.process_time()
        bus.put("step", encode_step(self.spec.id, [payload for _, payload in self.outgoing(0)[1]]))
        for k in range(self.n_steps + 1):  # the channel's rx of k is the barrier: no tick message per step
            self.step(bus, k)
        log(self.spec.id, f"done: {self.n_steps + 1} steps, {self.dropped} messages dropped, "
                          f"CPU {time.process_time() - cpu0:.3f} s over the steps")
        wait_stop(bus)
        return 0


class Realtime(VehicleSteps):
    """A vehicle in real time: step k at the wall-clock slot ``t0 + t_k``; each beacon released to
    the controller at its due instant (``receiver`` timing) or when it comes (``timed``)."""

    def __init__(self, *args, phase_s: float = 0.0, **kw) -> None:
        super().__init__(*args, **kw)
        self.t0: float | None = None  # the wall time of step 0 (the coordinator's start)
        self.phase_s = phase_s  # its step k begins at t0 + t_k + phase_s (Plan.phase_s)
        self.errors: dict[str, list[float]] = {}  # per sender: applied - due latency of each beacon
        self.late: dict[str, int] = {}  # per sender: beacons that came in after their due time
        self.pending: list[tuple[float, int, Beacon]] = []  # held beacons: (due time, arrival order, beacon)
        self.released: list[tuple[float, Beacon, int]] = []  # released, not in the store: (due time, beacon, order)
        self.prechecked: dict[int, object] = {}  # verify on demand: arrival order -> its ondemand.Pending
        self.seen: set[tuple[str, int]] = set()  # (sender, seq) of every beacon taken in
        self.n_taken = 0
        self.readings: dict[int, object] = {}  # sensor readings by step, not yet used
        self.missed_sensor = 0  # steps whose sensor reading did not come within SENSOR_WAIT_STEPS
        self.awaits_sensor = self.spec.sensor is not None and self.spec.role != "scripted"
        self.lates: list[float] = []  # per step: how late it began against its slot
        # the step whose truth and beacon went out (at the end of the step before, as soon as its
        # state is known), with its t_k: (k, t_k)
        self.sent: tuple[int, float] | None = None

    @classmethod
    def for_plan(cls, plan: Plan, vehicle_id: str, **kw):
        """``VehicleSteps.for_plan`` with the vehicle's phase in each step (``Plan.phase_s``)."""
        kw.setdefault("phase_s", plan.phase_s(vehicle_id))
        return super().for_plan(plan, vehicle_id, **kw)

    def release(self, beacon: Beacon, due_s: float, now_unix_s: float, order: int = -1) -> None:
        """Beacon (due at ``due_s`` on the run's clock) released at wall time ``now_unix_s``: its
        applied latency (release - (t0 + generation)) against its due latency is measured; it goes
        into the store before the first decision at a step time >= its due time."""
        gen = beacon.gen_time_s
        self.errors.setdefault(beacon.sender, []).append((now_unix_s - (self.t0 + gen)) - (due_s - gen))
        self.released.append((due_s, beacon, order))

    def release_due(self, now_unix_s: float, due_limit_s: float = -math.inf) -> None:
        """Release every held beacon due by ``now_unix_s`` (wall) or by ``due_limit_s`` (run clock)."""
        pending, t0 = self.pending, self.t0
        while pending and (t0 + pending[0][0] <= now_unix_s or pending[0][0] <= due_limit_s):
            due_s, order, beacon = heapq.heappop(pending)
            self.release(beacon, due_s, now_unix_s, order)

    def take_delivery(self, item: Item, now_unix_s: float) -> None:
        """A delivery taken in at ``now_unix_s``: each new beacon is held until its due time
        (``receiver`` timing) or released now (``timed``, or already due); one that arrived after
        its due time is counted late."""
        m = decode_delivery(item.payload, self.senders)
        if m is None or m.receiver != self.spec.id or self.t0 is None:
            self.dropped += 1
            return
        t0, arrived = self.t0, item.arrived_unix_s
        verifier, od = self.verifier, self.ondemand
        auth = m.auth or (None,) * len(m.beacons)
        for beacon, due_s, a in zip(m.beacons, m.due_s, auth):
            if beacon.sender == self.spec.id:  # its own beacon: forged
                self.dropped += 1
                continue
            if od is not None:  # verify on demand: signed, certified, fresh now; the rest if it is read
                p = od.arrive(beacon, a, now_unix_s - t0)
                if p is None:
                    continue
                self.prechecked[self.n_taken] = p
            elif verifier is not None:  # signed, fresh on the run's clock, not a replay (pki.Verifier)
                if verifier.check(beacon, a, now_unix_s - t0) is not None:
                    continue
                if self.replay_victims:
                    self.keep_victim_auth(beacon, a)
            else:
                key = (beacon.sender, beacon.seq)
                if key in self.seen:  # a duplicate
                    self.dropped += 1
                    continue
                self.seen.add(key)
            late = self.late.setdefault(beacon.sender, 0)
            if arrived > t0 + due_s:
                self.late[beacon.sender] = late + 1
            if m.timing == "timed" or t0 + due_s <= now_unix_s:
                self.release(beacon, due_s, now_unix_s, self.n_taken)
            else:
                heapq.heappush(self.pending, (due_s, self.n_taken, beacon))
            self.n_taken += 1

    def take(self, bus: Bus, item: Item) -> None:
        """Sort one inbox item."""
        kind, payload = item.kind, item.payload
        check_coordinator(bus, item)
        if kind == "ctl":
            self.take_ctl(payload)
        elif kind == "rx":
            self.take_delivery(item, bus.now())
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

    def pass_until(self, bus: Bus, until_unix_s: float, what: str, done=None) -> bool:
        """Take items and release held beacons at their due instants until wall time
        ``until_unix_s`` (False) or until ``done()`` holds (True)."""
        pending = self.pending
        while not (done is not None and done()):
            next_s = self.t0 + pending[0][0] if pending else math.inf
            wait_to = min(until_unix_s, next_s - RELEASE_WAKE_S)
            if wait_to > bus.now():
                item = bus.get_until(wait_to, what)
                if item is not None:
                    self.take(bus, item)
                    continue
            if next_s - RELEASE_WAKE_S <= bus.now():  # the last stretch: one plain sleep
                bus.sleep_until(min(next_s, until_unix_s), spin=False)
                self.release_due(bus.now())
            if bus.now() >= until_unix_s:
                return False
        return True

    def absorb(self, t_s: float) -> None:
        """Into the store: the released beacons due by step time ``t_s`` (the engine's ``pop_due(t_k)``)."""
        limit = t_s + DUE_EPS_S
        now = [r for r in self.released if r[0] <= limit]
        if now:
            od = self.ondemand
            if od is None:
                self.store = newest_beacons(self.store, [b for _, b, _ in now])
            else:
                store, prechecked = self.store, self.prechecked
                for _, _, order in now:
                    store = od.due(store, prechecked.pop(order))
                self.store = store
            self.released = [r for r in self.released if r[0] > limit]

    def send(self, bus: Bus, k: int, state: bytes | None = None) -> float:
        """Step k's truth and, if connected, beacon(s) out now, after ``state`` (step k - 1's), in one
        ``step`` message; its t_k."""
        t, out = self.outgoing(k)
        bus.put("step", encode_step(self.spec.id, ([] if state is None else [state]) + [p for _, p in out]))
        self.sent = (k, t)
        return t

    def step(self, bus: Bus, k: int) -> None:
        """Step k at its slot ``t0 + t_k + phase_s``: sort what comes in (releasing held beacons
        on time) until then, the beacons due by t_k into the store, its sensor reading (awaited up
        to ``SENSOR_WAIT_STEPS`` if not in yet), decide, integrate, and the ``state`` of k out with
        step k + 1's truth and beacon in one ``step`` message (their inputs are complete: the state
        and the store it has now), so the channel and the receivers have them most of a step
        ahead and the slot has nothing to send. Step k's went out at the end of step k - 1 (step
        0's: ``run``); if they did not (a test driving ``step`` alone), they go out at the slot."""
        dt = self.step_s
        t_k = time_at(k, dt)
        slot = self.t0 + t_k + self.phase_s
        self.pass_until(bus, slot - 0.002, f"step {k}")
        while self.pending and self.t0 + self.pending[0][0] < slot:  # due in the last 2 ms
            bus.sleep_until(self.t0 + self.pending[0][0], spin=False)
            self.release_due(bus.now())
        bus.sleep_until(slot)
        began = bus.now()
        self.release_due(began, t_k + DUE_EPS_S)
        self.lates.append(began - slot)
        t = self.sent[1] if self.sent is not None and self.sent[0] == k else self.send(bus, k)
        if self.awaits_sensor and k not in self.readings:
            if not self.pass_until(bus, slot + SENSOR_WAIT_STEPS * dt, f"sensor reading {k}",
                                   lambda: k in self.readings):
                self.missed_sensor += 1
        reading = self.readings.pop(k, NO_READING)
        for old in [j for j in self.readings if j < k]:
            del self.readings[old]
        self.absorb(t_k)
        decision = self.decide(t, reading)
        final = k == self.n_steps
        state = encode_state(state_of(
            self.spec.id, k, t, self.trace, lateness_s=began - slot, busy_s=bus.now() - began, final=final,
            latency_errors=self.errors if final else None, late_deliveries=self.late if final else None,
            speed_next_mps=decision.speed_next_mps, signing=self.signing_counts() if final else None,
            sensor_missed=self.missed_sensor if final and self.awaits_sensor else None))
        self.advance(k, decision)
        if final:
            bus.put("step", encode_step(self.spec.id, [state]))
        else:  # what goes out at k + 1 depends only on the state and store it has now: with the state
            self.send(bus, k + 1, state)

    def run(self, bus: Bus) -> int:
        """The whole run: wait for the coordinator's start, step 0's truth and beacon out at its
        phase of the step before (``t0 - step_s + phase_s``: not earlier, a receiver takes a beacon
        at most a step ahead of its clock, testbed/bus/pki.py), every step on its slot, then the
        wait for its stop."""
        while self.t0 is None:
            self.take(bus, bus.get("the coordinator's start"))
        self.pass_until(bus, self.t0 - self.step_s + self.phase_s, "step 0's slot of sending")
        self.send(bus, 0)
        for k in range(self.n_steps + 1):
            self.step(bus, k)
        lates = self.lates
        log(self.spec.id, f"done: {self.n_steps + 1} real-time steps, {self.dropped} messages dropped, "
                          f"{sum(self.late.values())} beacons late, "
                          f"{self.missed_sensor} sensor readings late or missing; step lateness p50 "
                          f"{sorted(lates)[len(lates) // 2] * 1e3:.3f} ms, max {max(lates) * 1e3:.3f} ms")
        wait_stop(bus)
        return 0


def signing_of(plan: Plan, vehicle_id: str) -> dict:
    """The ``signer`` and ``verifier`` of vehicle ``vehicle_id`` (signed beacons, testbed/bus/pki.py)
    from the signing file ``$TESTBED_SIGNING_KEYS`` names; {} when the plan has signing off, or
    when no file is named (a project without secrets: ``testbed compose --insecure``), which it says
    on stderr. ValueError (naming the file, never a key) when the file is unusable."""
    if not plan.signing:
        return {}
    from testbed.bus import pki

    doc = pki.from_environment()
    if doc is None:
        log(vehicle_id, f"WARNING: ${pki.ENV_VAR} names no signing file: this vehicle neither signs nor "
                        "verifies beacons (testbed run and a secure testbed compose give every vehicle one)")
        return {}
    spec = plan.spec(vehicle_id)
    window_s = spec.v2x.timeout_s if spec.v2x is not None else pki.DEFAULT_WINDOW_S
    verifier = pki.Verifier.from_document(doc, window_s=window_s, step_s=plan.step_s)
    signer = pki.Signer.from_document(doc, vehicle_id) if spec.connected else None
    return {"signer": signer, "verifier": verifier, "verify": plan.verify}


def main(opts: ProcOptions, vehicle_id: str) -> int:
    plan = opts.load_plan()  # --plan: plain data (no YAML, no pydantic); else from the scenario
    if vehicle_id not in plan.ids:
        log(vehicle_id, f"no vehicle {vehicle_id!r} in the scenario (have: {', '.join(plan.ids)})")
        return 2
    try:
        signing = signing_of(plan, vehicle_id)
    except ValueError as exc:
        log(vehicle_id, str(exc))
        return 2
    steps = (Realtime if opts.mode == "realtime" else Lockstep).for_plan(plan, vehicle_id, **signing)
    inbox = Inbox(max_wall_s=opts.max_wall_s, step_timeout_s=opts.step_timeout_s)
    inbox.install_signals()

    def body() -> int:
        with opts.open_session() as session, \
                session.declare_subscriber(keys.start(opts.run_id), feeder(inbox, "start")), \
                session.declare_subscriber(keys.rx(opts.run_id, vehicle_id), feeder(inbox, "rx")), \
                session.declare_subscriber(keys.sensor(opts.run_id, vehicle_id), feeder(inbox, "sensor")), \
                session.declare_subscriber(keys.ctl(opts.run_id), feeder(inbox, "ctl")), \
                session.liveliness().declare_subscriber(keys.alive(opts.run_id, COORDINATOR), gone_feeder(inbox)), \
                session.liveliness().declare_token(keys.alive(opts.run_id, vehicle_id)):
            # one ``step`` publication a step: the state of k with the truth and beacons of k + 1
            pubs = {"step": publisher(session, keys.step(opts.run_id, vehicle_id))}
            try:
                return steps.run(ZenohBus(inbox, pubs))
            finally:
                for p in pubs.values():
                    p.undeclare()

    return run_main(vehicle_id, body)
