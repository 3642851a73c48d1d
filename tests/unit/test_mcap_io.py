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


def _full_disk_after(monkeypatch, nbytes: int) -> dict:
    """Writes into run.mcap succeed until ``nbytes`` of it are written, then ENOSPC (a short write at
    the limit, as the kernel does), until the reserve is deleted; then the disk has room again."""
    import errno
    import os

    from testbed.record import mcap_io

    state = {"written": 0, "full_hits": 0, "released": False}

    def write(fd, data):
        if not state["released"]:
            room = nbytes - state["written"]
            if room <= 0:
                state["full_hits"] += 1
                raise OSError(errno.ENOSPC, "No space left on device")
            data = data[:room]
        n = os.write(fd, data)
        state["written"] += n
        return n

    real_release = mcap_io._ReservedFile._release

    def release(self):
        ok = real_release(self)
        state["released"] = state["released"] or ok
        return ok

    monkeypatch.setattr(mcap_io, "_os_write", write)
    monkeypatch.setattr(mcap_io._ReservedFile, "_release", release)
    return state


def test_a_full_disk_is_finished_from_the_reserve_into_a_standard_file(tmp_path, monkeypatch):
    from testbed.record.mcap_io import reserve_path

    path = tmp_path / "run.mcap"
    w = McapWriter(path, chunk_bytes=2048, reserve_bytes=1 << 20)
    assert reserve_path(path).stat().st_size == 1 << 20 and w.reserve_error is None
    state = _full_disk_after(monkeypatch, 20_000)
    k = 0
    while not w.disk_full:
        w.write(_truth(k))
        k += 1
    written = k  # the message whose chunk met the full disk went out whole, from the reserve
    for j in range(k, k + 50):
        w.write(_truth(j))  # after the full disk: refused, counted
    w.close()
    assert state["full_hits"] == 1 and not reserve_path(path).exists() and w.lost == 50
    with path.open("rb") as fh:
        reader = mcap_reader.make_reader(fh)
        assert reader.get_summary().statistics.message_count == written
        seqs = [m.sequence for _s, _c, m in reader.iter_messages()]
    assert seqs == list(range(written))


def test_without_room_for_a_reserve_the_writer_goes_on_and_says_so(tmp_path, monkeypatch):
    import errno
    import os

    def no_room(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", no_room)
    path = tmp_path / "run.mcap"
    w = McapWriter(path, reserve_bytes=1 << 20)
    assert w.reserve_error and "No space left" in w.reserve_error
    w.write(_truth(0))
    w.close()
    assert not (tmp_path / "run.mcap.reserve").exists()
    assert read_mcap(path).records[0].sequence == 0


def test_an_inprocess_recording_on_a_full_disk_fails_and_leaves_a_standard_file(tmp_path, monkeypatch):
    import errno

    from testbed.bus.messages import encode_truth
    from testbed.config.scenario import load_scenario
    from testbed.record.recording import Recording

    rec = Recording(load_scenario("paper-platoon"), tmp_path, "r", "inprocess")
    _full_disk_after(monkeypatch, 30_000)
    rec.mcap._flush_every_s = 0.0  # noqa: SLF001 - a chunk per message: the disk fills quickly
    with pytest.raises(OSError) as exc:
        for k in range(100_000):
            rec.bus("truth", "cav1", encode_truth(Truth("cav1", k, 10.0 * k, 25.0, 0.0)))
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(tmp_path / "run.mcap")
    rec.close()
    with (tmp_path / "run.mcap").open("rb") as fh:
        reader = mcap_reader.make_reader(fh)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages()) == reader.get_summary().statistics.message_count > 1


def test_a_real_time_delivery_bundle_is_one_link_rx_per_beacon_at_its_due_time():
    """The recorder's records of a ``delivery`` (it read a single ``beacon`` and dropped every bundle)."""
    from testbed.bus.messages import Delivery, encode_delivery

    b1 = Beacon("cav1", 10, 1.0, 100.0, 20.0, 0.0, 5.0)
    b3 = Beacon("cav3", 10, 1.0, 60.0, 19.5, 0.1, 5.0)
    payload = encode_delivery(Delivery("cav2", (b1, b3), (0.1, 0.05), (1.1, 1.125)))
    recs = from_bus("rx", "cav2", payload, 0.1)
    assert [r.topic for r in recs] == ["/rx/cav2/cav1", "/rx/cav2/cav3"]
    assert [r.t_ns for r in recs] == [1_100_000_000, 1_125_000_000]
    assert [r.obj()["latency_s"] for r in recs] == pytest.approx([0.1, 0.125])
    assert [r.obj()["beacon"]["position_m"] for r in recs] == [100.0, 60.0]
