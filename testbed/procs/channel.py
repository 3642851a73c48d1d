"""``testbed channel``: the radio and sensor emulation of a multi-process run, the only path between vehicles.

It subscribes to every vehicle's ``truth/<id>`` and ``tx/<id>`` and applies the channel library per
directed link (range, outages, PDR, drops, latency, reordering: the same ``Link`` objects
``make_links`` builds for the in-process engine) and the sensor emulation (``sense`` with
``rng_for(seed, Purpose.SENSOR, id)``).

* lockstep: for tick k, once it holds the truth of every vehicle and the beacon of every connected
  vehicle for k, it runs the engine's phases 1-3 exactly as testbed/engines/inprocess.py does (senders in
  scenario order, receivers in link order, ``pop_due(t_k)`` per receiver, ``sense`` per vehicle) and
  publishes one ``rx/<id>`` message per vehicle: bit-identical to ``inprocess``.
* realtime: beacons are fed to their links as they come (generation time = the beacon's t_k) and
  the beacons due are published on ``rx/<receiver>`` (one message per receiver) at wall time
  ``t0 + delivery time`` (a heap of due times across links), early by the one-hop
  transport latency (the smallest inbound hop of the last beacons) so the applied latency matches
  the drawn one; the packets of a due time are taken off their links and encoded up to
  ``PREPARE_S`` ahead, so only the publishing is left for the due time; the sensor readings of
  step k are published on ``sensor/<id>`` once every vehicle's truth of k is in (or a quarter step
  after the slot, with the newest truths it has).

Lost vehicles (a vehicle's liveliness token disappears), lockstep: the vehicle is still on the road
but its process (controller, V2X unit) is gone; the channel steps it as a *ghost*: the vehicle's own
controller on its sensor alone (no V2X in or out), starting at the tick after its last ``state``,
and publishes its ``state`` (``by: ghost``) so the run goes on. Its followers stop getting its
beacons and fall back to their sensors. In real time the ghost takes over from the vehicle's last
truth and is stepped with the sensor readings of each step (its states of the step it died in may
come twice: the coordinator keeps the first).

Anything on its inputs that does not decode (bad bytes/JSON, wrong version or type, missing field,
NaN/inf, unknown sender, key and payload naming different vehicles, a stale or duplicate tick) is
dropped and counted by reason. It publishes its link counters on ``channel/stats`` every
``STATS_EVERY_S`` of simulated time and the full link stats after the last step, then exits 0.
"""

from __future__ import annotations

import time
import heapq
from collections import Counter, deque

import zenoh

from channel.link import DUE_EPS_S, link_stats_to_wire
from channel.seeding import Purpose, rng_for
from testbed.bus import keys
from testbed.bus.messages import (Delivery, Rx, decode_beacon, decode_ctl, decode_start, decode_state, decode_truth,
                                  encode_delivery, encode_rx, encode_sensor, encode_state, encode_stats)
from testbed.config.scenario import time_at, vehicle_specs
from testbed.engines.inprocess import Sensing, make_links
from testbed.procs import Inbox, ProcessExit, ProcOptions, log, publisher, run_main, sleep_until
from testbed.procs.ghost import GONE_GRACE_S, ghost_spec, ghost_state
from vehicles.kinematics import KinState, integrate

NAME = keys.CHANNEL
STATS_EVERY_S = 5.0
SENSOR_DEADLINE_STEPS = 0.25
PREPARE_S = 0.005  # real time: deliveries are taken off their links and encoded this long before they are due
HOP_WINDOW = 64  # beacons over which the inbound hop's lower envelope is taken



def main(opts: ProcOptions) -> int:
    s = opts.load_scenario()
    run_id = opts.run_id
    specs = vehicle_specs(s)
    by_id = {v.id: v for v in specs}
    ids = [v.id for v in specs]
    names = frozenset(ids)
    connected = [v.id for v in specs if v.connected]
    dt, n = s.step_s, s.n_steps
    links = make_links(s, specs)
    inbound = {v.id: [(key, link) for key, link in links.items() if key[1] == v.id] for v in specs}
    outbound = {v.id: [(key, link) for key, link in links.items() if key[0] == v.id] for v in specs}
    rngs = {v.id: rng_for(s.seed, Purpose.SENSOR, v.id) for v in specs if v.sensor is not None}
    dropped: Counter = Counter()
    inbox = Inbox(max_wall_s=opts.max_wall_s, step_timeout_s=opts.step_timeout_s)
    inbox.install_signals()
    lost: set[str] = set()
    gone: dict[str, float] = {}  # token gone, grace running: {id: wall time}
    ghosts: dict[str, dict] = {}  # id -> {"spec", "state", "from_k"}
    state_history: dict[str, deque] = {}  # the newest state payloads of each vehicle, undecoded
    readings_k: dict[str, tuple[int, object]] = {}  # the sensor reading last handed to each vehicle
    stats_every = max(1, round(STATS_EVERY_S / dt))
    link_order = {key: i for i, key in enumerate(links)}

    def stats_payload(k: int, final: bool) -> bytes:
        """The final stats in full (``LinkStats``); the periodic ones carry only the O(1) counters
        (``Link.counts()``: sent, delivered, losses by reason, PDR), since the latency quantiles
        over a whole run cost far too much to recompute every few seconds."""
        stat = (lambda link: link_stats_to_wire(link.stats())) if final else (lambda link: link.counts())
        return encode_stats([{"sender": a, "receiver": b, "stats": stat(link)} for (a, b), link in links.items()],
                            dict(sorted(dropped.items())), k=k, final=final,
                            extra={"ghosts": {vid: g["from_k"] for vid, g in ghosts.items()}})

    def on_ctl(payload: bytes) -> None:
        msg = decode_ctl(payload)
        if msg is None:
            dropped["ctl_malformed"] += 1
        elif msg[0] == "stop":
            raise ProcessExit(0, f"stopped by the coordinator: {msg[1]}")
        else:
            raise ProcessExit(1, f"run aborted by the coordinator: {msg[1]}")

    def feeder(kind: str):
        q = inbox.q

        def callback(sample: zenoh.Sample) -> None:
            q.put((kind, (keys.last(sample.key_expr), sample.payload.to_bytes(), time.time())))

        return callback

    def on_alive(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            inbox.q.put(("gone", (keys.last(sample.key_expr), b"", time.time())))

    def step_ghost(pub_state, vid: str, k: int, reading) -> None:
        """Decide and integrate lost vehicle ``vid`` up to step k (its own controller on ``reading``,
        no V2X), publishing each of its states; a ghost taken over a step behind catches up."""
        g = ghosts[vid]
        while g["k"] <= k:
            kk, st = g["k"], g["state"]
            m = ghost_state(g["spec"], st, kk, dt, n, reading)
            pub_state[vid].put(encode_state(m))
            if kk < n:
                g["state"] = integrate(st, m.speed_next_mps, dt, s.integration)
            g["k"] = kk + 1

    # --- lockstep -------------------------------------------------------------------------------
    def lockstep(session, pubs, pub_state, pub_stats) -> int:
        truths: dict[int, dict] = {}
        beacons: dict[int, dict] = {}
        k_done = -1

        def take(kind: str, key_last: str, payload: bytes, k_now: int) -> None:
            if kind == "ctl":
                on_ctl(payload)
            elif kind == "gone":
                if key_last in names and key_last not in lost:
                    gone.setdefault(key_last, time.time())  # lost for good after GONE_GRACE_S
            elif kind == "state":
                if key_last in names:  # decoded only if the vehicle is lost
                    state_history.setdefault(key_last, deque(maxlen=4)).append(payload)
            elif kind == "truth":
                m = decode_truth(payload, names)
                if m is None or m.vehicle != key_last:
                    dropped["truth_malformed"] += 1
                elif m.k < k_now or m.vehicle in truths.get(m.k, ()):
                    dropped["truth_stale_or_duplicate"] += 1
                else:
                    truths.setdefault(m.k, {})[m.vehicle] = m
            elif kind == "tx":
                b = decode_beacon(payload, names)
                if b is None or b.sender != key_last or b.sender not in connected:
                    dropped["tx_malformed"] += 1
                elif b.seq < k_now or b.sender in beacons.get(b.seq, ()):
                    dropped["tx_stale_or_duplicate"] += 1
                else:
                    beacons.setdefault(b.seq, {})[b.sender] = b
            elif kind != "start":  # lockstep needs no start: the truths of tick 0 are the start
                dropped[f"{kind}_unexpected"] += 1

        def lose(vid: str) -> None:
            """Vehicle ``vid``'s process is gone: step it as a ghost from the tick after its last state."""
            lost.add(vid)
            last = None
            for raw in reversed(state_history.get(vid, ())):
                m = decode_state(raw, names)
                if m is not None and m.vehicle == vid and m.by == "vehicle" and (last is None or m.k > last.k):
                    last = m
            spec = by_id[vid]
            if last is None:
                from_k, st = 0, KinState(spec.initial_position_m, spec.initial_speed_mps, 0.0)
            else:
                from_k = last.k + 1
                prev = KinState(last.position_m, last.speed_mps, 0.0)
                st = integrate(prev, last.speed_next_mps, dt, s.integration)
            ghosts[vid] = {"spec": ghost_spec(spec), "state": st, "from_k": from_k, "k": from_k}
            log(NAME, f"vehicle {vid} lost; stepping it as a ghost from tick {from_k}")
            if from_k <= k_done:  # it died after its truth of k_done but before its state: catch up
                step_ghost(pub_state, vid, k_done, readings_k.get(vid, (k_done, None))[1])

        for k in range(n + 1):
            t = time_at(k, dt)
            inbox.check(f"stepping tick {k}")  # with every vehicle a ghost nothing below waits on the inbox
            while True:
                for vid, at in list(gone.items()):
                    if time.time() >= at + GONE_GRACE_S:
                        del gone[vid]
                        lose(vid)
                live = [vid for vid in ids if vid not in lost]
                have_t = truths.get(k, {})
                have_b = beacons.get(k, {})
                if all(vid in have_t for vid in live) and all(
                        vid in have_b for vid in connected if vid not in lost):
                    break
                if gone:  # a vehicle's token went: wait out the grace for its last messages in flight
                    item = inbox.get_until(min(gone.values()) + GONE_GRACE_S, f"truth and tx of tick {k}")
                    if item is None:
                        continue
                    kind, item = item
                else:
                    kind, item = inbox.get(f"truth and tx of tick {k}")
                take(kind, item[0], item[1], k)
            got_truth = truths.pop(k, {})
            got_tx = beacons.pop(k, {})
            states = {}
            for vid in ids:
                if vid in ghosts and vid not in got_truth:
                    states[vid] = ghosts[vid]["state"]
                else:
                    m = got_truth[vid]
                    states[vid] = KinState(m.position_m, m.speed_mps, m.accel_mps2)
            for spec in specs:  # 1. tx (the engine's order)
                if spec.connected and spec.id in got_tx:
                    beacon = got_tx[spec.id]
                    for (_, rxid), link in outbound[spec.id]:
                        distance = abs(states[rxid].position_m - beacon.position_m)
                        link.send(beacon, gen_time_s=t, distance_m=distance)
            delivered = {spec.id: [b for _, link in inbound[spec.id] for b in link.pop_due(t)]
                         for spec in specs}  # 2. deliver
            sensing = Sensing(specs, states)
            for spec in specs:  # 3. sense, then hand over
                reading = sensing.reading(spec, rngs.get(spec.id))
                readings_k[spec.id] = (k, reading)
                if spec.id in ghosts and ghosts[spec.id]["from_k"] <= k:
                    step_ghost(pub_state, spec.id, k, reading)
                elif spec.id not in lost:
                    pubs[spec.id].put(encode_rx(Rx(spec.id, k, tuple(delivered[spec.id]), reading)))
            k_done = k
            if k % stats_every == 0 and k < n:
                pub_stats.put(stats_payload(k, final=False))
        pub_stats.put(stats_payload(n, final=True))
        log(NAME, f"done: {n + 1} steps, dropped {dict(dropped)}, ghosts {sorted(ghosts)}")
        inbox.wait_stop(decode_ctl)
        return 0

    # --- real time ------------------------------------------------------------------------------
    def realtime(session, pubs, pub_state, pub_stats) -> int:
        t0 = None
        latest: dict[str, tuple[int, KinState]] = {}
        sensor_k = 0  # the next step whose sensor readings are due
        hop_s = 0.0  # one-hop transport latency: the lower envelope of the beacons' inbound hops
        hops: deque = deque(maxlen=HOP_WINDOW)
        due_heap: list[tuple[float, tuple[str, str]]] = []  # (delivery time, link) of every pending packet

        def take(kind: str, key_last: str, payload: bytes, arrived: float) -> None:
            nonlocal t0, hop_s
            if kind == "ctl":
                on_ctl(payload)
            elif kind == "gone":
                if key_last in names and key_last not in lost:
                    lost.add(key_last)
                    if key_last in latest:
                        k_last, st = latest[key_last]
                        ghosts[key_last] = {"spec": ghost_spec(by_id[key_last]), "state": st, "from_k": k_last,
                                            "k": k_last}
                        log(NAME, f"vehicle {key_last} lost; stepping it as a ghost from step {k_last} (real time)")
                    else:
                        log(NAME, f"vehicle {key_last} lost before its first step: taken off the road")
            elif kind == "start":
                m = decode_start(payload)
                if m is None:
                    dropped["start_malformed"] += 1
                elif t0 is None:
                    t0 = m[0]
            elif kind == "truth":
                m = decode_truth(payload, names)
                if m is None or m.vehicle != key_last:
                    dropped["truth_malformed"] += 1
                elif m.vehicle not in lost and (m.vehicle not in latest or m.k > latest[m.vehicle][0]):
                    latest[m.vehicle] = (m.k, KinState(m.position_m, m.speed_mps, m.accel_mps2))
                else:
                    dropped["truth_stale_or_duplicate"] += 1
            elif kind == "tx":
                b = decode_beacon(payload, names)
                if b is None or b.sender != key_last or b.sender not in connected or t0 is None:
                    dropped["tx_malformed"] += 1
                    return
                # the smallest recent inbound hop is the transport alone (no sender lateness, no
                # queueing here): the outbound hop to the receiver costs about as much
                hops.append(max(0.0, arrived - (t0 + b.gen_time_s)))
                hop_s = min(hops)
                for (_, rxid), link in outbound[b.sender]:
                    if rxid in lost:
                        continue
                    # the receiver's newest truth (none yet at the very start: distance 0)
                    distance = abs(latest[rxid][1].position_m - b.position_m) if rxid in latest else 0.0
                    box = [b, None]
                    due_s = link.send(box, gen_time_s=b.gen_time_s, distance_m=distance)
                    if due_s is not None:
                        box[1] = due_s - b.gen_time_s
                        heapq.heappush(due_heap, (due_s, (b.sender, rxid)))
            elif kind == "state":
                pass  # recorded by the coordinator
            else:
                dropped[f"{kind}_unexpected"] += 1

        while t0 is None:
            kind, item = inbox.get("the coordinator's start")
            take(kind, *item)
        end = t0 + time_at(n, dt) + dt
        next_stats = STATS_EVERY_S

        def deliver_next() -> None:
            """The packets of the earliest due time: taken off their links and encoded now (up to
            PREPARE_S ahead), published at the due time less the transport's hop. Doing the work
            ahead keeps this thread free at the due time, when every vehicle's new messages come in
            (their arrival times, and so the hop estimate, are taken by the callbacks under the GIL)."""
            target = due_heap[0][0]
            ready = set()
            while due_heap and due_heap[0][0] <= target + DUE_EPS_S:
                ready.add(heapq.heappop(due_heap)[1])
            due: dict[str, list] = {}
            for key in sorted(ready, key=link_order.__getitem__):  # the links' own order
                due.setdefault(key[1], []).extend(links[key].pop_due(target + DUE_EPS_S))
            out = [(pubs[b], encode_delivery(Delivery(b, tuple(box[0] for box in got), tuple(box[1] for box in got))))
                   for b, got in due.items() if got and b not in lost]  # one message per receiver
            publish_at = t0 + target - hop_s
            while (item := inbox.get_until(publish_at - 0.0005, "channel input")) is not None:
                take(item[0], *item[1])  # a packet due by then is delivered right after these
            sleep_until(publish_at)
            for pub, payload in out:
                pub.put(payload)

        while True:
            now = time.time()
            if now >= end:
                break
            next_due = t0 + due_heap[0][0] - hop_s if due_heap else end
            sensor_deadline = t0 + time_at(sensor_k, dt) + SENSOR_DEADLINE_STEPS * dt
            item = inbox.get_until(min(next_due - PREPARE_S, sensor_deadline, end), "channel input")
            if item is not None:
                take(item[0], *item[1])
            if due_heap and time.time() >= t0 + due_heap[0][0] - hop_s - PREPARE_S:
                deliver_next()
            all_in = all(latest.get(vid, (-1,))[0] >= sensor_k for vid in ids if vid not in lost)
            if sensor_k <= n and (all_in or time.time() >= t0 + time_at(sensor_k, dt) + SENSOR_DEADLINE_STEPS * dt):
                for vid, g in ghosts.items():  # a ghost is where its own stepping put it
                    if g["k"] <= sensor_k:
                        latest[vid] = (sensor_k, g["state"])
                states = {vid: st for vid, (_, st) in latest.items()}
                present = [spec for spec in specs if spec.id in states]
                sensing = Sensing(present, states)
                for spec in present:
                    reading = sensing.reading(spec, rngs.get(spec.id))
                    if spec.id in ghosts:
                        step_ghost(pub_state, spec.id, sensor_k, reading)
                    else:
                        session_sensor[spec.id].put(encode_sensor(spec.id, sensor_k, reading))
                sensor_k += 1
                if not all_in:
                    dropped["sensor_step_with_late_truths"] += 1
            if time.time() - t0 >= next_stats:
                pub_stats.put(stats_payload(sensor_k, final=False))
                next_stats += STATS_EVERY_S
        pub_stats.put(stats_payload(n, final=True))
        log(NAME, f"done: real time, dropped {dict(dropped)}, hop latency {hop_s * 1e6:.0f} us")
        inbox.wait_stop(decode_ctl)
        return 0

    session_sensor: dict = {}

    def body() -> int:
        with opts.open_session() as session, \
                session.declare_subscriber(keys.truth(run_id), feeder("truth")), \
                session.declare_subscriber(keys.tx(run_id), feeder("tx")), \
                session.declare_subscriber(keys.start(run_id), feeder("start")), \
                session.declare_subscriber(keys.ctl(run_id), feeder("ctl")), \
                session.liveliness().declare_subscriber(keys.alive(run_id), on_alive), \
                publisher(session, keys.stats(run_id)) as pub_stats, \
                session.liveliness().declare_token(keys.alive(run_id, NAME)):
            # the vehicles' states only matter to step a lost vehicle as a ghost (lockstep)
            state_sub = (session.declare_subscriber(keys.state(run_id), feeder("state"))
                         if opts.mode != "realtime" else None)
            pubs = {vid: publisher(session, keys.rx(run_id, vid)) for vid in ids}
            pub_state = {vid: publisher(session, keys.state(run_id, vid)) for vid in ids}
            session_sensor.update({vid: publisher(session, keys.sensor(run_id, vid)) for vid in ids})

            try:
                loop = realtime if opts.mode == "realtime" else lockstep
                return loop(session, pubs, pub_state, pub_stats)
            finally:
                for p in (*pubs.values(), *pub_state.values(), *session_sensor.values()):
                    p.undeclare()
                if state_sub is not None:
                    state_sub.undeclare()

    return run_main(NAME, body)
