"""``testbed channel``: the radio and sensor emulation of a multi-process run, the only path between vehicles.

It subscribes to every vehicle's ``step/<id>`` (a vehicle's state, truth and beacons of a step in
one message, split by ``busio.step_feeder`` into the items they would have been on their own
keys) and ``truth/<id>`` and ``tx/<id>`` (a program that publishes them apart) and applies the
channel library per directed link (range, outages, PDR, drops, latency, reordering: the same ``Link`` objects
``make_links`` builds for the in-process engine) and the sensor emulation (``sense`` with
``rng_for(seed, Purpose.SENSOR, id)``).

* lockstep: for tick k, once it holds the truth of every vehicle and the beacon of every connected
  vehicle for k, it runs the engine's phases 1-3 exactly as testbed/engines/inprocess.py does (senders in
  scenario order, receivers in link order, ``pop_due(t_k)`` per receiver, ``sense`` per vehicle) and
  publishes one ``rx/<id>`` message per vehicle: bit-identical to ``inprocess``.
* realtime: beacons are fed to their links as they come (generation time = the beacon's t_k), so
  each packet's fate and due time (``Link.send``: generation + drawn latency, later when
  ``reorder: false`` holds it back) are known when it is sent. How it reaches its receiver is the
  channel's ``delivery`` setting (``testbed channel --delivery``). With ``receiver`` timing
  (``Realtime(..., vectorised=True)``, the default) the links are arrays (``VecLinks``) and the
  beacons taken are decided in one pass per step, with the same draws and so the same fates and
  due times, when the step is complete, at its bundle deadline, or when the inbox is idle for
  ``DECIDE_IDLE_S`` from ``DECIDE_AHEAD_S`` before the step's instant on (this testbed's vehicles
  send a step's beacons most of a step ahead, spread over it: deciding whenever the inbox was
  idle decided them one at a time and at N = 100 put the channel seconds behind); ``vectorised=False``
  (and ``timed``) steps one ``Link`` per link:

  - ``receiver`` (default; vehicles on this host): the delivered beacons of step k go out at
    once on ``rx/<receiver>``, one ``Delivery`` bundle per receiver per step carrying each beacon's
    due time, when every live connected sender's beacon of k is in, or once the input it has
    taken in reaches the bundle deadline (``BUNDLE_DEADLINE_STEPS`` after the slot, or
    ``BUNDLE_LEAD_S`` before the step's earliest due time if that is sooner; judged by the
    arrival times of what it took, so a channel running behind does not split a step into one
    message per beacon); the beacons of k that come after its bundles went (stragglers) go out
    together once the inbox is empty. The receiver holds each beacon until ``t0 + due`` on its
    own clock, so neither the transport's jitter nor this process's scheduling counts against
    the latency drawn, as long as the bundle arrives before the due time (else the receiver
    counts the beacon late). The packets are taken off their links (``pop_due(due)``, in due order) once their due
    time has passed on the run's clock, exactly as the timed delivery does, so the link stats,
    age of information included, are those of a delivery at the due time.
  - ``timed`` (receivers that do not hold, e.g. external ones through ``--connect`` on other
    hosts): the beacons due are published on ``rx/<receiver>`` (one message per receiver) at
    wall time ``t0 + delivery time`` (a heap of due times across links), early by the one-hop
    transport latency (the smallest inbound hop of the last beacons) so the applied latency
    matches the due one; the packets of a due time are taken off their links and encoded up to
    ``PREPARE_S`` ahead, so only the publishing is left for the due time.

  Either way the sensor readings of step k are published on ``sensor/<id>`` once every
  vehicle's truth of k is in (or a quarter step after the slot, with the newest truths it has),
  and a beacon of a step older than its sender's newest is dropped (``tx_stale_or_duplicate``).

Signed beacons (``security.signing``, docs/security.md): the channel checks each beacon's
signature (``pki.Verifier.check_signature``, the vehicles' certificates from its signing file)
before it keeps it, so a forged early copy of a (sender, step) never takes the real one's place;
dropped as ``tx_<reason>``, counted in its stats' ``signing``; the signature travels on with the
beacon in every bundle, for the receiver to check again.

A sharded channel (``channel.shards`` > 1, ``testbed channel --shard I``): shard I owns
the receivers whose start position is in its interval (channel/shards.py), keeps only the links to
them (``make_links``' own, so the same seeded streams), takes in every truth and beacon (the halo is
every sender), reads only its receivers' sensors and publishes only their ``rx``; its stats name
it (``shard``: index, name, receivers, boundaries, ``crossed``: its receivers seen out of its
interval, with the first tick, kept and counted since migration is not built). A lost vehicle is
stepped as a ghost by the shard that owns it, which also publishes the ghost's ``truth/<id>`` for
the other shards (they take it as the vehicle's and stop waiting for its beacons).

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
``STATS_EVERY_S`` of simulated time and the full link stats after the last step, then waits for
the coordinator's ``ctl``: a stop ends it with 0, an abort with 1.

The step logic (``Lockstep``, ``Realtime``) runs over a ``Bus`` (testbed/procs/busio.py) with the
topics ``rx/<id>``, ``sensor/<id>``, ``state/<id>`` and ``channel/stats``; its inbox items are the
``truth``, ``tx``, ``start``, ``ctl``, ``state`` (lockstep) messages, ``step`` (lockstep: one that
did not split, counted as ``step_malformed``) and ``gone`` (a vehicle's liveliness token went);
``main`` is the thin Zenoh adapter around it.
"""

from __future__ import annotations

import heapq
import math
import time
from collections import Counter, deque

import numpy as np
import orjson

from channel.arrays import OUT_DELIVERED, OUT_LOSS, OUT_OUTAGE, OUT_RANGE, ChannelArrays, summary_exact
from channel.link import AOI_KEYS, DUE_EPS_S, LATENCY_KEYS, LinkStats, link_stats_to_wire
from channel.seeding import Purpose, rng_for
from testbed.bus import keys
from testbed.bus.messages import (DELIVERY_TIMINGS, VERSION, Delivery, Truth, beacon_wire, decode_beacon_auth,
                                  decode_start, decode_state, decode_truth, encode_beacon, encode_delivery,
                                  encode_rx_wire, encode_sensor, encode_state, encode_stats, encode_truth)
from testbed.config.scenario import Scenario, channel_names, channel_partition, time_at, vehicle_specs
from testbed.engines.inprocess import Sensing, make_links
from testbed.procs import Inbox, ProcOptions, log, publisher, run_main
from testbed.procs.busio import (Bus, Item, ZenohBus, check_coordinator, expect_of, feeder, gone_feeder, on_ctl,
                                 step_feeder, wait_stop)
from testbed.procs.ghost import GONE_GRACE_S, ghost_spec, ghost_state
from vehicles import attacks
from vehicles.kinematics import KinState, integrate

NAME = keys.CHANNEL
STATS_EVERY_S = 5.0
SENSOR_DEADLINE_STEPS = 0.25
PREPARE_S = 0.005  # real time: deliveries are taken off their links and encoded this long before they are due
HOP_WINDOW = 64  # beacons over which the inbound hop's lower envelope is taken
BUNDLE_DEADLINE_STEPS = 0.25  # receiver timing: a step's bundles go out at the latest this long after its slot
BUNDLE_LEAD_S = 0.002  # ... or this long before the step's earliest beacon is due, if that is sooner
STRAGGLER_IDLE_S = 0.0005  # beacons that come after their step's bundles went: sent once the inbox is idle this long
STRAGGLER_MEMORY_STEPS = 2  # a step whose bundles went is remembered until the input is this many steps past it
STATS = "channel/stats"  # the topic of the link stats
DECIDE_IDLE_S = 0.0005  # vectorised: the beacons taken are decided at once when nothing else came for this long
DECIDE_AHEAD_S = 0.005  # ... but a step's not before this long ahead of its instant (its beacons' generation)
TIMED_WINDOW_S = 0.0005  # timed delivery: packets due within this of the earliest go out in one message per receiver
MAX_TIMED_WINDOW_S = 0.001  # ... at most (half of it is the most a packet goes out early or late)


class ChannelSteps:
    """What both modes share: the links (built as the in-process engine builds them), the sensor
    RNGs, the drop counters by reason, the lost vehicles and their ghosts."""

    def __init__(self, s: Scenario, verifier=None, shard: int | None = None) -> None:
        # a sharded channel (``channel.shards`` > 1, lockstep): this shard decides only the links and
        # sensor readings of the receivers it owns (channel/shards.py), every sender taken in (the halo
        # of this first version is every sender); the links it keeps are make_links' own, seeded by
        # their names, so their fates do not depend on which shard decides them
        self.shard = shard
        self.name = NAME if shard is None else channel_names(s.channel.shards)[shard]
        self.partition = None if shard is None else channel_partition(s)
        # signed beacons (testbed/bus/pki.py): every beacon's signature is checked before it is kept,
        # so a forged early copy of a (sender, step) cannot take the real one's place
        self.verifier = verifier
        self.signing: Counter = Counter()  # verified, and dropped by reason (also in ``dropped`` as tx_<reason>)
        self.specs = vehicle_specs(s)
        self.by_id = {v.id: v for v in self.specs}
        self.ids = [v.id for v in self.specs]
        self.names = frozenset(self.ids)
        # attackers (vehicles/attacks.py): the other ids a transmitter's radio may claim (replay, sybil)
        self.claims = attacks.identities(self.specs)
        self.beacon_names = self.names.union(*self.claims.values())
        self.connected = [v.id for v in self.specs if v.connected]
        self.step_s, self.n_steps, self.integration = s.step_s, s.n_steps, s.integration
        self.own = frozenset(self.ids if shard is None else self.partition.owned[shard])
        self.links = make_links(s, self.specs)
        if shard is not None:
            self.links = {key: link for key, link in self.links.items() if key[1] in self.own}
        self.crossed: dict[str, int] = {}  # a shard's receivers that left its interval: the first tick seen out
        self.inbound = {v.id: [(key, link) for key, link in self.links.items() if key[1] == v.id] for v in self.specs}
        self.outbound = {v.id: [(key, link) for key, link in self.links.items() if key[0] == v.id] for v in self.specs}
        self.rngs = {v.id: rng_for(s.seed, Purpose.SENSOR, v.id) for v in self.specs
                     if v.sensor is not None and v.id in self.own}
        self.dropped: Counter = Counter()
        self.lost: set[str] = set()
        self.remote_lost: set[str] = set()  # a shard: other shards' lost vehicles (their ghosts' truths come in)
        self.ghosts: dict[str, dict] = {}  # id -> {"spec", "state", "from_k", "k"}
        self.stats_every = max(1, round(STATS_EVERY_S / s.step_s))
        self.link_order = {key: i for i, key in enumerate(self.links)}

    def stats_payload(self, k: int, final: bool) -> bytes:
        """The final stats in full (``LinkStats``); the periodic ones carry only the O(1) counters
        (``Link.counts()``: sent, delivered, losses by reason, PDR), since the latency quantiles
        over a whole run cost far too much to recompute every few seconds."""
        stat = (lambda link: link_stats_to_wire(link.stats())) if final else (lambda link: link.counts())
        return encode_stats([{"sender": a, "receiver": b, "stats": stat(link)} for (a, b), link in self.links.items()],
                            dict(sorted(self.dropped.items())), k=k, final=final, extra=self.stats_extra())

    def stats_extra(self) -> dict:
        extra = {"ghosts": {vid: g["from_k"] for vid, g in self.ghosts.items()}}
        if self.shard is not None:
            p = self.partition
            extra["shard"] = {"index": self.shard, "count": p.n_shards, "name": self.name,
                              "receivers": list(p.owned[self.shard]), "bounds_m": list(p.bounds_m),
                              "crossed": dict(self.crossed)}
        if self.verifier is not None:
            extra["signing"] = {"verified": self.signing["verified"],
                                **{r: self.signing[r] for r in ("unsigned", "bad_signature", "unknown_signer", "expired",
                                                                 "replayed")}}
        return extra

    def take_beacon(self, payload: bytes, key_last: str):
        """A ``tx`` payload: ``(beacon, auth)`` if it decodes, is its key's sender's (or an id an
        attacker of the scenario claims: a replay's victim, its sybil identities) and, signing on,
        carries a valid signature of that sender; else None, counted by reason."""
        got = decode_beacon_auth(payload, self.beacon_names)
        if got is None or key_last not in self.connected or (
                got[0].sender != key_last and got[0].sender not in self.claims.get(key_last, ())):
            self.dropped["tx_malformed"] += 1
            return None
        if self.verifier is not None:
            reason = self.verifier.check_signature(*got)
            if reason is not None:
                self.signing[reason] += 1
                self.dropped[f"tx_{reason}"] += 1
                return None
            self.signing["verified"] += 1
            return got
        return got[0], None

    def take_ctl(self, payload: bytes) -> None:
        if not on_ctl(payload):
            self.dropped["ctl_malformed"] += 1

    def step_ghost(self, bus: Bus, vid: str, k: int, reading) -> None:
        """Decide and integrate lost vehicle ``vid`` up to step k (its own controller on ``reading``,
        no V2X), publishing each of its states; a ghost taken over a step behind catches up."""
        g = self.ghosts[vid]
        while g["k"] <= k:
            kk, st = g["k"], g["state"]
            m = ghost_state(g["spec"], st, kk, self.step_s, self.n_steps, reading, g.setdefault("memory", {}))
            bus.put(f"state/{vid}", encode_state(m))
            if kk < self.n_steps:
                g["state"] = integrate(st, m.speed_next_mps, self.step_s, self.integration)
                if self.shard is not None:  # the other shards take the ghost's truth as the vehicle's
                    self.put_ghost_truth(bus, vid, kk + 1, g["state"])
            g["k"] = kk + 1

    def put_ghost_truth(self, bus: Bus, vid: str, k: int, st: KinState) -> None:
        """A shard's ghost: its true state of tick k on ``truth/<vid>``, for the other shards, which
        need every vehicle's position (links to their receivers, sensing) and have no ghost of it."""
        bus.put(f"truth/{vid}", encode_truth(Truth(vid, k, st.position_m, st.speed_mps, st.accel_mps2)))


# --- lockstep -------------------------------------------------------------------------------------
class Lockstep(ChannelSteps):
    """The channel in lockstep: tick k runs once every live vehicle's truth (and beacon) of k is in."""

    def __init__(self, s: Scenario, verifier=None, shard: int | None = None) -> None:
        super().__init__(s, verifier, shard)
        self.truths: dict[int, dict] = {}  # by tick, by vehicle
        self.beacons: dict[int, dict] = {}  # by tick, by sender
        self.k_done = -1
        self.gone: dict[str, float] = {}  # token gone, grace running: {id: wall time}
        self.state_history: dict[str, deque] = {}  # the newest state payloads of each vehicle, undecoded
        self.readings_k: dict[str, tuple[int, object]] = {}  # the sensor reading last handed to each vehicle
        self.extras: dict[str, list] = {}  # per transmitter: its extras (replay, sybil, flood) before its own beacon

    def take(self, bus: Bus, item: Item, k_now: int) -> None:
        """Sort one inbox item while waiting for tick ``k_now``."""
        kind, key_last, payload = item.kind, item.key, item.payload
        check_coordinator(bus, item)
        if kind == "ctl":
            self.take_ctl(payload)
        elif kind == "gone":
            if key_last in self.names and key_last not in self.lost:
                self.gone.setdefault(key_last, bus.now())  # lost for good after GONE_GRACE_S
        elif kind == "state":
            if key_last in self.names:  # decoded only if the vehicle is lost
                self.state_history.setdefault(key_last, deque(maxlen=4)).append(payload)
        elif kind == "truth":
            m = decode_truth(payload, self.names)
            if m is None or m.vehicle != key_last:
                self.dropped["truth_malformed"] += 1
            elif m.k < k_now or m.vehicle in self.truths.get(m.k, ()):
                self.dropped["truth_stale_or_duplicate"] += 1
            else:
                self.truths.setdefault(m.k, {})[m.vehicle] = m
        elif kind == "tx":
            got = self.take_beacon(payload, key_last)  # verified before it is kept (signing on)
            if got is None:
                return
            b = got[0]
            if b.sender != key_last or attacks.is_flood_copy(b):  # an attacker's extra (replay, sybil,
                self.extras.setdefault(key_last, []).append(got)  # flood copy): sent before its own beacon
                return
            if b.seq < k_now or b.sender in self.beacons.get(b.seq, ()):
                self.dropped["tx_stale_or_duplicate"] += 1
                self.extras.pop(key_last, None)
                if self.verifier is not None:  # a validly signed copy of a beacon taken already: a replay
                    self.signing["replayed"] += 1
            else:
                # the transmitter's beacons of the step, in its sending order (vehicles/attacks.py)
                self.beacons.setdefault(b.seq, {})[b.sender] = self.extras.pop(key_last, []) + [got]
        elif kind == "start":  # lockstep needs no start (the truths of tick 0 are the start): checked, counted
            if decode_start(payload) is None:
                self.dropped["start_malformed"] += 1
        elif kind == "step":  # a step message that does not split into its parts (busio.step_feeder)
            self.dropped["step_malformed"] += 1
        else:
            self.dropped[f"{kind}_unexpected"] += 1

    def lose(self, bus: Bus, vid: str) -> None:
        """Vehicle ``vid``'s process is gone: step it as a ghost from the tick after its last state.
        A shard steps only the ghosts of its own receivers, and publishes each one's truth; another
        shard's lost vehicle it goes on taking the truths of (its ghost's, from the owning shard),
        no longer waiting for its beacons."""
        if vid not in self.own:
            self.remote_lost.add(vid)
            log(self.name, f"vehicle {vid} lost; its shard steps it as a ghost (its truths come from there)")
            return
        self.lost.add(vid)
        last = None
        for raw in reversed(self.state_history.get(vid, ())):
            m = decode_state(raw, self.names)
            if m is not None and m.vehicle == vid and m.by == "vehicle" and (last is None or m.k > last.k):
                last = m
        spec = self.by_id[vid]
        if last is None:
            from_k, st = 0, KinState(spec.initial_position_m, spec.initial_speed_mps, 0.0)
        else:
            from_k = last.k + 1
            prev = KinState(last.position_m, last.speed_mps, 0.0)
            st = integrate(prev, last.speed_next_mps, self.step_s, self.integration)
        self.ghosts[vid] = {"spec": ghost_spec(spec), "state": st, "from_k": from_k, "k": from_k}
        log(self.name, f"vehicle {vid} lost; stepping it as a ghost from tick {from_k}")
        if self.shard is not None and from_k > self.k_done:  # (a catch-up below publishes the later ones)
            self.put_ghost_truth(bus, vid, from_k, st)
        k_done = self.k_done
        if from_k <= k_done:  # it died after its truth of k_done but before its state: catch up
            self.step_ghost(bus, vid, k_done, self.readings_k.get(vid, (k_done, None))[1])

    def wait_tick(self, bus: Bus, k: int) -> None:
        """Take in items until every live vehicle's truth and every live connected vehicle's beacon
        of tick k are in; a vehicle whose token went is lost once its grace is out."""
        while True:
            for vid, at in list(self.gone.items()):
                if bus.now() >= at + GONE_GRACE_S:
                    del self.gone[vid]
                    self.lose(bus, vid)
            live = [vid for vid in self.ids if vid not in self.lost]
            have_t = self.truths.get(k, {})
            have_b = self.beacons.get(k, {})
            if all(vid in have_t for vid in live) and all(
                    vid in have_b for vid in self.connected if vid not in self.lost and vid not in self.remote_lost):
                return
            if self.gone:  # a vehicle's token went: wait out the grace for its last messages in flight
                item = bus.get_until(min(self.gone.values()) + GONE_GRACE_S, f"truth and tx of tick {k}")
                if item is None:
                    continue
            else:
                # a truth wakes it only once every missing truth may be in (an attacker's extras and
                # a later tick's only wake it early); a beacon at once, so its signature is checked
                # while the others are still on their way
                expect_of(bus)(sum(vid not in have_t for vid in live))
                item = bus.get(f"truth and tx of tick {k}")
            self.take(bus, item, k)

    def step(self, bus: Bus, k: int) -> None:
        """Tick k: wait for its inputs, then the engine's phases 1-3 and one ``rx`` per live vehicle
        (a ghost is stepped instead); the periodic stats."""
        t = time_at(k, self.step_s)
        bus.check(f"stepping tick {k}")  # with every vehicle a ghost nothing below waits on the inbox
        self.wait_tick(bus, k)
        got_truth = self.truths.pop(k, {})
        got_tx = self.beacons.pop(k, {})
        states = {}
        for vid in self.ids:
            if vid in self.ghosts and vid not in got_truth:
                states[vid] = self.ghosts[vid]["state"]
            else:
                m = got_truth[vid]
                states[vid] = KinState(m.position_m, m.speed_mps, m.accel_mps2)
        if self.shard is not None:
            self.check_regions(states, k)
        for spec in self.specs:  # 1. tx (the engine's order; a shard's links are only its receivers')
            if spec.connected and spec.id in got_tx:
                own = states[spec.id].position_m  # the radio's true distance, whatever a beacon claims
                for beacon_auth in got_tx[spec.id]:  # (beacon, its auth): the auth travels with it
                    for (_, rxid), link in self.outbound[spec.id]:
                        distance = abs(states[rxid].position_m - own)
                        link.send(beacon_auth, gen_time_s=t, distance_m=distance)
        own = self.own
        delivered = {spec.id: [b for _, link in self.inbound[spec.id] for b in link.pop_due(t)]
                     for spec in self.specs if spec.id in own}  # 2. deliver
        sensing = Sensing(self.specs, states)
        signed = self.verifier is not None
        wire: dict[int, dict] = {}  # each delivered (beacon, auth) as its JSON object, built once for all receivers
        for spec in self.specs:  # 3. sense, then hand over
            if spec.id not in own:
                continue  # another shard's receiver
            reading = sensing.reading(spec, self.rngs.get(spec.id))
            self.readings_k[spec.id] = (k, reading)
            if spec.id in self.ghosts and self.ghosts[spec.id]["from_k"] <= k:
                self.step_ghost(bus, spec.id, k, reading)
            elif spec.id not in self.lost:
                beacons = []
                for p in delivered[spec.id]:
                    obj = wire.get(id(p))  # (every p is alive in ``delivered`` until the tick's end)
                    if obj is None:
                        obj = wire[id(p)] = beacon_wire(p[0], p[1] if signed else None)
                    beacons.append(obj)
                bus.put(f"rx/{spec.id}", encode_rx_wire(spec.id, k, beacons, reading))
        self.k_done = k
        if k % self.stats_every == 0 and k < self.n_steps:
            bus.put(STATS, self.stats_payload(k, final=False))

    def check_regions(self, states: dict[str, KinState], k: int) -> None:
        """A shard: note (once per receiver, counted in its stats' ``shard.crossed``, a warning in its
        log) each receiver of its own now outside its interval. It keeps deciding that receiver's
        links: with every sender taken in the numbers stay right; migrating it is not built."""
        lo, hi = self.partition.interval_m(self.shard)
        for vid in self.own:
            if vid not in self.crossed and not lo <= states[vid].position_m < hi:
                self.crossed[vid] = k
                log(self.name, f"WARNING: receiver {vid} left this shard's interval [{lo:g}, {hi:g}) m at tick {k} "
                               f"(position {states[vid].position_m:.2f} m); this shard keeps deciding its links "
                               "(it takes in every sender, so its numbers stay right; migration is not built)")

    def run(self, bus: Bus) -> int:
        """Every tick, the final stats, then the wait for the coordinator's stop."""
        n = self.n_steps
        for k in range(n + 1):
            self.step(bus, k)
        bus.put(STATS, self.stats_payload(n, final=True))
        shard = "" if self.shard is None else (
            f", receivers {sorted(self.own)}, {len(self.links)} links, {len(self.crossed)} left the interval")
        log(self.name, f"done: {n + 1} steps, dropped {dict(self.dropped)}, ghosts {sorted(self.ghosts)}{shard}")
        wait_stop(bus)
        return 0


# --- real time, vectorised: every link's fate of a step in one pass --------------------------------
class VecLinks:
    """The links of a real-time run as arrays (``channel.arrays.ChannelArrays``, one replica):
    slot ``i`` is the i-th link of ``make_links`` (senders in scenario order, then receivers), its
    draws the ``Link``'s own streams, so ``decide`` gives each packet the fate, drawn latency and
    due time ``Link.send`` would for the same sequence of sends. The stats are kept as arrays and
    records (``stats`` / ``counts``: ``Link.stats()`` / ``Link.counts()`` per slot); the age of
    information is that of ``pop_due`` at the due times, as ``Realtime.retire`` does with links,
    worked out from the due times at the end."""

    def __init__(self, s: Scenario, ids: list[str], keys: list[tuple[str, str]]) -> None:
        index = {vid: i for i, vid in enumerate(ids)}
        self.keys = keys
        self.tx = np.array([index[a] for a, _ in keys], dtype=np.intp)
        self.rx = np.array([index[b] for _, b in keys], dtype=np.intp)
        n = s.n_steps
        times = np.array([time_at(k, s.step_s) for k in range(n + 1)])
        self.arrays = ChannelArrays([s], keys, n, s.step_s, self.tx, self.rx, times)
        N = len(keys)
        self.sent = np.zeros(N, dtype=np.int64)
        self.by_outcome = {code: np.zeros(N, dtype=np.int64) for code in (OUT_DELIVERED, OUT_RANGE, OUT_OUTAGE, OUT_LOSS)}
        self.run = np.zeros(N, dtype=np.int64)  # the current run of packets not delivered
        self.bursts: list[tuple[np.ndarray, np.ndarray]] = []  # (slots, lengths) of the runs ended by a delivery
        self.packets: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # (slots, gen, drawn, due)

    def decide(self, sender_rows: np.ndarray, gen_s: np.ndarray, position_m: np.ndarray,
               rx_position_m: np.ndarray, rx_live: np.ndarray):
        """One packet per sender of ``sender_rows`` (vehicle indices, at most one each): on every
        link to a receiver that was live (``rx_live``, rows: one per sender) when the beacon was
        taken, the distance to that receiver's newest position then (``rx_position_m``, NaN: none
        yet, distance 0). Returns (delivered slots, the row of each, drawn, due)."""
        row_of = np.full(len(rx_live[0]), -1, dtype=np.intp)
        row_of[sender_rows] = np.arange(len(sender_rows))
        r = row_of[self.tx]
        sent = r >= 0
        rr = np.where(sent, r, 0)
        sent &= rx_live[rr, self.rx]
        d = np.abs(rx_position_m[rr, self.rx] - position_m[rr])
        d = np.where(np.isnan(d), 0.0, d)
        out, drawn, due = self.arrays.send_sent(gen_s[rr], d, sent)
        self.sent += sent
        for code, count in self.by_outcome.items():
            count += out == code
        delivered = out == OUT_DELIVERED
        self.run += sent & ~delivered
        ended = delivered & (self.run > 0)
        if ended.any():
            self.bursts.append((np.flatnonzero(ended), self.run[ended]))
        self.run[delivered] = 0
        idx = np.flatnonzero(delivered)
        self.packets.append((idx, gen_s[rr[idx]], drawn[idx], due[idx]))
        return idx, rr[idx], drawn[idx], due[idx]

    def counts(self) -> list[dict]:
        """``Link.counts()`` of every slot."""
        cols = [self.sent.tolist()] + [self.by_outcome[c].tolist() for c in (OUT_DELIVERED, OUT_RANGE, OUT_OUTAGE, OUT_LOSS)]
        return [{"sent": s, "delivered": d, "lost_range": lr, "lost_outage": lo, "lost_loss": ll,
                 "pdr": (d / s) if s else None} for s, d, lr, lo, ll in zip(*cols)]

    def stats(self, pop_limit_s: float) -> list[LinkStats]:
        """``Link.stats()`` of every slot, the packets with due time up to ``pop_limit_s`` (run
        clock) taken off at their due times (grouped as ``Realtime.retire`` groups them: the
        earliest due time and every one within ``DUE_EPS_S`` of it, one ``pop_due`` each)."""
        N = len(self.keys)
        cat = [np.concatenate([p[i] for p in self.packets]) if self.packets else np.zeros(0) for i in range(4)]
        slots, gen, drawn, due = cat[0].astype(np.intp), cat[1], cat[2], cat[3]
        by_slot = np.argsort(slots, kind="stable")  # each slot's packets in send order
        bounds = np.searchsorted(slots[by_slot], np.arange(N + 1))
        aoi = self._aoi(slots, gen, due, pop_limit_s)
        hist: list[dict] = [{} for _ in range(N)]
        for sl, ln in self.bursts:
            for i, x in zip(sl.tolist(), ln.tolist()):
                hist[i][x] = hist[i].get(x, 0) + 1
        counts = self.counts()
        run = self.run.tolist()
        out = []
        for i in range(N):
            mine = by_slot[bounds[i]:bounds[i + 1]]
            h = hist[i]
            if run[i]:
                h[run[i]] = h.get(run[i], 0) + 1
            nb = sum(h.values())
            c = counts[i]
            out.append(LinkStats(
                sent=c["sent"], delivered=c["delivered"], lost_range=c["lost_range"], lost_outage=c["lost_outage"],
                lost_loss=c["lost_loss"], pdr=c["pdr"], burst_hist=dict(sorted(h.items())),
                mean_burst_len=sum(k * v for k, v in h.items()) / nb if nb else None, max_burst_len=max(h) if h else 0,
                latency_s=summary_exact(due[mine] - gen[mine], LATENCY_KEYS),
                latency_drawn_s=summary_exact(drawn[mine], LATENCY_KEYS), aoi_s=summary_exact(aoi[i], AOI_KEYS)))
        return out

    def _aoi(self, slots, gen, due, limit_s: float) -> list[np.ndarray]:
        """Each slot's age-of-information samples: ``retire``'s ``pop_due(target + DUE_EPS_S)``
        per group of due times (the earliest left, and every one within ``DUE_EPS_S`` of it), on
        each link with a packet in the group, for the groups whose target is within ``limit_s``."""
        N = len(self.keys)
        order = np.argsort(due, kind="stable")
        d = due[order]
        if d.size:
            start = np.concatenate([[True], d[1:] > d[:-1] + DUE_EPS_S])
            group = np.cumsum(start) - 1
            target = d[start]
            if not (d <= target[group] + DUE_EPS_S).all():  # a chain of near ties longer than DUE_EPS_S
                group, target = _greedy_groups(d)
            keep = target[group] <= limit_s
        else:
            group, target, keep = np.zeros(0, dtype=np.intp), np.zeros(0), np.zeros(0, dtype=bool)
        s_sorted, g_sorted, gen_sorted = slots[order][keep], group[keep], gen[order][keep]
        by = np.lexsort((g_sorted, s_sorted))  # per slot, by group
        s_sorted, g_sorted, gen_sorted = s_sorted[by], g_sorted[by], gen_sorted[by]
        bounds = np.searchsorted(s_sorted, np.arange(N + 1))
        out = []
        for i in range(N):
            a, b = bounds[i], bounds[i + 1]
            if a == b:
                out.append(np.zeros(0))
                continue
            g = g_sorted[a:b]
            newest = np.maximum.accumulate(gen_sorted[a:b])
            last = np.concatenate([g[1:] != g[:-1], [True]])  # the newest after each group's pop
            out.append((target[g[last]] + DUE_EPS_S) - newest[last])
        return out


def _greedy_groups(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``retire``'s grouping of sorted due times, one at a time (the rare case the chain grouping
    of ``VecLinks._aoi`` does not equal it)."""
    group = np.empty(d.size, dtype=np.intp)
    targets: list[float] = []
    for i, x in enumerate(d.tolist()):
        if not targets or x > targets[-1] + DUE_EPS_S:
            targets.append(x)
        group[i] = len(targets) - 1
    return group, np.array(targets)


_BEACON_HEAD = b'{"v":%d,"type":"beacon",' % VERSION


def beacon_bytes(b, auth=None) -> bytes:
    """A beacon as a bundle carries it (with its signer and signature, if any): ``encode_beacon``
    without its version and type."""
    raw = encode_beacon(b, auth)
    if not raw.startswith(_BEACON_HEAD):  # pragma: no cover - messages.py changed its layout
        raise ValueError("encode_beacon no longer starts with its version and type")
    return b"{" + raw[len(_BEACON_HEAD):]


def delivery_bytes(receiver: str, beacons: list[bytes], drawn_s: list[float], due_s: list[float], timing: str) -> bytes:
    """``encode_delivery`` of a bundle whose beacons are already encoded (``beacon_bytes``, once
    per step, shared by every receiver): the same bytes
    (tests/unit/test_channel_vectorised.py checks), without the per-beacon dict work."""
    for x in drawn_s + due_s:
        if not math.isfinite(x):
            raise ValueError(f"refusing to encode a non-finite float ({x})")
    head = orjson.dumps({"v": VERSION, "type": "delivery", "receiver": receiver, "timing": timing})
    return b"".join((head[:-1], b',"beacons":[', b",".join(beacons), b'],"drawn_latency_s":', orjson.dumps(drawn_s),
                     b',"due_s":', orjson.dumps(due_s), b"}"))


# --- real time ------------------------------------------------------------------------------------
def timed_window_problem(window_s: float) -> str | None:
    """Why ``window_s`` is no timed delivery's window (``--timed-window-s``), or None."""
    if math.isfinite(window_s) and 0.0 <= window_s <= MAX_TIMED_WINDOW_S:
        return None
    return f"must be in [0, {MAX_TIMED_WINDOW_S}] s, got {window_s!r}"


class Realtime(ChannelSteps):
    """The channel in real time: beacons into their links as they come; the delivered ones sent to
    their receivers in one bundle per receiver per step with their due times (``receiver``
    timing), or published at their due wall time (``timed``); the sensor readings of each step
    once its truths are in (or at a deadline)."""

    def __init__(self, s: Scenario, delivery: str = "receiver", vectorised: bool = True, verifier=None,
                 shard: int | None = None, timed_window_s: float = TIMED_WINDOW_S) -> None:
        super().__init__(s, verifier, shard)
        if delivery not in DELIVERY_TIMINGS:
            raise ValueError(f"delivery must be one of {', '.join(DELIVERY_TIMINGS)}, got {delivery!r}")
        if (why := timed_window_problem(timed_window_s)) is not None:
            raise ValueError(f"the timed delivery's window {why}")
        self.delivery = delivery
        self.timed_window_s = timed_window_s
        # receiver timing: every link's fate of a step in one pass (VecLinks); timed: per link. With
        # attackers, per link too: the arrays hold one packet per link per step, and no jam delay
        self.vectorised = vectorised and delivery == "receiver" and not s.attackers
        self.extras: dict[str, list] = {}  # per transmitter: its extras (replay, sybil, flood) before its own beacon
        if self.vectorised:
            self.vec = VecLinks(s, self.ids, list(self.links))
            self.index = {vid: i for i, vid in enumerate(self.ids)}
            self.pos = np.full(len(self.ids), math.nan)  # the newest truth's position of each vehicle (NaN: none)
            self.live = np.ones(len(self.ids), dtype=bool)  # not lost
            self.pending: dict[int, list] = {}  # per step: the beacons taken, not yet decided
            self.step_beacons: dict[int, list[bytes]] = {}  # per step: the decided beacons, encoded once
        self.t0: float | None = None  # the wall time of step 0 (the coordinator's start)
        self.latest: dict[str, tuple[int, KinState]] = {}  # the newest truth of each vehicle, with its step
        self.sensor_k = 0  # the next step whose sensor readings are due
        self.hop_s = 0.0  # one-hop transport latency: the lower envelope of the beacons' inbound hops
        self.hops: deque = deque(maxlen=HOP_WINDOW)
        self.due_heap: list[tuple[float, tuple[str, str]]] = []  # (delivery time, link) of every pending packet
        self.next_stats = STATS_EVERY_S
        self.last_seq: dict[str, int] = {}  # the newest beacon (seq = step) taken in of each sender
        # receiver timing: per step, per receiver, the delivered beacons not yet sent: (beacon, drawn, due)
        self.bundles: dict[int, dict[str, list]] = {}
        self.bundle_first_due: dict[int, float] = {}  # per step: the earliest due time in its bundles
        self.tx_in: dict[int, set[str]] = {}  # per step: the senders whose beacon of it is in
        self.bundle_lag_max_s = 0.0  # the longest a step's bundles went out after its slot
        self.bundle_lag_max_k = -1  # ... and which step
        self.flushed: set[int] = set()  # the recent steps whose bundles went out (at their deadline)

    def stats_payload(self, k: int, final: bool) -> bytes:
        """``ChannelSteps.stats_payload``, from the arrays when vectorised (the packets due by the
        run's end taken off at their due times, as ``retire`` does)."""
        if not self.vectorised:
            return super().stats_payload(k, final)
        stats = ([link_stats_to_wire(st) for st in self.vec.stats(self.end_unix_s() - self.t0)] if final
                 else self.vec.counts())
        return encode_stats([{"sender": a, "receiver": b, "stats": st} for (a, b), st in zip(self.links, stats)],
                            dict(sorted(self.dropped.items())), k=k, final=final, extra=self.stats_extra())

    def take(self, bus: Bus, item: Item) -> None:
        """Sort one inbox item: a beacon goes into its links at once (vectorised: with the others
        of its step, ``decide``)."""
        kind, key_last, payload = item.kind, item.key, item.payload
        names, lost, latest = self.names, self.lost, self.latest
        check_coordinator(bus, item)
        if kind == "ctl":
            self.take_ctl(payload)
        elif kind == "gone":
            if key_last in names and key_last not in self.own and key_last not in self.remote_lost:
                self.remote_lost.add(key_last)  # another shard's: its ghost's truths come from there
                log(self.name, f"vehicle {key_last} lost; its shard steps it as a ghost (its truths come from there)")
            elif key_last in names and key_last not in lost:
                lost.add(key_last)
                if self.vectorised:
                    self.live[self.index[key_last]] = False
                if key_last in latest:
                    k_last, st = latest[key_last]
                    self.ghosts[key_last] = {"spec": ghost_spec(self.by_id[key_last]), "state": st,
                                             "from_k": k_last, "k": k_last}
                    log(self.name, f"vehicle {key_last} lost; stepping it as a ghost from step {k_last} (real time)")
                else:
                    log(self.name, f"vehicle {key_last} lost before its first step: taken off the road")
        elif kind == "start":
            m = decode_start(payload)
            if m is None:
                self.dropped["start_malformed"] += 1
            elif self.t0 is None:
                self.t0 = m[0]
        elif kind == "truth":
            m = decode_truth(payload, names)
            if m is None or m.vehicle != key_last:
                self.dropped["truth_malformed"] += 1
            elif m.vehicle not in lost and (m.vehicle not in latest or m.k > latest[m.vehicle][0]):
                latest[m.vehicle] = (m.k, KinState(m.position_m, m.speed_mps, m.accel_mps2))
                if self.vectorised:
                    self.pos[self.index[m.vehicle]] = m.position_m
            else:
                self.dropped["truth_stale_or_duplicate"] += 1
        elif kind == "tx":
            self.take_tx(item)
        elif kind == "state":
            pass  # recorded by the coordinator
        elif kind == "step":  # a step message that does not split into its parts (busio.step_feeder)
            self.dropped["step_malformed"] += 1
        else:
            self.dropped[f"{kind}_unexpected"] += 1

    def take_tx(self, item: Item) -> None:
        """A beacon: through each of its sender's links (the fate of the packet is decided now);
        the delivered ones go into the receivers' bundles of its step (``receiver`` timing) and,
        either way, onto the due-time heap."""
        if self.t0 is None:
            self.dropped["tx_malformed"] += 1
            return
        got = self.take_beacon(item.payload, item.key)  # verified before it is kept (signing on)
        if got is None:
            return
        b, auth = got
        if b.sender != item.key or attacks.is_flood_copy(b):  # an attacker's extra (replay, sybil, flood
            # copy): goes out with its own beacon
            self.extras.setdefault(item.key, []).append(got)
            return
        if b.seq <= self.last_seq.get(b.sender, -1):
            self.extras.pop(item.key, None)
            self.dropped["tx_stale_or_duplicate"] += 1
            if self.verifier is not None:  # a validly signed copy of a beacon taken already: a replay
                self.signing["replayed"] += 1
            return
        if self.vectorised and b.seq > self.n_steps:  # the arrays hold one packet per link per step of the run
            self.dropped["tx_beyond_run"] += 1
            return
        self.last_seq[b.sender] = b.seq
        # the smallest recent inbound hop is the transport alone (no sender lateness, no
        # queueing here): the outbound hop to the receiver costs about as much. A beacon sent
        # ahead of its generation time (this testbed's real-time vehicles send a step ahead,
        # testbed/procs/vehicle.py) measures 0: against them a timed delivery is a hop late
        self.hops.append(max(0.0, item.arrived_unix_s - (self.t0 + b.gen_time_s)))
        self.hop_s = min(self.hops)
        if self.vectorised:  # decided with the others of its step (decide), on the receivers as they are now
            self.pending.setdefault(b.seq, []).append((self.index[b.sender], b, self.pos.copy(), self.live.copy(), auth))
            self.bundles.setdefault(b.seq, [])
            self.tx_in.setdefault(b.seq, set()).add(b.sender)
            return
        lost, latest = self.lost, self.latest
        bundles = self.bundles.setdefault(b.seq, {}) if self.delivery == "receiver" else None
        # the sender's true position: its truth of this step; else an honest beacon's position (the
        # same), an attacker's newest truth (its claim may lie)
        truth = latest.get(b.sender)
        if truth is not None and (truth[0] == b.seq or self.by_id[b.sender].attacks):
            own = truth[1].position_m
        else:
            own = b.position_m
        gen = b.gen_time_s  # extras go out with the transmitter's beacon of this step: its time
        for pb, pauth in self.extras.pop(item.key, []) + [got]:
            for (_, rxid), link in self.outbound[b.sender]:
                if rxid in lost:
                    continue
                # the receiver's newest truth (none yet at the very start: distance 0)
                distance = abs(latest[rxid][1].position_m - own) if rxid in latest else 0.0
                box = [pb, 0.0, 0.0, pauth]  # the payload on the link: (beacon, drawn latency, due time, auth)
                due_s = link.send(box, gen_time_s=gen, distance_m=distance)
                if due_s is not None:
                    box[1], box[2] = link.last_drawn_latency_s, due_s
                    heapq.heappush(self.due_heap, (due_s, (b.sender, rxid)))
                    if bundles is not None:
                        bundles.setdefault(rxid, []).append(box)
                        first = self.bundle_first_due.get(b.seq)
                        if first is None or due_s < first:
                            self.bundle_first_due[b.seq] = due_s
        self.tx_in.setdefault(b.seq, set()).add(b.sender)

    def auth_of(self, boxes) -> tuple:
        """The auth of each beacon of ``boxes`` (signing on), else () (none signed)."""
        return tuple(box[3] for box in boxes) if self.verifier is not None else ()

    # --- vectorised: the fates of the beacons taken, one pass per step --------------------------------
    def decide(self, upto: int | None = None) -> None:
        """Decide the beacons taken and not yet decided (of the steps up to ``upto``), one
        ``VecLinks.decide`` per step in step order (so each link sees its packets in send order);
        the delivered ones go into their step's bundles, each sender's beacon encoded once."""
        for k in sorted(self.pending):
            if upto is not None and k > upto:
                break
            entries = self.pending.pop(k)
            idx, row, drawn, due = self.vec.decide(
                np.array([e[0] for e in entries], dtype=np.intp), np.array([e[1].gen_time_s for e in entries]),
                np.array([e[1].position_m for e in entries]), np.stack([e[2] for e in entries]),
                np.stack([e[3] for e in entries]))
            encoded = self.step_beacons.setdefault(k, [])
            offset = len(encoded)
            encoded.extend(beacon_bytes(e[1], e[4]) for e in entries)
            if idx.size:
                self.bundles.setdefault(k, []).append((self.vec.rx[idx], row + offset, drawn, due))
                first = float(due.min())
                if first < self.bundle_first_due.get(k, math.inf):
                    self.bundle_first_due[k] = first

    def send_bundles(self, bus: Bus, k: int) -> None:
        """Step k's bundles, one ``rx/<receiver>`` message per receiver with something for it."""
        if not self.vectorised:
            for rxid, got in self.bundles.pop(k).items():
                if got and rxid not in self.lost:
                    bus.put(f"rx/{rxid}", encode_delivery(Delivery(
                        rxid, tuple(box[0] for box in got), tuple(box[1] for box in got),
                        tuple(box[2] for box in got), "receiver", self.auth_of(got))))
            return
        self.decide(upto=k)
        parts = self.bundles.pop(k)
        encoded = self.step_beacons.pop(k, [])
        if not parts:
            return
        recv, rank, drawn, due = (np.concatenate([p[i] for p in parts]) for i in range(4))
        order = np.lexsort((rank, recv))  # per receiver, in the order the beacons were taken
        recv, rank, drawn, due = recv[order], rank[order].tolist(), drawn[order].tolist(), due[order].tolist()
        cuts = np.flatnonzero(recv[1:] != recv[:-1]) + 1
        for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(rank)]):
            rxid = self.ids[recv[a]]
            if rxid not in self.lost:
                bus.put(f"rx/{rxid}", delivery_bytes(rxid, [encoded[i] for i in rank[a:b]], drawn[a:b], due[a:b],
                                                     "receiver"))

    # --- receiver timing: bundles at send time, the links' pops on the run's clock -------------------
    def bundle_deadline(self, k: int) -> float:
        """The wall time step k's bundles go out at the latest: ``BUNDLE_DEADLINE_STEPS`` after
        its slot, or ``BUNDLE_LEAD_S`` before its earliest beacon is due, whichever is first."""
        t0, first = self.t0, self.bundle_first_due.get(k, math.inf)
        return min(t0 + time_at(k, self.step_s) + BUNDLE_DEADLINE_STEPS * self.step_s, t0 + first - BUNDLE_LEAD_S)

    def flush_bundles(self, bus: Bus, seen_unix_s: float, idle: bool) -> None:
        """Send each step's bundles (one ``rx/<receiver>`` message per receiver) once every live
        connected sender's beacon of the step is in, or once the input taken in reaches the
        step's bundle deadline (``seen_unix_s``: the arrival of the last item taken, the wall
        clock when none was waiting), so a channel running behind first takes the beacons that
        arrived in time, and so does not split a step into one message per beacon. Beacons of a
        step whose bundles went already (stragglers) go out together once the inbox is empty
        (``idle``: nothing came for ``STRAGGLER_IDLE_S``), the step is complete, or the input
        reaches a step past the deadline: never one message per beacon, even when the channel
        runs more than the latency behind (each bundle is a put per receiver: sent per
        straggler, at N = 100 they kept the channel behind for the rest of the run,
        docs/performance.md "scale")."""
        if not self.bundles:
            return
        now, t0 = bus.now(), self.t0
        live = None
        silent = self.lost if not self.remote_lost else self.lost | self.remote_lost  # (their beacons stopped)
        for k in sorted(self.bundles):
            have = self.tx_in.get(k, ())
            complete = False
            if len(have) >= len(self.connected) - len(silent):  # cheap: else surely not all in yet
                live = [vid for vid in self.connected if vid not in silent] if live is None else live
                complete = all(vid in have for vid in live)
            if not complete:
                if k in self.flushed:
                    if not idle and seen_unix_s < self.bundle_deadline(k) + self.step_s:
                        continue
                elif seen_unix_s < self.bundle_deadline(k):
                    continue
            self.send_bundles(bus, k)
            self.bundle_first_due.pop(k, None)
            self.flushed.add(k)
            lag = now - (t0 + time_at(k, self.step_s))
            if lag > self.bundle_lag_max_s:
                self.bundle_lag_max_s, self.bundle_lag_max_k = lag, k
        # forget the steps the input is well past, on the input's time: a channel running behind
        # takes a step's stragglers long after its slot, and forgetting the step by the clock made
        # each of them look like a new step past its deadline, sent on its own
        k_in = (seen_unix_s - t0) / self.step_s
        for k in [k for k in self.tx_in if k < k_in - STRAGGLER_MEMORY_STEPS and k not in self.bundles]:
            del self.tx_in[k]  # a straggler of a step this old goes out as one anyway
            self.flushed.discard(k)

    def retire(self, now_unix_s: float) -> None:
        """Take the packets off their links whose due time has passed on the run's clock, in due
        order, exactly as the timed delivery does at their due times (``pop_due(due)``), so the
        links' stats (age of information included) are those of a delivery at the due time."""
        if self.vectorised:  # VecLinks.stats takes them off at their due times
            return
        due_heap, limit = self.due_heap, now_unix_s - self.t0
        while due_heap and due_heap[0][0] <= limit:
            target = due_heap[0][0]
            ready = set()
            while due_heap and due_heap[0][0] <= target + DUE_EPS_S:
                ready.add(heapq.heappop(due_heap)[1])
            for key in sorted(ready, key=self.link_order.__getitem__):
                self.links[key].pop_due(target + DUE_EPS_S)

    # --- timed delivery: the channel publishes at the due time ---------------------------------------
    def deliver_next(self, bus: Bus) -> None:
        """The packets of the earliest due time and of every due time up to ``timed_window_s``
        after it: taken off their links and encoded now (up to PREPARE_S ahead), one message per
        receiver, published midway between the first and the last of those due times, less the
        transport's hop (so each goes out at most half the window early or late; a lone due time
        at its own). Each due time's packets are taken off their links at that due time, as
        without the window, so the links' stats (age of information included) do not depend on
        it. Doing the work ahead keeps this thread free at the due time, when every vehicle's new
        messages come in (their arrival times, and so the hop estimate, are taken by the
        callbacks under the GIL); the window spares it a put per due time when the due times are
        dense (a put costs more than the rest of a packet's relay: docs/performance.md, relay).
        A packet taken in while waiting for the publication (a latency shorter than PREPARE_S plus
        the hop) whose due time falls before the last of the window goes out right after these,
        as one due before the first always did: with such latencies the timed delivery is late
        anyway, and ``--timed-window-s 0`` narrows it to the old case."""
        due_heap, link_order = self.due_heap, self.link_order
        first = due_heap[0][0]
        targets: list[tuple[float, set]] = []  # the window's due times, each with its links
        # (past the run's end too: without the window those are prepared PREPARE_S ahead and sent
        # as well, and the window is shorter than that)
        while due_heap and due_heap[0][0] <= first + self.timed_window_s + DUE_EPS_S:
            d, key = heapq.heappop(due_heap)
            if targets and d <= targets[-1][0] + DUE_EPS_S:
                targets[-1][1].add(key)
            else:
                targets.append((d, {key}))
        due: dict[str, list] = {}
        for target, ready in targets:
            for key in sorted(ready, key=link_order.__getitem__):  # the links' own order
                due.setdefault(key[1], []).extend(self.links[key].pop_due(target + DUE_EPS_S))
        out = [(f"rx/{b}", encode_delivery(Delivery(b, tuple(box[0] for box in got), tuple(box[1] for box in got),
                                                    tuple(box[2] for box in got), "timed", self.auth_of(got))))
               for b, got in due.items() if got and b not in self.lost]  # one message per receiver
        publish_at = self.t0 + (first + targets[-1][0]) / 2 - self.hop_s
        while (item := bus.get_until(publish_at - 0.0005, "channel input")) is not None:
            self.take(bus, item)  # a packet due by then is delivered right after these
        bus.sleep_until(publish_at)
        for topic, payload in out:
            bus.put(topic, payload)

    def sense(self, bus: Bus, all_in: bool) -> None:
        """The sensor readings of step ``sensor_k`` from the newest truths (a ghost's state where
        its own stepping put it), published on ``sensor/<id>``; a ghost is stepped on its reading."""
        sensor_k = self.sensor_k
        for vid, g in self.ghosts.items():  # a ghost is where its own stepping put it
            if g["k"] <= sensor_k:
                self.latest[vid] = (sensor_k, g["state"])
                if self.vectorised:
                    self.pos[self.index[vid]] = g["state"].position_m
        states = {vid: st for vid, (_, st) in self.latest.items()}
        present = [spec for spec in self.specs if spec.id in states]
        sensing = Sensing(present, states)
        own = self.own
        for spec in present:
            if spec.id not in own:
                continue  # another shard's receiver
            reading = sensing.reading(spec, self.rngs.get(spec.id))
            if spec.id in self.ghosts:
                self.step_ghost(bus, spec.id, sensor_k, reading)
            else:
                bus.put(f"sensor/{spec.id}", encode_sensor(spec.id, sensor_k, reading))
        self.sensor_k = sensor_k + 1
        if not all_in:
            self.dropped["sensor_step_with_late_truths"] += 1

    def end_unix_s(self) -> float:
        """The wall time the run ends: a step after the last slot."""
        return self.t0 + time_at(self.n_steps, self.step_s) + self.step_s

    def next_wake(self, now_unix_s: float) -> float:
        """The wall time of the next thing to do besides taking input: a bundle deadline, or for
        stragglers ``STRAGGLER_IDLE_S`` from now (``receiver``); the preparation of the next due
        delivery (``timed``)."""
        if self.delivery == "receiver":
            flushed = self.flushed
            wake = min((now_unix_s + STRAGGLER_IDLE_S if k in flushed else self.bundle_deadline(k)
                        for k in self.bundles), default=math.inf)
            if self.vectorised and self.pending:
                first = self.t0 + time_at(min(self.pending), self.step_s) - DECIDE_AHEAD_S
                wake = min(wake, max(now_unix_s + DECIDE_IDLE_S, first))
            return wake
        due_heap = self.due_heap
        return self.t0 + due_heap[0][0] - self.hop_s - PREPARE_S if due_heap else math.inf

    def turn(self, bus: Bus) -> bool:
        """One turn of the loop: take one item (or none by the next deadline), deliver what is
        due (``receiver``: send the bundles that are complete or at their deadline; ``timed``:
        publish the earliest due packets), sense the step whose truths are in (or whose deadline
        passed), the periodic stats. False once the run's end is reached."""
        t0, dt = self.t0, self.step_s
        now = bus.now()
        end = self.end_unix_s()
        if now >= end:
            return False
        sensor_deadline = t0 + time_at(self.sensor_k, dt) + SENSOR_DEADLINE_STEPS * dt
        wait_to = min(self.next_wake(now), sensor_deadline, end)
        item = bus.get_until(wait_to, "channel input")
        if item is not None:
            self.take(bus, item)
        # the time the input taken in has reached (a channel running behind judges its deadlines
        # on it, so it first takes what arrived in time): the last item's arrival, else the time
        # waited for (nothing arrived by it; later items may be queued if the channel is behind)
        seen = wait_to if item is None else item.arrived_unix_s
        if self.delivery == "receiver":
            if self.vectorised and self.pending and item is None:  # idle: decide what was taken, of the
                # steps whose instant is near (a step sent ahead is decided once, when it is complete)
                self.decide(upto=math.floor((bus.now() + DECIDE_AHEAD_S - t0) / dt + 1e-9))
            self.flush_bundles(bus, seen, item is None)
            self.retire(bus.now())
        elif self.due_heap and bus.now() >= t0 + self.due_heap[0][0] - self.hop_s - PREPARE_S:
            self.deliver_next(bus)
        sensor_k = self.sensor_k
        all_in = all(self.latest.get(vid, (-1,))[0] >= sensor_k for vid in self.ids if vid not in self.lost)
        if sensor_k <= self.n_steps and (
                all_in or seen >= t0 + time_at(sensor_k, dt) + SENSOR_DEADLINE_STEPS * dt):
            self.sense(bus, all_in)
        if bus.now() - t0 >= self.next_stats:
            bus.put(STATS, self.stats_payload(self.sensor_k, final=False))
            self.next_stats += STATS_EVERY_S
        return True

    def run(self, bus: Bus) -> int:
        """Wait for the coordinator's start, turn until a step after the last slot, the final
        stats, then the wait for the coordinator's stop."""
        while self.t0 is None:
            self.take(bus, bus.get("the coordinator's start"))
        while self.turn(bus):
            pass
        if self.vectorised:
            self.decide()
        if self.delivery == "receiver":
            self.retire(self.end_unix_s())  # as far as the timed delivery would have got
        bus.put(STATS, self.stats_payload(self.n_steps, final=True))
        lag = f", bundles at most {self.bundle_lag_max_s * 1e3:.1f} ms after their slot (step {self.bundle_lag_max_k})" if self.delivery == "receiver" else ""
        log(self.name, f"done: real time ({self.delivery} timing), dropped {dict(self.dropped)}, "
                  f"hop latency {self.hop_s * 1e6:.0f} us{lag}, CPU {time.process_time():.2f} s")
        wait_stop(bus)
        return 0


def verifier_of(s: Scenario):
    """The channel's ``pki.Verifier`` (the vehicles' certificates from ``$TESTBED_SIGNING_KEYS``), None
    when the scenario has signing off or no file is named (a project without secrets: ``testbed
    compose --insecure``; said on stderr); ValueError when the file is unusable."""
    if not s.security.signing:
        return None
    from testbed.bus import pki

    doc = pki.from_environment()
    if doc is None:
        log(NAME, f"WARNING: ${pki.ENV_VAR} names no signing file: the channel does not verify beacons "
                  "(testbed run and a secure testbed compose give it one)")
        return None
    return pki.Verifier.from_document(doc, step_s=s.step_s)


def shard_problem(s: Scenario, shard: int | None) -> str | None:
    """Why this channel process cannot run as asked (None: it can): ``--shard`` must name one of
    the scenario's ``channel.shards`` when there are more than one."""
    n = s.channel.shards
    if n == 1:
        return None if shard is None else f"--shard {shard}: the scenario's channel has one shard (channel.shards 1)"
    if shard is None or not 0 <= shard < n:
        return f"--shard: the scenario's channel has {n} shards: start one process per shard, --shard 0..{n - 1}"
    return None


def main(opts: ProcOptions, delivery: str = "receiver", shard: int | None = None,
         timed_window_s: float = TIMED_WINDOW_S) -> int:
    """The channel process; ``delivery`` (real time): ``receiver`` (own-host vehicles hold each
    beacon until its due time) or ``timed`` (published at the due time, for receivers that do not
    hold, e.g. external ones on other hosts). ``shard``: this process is shard ``shard`` of the
    scenario's ``channel.shards`` (lockstep; its name ``channel-<shard>``)."""
    s = opts.load_scenario()
    run_id = opts.run_id
    why = shard_problem(s, shard)
    if why is not None:
        log(NAME, why)
        return 2
    name = channel_names(s.channel.shards)[shard or 0]
    try:
        verifier = verifier_of(s)
    except ValueError as exc:
        log(name, str(exc))
        return 2
    steps = Realtime(s, delivery, verifier=verifier, shard=shard, timed_window_s=timed_window_s) \
        if opts.mode == "realtime" else \
        Lockstep(s, verifier, shard)
    # lockstep: the main thread is woken by each beacon, by the truths once they may all be in, and
    # never by a vehicle's state (kept only to step a lost vehicle as a ghost: sorted at the next
    # wake-up): 5 wake-ups a tick for 5 vehicles instead of 15 (testbed.procs.Fifo)
    lockstep = opts.mode != "realtime"
    inbox = Inbox(max_wall_s=opts.max_wall_s, step_timeout_s=opts.step_timeout_s,
                  quiet=("state",) if lockstep else (), counted=("truth",) if lockstep else ())
    inbox.install_signals()

    def body() -> int:
        with opts.open_session() as session, \
                session.declare_subscriber(keys.truth(run_id), feeder(inbox, "truth")), \
                session.declare_subscriber(keys.tx(run_id), feeder(inbox, "tx")), \
                session.declare_subscriber(keys.start(run_id), feeder(inbox, "start")), \
                session.declare_subscriber(keys.ctl(run_id), feeder(inbox, "ctl")), \
                session.liveliness().declare_subscriber(keys.alive(run_id), gone_feeder(inbox)), \
                publisher(session, keys.stats(run_id)) as pub_stats:
            # the vehicles' step messages, split into their truths and beacons (busio.step_feeder) and,
            # in lockstep, their states, which only matter to step a lost vehicle as a ghost (real
            # time steps a ghost on its own truths); truth/<id> and tx/<id> are taken too (a program
            # of its own may publish them apart)
            lockstep_subs = [session.declare_subscriber(keys.state(run_id), feeder(inbox, "state")),
                             session.declare_subscriber(keys.step(run_id), step_feeder(inbox))] if lockstep else \
                [session.declare_subscriber(keys.step(run_id), step_feeder(inbox, ("truth", "tx")))]
            mine = [vid for vid in steps.ids if vid in steps.own]  # a shard: its receivers only
            pubs = {f"rx/{vid}": publisher(session, keys.rx(run_id, vid)) for vid in mine}
            pubs.update({f"state/{vid}": publisher(session, keys.state(run_id, vid)) for vid in mine})
            pubs.update({f"sensor/{vid}": publisher(session, keys.sensor(run_id, vid)) for vid in mine})
            if steps.shard is not None:  # its ghosts' truths, for the other shards
                pubs.update({f"truth/{vid}": publisher(session, keys.truth(run_id, vid), remote_only=True)
                             for vid in mine})
            # the token last: the coordinator starts the run once it sees it, and a vehicle's first
            # step message must find every subscription of this process in place
            token = session.liveliness().declare_token(keys.alive(run_id, name))
            try:
                return steps.run(ZenohBus(inbox, {**pubs, STATS: pub_stats}))
            finally:
                for p in pubs.values():
                    p.undeclare()
                token.undeclare()
                for sub in lockstep_subs:
                    sub.undeclare()

    return run_main(name, body)
