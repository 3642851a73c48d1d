"""MCAP out and in: one channel per topic, JSON Schema encoding, zstd chunks, a recovery path.

Writing: ``McapWriter(path)`` registers a schema per message type and a channel per topic on first
use; messages go into zstd-compressed chunks of ``CHUNK_BYTES`` and a chunk is also closed every
``FLUSH_EVERY_S`` of wall-clock time (``maybe_flush``), so a writer killed with SIGKILL loses at most
the chunk in progress. ``close`` writes the summary section (statistics, chunk and message indexes).

Reading: ``read_mcap(path)`` gives the records in file order. A complete file is read with the
indexed reader; a file without a footer or summary (a killed writer) goes the recovery path: a
sequential pass over the records that stops cleanly at the first incomplete one. ``McapRead.recovered``
says which path was taken.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from testbed.record.topics import Record, schema_bytes

CHUNK_BYTES = 256 * 1024
FLUSH_EVERY_S = 1.0
PROFILE = ""  # no ROS profile: plain JSON messages


class McapWriter:
    """A run's ``run.mcap``; ``write(record)`` in any topic order, ``close()`` once at the end."""

    def __init__(self, path: Path, *, chunk_bytes: int = CHUNK_BYTES, flush_every_s: float = FLUSH_EVERY_S) -> None:
        self.path = Path(path)
        self._fh = self.path.open("xb")  # never over an existing recording (FileExistsError)
        self._w = Writer(self._fh, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="v2x-testbed")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.counts: dict[str, int] = {}
        self.closed = False

    def _channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._schemas[schema] = self._w.register_schema(schema, "jsonschema", schema_bytes(schema))
            cid = self._channels[topic] = self._w.register_channel(topic, "json", sid)
        return cid

    def write(self, r: Record) -> None:
        self._w.add_message(self._channel(r.topic, r.schema), log_time=r.t_ns, data=r.data,
                            publish_time=r.t_ns, sequence=r.sequence)
        self.counts[r.topic] = self.counts.get(r.topic, 0) + 1

    def flush(self) -> None:
        """Close the chunk in progress now."""
        self._w.flush()
        self._last_flush = time.monotonic()

    def maybe_flush(self) -> None:
        """Close the chunk in progress if it is older than ``flush_every_s`` (crash safety)."""
        now = time.monotonic()
        if now - self._last_flush >= self._flush_every_s:
            self._w.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._w.finish()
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
