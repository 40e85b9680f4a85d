"""Bag health: read every record of every ``.mcap`` file of a bag directory and say exactly what is damaged.

:func:`verify_bag` walks each storage file record by record (MCAP framing: a 1-byte opcode and
a little-endian u64 length before every record). Every chunk is decompressed and its
``uncompressed_crc`` checked; the data-section and summary CRCs are checked when the writer
stored them; the summary's statistics are compared with the messages really read. A record
that cannot be read (bad CRC, impossible length, garbage) is skipped: by its own length when
the length is plausible, else by resynchronizing on the next offset where a valid record starts
(a chunk whose CRC matches, or a record followed by another valid record header). So every
readable chunk around a damaged one is found, and the damage is reported as byte ranges with
the messages lost (from the message-index records that follow a chunk, or from the summary's
statistics) and their log-time span (from the chunk header) where the file still says so.

A file is **intact** only if it has the MCAP magic at both ends, a footer, a summary with
statistics that agree with what was read, and no unreadable byte. A chunk stored without a CRC
(``uncompressed_crc`` 0, as some writers do) can only be checked for its structure; such
chunks are counted in ``FileHealth.chunks_without_crc`` and named in the description. A bag is intact only if
every file is and metadata.yaml lists exactly these files with their message counts.

:func:`scan_file` returns what :mod:`ehs_ros.bag.repair` needs to rewrite a damaged file: the
offsets of the good records holding messages, every schema, channel and metadata record found.
Nothing here imports rclpy.
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import get_chunk_data_stream

from .errors import BagFormatError
from .metadata import METADATA_FILE_NAME, BagMetadata, read_metadata

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEADER_BYTES = 9  # opcode (u8) + length (u64)
_OPCODES = {int(op) for op in Opcode}
_OPCODE_NAMES = {int(op): op.name.lower().replace("_", " ") for op in Opcode}
_CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_COMPRESSIONS = {"", "none", "lz4", "zstd"}
_INDEX_RE = re.compile(r"_(\d+)\.mcap$")


def storage_files(bag_dir: Path) -> list[Path]:
    """Every ``*.mcap`` file of ``bag_dir``, in split order (``..._<N>.mcap`` by N, then by name).

    Any file name is accepted: a renamed bag directory keeps files named after its old name.
    """
    def key(path: Path) -> tuple[int, int, str]:
        match = _INDEX_RE.search(path.name)
        return (0, int(match.group(1)), path.name) if match else (1, 0, path.name)
    return sorted((p for p in bag_dir.glob("*.mcap") if p.is_file()), key=key)


# ---------------------------------------------------------------------------------------------
# reports


@dataclass(frozen=True, slots=True)
class Damage:
    """One unreadable stretch ``[start, end)`` of a file and what it held, as far as the file says."""

    start: int
    end: int
    what: str                                   # e.g. "chunk: CRC mismatch (...)"
    messages_lost: int | None = None            # None: the file does not say
    log_time_span_ns: tuple[int, int] | None = None  # messages' log times, from the chunk header
    lost_by_channel: tuple[tuple[int, int], ...] = ()  # (channel id, messages), when known
    exact: bool = True      # False: some of the chunk's message indexes were lost too (a lower bound)

    def describe(self) -> str:
        lost = "messages lost: unknown" if self.messages_lost is None else \
            f"{'' if self.exact else 'at least '}{self.messages_lost} messages lost"
        span = ""
        if self.log_time_span_ns is not None:
            first, last = self.log_time_span_ns
            span = f", log times {first}..{last} ns"
        return f"bytes {self.start}..{self.end} ({self.end - self.start} B): {self.what}; {lost}{span}"


@dataclass(frozen=True, slots=True)
class FileHealth:
    """What :func:`scan_file` found in one storage file."""

    path: Path
    size_bytes: int
    status: str                                 # intact | incomplete | damaged | unreadable
    messages: int                               # messages that can be read (their channel known)
    chunks: int                                 # chunks read whole
    damage: tuple[Damage, ...] = ()
    problems: tuple[str, ...] = ()              # every reason the file is not intact
    messages_lost: int | None = 0               # None: some loss the file cannot count
    messages_by_topic: tuple[tuple[str, int], ...] = ()
    chunks_without_crc: int = 0                 # good chunks whose content no CRC vouches for
    #: False: ``messages_lost`` is a lower bound (the summary's statistics are gone and some
    #: message indexes of a lost chunk went with it)
    lost_exact: bool = True
    lost_by_topic: tuple[tuple[str, int], ...] = ()  # messages_lost by topic (same exactness)

    @property
    def intact(self) -> bool:
        return self.status == "intact"

    @property
    def bad_chunks(self) -> int:
        return sum(1 for d in self.damage if d.what.startswith("chunk"))

    def describe(self) -> str:
        unchecked = (f" ({self.chunks_without_crc} of them without CRC: the writer stored none, "
                     "only their structure was checked)") if self.chunks_without_crc else ""
        if self.intact:
            return (f"{self.path.name}: intact, {self.messages} messages in {self.chunks} "
                    f"chunks{unchecked}")
        lost = "unknown" if self.messages_lost is None else \
            f"{'' if self.lost_exact else 'at least '}{self.messages_lost}"
        lines = [f"{self.path.name}: {self.status.upper()} ({self.size_bytes} bytes): "
                 f"{self.messages} messages readable in {self.chunks} good chunks, "
                 f"{self.bad_chunks} bad chunks, messages lost: {lost}"]
        lines += [f"  - {problem}" for problem in self.problems]
        lines += [f"  - {damage.describe()}" for damage in self.damage]
        return "\n".join(lines)


@dataclass(frozen=True, slots=True)
class BagHealth:
    """The outcome of :func:`verify_bag`."""

    bag_dir: Path
    files: tuple[FileHealth, ...]
    metadata_problems: tuple[str, ...] = ()

    @property
    def intact(self) -> bool:
        return bool(self.files) and not self.metadata_problems and all(f.intact for f in self.files)

    @property
    def messages(self) -> int:
        return sum(f.messages for f in self.files)

    def summary(self) -> str:
        """One line: intact, or what is wrong (for error messages)."""
        if self.intact:
            return f"{self.bag_dir}: intact, {self.messages} messages in {len(self.files)} files"
        if not self.files:
            return f"{self.bag_dir}: no .mcap storage file"
        parts = [f"{f.path.name} {f.status}" + (
            f" ({f.bad_chunks} bad chunks, {'unknown' if f.messages_lost is None else f.messages_lost}"
            " messages lost)" if f.damage else f" ({f.problems[0]})" if f.problems else "")
            for f in self.files if not f.intact]
        parts += [f"metadata.yaml: {p}" for p in self.metadata_problems[:1]]
        return f"{self.bag_dir}: DAMAGED: " + "; ".join(parts)

    def describe(self) -> str:
        """Several lines: every file's state and every damaged byte range."""
        lines = [f.describe() for f in self.files]
        lines += [f"metadata.yaml: {p}" for p in self.metadata_problems]
        head = "intact" if self.intact else "DAMAGED"
        return "\n".join([f"{self.bag_dir}: {head}", *lines])


# ---------------------------------------------------------------------------------------------
# scanning one file


@dataclass(slots=True)
class FileScan:
    """Everything :func:`scan_file` learned; :attr:`health` is the public summary."""

    health: FileHealth
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[int] = field(default_factory=list)  # offsets of Attachment records
    message_records: list[int] = field(default_factory=list)  # offsets of good Chunk/Message records
    compression: str = ""


class _BadRecord(Exception):
    """A record that cannot be read; the message says why."""


def _parse_chunk(content: bytes | memoryview, *, full: bool = False) -> tuple[Chunk, list]:
    """A chunk record's content → (Chunk, its records); _BadRecord if anything is off.

    The uncompressed data is CRC-checked (when the writer stored a CRC) and its record framing
    walked. Schemas and channels are parsed; messages only with ``full`` (repair needs them,
    verification only counts them: ``(channel_id, None)`` pairs are returned instead).
    """
    if len(content) < _CHUNK_FIXED.size:
        raise _BadRecord(f"chunk header needs {_CHUNK_FIXED.size} bytes, record has {len(content)}")
    start, end, uncompressed_size, crc, compression_length = _CHUNK_FIXED.unpack_from(content, 0)
    offset = _CHUNK_FIXED.size
    if offset + compression_length + 8 > len(content):
        raise _BadRecord(f"compression name length {compression_length} overruns the record")
    try:
        compression = bytes(content[offset:offset + compression_length]).decode("utf-8")
    except UnicodeDecodeError:
        raise _BadRecord("compression name is not UTF-8") from None
    if compression not in _COMPRESSIONS:
        raise _BadRecord(f"unknown compression {compression!r}")
    offset += compression_length
    (data_length,) = struct.unpack_from("<Q", content, offset)
    offset += 8
    if offset + data_length != len(content):
        raise _BadRecord(f"chunk data length {data_length} does not fill the record "
                         f"({len(content) - offset} bytes)")
    chunk = Chunk(compression=compression, data=bytes(content[offset:]), message_start_time=start,
                  message_end_time=end, uncompressed_crc=crc, uncompressed_size=uncompressed_size)
    try:
        stream, size = get_chunk_data_stream(chunk)
        data = stream.read(size) if size else b""
    except Exception as exc:  # noqa: BLE001 - decoding untrusted bytes: any failure = bad chunk
        raise _BadRecord(f"undecodable {compression or 'uncompressed'} data: "
                         f"{str(exc) or type(exc).__name__}") from None
    if crc and zlib.crc32(data) != crc:
        raise _BadRecord(f"CRC mismatch (stored {crc:#010x}, computed {zlib.crc32(data):#010x})")
    if len(data) != uncompressed_size:
        raise _BadRecord(f"uncompressed size {len(data)} != {uncompressed_size} in its header")
    records: list = []
    pos, n = 0, len(data)
    view = memoryview(data)
    while pos < n:
        if pos + RECORD_HEADER_BYTES > n:
            raise _BadRecord(f"a record inside the chunk is cut at byte {pos} of {n}")
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        body = pos + RECORD_HEADER_BYTES
        if body + length > n:
            raise _BadRecord(f"a record inside the chunk overruns it (byte {pos} of {n})")
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise _BadRecord(f"a message record of {length} bytes inside the chunk")
            if full:
                records.append(_parse(opcode, view[body:body + length]))
            else:
                records.append((struct.unpack_from("<H", data, body)[0], None))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            records.append(_parse(opcode, view[body:body + length]))
        pos = body + length
    return chunk, records


def _parse(opcode: int, content: bytes | memoryview, *, full: bool = False) -> Any:
    """The record of ``opcode`` from its content bytes (a record of mcap.records, or for a
    chunk (Chunk, its records)); _BadRecord if it does not parse."""
    if opcode == Opcode.CHUNK:
        return _parse_chunk(content, full=full)
    stream = ReadDataStream(BytesIO(bytes(content)))
    readers: dict[int, Callable[[Any], Any]] = {
        Opcode.HEADER: Header.read, Opcode.FOOTER: Footer.read, Opcode.SCHEMA: Schema.read,
        Opcode.CHANNEL: Channel.read, Opcode.MESSAGE_INDEX: MessageIndex.read,
        Opcode.CHUNK_INDEX: ChunkIndex.read, Opcode.ATTACHMENT: Attachment.read,
        Opcode.METADATA: Metadata.read, Opcode.DATA_END: DataEnd.read,
        Opcode.STATISTICS: Statistics.read,
    }
    try:
        if opcode == Opcode.MESSAGE:
            return Message.read(stream, len(content))
        reader = readers.get(opcode)
        if reader is None:  # attachment/metadata index, summary offset: not needed
            return None
        record = reader(stream)
    except Exception as exc:  # noqa: BLE001 - decoding untrusted bytes
        raise _BadRecord(f"unreadable {_OPCODE_NAMES[opcode]} record: "
                         f"{str(exc) or type(exc).__name__}") from None
    if stream.count > len(content):
        raise _BadRecord(f"{_OPCODE_NAMES[opcode]} record overruns its length")
    return record


def _header_at(data, pos: int) -> tuple[int, int] | None:
    """(opcode, length) of a plausible record header at ``pos``, else None."""
    if pos + RECORD_HEADER_BYTES > len(data):
        return None
    opcode = data[pos]
    if opcode not in _OPCODES:
        return None
    (length,) = struct.unpack_from("<Q", data, pos + 1)
    if pos + RECORD_HEADER_BYTES + length > len(data):
        return None
    return opcode, length


def _resync(data, start: int, messages: bool = False) -> int:
    """The first offset >= ``start`` where a valid record starts (``len(data)`` if none).

    A chunk whose CRC matches counts at once. Any other record (or a chunk without a CRC) only
    if it parses and is followed by two more plausible record headers, or by the closing magic
    or the end of the file: random bytes almost never pass that. Message records count only
    with ``messages`` (a file without chunks): in a chunked file they are the inside of a lost
    chunk, whose bytes no CRC vouches for.
    """
    n = len(data)
    view = memoryview(data)
    for pos in range(start, n - RECORD_HEADER_BYTES + 1):
        if data[pos] not in _OPCODES or (data[pos] == Opcode.MESSAGE and not messages):
            continue
        found = _header_at(data, pos)
        if found is None:
            continue
        opcode, length = found
        end = pos + RECORD_HEADER_BYTES + length
        try:
            record = _parse(opcode, view[pos + RECORD_HEADER_BYTES:end])
        except _BadRecord:
            continue
        if opcode == Opcode.CHUNK and record[0].uncompressed_crc != 0:
            return pos
        if _chain_follows(data, end, 2):
            return pos
    return n


def _chain_follows(data, pos: int, records: int) -> bool:
    """True if ``records`` plausible record headers (or the magic / end of file) follow ``pos``."""
    for _ in range(records):
        if pos == len(data) or bytes(data[pos:pos + 8]) == MAGIC:
            return True
        found = _header_at(data, pos)
        if found is None:
            return False
        pos += RECORD_HEADER_BYTES + found[1]
    return True


def _time_span(content) -> tuple[int, int] | None:
    if len(content) >= 16:
        start, end = struct.unpack_from("<QQ", content, 0)
        if start <= end:
            return start, end
    return None


NOT_CLOSED = "no summary or footer: the file was not closed (recorder stopped or killed)"


def scan_file(path: str | Path) -> FileScan:
    """Read ``path`` record by record (see module doc); never raises on bad content.

    The file is read into memory whole (bags of this project are tens of MB at most).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        return FileScan(FileHealth(path, 0, "unreadable", 0, 0,
                                   problems=(f"cannot read: {exc.strerror or exc}",),
                                   messages_lost=None))
    return _scan(path, data)


class _Damages:
    """The damage list being built, and the lost chunk the next message indexes describe."""

    def __init__(self) -> None:
        self.items: list[dict] = []
        self.indexed: dict | None = None

    def add(self, start: int, end: int, what: str, *, chunk: bool = False,
            span: tuple[int, int] | None = None, exact: bool = True) -> None:
        """``exact``: a lost chunk's own length led to the next record, so the message indexes
        that follow it are all there to count its messages (else some went with the damage)."""
        entry = {"start": start, "end": end, "what": what, "chunk": chunk, "span": span,
                 "lost": None, "by_channel": {}, "exact": exact}
        if self.indexed is not None:  # damage among a lost chunk's indexes: some went with it
            self.indexed["exact"] = False
        self.items.append(entry)
        self.indexed = entry if chunk else None

    def count_index(self, index: MessageIndex) -> None:
        if self.indexed is not None:
            self.indexed["lost"] = (self.indexed["lost"] or 0) + len(index.records)
            by = self.indexed["by_channel"]
            by[index.channel_id] = by.get(index.channel_id, 0) + len(index.records)

    @property
    def exact(self) -> bool:
        return all(d["exact"] for d in self.items if d["chunk"])

    def frozen(self) -> tuple[Damage, ...]:
        return tuple(Damage(d["start"], d["end"], d["what"], d["lost"], d["span"],
                            tuple(sorted(d["by_channel"].items())), d["exact"]) for d in self.items)


def _scan(path: Path, data: bytes) -> FileScan:  # noqa: C901 - one pass over the record kinds
    n = len(data)
    view = memoryview(data)
    scan = FileScan(FileHealth(path, n, "intact", 0, 0))
    problems: list[str] = []
    damages = _Damages()
    counts: dict[int, int] = {}
    chunks = without_crc = 0
    statistics: Statistics | None = None
    footer_at: int | None = None
    data_end_at: int | None = None

    pos = 0
    if n == 0:
        problems.append("empty file (0 bytes)")
    elif data[:8] == MAGIC:
        pos = 8
    else:
        problems.append(f"file is {n} bytes, shorter than the MCAP magic" if n < 8
                        else "no MCAP magic at the start")
    while pos < n and footer_at is None:
        found = _header_at(data, pos)
        if found is None:
            nxt = _resync(data, pos + 1, messages=chunks == 0 and data[pos] != Opcode.CHUNK)
            is_chunk = data[pos] == Opcode.CHUNK
            if nxt == n and data[pos] in _OPCODES:
                what = f"truncated {_OPCODE_NAMES[data[pos]]} record (the file ends inside it)"
            else:
                what = "unreadable bytes (no valid record)"
            damages.add(pos, nxt, what, chunk=is_chunk and nxt == n,
                        span=_time_span(view[pos + RECORD_HEADER_BYTES:]) if is_chunk else None)
            pos = nxt
            continue
        opcode, length = found
        end = pos + RECORD_HEADER_BYTES + length
        content = view[pos + RECORD_HEADER_BYTES:end]
        try:
            if opcode == Opcode.MESSAGE and length < 22:
                raise _BadRecord(f"message record of {length} bytes, at least 22 needed")
            record = _parse(opcode, content)
        except _BadRecord as exc:
            is_chunk = opcode == Opcode.CHUNK
            # A chunk whose length leads to another record lost only its own bytes.
            nxt = end if is_chunk and _chain_follows(data, end, 1) else _resync(
                data, pos + 1, messages=chunks == 0 and not is_chunk)
            damages.add(pos, nxt, f"{'chunk' if is_chunk else _OPCODE_NAMES[opcode] + ' record'}: "
                        f"{exc}", chunk=is_chunk, span=_time_span(content) if is_chunk else None,
                        exact=nxt == end)
            pos = nxt
            continue
        if opcode == Opcode.MESSAGE_INDEX:
            damages.count_index(record)
        else:
            damages.indexed = None
        if opcode == Opcode.CHUNK:
            chunk, inner = record
            chunks += 1
            without_crc += chunk.uncompressed_crc == 0
            scan.compression = chunk.compression
            scan.message_records.append(pos)
            for item in inner:
                if isinstance(item, tuple):  # (channel id, None): a message, counted
                    counts[item[0]] = counts.get(item[0], 0) + 1
                elif isinstance(item, Channel):
                    scan.channels.setdefault(item.id, item)
                elif isinstance(item, Schema):
                    scan.schemas.setdefault(item.id, item)
        elif opcode == Opcode.MESSAGE:
            counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
            scan.message_records.append(pos)
        elif opcode == Opcode.HEADER:
            scan.header = scan.header or record
        elif opcode == Opcode.SCHEMA:
            scan.schemas.setdefault(record.id, record)
        elif opcode == Opcode.CHANNEL:
            scan.channels.setdefault(record.id, record)
        elif opcode == Opcode.METADATA and data_end_at is None:
            scan.metadata.append(record)  # (the summary only indexes these)
        elif opcode == Opcode.ATTACHMENT and data_end_at is None:
            scan.attachments.append(pos)
        elif opcode == Opcode.DATA_END:
            data_end_at = pos
            if record.data_section_crc and zlib.crc32(view[:pos]) != record.data_section_crc:
                problems.append("data section CRC mismatch")
        elif opcode == Opcode.STATISTICS:
            statistics = record
        elif opcode == Opcode.FOOTER:
            footer_at = pos
            if record.summary_start and record.summary_crc and record.summary_start < pos:
                crc = zlib.crc32(view[record.summary_start:pos + RECORD_HEADER_BYTES + 16])
                if crc != record.summary_crc:
                    problems.append("summary CRC mismatch")
            if data[end:end + 8] != MAGIC:
                problems.append("no closing MCAP magic after the footer")
            elif end + 8 != n:
                problems.append(f"{n - end - 8} stray bytes after the closing magic")
        pos = end

    # Messages whose Channel record was lost cannot be written back: they count as lost.
    orphans = {cid: c for cid, c in counts.items() if cid not in scan.channels}
    for cid, count in orphans.items():
        problems.append(f"{count} messages of channel id {cid} are lost: its Channel record "
                        "was in a damaged part of the file")
        del counts[cid]
    readable = sum(counts.values())
    damage = damages.frozen()
    if footer_at is None and scan.header is not None and not damage:
        problems.append(NOT_CLOSED)
    if scan.header is None and n >= 8 and data[:8] == MAGIC:
        problems.append("only the MCAP magic (8 bytes), no record" if n == 8
                        else "no MCAP header record")
    known_lost = sum(orphans.values()) + sum(d.messages_lost or 0 for d in damage)
    # The summary's statistics count every message the writer wrote, per channel: when the
    # summary is intact they give the loss exactly, whatever took the lost chunk's indexes.
    trusted = statistics is not None and "summary CRC mismatch" not in problems and \
        statistics.message_count >= readable and \
        sum(statistics.channel_message_counts.values()) == statistics.message_count and \
        all(statistics.channel_message_counts.get(cid, 0) >= c for cid, c in counts.items())
    if footer_at is not None:
        if statistics is None:
            problems.append("the summary has no statistics record")
        else:
            if not damage and not any(d.messages_lost is None for d in damage) and \
                    statistics.message_count != readable + known_lost:
                problems.append(f"the summary counts {statistics.message_count} messages; "
                                f"{readable} are readable, {known_lost} known lost")
            if statistics.chunk_count != chunks + sum(1 for d in damage if d.what.startswith("chunk")):
                problems.append(f"the summary counts {statistics.chunk_count} chunks; "
                                f"{chunks} are readable")
    lost: int | None = known_lost
    exact = damages.exact
    lost_by_channel: dict[int, int] = dict(orphans)
    for d in damage:
        for cid, count in d.lost_by_channel:
            lost_by_channel[cid] = lost_by_channel.get(cid, 0) + count
    if trusted and statistics is not None:
        lost, exact = statistics.message_count - readable, True  # the summary knows the total
        lost_by_channel = {cid: c - counts.get(cid, 0)
                           for cid, c in statistics.channel_message_counts.items()
                           if c > counts.get(cid, 0)}
    elif any(d.messages_lost is None for d in damage):
        lost = None
        if statistics is not None and statistics.message_count >= readable:
            lost = statistics.message_count - readable
    by_topic: dict[str, int] = {}
    for cid, count in counts.items():
        topic = scan.channels[cid].topic
        by_topic[topic] = by_topic.get(topic, 0) + count
    lost_by_topic: dict[str, int] = {}
    for cid, count in lost_by_channel.items():
        topic = scan.channels[cid].topic if cid in scan.channels else f"channel {cid}"
        lost_by_topic[topic] = lost_by_topic.get(topic, 0) + count

    if not problems and not damage:
        status = "intact"
    elif readable == 0 and scan.header is None:
        status = "unreadable"
    elif problems == [NOT_CLOSED]:
        status = "incomplete"
        lost = None  # what the writer still held in memory is not in the file
    else:
        status = "damaged"
    scan.health = FileHealth(
        path=path, size_bytes=n, status=status, messages=readable, chunks=chunks, damage=damage,
        problems=tuple(problems), messages_lost=0 if status == "intact" else lost,
        messages_by_topic=tuple(sorted(by_topic.items())), chunks_without_crc=without_crc,
        lost_exact=status == "intact" or (exact and lost is not None),
        lost_by_topic=() if status == "intact" else tuple(sorted(lost_by_topic.items())),
    )
    return scan


def _records_at(path: Path, offsets: list[int]) -> Iterator[tuple[int, Any]]:
    data = path.read_bytes()
    view = memoryview(data)
    for pos in offsets:
        opcode, length = _header_at(data, pos)  # type: ignore[misc]  # scanned before: a header
        yield opcode, _parse(opcode, view[pos + RECORD_HEADER_BYTES:pos + RECORD_HEADER_BYTES + length],
                             full=True)


def iter_messages(path: Path, scan: FileScan) -> Iterator[Message]:
    """The readable messages of a scanned file, in file order (good chunks and loose messages)."""
    for opcode, record in _records_at(path, scan.message_records):
        for item in (record[1] if opcode == Opcode.CHUNK else [record]):
            if isinstance(item, Message) and item.channel_id in scan.channels:
                yield item


def iter_attachments(path: Path, scan: FileScan) -> Iterator[Attachment]:
    """The readable attachment records of a scanned file."""
    for _opcode, record in _records_at(path, scan.attachments):
        yield record


# ---------------------------------------------------------------------------------------------
# the bag


def metadata_problems(bag_dir: Path, files: list[FileHealth]) -> tuple[BagMetadata | None, list[str]]:
    """metadata.yaml read back, and every way it disagrees with the files."""
    if not (bag_dir / METADATA_FILE_NAME).is_file():
        return None, ["missing"]
    try:
        metadata = read_metadata(bag_dir)
    except BagFormatError as exc:
        return None, [f"unreadable: {exc}"]
    problems: list[str] = []
    listed = {Path(f.path).name: f for f in metadata.files}
    present = {f.path.name: f for f in files}
    for name in listed:
        if name not in present and name.endswith(".mcap"):  # (other storage is not checked here)
            problems.append(f"lists {name}, which is not in the directory")
    for name, health in present.items():
        if name not in listed:
            problems.append(f"does not list {name}")
        elif health.intact and listed[name].message_count != health.messages:
            problems.append(f"says {name} holds {listed[name].message_count} messages; it holds "
                            f"{health.messages}")
    return metadata, problems


def verify_bag(bag_dir: str | Path) -> BagHealth:
    """Check every storage file and metadata.yaml of ``bag_dir`` (see module doc).

    Raises BagFormatError only if ``bag_dir`` is not a directory; damage is reported, not raised.
    """
    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        raise BagFormatError(f"bag directory {str(bag_dir)!r} does not exist or is not a directory")
    files = [scan_file(p).health for p in storage_files(bag_dir)]
    _metadata, problems = metadata_problems(bag_dir, files)
    return BagHealth(bag_dir, tuple(files), tuple(problems))


verify = verify_bag  # the short name: ``from ehs_ros.bag.verify import verify``
