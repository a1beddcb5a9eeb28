"""rosbag2 bags (MCAP storage, metadata version 9 as ROS 2 Jazzy writes it), without ROS.

Built on the `rosbags` library: `BagWriter` writes serialized (CDR) messages as they came,
`bag_info` summarizes a bag, `reindex` makes a bag readable again after its recorder was
killed, `read_messages` decodes messages for reports (`player` plays them back).

Crash safety: MCAP keeps messages in chunks that rosbags holds in memory until they are full
(1 MiB). `BagWriter.checkpoint` closes the pending chunk and flushes it to the file, so a
recorder that checkpoints every `checkpoint_period_s` loses at most that much after SIGKILL.
Such a file has no summary and no footer, and metadata.yaml is missing; `reindex` scans the
complete records, writes a complete file beside the old one (kept as `*.mcap.truncated`)
and a new metadata.yaml.
"""

from __future__ import annotations

import os
import reprlib
import shutil
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import yaml
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import ReaderError, WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_typestore

ROS_DISTRO = "jazzy"
MCAP_MAGIC = b"\x89MCAP0\r\n"
CHECKPOINT_PERIOD_S = 0.5


class BagError(Exception):
    """A bag that cannot be written or read as asked; the message says why."""


@cache
def typestore() -> Any:
    """The ROS 2 Jazzy message definitions known to rosbags."""
    return get_typestore(Stores.ROS2_JAZZY)


def message_definition(msgtype: str) -> str:
    """The ros2msg definition (with its dependencies) of `msgtype`, e.g. std_msgs/msg/Header."""
    try:
        return typestore().generate_msgdef(msgtype, ros_version=2)[0]
    except Exception:
        raise BagError(
            f"message type {msgtype!r} is not a ROS 2 Jazzy type known to rosbags; "
            "allowed: the common_interfaces, rcl_interfaces and builtin_interfaces types"
        ) from None


def type_hash(msgtype: str) -> str:
    """The RIHS01 type description hash of a known `msgtype`."""
    message_definition(msgtype)
    return typestore().hash_rihs01(msgtype)


def qos_from_rclpy(profile: Any) -> Qos:
    """A rosbags Qos from an rclpy QoSProfile (enum values are rmw's in both)."""

    def t(duration: Any) -> QosTime:
        ns = int(duration.nanoseconds)
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(
        QosHistory(int(profile.history)),
        int(profile.depth),
        QosReliability(int(profile.reliability)),
        QosDurability(int(profile.durability)),
        t(profile.deadline),
        t(profile.lifespan),
        QosLiveliness(int(profile.liveliness)),
        t(profile.liveliness_lease_duration),
        bool(profile.avoid_ros_namespace_conventions),
    )


@dataclass(frozen=True)
class TopicSpec:
    """One topic of a bag: name, type (pkg/msg/Type), type hash and the offered QoS."""

    name: str
    msgtype: str
    type_description_hash: str = ""
    offered_qos: tuple[Qos, ...] = ()


def check_new_bag_dir(path: Path) -> None:
    """BagError unless `path` does not exist and its parent can be created and written."""
    if path.exists():
        raise BagError(
            f"{path} exists already; allowed: a folder that does not exist yet "
            "(nothing already recorded is overwritten)"
        )
    parent = path.parent
    # the nearest existing place above: a file there made mkdir say "File exists"
    held_by = next((place for place in path.parents if place.exists()), None)
    if held_by is not None and not held_by.is_dir():
        raise BagError(f"{held_by} is a file, so {path} cannot be made; allowed: a folder path")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BagError(
            f"cannot create {parent} ({exc.strerror}); allowed: a writable folder"
        ) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BagError(f"{parent} is not writable; allowed: a writable folder")


@dataclass
class BagWriter:
    """A rosbag2 bag being written: MCAP storage, Jazzy metadata (see the module docstring)."""

    path: Path
    checkpoint_period_s: float = CHECKPOINT_PERIOD_S
    _writer: Writer | None = None
    _connections: dict[str, Any] = field(default_factory=dict)
    _last_checkpoint: float = 0.0

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        check_new_bag_dir(self.path)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.set_custom_data("recorder", "mstrack")
        try:
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise BagError(f"cannot create the bag {self.path}: {exc}") from None
        self._last_checkpoint = time.monotonic()

    @property
    def topics(self) -> list[str]:
        """Names of the topics added so far."""
        return list(self._connections)

    def add_topic(self, spec: TopicSpec) -> None:
        """Register a topic; its type must be known (see `message_definition`)."""
        assert self._writer is not None
        msgdef = message_definition(spec.msgtype)
        self._connections[spec.name] = self._writer.add_connection(
            spec.name,
            spec.msgtype,
            msgdef=msgdef,
            rihs01=spec.type_description_hash or type_hash(spec.msgtype),
            serialization_format="cdr",
            offered_qos_profiles=list(spec.offered_qos),
        )

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        """Write one serialized message of a registered topic, as it came."""
        assert self._writer is not None
        self._writer.write(self._connections[topic], timestamp_ns, data)
        self.checkpoint_if_due()

    def checkpoint_if_due(self) -> None:
        """`checkpoint` when `checkpoint_period_s` has passed since the last one."""
        if time.monotonic() - self._last_checkpoint >= self.checkpoint_period_s:
            self.checkpoint()

    def checkpoint(self) -> None:
        """Put every message written so far into the file (complete MCAP chunks)."""
        self._last_checkpoint = time.monotonic()
        storage = self._writer.storage if self._writer is not None else None
        # rosbags (pinned 0.11.9) keeps the pending chunk in memory; close it early.
        if storage is None or not getattr(storage, "chunk", None) or not storage.chunk.msgs:
            return
        storage.close_chunk()
        storage.bio.flush()

    def close(self) -> None:
        """Write the summary, the footer and metadata.yaml: the bag is complete."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        writer.close()
        _jazzy_metadata(self.path / "metadata.yaml")


METADATA_ORDER = (
    "version",
    "storage_identifier",
    "duration",
    "starting_time",
    "message_count",
    "topics_with_message_count",
    "compression_format",
    "compression_mode",
    "relative_file_paths",
    "files",
    "custom_data",
    "ros_distro",
)


def _jazzy_metadata(metadata_path: Path, rename: dict[str, str] | None = None) -> None:
    """Rewrite rosbags' metadata.yaml as rosbag2 Jazzy writes it: its key order, the distro
    the bag was made on (rosbags names itself), a zero start time for an empty bag, no
    wrapped lines; `rename` maps file names."""
    doc = yaml.safe_load(metadata_path.read_text())["rosbag2_bagfile_information"]
    doc["ros_distro"] = ROS_DISTRO
    if not doc["message_count"]:
        doc["starting_time"]["nanoseconds_since_epoch"] = 0
        for f in doc["files"]:
            f["starting_time"]["nanoseconds_since_epoch"] = 0
    rename = rename or {}
    doc["relative_file_paths"] = [rename.get(p, p) for p in doc["relative_file_paths"]]
    for f in doc["files"]:
        f["path"] = rename.get(f["path"], f["path"])
    ordered = {k: doc[k] for k in METADATA_ORDER if k in doc}
    ordered.update({k: v for k, v in doc.items() if k not in ordered})
    tmp = metadata_path.with_suffix(".yaml.tmp")
    tmp.write_text(
        yaml.safe_dump({"rosbag2_bagfile_information": ordered}, sort_keys=False, width=10_000)
    )
    os.replace(tmp, metadata_path)


# ---------------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag as `bag_info` reports it."""

    name: str
    msgtype: str
    count: int
    type_description_hash: str
    offered_qos: tuple[Qos, ...]


@dataclass(frozen=True)
class BagInfo:
    """What `mstrack bag info` prints."""

    path: Path
    storage: str
    files: tuple[str, ...]
    message_count: int
    start_ns: int
    end_ns: int
    topics: tuple[TopicInfo, ...]

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9


def open_reader(path: Path) -> Reader:
    """An open rosbags Reader of the bag at `path` (BagError if it is not a readable bag;
    with an MCAP file there, the message says that `mstrack bag reindex` recovers it)."""
    path = Path(path)
    mcap = any(path.glob("*.mcap"))
    if not (path / "metadata.yaml").exists():
        hint = f"; if its recorder was killed, run `mstrack bag reindex {path}`" if mcap else ""
        if (path / "bag" / "metadata.yaml").exists():  # the folder of a `mstrack run --bag`
            hint = f"; the bag of the run in {path} is {path / 'bag'}"
        raise BagError(f"{path} is not a bag: it has no metadata.yaml{hint}")
    try:
        reader = Reader(path)
        reader.open()
    except ReaderError as exc:
        hint = (
            f"; if its recorder was killed or a file was cut short or its metadata.yaml "
            f"damaged, `mstrack bag reindex {path}` recovers every complete message (the old "
            "files are kept)"
            if mcap
            else ""
        )
        raise BagError(f"cannot read the bag {path}: {str(exc).rstrip('.')}{hint}") from None
    return reader


def _metadata(path: Path) -> dict[str, Any]:
    return yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def bag_info(path: Path) -> BagInfo:
    """Topics, types, counts, start and end of a bag."""
    reader = open_reader(path)
    meta = _metadata(Path(path))
    try:
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        topics = tuple(
            TopicInfo(
                c.topic, c.msgtype, counts[c.topic], c.digest, tuple(c.ext.offered_qos_profiles)
            )
            for c in sorted(reader.connections, key=lambda c: c.topic)
        )
        return BagInfo(
            Path(path),
            str(meta.get("storage_identifier", "")),
            tuple(meta.get("relative_file_paths", ())),
            reader.message_count,
            reader.start_time if reader.message_count else 0,
            reader.end_time if reader.message_count else 0,
            topics,
        )
    finally:
        reader.close()


def format_info(info: BagInfo) -> str:
    """`bag_info` as text, in the manner of `ros2 bag info`."""
    lines = [
        f"Files:             {', '.join(info.files)}",
        f"Storage id:        {info.storage}",
        f"Duration:          {info.duration_s:.3f}s",
        f"Start:             {info.start_ns / 1e9:.3f}",
        f"End:               {info.end_ns / 1e9:.3f}",
        f"Messages:          {info.message_count}",
        f"Topics:            {len(info.topics)}",
    ]
    width = max((len(t.name) for t in info.topics), default=0)
    type_width = max((len(t.msgtype) for t in info.topics), default=0)
    for t in info.topics:
        lines.append(f"  {t.name:<{width}}  {t.msgtype:<{type_width}}  {t.count:>8}")
    return "\n".join(lines)


def read_messages(path: Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """(topic, timestamp ns, decoded message) of a bag, in time order."""
    reader = open_reader(path)
    store = typestore()
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, timestamp, raw in reader.messages(connections=conns):
            yield conn.topic, timestamp, store.deserialize_cdr(raw, conn.msgtype)
    finally:
        reader.close()


# ---------------------------------------------------------------------------------- reindex
@dataclass
class _Recovered:
    schemas: dict[int, tuple[str, str]] = field(default_factory=dict)  # id -> (name, msgdef)
    # id -> (topic, schema id, offered QoS)
    channels: dict[int, tuple[str, int, list[Qos]]] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)
    complete: bool = False  # the file ends with a footer


class _MalformedRecordError(Exception):
    """A record whose content does not parse; the message says why."""


def _string(buf: memoryview, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    if pos + 4 + n > len(buf):
        raise _MalformedRecordError(f"a string of {n} bytes runs past the end of the record")
    return bytes(buf[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n


RECORD_NAMES = {0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk"}


def _scan_records(
    buf: memoryview, out: _Recovered, path: Path, offset: int, in_chunk: bool = False
) -> None:
    """Collect schemas, channels and messages of a sequence of MCAP records that starts at
    byte `offset` of the file `path`; stop at the first incomplete record (the end of a file
    whose writer was killed). BagError naming the file and the byte of a malformed record."""
    pos = 0
    while pos + 9 <= len(buf):
        op, length = struct.unpack_from("<BQ", buf, pos)
        start, end = pos + 9, pos + 9 + length
        if end > len(buf):
            return
        try:
            if _scan_record(op, buf[start:end], out, path, offset + start, in_chunk):
                return
        except (struct.error, UnicodeDecodeError, _MalformedRecordError) as exc:
            reason = "a string is not UTF-8" if isinstance(exc, UnicodeDecodeError) else exc
            if isinstance(exc, struct.error):
                reason = f"shorter than its fields: {length} bytes"
            raise BagError(
                f"{path}: the {RECORD_NAMES.get(op, 'MCAP')} record at byte {offset + pos} is "
                f"malformed ({reason}); the file cannot be reindexed"
            ) from None
        pos = end


def _scan_record(
    op: int, body: memoryview, out: _Recovered, path: Path, offset: int, in_chunk: bool
) -> bool:
    """Add one record (its content `body` starts at byte `offset`) to `out`; True at the
    footer."""
    if op == 0x03:  # schema
        (sid,) = struct.unpack_from("<H", body, 0)
        name, p = _string(body, 2)
        _encoding, p = _string(body, p)
        msgdef, _ = _string(body, p)
        out.schemas[sid] = (name, msgdef)
    elif op == 0x04:  # channel
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, p = _string(body, 4)
        if sid not in out.schemas:
            raise _MalformedRecordError(
                f"channel {cid} ({reprlib.repr(topic)}) names schema {sid}, which no earlier "
                "record defines; reindex needs each topic's message type"
            )
        _encoding, p = _string(body, p)
        (map_len,) = struct.unpack_from("<I", body, p)
        p += 4
        meta: dict[str, str] = {}
        stop = p + map_len
        while p < stop:
            key, p = _string(body, p)
            meta[key], p = _string(body, p)
        try:
            qos = parse_qos(meta.get("offered_qos_profiles", ""))
        except (ReaderError, LookupError, TypeError, ValueError, AttributeError) as exc:
            raise _MalformedRecordError(
                f"channel {cid}: offered_qos_profiles is not a list of QoS profiles: "
                f"{' '.join(str(exc).split())[:200]}"
            ) from None
        out.channels[cid] = (topic, sid, qos)
    elif op == 0x05:  # message
        cid, _seq, log_time, _publish_time = struct.unpack_from("<HIQQ", body, 0)
        if cid not in out.channels:
            raise _MalformedRecordError(f"its channel {cid} is defined by no earlier record")
        out.messages.append((cid, log_time, bytes(body[22:])))
    elif op == 0x06:  # chunk
        if in_chunk:
            raise _MalformedRecordError("a chunk inside a chunk")
        p = 8 + 8 + 8 + 4
        compression, p = _string(body, p)
        (size,) = struct.unpack_from("<Q", body, p)
        if compression:
            raise BagError(f"{path}: compressed chunks ({compression}) cannot be reindexed")
        if p + 8 + size > len(body):
            raise _MalformedRecordError(f"its {size} bytes of records run past its end")
        _scan_records(body[p + 8 : p + 8 + size], out, path, offset + p + 8, in_chunk=True)
    elif op == 0x02:  # footer
        out.complete = True
        return True
    return False


def _recover(path: Path) -> _Recovered:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BagError(f"{path}: cannot read it ({exc.strerror})") from None
    if not data.startswith(MCAP_MAGIC):
        raise BagError(f"{path} is not an MCAP file")
    out = _Recovered()
    _scan_records(memoryview(data)[len(MCAP_MAGIC) :], out, path, len(MCAP_MAGIC))
    return out


def reindex(path: Path) -> BagInfo:
    """Make a bag whose recorder died readable: recover every complete message of its MCAP
    files, write them into complete files and write metadata.yaml. A complete bag is left
    as it is. Returns the bag's info. On any failure the bag's files are as they were and
    the temporary folder is removed."""
    path = Path(path)
    files = sorted(path.glob("*.mcap"))
    if not path.is_dir() or not files:
        raise BagError(f"{path} is not a bag folder: it holds no .mcap file")
    if (path / "metadata.yaml").exists():
        try:
            return bag_info(path)
        except BagError:
            pass
    if not os.access(path, os.W_OK):
        raise BagError(f"{path} is not writable; reindex writes its files there")
    kept = [f.with_name(f.name + ".truncated") for f in files]
    for name in kept:
        if name.exists():
            raise BagError(
                f"{name} exists already (an earlier reindex?); move it away, then reindex again "
                "(nothing already recorded is overwritten)"
            )
    recovered = [_recover(f) for f in files]
    tmp = path / ".reindex"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write_recovered(tmp, recovered)
        _jazzy_metadata(tmp / "metadata.yaml", {f"{tmp.name}.mcap": files[0].name})
        _replace_files(path, files, kept, tmp)
    except (OSError, WriterError) as exc:
        raise BagError(f"{path}: cannot write the reindexed bag ({exc}); it is unchanged") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return bag_info(path)


def _write_recovered(tmp: Path, recovered: list[_Recovered]) -> None:
    """One complete bag in `tmp` with every recovered message, in time order per file."""
    writer = Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_custom_data("recorder", "mstrack")
    writer.open()
    conns: dict[str, Any] = {}
    for rec in recovered:
        by_channel = {}
        for cid, (topic, sid, qos) in rec.channels.items():
            if topic not in conns:
                msgtype, msgdef = rec.schemas[sid]
                try:
                    rihs01 = type_hash(msgtype)
                except BagError:
                    rihs01 = "RIHS01_" + "0" * 64  # unknown type: the hash cannot be computed
                conns[topic] = writer.add_connection(
                    topic, msgtype, msgdef=msgdef, rihs01=rihs01, offered_qos_profiles=qos
                )
            by_channel[cid] = conns[topic]
        for cid, log_time, raw in sorted(rec.messages, key=lambda m: m[1]):
            writer.write(by_channel[cid], log_time, raw)
    writer.close()


def _replace_files(path: Path, files: list[Path], kept: list[Path], tmp: Path) -> None:
    """Keep `files` as `kept` and put the complete file of `tmp` (named as the first) and its
    metadata.yaml in `path`; undo every rename if one fails."""
    done: list[tuple[Path, Path]] = []
    try:
        for old, new in [*zip(files, kept, strict=True), (tmp / f"{tmp.name}.mcap", files[0])]:
            old.rename(new)
            done.append((old, new))
        os.replace(tmp / "metadata.yaml", path / "metadata.yaml")
    except OSError:
        for old, new in reversed(done):
            new.rename(old)
        raise


def qos_yaml(qos: Qos) -> dict[str, Any]:
    """A Qos as the mapping metadata.yaml holds (for printing)."""
    return {
        "history": qos.history.name.lower(),
        "depth": qos.depth,
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
    }
