"""The Foxglove-native channels of run.mcap, read with the standard mcap reader and decoded with the
Foxglove schemas the file carries (protobuf FileDescriptorSets, through google.protobuf):
one scene entity per vehicle per step at the recorded positions, colours by controller input,
V2X arcs, events as Log, and lockstep giving the same messages as inprocess.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

mcap_reader = pytest.importorskip("mcap.reader")
pb_descriptor = pytest.importorskip("google.protobuf.descriptor_pb2")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

from testbed.record import foxglove as fx  # noqa: E402

RUN_TIMEOUT_S = 180
DURATION_S = 20
STEP_S = 0.1
N = round(DURATION_S / STEP_S)  # steps 0..N
IDS = ["lead", "cav1", "cav2", "cav3", "cav4"]
LENGTH_M = 5.0  # lossy-v2x: every vehicle
FOXGLOVE = {"/foxglove/lane": "foxglove.SceneUpdate", "/foxglove/scene": "foxglove.SceneUpdate",
            "/foxglove/v2x": "foxglove.SceneUpdate", "/foxglove/tf": "foxglove.FrameTransform",
            "/foxglove/log": "foxglove.Log"}
DOCS = Path(__file__).resolve().parents[2] / "docs"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """lossy-v2x (PDR 0.8, bursts: fallbacks to the sensor), 20 s, inprocess and lockstep."""
    root = tmp_path_factory.mktemp("foxglove")
    out = {}
    for mode in ("inprocess", "lockstep"):
        out[mode] = root / mode
        p = subprocess.run([sys.executable, "-m", "testbed", "run", "lossy-v2x", "--mode", mode, "--duration-s",
                            str(DURATION_S), "--rerun", "none", "--out", str(out[mode])],
                           capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
        assert p.returncode == 0, p.stderr
    return out


class Decoder:
    """Message classes built from the schema records of the file itself."""

    def __init__(self) -> None:
        self.classes: dict[str, type] = {}

    def __call__(self, schema, data: bytes):
        cls = self.classes.get(schema.name)
        if cls is None:
            assert schema.encoding == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            for f in pb_descriptor.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(f)
            cls = self.classes[schema.name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        return cls.FromString(data)


def read(path: Path) -> tuple[dict[str, list], dict[str, list]]:
    """(foxglove topic -> [(log_time, decoded)], data topic -> [decoded JSON]) in log-time order."""
    fox: dict[str, list] = {}
    data: dict[str, list] = {}
    decode = Decoder()
    with path.open("rb") as fh:
        for schema, channel, m in mcap_reader.make_reader(fh).iter_messages():
            if channel.topic.startswith("/foxglove/"):
                assert (schema.name, channel.message_encoding) == (FOXGLOVE[channel.topic], "protobuf")
                fox.setdefault(channel.topic, []).append((m.log_time, decode(schema, m.data)))
            else:
                data.setdefault(channel.topic, []).append(json.loads(m.data))
    return fox, data


@pytest.fixture(scope="module")
def decoded(runs) -> dict[str, tuple[dict, dict]]:
    return {mode: read(d / "run.mcap") for mode, d in runs.items()}


def rgba(c) -> tuple[float, ...]:
    return (c.r, c.g, c.b, c.a)


@pytest.mark.parametrize("mode", ["inprocess", "lockstep"])
def test_one_scene_entity_per_vehicle_per_step_at_the_recorded_positions(runs, decoded, mode):
    fox, _ = decoded[mode]
    assert set(fox) == set(FOXGLOVE)
    scene = fox["/foxglove/scene"]
    assert len(scene) == N + 1
    entities = [(t, e) for t, u in scene for e in u.entities]
    assert len(entities) == len(IDS) * (N + 1)  # vehicles x steps
    assert Counter(e.id for _, e in entities) == {vid: N + 1 for vid in IDS}
    with (runs[mode] / "trajectories.csv").open() as fh:
        rows = {(round(float(r["t_s"]) / STEP_S), r["vehicle"]): r for r in csv.DictReader(fh)}
    for k, (t, u) in enumerate(scene):
        assert t == round(k * STEP_S * 1e9)
        for e in u.entities:
            row = rows[(k, e.id)]
            assert e.frame_id == "lane" and e.timestamp.seconds * 10**9 + e.timestamp.nanos == t
            body, roof = e.cubes
            assert body.pose.position.x + body.size.x / 2 == pytest.approx(float(row["position_m"]), abs=1e-9)
            assert body.size.x == LENGTH_M and body.size.y == fx.WIDTH_M
            assert {m.key: m.value for m in e.metadata}["source"] == row["source"]
    assert [tf.translation.x for _, tf in fox["/foxglove/tf"]] == [
        float(rows[(k, "lead")]["position_m"]) for k in range(N + 1)]  # the platoon frame follows the lead


def test_colours_tell_the_controller_input_and_the_model(decoded):
    fox, _ = decoded["inprocess"]
    roof: dict[str, set] = {}
    body: dict[str, set] = {}
    for _, u in fox["/foxglove/scene"]:
        for e in u.entities:
            src = {m.key: m.value for m in e.metadata}["source"]
            roof.setdefault(src, set()).add(rgba(e.cubes[1].color))
            body.setdefault(e.id, set()).add(rgba(e.cubes[0].color))
    assert {"v2x", "sensor", "script"} <= set(roof)  # lossy-v2x: the CAVs fall back to the sensor
    assert all(len(colours) == 1 for colours in roof.values())
    assert len({c for colours in roof.values() for c in colours}) == len(roof)  # v2x != sensor != script
    assert body["lead"] != body["cav1"] == body["cav2"]  # scripted vs IADM


def test_v2x_arcs_are_the_deliveries_and_the_losses(decoded):
    fox, data = decoded["inprocess"]
    assert len(fox["/foxglove/v2x"]) == N + 1
    arcs = Counter()
    for _, u in fox["/foxglove/v2x"]:
        (e,) = u.entities
        for line in e.lines:
            arcs["lost" if rgba(line.color)[:3] == pytest.approx(tuple(c / 255 for c in fx.LOST_RGBA[:3]))
                 else "delivered"] += 1
            assert len(line.points) == 3
    new = Counter()  # a link's delivered beacons, each the first time its sequence number is above the last
    for topic, ms in data.items():
        if topic.startswith("/rx/"):
            last = -1
            for m in ms:
                if m["beacon"]["seq"] > last:
                    new["delivered"] += 1
                    new["lost"] += last >= 0 and m["beacon"]["seq"] > last + 1
                    last = m["beacon"]["seq"]
    assert arcs == new and new["lost"] > 0
    assert sum(e["kind"] == "burst_start" for e in data["/events"]) == new["lost"]
    (_, lane), = fox["/foxglove/lane"]
    assert [e.id for e in lane.entities] == ["lane"] and len(lane.entities[0].lines) == 3


def test_events_are_foxglove_logs_with_levels(decoded):
    fox, data = decoded["inprocess"]
    logs = [m for _, m in fox["/foxglove/log"]]
    assert len(logs) == len(data["/events"])
    names = {m.name: m for m in logs}
    assert {"run_start", "run_end", "fallback_sensor", "fallback_v2x", "burst_start", "burst_end"} <= set(names)
    enum = type(logs[0]).DESCRIPTOR.fields_by_name["level"].enum_type.values_by_number
    lv = {n: enum[m.level].name for n, m in names.items()}
    assert lv["burst_start"] == lv["burst_end"] == "DEBUG"  # a modelled loss is data
    assert lv["fallback_sensor"] == lv["run_start"] == "INFO"
    e = next(e for e in data["/events"] if e["kind"] == "fallback_sensor")
    m = next(m for m in logs if m.name == "fallback_sensor")
    assert m.message == f"{e['subject']}: {e['detail']}" and m.timestamp.seconds + m.timestamp.nanos / 1e9 == \
        pytest.approx(e["t_s"], abs=1e-9)


def test_lockstep_gives_the_same_foxglove_messages_as_inprocess(runs):
    def raw(path):
        got: dict[str, list] = {}
        with path.open("rb") as fh:
            for _s, c, m in mcap_reader.make_reader(fh).iter_messages():
                if c.topic.startswith("/foxglove/"):
                    got.setdefault(c.topic, []).append((m.log_time, bytes(m.data)))
        return got

    a, b = raw(runs["inprocess"] / "run.mcap"), raw(runs["lockstep"] / "run.mcap")
    for topic in ("/foxglove/lane", "/foxglove/scene", "/foxglove/v2x", "/foxglove/tf"):
        assert a[topic] == b[topic], topic  # byte for byte, at the same times
    # the events of the derived kinds (run start/end come from different publishers in the two modes)
    derived = ("fallback_sensor", "fallback_v2x", "burst_start", "burst_end", "controller_fallback", "collision")
    dec = Decoder()
    with (runs["inprocess"] / "run.mcap").open("rb") as fh:
        schema = next(s for s, c, _ in mcap_reader.make_reader(fh).iter_messages(topics=["/foxglove/log"]))

    def logs(got):
        ms = [(t, dec(schema, d)) for t, d in got["/foxglove/log"]]
        return Counter((t, m.level, m.name, m.message) for t, m in ms if m.name in derived)

    assert logs(a) == logs(b) and sum(logs(a).values()) > 0


def test_the_docs_layout_is_the_generated_one():
    assert (DOCS / "foxglove-layout.json").read_text() == fx.layout(IDS)
    layout = json.loads((DOCS / "foxglove-layout.json").read_text())
    panels = []

    def walk(node):
        if node.get("type") == "panel":
            panels.append(node)
        for item in node.get("items", ()):
            walk(item["content"])

    walk(layout["content"])
    assert {p["panelType"] for p in panels} == {"ThreeDee", "Plot", "Log"}
    three_d = next(p for p in panels if p["panelType"] == "ThreeDee")
    assert set(three_d["config"]["topics"]) == {"/foxglove/lane", "/foxglove/scene", "/foxglove/v2x"}
    assert three_d["config"]["followTf"] == "platoon"
