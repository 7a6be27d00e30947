"""Reading a bag in file order with ``mcap``'s ``StreamReader``, plus the front of a chunk that
a truncation cut through; the bag's summary (topics, counts, time span)."""

from __future__ import annotations

import os
import struct
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from damage_inspection.io.bagio.definitions import resolve_type
from damage_inspection.io.bagio.errors import BagError

MCAP_MAGIC = b"\x89MCAP0\r\n"


class _TruncatedError(Exception):
    pass


class _CorruptError(Exception):
    pass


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


#: Chunks decompressed ahead of the one being read, in threads (zstd and zlib's CRC release
#: the GIL): decompressing is most of a bag's reading time, and the reader's caller (parsing
#: the lines, cleaning them) runs meanwhile.
PREFETCH_CHUNKS = 4
#: Threads decompressing chunks.
DECOMPRESS_THREADS = 2


def _decoded_chunk(record: Any, start: int) -> list[Any]:
    """The records of one Chunk record (at byte ``start``), its CRC checked."""
    from mcap.stream_reader import CRCValidationError, breakup_chunk

    if record.compression not in ("", "zstd", "lz4"):
        raise _CorruptError(f"unknown chunk compression {record.compression!r} "
                            f"(chunk at byte {start})")  # fmt: skip
    try:
        return breakup_chunk(record, validate_crc=True)
    except CRCValidationError:
        raise _CorruptError(f"chunk CRC mismatch (chunk at byte {start})") from None
    except Exception as exc:  # noqa: BLE001 - zstd/lz4/short-record errors
        raise _CorruptError(f"chunk at byte {start} does not decode "
                            f"({_one_line(exc)})") from None  # fmt: skip


def _scan_mcap(path: Path, st: _FileState) -> Iterator[Any]:
    """Yield the file's ``mcap.records.Message`` records in file order; ``st`` gets the rest.

    Chunks are decompressed up to :data:`PREFETCH_CHUNKS` ahead, in threads; what is yielded,
    and where an error is raised, is what reading them one by one gives.

    Raises ``BagError`` (unreadable, empty, not MCAP), ``_TruncatedError`` (after yielding what
    could be salvaged) or ``_CorruptError``.
    """
    from concurrent.futures import Future, ThreadPoolExecutor

    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, generator-safe
    except OSError as exc:
        raise BagError(f"{path}: cannot read ({exc.strerror or exc})") from None
    pool = ThreadPoolExecutor(max_workers=DECOMPRESS_THREADS,
                              thread_name_prefix="bag-decompress")
    ahead: deque[tuple[Any, ...] | Future] = deque()  # records, or chunks being decoded

    def drain(keep: int) -> Iterator[Any]:
        while len(ahead) > keep:
            item = ahead.popleft()
            yield from _sort_out(item.result() if isinstance(item, Future) else item, st)

    try:
        with f:
            items = _records(path, f)
            while True:
                try:
                    item = next(items, None)
                except (BagError, _CorruptError, _TruncatedError):
                    yield from drain(0)  # what lies before the fault in the file comes first
                    raise
                if item is None:
                    break
                if isinstance(item, _Salvage):
                    yield from drain(0)
                    yield from _sort_out(_salvage_chunk(path, item.start), st)
                    raise _TruncatedError(item.reason)
                record, start = item
                if start is None:
                    ahead.append((record,))
                else:
                    ahead.append(pool.submit(_decoded_chunk, record, start))
                yield from drain(PREFETCH_CHUNKS)
            yield from drain(0)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # chunks a stopped reader never needs


@dataclass(frozen=True)
class _Salvage:
    """The file ends inside the record at byte ``start``: what is whole at its front is read,
    then the file is truncated (``reason``)."""

    start: int
    reason: str


def _records(path: Path, f: Any) -> Iterator[tuple[Any, int | None] | _Salvage]:
    """The file's top-level records in order, as ``(record, None)``, or ``(chunk, start)``
    for a Chunk record still to decode; a :class:`_Salvage` last when the file is cut.

    Raises ``BagError`` (empty, not MCAP) or ``_CorruptError``.
    """
    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.records import Chunk, DataEnd, Footer
    from mcap.stream_reader import CRCValidationError, StreamReader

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
            yield _Salvage(start, f"at byte {size} inside the record starting at byte "
                                  f"{start}")  # fmt: skip
            return
        except CRCValidationError:
            raise _CorruptError("data section CRC mismatch") from None
        except McapError as exc:  # e.g. a record length over mcap's 4 GiB limit
            raise _CorruptError(f"bad record at byte {start} ({_one_line(exc)})") from None
        except StopIteration:  # past the Footer: not reached, Footer returns below
            return
        end = f.tell()
        if isinstance(record, Chunk):
            yield record, start
        elif isinstance(record, (DataEnd, Footer)):
            return  # the summary section only repeats what was read
        else:
            yield record, None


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
