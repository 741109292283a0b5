"""MCAP files with the structure rosbag2 writes (../shared/ROS_ENV.md), so ``ros2 bag`` and
Foxglove open them.

Header profile ``ros2``; one schema per type, named ``pkg/msg/Type``, encoding ``ros2msg``
(the .msg text followed by its dependencies, separated as rosbag2 does); message encoding
``cdr``; channel metadata ``offered_qos_profiles`` and ``topic_type_hash``; a metadata record
``rosbag2`` whose ``serialized_metadata`` is the bag's metadata.yaml. The writer flushes each
chunk to disk as it completes and at least every ``flush_interval`` seconds, so a killed
process leaves every completed chunk readable.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.writer import CompressionType, Writer

SEPARATOR = "=" * 80
PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring", "time", "duration",
}

# rosbag2's YAML for a reliable, volatile, keep-last publisher and for best-effort sensor data.
_QOS = """- history: 3
  depth: 0
  reliability: {reliability}
  durability: {durability}
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: 1
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false"""
QOS_RELIABLE = _QOS.format(reliability=1, durability=2)
QOS_BEST_EFFORT = _QOS.format(reliability=2, durability=2)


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


def message_definition(type_name: str) -> str:
    """The ros2msg schema text of ``pkg/msg/Type``: its .msg then every dependency once."""
    pkg, _, name = type_name.split("/")
    text = _find(pkg, name, ".msg").read_text()
    seen, order, todo = {f"{pkg}/{name}"}, [], [(pkg, text)]
    while todo:
        owner, body = todo.pop(0)
        for dep in _dependencies(owner, body):
            if dep not in seen:
                seen.add(dep)
                dpkg, dname = dep.split("/")
                dtext = _find(dpkg, dname, ".msg").read_text()
                order.append((dep, dtext))
                todo.append((dpkg, dtext))
    parts = [text.rstrip("\n") + "\n"]
    for dep, dtext in order:
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{dtext.rstrip(chr(10))}\n")
    return "".join(parts)


def _dependencies(owner_pkg: str, body: str):
    """Complex field types of a .msg body, as ``pkg/Type``."""
    for line in body.splitlines():
        tokens = line.split("#", 1)[0].split()
        if len(tokens) < 2:
            continue
        field_type = re.sub(r"(<=\d+)?(\[.*\])?$", "", tokens[0])
        if field_type in PRIMITIVES:
            continue
        if field_type == "Header":
            yield "std_msgs/Header"
        elif "/" in field_type:
            yield field_type.replace("/msg/", "/")
        else:
            yield f"{owner_pkg}/{field_type}"


def type_hash(type_name: str) -> str:
    """RIHS01 type hash of ``pkg/msg/Type`` from its generated type description (.json)."""
    pkg, _, name = type_name.split("/")
    data = json.loads(_find(pkg, name, ".json").read_text())
    for entry in data["type_hashes"]:
        if entry["type_name"] == type_name:
            return entry["hash_string"]
    raise KeyError(f"no type hash for {type_name}")


@dataclass
class _Topic:
    channel_id: int
    type_name: str
    qos: str
    count: int = 0
    hash_string: str = ""


@dataclass
class Rosbag2McapWriter:
    """Write CDR messages into a rosbag2-structured MCAP file. Thread-safe.

    Parameters
    ----------
    path : output .mcap file (its folder is created).
    chunk_size : bytes of messages per chunk.
    flush_interval : seconds after which a partly filled chunk is written out anyway.
    """

    path: Path
    chunk_size: int = 256 * 1024
    flush_interval: float = 1.0
    _topics: dict = field(default_factory=dict)
    _schemas: dict = field(default_factory=dict)

    def __post_init__(self):
        self.path = Path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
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
            self._writer.add_metadata("rosbag2", {"serialized_metadata": self._metadata_yaml()})
            self._writer.finish()
            self._file.close()

    def _metadata_yaml(self) -> str:
        start = self._first_ns or 0
        duration = (self._last_ns or 0) - start
        total = sum(t.count for t in self._topics.values())
        info = {
            "rosbag2_bagfile_information": {
                "version": 8,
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
                "ros_distro": os.environ.get("ROS_DISTRO", "kilted"),
            }
        }
        # rosbag2 stores the inner mapping (see ../shared/fixtures/rosbag2/only_topics.mcap)
        return yaml.safe_dump(info["rosbag2_bagfile_information"], sort_keys=False)


# -- reading ---------------------------------------------------------------------------------
class BagError(ValueError):
    """A recording that cannot serve the request; the message says what it holds instead."""


@dataclass(frozen=True)
class RecordedTopic:
    name: str
    type_name: str
    count: int
    definition: str
    hash_string: str
    qos: str


def recorded_topics(path) -> dict[str, RecordedTopic]:
    """Topics of an MCAP file (also one whose writer was killed: then by a full scan)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
        except McapError:
            summary = None
        if summary is not None and summary.channels:
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            return _topics(summary.channels, summary.schemas, counts)
    return _scan_topics(path)


def _topics(channels: dict, schemas: dict, counts: dict) -> dict[str, RecordedTopic]:
    out = {}
    for ch in channels.values():
        sc = schemas.get(ch.schema_id)
        out[ch.topic] = RecordedTopic(ch.topic, sc.name if sc else "", counts.get(ch.id, 0),
                                      sc.data.decode() if sc else "", ch.metadata.get("topic_type_hash", ""),
                                      ch.metadata.get("offered_qos_profiles", QOS_RELIABLE))
    return out


def _scan_topics(path) -> dict[str, RecordedTopic]:
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels, counts = {}, {}, {}
    try:
        for r in StreamReader(open(path, "rb")).records:
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
    except Exception:  # a truncated tail
        pass
    return _topics(channels, schemas, counts)


def iter_raw(path, topics):
    """(topic, log_time_ns, raw CDR bytes) of ``topics`` in log time order (a finished bag)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(topics)):
            yield channel.topic, message.log_time, message.data


def iter_decoded(path, topics):
    """(topic, log_time_ns, decoded message, raw CDR) of ``topics`` in file order.

    Decoding is driven by the ros2msg schemas in the file (mcap-ros2-support), so any
    message type works without its package installed.
    """
    from mcap.reader import NonSeekingReader
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders = {}
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(topics=list(topics), log_time_order=False):
                dec = decoders.get(channel.id)
                if dec is None:
                    dec = decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                yield channel.topic, message.log_time, dec(message.data), message.data
        except Exception as exc:
            from mcap.exceptions import EndOfFile

            if not isinstance(exc, EndOfFile):
                raise


def _resolve(msg, path: str):
    """The object at a field path such as ``data``, ``velocity[0]`` or ``twist.linear.x``."""
    value = msg
    for part in path.split("."):
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)", part)
        if not m:
            raise BagError(f"cannot read field path {path!r}")
        if not hasattr(value, m.group(1)):
            fields = [k for k in dir(value) if not k.startswith("_") and not callable(getattr(value, k))]
            raise BagError(f"no field {m.group(1)!r} in {path!r}; fields there: {', '.join(fields)}")
        value = getattr(value, m.group(1))
        for idx in re.findall(r"\[(\d+)\]", m.group(2)):
            i = int(idx)
            if i >= len(value):
                raise IndexError(i)
            value = value[i]
    return value


def field_value(msg, path: str):
    """Value of a numeric field path such as ``data``, ``velocity[0]`` or ``twist.linear.x``."""
    value = _resolve(msg, path)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BagError(f"field {path!r} is {type(value).__name__}, not a number")
    return float(value)


def field_array(msg, path: str):
    """A numeric array field (``float64[]`` and the like, e.g. ``data`` or ``mesh_force``) as float64."""
    import numpy as np

    value = _resolve(msg, path)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise BagError(f"field {path!r} is {type(value).__name__}, not an array of numbers")
    try:
        return np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BagError(f"field {path!r} is not an array of numbers") from None
