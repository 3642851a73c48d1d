"""MCAP out and in: one channel per topic, JSON Schema encoding, zstd chunks, a recovery path.

Writing: ``McapWriter(path)`` registers a schema per message type and a channel per topic on first
use (``v2x.*``: JSON Schema and JSON messages; ``foxglove.*``: Foxglove's well-known schema and its
encoding, protobuf, from testbed/record/foxglove.py); messages go into zstd-compressed chunks of ``CHUNK_BYTES`` and a chunk is also closed every
``FLUSH_EVERY_S`` of wall-clock time (``maybe_flush``), so a writer killed with SIGKILL loses at most
the chunk in progress. ``close`` writes the summary section (statistics, chunk and message indexes).

A full disk: beside the file the writer keeps a space reserve (``run.mcap.reserve``, ``RESERVE_BYTES``,
preallocated at the start). The mcap ``Writer`` writes into a ``_ReservedFile``, which writes every
record whole; the first write that meets a full disk (ENOSPC, EDQUOT) deletes the reserve and goes on
into the space that frees, so the write completes and the ``Writer``'s state (chunk indexes,
statistics) stays exactly what is on disk. From then on the writer takes no more messages
(``disk_full``, ``lost`` counts them) and ``close`` finishes the file from the reserve with the
library's own ``finish``: a file the standard reader opens, with its summary, needing no free space
afterwards. A reserve that cannot be made at the start (the disk is nearly full already) is a
warning (``reserve_error``): the writer goes on without one, and a full disk then leaves a file
without summary for ``testbed recover``.

Reading: ``read_mcap(path)`` gives the records in file order. A complete file is read with the
indexed reader; a file without a footer or summary (a killed writer) goes the recovery path: a
sequential pass over the records that stops cleanly at the first incomplete one. ``McapRead.recovered``
says which path was taken.
"""

from __future__ import annotations

import errno
import os
import struct
import sys
import time
from array import array
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path

from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from testbed.record.topics import Record, schema_bytes

CHUNK_BYTES = 256 * 1024
FLUSH_EVERY_S = 1.0
PROFILE = ""  # no ROS profile: plain JSON messages
RESERVE_BYTES = 4 * 2**20  # the last chunk (<= CHUNK_BYTES) and a summary of ~10k chunks fit in it
RESERVE_SUFFIX = ".reserve"
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
_os_write = os.write  # (a test makes the disk full by replacing it)


def reserve_path(path: Path) -> Path:
    """The space reserve kept beside the recording ``path`` while it is written."""
    return Path(path).with_name(Path(path).name + RESERVE_SUFFIX)


class _ReservedFile:
    """The stream under the mcap ``Writer``: ``write`` puts the whole of its data on disk or raises
    (a short write goes on, never silently cut), and on the first full disk deletes the reserve and
    goes on. Not a ``RawIOBase``, so the ``Writer`` does not buffer it: a record the ``Writer`` has
    written is on disk."""

    def __init__(self, path: Path, reserve_bytes: int) -> None:
        self.path = Path(path)
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)  # never over a recording
        self.pos = 0
        self.reserve: Path | None = None
        self.reserve_error: str | None = None
        self.used_reserve_at: int | None = None  # the file offset where the disk was full
        if reserve_bytes > 0:
            self._make_reserve(reserve_path(self.path), reserve_bytes)

    def _make_reserve(self, where: Path, nbytes: int) -> None:
        try:
            fd = os.open(where, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            self.reserve_error = f"{where}: {exc.strerror}"
            return
        try:
            try:
                os.posix_fallocate(fd, 0, nbytes)
            except OSError as exc:
                if exc.errno in DISK_FULL:
                    raise
                block = bytes(1 << 16)  # no fallocate on this file system: real blocks, written
                for off in range(0, nbytes, len(block)):
                    os.pwrite(fd, block[:nbytes - off], off)
            self.reserve = where
        except OSError as exc:
            self.reserve_error = f"{where}: {exc.strerror}"
            where.unlink(missing_ok=True)
        finally:
            os.close(fd)

    def _release(self) -> bool:
        """Delete the reserve (once); False if there is none left."""
        if self.reserve is None:
            return False
        self.reserve.unlink(missing_ok=True)
        self.reserve = None
        self.used_reserve_at = self.pos
        return True

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        while view:
            try:
                n = _os_write(self.fd, view)
            except OSError as exc:
                if exc.errno in DISK_FULL and self._release():
                    continue
                raise OSError(exc.errno, exc.strerror, str(self.path)) from None
            view = view[n:]
            self.pos += n
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        os.close(self.fd)
        if self.reserve is not None:
            self._release()


_MESSAGE = struct.Struct("<BQHIQQ")  # a Message record's head: opcode, length, channel, sequence, log, publish time
_U64 = array("Q")
_INDEX_HEAD = struct.Struct("<BQHI")  # a MessageIndex record's head: opcode, length, channel, entries' length


class _MessageIndex(MessageIndex):
    """A chunk's index of one channel's messages, written whole (the library's ``write`` makes a
    call per integer, two per message: with a channel per link, ~460 channels at N = 20, that was
    ~15 % of the recorder's CPU). The same bytes: the record head (opcode, length), the channel id,
    the entries' byte length, then (log time, offset) per message as little-endian uint64."""

    def write(self, stream) -> None:
        if _U64.itemsize != 8:  # (no such platform is known; then the library's own)
            return super().write(stream)
        entries = array("Q", chain.from_iterable(self.records))
        if sys.byteorder != "little":
            entries.byteswap()
        n = len(entries) * 8
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + n, self.channel_id, n))
        stream.write(entries.tobytes())


class _Writer(Writer):
    """The mcap ``Writer`` with a faster ``add_message`` into a chunk (~40 % less CPU per message, a
    recorder writes ~45 a tick: docs/performance.md "lockstep"): the same bookkeeping (statistics,
    the chunk's times and message index) and the same bytes as ``Message.write`` (a record is its
    opcode, its length, then the fields), checked by tests/unit/test_mcap_fast_writer.py; any other
    case (no chunking, another version of the library's internals) is the library's own."""

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0):
        chunk = getattr(self, "_Writer__chunk_builder", None)
        stats = getattr(self, "_Writer__statistics", None)
        buf = getattr(getattr(chunk, "record_writer", None), "_buffer", None)
        finalize = getattr(self, "_Writer__maybe_finalize_chunk", None)
        size = getattr(self, "_Writer__chunk_size", None)
        if buf is None or stats is None or finalize is None or size is None:
            return super().add_message(channel_id, log_time, data, publish_time, sequence)
        if stats.message_count == 0:
            stats.message_start_time = log_time
        else:
            stats.message_start_time = min(log_time, stats.message_start_time)
        stats.message_end_time = max(log_time, stats.message_end_time)
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0:
            chunk.message_start_time = log_time
        else:
            chunk.message_start_time = min(chunk.message_start_time, log_time)
        chunk.message_end_time = max(chunk.message_end_time, log_time)
        index = chunk.message_indices.get(channel_id)
        if not index:
            index = chunk.message_indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        buf.write(_MESSAGE.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > size:  # (the library's test, without its calls for every message)
            finalize()


class McapWriter:
    """A run's ``run.mcap``; ``write(record)`` in any topic order, ``close()`` once at the end."""

    def __init__(self, path: Path, *, chunk_bytes: int = CHUNK_BYTES, flush_every_s: float = FLUSH_EVERY_S,
                 reserve_bytes: int = RESERVE_BYTES) -> None:
        self.path = Path(path)
        self._fh = _ReservedFile(self.path, reserve_bytes)  # never over an existing recording (FileExistsError)
        self.reserve_error = self._fh.reserve_error
        self._w = _Writer(self._fh, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="v2x-testbed")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.counts: dict[str, int] = {}
        self.lost = 0  # messages not written: they came after the disk was full
        self.closed = False

    @property
    def disk_full(self) -> bool:
        """The disk was full: the reserve is being used; no more messages go in, ``close`` finishes."""
        return self._fh.used_reserve_at is not None

    def _channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            got = self._schemas.get(schema)
            if got is None:
                if schema.startswith("foxglove."):  # a Foxglove well-known schema (testbed/record/foxglove.py)
                    from testbed.record.foxglove import schema as well_known

                    encoding, data, message_encoding = well_known(schema)
                else:
                    encoding, data, message_encoding = "jsonschema", schema_bytes(schema), "json"
                got = self._schemas[schema] = (self._w.register_schema(schema, encoding, data), message_encoding)
            cid = self._channels[topic] = self._w.register_channel(topic, got[1], got[0])
        return cid

    def write(self, r: Record) -> None:
        if self.disk_full or self.closed:
            self.lost += 1
            return
        self._w.add_message(self._channel(r.topic, r.schema), log_time=r.t_ns, data=r.data,
                            publish_time=r.t_ns, sequence=r.sequence)
        self.counts[r.topic] = self.counts.get(r.topic, 0) + 1

    def flush(self) -> None:
        """Close the chunk in progress now."""
        if self.disk_full or self.closed:
            return
        self._w.flush()
        self._last_flush = time.monotonic()

    def maybe_flush(self) -> None:
        """Close the chunk in progress if it is older than ``flush_every_s`` (crash safety)."""
        now = time.monotonic()
        if now - self._last_flush >= self._flush_every_s and not (self.disk_full or self.closed):
            self._w.flush()
            self._last_flush = now

    def close(self) -> None:
        """The summary section and footer (from the reserve after a full disk); the reserve is deleted."""
        if not self.closed:
            self.closed = True
            try:
                self._w.finish()
            finally:
                self._fh.close()


@dataclass
class McapRead:
    records: list[Record] = field(default_factory=list)
    recovered: bool = False  # True: no summary/footer (a killed writer); read up to the first bad record
    stopped_at: str = ""  # recovery: why the sequential pass stopped

    def by_topic(self, prefix: str) -> list[Record]:
        return [r for r in self.records if r.topic.startswith(prefix)]


def _record(schema: Schema | None, channel: Channel, message: Message) -> Record:
    return Record(channel.topic, schema.name if schema else "", message.log_time, bytes(message.data),
                  message.sequence)


def read_mcap(path: Path) -> McapRead:
    """Every message of ``path`` in file order, through the recovery path if the file is truncated."""
    with Path(path).open("rb") as fh:
        try:
            reader = make_reader(fh)
            if reader.get_summary() is None:
                raise ValueError("no summary section")
            out = McapRead([_record(s, c, m) for s, c, m in reader.iter_messages(log_time_order=False)])
            return out
        except Exception:  # noqa: BLE001 - any failure of the indexed reader: try the sequential pass
            pass
    return recover(path)


def recover(path: Path) -> McapRead:
    """The recovery path: read records sequentially until the first truncated or corrupt one."""
    out = McapRead(recovered=True)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with Path(path).open("rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    ch = channels[rec.channel_id]
                    out.records.append(_record(schemas.get(ch.schema_id), ch, rec))
            out.recovered = False  # reached the footer: the file was complete after all
        except Exception as exc:  # noqa: BLE001 - the end of a truncated file shows up as any error
            out.stopped_at = f"{type(exc).__name__}: {exc}"[:200]
    return out
