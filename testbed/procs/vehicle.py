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
"""

from __future__ import annotations

import math
import time


from testbed.bus import keys
from testbed.bus.messages import (State, Truth, decode_ctl, decode_delivery, decode_rx, decode_sensor, decode_start,
                                  encode_beacon, encode_state, encode_truth)
from testbed.common.result import INTERNAL_KEYS, VehicleTrace, record
from testbed.config.scenario import time_at, vehicle_specs
from testbed.procs import Inbox, ProcessExit, ProcOptions, log, publisher, run_main, sleep_until
from vehicles.kinematics import KinState, integrate
from vehicles.perception import NO_READING, newest_beacons
from vehicles.vehicle import beacon_of, decide

NO_LEADER = (None, math.nan, math.nan)
SENSOR_WAIT_STEPS = 0.5  # real time: how long (in steps) a vehicle waits for its sensor reading


def state_of(vehicle_id: str, k: int, t: float, trace: VehicleTrace, **kw) -> State:
    """The ``State`` message of the last step recorded in ``trace`` (the engine's record)."""
    return State(vehicle_id, k, t, trace.position_m[-1], trace.speed_mps[-1], trace.accel_mps2[-1],
                 trace.source[-1], trace.bound[-1], {key: trace.internals[key][-1] for key in INTERNAL_KEYS}, **kw)


def main(opts: ProcOptions, vehicle_id: str) -> int:
    name = vehicle_id
    s = opts.load_scenario()
    specs = vehicle_specs(s)
    by_id = {v.id: v for v in specs}
    if vehicle_id not in by_id:
        log(name, f"no vehicle {vehicle_id!r} in the scenario (have: {', '.join(by_id)})")
        return 2
    spec = by_id[vehicle_id]
    senders = frozenset(by_id)
    dt, n = s.step_s, s.n_steps
    inbox = Inbox(max_wall_s=opts.max_wall_s, step_timeout_s=opts.step_timeout_s)
    inbox.install_signals()
    dropped = 0
    early: dict[tuple[str, int], object] = {}

    def on_ctl(payload: bytes) -> None:
        nonlocal dropped
        msg = decode_ctl(payload)
        if msg is None:
            dropped += 1
        elif msg[0] == "stop":
            raise ProcessExit(0, f"stopped by the coordinator: {msg[1]}")
        else:
            raise ProcessExit(1, f"run aborted by the coordinator: {msg[1]}")

    def wait_for(kind: str, k: int):
        """Lockstep: the ``start`` (k = 0) or the ``rx`` of tick k; anything else is sorted or dropped."""
        nonlocal dropped
        if (kind, k) in early:
            return early.pop((kind, k))
        while True:
            got_kind, payload, _ = inbox.get(f"{kind} {k}")
            if got_kind == "ctl":
                on_ctl(payload)
                continue
            if got_kind == "start":
                msg, got_k = decode_start(payload), 0
                if msg is None:
                    got_k = None
            elif got_kind == "rx":
                msg = decode_rx(payload, senders)
                if msg is not None and msg.receiver != vehicle_id:
                    msg = None
                got_k = None if msg is None else msg.k
            else:
                dropped += 1  # a real-time message in a lockstep run
                continue
            if got_k is None:
                dropped += 1
            elif got_kind == kind and got_k == k:
                return msg
            elif got_k > k:
                early[(got_kind, got_k)] = msg
            else:
                dropped += 1  # a duplicate or a stale message

    state = KinState(spec.initial_position_m, spec.initial_speed_mps, 0.0)
    trace = VehicleTrace()

    def lockstep(pub_truth, pub_tx, pub_state) -> int:
        nonlocal state
        store: dict = {}
        wait_for("start", 0)
        for k in range(n + 1):  # the channel's rx of k is the barrier: no tick message per step
            t = time_at(k, dt)
            pub_truth.put(encode_truth(Truth(vehicle_id, k, state.position_m, state.speed_mps, state.accel_mps2)))
            if spec.connected:
                pub_tx.put(encode_beacon(beacon_of(spec, state, k, t)))
            rx = wait_for("rx", k)
            if rx.beacons:
                store = newest_beacons(store, rx.beacons)
            decision = decide(spec, state, t, dt, rx.reading, store)
            record(trace, state, decision, NO_LEADER, dt)
            pub_state.put(encode_state(state_of(vehicle_id, k, t, trace, final=k == n,
                                                speed_next_mps=decision.speed_next_mps)))
            if k < n:
                state = integrate(state, decision.speed_next_mps, dt, s.integration)
        log(name, f"done: {n + 1} steps, {dropped} messages dropped")
        inbox.wait_stop(decode_ctl)
        return 0

    def realtime(pub_truth, pub_tx, pub_state) -> int:
        nonlocal state, dropped
        store: dict = {}
        errors: dict[str, list[float]] = {}
        readings: dict[int, object] = {}
        t0 = None
        missed_sensor = 0
        lates: list[float] = []

        def take(item) -> None:
            """Sort one inbox item (real time)."""
            nonlocal dropped, t0
            kind, payload, arrived = item
            if kind == "ctl":
                on_ctl(payload)
            elif kind == "rx":
                m = decode_delivery(payload, senders)
                if m is None or m.receiver != vehicle_id:
                    dropped += 1
                    return
                store.update(newest_beacons(store, m.beacons))
                if t0 is not None:
                    for beacon, drawn in zip(m.beacons, m.drawn_latency_s):
                        applied = arrived - (t0 + beacon.gen_time_s)
                        errors.setdefault(beacon.sender, []).append(applied - drawn)
            elif kind == "sensor":
                m = decode_sensor(payload)
                if m is None or m[0] != vehicle_id:
                    dropped += 1
                else:
                    readings[m[1]] = m[2]
            elif kind == "start":
                m = decode_start(payload)
                if m is None:
                    dropped += 1
                elif t0 is None:
                    t0 = m[0]
            else:
                dropped += 1

        while t0 is None:
            take(inbox.get("the coordinator's start"))
        for k in range(n + 1):
            slot = t0 + time_at(k, dt)
            while True:  # until the slot: keep sorting what comes in
                item = inbox.get_until(slot - 0.002, f"step {k}")
                if item is None:
                    break
                take(item)
            sleep_until(slot)
            began = time.time()
            lates.append(began - slot)
            t = time_at(k, dt)
            pub_truth.put(encode_truth(Truth(vehicle_id, k, state.position_m, state.speed_mps, state.accel_mps2)))
            if spec.connected:
                pub_tx.put(encode_beacon(beacon_of(spec, state, k, t)))
            if spec.sensor is not None and spec.role != "scripted":
                wait_end = slot + SENSOR_WAIT_STEPS * dt
                while k not in readings:
                    item = inbox.get_until(wait_end, f"sensor reading {k}")
                    if item is None:
                        missed_sensor += 1
                        break
                    take(item)
            reading = readings.pop(k, NO_READING)
            for old in [j for j in readings if j < k]:
                del readings[old]
            decision = decide(spec, state, t, dt, reading, store)
            record(trace, state, decision, NO_LEADER, dt)
            final = k == n
            pub_state.put(encode_state(state_of(
                vehicle_id, k, t, trace, lateness_s=began - slot, busy_s=time.time() - began, final=final,
                latency_errors=errors if final else None, speed_next_mps=decision.speed_next_mps)))
            if k < n:
                state = integrate(state, decision.speed_next_mps, dt, s.integration)
        log(name, f"done: {n + 1} real-time steps, {dropped} messages dropped, "
                  f"{missed_sensor} sensor readings late or missing; step lateness p50 "
                  f"{sorted(lates)[len(lates) // 2] * 1e3:.3f} ms, max {max(lates) * 1e3:.3f} ms")
        inbox.wait_stop(decode_ctl)
        return 0

    def body() -> int:
        with opts.open_session() as session, \
                session.declare_subscriber(keys.start(opts.run_id), inbox.feeder("start")), \
                session.declare_subscriber(keys.rx(opts.run_id, vehicle_id), inbox.feeder("rx")), \
                session.declare_subscriber(keys.sensor(opts.run_id, vehicle_id), inbox.feeder("sensor")), \
                session.declare_subscriber(keys.ctl(opts.run_id), inbox.feeder("ctl")), \
                publisher(session, keys.truth(opts.run_id, vehicle_id)) as pub_truth, \
                publisher(session, keys.tx(opts.run_id, vehicle_id)) as pub_tx, \
                publisher(session, keys.state(opts.run_id, vehicle_id)) as pub_state, \
                session.liveliness().declare_token(keys.alive(opts.run_id, vehicle_id)):
            loop = realtime if opts.mode == "realtime" else lockstep
            return loop(pub_truth, pub_tx, pub_state)

    return run_main(name, body)
