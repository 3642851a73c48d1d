"""The recorder's faster MCAP ``add_message`` (testbed/record/mcap_io.py ``_Writer``) writes the very
bytes the mcap library's own ``Writer`` does: records, chunks, indexes and summary."""

from __future__ import annotations

import io
import random

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from testbed.record.mcap_io import _Writer


def _file(cls, *, chunk_size: int, seed: int = 1, n: int = 5000, n_channels: int = 7) -> bytes:
    out = io.BytesIO()
    w = cls(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    w.start(profile="", library="v2x-testbed")
    schema = w.register_schema("v2x.Truth", "jsonschema", b"{}")
    channels = [w.register_channel(f"/truth/cav{i}", "json", schema) for i in range(n_channels)]
    rnd = random.Random(seed)
    for _ in range(n):
        t = rnd.randrange(0, 10**12)
        w.add_message(rnd.choice(channels), log_time=t, data=rnd.randbytes(rnd.randrange(0, 400)),
                      publish_time=t, sequence=rnd.randrange(2**32))
    w.finish()
    return out.getvalue()


def test_the_fast_writer_writes_the_librarys_bytes():
    for chunk_size in (1024, 256 * 1024):
        ours = _file(_Writer, chunk_size=chunk_size)
        assert ours == _file(Writer, chunk_size=chunk_size)
        summary = make_reader(io.BytesIO(ours)).get_summary()
        assert summary.statistics.message_count == 5000


def test_with_hundreds_of_channels_the_message_indexes_are_the_librarys():
    """A channel per link (N (N - 1) of them): most chunks index many channels of a few messages."""
    for chunk_size in (4096, 256 * 1024):
        ours = _file(_Writer, chunk_size=chunk_size, n=8000, n_channels=400, seed=3)
        assert ours == _file(Writer, chunk_size=chunk_size, n=8000, n_channels=400, seed=3)
        reader = make_reader(io.BytesIO(ours))
        assert sum(1 for _ in reader.iter_messages()) == 8000
        assert len(reader.get_summary().chunk_indexes) > 1


def test_without_chunks_it_is_the_librarys_own():
    out_a, out_b = io.BytesIO(), io.BytesIO()
    for cls, out in ((Writer, out_a), (_Writer, out_b)):
        w = cls(out, use_chunking=False)
        w.start(profile="", library="x")
        c = w.register_channel("/t", "json", w.register_schema("s", "jsonschema", b"{}"))
        for i in range(50):
            w.add_message(c, log_time=i, data=b"{}", publish_time=i, sequence=i)
        w.finish()
    assert out_a.getvalue() == out_b.getvalue()
