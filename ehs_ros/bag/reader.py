"""Read any rosbag2 bag: raw messages, topics, offered QoS and definitions (no rclpy).

A thin layer over the `rosbags` library's storage readers (``rosbags.rosbag2``), so the
project reads what other tools write as well as its own recorder's bags:

* a bag directory with ``metadata.yaml`` (rosbag2 versions 4 to 9), or without one (the
  storage files of the directory are read on their own), or a single ``.mcap`` / ``.db3``
  file;
* storage ``mcap`` (chunks uncompressed, lz4 or zstd) and ``sqlite3``;
* split bags (several files, merged in log-time order);
* rosbag2 compression (zstd) per ``file`` (``<name>.mcap.zstd``) and per ``message``
  (the mode is only known from metadata.yaml; a lone ``.zstd`` file is taken as file mode).

Every failure of a storage file becomes one :class:`BagReadError` naming the file and what
is wrong with it (``truncated``, ``corrupt``, ``missing``, ``unsupported``, ...). With
``best_effort=True`` a damaged file gives what it holds up to the damage instead (MCAP files
without footer are read record by record with the ``mcap`` stream reader, CRC-checked), and
:attr:`BagReader.problems` lists what was skipped.

```python
from ehs_ros.bag.reader import open_bag

with open_bag("bags/run1") as bag:                  # BagReadError if it cannot be read
    for name, topic in bag.topics.items():          # TopicInfo: type, count, QoS, definition
        print(name, topic.type, topic.message_count)
    for msg in bag.messages(topics=["/rig1/plant/joint_state"], start_ns=bag.start_time_ns):
        msg.topic, msg.data, msg.log_time_ns, msg.publish_time_ns   # RawMessage
    bag.loop_namespaces()                            # ["/rig1", "/rig2"]: the loops it holds
    bag.messages(topics=["plant/joint_state"], namespace="/rig1")  # relative: in that loop
```

Namespaces: the ehs_ros loop's topics are relative names (msgs_config/topics.yaml), so a bag
may hold the loops of several namespaces. Relative names given to :meth:`BagReader.messages`
resolve under ``namespace``, or under the bag's only loop when none is given (a
:class:`ehs_ros.topics.NamespaceError` naming the namespaces found when there are several).
Bags of the former absolute ``/ehs/...`` names hold a loop in ``/ehs``.
"""

from __future__ import annotations

import heapq
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple
from collections.abc import Callable, Iterable, Iterator, Sequence

from .errors import BagFormatError
from .metadata import METADATA_FILE_NAME, NO_START_TIME_NS, BagMetadata, absolute_name, parse_metadata
from .msgdef import ENCODING_NONE, ENCODING_ROS2MSG
from .qos import QosDuration, QosProfileRecord

ENCODING_ROS2IDL = "ros2idl"
STORAGE_SUFFIXES = {".mcap": "mcap", ".db3": "sqlite3"}
COMPRESSED_SUFFIX = ".zstd"
_SPLIT_INDEX = re.compile(r"_(\d+)\.(?:mcap|db3)(?:\.zstd)?$")


class BagReadError(BagFormatError):
    """A bag (or one of its files) cannot be read. ``path`` is the file, ``problem`` says what
    is wrong; ``str()`` is ``"<path>: <problem>"``."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class RawMessage(NamedTuple):
    """One serialized message as stored: topic name, CDR bytes, times in ns since the epoch.
    ``publish_time_ns`` is None where the storage does not keep it (sqlite3) or it was not
    asked for (see :meth:`BagReader.messages`)."""

    topic: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int | None = None


@dataclass(frozen=True)
class TopicInfo:
    """A topic of the bag: type, messages held, offered QoS and message definition."""

    name: str
    type: str
    message_count: int
    offered_qos_profiles: tuple[QosProfileRecord, ...] = ()
    message_definition: str = ""
    definition_encoding: str = ENCODING_NONE     # "ros2msg", "ros2idl" or "" (none stored)
    serialization_format: str = "cdr"
    type_description_hash: str = ""


@dataclass
class _Storage:
    """One opened storage file (rosbags plugin, or a salvaged MCAP prefix)."""

    path: Path                  # the file as named by the bag
    kind: str                   # "mcap" or "sqlite3"
    reader: Any                 # rosbags McapReader / Sqlite3Reader, or _SalvagedMcap
    message_compressed: bool = False
    salvaged: bool = False


def _classify(message: str) -> str:
    """A rosbags / mcap / sqlite error message -> 'truncated ...' or 'corrupt ...'."""
    low = message.lower()
    if "end magic" in low or "truncated" in low or "footer" in low or "unexpected end" in low \
            or "seems to be empty" in low or "summary offset" in low:
        return (f"truncated: {message.rstrip('.')} (the file ends early, e.g. a recorder that "
                "was killed; `ehs-ros repair BAG` completes it, "
                "best_effort reads its readable part)")
    if "checksum" in low or "crc" in low or "size mismatch" in low:
        return f"corrupt: {message.rstrip('.')} (damaged data; best_effort skips it)"
    if "magic" in low or "not a database" in low or "malformed" in low \
            or "missing tables" in low or "invalid" in low or "record length" in low:
        return f"corrupt: {message.rstrip('.')}"
    if "not supported" in low or "unsupported" in low:
        return f"unsupported: {message.rstrip('.')}"
    return f"unreadable: {message.rstrip('.')}"


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.rosbag2 import ReaderError

    errors: list[type[BaseException]] = [ReaderError, OSError, ValueError, KeyError,
                                         IndexError, EOFError, TypeError]
    try:
        import apsw

        errors.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags depends on apsw
        pass
    try:
        from mcap.exceptions import McapError

        errors.append(McapError)
    except ImportError:  # pragma: no cover
        pass
    import struct

    errors.append(struct.error)
    return tuple(errors)


def _split_order(path: Path) -> tuple[int, str]:
    match = _SPLIT_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


def _qos_record(qos: Any) -> QosProfileRecord | None:
    """rosbags' Qos -> QosProfileRecord (None if rosbags read something we cannot hold)."""
    try:
        return QosProfileRecord(
            history=qos.history.name.lower(), depth=int(qos.depth),
            reliability=qos.reliability.name.lower(), durability=qos.durability.name.lower(),
            deadline=QosDuration(int(qos.deadline.sec), int(qos.deadline.nsec)),
            lifespan=QosDuration(int(qos.lifespan.sec), int(qos.lifespan.nsec)),
            liveliness=qos.liveliness.name.lower(),
            liveliness_lease_duration=QosDuration(int(qos.liveliness_lease_duration.sec),
                                                  int(qos.liveliness_lease_duration.nsec)),
            avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
        )
    except (ValueError, AttributeError, TypeError):
        return None


def _definition(msgdef: Any) -> tuple[str, str]:
    from rosbags.interfaces import MessageDefinitionFormat

    if msgdef.format == MessageDefinitionFormat.MSG:
        return ENCODING_ROS2MSG, msgdef.data
    if msgdef.format == MessageDefinitionFormat.IDL:
        return ENCODING_ROS2IDL, msgdef.data
    return ENCODING_NONE, ""


class _SalvagedMcap:
    """What an MCAP file holds that its own index cannot be trusted for (no footer, a damaged
    summary or Statistics record, a chunk whose CRC fails): schemas, channels and the messages
    of every good chunk, found by scanning the data section record by record
    (:func:`ehs_ros.bag.verify.scan_file`: every chunk CRC-checked, a damaged one skipped and
    the scan resumed at the next valid record; the mcap library's stream reader stops at the
    first)."""

    def __init__(self, path: Path, scan: Any) -> None:
        self.path = path
        self._scan = scan
        self.channels: dict[int, tuple[str, str, str, str, str]] = {}  # id -> topic, type, enc, def, qos
        self.counts: dict[int, int] = {}
        by_topic = dict(scan.health.messages_by_topic)
        for cid, channel in sorted(scan.channels.items()):
            schema = scan.schemas.get(channel.schema_id)
            self.channels[cid] = (
                absolute_name(channel.topic), schema.name if schema else "",
                schema.encoding if schema else "",
                schema.data.decode("utf-8", "replace") if schema else "",
                channel.metadata.get("offered_qos_profiles", ""))
            self.counts[cid] = by_topic.pop(channel.topic, 0)  # the topic's count on its first channel
        self.error = ""

    def messages(self, channel_ids: set[int], start: int, stop: int) -> Iterator[Any]:
        """Messages of ``channel_ids`` with start <= log_time < stop, in log-time order (a
        salvaged file is sorted as a whole: it is small enough)."""
        from .verify import iter_messages

        found = [m for m in iter_messages(self.path, self._scan)
                 if m.channel_id in channel_ids and start <= m.log_time < stop]
        found.sort(key=lambda r: r.log_time)
        return iter(found)

    def close(self) -> None:
        pass


class BagReader:
    """An opened bag; use :func:`open_bag` (or this class) as a context manager.

    Attributes: ``path`` (what was opened), ``metadata`` (the parsed metadata.yaml, or None),
    ``storage_identifier`` ("mcap" or "sqlite3"), ``files`` (storage files in order),
    ``custom_data``, ``problems`` (best effort: what could not be read).
    """

    _topics: dict[str, TopicInfo]   # set by the first use of :attr:`topics`

    def __init__(self, path: str | Path, *, best_effort: bool = False) -> None:
        self.path = Path(path)
        self.best_effort = best_effort
        self.problems: list[str] = []
        #: Best effort: messages of each damaged or missing file that cannot be read
        #: (None: the file does not say how many), by file.
        self.unreadable: dict[str, int | None] = {}
        self.metadata: BagMetadata | None = None
        self._errors = _reader_errors()
        self._storages: list[_Storage] = []
        self._tmpdir: tempfile.TemporaryDirectory | None = None
        self._typestore: Any = None
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    # -- opening -------------------------------------------------------------------------------

    def _fail(self, path: Path, problem: str) -> None:
        """Strict: raise. Best effort: note the problem and go on."""
        if not self.best_effort:
            raise BagReadError(path, problem)
        self.problems.append(f"{path}: {problem}")

    def _open(self) -> None:
        path = self.path
        if not path.exists():
            raise BagReadError(path, "does not exist; allowed: a bag directory or a .mcap/.db3 file")
        if path.is_file() and path.name == METADATA_FILE_NAME:
            path = self.path = path.parent
        compression_mode = ""
        if path.is_dir():
            meta_path = path / METADATA_FILE_NAME
            files: list[Path]
            if meta_path.is_file():
                try:
                    self.metadata = parse_metadata(meta_path.read_text(encoding="utf-8"), str(meta_path))
                except (BagFormatError, OSError, UnicodeDecodeError) as exc:
                    problem = str(exc)
                    if problem.startswith(str(meta_path)):
                        problem = problem[len(str(meta_path)):].lstrip(": ")
                    self._fail(meta_path, f"corrupt metadata: {problem}"
                               " (best_effort reads the storage files without it)")
            if self.metadata is not None:
                if self.metadata.version > 9 or self.metadata.version < 1:
                    self._fail(meta_path, f"unsupported: rosbag2 metadata version "
                               f"{self.metadata.version}; allowed: 1..9")
                compression_mode = self.metadata.compression_mode.lower()
                if compression_mode == "none":
                    compression_mode = ""
                if compression_mode in ("file", "message") and \
                        self.metadata.compression_format.lower() != "zstd":
                    raise BagReadError(meta_path, f"unsupported: compression format "
                                       f"{self.metadata.compression_format!r}; allowed: zstd")
                files = []
                for relative in self.metadata.relative_file_paths:
                    candidate = path / Path(relative).name
                    if candidate.is_file():
                        files.append(candidate)
                    else:
                        listed = [f.message_count for f in self.metadata.files if f.path == relative]
                        self.unreadable[str(candidate)] = listed[0] if listed else None
                        self._fail(candidate, "missing: listed in metadata.yaml but not found")
            else:
                files = sorted((p for p in path.iterdir() if p.is_file() and (
                    p.suffix in STORAGE_SUFFIXES or (p.suffix == COMPRESSED_SUFFIX and
                                                     Path(p.stem).suffix in STORAGE_SUFFIXES))),
                               key=_split_order)
                if not files:
                    raise BagReadError(path, "not a bag: no metadata.yaml and no .mcap/.db3 "
                                       "storage files")
        elif path.suffix in STORAGE_SUFFIXES or (
                path.suffix == COMPRESSED_SUFFIX and Path(path.stem).suffix in STORAGE_SUFFIXES):
            files = [path]
        else:
            raise BagReadError(path, "not a bag: allowed a bag directory, a .mcap or .db3 file "
                               "(optionally .zstd-compressed)")
        for file in files:
            self._open_storage(file, compression_mode)
        if not self._storages:
            raise BagReadError(path, "no readable storage file" + (
                f" ({'; '.join(self.problems)})" if self.problems else ""))
        kinds = {s.kind for s in self._storages}
        self.storage_identifier = kinds.pop() if len(kinds) == 1 else "mixed"

    def _open_storage(self, file: Path, compression_mode: str) -> None:
        from rosbags.rosbag2.storage_mcap import McapReader
        from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

        actual = file
        if file.suffix == COMPRESSED_SUFFIX:
            if compression_mode not in ("", "file"):
                self._fail(file, f"unsupported: a .zstd file in compression mode {compression_mode!r}")
                return
            try:
                actual = self._decompress(file)
            except self._errors + (Exception,) as exc:  # zstd raises its own error class
                self._fail(file, f"corrupt: cannot decompress (zstd): {exc}")
                return
        kind = STORAGE_SUFFIXES.get(actual.suffix)
        if kind is None:
            self._fail(file, "unsupported: not a .mcap or .db3 storage file")
            return
        plugin = McapReader if kind == "mcap" else Sqlite3Reader
        reader = plugin(actual)
        try:
            reader.open()
        except self._errors as exc:
            problem = _classify(str(exc) or type(exc).__name__)
            if not self.best_effort or kind != "mcap":
                self._fail(file, problem)
                return
            self._salvage(file, actual, compression_mode, problem)
            return
        if kind == "mcap":
            from .verify import scan_file

            scan = scan_file(actual)   # the summary and every chunk CRC-checked (see verify)
            health = scan.health
            if not health.intact:
                reader.close()
                if not health.damage and health.messages_lost == 0:
                    # Only the summary (index, Statistics) is bad: every message is readable.
                    self.problems.append(
                        f"{file}: damaged summary ({'; '.join(health.problems)}): "
                        f"read by scanning the data section instead, {health.messages} messages")
                    self._storages.append(_Storage(file, kind, _SalvagedMcap(actual, scan),
                                                   compression_mode == "message", salvaged=True))
                    return
                lost = "an unknown number of" if health.messages_lost is None else \
                    f"{'' if health.lost_exact else 'at least '}{health.messages_lost}"
                where = tuple(f"{d.what} (bytes {d.start}..{d.end})" for d in health.damage)
                problem = (f"corrupt: {(where + health.problems)[0]}"
                           + (f" and {len(where) - 1} more damaged stretch(es)" if len(where) > 1 else "")
                           + f"; {lost} messages unreadable, {health.messages} readable "
                           "(best_effort plays the readable ones; `ehs-ros repair` salvages them)")
                if not self.best_effort:
                    self._fail(file, problem)
                    return
                self._salvage(file, actual, compression_mode, problem, scan)
                return
        self._storages.append(_Storage(file, kind, reader, compression_mode == "message"))

    def _salvage(self, file: Path, actual: Path, compression_mode: str, problem: str,
                 scan: Any = None) -> None:
        """Best effort: the good chunks of a damaged MCAP file, found by scanning it."""
        from .verify import scan_file

        salvaged = _SalvagedMcap(actual, scan if scan is not None else scan_file(actual))
        self.unreadable[str(file)] = salvaged._scan.health.messages_lost
        if not salvaged.channels:
            self.unreadable[str(file)] = None
            self._fail(file, problem + "; nothing readable")
            return
        self.problems.append(f"{file}: {problem}; read {sum(salvaged.counts.values())} messages "
                             "of its good chunks")
        self._storages.append(_Storage(file, "mcap", salvaged, compression_mode == "message",
                                       salvaged=True))

    def _decompress(self, file: Path) -> Path:
        try:
            from compression import zstd  # type: ignore[import-not-found, unused-ignore]  # Python >= 3.14
        except ImportError:
            from backports import zstd  # rosbags depends on it
        if self._tmpdir is None:
            self._tmpdir = tempfile.TemporaryDirectory(prefix="ehs_bag_")
        target = Path(self._tmpdir.name) / file.stem
        with file.open("rb") as raw, zstd.open(raw, "rb") as source, target.open("wb") as out:
            shutil.copyfileobj(source, out, 1 << 20)
        return target

    # -- topics --------------------------------------------------------------------------------

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name (sorted), message counts from what the files hold."""
        if hasattr(self, "_topics"):
            return self._topics
        meta_topics = {}
        if self.metadata is not None:
            meta_topics = {t.topic_metadata.name: t.topic_metadata
                           for t in self.metadata.topics_with_message_count}
        found: dict[str, dict[str, Any]] = {}
        for storage in self._storages:
            for name, type_, encoding, text, qos, count in self._storage_topics(storage):
                entry = found.setdefault(name, {"type": type_, "count": 0, "encoding": encoding,
                                                "text": text, "qos": qos})
                entry["count"] += count
                if not entry["text"] and text:
                    entry["encoding"], entry["text"] = encoding, text
                if not entry["qos"] and qos:
                    entry["qos"] = qos
        for name, listed in meta_topics.items():  # topics listed without messages (or files lost)
            found.setdefault(name, {"type": listed.type, "count": 0, "encoding": ENCODING_NONE,
                                    "text": "", "qos": ()})
        topics = {}
        for name in sorted(found):
            entry = found[name]
            meta = meta_topics.get(name)
            topics[name] = TopicInfo(
                name=name, type=meta.type if meta else entry["type"],
                message_count=entry["count"],
                offered_qos_profiles=(meta.offered_qos_profiles if meta and meta.offered_qos_profiles
                                      else tuple(entry["qos"])),
                message_definition=entry["text"], definition_encoding=entry["encoding"],
                serialization_format=meta.serialization_format if meta else "cdr",
                type_description_hash=meta.type_description_hash if meta else "")
        self._topics = topics
        return topics

    def _storage_topics(self, storage: _Storage) -> Iterator[tuple[str, str, str, str, tuple, int]]:
        reader = storage.reader
        if storage.salvaged:
            from .qos import parse_qos_profiles

            for cid, (topic, type_, encoding, text, qos) in reader.channels.items():
                try:
                    profiles = parse_qos_profiles(qos)
                except BagFormatError:
                    profiles = ()
                yield topic, _normal_type(type_), encoding, text, profiles, reader.counts.get(cid, 0)
            return
        for conn in reader.connections:
            encoding, text = _definition(conn.msgdef)
            qos = tuple(q for q in map(_qos_record, getattr(conn.ext, "offered_qos_profiles", ()))
                        if q is not None)
            yield absolute_name(conn.topic), _normal_type(conn.msgtype), encoding, text, qos, conn.msgcount

    # -- times and counts ----------------------------------------------------------------------

    @property
    def message_count(self) -> int:
        return sum(t.message_count for t in self.topics.values())

    @property
    def start_time_ns(self) -> int:
        """Log time of the first message (2**63-1 for an empty bag)."""
        return min((s for s, _ in self._spans()), default=NO_START_TIME_NS)

    @property
    def end_time_ns(self) -> int:
        """Log time of the last message (not one past it; 0 for an empty bag)."""
        return max((e for _, e in self._spans()), default=0)

    @property
    def duration_ns(self) -> int:
        spans = list(self._spans())
        return self.end_time_ns - self.start_time_ns if spans else 0

    def _spans(self) -> Iterator[tuple[int, int]]:
        if not hasattr(self, "_span_cache"):
            spans = []
            for storage in self._storages:
                reader = storage.reader
                if storage.salvaged:
                    times = [m.log_time for m in reader.messages(set(reader.channels), 0, 2**63 - 1)]
                    if times:
                        spans.append((min(times), max(times)))
                elif reader.metadata.message_count:
                    # rosbags' end_time is one past the last message
                    spans.append((reader.metadata.start_time, reader.metadata.end_time - 1))
            self._span_cache = spans
        return iter(self._span_cache)

    @property
    def custom_data(self) -> dict[str, str]:
        return dict(self.metadata.custom_data) if self.metadata is not None else {}

    @property
    def files(self) -> list[Path]:
        return [s.path for s in self._storages]

    def loop_namespaces(self) -> list[str]:
        """The namespaces of the ehs_ros loops this bag holds (sorted; see the module doc)."""
        from .. import topics as contract

        return contract.loop_namespaces(self.topics)

    def loop_namespace(self, namespace: str | None = None) -> str:
        """``namespace`` checked against the bag's loops, or the only loop's namespace
        (NamespaceError naming the namespaces found otherwise)."""
        from .. import topics as contract

        return contract.select_namespace(self.topics, namespace, str(self.path))

    # -- messages ------------------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, *, publish_time: bool = False,
                 namespace: str | None = None) -> Iterator[RawMessage]:
        """Raw messages in log-time order, ``start_ns <= log_time < end_ns`` (ns since the
        epoch; None: no bound), of ``topics`` (names; None: all; names not in the bag match
        nothing; relative names resolve under ``namespace``, by default the bag's only loop's).
        ``publish_time=True`` also reads MCAP publish times (with the ``mcap``
        library: ~5x slower than the default path, which leaves them None)."""
        if topics is not None:
            topics = list(topics)
            if any(not name.startswith("/") for name in topics):
                from .. import topics as contract

                ns = self.loop_namespace(namespace)
                topics = [contract.resolve_name(name, ns) for name in topics]
        wanted = None if topics is None else set(topics)
        start = 0 if start_ns is None else max(0, int(start_ns))
        stop = 2**63 - 1 if end_ns is None else int(end_ns)
        sources = [self._storage_messages(s, wanted, start, stop, publish_time)
                   for s in self._storages]
        if len(sources) == 1:
            return sources[0]
        return heapq.merge(*sources, key=lambda m: m.log_time_ns)

    def _storage_messages(self, storage: _Storage, wanted: set[str] | None, start: int, stop: int,
                          publish_time: bool) -> Iterator[RawMessage]:
        decompress = _zstd_decompress() if storage.message_compressed else None
        reader = storage.reader
        try:
            if storage.salvaged:
                ids = {cid for cid, ch in reader.channels.items() if wanted is None or ch[0] in wanted}
                topic_of = {cid: ch[0] for cid, ch in reader.channels.items()}
                for m in reader.messages(ids, start, stop):
                    data = m.data if decompress is None else decompress(m.data)
                    yield RawMessage(topic_of[m.channel_id], data, m.log_time, m.publish_time)
                return
            conns = [c for c in reader.connections if wanted is None or absolute_name(c.topic) in wanted]
            if not conns or start >= stop:
                return
            if publish_time and storage.kind == "mcap":
                yield from self._mcap_with_publish_time(storage, conns, start, stop, decompress)
                return
            for conn, log_time, data in reader.messages(conns, start, stop):
                if decompress is not None:
                    data = decompress(data)
                yield RawMessage(absolute_name(conn.topic), data, log_time)
        except self._errors as exc:
            problem = _classify(str(exc) or type(exc).__name__)
            if not self.best_effort:
                raise BagReadError(storage.path, problem) from None
            self.problems.append(f"{storage.path}: {problem}; stopped reading this file there")

    def _mcap_with_publish_time(self, storage: _Storage, conns: Sequence[Any], start: int, stop: int,
                                decompress: Callable[[bytes], bytes] | None) -> Iterator[RawMessage]:
        from mcap.reader import make_reader

        names = [c.topic for c in conns]
        with open(storage.reader.path, "rb") as stream:
            for _schema, channel, message in make_reader(stream).iter_messages(
                    topics=names, starting_at=start, ending_before=stop, log_time_order=True):
                data = message.data if decompress is None else decompress(message.data)
                yield RawMessage(absolute_name(channel.topic), data, message.log_time, message.publish_time)

    # -- deserializing (optional) -------------------------------------------------------------

    @property
    def typestore(self) -> Any:
        """A rosbags typestore with ROS 2 Jazzy's types plus the definitions stored in the
        bag (for types Jazzy lacks); ``typestore.deserialize_cdr(data, type)``."""
        if self._typestore is None:
            from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

            store = get_typestore(Stores.ROS2_JAZZY)
            for topic in self.topics.values():
                if topic.type in store.fielddefs or not topic.message_definition:
                    continue
                try:
                    if topic.definition_encoding == ENCODING_ROS2MSG:
                        types = get_types_from_msg(topic.message_definition, topic.type)
                    else:
                        types = get_types_from_idl(topic.message_definition)
                    store.register({k: v for k, v in types.items() if k not in store.fielddefs})
                except Exception as exc:  # noqa: BLE001 - a bad definition: that type stays unknown
                    self.problems.append(f"{self.path}: definition of {topic.type} unusable: {exc}")
            self._typestore = store
        return self._typestore

    def deserialize(self, message: RawMessage) -> Any:
        """The message as a rosbags dataclass (types from :attr:`typestore`)."""
        return self.typestore.deserialize_cdr(message.data, self.topics[message.topic].type)

    # -- closing -------------------------------------------------------------------------------

    def close(self) -> None:
        storages, self._storages = self._storages, []
        for storage in storages:
            try:
                storage.reader.close()
            except Exception:  # noqa: BLE001 - closing a damaged file must not hide the real error
                pass
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _normal_type(type_name: str) -> str:
    """'pkg/Name' -> 'pkg/msg/Name' (rosbag2 always writes the middle part)."""
    parts = type_name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else type_name


def _zstd_decompress() -> Callable[[bytes], bytes]:
    try:
        from compression import zstd  # type: ignore[import-not-found, unused-ignore]  # Python >= 3.14
    except ImportError:
        from backports import zstd
    return zstd.decompress


def open_bag(path: str | Path, *, best_effort: bool = False) -> BagReader:
    """Open a bag directory or storage file; :class:`BagReadError` if it cannot be read."""
    return BagReader(path, best_effort=best_effort)


__all__ = ["BagReadError", "BagReader", "RawMessage", "TopicInfo", "open_bag"]
