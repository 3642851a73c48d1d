"""The MCAP writer and reader of testbed/record: topics, schemas, times, compression, recovery."""

from __future__ import annotations

import json

import pytest

from testbed.bus.messages import Event, Rx, Truth, encode_event, encode_rx, encode_truth
from testbed.record.mcap_io import McapWriter, read_mcap
from testbed.record.topics import SCHEMAS, Record, from_bus
from vehicles.perception import Beacon, SensorReading

mcap_reader = pytest.importorskip("mcap.reader")


def _truth(k: int) -> Record:
    return from_bus("truth", "cav1", encode_truth(Truth("cav1", k, 10.0 * k, 25.0, 0.0)), 0.1)[0]


def test_records_round_trip_with_schemas_times_and_zstd(tmp_path):
    path = tmp_path / "run.mcap"
    w = McapWriter(path, chunk_bytes=4096)
    for k in range(500):
        w.write(_truth(k))
    w.write(from_bus("events", "", encode_event(Event("run_end", 49.9, 0.0)), 0.1)[0])
    w.close()
    with path.open("rb") as fh:  # the standard indexed reader takes it
        reader = mcap_reader.make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 501
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert len(summary.chunk_indexes) > 1
        seen = []
        for schema, channel, message in reader.iter_messages(topics=["/truth/cav1"]):
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert json.loads(schema.data) == SCHEMAS["v2x.Truth"]
            assert message.log_time == message.publish_time == round(message.sequence * 0.1 * 1e9)
            seen.append(message.sequence)
    assert seen == list(range(500))
    got = read_mcap(path)
    assert not got.recovered and len(got.records) == 501
    assert got.records[0].data == _truth(0).data


def test_rx_is_split_per_link_with_the_sensor_reading():
    b = Beacon("lead", 3, 0.3, 100.0, 25.0, 0.0, 5.0)
    recs = from_bus("rx", "cav1", encode_rx(Rx("cav1", 4, (b,), SensorReading(True, 14.0, 25.0))), 0.1)
    assert [r.topic for r in recs] == ["/rx/cav1/lead", "/sensor/cav1"]
    link = recs[0].obj()
    assert link["k"] == 4 and link["beacon"]["seq"] == 3
    assert link["latency_s"] == pytest.approx(0.1) and recs[0].sequence == 3
    assert recs[1].obj()["sensor"] == {"detected": True, "gap_m": 14.0, "speed_mps": 25.0}


@pytest.mark.parametrize("payload", [b"\xff not json", b'{"v": 2, "type": "truth"}',
                                     b'{"v": 1, "type": "truth", "vehicle": "cav9", "k": 0}', b"[]"])
def test_malformed_payloads_raise_for_the_caller_to_count(payload):
    with pytest.raises((ValueError, KeyError, TypeError)):
        from_bus("truth", "cav1", payload, 0.1)


def test_a_truncated_file_is_read_through_the_recovery_path(tmp_path):
    path = tmp_path / "run.mcap"
    w = McapWriter(path, chunk_bytes=2048)
    for k in range(1000):
        w.write(_truth(k))
    w._w.flush()  # noqa: SLF001 - what a killed writer leaves: chunks so far, no summary
    size = path.stat().st_size
    w._fh.close()  # noqa: SLF001
    for cut in (size, size - 7, size // 2):
        trunc = tmp_path / f"cut-{cut}.mcap"
        trunc.write_bytes(path.read_bytes()[:cut])
        with trunc.open("rb") as fh, pytest.raises(Exception):
            list(mcap_reader.make_reader(fh).iter_messages())  # the indexed reader refuses it
        got = read_mcap(trunc)
        assert got.recovered
        seqs = [r.sequence for r in got.records]
        assert seqs == list(range(len(seqs)))  # a prefix, in order, nothing invented
        if cut == size // 2:
            assert 0 < len(seqs) < 1000  # the chunks before the cut
        else:
            assert len(seqs) == 1000  # only the trailing message index is cut
