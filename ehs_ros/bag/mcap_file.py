"""One MCAP storage file of a bag, written with the ``mcap`` library's Writer (profile ros2).

Layout as rosbag2's MCAP storage plugin writes it: header profile ``ros2``; one schema per
message type (encoding ``ros2msg``, the full concatenated definition); one channel per topic
(message encoding ``cdr``, metadata ``offered_qos_profiles`` = YAML string of the offered QoS
list and ``topic_type_hash`` = RIHS01 hash); chunked messages with message indexes; a
``rosbag2`` metadata record (``serialized_metadata``) at open and at close; summary with
statistics, chunk and metadata indexes on close.

Crash safety: :meth:`McapFile.flush` closes the open chunk and pushes everything to the OS.
The file is then readable up to that chunk even if the process dies without closing it;
:mod:`ehs_ros.bag.repair` makes such a file complete again. Closing the open chunk uses
``mcap.writer.Writer.flush()`` (public in the installed mcap 1.6); only for an older mcap
without it, :func:`_close_open_chunk` falls back to the Writer's private chunk finalizer.

Speed: the library's ``Writer.add_message`` builds a ``Message`` record object and writes it
field by field. :class:`_MessageAppender` appends the same bytes to the open chunk with one
``struct.pack`` and keeps the same statistics and message index (a few times faster), using
the Writer's private chunk builder, statistics and chunk finalizer; it is used only when those
are there with the expected shape (checked at open, else the library's method is used), and a
test holds its files byte-identical to the library's. :meth:`McapFile.add_messages` appends a
batch with its loops in C (the composed loop's recorder: a few tenths of a us a message), and
the message indexes it makes write their entries with one ``struct.pack`` at chunk end (the
library packs each field).
These are the only places in the project touching mcap internals.
"""

from __future__ import annotations

import os
import struct
from bisect import bisect_right
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import accumulate, chain, compress, repeat
from pathlib import Path
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from .errors import BagConfigError, BagStateError
from .msgdef import MessageDefinition
from .qos import QosProfileRecord, serialize_qos_profiles

PROFILE = "ros2"
MESSAGE_ENCODING = "cdr"
METADATA_RECORD_NAME = "rosbag2"
METADATA_RECORD_KEY = "serialized_metadata"
CHANNEL_QOS_KEY = "offered_qos_profiles"
CHANNEL_TYPE_HASH_KEY = "topic_type_hash"

# Bytes a Message record adds to its payload (opcode 1, length 8, channel 2, sequence 4,
# log_time 8, publish_time 8) plus its 16-byte message-index entry.
MESSAGE_OVERHEAD_BYTES = 31 + 16

COMPRESSIONS = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """What a channel of the file carries: topic, schema and rosbag2 channel metadata."""

    topic: str
    definition: MessageDefinition
    offered_qos_profiles: tuple[QosProfileRecord, ...] = ()
    type_description_hash: str = ""


class McapFile:
    """A single ``.mcap`` being written. Not thread-safe; one writer thread."""

    def __init__(self, path: str | Path, *, library: str, chunk_size: int = 768 * 1024,
                 compression: str = "none") -> None:
        if compression not in COMPRESSIONS:
            raise BagConfigError(
                f"compression={compression!r} is invalid; allowed: {sorted(COMPRESSIONS)}"
            )
        if chunk_size < 1024:
            raise BagConfigError(f"chunk_size={chunk_size} is invalid; allowed: >= 1024 bytes")
        self.path = Path(path)
        # "xb": never overwrite a file of another recording.
        self._stream: BinaryIO = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, chunk_size=chunk_size,
                              compression=COMPRESSIONS[compression])
        self._schemas: dict[str, int] = {}
        self._closed = False
        self._flushed_bytes = 0
        self._pending_bytes = 0
        self.message_count = 0
        self.first_log_time_ns: int | None = None
        self.last_log_time_ns: int | None = None
        self._writer.start(profile=PROFILE, library=library)
        appender = _MessageAppender.for_writer(self._writer)
        self._add = appender.add if appender is not None else self._writer.add_message
        self._add_columns = appender.add_columns if appender is not None else None

    # -- content -------------------------------------------------------------------------------

    def add_channel(self, spec: ChannelSpec) -> int:
        """Register the schema (once per type) and a channel for the topic; returns its id."""
        self._check_open()
        definition = spec.definition
        schema_id = self._schemas.get(definition.type_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=definition.type_name, encoding=definition.encoding,
                data=definition.text.encode("utf-8"),
            )
            self._schemas[definition.type_name] = schema_id
        return self._writer.register_channel(
            topic=spec.topic,
            message_encoding=MESSAGE_ENCODING,
            schema_id=schema_id,
            metadata={
                CHANNEL_QOS_KEY: serialize_qos_profiles(spec.offered_qos_profiles),
                CHANNEL_TYPE_HASH_KEY: spec.type_description_hash,
            },
        )

    def add_message(self, channel_id: int, data: bytes, log_time_ns: int,
                    publish_time_ns: int) -> None:
        """Append one serialized message (goes into the open chunk)."""
        self._add(channel_id, log_time_ns, data, publish_time_ns)
        self._pending_bytes += len(data) + MESSAGE_OVERHEAD_BYTES
        self.message_count += 1
        if self.first_log_time_ns is None or log_time_ns < self.first_log_time_ns:
            self.first_log_time_ns = log_time_ns
        if self.last_log_time_ns is None or log_time_ns > self.last_log_time_ns:
            self.last_log_time_ns = log_time_ns

    def add_messages(self, channel_ids: Sequence[int], datas: Sequence[bytes], log_times: Sequence[int],
                     publish_times: Sequence[int]) -> None:
        """Append messages ``i`` (``channel_ids[i]``, ``datas[i]``, ``log_times[i]``,
        ``publish_times[i]`` [ns]) in order: the same file as :meth:`add_message` for each."""
        n = len(datas)
        if not n:
            return
        if self._add_columns is not None:
            payload = self._add_columns(channel_ids, datas, log_times, publish_times)
        else:
            add = self._writer.add_message
            for channel_id, data, log_time, publish_time in zip(channel_ids, datas, log_times, publish_times):
                add(channel_id, log_time, data, publish_time)
            payload = sum(map(len, datas))
        first, last = min(log_times), max(log_times)
        self._pending_bytes += payload + MESSAGE_OVERHEAD_BYTES * n
        self.message_count += n
        if self.first_log_time_ns is None or first < self.first_log_time_ns:
            self.first_log_time_ns = first
        if self.last_log_time_ns is None or last > self.last_log_time_ns:
            self.last_log_time_ns = last

    def add_metadata(self, serialized_metadata: str) -> None:
        """A ``rosbag2`` metadata record, as rosbag2's ``update_metadata`` writes it."""
        self._check_open()
        self._writer.add_metadata(METADATA_RECORD_NAME, {METADATA_RECORD_KEY: serialized_metadata})

    # -- durability ----------------------------------------------------------------------------

    @property
    def size_bytes(self) -> int:
        """Bytes written so far plus an estimate of the open chunk (for splitting by size)."""
        return self._flushed_bytes + self._pending_bytes

    def flush(self) -> None:
        """Close the open chunk (if it holds messages) and hand all bytes to the OS."""
        self._check_open()
        _close_open_chunk(self._writer, self._stream)
        self._flushed_bytes = self._stream.tell()
        self._pending_bytes = 0

    def close(self, *, fsync: bool = True) -> None:
        """Write the summary, footer and closing magic; the file is then complete."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._stream.flush()
            if fsync:
                os.fsync(self._stream.fileno())
        finally:
            self._stream.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BagStateError(f"{self.path} is closed; no more records can be written to it")


def _close_open_chunk(writer: Writer, stream: BinaryIO) -> None:
    """Write the Writer's open chunk (if it has messages) and flush the stream to the OS.

    ``Writer.flush()`` does exactly this in mcap >= 1.6. Older releases only finalize a chunk
    once it is full, so the fallback calls the private finalizer (name-mangled
    ``_Writer__finalize_chunk``) and then the private record flush, which is what their
    ``finish()`` does before writing the summary.
    """
    public_flush = getattr(writer, "flush", None)
    if callable(public_flush):
        public_flush()
        return
    writer._Writer__finalize_chunk()  # type: ignore[attr-defined]  # mcap < 1.6 only
    writer._Writer__flush()  # type: ignore[attr-defined]
    stream.flush()


_MESSAGE_RECORD = struct.Struct("<BQHIQQ")   # opcode, record length, channel, sequence, log, publish time
_OPCODE_MESSAGE = 0x05
_RECORD_LENGTH = 22          # a Message record's length field: its fields after opcode and length, plus the data
_RECORD_HEAD = 31            # bytes of a Message record before its data


class _MessageAppender:
    """``Writer.add_message`` (sequence 0) without building a record object: the same bytes in
    the open chunk, the same statistics and message index (see the module docstring)."""

    __slots__ = ("_builder", "_statistics", "_finalize", "_chunk_size")

    def __init__(self, builder: object, statistics: object, finalize: object, chunk_size: int) -> None:
        self._builder = builder
        self._statistics = statistics
        self._finalize = finalize
        self._chunk_size = chunk_size

    @classmethod
    def for_writer(cls, writer: Writer) -> _MessageAppender | None:
        """The appender of a started chunked ``writer``, or None (use ``writer.add_message``)."""
        try:
            builder = writer._Writer__chunk_builder            # type: ignore[attr-defined]
            statistics = writer._Writer__statistics            # type: ignore[attr-defined]
            finalize = writer._Writer__finalize_chunk          # type: ignore[attr-defined]
            chunk_size = writer._Writer__chunk_size            # type: ignore[attr-defined]
            if builder is None or not isinstance(chunk_size, int):
                return None
            for name in ("message_indices", "num_messages", "message_start_time", "message_end_time"):
                getattr(builder, name)
            builder.record_writer._buffer.tell()
            for name in ("message_count", "message_start_time", "message_end_time", "channel_message_counts"):
                getattr(statistics, name)
        except AttributeError:
            return None
        return cls(builder, statistics, finalize, chunk_size)

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        statistics = self._statistics
        if statistics.message_count == 0 or log_time < statistics.message_start_time:                              # type: ignore[attr-defined]
            statistics.message_start_time = log_time                   # type: ignore[attr-defined]
        if log_time > statistics.message_end_time:                     # type: ignore[attr-defined]
            statistics.message_end_time = log_time                     # type: ignore[attr-defined]
        statistics.channel_message_counts[channel_id] += 1             # type: ignore[attr-defined]
        statistics.message_count += 1                                  # type: ignore[attr-defined]
        builder = self._builder
        if builder.num_messages == 0 or log_time < builder.message_start_time:                                  # type: ignore[attr-defined]
            builder.message_start_time = log_time                      # type: ignore[attr-defined]
        if log_time > builder.message_end_time:                        # type: ignore[attr-defined]
            builder.message_end_time = log_time                        # type: ignore[attr-defined]
        buffer = builder.record_writer._buffer                         # type: ignore[attr-defined]
        indices = builder.message_indices                              # type: ignore[attr-defined]
        index = indices.get(channel_id)
        if not index:
            index = indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buffer.tell()))
        builder.num_messages += 1                                      # type: ignore[attr-defined]
        buffer.write(_MESSAGE_RECORD.pack(_OPCODE_MESSAGE, 22 + len(data), channel_id, 0, log_time, publish_time))
        buffer.write(data)
        if buffer.tell() > self._chunk_size:
            self._finalize()                                           # type: ignore[operator]

    def add_columns(self, channel_ids: Sequence[int], datas: Sequence[bytes], log_times: Sequence[int],
                    publish_times: Sequence[int]) -> int:
        """:meth:`add` for each message ``i`` (``channel_ids[i]``, ``datas[i]``, ...) in order,
        the loops in C (map, accumulate, join): the chunk is closed where :meth:`add` would
        close it. Returns the payload bytes."""
        payload = 0
        while datas:
            n = len(datas)
            sizes = list(map(len, datas))
            start = self._builder.record_writer._buffer.tell()         # type: ignore[attr-defined]
            # ends[i]: where message i's record starts (ends[n]: where the last one ends)
            ends = list(accumulate(map(_RECORD_HEAD.__add__, sizes), initial=start))
            # the first message whose record ends beyond chunk_size closes the chunk after it
            cut = bisect_right(ends, self._chunk_size, 1) if ends[-1] > self._chunk_size else n
            self._add_run(channel_ids[:cut], datas[:cut], log_times[:cut], publish_times[:cut], sizes[:cut],
                          ends[:cut + 1])
            payload += sum(sizes[:cut])
            channel_ids, datas, log_times, publish_times = (channel_ids[cut:], datas[cut:], log_times[cut:],
                                                            publish_times[cut:])
        return payload

    def _add_run(self, channel_ids: Sequence[int], datas: Sequence[bytes], log_times: Sequence[int],
                 publish_times: Sequence[int], sizes: list[int], ends: list[int]) -> None:
        """Messages that fit the open chunk but maybe the last (then the chunk is closed)."""
        n = len(datas)
        builder = self._builder
        statistics = self._statistics
        first, last = min(log_times), max(log_times)
        if statistics.message_count == 0 or first < statistics.message_start_time:    # type: ignore[attr-defined]
            statistics.message_start_time = first                      # type: ignore[attr-defined]
        if last > statistics.message_end_time:                         # type: ignore[attr-defined]
            statistics.message_end_time = last                         # type: ignore[attr-defined]
        counts = statistics.channel_message_counts                     # type: ignore[attr-defined]
        for channel_id, count in Counter(channel_ids).items():
            counts[channel_id] += count
        statistics.message_count += n                                  # type: ignore[attr-defined]
        if builder.num_messages == 0 or first < builder.message_start_time:           # type: ignore[attr-defined]
            builder.message_start_time = first                         # type: ignore[attr-defined]
        if last > builder.message_end_time:                            # type: ignore[attr-defined]
            builder.message_end_time = last                            # type: ignore[attr-defined]
        indices = builder.message_indices                              # type: ignore[attr-defined]
        entries = list(zip(log_times, ends))                           # (log_time, record offset)
        for channel_id, channel_entries in _entries_by_channel(channel_ids, entries):
            index = indices.get(channel_id)
            if not index:
                index = indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
            index.records.extend(channel_entries)
        builder.num_messages += n                                      # type: ignore[attr-defined]
        records = map(_MESSAGE_RECORD.pack, repeat(_OPCODE_MESSAGE, n), map(_RECORD_LENGTH.__add__, sizes),
                      channel_ids, repeat(0, n), log_times, publish_times)
        builder.record_writer._buffer.write(b"".join(chain.from_iterable(zip(records, datas))))  # type: ignore
        if ends[-1] > self._chunk_size:
            self._finalize()                                           # type: ignore[operator]


#: _entries_by_channel: the longest period of channels looked for in a batch (the composed
#: loop's per-step topics repeat every 6 messages).
_MAX_PERIOD = 16


def _entries_by_channel(channel_ids: Sequence[int], entries: list[tuple[int, int]]) \
        -> list[tuple[int, Sequence[tuple[int, int]]]]:
    """``entries[i]`` grouped by ``channel_ids[i]``: (channel, its entries in order), the
    channels in order of first appearance. A batch whose channels repeat with a short period
    of distinct channels (the composed loop's: one message per per-step topic and step) is
    cut by slices; any other by one pass per channel (both loops in C)."""
    ids = list(channel_ids)
    for period in range(1, _MAX_PERIOD + 1):
        if ids[period:] == ids[:-period]:
            head = ids[:period]
            if len(set(head)) == len(head):
                return [(channel_id, entries[j::period]) for j, channel_id in enumerate(head)]
            break
    return [(channel_id, list(compress(entries, map(channel_id.__eq__, ids))))
            for channel_id in dict.fromkeys(ids)]


class _PackedMessageIndex(MessageIndex):
    """A MessageIndex whose entries are written with one ``struct.pack`` (the library writes
    two 8-byte fields per message): the same bytes."""

    def write(self, stream: RecordBuilder) -> None:
        records = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(records) * 16)
        stream.write(struct.pack(f"<{2 * len(records)}Q", *chain.from_iterable(records)))
        stream.finish_record()
