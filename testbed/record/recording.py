"""One pipeline from a run's bus payloads to ``run.mcap`` and Rerun, for every mode.

``Recording.bus(kind, who, payload)`` takes a message as it travels on ``v2x/<run>/<kind>/<who>``:
the recorder process feeds it from its Zenoh subscription; ``InprocessObserver`` feeds it the very
payloads the processes would have published, built from what ``run_inprocess`` did each step. So an
in-process run and a lockstep run of the same scenario record the same topics and, for the per-step
topics, the same bytes. Each record goes to the MCAP file, to the Rerun sink (if any), and through
the ``EventDeriver``, whose events go the same way; every record, derived events included, also goes
through ``FoxgloveChannels``, whose Foxglove-native records (SceneUpdate, FrameTransform, Log) go to
the MCAP file only.
"""

from __future__ import annotations

import errno
from collections import Counter
from pathlib import Path

import orjson

from channel.link import link_stats_to_wire
from testbed.bus.messages import (Event, Rx, State, Truth, encode_beacon, encode_event, encode_rx, encode_state,
                                  encode_stats, encode_summary, encode_truth, split_step)
from testbed.config.scenario import time_at, vehicle_specs
from testbed.record.derive import EventDeriver
from testbed.record.foxglove import FoxgloveChannels
from testbed.record.mcap_io import McapWriter
from testbed.record.topics import NS, Record, attack_records, from_bus, scenario_record
from testbed.record.viewer import RerunTarget
from vehicles import attacks as attack_models

_STATE_HAS_SPEED_NEXT = "speed_next_mps" in State.__dataclass_fields__  # as the vehicle process sends it
STATS_EVERY_S = 5.0  # as the channel process (testbed/procs/channel.py)
MCAP_NAME, RRD_NAME = "run.mcap", "run.rrd"


class RecordingExists(FileExistsError):
    """The run directory already holds a recording: a recording is never overwritten."""


class Recording:
    """``run_dir/run.mcap`` always; Rerun per ``target`` (``run_dir/run.rrd`` unless ``none``).

    Raises ``RecordingExists`` (before anything is opened) if either file is already there.
    """

    def __init__(self, scenario, run_dir: Path, run_id: str, mode: str, target: RerunTarget = RerunTarget("none"),
                 *, mcap_path: Path | None = None, go_on_when_full: bool = False) -> None:
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        mcap_path = mcap_path or run_dir / MCAP_NAME
        there = [p for p in (mcap_path, *([run_dir / RRD_NAME] if target.mode != "none" else [])) if p.exists()]
        if there:
            raise RecordingExists(f"{', '.join(map(str, there))} already exists: a recording is never overwritten "
                                  "(record into a new run directory, or remove the old one)")
        self.dt = scenario.step_s
        # per attacker, the other ids its radio claims: its extras (a replay, sybil beacons) on its tx key;
        # the senders a beacon may name: the vehicles and those ids (the channel's ``beacon_names``)
        self.claims = attack_models.identities(vehicle_specs(scenario))
        self.ids = frozenset(v.id for v in scenario.vehicles).union(*self.claims.values())
        self.go_on_when_full = go_on_when_full
        self.mcap = McapWriter(mcap_path)
        self.deriver = EventDeriver(scenario)
        self.foxglove = FoxgloveChannels(scenario)
        self.dropped: Counter = Counter()
        self.last_t_s = 0.0
        self.steps_seen: dict[str, int] = {}  # per vehicle: 1 + the newest k of its states taken in
        self.steps_written: dict[str, int] = {}  # ... and of those written (all but after a full disk)
        self.sink = None
        if target.mode != "none":
            from testbed.record.rerun_sink import RerunSink, recording
            from testbed.record.viewer import attach

            rec = recording(run_id)
            attach(rec, target, run_dir / RRD_NAME)
            self.sink = RerunSink(rec, scenario)
        self.put(scenario_record(scenario, run_id, mode))
        for r in attack_records(scenario):  # the ground truth of the run's attacks
            self.put(r)
        self.mcap.flush()  # the scenario on disk at once: a recording killed at any time can be recovered

    def put(self, r: Record) -> None:
        lost = self.mcap.lost
        self.mcap.write(r)
        if r.topic.startswith("/state/"):
            vid = r.topic[len("/state/"):]
            self.steps_seen[vid] = max(self.steps_seen.get(vid, 0), r.sequence + 1)
            if self.mcap.lost == lost:
                self.steps_written[vid] = max(self.steps_written.get(vid, 0), r.sequence + 1)
        if self.mcap.disk_full and not self.go_on_when_full:
            self.mcap.close()  # complete, from the reserve
            raise OSError(errno.ENOSPC, "No space left on device (closed from its space reserve: readable)",
                          str(self.mcap.path))
        self.last_t_s = max(self.last_t_s, r.t_ns / NS)
        if self.sink is not None:
            self.sink.consume(r)
        derived = self.deriver.consume(r)
        for e in derived:
            self.mcap.write(e)
            if self.sink is not None:
                self.sink.consume(e)
        for x in (r, *derived):
            for f in self.foxglove.consume(x):
                self.mcap.write(f)

    def bus(self, kind: str, who: str, payload: bytes, obj: dict | None = None) -> None:
        """One bus message (``obj``: its payload parsed, if the caller has it). A lockstep ``step``
        message is recorded as its parts (``messages.split_step``), each as if it came on its own
        key, its JSON written again (for what a vehicle's encoder writes, the bytes it would have
        had there): the recording does not depend on how the vehicles bundled their messages."""
        if kind == "step":
            parts = split_step(payload, who)
            if parts is None:
                self.dropped["step_malformed"] += 1
                return
            for part_kind, part in parts:
                try:  # (orjson reads deeper nesting than it writes: such a part is malformed anyway)
                    raw = orjson.dumps(part)
                except (TypeError, ValueError):
                    self.dropped[f"{part_kind}_malformed"] += 1
                    continue
                self.bus(part_kind, who, raw, part)
            return
        try:
            records = from_bus(kind, who, payload, self.dt, self.last_t_s, self.ids, self.claims, obj=obj)
        except (ValueError, KeyError, TypeError, AttributeError):
            self.dropped[f"{kind}_malformed"] += 1
            return
        for r in records:
            self.put(r)
        self.mcap.maybe_flush()

    def steps(self) -> tuple[int, int]:
        """(steps recorded, steps seen): of the vehicle furthest behind, 1 + its newest state's k."""
        seen = min(self.steps_seen.values(), default=0)
        return min((self.steps_written.get(vid, 0) for vid in self.steps_seen), default=0), seen

    def close(self) -> None:
        try:
            for f in self.foxglove.finish():  # steps a vehicle's state never came for (real time)
                self.mcap.write(f)
            if self.sink is not None:
                self.sink.close()
        finally:
            self.mcap.close()


class InprocessObserver:
    """``run_inprocess(s, observer=...)``: records each step as the processes would have published it."""

    def __init__(self, recording: Recording, scenario, run_id: str) -> None:
        self.r = recording
        self.s = scenario
        self.run_id = run_id
        self.n = scenario.n_steps
        self.stats_every = max(1, round(STATS_EVERY_S / scenario.step_s))
        self.links = None
        self.r.bus("events", "", encode_event(Event("run_start", 0.0, _now(), "", "inprocess")))

    def _stats(self, k: int, final: bool) -> bytes:
        # as the channel process does: O(1) counters periodically, the full LinkStats at the end
        stat = (lambda link: link_stats_to_wire(link.stats())) if final else (lambda link: link.counts())
        return encode_stats([{"sender": a, "receiver": b, "stats": stat(link)}
                             for (a, b), link in self.links.items()], {}, k=k, final=final, extra={"ghosts": {}})

    def __call__(self, step) -> None:
        """``step``: a ``testbed.engines.inprocess.StepView`` of the step just decided."""
        bus, k, t = self.r.bus, step.k, step.t_s
        self.links = step.links
        for vid, st in step.states.items():
            bus("truth", vid, encode_truth(Truth(vid, k, st.position_m, st.speed_mps, st.accel_mps2)))
        for b in step.sent:
            bus("tx", b.sender, encode_beacon(b))
        for vid in step.states:
            bus("rx", vid, encode_rx(Rx(vid, k, tuple(step.delivered.get(vid, ())), step.readings[vid])))
        for vid, tr in step.traces.items():
            extra = {"speed_next_mps": step.decisions[vid].speed_next_mps} if _STATE_HAS_SPEED_NEXT else {}
            bus("state", vid, encode_state(State(
                vid, k, t, tr.position_m[-1], tr.speed_mps[-1], tr.accel_mps2[-1], tr.source[-1], tr.bound[-1],
                {key: xs[-1] for key, xs in tr.internals.items()}, final=k == self.n, **extra)))
        if k % self.stats_every == 0 and k < self.n:
            bus("channel", "stats", self._stats(k, final=False))

    def finish(self, metrics: dict) -> None:
        """After the run: the final stats, ``run_end``, the summary (metrics.json) and the stop."""
        from testbed.bus.messages import encode_ctl

        if self.links is not None:
            self.r.bus("channel", "stats", self._stats(self.n, final=True))
        self.r.bus("events", "", encode_event(Event("run_end", time_at(self.n, self.s.step_s), _now())))
        self.r.bus("summary", "", encode_summary(self.run_id, metrics))
        self.r.bus("ctl", "", encode_ctl("stop", "run finished"))


def _now() -> float:
    import time

    return time.time()
