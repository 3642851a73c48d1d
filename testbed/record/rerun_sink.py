"""Rerun logging of a run, from its MCAP records: live (inprocess, recorder) and replayed, alike.

One recording per run (application ``v2x-testbed``, recording id = the run id), a ``sim_time``
timeline (simulation seconds), and these entity paths:

* ``world/road`` (static: road edges and a lane mark every ``MARK_EVERY_M``) and
  ``world/vehicles/<id>``: each vehicle as a box on the road (x = its position along the road, rear
  to front bumper), coloured by its controller input source (``SOURCE_COLORS``) and labelled
  ``<id> (<source>)``. ``world`` itself carries a transform per step, minus the position of the
  vehicle ahead of all at t = 0 (``frame``), so the road view follows the platoon while the road
  marks move past;
* ``plots/speed/<id>`` (m/s), ``plots/gap/<id>`` (true bumper gap, m; followers only),
  ``plots/accel/<id>`` (the decision's m/s^2), ``plots/jerk/<id>`` (m/s^3, from step 1);
* ``channel/<sender>-><receiver>/latency`` (s, one row per delivered beacon),
  ``channel/<sender>-><receiver>/pdr`` (realised, from each ``channel/stats``),
  ``channel/<sender>-><receiver>/drops`` (beacons lost so far, from the same stats);
* ``events``: the event log (``TextLog``).

Rows are buffered and sent with ``send_columns`` (one call per entity per flush), so logging costs
little per step; a flush happens every ``flush_every_s`` of wall time (live views update about
twice a second) and at ``close``.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from testbed.config.scenario import vehicle_specs
from testbed.record.derive import Steps
from testbed.record.topics import NS, Record

APP_ID = "v2x-testbed"
TIMELINE = "sim_time"
SOURCE_COLORS = {  # controller input source -> RGB
    "v2x": (46, 160, 67), "fused": (31, 119, 180), "sensor": (255, 127, 14), "free": (150, 150, 150),
    "script": (148, 103, 189),
}
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
LEVELS = {"process_lost": "WARN", "collision": "ERROR", "takeover": "WARN", "clock_offset": "WARN",
          "burst_start": "DEBUG", "burst_end": "DEBUG"}
HALF_WIDTH_M = 1.0
MARK_EVERY_M = 20.0
VIEW_BEHIND_M, VIEW_AHEAD_M = 160.0, 30.0  # the road view's window around the followed vehicle


def link_path(sender: str, receiver: str, what: str) -> str:
    return f"channel/{rr.escape_entity_path_part(f'{sender}->{receiver}')}/{what}"


def blueprint(links: list[tuple[str, str]]) -> rrb.Blueprint:
    """The default layout: the road on top; vehicle plots, the channel panel and the event log below.

    ``links``: the run's (sender, receiver) pairs (a view's contents take no ``**`` inside a path)."""
    plots = rrb.Vertical(*(rrb.TimeSeriesView(origin=f"plots/{what}", name=f"{what} ({unit})")
                           for what, unit in (("speed", "m/s"), ("gap", "m"), ("accel", "m/s²"),
                                              ("jerk", "m/s³"))), name="vehicles")
    channel = rrb.Vertical(*(
        rrb.TimeSeriesView(origin="channel", contents=[f"+ {link_path(a, b, what)}" for a, b in links], name=name)
        for what, name in (("latency", "latency per link (s)"), ("pdr", "realised PDR"), ("drops", "beacons lost"))),
        name="channel")
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Spatial2DView(origin="/", contents="+ world/**", name="road",
                              visual_bounds=rrb.VisualBounds2D(x_range=[-VIEW_BEHIND_M, VIEW_AHEAD_M],
                                                               y_range=[-12.0, 12.0])),
            rrb.Horizontal(plots, channel, rrb.TextLogView(origin="events", name="events"),
                           column_shares=[2, 2, 1]),
            row_shares=[1, 3]),
        collapse_panels=True)


class RerunSink:
    """Feed it a run's records (``consume``) in the order they were recorded; ``close`` at the end."""

    def __init__(self, rec: rr.RecordingStream, scenario, *, flush_every_s: float = 0.5) -> None:
        self.rec = rec
        self.dt = scenario.step_s
        specs = vehicle_specs(scenario)
        self.length = {v.id: v.length_m for v in specs}
        self.steps = Steps(scenario)
        self.frame = max(specs, key=lambda v: v.initial_position_m).id  # the road view follows it
        self.prev_accel: dict[str, float] = {}
        self.scalars: dict[str, tuple[list, list]] = defaultdict(lambda: ([], []))
        self.boxes: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        self.texts: tuple[list, list, list] = ([], [], [])
        self.flush_every_s = flush_every_s
        self.last_flush = time.monotonic()
        self.rows = 0
        self._static(scenario, specs)

    def _static(self, scenario, specs) -> None:
        rec = self.rec
        from testbed.engines.inprocess import make_links

        rec.send_blueprint(blueprint(list(make_links(scenario, specs))), make_active=True, make_default=True)
        x0 = min(v.initial_position_m for v in specs) - 50.0
        x1 = max(v.initial_position_m for v in specs) + 1.2 * scenario.duration_s * max(
            [v.initial_speed_mps for v in specs] + [1.0]) + 50.0
        marks = [[[x, -0.1], [x + MARK_EVERY_M / 2, -0.1]] for x in np.arange(x0, x1, MARK_EVERY_M)]
        rec.log("world/road", rr.LineStrips2D([[[x0, -2.5], [x1, -2.5]], [[x0, 2.5], [x1, 2.5]], *marks],
                                              colors=[(90, 90, 90)], radii=0.12), static=True)
        for i, v in enumerate(specs):
            color = PALETTE[i % len(PALETTE)]
            for what in ("speed", "gap", "accel", "jerk"):
                rec.log(f"plots/{what}/{v.id}", rr.SeriesLines(colors=[color], names=[v.id]), static=True)

    # -------------------------------------------------------------- records in
    def consume(self, r: Record) -> None:
        t = r.t_ns / NS
        topic = r.topic
        if topic.startswith("/state/"):
            self._state(r.obj())
        elif topic.startswith("/rx/"):
            m = r.obj()
            self._scalar(link_path(m["sender"], m["receiver"], "latency"), t, m["latency_s"])
        elif topic == "/channel/stats":
            for item in r.obj()["links"]:
                st = item["stats"]
                if st.get("pdr") is not None:
                    self._scalar(link_path(item["sender"], item["receiver"], "pdr"), t, st["pdr"])
                self._scalar(link_path(item["sender"], item["receiver"], "drops"), t, st["sent"] - st["delivered"])
        elif topic == "/events":
            e = r.obj()
            text = f"{e['kind']} {e['subject']}".strip() + (f": {e['detail']}" if e["detail"] else "")
            for col, x in zip(self.texts, (t, text, LEVELS.get(e["kind"], "INFO"))):
                col.append(x)
            self.rows += 1
        if self.rows and time.monotonic() - self.last_flush >= self.flush_every_s:
            self.flush()

    def _scalar(self, path: str, t: float, value: float) -> None:
        ts, vs = self.scalars[path]
        ts.append(t)
        vs.append(value)
        self.rows += 1

    def _state(self, st: dict) -> None:
        vid, t, src = st["vehicle"], st["t_s"], st["source"]
        length = self.length.get(vid, 5.0)
        b = self.boxes[f"world/vehicles/{vid}"]
        b["t"].append(t)
        b["centers"].append((st["position_m"] - length / 2, 0.0))
        b["half_sizes"].append((length / 2, HALF_WIDTH_M))
        b["colors"].append(SOURCE_COLORS.get(src, (255, 255, 255)))
        b["labels"].append(f"{vid} ({src})")
        if vid == self.frame:
            f = self.boxes["world"]
            f["t"].append(t)
            f["translation"].append((-st["position_m"], 0.0, 0.0))
        self._scalar(f"plots/speed/{vid}", t, st["speed_mps"])
        self._scalar(f"plots/accel/{vid}", t, st["accel_mps2"])
        prev = self.prev_accel.get(vid)
        if prev is not None:
            self._scalar(f"plots/jerk/{vid}", t, (st["accel_mps2"] - prev) / self.dt)
        self.prev_accel[vid] = st["accel_mps2"]
        for k, _states, leaders in self.steps.add(st):
            for who, (ahead, gap, _) in leaders.items():
                if ahead is not None and math.isfinite(gap):
                    self._scalar(f"plots/gap/{who}", k * self.dt, gap)

    # -------------------------------------------------------------- out
    def flush(self) -> None:
        rec = self.rec
        for path, (ts, vs) in self.scalars.items():
            if ts:
                rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(ts))],
                                 columns=rr.Scalars.columns(scalars=np.asarray(vs, dtype=np.float64)))
                ts.clear()
                vs.clear()
        for path, b in self.boxes.items():
            if path == "world" and b["t"]:
                rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(b["t"]))],
                                 columns=rr.Transform3D.columns(translation=np.asarray(b["translation"])))
                for col in b.values():
                    col.clear()
            elif b["t"]:
                rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(b["t"]))],
                                 columns=rr.Boxes2D.columns(
                                     centers=np.asarray(b["centers"]), half_sizes=np.asarray(b["half_sizes"]),
                                     colors=np.asarray(b["colors"], dtype=np.uint8), labels=b["labels"],
                                     show_labels=[True] * len(b["t"])))
                for col in b.values():
                    col.clear()
        ts, texts, levels = self.texts
        if ts:
            rec.send_columns("events", indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(ts))],
                             columns=rr.TextLog.columns(text=texts, level=levels))
            for col in self.texts:
                col.clear()
        self.rows = 0
        self.last_flush = time.monotonic()

    def close(self) -> None:
        """Send what is buffered and close the sinks (an .rrd gets its footer)."""
        self.flush()
        self.rec.flush()
        self.rec.disconnect()


def recording(run_id: str) -> rr.RecordingStream:
    """The run's recording stream (no sink yet: see ``testbed.record.viewer.attach``)."""
    return rr.RecordingStream(APP_ID, recording_id=run_id)
