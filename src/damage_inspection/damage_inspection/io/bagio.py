"""rosbag2-compatible MCAP bags: writing and reading ROS 2 messages without rosbag2_py.

What is written is what Jazzy's ``ros2 bag record -s mcap`` writes:

- MCAP profile ``ros2``; one schema per message type named ``pkg/msg/Type``, encoding
  ``ros2msg``, data = the *full* definition text as rosbag2's ``LocalMessageDefinitionSource``
  builds it (the type's ``.msg`` text, then for each dependency, depth first, sorted, each once:
  a newline, a line of 80 ``=``, ``MSG: pkg/Type`` and its text), so readers that decode from the
  schema alone (Foxglove, ``mcap_ros2``) work;
- message encoding ``cdr``, payload ``rclpy.serialization.serialize_message(msg)``;
- channel metadata ``offered_qos_profiles`` (YAML, metadata version 9 strings) and
  ``topic_type_hash`` (RIHS01 from ``share/<pkg>/msg/<Type>.json``).

A path ending in ``.mcap`` is a single file that stands on its own; any other path is a bag
folder (``<name>_0.mcap`` + ``metadata.yaml``).

Reading goes through the records in file order with ``mcap``'s ``StreamReader`` rather than the
summary index, so a bag cut short (a recorder killed, a copy interrupted) still yields every
message before the damage and says that it was truncated; the whole records at the front of the
chunk the cut went through, which ``mcap`` drops with it, are decompressed and read too.
rclpy (``rclpy.serialization``) and the message packages are imported lazily.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import re
import struct
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

__all__ = [
    "BagError",
    "BagReader",
    "BagSummary",
    "BagWriter",
    "TopicQos",
    "TopicSummary",
    "bag_summary",
    "message_definition",
    "read_bag",
    "resolve_type",
    "type_hash",
    "type_name_of",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
DEFAULT_CHUNK_SIZE = 768 * 1024  # rosbag2's MCAP default
_DELIMITER = "=" * 80 + "\n"
#: rmw's "infinite" duration as Jazzy's rosbag2 writes it into offered_qos_profiles.
_INFINITE = (9223372036, 854775807)


class BagError(ValueError):
    """A bag that cannot be read or written; the one-line message names the file."""


class _TruncatedError(Exception):
    pass


class _CorruptError(Exception):
    pass


# --------------------------------------------------------------------------------------------
# message types and their definitions
# --------------------------------------------------------------------------------------------


def type_name_of(msg_or_type: Any) -> str:
    """``"pkg/msg/Type"`` of an rclpy message instance or class."""
    cls = msg_or_type if isinstance(msg_or_type, type) else type(msg_or_type)
    parts = cls.__module__.split(".")
    if len(parts) < 2 or parts[1] not in ("msg", "srv", "action"):
        raise ValueError(f"{cls.__module__}.{cls.__name__} is not a ROS 2 message class")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


def _split_type(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3 and all(parts):
        return parts[0], parts[1], parts[2]
    raise ValueError(f"type name must be 'pkg/msg/Type' or 'pkg/Type', got {type_name!r}")


def resolve_type(type_name: str) -> type:
    """Import the message class for ``pkg/msg/Type`` (``rosidl_runtime_py`` is not on pip).

    Raises ``LookupError`` when it cannot be imported.
    """
    pkg, ns, name = _split_type(type_name)
    try:
        cls = getattr(importlib.import_module(f"{pkg}.{ns}"), name)
    except (ImportError, AttributeError) as exc:
        raise LookupError(f"message type {type_name} is not importable ({exc})") from None
    return cls


@cache
def _share_dir(pkg: str) -> Path:
    """``<prefix>/share/<pkg>``: through ament_index, else next to the Python package."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(pkg))
    except Exception:  # noqa: BLE001 - no AMENT_PREFIX_PATH, or not registered: try on
        pass
    candidates = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    try:
        spec = importlib.util.find_spec(pkg)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        # <prefix>/lib/pythonX.Y/site-packages/<pkg>/__init__.py (wheels, colcon installs)
        candidates.append(Path(spec.origin).resolve().parents[4])
    candidates.append(Path(sys.prefix))
    for prefix in candidates:
        if (prefix / "share" / pkg).is_dir():
            return prefix / "share" / pkg
    raise LookupError(f"no share/{pkg} directory found (AMENT_PREFIX_PATH, {sys.prefix})")


# rosbag2's MSG_FIELD_TYPE_REGEX: the first word of each line is a field type.
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string"}  # fmt: skip


def _msg_text(type_name: str) -> str:
    pkg, ns, name = _split_type(type_name)
    path = _share_dir(pkg) / ns / f"{name}.msg"
    try:
        return path.read_text(encoding="utf-8")
    except OSError:
        raise LookupError(f"no definition {path} for {type_name}") from None


def _msg_dependencies(text: str, pkg: str) -> list[str]:
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        word = match.group(1)
        if word in _PRIMITIVES:
            continue
        deps.add(word if "/" in word else f"{pkg}/{word}")
    return sorted(deps)


@cache
def message_definition(type_name: str) -> str:
    """The full ``ros2msg`` definition of ``pkg/msg/Type`` exactly as rosbag2 (Jazzy) stores it.

    Raises ``LookupError`` when a ``.msg`` file is missing.
    """
    seen: set[str] = set()

    def expand(name: str, depth: int) -> str:
        if depth <= 0:
            raise LookupError(f"definition of {type_name} nests too deep")
        text = _msg_text(name)
        out = text
        for dep in _msg_dependencies(text, _split_type(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + _DELIMITER + f"MSG: {dep}\n" + expand(dep, depth - 1)
        return out

    return expand(type_name, 50)


@cache
def type_hash(type_name: str) -> str:
    """The RIHS01 hash of ``pkg/msg/Type`` from its ``.json`` type description ("" if none)."""
    pkg, ns, name = _split_type(type_name)
    try:
        doc = json.loads((_share_dir(pkg) / ns / f"{name}.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, LookupError):
        return ""
    full = f"{pkg}/{ns}/{name}"
    for entry in doc.get("type_hashes", []):
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""


# --------------------------------------------------------------------------------------------
# QoS
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicQos:
    """The offered QoS recorded for a topic (what ``ros2 bag play`` will offer again).

    ``reliability`` in {"reliable", "best_effort"}, ``durability`` in {"volatile",
    "transient_local"}, ``history`` in {"keep_last", "keep_all"}, ``depth`` >= 0.
    """

    reliability: str = "reliable"
    durability: str = "volatile"
    history: str = "keep_last"
    depth: int = 10

    def __post_init__(self) -> None:
        if self.reliability not in ("reliable", "best_effort"):
            raise ValueError(f"reliability must be reliable/best_effort, got {self.reliability}")
        if self.durability not in ("volatile", "transient_local"):
            raise ValueError(f"durability must be volatile/transient_local, got {self.durability}")
        if self.history not in ("keep_last", "keep_all"):
            raise ValueError(f"history must be keep_last/keep_all, got {self.history}")
        if self.depth < 0:
            raise ValueError(f"depth must be >= 0, got {self.depth}")

    def to_yaml(self) -> str:
        """One-profile ``offered_qos_profiles`` text as yaml-cpp's ``YAML::Dump`` writes it."""
        sec, nsec = _INFINITE

        def duration(key: str) -> str:
            return f"  {key}:\n    sec: {sec}\n    nsec: {nsec}\n"

        return (
            f"- history: {self.history}\n  depth: {self.depth}\n"
            f"  reliability: {self.reliability}\n  durability: {self.durability}\n"
            + duration("deadline") + duration("lifespan")
            + "  liveliness: automatic\n" + duration("liveliness_lease_duration")
            + "  avoid_ros_namespace_conventions: false"
        )  # fmt: skip


#: Messages up to this size are written without trailing alignment padding (the line clouds,
#: larger, end on their last field).
_TRIM_MAX_BYTES = 1 << 16


def trim_trailing_padding(msg: Any, data: bytes) -> bytes:
    """``data`` (``msg`` serialised) without the alignment padding Fast CDR leaves after a
    message's last field (4 uninitialised bytes after an empty ``float64[]`` at the end).

    Readers that check a message's length against its fields (``rosbags``) reject those bytes;
    the shortest prefix that still deserialises to ``msg`` is what the message holds.
    """
    from rclpy.serialization import deserialize_message

    best = data
    # Whole 4-byte words only: a CDR stream is padded to 4 by every writer and reader.
    for size in range((len(data) - 1) // 4 * 4, max(3, len(data) - 8), -4):
        try:
            same = deserialize_message(data[:size], type(msg)) == msg
        except Exception:  # noqa: BLE001 - a cut into a field: that prefix is too short
            break
        if not same:
            break
        best = data[:size]
    return best


#: The QoS of the external contract's topics (docs/CONTRACT.md, Topics); others get TopicQos().
DEFAULT_QOS: dict[str, TopicQos] = {
    "/aacmm/scan_lines": TopicQos(history="keep_all", depth=0),
    "/aacmm/scan_status": TopicQos(durability="transient_local"),
    "/inspection/damage_report": TopicQos(durability="transient_local", depth=10),
    "/inspection/damage_markers": TopicQos(durability="transient_local", depth=1),
}


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


@dataclass
class _TopicState:
    channel_id: int
    type_name: str
    qos: TopicQos
    count: int = 0


class BagWriter:
    """Write ROS 2 messages to a rosbag2-compatible MCAP file or bag folder.

    Use as a context manager; the file is finished (summary, index) on exit, also after an
    exception, so what was written stays readable.

    Parameters
    ----------
    path : path-like
        ``*.mcap``: a single file. Otherwise a bag folder holding ``<name>_0.mcap`` and
        ``metadata.yaml`` (created; an existing folder's bag files are replaced).
    compression : {"zstd", "lz4", "none"}
        Chunk compression (rosbag2's MCAP default is zstd).
    chunk_size : int
        Bytes per chunk, > 0.
    qos : dict of topic to TopicQos, optional
        Offered QoS to record per topic; the default is ``DEFAULT_QOS`` then ``TopicQos()``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        compression: str = "zstd",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        qos: dict[str, TopicQos] | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                 "none": CompressionType.NONE}  # fmt: skip
        if compression not in kinds:
            raise ValueError(f"compression must be one of {sorted(kinds)}, got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        self.path = Path(path)
        self._folder: Path | None = None
        if self.path.suffix == ".mcap":
            self.file = self.path
        else:
            self._folder = self.path
            self._folder.mkdir(parents=True, exist_ok=True)
            for old in [*self._folder.glob("*.mcap"), self._folder / "metadata.yaml"]:
                old.unlink(missing_ok=True)
            self.file = self._folder / f"{self._folder.name}_0.mcap"
        self._qos = {**DEFAULT_QOS, **(qos or {})}
        try:
            self._stream = open(self.file, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise BagError(f"{self.file}: cannot write ({exc.strerror or exc})") from None
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile="ros2", library="damage_inspection.io.bagio")
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _TopicState] = {}
        self.message_count = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._closed = False

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_topic(self, topic: str, msg_type: type | str, qos: TopicQos | None = None) -> None:
        """Register ``topic`` with its type (done by ``write`` on first use otherwise)."""
        type_name = msg_type if isinstance(msg_type, str) else type_name_of(msg_type)
        _split_type(type_name)
        if topic in self._topics:
            if self._topics[topic].type_name != type_name:
                raise ValueError(
                    f"topic {topic} already has type {self._topics[topic].type_name}, "
                    f"not {type_name}"
                )
            return
        if not topic.startswith("/"):
            raise ValueError(f"topic must be an absolute name starting with '/', got {topic!r}")
        if type_name not in self._schemas:
            try:
                text = message_definition(type_name)
            except LookupError as exc:
                raise BagError(f"{self.file}: cannot record {type_name}: {exc}") from None
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=text.encode("utf-8")
            )
        chosen = qos or self._qos.get(topic, TopicQos())
        channel_id = self._writer.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": chosen.to_yaml(),
                      "topic_type_hash": type_hash(type_name)},
        )  # fmt: skip
        self._topics[topic] = _TopicState(channel_id, type_name, chosen)

    def write(self, topic: str, msg: Any, stamp_ns: int, publish_ns: int | None = None) -> None:
        """Serialise ``msg`` (CDR) and append it with log time ``stamp_ns`` (ns since epoch)."""
        from rclpy.serialization import serialize_message

        data = serialize_message(msg)
        if len(data) <= _TRIM_MAX_BYTES:
            data = trim_trailing_padding(msg, data)
        self.write_serialized(topic, type_name_of(msg), data, stamp_ns, publish_ns)

    def write_serialized(
        self,
        topic: str,
        type_name: str,
        data: bytes,
        stamp_ns: int,
        publish_ns: int | None = None,
    ) -> None:
        """Append an already CDR-serialised message of ``type_name``."""
        if self._closed:
            raise ValueError(f"{self.file}: writer is closed")
        stamp_ns = int(stamp_ns)
        if stamp_ns < 0:
            raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
        self.add_topic(topic, type_name)
        state = self._topics[topic]
        self._writer.add_message(
            channel_id=state.channel_id,
            log_time=stamp_ns,
            data=bytes(data),
            publish_time=stamp_ns if publish_ns is None else int(publish_ns),
            sequence=state.count,
        )
        state.count += 1
        self.message_count += 1
        self.start_ns = stamp_ns if self.start_ns is None else min(self.start_ns, stamp_ns)
        self.end_ns = stamp_ns if self.end_ns is None else max(self.end_ns, stamp_ns)

    def close(self) -> None:
        """Finish the MCAP file (summary and index) and, for a folder, write metadata.yaml."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()
        if self._folder is not None:
            self._write_metadata()

    def _write_metadata(self) -> None:
        import yaml

        start = self.start_ns or 0
        duration = (self.end_ns or 0) - start
        topics = [
            {"topic_metadata": {"name": t, "type": s.type_name, "serialization_format": "cdr",
                                "offered_qos_profiles": s.qos.to_yaml(),
                                "type_description_hash": type_hash(s.type_name)},
             "message_count": s.count}
            for t, s in self._topics.items()
        ]  # fmt: skip
        info = {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": topics,
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.file.name],
            "files": [{"path": self.file.name,
                       "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration},
                       "message_count": self.message_count}],
            "custom_data": None,
            "ros_distro": "jazzy",
        }  # fmt: skip
        folder = self._folder if self._folder is not None else self.path
        text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
        (folder / "metadata.yaml").write_text(text, encoding="utf-8")


# --------------------------------------------------------------------------------------------
# reading: mcap's StreamReader, plus the front of a chunk that a truncation cut through
# --------------------------------------------------------------------------------------------


@dataclass
class _FileState:
    """The ``mcap.records`` Schema and Channel records of one file read so far, by id."""

    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _sort_out(records: Iterable[Any], st: _FileState) -> Iterator[Any]:
    """Keep schemas and channels in ``st``; yield the messages."""
    from mcap.records import Channel, Message, Schema

    for rec in records:
        if isinstance(rec, Message):
            yield rec
        elif isinstance(rec, Channel):
            st.channels[rec.id] = rec
        elif isinstance(rec, Schema):
            st.schemas[rec.id] = rec


def _salvage_chunk(path: Path, offset: int) -> list[Any]:
    """The records wholly inside the front of the cut Chunk record at byte ``offset``.

    mcap's readers drop a record the file ends inside; for a chunk (768 KiB by rosbag2's
    default: all of a small bag) that loses every message in it, though zstd and lz4 decode
    the front of a cut stream. Returns [] when the record at ``offset`` is not a chunk.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import EndOfFile
    from mcap.opcode import Opcode
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    with open(path, "rb") as f:
        f.seek(offset)
        stream = ReadDataStream(f)
        try:
            if stream.read1() != Opcode.CHUNK:
                return []
            stream.read8()
            cut = Chunk.read(stream)  # its data is what the file holds of it
        except (EndOfFile, struct.error, UnicodeDecodeError):
            return []
    try:
        if cut.compression == "zstd":
            import zstandard

            plain = zstandard.ZstdDecompressor().decompressobj().decompress(cut.data)
        elif cut.compression == "lz4":
            import lz4.frame

            plain = lz4.frame.LZ4FrameDecompressor().decompress(cut.data)
        else:
            plain = cut.data if cut.compression == "" else b""
    except Exception:  # noqa: BLE001 - zstd/lz4 errors: the cut is inside the frame header
        return []
    # Keep the whole records only: a record's 9-byte header is opcode (u8) and length (u64).
    pos = 0
    while pos + 9 <= len(plain):
        (length,) = struct.unpack_from("<Q", plain, pos + 1)
        if pos + 9 + length > len(plain):
            break
        pos += 9 + length
    whole = Chunk(compression="", data=plain[:pos], message_start_time=0, message_end_time=0,
                  uncompressed_crc=0, uncompressed_size=pos)  # fmt: skip
    try:
        return breakup_chunk(whole)
    except (EndOfFile, struct.error, UnicodeDecodeError):
        return []


def _scan_mcap(path: Path, st: _FileState) -> Iterator[Any]:
    """Yield the file's ``mcap.records.Message`` records in file order; ``st`` gets the rest.

    Raises ``BagError`` (unreadable, empty, not MCAP), ``_TruncatedError`` (after yielding what
    could be salvaged) or ``_CorruptError``.
    """
    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.records import Chunk, DataEnd, Footer
    from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, generator-safe
    except OSError as exc:
        raise BagError(f"{path}: cannot read ({exc.strerror or exc})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise BagError(f"{path}: empty file (0 bytes), not an MCAP bag")
        # emit_chunks: a chunk that does not decode is then told apart from a cut file;
        # validate_crcs: the data section CRC (DataEnd), where one was written.
        records = StreamReader(f, emit_chunks=True, validate_crcs=True).records
        end = len(MCAP_MAGIC)  # where the last record read whole ends: the next one starts
        while True:
            start = end
            try:
                record = next(records)
            except InvalidMagic:
                raise BagError(f"{path}: not an MCAP file (bad magic bytes)") from None
            except (EndOfFile, struct.error, UnicodeDecodeError) as exc:
                # mcap reads a field the file ends inside short (EndOfFile, struct.error, a cut
                # UTF-8 string); a short read anywhere else is an inconsistent record.
                if f.tell() < size:
                    raise _CorruptError(f"bad record at byte {start} ({_one_line(exc)})") from None
                if size < len(MCAP_MAGIC):
                    f.seek(0)
                    if not MCAP_MAGIC.startswith(f.read()):
                        raise BagError(f"{path}: not an MCAP file (bad magic bytes)") from None
                    raise _TruncatedError("inside the magic bytes") from None
                yield from _sort_out(_salvage_chunk(path, start), st)
                raise _TruncatedError(f"at byte {size} inside the record starting at byte "
                                      f"{start}") from None  # fmt: skip
            except CRCValidationError:
                raise _CorruptError("data section CRC mismatch") from None
            except McapError as exc:  # e.g. a record length over mcap's 4 GiB limit
                raise _CorruptError(f"bad record at byte {start} ({_one_line(exc)})") from None
            except StopIteration:  # past the Footer: not reached, Footer returns below
                return
            end = f.tell()
            if isinstance(record, Chunk):
                if record.compression not in ("", "zstd", "lz4"):
                    raise _CorruptError(f"unknown chunk compression {record.compression!r} "
                                        f"(chunk at byte {start})")  # fmt: skip
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except CRCValidationError:
                    raise _CorruptError(f"chunk CRC mismatch (chunk at byte {start})") from None
                except Exception as exc:  # noqa: BLE001 - zstd/lz4/short-record errors
                    raise _CorruptError(f"chunk at byte {start} does not decode "
                                        f"({_one_line(exc)})") from None  # fmt: skip
                yield from _sort_out(inner, st)
            elif isinstance(record, (DataEnd, Footer)):
                return  # the summary section only repeats what was read
            else:
                yield from _sort_out((record,), st)


def _bag_files(path: Path) -> list[Path]:
    if path.is_dir():
        meta = path / "metadata.yaml"
        if meta.is_file():
            import yaml

            try:
                info = yaml.safe_load(meta.read_text(encoding="utf-8"))
                names = info["rosbag2_bagfile_information"]["relative_file_paths"]
            except Exception as exc:  # noqa: BLE001 - any YAML/shape error is a bad bag
                raise BagError(f"{meta}: unreadable metadata.yaml ({exc})") from None
            files = [path / n for n in names]
            for f in files:
                if not f.is_file():
                    raise BagError(f"{path}: metadata.yaml lists {f.name}, which is missing")
            if files:
                return files
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise BagError(f"{path}: bag folder holds no .mcap file")
        return files
    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    return [path]


#: The class of a channel whose messages are skipped (``skip_unknown``).
_SKIPPED = object()


class BagReader:
    """Iterate ``(topic, msg, stamp_ns)`` over a bag in file order (see ``read_bag``).

    After (or during) iteration: ``truncated`` (a file ended inside the data), ``error`` (the
    one-line reason for a truncated or corrupt file, else None), ``messages_read`` (yielded),
    ``messages_seen`` (all topics), ``warnings`` and ``topic_types`` (topic -> type name).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        topics: Iterable[str] | None = None,
        *,
        strict: bool = True,
        raw: bool = False,
        skip_unknown: bool = False,
    ) -> None:
        self.path = Path(path)
        self.topics = None if topics is None else set(topics)
        self.strict = strict
        self.raw = raw
        self.skip_unknown = skip_unknown
        self.files = _bag_files(self.path)
        self._reset()

    def _reset(self) -> None:
        self.truncated = False
        self.error: str | None = None
        self.messages_read = 0
        self.messages_seen = 0
        self.warnings: list[str] = []
        self.topic_types: dict[str, str] = {}

    def __iter__(self) -> Iterator[tuple[str, Any, int]]:
        self._reset()
        for file in self.files:
            st = _FileState()
            classes: dict[int, Any] = {}
            try:
                for message in _scan_mcap(file, st):
                    cid, log, data = message.channel_id, message.log_time, message.data
                    self.messages_seen += 1
                    channel = st.channels.get(cid)
                    if channel is None:
                        raise _CorruptError(f"message on unknown channel {cid}")
                    if self.topics is not None and channel.topic not in self.topics:
                        continue
                    if cid not in classes:
                        classes[cid] = self._channel_class(file, st, channel)
                    if classes[cid] is _SKIPPED:
                        continue
                    if self.raw:
                        yield channel.topic, data, log
                    else:
                        yield channel.topic, self._deserialize(file, data, classes[cid],
                                                               channel), log  # fmt: skip
                    self.messages_read += 1
            except _TruncatedError as exc:
                self.truncated = True
                self._damaged(f"{file}: truncated {exc}")
            except _CorruptError as exc:
                self._damaged(f"{file}: corrupt: {exc}")
        if self.messages_seen == 0:
            raise BagError(f"{self.path}: bag holds no messages")

    def _damaged(self, reason: str) -> None:
        self.error = f"{reason}; {self.messages_read} message(s) read before it"
        self.warnings.append(self.error)
        if self.strict or self.messages_seen == 0:
            raise BagError(self.error)

    def _channel_class(self, file: Path, st: _FileState, channel: Any) -> Any:
        schema = st.schemas.get(channel.schema_id)
        if schema is None:
            raise BagError(f"{file}: topic {channel.topic} has no schema")
        if channel.message_encoding != "cdr":
            raise BagError(f"{file}: topic {channel.topic} has message encoding "
                           f"{channel.message_encoding!r}, only 'cdr' is supported")  # fmt: skip
        self.topic_types[channel.topic] = schema.name
        if self.raw:
            return None
        try:
            return resolve_type(schema.name)
        except (LookupError, ValueError) as exc:
            reason = f"{file}: topic {channel.topic}: unknown schema: {exc}"
            if not self.skip_unknown:
                raise BagError(reason) from None
            self.warnings.append(f"{reason}; its messages skipped")
            return _SKIPPED

    @staticmethod
    def _deserialize(file: Path, data: bytes, cls: Any, channel: Any) -> Any:
        from rclpy.serialization import deserialize_message

        try:
            return deserialize_message(data, cls)
        except Exception as exc:  # noqa: BLE001 - rclpy raises its own error types
            raise BagError(f"{file}: corrupt message on {channel.topic} ({exc})") from None


def read_bag(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    *,
    strict: bool = True,
    raw: bool = False,
    skip_unknown: bool = False,
) -> BagReader:
    """Read a rosbag2 MCAP bag: a single ``.mcap`` file or a bag folder.

    Parameters
    ----------
    path : path-like
        ``.mcap`` file, or a folder with ``metadata.yaml`` (its ``relative_file_paths`` in order)
        or, without one, its ``*.mcap`` files in name order.
    topics : iterable of str, optional
        Only these topics (default: all).
    strict : bool
        True: a truncated or corrupt file raises ``BagError`` *after* every message before the
        damage was yielded. False: iteration stops there and ``reader.truncated`` /
        ``reader.error`` say so.
    raw : bool
        Yield the CDR bytes instead of deserialised messages (``rclpy`` publishers accept
        them); types are in ``reader.topic_types``.
    skip_unknown : bool
        Skip the messages of a topic whose type cannot be imported, with a warning in
        ``reader.warnings``, instead of raising ``BagError``.

    Returns
    -------
    BagReader
        Iterable of ``(topic, msg, stamp_ns)`` in file order (rosbag2 writes in arrival
        order); ``stamp_ns`` is the MCAP log time in ns.

    Raises
    ------
    BagError
        Missing file or folder, not MCAP, empty bag (no messages), unknown schema (a type
        that cannot be imported; unless ``skip_unknown``), non-CDR encoding,
        truncated/corrupt file (strict); the message names the file.
    """
    return BagReader(path, topics, strict=strict, raw=raw, skip_unknown=skip_unknown)


@dataclass
class TopicSummary:
    """One topic of a bag: type name, message count, first and last log times (ns)."""

    type_name: str
    count: int = 0
    start_ns: int | None = None
    end_ns: int | None = None


@dataclass
class BagSummary:
    """What a bag holds. ``start_ns``/``end_ns`` are log times in ns; None when empty."""

    path: Path
    files: list[Path]
    topics: dict[str, TopicSummary]
    message_count: int
    start_ns: int | None
    end_ns: int | None
    truncated: bool = False
    error: str | None = None

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9


def bag_summary(path: str | os.PathLike[str]) -> BagSummary:
    """Topics, types, counts and time span of a bag, from a full scan of its records.

    No message is deserialised. A truncated or corrupt file is summarised up to the damage
    with ``truncated``/``error`` set; a bag with no messages raises ``BagError``.
    """
    reader = BagReader(path, strict=False, raw=True)
    topics: dict[str, TopicSummary] = {}
    start = end = None
    count = 0
    for topic, _data, stamp in reader:
        t = topics.get(topic)
        if t is None:
            t = topics[topic] = TopicSummary(reader.topic_types.get(topic, ""))
        t.count += 1
        t.start_ns = stamp if t.start_ns is None else min(t.start_ns, stamp)
        t.end_ns = stamp if t.end_ns is None else max(t.end_ns, stamp)
        count += 1
        start = stamp if start is None else min(start, stamp)
        end = stamp if end is None else max(end, stamp)
    return BagSummary(reader.path, reader.files, topics, count, start, end, reader.truncated,
                      reader.error)  # fmt: skip
