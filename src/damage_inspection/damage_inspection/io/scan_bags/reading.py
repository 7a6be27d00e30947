"""Bags to scans: one event stream that sees a bag as the cleaner node sees the replayed topics
(markers synthesised where a bag has none, ABORTED where it is cut, unreadable lines counted),
read whole (:func:`read_scan_lines`) or fed to a scan assembler (:func:`feed_bag_to_assembler`)."""

from __future__ import annotations

import os
import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from damage_inspection.clean.line_batches import LINE_BATCH_POINTS
from damage_inspection.clean.line_pool import LineCleaningPool, available_cores
from damage_inspection.clean.scan_assembly import AssembledScan, ScanAssembler, oversized_line
from damage_inspection.core import report
from damage_inspection.io.bagio import BagError, read_bag, resolve_type
from damage_inspection.io.messages import stamp_to_ns
from damage_inspection.io.pointcloud import MalformedCloudError, cloud_to_xyz
from damage_inspection.io.scan_bags.contract import (
    POINTCLOUD2,
    STATE_NAMES,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    TOPIC_TRUTH,
    default_scan_id,
)

# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------


@dataclass
class StatusMarker:
    """One ScanStatus, recorded or synthesised. ``state`` is "STARTED"/"COMPLETED"/"ABORTED"."""

    scan_id: str
    state: str
    lines_sent: int
    points_sent: int
    stamp_ns: int
    synthesised: bool = False


@dataclass
class _Stream:
    """Bag-level findings of one pass over a bag (filled while iterating)."""

    path: Path
    markers: list[StatusMarker] = field(default_factory=list)
    truth: report.DamageReportData | None = None
    truncated: bool = False
    error: str | None = None
    messages_read: int = 0
    line_messages: int = 0
    malformed: list[tuple[int, str]] = field(default_factory=list)
    frame_ids: Counter[str] = field(default_factory=Counter)
    warnings: list[str] = field(default_factory=list)
    synthesised: bool = False


def _header_ns(msg: Any) -> int | None:
    """The message's header stamp in ns (what the cleaner node reads), None if unreadable."""
    try:
        return stamp_to_ns(msg.header.stamp)
    except (AttributeError, TypeError, ValueError):
        return None


def _declared(msg: Any) -> int:
    try:
        return max(int(msg.width) * int(msg.height), 0)
    except (AttributeError, TypeError, ValueError):
        return 0


_U32 = struct.Struct("<I")
_STAMP_LEN = struct.Struct("<iII")  # stamp.sec, stamp.nanosec, len(frame_id)
_FIELD = struct.Struct("<IBxxxI")  # PointField offset, datatype, (padding), count
_SIZES = struct.Struct("<II")


def cloud_from_cdr(data: bytes) -> SimpleNamespace | None:
    """A ``sensor_msgs/PointCloud2`` from its little-endian CDR, as an object with the message's
    attributes (``data`` a uint8 view of ``data``, not a copy), or None when anything is not
    as expected: the caller then deserialises it with rclpy, which says what is wrong.

    Half the time of rclpy's, which builds a message object per field and copies the points.
    """
    buf = memoryview(data)
    end = len(buf)
    if end < 16 or buf[0] != 0 or buf[1] != 1:  # CDR, little endian
        return None
    try:
        # Offsets from the 4-byte encapsulation header, which CDR alignment is counted from.
        sec, nanosec, n = _STAMP_LEN.unpack_from(buf, 4)
        pos = 16 + n
        if n < 1 or pos > end or buf[pos - 1] != 0:
            return None
        frame_id = bytes(buf[16:pos - 1]).decode("utf-8")
        pos += -pos % 4
        height, width = _SIZES.unpack_from(buf, pos)
        (n_fields,) = _U32.unpack_from(buf, pos + 8)
        pos += 12
        fields = []
        for _ in range(n_fields):
            (n,) = _U32.unpack_from(buf, pos)
            stop = pos + 4 + n
            if n < 1 or stop > end or buf[stop - 1] != 0:
                return None
            name = bytes(buf[pos + 4:stop - 1]).decode("utf-8")
            pos = stop + (-stop % 4)
            offset, datatype, count = _FIELD.unpack_from(buf, pos)
            pos += 12
            fields.append(SimpleNamespace(name=name, offset=offset, datatype=datatype,
                                          count=count))
        is_bigendian = buf[pos]
        pos += 1 + (-(pos + 1) % 4)
        point_step, row_step = _SIZES.unpack_from(buf, pos)
        (n,) = _U32.unpack_from(buf, pos + 8)
        pos += 12
        if pos + n >= end or is_bigendian > 1 or buf[pos + n] > 1:
            return None  # (Fast-CDR takes only 0 and 1 for a bool)
        points = np.frombuffer(data, dtype=np.uint8, count=n, offset=pos)
        is_dense = bool(buf[pos + n])
    except (IndexError, UnicodeDecodeError, struct.error):
        return None
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec),
                               frame_id=frame_id),
        height=height, width=width, fields=fields, is_bigendian=bool(is_bigendian),
        point_step=point_step, row_step=row_step, data=points, is_dense=is_dense)


def _events(path: Path, stream: _Stream, scan_id: str | None) -> Iterator[tuple]:
    """The scan events a cleaner would see when this bag is replayed.

    Yields ``("start", scan_id)``, ``("line", points (N, 3) float32, declared, stamp_ns,
    header_stamp_ns)`` (the header's stamp None when unreadable),
    ``("malformed", reason, declared, stamp_ns)`` and ``("end", scan_id, state, lines_sent,
    points_sent)``. Raises BagError when the bag cannot be read at all.
    """
    from rclpy.serialization import deserialize_message

    reader = read_bag(path, strict=False, raw=True)
    default_id = scan_id or default_scan_id(path)
    classes: dict[str, Any] = {}
    recorded = False
    open_id: str | None = None  # the scan currently open (recorded or synthesised)
    lines = points = 0  # of the open scan
    last_ns = 0
    for topic, data, log_ns in reader:
        last_ns = log_ns
        type_name = reader.topic_types.get(topic, "")
        if topic not in (TOPIC_SCAN_LINES, TOPIC_SCAN_STATUS, TOPIC_TRUTH):
            continue
        if topic not in classes:
            try:
                classes[topic] = resolve_type(type_name)
            except (LookupError, ValueError) as exc:
                classes[topic] = None
                stream.warnings.append(f"{path}: topic {topic}: {exc}")
        cls = classes[topic]
        msg = None
        problem = ""
        if cls is None:
            problem = f"unknown type {type_name or '?'}"
        else:
            if topic == TOPIC_SCAN_LINES and type_name == POINTCLOUD2:
                msg = cloud_from_cdr(data)
            if msg is None:
                try:
                    msg = deserialize_message(data, cls)
                except Exception as exc:  # noqa: BLE001 - rclpy raises its own error types
                    problem = f"undecodable CDR ({type(exc).__name__})"
        if topic == TOPIC_SCAN_LINES:
            stream.line_messages += 1
            if not recorded and open_id is None:
                open_id = default_id
                stream.synthesised = True
                stream.markers.append(StatusMarker(open_id, "STARTED", 0, 0, log_ns, True))
                lines = points = 0
                yield ("start", open_id)
            lines += 1
            if msg is not None and type_name != POINTCLOUD2:
                problem = f"type {type_name}, not {POINTCLOUD2}"
            if msg is not None and not problem:
                declared = _declared(msg)
                problem = oversized_line(declared) or ""
            if msg is not None and not problem:
                try:
                    # The line cleaning counts the non-finite points: not counted twice.
                    xyz, _info = cloud_to_xyz(msg, count_nonfinite=False)
                except (MalformedCloudError, AttributeError, TypeError, ValueError) as exc:
                    problem = str(exc) if isinstance(exc, MalformedCloudError) else \
                        f"unreadable ({type(exc).__name__})"
                else:
                    points += declared
                    stream.frame_ids[str(msg.header.frame_id)] += 1
                    yield ("line", xyz, declared, log_ns, _header_ns(msg))
                    continue
            declared = _declared(msg) if msg is not None else 0
            points += declared
            stream.malformed.append((stream.line_messages - 1, problem))
            yield ("malformed", problem, declared, log_ns)
        elif topic == TOPIC_SCAN_STATUS:
            if msg is None or not hasattr(msg, "state"):
                stream.warnings.append(f"unreadable ScanStatus skipped ({problem or type_name})")
                continue
            state = STATE_NAMES.get(int(msg.state))
            if state is None:
                stream.warnings.append(f"ScanStatus with unknown state {msg.state} skipped")
                continue
            if not recorded and open_id is not None:
                # Markers begin in the middle of the bag: close the synthesised scan first.
                stream.markers.append(StatusMarker(open_id, "COMPLETED", lines, points,
                                                   log_ns, True))
                yield ("end", open_id, "COMPLETED", lines, points)
                open_id = None
            recorded = True
            marker = StatusMarker(str(msg.scan_id), state, int(msg.lines_sent),
                                  int(msg.points_sent), log_ns)
            stream.markers.append(marker)
            if state == "STARTED":
                open_id = marker.scan_id
                lines = points = 0
                yield ("start", marker.scan_id)
            else:
                open_id = None
                yield ("end", marker.scan_id, state, marker.lines_sent, marker.points_sent)
        else:
            if msg is not None and hasattr(msg, "ranges") and hasattr(msg, "part"):
                from damage_inspection.io.messages import report_from_msg

                stream.truth = report_from_msg(msg)
            else:
                stream.warnings.append(f"unreadable ground truth skipped ({problem})")
    stream.messages_read = reader.messages_read
    stream.truncated = reader.truncated
    stream.error = reader.error
    if reader.error:
        stream.warnings.append(reader.error)
    if len(stream.frame_ids) > 1:
        stream.warnings.append(f"lines in several frames: {dict(stream.frame_ids)}")
    if open_id is not None:
        if reader.error:
            # The bag ends inside a scan: the replayer ends it ABORTED, with what was sent.
            stream.markers.append(StatusMarker(open_id, "ABORTED", lines, points, last_ns, True))
            yield ("end", open_id, "ABORTED", lines, points)
        elif not recorded:
            stream.markers.append(StatusMarker(open_id, "COMPLETED", lines, points, last_ns,
                                               True))
            yield ("end", open_id, "COMPLETED", lines, points)


@dataclass
class ScanFromBag:
    """Everything a scan bag holds, read once (:func:`read_scan_lines`).

    Attributes
    ----------
    path : Path
    lines : list of (Ni, 3) float32 ndarray
        Readable laser lines in bag order, metres, the bag's frame (non-finite points kept).
    line_stamps_ns : (L,) int64
        Log time of each readable line.
    malformed : list of (int, str)
        Index among the line messages and reason of each line that could not be read.
    markers : list of StatusMarker
        Recorded markers, plus synthesised ones (``synthesised=True``): STARTED/COMPLETED for a
        bag without markers, ABORTED when the bag ends inside a scan because it is truncated.
    truth : report.DamageReportData or None
        The ``/ground_truth/damage_report`` message, if present.
    truncated : bool
        The file ended inside its data (reader in non-strict mode).
    error : str or None
        The reader's one-line reason for a truncated or corrupt file.
    warnings : list of str
    """

    path: Path
    lines: list[np.ndarray]
    line_stamps_ns: np.ndarray
    malformed: list[tuple[int, str]]
    markers: list[StatusMarker]
    truth: report.DamageReportData | None
    truncated: bool
    error: str | None
    messages_read: int
    warnings: list[str] = field(default_factory=list)

    @property
    def n_points(self) -> int:
        return int(sum(len(line) for line in self.lines))

    @property
    def scan_id(self) -> str:
        """The scan id of the first STARTED marker ("" when none)."""
        return next((m.scan_id for m in self.markers if m.state == "STARTED"), "")

    @property
    def complete(self) -> bool:
        """A recorded or synthesised COMPLETED arrived, no line was malformed or missing."""
        ends = [m for m in self.markers if m.state != "STARTED"]
        if not ends or ends[-1].state != "COMPLETED" or self.malformed:
            return False
        return sum(m.lines_sent for m in ends) == len(self.lines)

    def points(self) -> np.ndarray:
        """All points, (N, 3) float32, in bag order."""
        if not self.lines:
            return np.zeros((0, 3), dtype=np.float32)
        return np.concatenate(self.lines, axis=0)


def read_scan_lines(path: str | os.PathLike[str], scan_id: str | None = None) -> ScanFromBag:
    """Read a scan bag's lines, markers and ground truth (non-strict: a cut bag is salvaged).

    Parameters
    ----------
    path : path-like
        ``.mcap`` file or bag folder.
    scan_id : str, optional
        Scan id of synthesised markers (default: the bag's name).

    Raises
    ------
    BagError
        Missing file, not MCAP, no message at all, or a file damaged before its first message;
        the one-line message names the file.
    """
    path = Path(path)
    stream = _Stream(path)
    lines: list[np.ndarray] = []
    stamps: list[int] = []
    for ev in _events(path, stream, scan_id):
        if ev[0] == "line":
            lines.append(ev[1])
            stamps.append(ev[3])
    if stream.line_messages == 0:
        stream.warnings.append(f"{path}: no messages on {TOPIC_SCAN_LINES}")
    return ScanFromBag(path=path, lines=lines, line_stamps_ns=np.asarray(stamps, dtype=np.int64),
                       malformed=stream.malformed, markers=stream.markers, truth=stream.truth,
                       truncated=stream.truncated, error=stream.error,
                       messages_read=stream.messages_read, warnings=stream.warnings)


@dataclass
class BagFeedInfo:
    """Bag-level account of :func:`feed_bag_to_assembler`.

    ``scans`` lists every scan in the bag as ``(scan_id, lines_received, complete)``; the one
    returned is ``scans[chosen]``. ``synthesised_markers``: the bag had no ScanStatus.
    """

    path: Path
    scans: list[tuple[str, int, bool]]
    chosen: int
    markers: list[StatusMarker]
    truth: report.DamageReportData | None
    truncated: bool
    error: str | None
    synthesised_markers: bool
    messages_read: int
    first_line_ns: int | None
    last_line_ns: int | None
    warnings: list[str] = field(default_factory=list)


class _LineBatch:
    """Consecutive readable lines gathered for :meth:`ScanAssembler.add_lines`, in a float32
    buffer of about :data:`line_batches.LINE_BATCH_POINTS` points (reused, or a new one for each
    batch sent to a cleaning pool, which keeps it until its lines are back; a pool is given
    only to an assembler that cleans its lines)."""

    def __init__(self, assembler: ScanAssembler, pool: LineCleaningPool | None = None,
                 capacity: int | None = None) -> None:
        self.assembler = assembler
        self.pool = pool
        self._capacity = capacity or LINE_BATCH_POINTS
        self._buffer = np.empty((self._capacity, 3), dtype=np.float32)
        self._n = 0
        self._starts: list[int] = []
        self._declared: list[int] = []
        self._stamps: list[int | None] = []

    def add(self, points: np.ndarray, declared: int, stamp_ns: int | None = None) -> None:
        k = int(points.shape[0])
        if self._n + k > self._buffer.shape[0] or points.dtype != np.float32:
            self.flush()
            if k > self._buffer.shape[0] or points.dtype != np.float32:
                self._send(points, np.zeros(1, dtype=np.int64), np.array([declared]),
                           None if stamp_ns is None else np.array([stamp_ns]))
                return
        self._buffer[self._n:self._n + k] = points
        self._starts.append(self._n)
        self._declared.append(int(declared))
        self._stamps.append(stamp_ns)
        self._n += k

    def flush(self) -> None:
        """Hand the lines gathered so far on."""
        if self._starts:
            stamps = (None if any(t is None for t in self._stamps)
                      else np.array(self._stamps, dtype=np.int64))
            self._send(self._buffer[:self._n], np.array(self._starts),
                       np.array(self._declared), stamps)
            if self.pool is not None:
                self._buffer = np.empty((self._capacity, 3), dtype=np.float32)
        self._n = 0
        self._starts.clear()
        self._declared.clear()
        self._stamps.clear()

    def settle(self) -> None:
        """:meth:`flush`, then wait until every line sent is in the assembler (before any
        other event reaches it)."""
        self.flush()
        if self.pool is not None:
            self._add_cleaned(self.pool.drain())

    def _send(self, points: np.ndarray, starts: np.ndarray, declared: np.ndarray,
              stamps: np.ndarray | None) -> None:
        if self.pool is None:
            self.assembler.add_lines(points, starts, declared, stamps)
            return
        self._add_cleaned(self.pool.submit(points, starts, (points, starts, declared, stamps)))

    def _add_cleaned(self, done: list) -> None:
        for (points, starts, declared, stamps), keep, stats in done:
            self.assembler.add_lines(points, starts, declared, stamps, cleaned=(keep, stats))


#: A bag smaller than this is read and cleaned in one process (starting workers costs more).
POOL_MIN_BAG_BYTES = 4 * 1024 * 1024


def cleaning_workers(path: Path, workers: int | None) -> int:
    """How many processes clean a bag's lines: ``workers``, or when None the cores this process
    may use, for a bag of :data:`POOL_MIN_BAG_BYTES` and more (1 below)."""
    if workers is not None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        return workers
    try:
        size = sum(f.stat().st_size for f in path.rglob("*.mcap")) if path.is_dir() \
            else path.stat().st_size
    except OSError:
        return 1
    return available_cores() if size >= POOL_MIN_BAG_BYTES else 1


def feed_bag_to_assembler(
    path: str | os.PathLike[str],
    assembler: ScanAssembler | None = None,
    scan_id: str | None = None,
    workers: int | None = None,
) -> tuple[AssembledScan, BagFeedInfo]:
    """Drive a :class:`scan_assembly.ScanAssembler` with a bag, as the cleaner node is driven.

    The event sequence is the replayed one (module docstring): ``start`` at each STARTED
    (recorded or synthesised), ``add_line`` / ``add_malformed`` per line message, ``end`` at
    COMPLETED / ABORTED. Consecutive readable lines go in together
    (:meth:`ScanAssembler.add_lines`, batches of about :data:`line_batches.LINE_BATCH_POINTS`
    points), which counts and cleans them exactly as ``add_line`` one by one would. A scan is
    finished when its end marker arrives with every announced line in, else at the next
    STARTED or the end of the bag (lines recorded just after their
    end marker still count). A truncated bag ends its open scan ABORTED; a scan already
    COMPLETED before the cut stays complete (the cut is in ``info.warnings``).

    Parameters
    ----------
    path : path-like
    assembler : ScanAssembler, optional
        Default ``ScanAssembler()`` (per-line cleaning on).
    scan_id : str, optional
        Which scan to return when the bag holds several (default: the first with lines), and
        the id of synthesised markers.
    workers : int, optional
        Processes that clean the lines (:func:`cleaning_workers`; default: the cores, for a
        large bag). With more than one, lines are cleaned in worker processes while this one
        reads the next (``clean.line_pool``); the result is the same.

    Returns
    -------
    scan : AssembledScan
    info : BagFeedInfo

    Raises
    ------
    BagError
        Unreadable bag (see :func:`read_scan_lines`), or no scan in it (no line, no marker).
    """
    path = Path(path)
    assembler = assembler or ScanAssembler()
    n_workers = cleaning_workers(path, workers) if assembler.clean_lines else 1
    if n_workers > 1:
        with LineCleaningPool(n_workers, assembler.line_options) as pool:
            return _feed(path, assembler, scan_id, pool)
    return _feed(path, assembler, scan_id, None)


def _feed(path: Path, assembler: ScanAssembler, scan_id: str | None,
          pool: LineCleaningPool | None) -> tuple[AssembledScan, BagFeedInfo]:
    stream = _Stream(path)
    scans: list[AssembledScan] = []
    first = last = None
    pending = _LineBatch(assembler, pool)
    for ev in _events(path, stream, scan_id):
        kind = ev[0]
        if kind == "line":
            pending.add(ev[1], ev[2], ev[4])
            first = ev[3] if first is None else first
            last = ev[3]
            continue
        pending.settle()  # the lines so far go in before the event that follows them
        if kind == "start":
            previous = assembler.start(ev[1])
            if previous is not None:
                scans.append(previous)
        elif kind == "malformed":
            assembler.add_malformed(ev[1], ev[2])
        elif assembler.end(ev[1], ev[2], ev[3], ev[4]):
            scans.append(assembler.finish())
    pending.settle()
    if assembler.active:
        scans.append(assembler.finish("end of the bag"))
    if not scans:
        raise BagError(f"{path}: no scan in the bag (no message on {TOPIC_SCAN_LINES} or "
                       f"{TOPIC_SCAN_STATUS})")
    if scan_id is not None and any(s.scan_id == scan_id for s in scans):
        chosen = next(i for i, s in enumerate(scans) if s.scan_id == scan_id)
    else:
        chosen = next((i for i, s in enumerate(scans) if s.lines_received), 0)
    warnings = list(stream.warnings)
    if len(scans) > 1:
        warnings.append(f"bag holds {len(scans)} scans ({', '.join(s.scan_id for s in scans)});"
                        f" using {scans[chosen].scan_id!r}")
    info = BagFeedInfo(
        path=path, scans=[(s.scan_id, s.lines_received, s.complete) for s in scans],
        chosen=chosen, markers=stream.markers, truth=stream.truth, truncated=stream.truncated,
        error=stream.error, synthesised_markers=stream.synthesised,
        messages_read=stream.messages_read, first_line_ns=first, last_line_ns=last,
        warnings=warnings,
    )
    return scans[chosen], info


def bag_scan_ids(path: str | os.PathLike[str]) -> set[str]:
    """The scan ids a replay of the bag announces: its recorded STARTED markers, or the bag's
    name (the id synthesised markers get)."""
    reader = read_bag(path, [TOPIC_SCAN_STATUS], strict=False, skip_unknown=True)
    ids = {msg.scan_id for _, msg, _ in reader if getattr(msg, "state", None) == 0}
    return ids or {default_scan_id(Path(path))}
