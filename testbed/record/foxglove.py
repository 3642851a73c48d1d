"""Foxglove-native channels of a run: the platoon in 3D, its V2X traffic and its events as a log.

Pure conversion: ``FoxgloveChannels.consume(record)`` takes the run's MCAP records (the ones the
``Recording`` writes, events derived by the recorder included) and returns the Foxglove records they
give, built and encoded with the well-known schemas of ``foxglove-sdk`` (``foxglove.messages``,
protobuf; schema data = the SDK's ``FileDescriptorSet``). The in-process engine and the recorder feed
the same records, so both give the same Foxglove messages for the same run.

| topic | schema | one message per |
|---|---|---|
| ``/foxglove/lane`` | ``foxglove.SceneUpdate`` | run (t = 0): entity ``lane``, the lane's edges and centre marks |
| ``/foxglove/scene`` | ``foxglove.SceneUpdate`` | step: one entity per vehicle (id = vehicle id) |
| ``/foxglove/v2x`` | ``foxglove.SceneUpdate`` | step: entity ``v2x``, an arc per beacon delivered and per loss seen |
| ``/foxglove/tf`` | ``foxglove.FrameTransform`` | step: ``lane`` -> ``platoon`` (follows the front vehicle) |
| ``/foxglove/log`` | ``foxglove.Log`` | event of ``/events`` |

All in frame ``lane``: x along the lane (m, the recorded ``position_m`` is the front bumper), y
across, z up. A vehicle is a body cube coloured by its controller model (``MODEL_RGB``) with a roof
cube coloured by its controller input source (``SOURCE_RGB``: v2x green, fused blue, sensor orange,
free grey, script purple, as in Rerun) and a label ``<id> <model> <source>``. An arc of ``/foxglove/v2x``
goes from the sender's roof to the receiver's (its height grows with the distance, so links do not
overlap): green for a beacon delivered in the step, red for a link whose delivered sequence numbers
jumped in the step (the beacons lost, seen when the next one arrives, as ``burst_start`` sees them).
Log levels: a modelled loss is data (``DEBUG``), fallbacks and run start/end ``INFO``, a lost process
or a takeover ``WARNING``, a collision ``ERROR`` (``LEVELS``).
"""

from __future__ import annotations

from functools import cache

from foxglove import messages as fm

from testbed.config.scenario import vehicle_specs
from testbed.record.topics import NS, Record, ns

LANE, PLATOON = "lane", "platoon"  # frames
TOPIC_LANE, TOPIC_SCENE, TOPIC_V2X, TOPIC_TF, TOPIC_LOG = (
    "/foxglove/lane", "/foxglove/scene", "/foxglove/v2x", "/foxglove/tf", "/foxglove/log")
SCENE, TRANSFORM, LOG = "foxglove.SceneUpdate", "foxglove.FrameTransform", "foxglove.Log"
WIDTH_M, HEIGHT_M, ROOF_M = 1.8, 1.5, 0.3  # a car's box (the scenario gives the length)
LANE_HALF_WIDTH_M, MARK_EVERY_M = 1.75, 20.0
SOURCE_RGB = {"v2x": (46, 160, 67), "fused": (31, 119, 180), "sensor": (255, 127, 14), "free": (150, 150, 150),
              "script": (148, 103, 189)}  # as testbed/record/rerun_sink.py: SOURCE_COLORS
MODEL_RGB = {"iadm": (31, 119, 180), "idm": (140, 86, 75), "acc": (23, 190, 207), "cacc": (44, 160, 44),
             "ploeg": (227, 119, 194), "scripted": (127, 127, 127)}
OTHER_MODEL_RGB = (188, 189, 34)
DELIVERED_RGBA, LOST_RGBA = (46, 160, 67, 0.8), (214, 39, 40, 1.0)
LEVELS = {"burst_start": "Debug", "burst_end": "Debug", "process_lost": "Warning", "takeover": "Warning",
          "clock_offset": "Warning", "timing_degraded": "Warning", "collision": "Error"}  # others: Info


@cache
def schema(name: str) -> tuple[str, bytes, str]:
    """(schema encoding, schema data, message encoding) of a well-known schema, from the SDK."""
    s = getattr(fm, name.removeprefix("foxglove.")).get_schema()
    if s.name != name:
        raise KeyError(name)
    return s.encoding, bytes(s.data), s.encoding  # protobuf: a FileDescriptorSet; messages protobuf


def is_foxglove(schema_name: str) -> bool:
    return schema_name.startswith("foxglove.")


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=t_ns // NS, nsec=t_ns % NS)


def _color(rgb, a: float = 1.0) -> fm.Color:
    return fm.Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=a)


_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)


def _pose(x: float, y: float, z: float) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_IDENTITY)


def _cube(x: float, z: float, length: float, width: float, height: float, color: fm.Color) -> fm.CubePrimitive:
    return fm.CubePrimitive(pose=_pose(x, 0.0, z), size=fm.Vector3(x=length, y=width, z=height), color=color)


def _arc(x0: float, x1: float, color: fm.Color, thickness: float) -> fm.LinePrimitive:
    z0 = HEIGHT_M + ROOF_M
    top = z0 + 0.5 + 0.15 * abs(x1 - x0)
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_ORIGIN,
                            thickness=thickness, scale_invariant=True,
                            points=[fm.Point3(x=x0, y=0.0, z=z0), fm.Point3(x=(x0 + x1) / 2, y=0.0, z=top),
                                    fm.Point3(x=x1, y=0.0, z=z0)], color=color)


class FoxgloveChannels:
    """``consume(record)`` -> the Foxglove records it completes; ``finish()`` -> what is still pending."""

    def __init__(self, scenario) -> None:
        self.dt = scenario.step_s
        self.n_steps = scenario.n_steps  # a sender's own beacons are numbered by step: 0..n_steps
        self.specs = vehicle_specs(scenario)
        self.ids = [v.id for v in self.specs]
        self.known = frozenset(self.ids)
        self.length = {v.id: v.length_m for v in self.specs}
        self.model = {v.id: v.controller.model for v in self.specs}
        self.body = {vid: _color(MODEL_RGB.get(m, OTHER_MODEL_RGB)) for vid, m in self.model.items()}
        self.roof = {src: _color(rgb) for src, rgb in SOURCE_RGB.items()}
        self.delivered, self.lost = _color(DELIVERED_RGBA[:3], DELIVERED_RGBA[3]), _color(LOST_RGBA[:3])
        self.front = max(self.specs, key=lambda v: v.initial_position_m).id  # the platoon frame follows it
        self.pending: dict[int, dict[str, dict]] = {}
        self.links: dict[int, list[tuple[str, str, bool]]] = {}  # step -> (sender, receiver, lost before)
        self.max_seq: dict[tuple[str, str], int] = {}
        self.next_k = 0
        self.lane_done = False
        self.scenario = scenario

    # -------------------------------------------------------------- records in
    def consume(self, r: Record) -> list[Record]:
        topic = r.topic
        if topic.startswith("/state/"):
            return self._state(r.obj())
        if topic.startswith("/rx/"):
            self._rx(r.obj())
        elif topic == "/events":
            return [self._log(r)]
        elif topic == "/run/scenario" and not self.lane_done:
            self.lane_done = True
            return [self._lane()]
        return []

    def finish(self) -> list[Record]:
        """The steps still incomplete (a vehicle's state missing), as they are."""
        out = []
        for k in sorted(self.pending):
            out += self._step(k, self.pending.pop(k))
        return out

    def _state(self, st: dict) -> list[Record]:
        vid, k = st.get("vehicle"), st.get("k")
        if vid not in self.known or not isinstance(k, int) or isinstance(k, bool) or k < self.next_k:
            return []  # a forged, foreign or late state: recorded as it came, not drawn
        step = self.pending.setdefault(k, {})
        if vid in step:
            return []  # a second state of the step (a ghost's, a forgery): the first is drawn
        step[vid] = st
        if len(step) < len(self.ids):
            return []
        # step k is complete: every earlier step is drawn (incomplete ones as they are: real time),
        # k itself once k + 1 is complete (or at the end). The beacons delivered at a step come from
        # another publisher than its states and may be taken in after them: a step's lag keeps a
        # lockstep recording's arcs where the in-process engine draws them, however loaded the recorder
        out = []
        for j in sorted(j for j in self.pending if j < k):
            out += self._step(j, self.pending.pop(j))
        self.next_k = k
        return out

    def _rx(self, m: dict) -> None:
        link = (m["sender"], m["receiver"])
        seq = m["beacon"]["seq"]
        if not 0 <= seq <= self.n_steps:  # not in the sender's sequence (a flood copy, a forgery): no loss count
            return
        last = self.max_seq.get(link)
        if last is not None and seq <= last:
            return  # overtaken or repeated: drawn when it first came
        self.max_seq[link] = seq
        k = m["k"] if m.get("k") is not None else round(m["t_s"] / self.dt)
        self.links.setdefault(max(k, self.next_k), []).append(
            (link[0], link[1], last is not None and seq > last + 1))

    # -------------------------------------------------------------- records out
    def _step(self, k: int, states: dict[str, dict]) -> list[Record]:
        t_ns = ns(k * self.dt)
        stamp = _stamp(t_ns)
        ents = [self._vehicle(vid, states[vid], stamp) for vid in self.ids if vid in states]
        out = [Record(TOPIC_SCENE, SCENE, t_ns, fm.SceneUpdate(entities=ents).encode(), k)]
        x = {vid: st["position_m"] - self.length[vid] / 2 for vid, st in states.items()}
        arcs = []
        for sender, receiver, lost in self.links.pop(k, ()):
            if sender in x and receiver in x:
                if lost:
                    arcs.append(_arc(x[sender], x[receiver], self.lost, 4.0))
                arcs.append(_arc(x[sender], x[receiver], self.delivered, 1.5))
        out.append(Record(TOPIC_V2X, SCENE, t_ns, fm.SceneUpdate(entities=[
            fm.SceneEntity(timestamp=stamp, frame_id=LANE, id="v2x", lines=arcs)]).encode(), k))
        if self.front in states:
            tf = fm.FrameTransform(timestamp=stamp, parent_frame_id=LANE, child_frame_id=PLATOON,
                                   translation=fm.Vector3(x=states[self.front]["position_m"], y=0.0, z=0.0),
                                   rotation=_IDENTITY)
            out.append(Record(TOPIC_TF, TRANSFORM, t_ns, tf.encode(), k))
        return out

    def _vehicle(self, vid: str, st: dict, stamp: fm.Timestamp) -> fm.SceneEntity:
        length, src, model = self.length[vid], st["source"], self.model[vid]
        x = st["position_m"] - length / 2
        roof = self.roof.get(src) or _color((255, 255, 255))
        return fm.SceneEntity(
            timestamp=stamp, frame_id=LANE, id=vid,
            metadata=[fm.KeyValuePair(key="model", value=model), fm.KeyValuePair(key="source", value=src)],
            cubes=[_cube(x, HEIGHT_M / 2, length, WIDTH_M, HEIGHT_M, self.body[vid]),
                   _cube(x, HEIGHT_M + ROOF_M / 2, length * 0.5, WIDTH_M * 0.9, ROOF_M, roof)],
            texts=[fm.TextPrimitive(pose=_pose(x, 0.0, HEIGHT_M + ROOF_M + 1.0), billboard=True, font_size=14.0,
                                    scale_invariant=True, color=_color((255, 255, 255)),
                                    text=f"{vid} {model} {src}")])

    def _lane(self) -> Record:
        s, specs = self.scenario, self.specs
        x0 = min(v.initial_position_m for v in specs) - 50.0
        x1 = max(v.initial_position_m for v in specs) + 1.2 * s.duration_s * max(
            [v.initial_speed_mps for v in specs] + [1.0]) + 50.0
        grey = _color((90, 90, 90))
        edges = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_ORIGIN,
                                  thickness=0.15, points=[fm.Point3(x=x0, y=y, z=0.0), fm.Point3(x=x1, y=y, z=0.0)],
                                  color=grey) for y in (-LANE_HALF_WIDTH_M, LANE_HALF_WIDTH_M)]
        marks, x = [], x0
        while x < x1:
            marks += [fm.Point3(x=x, y=0.0, z=0.0), fm.Point3(x=x + MARK_EVERY_M / 2, y=0.0, z=0.0)]
            x += MARK_EVERY_M
        edges.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=_ORIGIN,
                                      thickness=0.1, points=marks, color=grey))
        ent = fm.SceneEntity(timestamp=_stamp(0), frame_id=LANE, id="lane", lines=edges)
        return Record(TOPIC_LANE, SCENE, 0, fm.SceneUpdate(entities=[ent]).encode())

    def _log(self, r: Record) -> Record:
        e = r.obj()
        kind, subject, detail = e["kind"], e.get("subject") or "", e.get("detail") or ""
        text = ": ".join(x for x in (subject, detail) if x) or kind
        level = getattr(fm.LogLevel, LEVELS.get(kind, "Info"))
        msg = fm.Log(timestamp=_stamp(r.t_ns), level=level, message=text, name=kind, file="", line=0)
        return Record(TOPIC_LOG, LOG, r.t_ns, msg.encode())


# ------------------------------------------------------------------ the layout (docs/foxglove-layout.json)
def layout(vehicle_ids: list[str]) -> str:
    """A Foxglove layout (``foxglove.layouts``) for a run of ``vehicle_ids``: the 3D panel on the scene,
    following the platoon, over the speed and gap plots (the ``/state`` JSON channels) and the log."""
    import json

    import foxglove.layouts as fl

    def plot(title: str, field: str, ids: list[str]) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"/state/{vid}.{field}", label=vid) for vid in ids]))

    three_d = fl.ThreeDeePanel(title="platoon", config=fl.ThreeDeeConfig(
        follow_tf=PLATOON, follow_mode="follow-position",
        topics={t: fl.BaseRendererSceneUpdateTopicSettings(visible=True) for t in (TOPIC_LANE, TOPIC_SCENE, TOPIC_V2X)}))
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=TOPIC_LOG, min_log_level=1))
    followers = vehicle_ids[1:]
    content = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=three_d),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=plot("speed (m/s)", "speed_mps", vehicle_ids)),
            fl.SplitItem(content=plot("s_fgap (m), the controller's gap input", "internals.s_fgap_m", followers)),
            fl.SplitItem(content=log)]))])
    return json.dumps(json.loads(fl.Layout(content=content).to_json()), indent=2) + "\n"
