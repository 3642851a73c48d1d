"""testbed/record/foxglove.py on hand-made records: Log levels, step assembly, the schemas it names."""

from __future__ import annotations

import pytest

from testbed.bus.messages import Event, encode_event
from testbed.config.scenario import load_scenario
from testbed.record import foxglove as fx
from testbed.record.topics import Record, dump, ns

pb = pytest.importorskip("google.protobuf.descriptor_pb2")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402


def decode(name: str, data: bytes):
    encoding, schema_data, message_encoding = fx.schema(name)
    assert encoding == message_encoding == "protobuf"
    pool = descriptor_pool.DescriptorPool()
    for f in pb.FileDescriptorSet.FromString(schema_data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name)).FromString(data)


def event(kind: str, t_s: float, subject: str = "", detail: str = "") -> Record:
    return Record("/events", "v2x.Event", ns(t_s), encode_event(Event(kind, t_s, 0.0, subject, detail)))


def state(vid: str, k: int, x: float, source: str = "v2x") -> Record:
    m = {"v": 1, "type": "state", "vehicle": vid, "k": k, "t_s": k * 0.1, "position_m": x, "speed_mps": 20.0,
         "accel_mps2": 0.0, "source": source, "bound": "acc", "internals": {}, "by": "vehicle", "final": False}
    return Record(f"/state/{vid}", "v2x.State", ns(k * 0.1), dump(m), k, m)


@pytest.mark.parametrize(("kind", "level"), [("collision", "ERROR"), ("process_lost", "WARNING"),
                                             ("burst_start", "DEBUG"), ("fallback_sensor", "INFO"),
                                             ("something_new", "INFO")])
def test_an_event_is_a_log_at_its_level(kind, level):
    conv = fx.FoxgloveChannels(load_scenario("paper-platoon"))
    (r,) = conv.consume(event(kind, 12.3, "cav2", "what happened"))
    assert (r.topic, r.schema, r.t_ns) == ("/foxglove/log", "foxglove.Log", ns(12.3))
    m = decode("foxglove.Log", r.data)
    assert type(m).DESCRIPTOR.fields_by_name["level"].enum_type.values_by_number[m.level].name == level
    assert (m.name, m.message, m.timestamp.seconds, m.timestamp.nanos) == (kind, "cav2: what happened", 12, 300_000_000)


def test_a_step_is_drawn_once_the_next_is_complete_and_a_missing_one_at_the_end():
    """Step k is drawn once every vehicle's state of k + 1 is in (the beacons delivered at k may come
    after its states: another publisher), the rest at the end; a second state of a step is not drawn."""
    s = load_scenario("paper-platoon")
    ids = [v.id for v in s.vehicles]
    conv = fx.FoxgloveChannels(s)
    assert all(conv.consume(state(vid, 0, 10.0 * i)) == [] for i, vid in enumerate(ids))
    assert conv.consume(state(ids[0], 0, 1.0)) == []  # a second state of step 0: the first is kept
    assert all(conv.consume(state(vid, 1, 10.0 * i + 2)) == [] for i, vid in enumerate(ids[:-1]))
    out = conv.consume(state(ids[-1], 1, 99.0))  # step 1 complete: step 0 is drawn
    assert [r.topic for r in out] == ["/foxglove/scene", "/foxglove/v2x", "/foxglove/tf"]
    assert [r.t_ns for r in out] == [0, 0, 0]
    ents = decode("foxglove.SceneUpdate", out[0].data).entities
    assert [e.id for e in ents] == ids
    assert conv.consume(state(ids[1], 0, 5.0)) == []  # late (a step already drawn): not drawn again
    conv.consume(state(ids[1], 2, 21.0))  # step 2 never completes (real time): drawn at the end, as it is
    (scene1, v2x1, tf1, scene2, v2x2) = conv.finish()
    assert [r.t_ns for r in (scene1, v2x1, tf1)] == [ns(0.1)] * 3
    assert [e.id for e in decode("foxglove.SceneUpdate", scene1.data).entities] == ids
    assert [e.id for e in decode("foxglove.SceneUpdate", scene2.data).entities] == [ids[1]]
    assert v2x2.topic == "/foxglove/v2x"


def test_the_source_colours_are_rerun_s():
    from testbed.record.rerun_sink import SOURCE_COLORS

    assert fx.SOURCE_RGB == SOURCE_COLORS


def test_every_schema_named_is_a_foxglove_well_known_one():
    for name in (fx.SCENE, fx.TRANSFORM, fx.LOG):
        encoding, data, _ = fx.schema(name)
        files = pb.FileDescriptorSet.FromString(data).file
        assert any(f"{f.package}.{m.name}" == name for f in files for m in f.message_type)
