"""``testbed coordinator``: start/stop, lockstep ticks, liveliness watch, events, and the run directory.

1. Writes the resolved ``scenario.yaml`` into the run directory; waits (liveliness tokens, no
   sleeps) until the channel, every vehicle of the scenario and every ``--expect`` name are up.
2. lockstep: publishes ``start``; the tick barrier is then the channel's (it hands out tick k only
   once it holds every vehicle's truth of k, and a vehicle steps to k+1 only on its ``rx`` of k),
   so a tick costs two hops, not three; the coordinator follows the ``state`` of k of every
   vehicle (its own, the state part of its ``step`` message, or its ghost's from the channel once
   its process is lost), with a timeout.
   realtime: publishes ``start`` with the wall-clock origin t0 (a short lead ahead), then collects
   the states as the vehicles step on their own clocks.
3. Watches every process's liveliness token: a lost process is reported at once (an event on
   ``events`` with the detection time, a line on stderr). A lost vehicle goes on as the channel's
   ghost; a lost channel means no V2X any more, and the coordinator takes over the sensor
   emulation (``rng_for(seed, Purpose.SENSOR_TAKEOVER, id)``; in real time at each step's slot) so every
   CAV drives on its sensor. A double fault (the channel and a vehicle both lost, in either order):
   the coordinator also steps the lost vehicle's ghost, as the channel would, from its newest state.
   A sharded channel (``channel.shards`` > 1): it waits for every shard ``channel-<i>``;
   a lost shard fails the run (no takeover with shards yet).
4. After the last step it takes the channel's final ``channel/stats`` (sharded: every shard's,
   merged into the one channel's links in ``make_links`` order; ``coordinator.json`` gains
   ``channel_shards``, per shard its receivers, link count, crossings, drops and checks), assembles the same
   ``RunResult`` the in-process engine gives (true leaders and gaps from the vehicles' true states
   with ``true_leaders``), writes ``metrics.json`` (realtime: with its timing fidelity figures and
   the verdict ``timing_degraded`` / ``timing_violations`` against the scenario's ``timing``
   limits, docs/multiprocess.md "Timing fidelity"), ``trajectories.csv``, ``events.jsonl`` and
   ``procs/coordinator.json`` (dropped messages, lost processes, timing, clock offsets), publishes
   the metrics on ``summary`` (the recorder keeps them), then ``ctl`` stop.
"""

from __future__ import annotations

import json
import math
import queue
import time
from collections import Counter
from pathlib import Path

import numpy as np
import zenoh

from channel.link import link_stats_from_wire
from channel.seeding import Purpose, rng_for
from testbed.bus import keys
from testbed.bus.keys import CHANNEL
from testbed.bus.messages import (Event, Rx, decode_stats, decode_state, encode_ctl, encode_event,
                                  encode_rx, encode_sensor, encode_start, encode_state, encode_summary,
                                  split_step)
from testbed.common.metrics import TIMING_LIMITS, run_links
from testbed.common.result import INTERNAL_KEYS, RunResult, VehicleTrace, true_leaders
from testbed.common.rundir import write_json_atomic, write_text_atomic
from testbed.common.signals import StopSignal
from testbed.config.scenario import channel_names, dump_yaml, time_at, vehicle_specs
from testbed.engines.inprocess import Sensing, sense
from testbed.procs import Fifo, ProcessExit, ProcOptions, log, publisher, run_main
from testbed.procs.ghost import GONE_GRACE_S, ghost_spec, ghost_state
from vehicles.kinematics import KinState, integrate

NAME = keys.COORDINATOR
READY_TIMEOUT_S = 60.0
FINAL_STATS_TIMEOUT_S = 10.0
START_LEAD_S = 0.5  # real time: how far ahead of now step 0 is scheduled
POLL_S = 0.2
LOOKAHEAD_TICKS = 10  # lockstep: the coordinator is woken by the states of this many ticks at once
TAKEOVER_POLL_S = 0.002  # real time without a channel: how often the coordinator looks for a due slot


class RunFailed(Exception):
    pass


def main(opts: ProcOptions, expect: tuple[str, ...] = ()) -> int:
    return run_main(NAME, lambda: coordinate(opts, expect), Path(opts.run_dir))


def coordinate(opts: ProcOptions, expect: tuple[str, ...] = ()) -> int:
    started = time.perf_counter()
    s = opts.load_scenario()
    out = Path(opts.run_dir)
    if (out / "metrics.json").exists():
        log(NAME, f"{out} holds a finished run (metrics.json): a run is never overwritten; give another --run-dir "
                  "or --run-id, or remove the old run (compose: docker compose down -v)")
        return 2
    (out / "procs").mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "scenario.yaml", dump_yaml(s))  # atomically: the other processes may be reading it
    run_id, mode = opts.run_id, opts.mode
    specs = vehicle_specs(s)
    vids = [v.id for v in specs]
    names = frozenset(vids)
    dt, n = s.step_s, s.n_steps
    # the channel's processes: ``channel``, or its shards (``channel.shards`` > 1), each
    # deciding its own receivers' links; their final stats are merged into the one channel's
    channels = channel_names(s.channel.shards)
    sharded = len(channels) > 1
    shard_last: dict[int, dict] = {}  # a shard's newest stats, by index
    shard_final: dict[int, dict] = {}  # ... its final ones
    spec_index = {vid: i for i, vid in enumerate(vids)}
    wanted = {*channels, *vids, *expect}
    # lockstep: woken by a batch of states (``LOOKAHEAD_TICKS`` ticks' worth), not by each one; any
    # other item (a token, the stats, ...) wakes it at once (testbed.procs.Fifo)
    q = Fifo(counted=("state",))
    stop = StopSignal()
    deadline = time.monotonic() + opts.max_wall_s
    dropped: Counter = Counter()
    states: dict[str, dict[int, object]] = {vid: {} for vid in vids}
    arrivals: dict[str, dict[int, float]] = {vid: {} for vid in vids}  # wall time each state came in
    final_stats: dict | None = None
    last_stats: dict | None = None
    lost: dict[str, float] = {}
    events: list[Event] = []
    alive: set[str] = set()
    t0_holder = {"t0": None}
    takeover_rngs = {v.id: rng_for(s.seed, Purpose.SENSOR_TAKEOVER, v.id) for v in specs if v.sensor is not None}
    ghost_memories: dict = {}  # the controller memory of each ghost the coordinator steps

    def cb(kind: str):
        def callback(sample: zenoh.Sample) -> None:
            q.put((kind, keys.last(sample.key_expr), sample.payload.to_bytes(), time.time()))
        return callback

    def on_step(sample: zenoh.Sample) -> None:
        """Of a vehicle's ``step`` message (lockstep) only its state (``messages.split_step``), as
        if it came on ``state/<id>``."""
        who, raw, wall = keys.last(sample.key_expr), sample.payload.to_bytes(), time.time()
        parts = split_step(raw, who)
        if parts is None:
            q.put(("step", who, raw, wall))
        for kind, obj in parts or ():
            if kind == "state":
                q.put(("state", who, obj, wall))

    def on_alive(sample: zenoh.Sample) -> None:
        kind = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
        q.put((kind, keys.last(sample.key_expr), b"", time.time()))

    def sim_now() -> float:
        t0 = t0_holder["t0"]
        return 0.0 if t0 is None else max(0.0, time.time() - t0)

    def emit(pub_events, kind: str, subject: str = "", detail: str = "", t_s: float | None = None,
             wall: float | None = None) -> None:
        e = Event(kind, sim_now() if t_s is None else t_s, time.time() if wall is None else wall, subject, detail)
        events.append(e)
        pub_events.put(encode_event(e))

    def handle(item, pub_events, k_now: int) -> None:
        nonlocal final_stats, last_stats
        kind, who, payload, wall = item
        if kind == "state":
            m = decode_state(payload, names)
            if m is None or m.vehicle != who:
                dropped["state_malformed"] += 1
            elif m.k in states[m.vehicle]:
                dropped["state_duplicate"] += 1
            else:
                states[m.vehicle][m.k] = m
                arrivals[m.vehicle][m.k] = wall
        elif kind == "stats":
            m = decode_stats(payload)
            if m is None or (m["final"] and not _final_links_ok(m["links"])):
                dropped["stats_malformed"] += 1
            elif sharded:
                i = _shard_index(m, channels)
                if i is None:
                    dropped["stats_malformed"] += 1
                    return
                shard_last[i] = m
                if m["final"] is True:
                    shard_final[i] = m
                parts = shard_final if len(shard_final) == len(channels) else {**shard_final, **shard_last}
                merged = _merge_shards(parts, channels, spec_index, n if m["final"] else m["k"])
                if merged is None:
                    dropped["stats_malformed"] += 1
                    return
                last_stats = merged
                if len(shard_final) == len(channels):
                    final_stats = merged
            else:
                last_stats = m
                if m["final"] is True:  # decode_stats checked it is a bool
                    final_stats = m
        elif kind == "step":  # a vehicle's step message that does not split (on_step)
            dropped["step_malformed"] += 1
        elif kind == "alive":
            if who not in alive:
                alive.add(who)
        elif kind == "gone":
            alive.discard(who)
            if who in channels and k_now > n:
                return  # after the last tick: its final stats may trail its token
            if sharded and who in channels and who in wanted and not _finished(who):
                lost[who] = wall
                raise RunFailed(f"channel shard {who} lost: a sharded channel has no takeover yet (the "
                                "coordinator takes over one channel only): the run cannot go on")
            if who in wanted and who not in lost and not _finished(who):
                lost[who] = wall
                what = "its ghost drives on (sensor only)" if who in names else (
                    "no V2X any more; every CAV on its sensor" if who == CHANNEL else "")
                # lockstep: the run time of the tick being waited for (the wall clock says nothing)
                t_lost = time_at(min(k_now, n), dt) if mode == "lockstep" else sim_now()
                log(NAME, f"process {who} lost at t={t_lost:.2f} s ({(time.time() - wall) * 1e3:.1f} ms "
                          f"after its token went); {what}")
                emit(pub_events, "process_lost", who, what, t_s=t_lost, wall=wall)

    def truths_at(k: int) -> dict[str, KinState] | None:
        """Every vehicle's true state at t_k, from its state of k-1 (exactly what it integrated)."""
        if k == 0:
            return {v.id: KinState(v.initial_position_m, v.initial_speed_mps, 0.0) for v in specs}
        snap = {}
        for vid in vids:
            m = states[vid].get(k - 1)
            if m is None or m.speed_next_mps is None:
                return None
            snap[vid] = integrate(KinState(m.position_m, m.speed_mps, 0.0), m.speed_next_mps, dt, s.integration)
        return snap

    def _finished(who: str) -> bool:
        if who in names:
            st = states[who].get(n)
            return st is not None
        if who == CHANNEL:
            return final_stats is not None
        if sharded and who in channels:
            return channels.index(who) in shard_final
        return False

    def qget(timeout_s: float, want: int = 1):
        """The next item (queue.Empty after ``timeout_s``); ProcessExit(0) once a signal came.
        ``want``: how many states to wait for before it is worth waking."""
        if stop.signum is not None:
            raise ProcessExit(0, f"stopped by signal {stop.signum}")
        return q.take(timeout_s, want)

    def next_item(what: str, timeout_s: float, want: int = 1):
        waited = time.monotonic()
        while True:
            now = time.monotonic()
            if now > deadline:
                raise RunFailed(f"run wall-clock limit {opts.max_wall_s:.0f} s reached waiting for {what}")
            if now - waited > timeout_s:
                raise RunFailed(f"no answer for {timeout_s:.0f} s waiting for {what}")
            try:
                return qget(POLL_S, want)
            except queue.Empty:
                continue

    def body(session) -> int:
        with session.declare_subscriber(keys.state(run_id), cb("state")), \
                session.declare_subscriber(keys.step(run_id), on_step), \
                session.declare_subscriber(keys.stats(run_id), cb("stats")), \
                session.liveliness().declare_subscriber(keys.alive(run_id), on_alive, history=True), \
                publisher(session, keys.start(run_id)) as pub_start, \
                publisher(session, keys.ctl(run_id)) as pub_ctl, \
                publisher(session, keys.events(run_id)) as pub_events, \
                session.liveliness().declare_token(keys.alive(run_id, NAME)):
            rx_pubs: dict = {}
            try:
                while not alive >= wanted:
                    missing = sorted(wanted - alive)
                    handle(next_item(f"readiness of {missing}", READY_TIMEOUT_S), pub_events, 0)
                startup_s = time.perf_counter() - started
                emit(pub_events, "run_start", detail=mode)
                t_loop = time.perf_counter()
                if mode == "lockstep":
                    pub_start.put(encode_start(time.time(), mode))
                    for k in range(n + 1):
                        waited = time.monotonic()
                        while True:
                            if CHANNEL in lost:
                                take_over(k, rx_pubs, session)
                            pending = [vid for vid in vids if k not in states[vid]]
                            if not pending:
                                break
                            if CHANNEL in lost and any(vid in lost for vid in pending):
                                # a ghost of ours steps once its grace is over: look again soon
                                if time.monotonic() - waited > opts.step_timeout_s:
                                    raise RunFailed(f"no state of tick {k} from {pending} for "
                                                    f"{opts.step_timeout_s:.0f} s")
                                try:
                                    handle(qget(TAKEOVER_POLL_S), pub_events, k)
                                except queue.Empty:
                                    pass
                                continue
                            # nothing here is on a tick's critical path while the channel is up:
                            # wake for the states of the next few ticks at once
                            want = 1 if CHANNEL in lost else len(pending) + len(vids) * min(LOOKAHEAD_TICKS, n - k)
                            handle(next_item(f"the state of tick {k} from {pending}", opts.step_timeout_s, want),
                                   pub_events, k)
                else:
                    t0 = time.time() + START_LEAD_S
                    t0_holder["t0"] = t0
                    pub_start.put(encode_start(t0, mode))
                    # Past the run's nominal end, wait while states still come in: an overloaded run
                    # that falls behind its clock finishes late and is judged by the fidelity guard
                    # (timing_degraded); only a run that stops making progress fails.
                    stall_s = max(2.0, 10 * dt)
                    end_wait = t0 + time_at(n, dt) + stall_s
                    seen = sum(len(states[vid]) for vid in vids)
                    while any(n not in states[vid] for vid in vids):  # a lost one: its ghost's
                        if (now_seen := sum(len(states[vid]) for vid in vids)) > seen:
                            seen = now_seen
                            end_wait = max(end_wait, time.time() + stall_s)
                        if time.time() > end_wait:
                            late = [vid for vid in vids if n not in states[vid]]
                            raise RunFailed(f"real-time run: the last states of {late} did not come in time "
                                            f"(none came for {stall_s:.1f} s)")
                        if time.monotonic() > deadline:
                            raise RunFailed(f"run wall-clock limit {opts.max_wall_s:.0f} s reached waiting "
                                            f"for the last states")
                        if CHANNEL in lost:
                            if taken_next[0] == 0:
                                taken_next[0] = min((max(states[v], default=-1) + 1 for v in vids), default=0)
                            take_over_realtime(rx_pubs, session)
                        try:
                            handle(qget(TAKEOVER_POLL_S if CHANNEL in lost else POLL_S), pub_events, 0)
                        except queue.Empty:
                            pass
                loop_s = time.perf_counter() - t_loop
                end = time.monotonic() + FINAL_STATS_TIMEOUT_S
                while final_stats is None and CHANNEL not in lost and time.monotonic() < end:
                    try:
                        handle(qget(POLL_S), pub_events, n + 1)
                    except queue.Empty:
                        pass
                while True:  # anything still queued (late events)
                    try:
                        handle(q.get_nowait(), pub_events, n + 1)
                    except queue.Empty:
                        break
                emit(pub_events, "run_end", t_s=time_at(n, dt))
                metrics = finish(startup_s, loop_s)
                with publisher(session, keys.summary(run_id)) as pub_summary:
                    pub_summary.put(encode_summary(run_id, metrics))
                pub_ctl.put(encode_ctl("stop", "run finished"))
                return 0
            except RunFailed as exc:
                pub_ctl.put(encode_ctl("abort", str(exc)[:200]))
                write_info({"error": str(exc)})
                raise ProcessExit(1, str(exc)) from None
            except ProcessExit as exc:
                # a signal is a clean stop for everyone; anything else aborts the run
                pub_ctl.put(encode_ctl("stop" if exc.code == 0 else "abort", exc.reason[:200]))
                write_info({"stopped": exc.reason})
                raise
            finally:
                for p in rx_pubs.values():
                    p.undeclare()

    def take_over(k: int, rx_pubs: dict, session) -> None:
        """The channel is lost: hand every live vehicle its sensor reading of tick k (no beacons),
        and step the lost vehicles' ghosts (which lived in the channel) up to k."""
        step_ghosts(k - 1, rx_pubs, session)  # a vehicle lost before its state of k-1
        if k not in taken:
            snap = truths_at(k)
            if snap is None:
                return  # wait for the states of k-1
            sensing = Sensing(specs, snap)
            for spec in specs:
                reading = sensing.reading(spec, takeover_rngs.get(spec.id))
                handed[spec.id] = (k, reading)
                if spec.id in lost:
                    continue
                key = keys.sensor(run_id, spec.id) if mode == "realtime" else keys.rx(run_id, spec.id)
                if key not in rx_pubs:
                    rx_pubs[key] = publisher(session, key)
                rx_pubs[key].put(encode_sensor(spec.id, k, reading) if mode == "realtime"
                                 else encode_rx(Rx(spec.id, k, (), reading)))
            taken.add(k)
        step_ghosts(k, rx_pubs, session)

    def step_ghosts(upto: int, rx_pubs: dict, session) -> None:
        """The channel is lost too (a double fault): the coordinator steps each lost vehicle as the
        channel would (its own controller on the sensor reading of each tick, no V2X), from the
        tick after its newest state (its own or its ghost's) up to ``upto``; the states go on the
        bus for the recorder (not back to us) and straight into ``states``."""
        for spec in specs:
            vid = spec.id
            if vid not in lost or time.time() < lost[vid] + GONE_GRACE_S:
                continue  # (a token can go before its process's last messages are handled)
            while (kg := max(states[vid], default=-1) + 1) <= min(upto, n):
                snap = truths_at(kg)
                if snap is None:
                    break  # the states of kg-1 are not all in yet (another lost vehicle's, perhaps)
                k_read, reading = handed.get(vid, (None, None))
                if k_read != kg:
                    reading = sense(spec, specs, snap, takeover_rngs.get(vid))
                    handed[vid] = (kg, reading)
                m = ghost_state(ghost_spec(spec), snap[vid], kg, dt, n, reading, ghost_memories)
                key = keys.state(run_id, vid)
                if key not in rx_pubs:
                    rx_pubs[key] = publisher(session, key, remote_only=True)
                rx_pubs[key].put(encode_state(m))
                states[vid][kg] = m
                arrivals[vid][kg] = time.time()
                if vid not in coordinator_ghosts:
                    coordinator_ghosts[vid] = kg
                    log(NAME, f"the channel is lost too: stepping {vid} as a ghost from tick {kg}")

    handed: dict[str, tuple[int, object]] = {}  # the sensor reading last computed for each vehicle
    coordinator_ghosts: dict[str, int] = {}  # lost vehicles the coordinator steps: from which tick

    def take_over_realtime(rx_pubs: dict, session) -> None:
        """Real time, the channel lost: each step's sensor readings once its slot has come."""
        t0 = t0_holder["t0"]
        k = taken_next[0]
        while k <= n and time.time() >= t0 + time_at(k, dt):
            take_over(k, rx_pubs, session)
            if k not in taken:
                return  # the states of k-1 are not all in yet
            k += 1
            taken_next[0] = k

    taken_next = [0]

    taken: set[int] = set()

    def clock_offsets(t0: float) -> dict[str, float]:
        """Per vehicle: max over steps of (its clock when it sent state k) - (our clock when it came).

        A vehicle sends state k at its clock's ``t0 + t_k + lateness + busy``; the difference is its
        clock offset minus the one-way latency, so the max over steps is the offset less the
        smallest latency seen (about 0.1-0.3 ms on one host): an estimate from below of |offset|.
        """
        out_ = {}
        for vid in vids:
            diffs = [t0 + time_at(k, dt) + (m.lateness_s or 0.0) + (m.busy_s or 0.0) - arrivals[vid][k]
                     for k, m in states[vid].items() if m.by == "vehicle" and k in arrivals[vid]]
            if diffs:
                out_[vid] = float(max(diffs))
        return out_

    def write_info(extra: dict) -> None:
        write_json_atomic(out / "procs" / "coordinator.json", {
            "run_id": run_id, "mode": mode, "processes": sorted(wanted),
            "lost": {who: wall for who, wall in lost.items()},
            "dropped": {"coordinator": dict(sorted(dropped.items())),
                        **({name: info["dropped"] for name, info in (final_stats or last_stats or {}).get(
                            "shards", {}).items()} if sharded else
                           {CHANNEL: (final_stats or last_stats or {}).get("dropped", {})})},
            **extra,
        })
        with (out / "events.jsonl").open("w", encoding="utf-8") as fh:
            for e in events:
                fh.write(json.dumps({"kind": e.kind, "t_s": e.t_s, "wall_unix_s": e.wall_unix_s,
                                     "subject": e.subject, "detail": e.detail}) + "\n")

    def finish(startup_s: float, loop_s: float) -> int:
        from testbed.common.metrics import (compute_metrics, link_fidelity, sensor_fidelity, timing_violations,
                                            violation_text)
        from testbed.common.rundir import write_run

        missing = {vid: [k for k in range(n + 1) if k not in states[vid]] for vid in vids}
        missing = {vid: ks for vid, ks in missing.items() if ks}
        if missing:
            what = ", ".join(f"{vid} (from t={time_at(ks[0], dt):.1f} s)" for vid, ks in missing.items())
            raise RunFailed(f"no states for {what}: this run has no complete trajectories to score")
        traces = {vid: VehicleTrace() for vid in vids}
        for k in range(n + 1):
            snap = {vid: KinState(states[vid][k].position_m, states[vid][k].speed_mps, 0.0) for vid in vids}
            leaders = true_leaders(specs, snap)
            for vid in vids:
                m, tr = states[vid][k], traces[vid]
                tr.position_m.append(m.position_m)
                tr.speed_mps.append(m.speed_mps)
                tr.accel_mps2.append(m.accel_mps2)
                lead = leaders[vid]
                tr.leader.append(lead[0])
                tr.gap_m.append(lead[1])
                tr.leader_speed_mps.append(lead[2])
                tr.source.append(m.source)
                tr.bound.append(m.bound)
                for key in INTERNAL_KEYS:
                    tr.internals[key].append(m.internals.get(key, math.nan))
                tr.detection.append(m.detection)
        stats_msg = final_stats or last_stats
        links = run_links((stats_msg or {}).get("links", []),
                          {vid: (states[vid][n].latency_errors, states[vid][n].late_deliveries) for vid in vids})
        wall_s = time.perf_counter() - started
        timing = {"startup_s": startup_s, "loop_s": loop_s}
        if mode == "realtime":
            lateness = np.array([abs(states[vid][k].lateness_s or 0.0) for vid in vids for k in range(n + 1)
                                 if states[vid][k].by == "vehicle"])
            busy = np.array([(states[vid][k].lateness_s or 0.0) + (states[vid][k].busy_s or 0.0)
                             for vid in vids for k in range(n + 1) if states[vid][k].by == "vehicle"])
            last_start = max(time_at(n, dt) + (states[vid][n].lateness_s or 0.0) for vid in vids)
            timing.update({
                # simulated time over the wall time from step 0's slot to the last step's start
                "realtime_factor": time_at(n, dt) / last_start if last_start > 0 else None,
                "step_overrun_count": int(np.sum(busy > dt)),
                "step_overrun_fraction": float(np.mean(busy > dt)) if busy.size else 0.0,
                "step_jitter_p99_s": float(np.percentile(lateness, 99)) if lateness.size else 0.0,
                "step_jitter_max_s": float(lateness.max()) if lateness.size else 0.0,
                **link_fidelity({f"{a}->{b}": link.stats().to_json() for (a, b), link in links.items()}),
                **sensor_fidelity({vid: states[vid][n].sensor_missed for vid in vids}, n + 1),
                "limits": {name: getattr(s.timing, name) for name in TIMING_LIMITS.values()},
                # when the vehicles took their steps (Plan.phase_s), in steps after each step's instant
                "phases_steps": {"start": s.timing.phase_start_steps, "spread": s.timing.phase_spread_steps},
            })
            offsets = clock_offsets(t0_holder["t0"])
            worst = max((abs(o) for o in offsets.values()), default=0.0)
            log(NAME, "clock offsets (process clock - coordinator clock - one-way latency): "
                + ", ".join(f"{vid} {o * 1e3:+.2f} ms" for vid, o in offsets.items()))
            timing["clock_offset_s"] = offsets
            if worst > 0.1 * dt:
                log(NAME, f"WARNING: a clock offset of {worst * 1e3:.1f} ms is not small against the "
                          f"{dt * 1e3:.0f} ms step: synchronise the hosts' clocks (docs/deploy.md)")
        else:
            timing["realtime_factor"] = s.duration_s / loop_s if loop_s > 0 else None
        times = [time_at(k, dt) for k in range(n + 1)]
        result = RunResult(s, mode, times, traces, links, wall_s=wall_s, timing=timing, events=events)
        metrics = compute_metrics(result)
        if mode == "realtime":  # the fidelity verdict (virtual time has none)
            violations = timing_violations(timing, timing["limits"])
            metrics["timing_degraded"] = bool(violations)
            metrics["timing_violations"] = violations
            for v in violations:
                log(NAME, f"WARNING: timing degraded: {violation_text(v)}")
        for vid, vm in metrics["vehicles"].items():
            if vm["collided"]:
                events.append(Event("collision", math.nan if vm["min_gap_m"] is None else _first_collision(
                    traces[vid], times), time.time(), vid, f"min gap {vm['min_gap_m']} m"))
        write_run(result, metrics, out)
        signing = {vid: states[vid][n].signing for vid in vids if states[vid][n].signing is not None}
        if (stats_msg or {}).get("signing") is not None:
            signing[CHANNEL] = stats_msg["signing"]
        for name, info in (stats_msg or {}).get("shards", {}).items():
            if info.get("signing") is not None:
                signing[name] = info["signing"]
        write_info({"timing": {**timing, "wall_s": wall_s}, "final_stats": final_stats is not None,
                    "signing": signing,
                    "ghosts": {**coordinator_ghosts, **(stats_msg or {}).get("ghosts", {})},
                    "ghosts_by_coordinator": coordinator_ghosts,
                    **({"channel_shards": (stats_msg or {}).get("shards", {})} if sharded else {})})
        log(NAME, f"done: {n + 1} steps in {loop_s:.2f} s ({mode}); lost: {sorted(lost) or 'none'}")
        return metrics

    stop.install()
    with opts.open_session() as session:
        return body(session)


def _shard_index(m: dict, channels: tuple[str, ...]) -> int | None:
    """The shard a stats message of a sharded channel comes from (its ``shard``: index and name,
    its receivers), None if it names none of ``channels`` or its links are not its receivers'."""
    info = m.get("shard")
    if not isinstance(info, dict):
        return None
    i, receivers = info.get("index"), info.get("receivers")
    if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(channels) or info.get("name") != channels[i]:
        return None
    if not isinstance(receivers, list) or not all(isinstance(r, str) for r in receivers):
        return None
    own = set(receivers)
    return i if all(item["receiver"] in own for item in m["links"]) else None


def _merge_shards(parts: dict[int, dict], channels: tuple[str, ...], spec_index: dict[str, int],
                  k: int) -> dict | None:
    """One channel's stats from its shards' (``parts``, by index): every shard's links in the one
    channel's order (``make_links``: senders, then receivers, in scenario order), and per shard
    (``shards``, by name) its receivers, boundaries, receivers that left its interval, link count,
    drops and signature checks; ``ghosts``: every shard's. None if two shards claim one receiver or
    a link names no vehicle."""
    links, owner, shards, ghosts = [], {}, {}, {}
    for i, m in sorted(parts.items()):
        info = m["shard"]
        ghosts.update(m.get("ghosts") or {})
        for r in info["receivers"]:
            if owner.setdefault(r, i) != i:
                return None
        links += m["links"]
        shards[channels[i]] = {"index": i, "receivers": list(info["receivers"]), "bounds_m": info.get("bounds_m"),
                               "crossed": info.get("crossed", {}), "links": len(m["links"]), "final": m["final"],
                               "dropped": m["dropped"], "signing": m.get("signing")}
    if not all(item["sender"] in spec_index and item["receiver"] in spec_index for item in links):
        return None
    links.sort(key=lambda item: (spec_index[item["sender"]], spec_index[item["receiver"]]))
    return {"k": k, "final": all(m["final"] for m in parts.values()), "links": links, "dropped": {},
            "ghosts": ghosts, "shards": shards}


def _final_links_ok(items: list[dict]) -> bool:
    """Whether the final stats' links are each a whole ``LinkStats`` in wire form."""
    try:
        for item in items:
            link_stats_from_wire(item["stats"])
    except (TypeError, ValueError, KeyError, AttributeError):
        return False
    return True


def _first_collision(trace: VehicleTrace, times: list[float]) -> float:
    for t, gap in zip(times, trace.gap_m):
        if gap < 0:
            return t
    return math.nan
