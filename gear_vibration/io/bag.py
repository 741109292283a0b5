"""MCAP files with the structure rosbag2 writes (docs/install.md), so ``ros2 bag`` and
Foxglove open them, alone or in a rosbag2 bag folder.

Two output forms, chosen by the path (:func:`bag_layout`): a path ending in ``.mcap`` is one
file; any other path is a bag folder as ``ros2 bag record -s mcap -o NAME`` makes it:
``NAME/metadata.yaml`` beside ``NAME/NAME_0.mcap``. The folder must not exist yet or be
empty (rosbag2 refuses an existing one too); metadata.yaml is written at close, in the
format of Jazzy's rosbag2 (version 8), so a killed writer leaves the .mcap but no
metadata.yaml (``ros2 bag reindex`` rebuilds it).

Header profile ``ros2``; one schema per type, named ``pkg/msg/Type``, encoding ``ros2msg``
(the definition followed by its dependencies, separated as rosbag2 does); message encoding
``cdr``; channel metadata ``offered_qos_profiles`` and ``topic_type_hash``; a metadata record
``rosbag2`` whose ``serialized_metadata`` is the bag's metadata.yaml. The writer flushes each
chunk to disk as it completes and at least every ``flush_interval`` seconds, so a killed
process leaves every completed chunk readable.

What ``rosbags`` provides is taken from it: the message definitions and RIHS01 hashes (its
typesys: ROS 2 Jazzy's types, others from their .msg files) and the QoS YAML. The MCAP writer
and its flush policy, and metadata.yaml, stay ours: rosbags' Writer makes the folder itself
(refusing an existing empty one), names its file NAME.mcap where ``ros2 bag record`` writes
NAME_0.mcap, writes ``ros_distro: rosbags``, has no single-file form, and its own MCAP storage
neither flushes chunks on a timer nor takes another writer.
"""

from __future__ import annotations

import abc
import contextlib
import functools
import math
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.writer import CompressionType, IndexType, Writer

from ..errors import UserError


def _qos(reliability: str) -> str:
    """rosbag2's offered-QoS YAML (metadata version 8) of a volatile publisher of unknown
    history and infinite deadline, lifespan and lease, as ``ros2 bag record`` stores it."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    from rosbags.rosbag2.metadata import dump_qos_v8

    infinite = QosTime(sec=9223372036, nsec=854775807)
    return dump_qos_v8([Qos(QosHistory.UNKNOWN, 0, QosReliability[reliability], QosDurability.VOLATILE, infinite,
                            infinite, QosLiveliness.AUTOMATIC, infinite, False)])


QOS_RELIABLE = _qos("RELIABLE")
QOS_BEST_EFFORT = _qos("BEST_EFFORT")


def _share_dirs():
    """Directories that may hold ``<pkg>/msg/<Type>.msg``: ament prefixes, then this venv."""
    dirs = []
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / "share")
    import sys

    dirs.append(Path(sys.prefix) / "share")
    here = Path(__file__).resolve().parents[2]
    dirs.append(here / "install" / "gear_vibration_msgs" / "share")
    return dirs


def _find(pkg: str, name: str, suffix: str) -> Path:
    for d in _share_dirs():
        path = d / pkg / "msg" / f"{name}{suffix}"
        if path.exists():
            return path
    raise FileNotFoundError(f"no definition {pkg}/msg/{name}{suffix} under AMENT_PREFIX_PATH or {_share_dirs()[-2]}")


_TYPES_LOCK = threading.Lock()


@functools.lru_cache(maxsize=1)
def _typestore():
    """rosbags' store of the ROS 2 Jazzy message types; other types (this project's
    gear_vibration_msgs, a measured signal's) are added from their installed .msg files."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _register(store, type_name: str) -> None:
    """Add ``pkg/msg/Type`` and the types its fields name to ``store``, each from its .msg
    file (parsed by rosbags), unless the store knows it."""
    from rosbags.interfaces import Nodetype
    from rosbags.typesys import get_types_from_msg

    todo = [type_name]
    while todo:
        name = todo.pop()
        if name in store.fielddefs:
            continue
        pkg, _, msg = name.split("/")
        types = get_types_from_msg(_find(pkg, msg, ".msg").read_text(), name)
        store.register(types)
        for _, fields in types.values():
            for _, (kind, detail) in fields:
                while kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):  # the element type
                    (kind, detail), _ = detail
                if kind == Nodetype.NAME:
                    todo.append(detail)


def _known(type_name: str):
    store = _typestore()
    with _TYPES_LOCK:
        _register(store, type_name)
    return store


def message_definition(type_name: str) -> str:
    """The ros2msg schema text of ``pkg/msg/Type``: its definition, then every dependency
    once (rosbag2's layout), as rosbags generates it."""
    return _known(type_name).generate_msgdef(type_name, ros_version=2)[0]


def type_hash(type_name: str) -> str:
    """RIHS01 type hash of ``pkg/msg/Type`` (what rosidl generates; rosbags computes it)."""
    return _known(type_name).hash_rihs01(type_name)


METADATA_VERSION = 8  # rosbag2_storage::BagMetadata::version in Jazzy (0.26)


def bag_layout(path, name: str | None = None) -> tuple[Path, Path | None]:
    """(the .mcap file to write, the bag folder or None) for an output ``path``.

    ``X.mcap``: the single file X.mcap. Anything else: the bag folder X holding X_0.mcap
    (``name``_0.mcap when the folder is written under a temporary name and renamed to
    ``name`` at the end).
    """
    path = Path(path)
    if path.suffix == ".mcap" or (path.exists() and not path.is_dir() and not path.is_file()):
        return path, None  # (a device such as /dev/full, or a FIFO: one stream)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise UserError(f"bag folder {path} already exists and is not empty: name a new folder "
                          f"(or a path ending in .mcap for a single file)")
    return path / f"{name or path.name}_0.mcap", path


@dataclass
class _Topic:
    channel_id: int
    type_name: str
    qos: str
    count: int = 0
    hash_string: str = ""


@dataclass
class Rosbag2McapWriter:
    """Write CDR messages into a rosbag2-structured MCAP file or bag folder. Thread-safe.

    Parameters
    ----------
    path : output; ``*.mcap``: that file (its folder is created); otherwise a new bag folder
        (see :func:`bag_layout`). After construction ``path`` is the .mcap file and
        ``folder`` the bag folder (None for the single-file form).
    name : the bag folder's final name, when ``path`` is a temporary one renamed at the end.
    chunk_size : bytes of messages per chunk.
    flush_interval : seconds after which a partly filled chunk is written out anyway.
    """

    path: Path
    name: str | None = None
    chunk_size: int = 256 * 1024
    flush_interval: float = 1.0
    _topics: dict = field(default_factory=dict)
    _schemas: dict = field(default_factory=dict)

    def __post_init__(self):
        self.path, self.folder = bag_layout(self.path, self.name)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        # the data section's CRC written (checked by readers); no attachment index: no attachments
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD,
                              index_types=IndexType.ALL & ~IndexType.ATTACHMENT, enable_data_crcs=True)
        self._writer.start(profile="ros2", library="gear_vibration (mcap python)")
        self._lock = threading.Lock()
        self._pending = 0
        self._last_flush = time.monotonic()
        self._first_ns = None
        self._last_ns = None
        self.closed = False

    def add_topic(self, topic: str, type_name: str, qos: str = QOS_RELIABLE, definition: str | None = None,
                  hash_string: str | None = None) -> None:
        """Register a topic; ``definition`` and ``hash_string`` default to the installed type's."""
        with self._lock:
            if topic in self._topics:
                return
            if type_name not in self._schemas:
                text = definition if definition is not None else message_definition(type_name)
                self._schemas[type_name] = self._writer.register_schema(name=type_name, encoding="ros2msg",
                                                                        data=text.encode())
            hash_string = hash_string or type_hash(type_name)
            cid = self._writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name],
                metadata={"offered_qos_profiles": qos, "topic_type_hash": hash_string},
            )
            self._topics[topic] = _Topic(cid, type_name, qos, hash_string=hash_string)

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Add one CDR-serialized message; ``log_time_ns`` is the receive/record time (ns)."""
        with self._lock:
            if self.closed:
                return
            t = self._topics[topic]
            self._writer.add_message(
                channel_id=t.channel_id, log_time=int(log_time_ns),
                publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                data=bytes(data), sequence=t.count,
            )
            t.count += 1
            self._first_ns = log_time_ns if self._first_ns is None else min(self._first_ns, log_time_ns)
            self._last_ns = log_time_ns if self._last_ns is None else max(self._last_ns, log_time_ns)
            self._pending += len(data)
            now = time.monotonic()
            if self._pending >= self.chunk_size or now - self._last_flush >= self.flush_interval:
                self._writer.flush()  # finish the chunk and push it to the OS
                self._pending = 0
                self._last_flush = now

    @property
    def counts(self) -> dict:
        with self._lock:
            return {name: t.count for name, t in self._topics.items()}

    def close(self) -> None:
        """Write the rosbag2 metadata record, the summary and the footer."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            info = self._metadata()
            # rosbag2 stores the inner mapping in the file (see test/fixtures/rosbag2/only_topics.mcap)
            self._writer.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)})
            self._writer.finish()
            self._file.close()
            if self.folder is not None:
                text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
                tmp = self.folder / "metadata.yaml.tmp"
                tmp.write_text(text)
                tmp.replace(self.folder / "metadata.yaml")  # whole or not at all

    def _metadata(self) -> dict:
        """The bag's metadata as rosbag2 (Jazzy) encodes it, keys in its order."""
        start = self._first_ns or 0
        duration = (self._last_ns or 0) - start
        total = sum(t.count for t in self._topics.values())
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": name, "type": t.type_name, "serialization_format": "cdr",
                        "offered_qos_profiles": t.qos, "type_description_hash": t.hash_string,
                    },
                    "message_count": t.count,
                }
                for name, t in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": total}],
            "custom_data": {"writer": "gear_vibration"},
            "ros_distro": os.environ.get("ROS_DISTRO", "jazzy"),
        }


# -- reading ---------------------------------------------------------------------------------
# One entry point, :func:`open_bag`, for every recording a user may hand us: a single MCAP
# file (ours or rosbag2's, finished, killed or damaged), a rosbag2 bag folder (metadata.yaml
# and one or several split files, MCAP or sqlite3 storage) or a lone sqlite3 ``.db3`` file.
# Folders and .db3 are read with the ``rosbags`` package; MCAP files with ``mcap``'s stream
# reader, past a damaged chunk, and through the summary's chunk index past a broken stream.


class BagError(UserError):
    """A recording that cannot serve the request; the message says what it holds instead."""


@dataclass(frozen=True)
class RecordedTopic:
    name: str
    type_name: str
    count: int
    definition: str
    hash_string: str
    qos: str


MCAP_MAGIC = b"\x89MCAP0\r\n"  # at both ends of an MCAP file


def _mcap_failure(exc: BaseException) -> bool:
    """Exceptions that mean "the bytes are damaged or cut", as opposed to a bug of ours."""
    import struct
    import zlib

    import zstandard
    from mcap.exceptions import McapError
    from mcap.stream_reader import CRCValidationError

    lz4_error = RuntimeError  # lz4.frame raises RuntimeError on a corrupt frame
    return isinstance(exc, (McapError, CRCValidationError, struct.error, EOFError, zstandard.ZstdError,
                            zlib.error, lz4_error, UnicodeDecodeError, ValueError, KeyError, MemoryError,
                            OverflowError))


class BagReader(abc.ABC):
    """Topics and messages of one recording (see :func:`open_bag`): an MCAP file or a rosbag2 bag.

    After :meth:`messages` has run to its end, ``damage`` says where and how a damaged or
    cut-off MCAP stopped being readable (None: read whole) and ``recovered`` counts the
    messages read before it; ``undecodable`` counts messages whose bytes did not decode.
    """

    kind = "mcap"

    def __init__(self, path: Path):
        self.path = Path(path)
        self.damage: str | None = None
        self.recovered = 0
        self.undecodable = 0

    @property
    @abc.abstractmethod
    def topics(self) -> dict[str, RecordedTopic]:
        """Every topic of the recording with its type, definition, QoS and message count."""

    @abc.abstractmethod
    def messages(self, topics, start_ns=None, stop_ns=None):
        """(topic, log_time_ns, decoded message, raw CDR bytes) of ``topics``, in file order;
        only the log times in [start_ns, stop_ns) where given."""

    def warning(self) -> str | None:
        """One line for the user when the recording was not read whole, else None."""
        if self.damage is None:
            return None
        return (f"warning: {self.path}: {self.damage}; recovered {self.recovered} messages before it "
                "(gear-vibration bag recover rewrites the file whole)")


class McapBagReader(BagReader):
    """A single MCAP file, read as a stream so that a killed or damaged file reads up to the
    damage, then past it: a damaged chunk whose record is whole is skipped, and where the
    stream itself breaks (a damaged record length) the chunks after it are read through the
    summary's chunk index, where that is intact."""

    def __init__(self, path: Path):
        super().__init__(path)
        from mcap.stream_reader import read_magic
        from mcap.data_stream import ReadDataStream

        self.size = self.path.stat().st_size
        if self.size == 0:
            raise BagError(f"{self.path} is empty (0 bytes): allowed an MCAP file, a .db3 file or a rosbag2 bag folder")
        with open(self.path, "rb") as f:
            try:
                read_magic(ReadDataStream(f))
            except Exception as exc:
                if not _mcap_failure(exc):
                    raise
                f.seek(max(0, self.size - len(MCAP_MAGIC)))
                if f.read() != MCAP_MAGIC:  # neither end is an MCAP file's (one damaged end is read past)
                    raise BagError(f"{self.path} is not an MCAP file (no MCAP magic at its start): allowed an MCAP "
                                   "file, a .db3 file or a rosbag2 bag folder") from None
        self._topics = None

    def _records(self):
        """Every record in file order, inner chunk records included, past the damage where the
        file allows (see the class); ``damage`` says what could not be read."""
        from mcap.records import Chunk, DataEnd
        from mcap.stream_reader import CRCValidationError, StreamReader

        read = set()  # the offsets of the chunks the stream met
        summary_section = False
        with open(self.path, "rb") as f:
            summary = self._summary(f)
            # the summary's schemas and channels, once, after a damaged chunk (it may have held
            # them) and before the chunks read through the index; an intact file's are its own
            fallback = [*summary.schemas.values(), *summary.channels.values()] if summary else []
            f.seek(0)
            records = StreamReader(f, emit_chunks=True, validate_crcs=True).records
            while True:
                at = f.tell()
                try:
                    r = next(records)
                except StopIteration:  # (a chunk whose opcode is damaged was passed over as an unknown record)
                    break
                except Exception as exc:
                    if not _mcap_failure(exc):
                        raise
                    if isinstance(exc, CRCValidationError) and isinstance(exc.record, DataEnd):
                        # every record before it was read; a damaged chunk has been said already
                        if self.damage is None:
                            self._damaged("fails its data-section CRC (a byte changed outside the message chunks)")
                        break
                    at = f.tell()
                    what = "ends before its footer" if at >= self.size else f"is damaged near byte {at} of {self.size}"
                    self._damaged(f"{what} ({type(exc).__name__}{': ' + str(exc) if str(exc) else ''})")
                    break
                if summary_section or isinstance(r, DataEnd):
                    summary_section = True  # copies of what the data held: read on (for damage), not yielded
                elif isinstance(r, Chunk):
                    read.add(at)
                    inner = self._chunk_records(r, at)
                    yield from inner or fallback
                    fallback = fallback if inner else []
                else:
                    yield r
            yield from self._indexed_rest(f, summary, read, fallback)

    def _damaged(self, what: str) -> None:
        self.damage = what if self.damage is None else f"{self.damage}; {what}"

    def _chunk_records(self, chunk, at: int) -> list:
        """The records inside ``chunk`` (at byte ``at``); none for a chunk that fails its CRC
        or does not decompress (said in ``damage``)."""
        from mcap.stream_reader import breakup_chunk

        try:
            return breakup_chunk(chunk, validate_crc=True)
        except Exception as exc:
            if not _mcap_failure(exc):
                raise
            self._damaged(f"the chunk at byte {at} is damaged ({type(exc).__name__}), skipped")
            return []

    def _summary(self, f):
        """The file's summary (schemas, channels, chunk indexes) read from its end; None where
        the footer or the summary is missing or damaged. The reader checks the magic where the
        file stands: at the start, or (that one damaged) at the end."""
        from mcap.reader import SeekingReader

        for magic_at in (0, max(0, self.size - len(MCAP_MAGIC))):
            f.seek(magic_at)
            try:
                return SeekingReader(f).get_summary()
            except Exception as exc:
                if not _mcap_failure(exc):
                    raise
        return None

    def _chunk_at(self, f, index):
        """The chunk record of a chunk index entry, read by the index's offset and length (so a
        damaged length in the record itself does not matter); None where it does not parse."""
        from io import BytesIO

        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk

        try:
            if not 0 < index.chunk_start_offset < index.chunk_start_offset + index.chunk_length <= self.size:
                raise ValueError("a chunk index entry outside the file")  # the entry itself damaged
            f.seek(index.chunk_start_offset)
            record = f.read(index.chunk_length)
            # the opcode and length (9 bytes) are the index's to know: a damaged one does not matter
            return Chunk.read(ReadDataStream(BytesIO(record[9:])))
        except Exception as exc:
            if not _mcap_failure(exc):
                raise
            self._damaged(f"the chunk at byte {index.chunk_start_offset} is damaged ({type(exc).__name__}), skipped")
            return None

    def _indexed_rest(self, f, summary, read: set, fallback: list):
        """The records of the chunks in the ``summary``'s index that the stream did not meet,
        after the ``fallback`` schemas and channels."""
        rest = [c for c in summary.chunk_indexes if c.chunk_start_offset not in read] if summary else []
        if not rest:
            return
        self._damaged(f"{len(rest)} indexed chunks the stream did not meet read through the summary's chunk index")
        yield from fallback
        for index in sorted(rest, key=lambda c: c.chunk_start_offset):
            chunk = self._chunk_at(f, index)
            if chunk is not None:
                yield from self._chunk_records(chunk, index.chunk_start_offset)

    @property
    def topics(self) -> dict[str, RecordedTopic]:
        if self._topics is None:
            self._topics = self._summary_topics()
            if self._topics is None:
                self._topics = self._scan_topics()
        return self._topics

    def _summary_topics(self):
        with open(self.path, "rb") as f:
            summary = self._summary(f)
        if summary is None or not summary.channels:  # no footer or summary (a killed writer): scan
            return None
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        try:
            return _topics(summary.channels, summary.schemas, counts)
        except UnicodeDecodeError:  # a damaged summary: the stream's own records
            return None

    def _message_records(self, schemas: dict, channels: dict):
        """Message records in file order, past the damage where it can; the schema and channel records
        met on the way go into ``schemas`` and ``channels`` (by id)."""
        from mcap.records import Channel, Message, Schema

        for r in self._records():
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                yield r

    def _scan_topics(self):
        schemas, channels, counts = {}, {}, {}
        damage = self.damage
        for r in self._message_records(schemas, channels):
            counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
        self.damage = damage  # reported when the messages are read
        return _topics(channels, schemas, counts)

    def _indexed_messages(self, wanted: set, start_ns, stop_ns):
        """Message records of ``wanted`` in [start_ns, stop_ns), through the chunk index: only
        the chunks that hold such messages are read (a damaged one is skipped, said in
        ``damage``). None for a file without an index."""
        from mcap.records import Message

        lo = -math.inf if start_ns is None else start_ns
        hi = math.inf if stop_ns is None else stop_ns
        with open(self.path, "rb") as f:
            summary = self._summary(f)
            if summary is None or not summary.chunk_indexes:
                return None
            channels = {i: c for i, c in summary.channels.items() if c.topic in wanted}
            out = []
            for index in summary.chunk_indexes:
                if index.message_end_time < lo or index.message_start_time >= hi:
                    continue
                chunk = self._chunk_at(f, index)
                for r in self._chunk_records(chunk, index.chunk_start_offset) if chunk is not None else []:
                    if isinstance(r, Message) and r.channel_id in channels and lo <= r.log_time < hi:
                        channel = channels[r.channel_id]
                        out.append((summary.schemas.get(channel.schema_id), channel, r))
            return out

    def messages(self, topics, start_ns=None, stop_ns=None):
        from mcap_ros2.decoder import DecoderFactory

        wanted = set(topics)
        factory = DecoderFactory()
        schemas, channels, decoders = {}, {}, {}
        self.damage, self.recovered, self.undecodable = None, 0, 0
        records = None
        if start_ns is not None or stop_ns is not None:
            indexed = self._indexed_messages(wanted, start_ns, stop_ns)
            if indexed is not None:
                for schema, channel, _ in indexed:
                    schemas[channel.schema_id], channels[channel.id] = schema, channel
                records = (m for _, _, m in indexed)
        lo = -math.inf if start_ns is None else start_ns
        hi = math.inf if stop_ns is None else stop_ns
        for r in records if records is not None else self._message_records(schemas, channels):
            self.recovered += 1
            channel = channels.get(r.channel_id)
            if channel is None or channel.topic not in wanted or not lo <= r.log_time < hi:
                continue
            dec = decoders.get(channel.id)
            if dec is None:
                dec = decoders[channel.id] = factory.decoder_for(channel.message_encoding, schemas.get(channel.schema_id))
            try:
                msg = dec(r.data)
            except Exception:  # bytes that do not match their schema: counted, skipped
                self.undecodable += 1
                continue
            yield channel.topic, r.log_time, msg, r.data


def _qos_yaml(profiles) -> str:
    """Our rosbag2 QoS YAML for a rosbags connection's offered profiles (reliable unless best effort)."""
    if isinstance(profiles, str):
        return profiles or QOS_RELIABLE
    best_effort = any(getattr(getattr(q, "reliability", None), "name", "") == "BEST_EFFORT" for q in profiles or [])
    return QOS_BEST_EFFORT if best_effort else QOS_RELIABLE


class Rosbag2BagReader(BagReader):
    """A rosbag2 bag folder (any storage ``rosbags`` reads: MCAP, sqlite3) or a lone .db3 file.

    Messages are decoded from the bag's own message definitions; a bag without them (older
    sqlite3 bags) falls back to the ROS 2 Jazzy definitions that ``rosbags`` ships.
    """

    kind = "rosbag2"

    def __init__(self, path: Path):
        super().__init__(path)
        from rosbags.rosbag2 import Reader, ReaderError

        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            raise BagError(f"{self.path} is a folder without metadata.yaml, not a rosbag2 bag: allowed an MCAP file, "
                           "a .db3 file or a rosbag2 bag folder")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except (ReaderError, OSError, ValueError, KeyError) as exc:
            raise BagError(f"{self.path} cannot be read as a rosbag2 bag: {exc}") from None
        self._store = self._typestore()

    def _typestore(self):
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        types = {}
        for c in self._reader.connections:
            if c.msgdef.format == MessageDefinitionFormat.MSG and c.msgdef.data:
                try:
                    types.update(get_types_from_msg(c.msgdef.data, c.msgtype))
                except Exception:  # a definition rosbags cannot parse: the shipped one below
                    pass
        fallback = _typestore()
        store = get_typestore(Stores.EMPTY)
        store.register({**{k: v for k, v in fallback.fielddefs.items()}, **types})
        return store

    @property
    def topics(self) -> dict[str, RecordedTopic]:
        from rosbags.interfaces import MessageDefinitionFormat

        out = {}
        for c in self._reader.connections:
            definition = c.msgdef.data if c.msgdef.format == MessageDefinitionFormat.MSG else ""
            if not definition:
                try:
                    definition = message_definition(c.msgtype)
                except (FileNotFoundError, ValueError):
                    definition = ""
            count = out[c.topic].count + c.msgcount if c.topic in out else c.msgcount
            out[c.topic] = RecordedTopic(c.topic, c.msgtype, count, definition, c.digest or "",
                                         _qos_yaml(getattr(c.ext, "offered_qos_profiles", None)))
        return out

    def messages(self, topics, start_ns=None, stop_ns=None):
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        self.damage, self.recovered, self.undecodable = None, 0, 0
        if not conns:
            return
        try:
            for conn, t_ns, raw in self._reader.messages(connections=conns, start=start_ns, stop=stop_ns):
                self.recovered += 1
                try:
                    msg = self._store.deserialize_cdr(raw, conn.msgtype)
                except Exception:
                    self.undecodable += 1
                    continue
                yield conn.topic, t_ns, msg, bytes(raw)
        except Exception as exc:
            if not _mcap_failure(exc) and type(exc).__module__.split(".")[0] not in ("rosbags", "sqlite3"):
                raise
            self.damage = f"is damaged ({type(exc).__name__}: {exc})"

    def close(self) -> None:
        self._reader.close()


def bag_folder_mcap(folder) -> Path | None:
    """The one MCAP file of a rosbag2 bag folder, read as a file of its own (None: not such a folder).

    * A bag whose metadata.yaml names one MCAP file: rosbags maps the metadata's topics to
      the file's channels by position, so a bag whose channels are in another order (rosbag2's
      own talker bag) reads as no message at all; the file's own channels do not mislead.
    * A folder without metadata.yaml holding ``<folder>_0.mcap`` alone: what a killed ``ros2
      bag record`` (or node) leaves, metadata.yaml being written at close. One recording, not
      a folder of recordings.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return None
    meta = folder / "metadata.yaml"
    if not meta.exists():
        killed = folder / f"{folder.name}_0.mcap"
        return killed if sorted(folder.glob("*.mcap")) == [killed] and killed.is_file() else None
    try:
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        files = [folder / name for name in info["relative_file_paths"]]
        storage = info.get("storage_identifier")
    except Exception:  # not a metadata.yaml rosbags would read either: rosbags says why
        return None
    if storage == "mcap" and len(files) == 1 and files[0].suffix == ".mcap" and files[0].is_file():
        return files[0]
    return None


def is_bag_folder(path) -> bool:
    """A folder that is one recording: with metadata.yaml, or a killed recorder's (:func:`bag_folder_mcap`)."""
    path = Path(path)
    return path.is_dir() and ((path / "metadata.yaml").exists() or bag_folder_mcap(path) is not None)


def open_bag(path) -> BagReader:
    """A reader for ``path``: an MCAP file, a rosbag2 bag folder, or a sqlite3 .db3 file.

    Raises :class:`BagError` (one line, naming the path) for anything else: a missing path, an
    empty or non-MCAP file, a folder that is not a bag. A bag folder of one MCAP file is read
    as that file (:func:`bag_folder_mcap`), any other through ``rosbags``.
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path} does not exist: allowed an MCAP file, a .db3 file or a rosbag2 bag folder")
    if path.is_dir() and (single := bag_folder_mcap(path)) is not None:
        path = single
    elif path.is_dir() or path.suffix == ".db3":
        return Rosbag2BagReader(path)
    if not path.is_file():
        raise BagError(f"{path} is not a regular file: allowed an MCAP file, a .db3 file or a rosbag2 bag folder")
    try:
        return McapBagReader(path)
    except PermissionError:
        raise BagError(f"{path} cannot be read (permission denied)") from None


def recorded_topics(path) -> dict[str, RecordedTopic]:
    """Topics of a recording (also of a killed writer's MCAP: then by a full scan)."""
    return open_bag(path).topics


def recorded_time_range(path) -> tuple[float, float]:
    """First and last log time (s) of the messages of a recording (file, folder or .db3)."""
    start, end = recorded_time_range_ns(path)
    return start * 1e-9, end * 1e-9


def recorded_time_range_ns(path) -> tuple[int, int]:
    """First and last log time (ns) of the messages of a recording: from its index (a bag
    folder's metadata, an MCAP file's summary statistics) where it has one, else by a scan
    (a killed writer's MCAP)."""
    reader = open_bag(path)
    if isinstance(reader, Rosbag2BagReader):
        start, end, count = reader._reader.start_time, reader._reader.end_time, reader._reader.message_count
        reader.close()
        if count:
            return start, end
        raise BagError(f"{path}: holds no messages")
    from mcap.reader import make_reader
    from mcap.records import Message

    with contextlib.suppress(Exception), open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
        if stats.message_count:
            return stats.message_start_time, stats.message_end_time
    times = [r.log_time for r in reader._records() if isinstance(r, Message)]
    if not times:
        raise BagError(f"{path}: holds no messages")
    return min(times), max(times)


def _topics(channels: dict, schemas: dict, counts: dict) -> dict[str, RecordedTopic]:
    out = {}
    for ch in channels.values():
        sc = schemas.get(ch.schema_id)
        out[ch.topic] = RecordedTopic(ch.topic, sc.name if sc else "", counts.get(ch.id, 0),
                                      sc.data.decode() if sc else "", ch.metadata.get("topic_type_hash", ""),
                                      ch.metadata.get("offered_qos_profiles", QOS_RELIABLE))
    return out


def iter_raw(path, topics):
    """(topic, log_time_ns, raw CDR bytes) of ``topics`` in log time order, of any recording
    :func:`open_bag` reads (a finished MCAP file through its index)."""
    path = Path(path)
    if path.is_file() and path.suffix != ".db3":
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(topics=list(topics)):
                yield channel.topic, message.log_time, message.data
        return
    rows = [(t, topic, raw) for topic, t, _, raw in open_bag(path).messages(topics)]
    for t, topic, raw in sorted(rows, key=lambda r: r[0]):
        yield topic, t, raw


def iter_decoded(path, topics, start_ns=None, stop_ns=None):
    """(topic, log_time_ns, decoded message, raw CDR) of ``topics`` in file order, of any
    recording :func:`open_bag` reads; decoded from the recording's own definitions, so any
    message type works without its package installed. ``start_ns``, ``stop_ns``: only the
    log times in [start_ns, stop_ns) (a finished MCAP file reads only the chunks holding them)."""
    yield from open_bag(path).messages(topics, start_ns, stop_ns)


def recover_mcap(src, dst) -> BagReader:
    """Rewrite the MCAP ``src`` (a killed writer's, or one damaged or cut off) into ``dst``
    with everything it holds (see :meth:`McapBagReader._records`), plus the summary, index and rosbag2 metadata
    it lacks, so that every standard reader reads all of it. Returns the reader (its
    ``recovered`` and ``damage``)."""
    from mcap.records import Channel, Message, Schema

    reader = open_bag(src)
    if not isinstance(reader, McapBagReader):
        raise BagError(f"{src} is a {reader.kind} bag, not an MCAP file: bag recover rewrites MCAP files")
    schemas, channels = {}, {}
    out = Rosbag2McapWriter(Path(dst))
    try:
        for r in reader._records():
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
                sc = schemas.get(r.schema_id)
                if sc is None or sc.encoding != "ros2msg" or r.message_encoding != "cdr":
                    raise BagError(f"{src}: topic {r.topic} is not a ROS 2 topic (schema "
                                   f"{sc.encoding if sc else 'none'}, messages {r.message_encoding}): "
                                   "bag recover rewrites rosbag2 MCAP files")
                out.add_topic(r.topic, sc.name, r.metadata.get("offered_qos_profiles", QOS_RELIABLE),
                              definition=sc.data.decode(), hash_string=r.metadata.get("topic_type_hash") or "unknown")
            elif isinstance(r, Message):
                reader.recovered += 1
                ch = channels.get(r.channel_id)
                if ch is not None:
                    out.write(ch.topic, r.data, r.log_time, r.publish_time)
    finally:
        out.close()
    return reader


def field_object(msg, path: str):
    """The object at a field path such as ``data``, ``velocity[0]`` or ``twist.linear.x``."""
    value = msg
    for part in path.split("."):
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)", part)
        if not m:
            raise BagError(f"cannot read field path {path!r}: allowed names and indexes, e.g. data or velocity[0]")
        if isinstance(value, (int, float, str, bytes)):  # a number or text: no fields below it
            raise BagError(f"field path {path!r}: {type(value).__name__} before {m.group(1)!r} has no fields")
        if not hasattr(value, m.group(1)):
            fields = [k for k in dir(value) if not k.startswith("_") and not callable(getattr(value, k))]
            where = f" (in {path!r})" if path != m.group(1) else ""
            raise BagError(f"no field {m.group(1)!r}{where}; allowed: {', '.join(fields)}")
        value = getattr(value, m.group(1))
        for idx in re.findall(r"\[(\d+)\]", m.group(2)):
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
                raise BagError(f"field {m.group(1)!r} in {path!r} is a {type(value).__name__}, not an array: "
                               f"no index [{idx}]")
            i = int(idx)
            if i >= len(value):
                raise IndexError(i)
            value = value[i]
    return value


def field_value(msg, path: str):
    """Value of a numeric field path such as ``data``, ``velocity[0]`` or ``twist.linear.x``."""
    import numbers

    value = field_object(msg, path)
    if isinstance(value, bool) or type(value).__name__ == "bool_" or not isinstance(value, numbers.Real):
        raise BagError(f"field {path!r} is {type(value).__name__}, not a number")
    return float(value)


def field_array(msg, path: str):
    """A numeric array field (``float64[]`` and the like, e.g. ``data`` or ``mesh_force``) as float64."""
    import numpy as np

    value = field_object(msg, path)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise BagError(f"field {path!r} is {type(value).__name__}, not an array of numbers")
    try:
        return np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BagError(f"field {path!r} is not an array of numbers") from None
