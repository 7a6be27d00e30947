"""Scan bags: simulated scans and point files to rosbag2 MCAP, and scan bags back to lines.

A scan bag holds what the scanner driver would publish (docs/CONTRACT.md, Scan bags):

- ``/aacmm/scan_status`` ``ScanStatus`` STARTED (``lines_sent = points_sent = 0``);
- ``/aacmm/scan_lines`` one ``sensor_msgs/PointCloud2`` per laser line (fields x y z FLOAT32,
  frame ``aacmm_base``, metres), header stamp = log time = the line's time at the scanner's
  line rate;
- ``/aacmm/scan_status`` COMPLETED with the lines and points written;
- for simulated scans, ``/ground_truth/damage_report`` (``DamageReport``, detector
  ``"ground_truth"``) and ``<bag stem>.truth.json`` beside the bag (REPORT.json layout plus a
  ``simulation`` key with every parameter of the simulation, millimetres and degrees).

Reading (:func:`read_scan_lines`, :func:`feed_bag_to_assembler`) goes through one event stream
that sees the bag as the cleaner node sees the replayed topics: a bag without ScanStatus markers
gets STARTED before its first line and COMPLETED after its last (as ``scan_replayer`` does), a
truncated or corrupt bag ends its open scan with ABORTED, and a line message that cannot be read
is counted with its reason, not fatal. Messages are deserialised one at a time (streaming);
laser lines straight from their CDR (:func:`_cloud_from_cdr`, rclpy when that declines).

ROS message packages are imported lazily; the module itself imports no rclpy.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from damage_inspection.clean.lines import LINE_BATCH_POINTS
from damage_inspection.clean.scan_assembly import AssembledScan, ScanAssembler, oversized_line
from damage_inspection.core import report
from damage_inspection.io.bagio import BagError, BagWriter, read_bag, resolve_type
from damage_inspection.io.messages import stamp_to_ns
from damage_inspection.io.pointcloud import MalformedCloudError, cloud_to_xyz
from damage_inspection.io.pointfiles import group_into_lines, read_point_file
from damage_inspection.sim.damage_shapes import (
    Bump,
    DamageShape,
    Dent,
    Flat,
    Gouge,
    PitCluster,
    Scratch,
)
from damage_inspection.sim.simulator import PartSpec, ScannerSpec, ScanSpec, SimulatedScan

__all__ = [
    "DEFAULT_START_NS",
    "TOPIC_SCAN_LINES",
    "TOPIC_SCAN_STATUS",
    "TOPIC_TRUTH",
    "BagFeedInfo",
    "ConvertSummary",
    "ScanFromBag",
    "StatusMarker",
    "convert_point_file",
    "damage_to_json",
    "feed_bag_to_assembler",
    "random_damages",
    "read_scan_lines",
    "simulation_record",
    "truth_json_path",
    "write_scan_bag",
]

TOPIC_SCAN_LINES = "/aacmm/scan_lines"
TOPIC_SCAN_STATUS = "/aacmm/scan_status"
TOPIC_TRUTH = "/ground_truth/damage_report"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
SCAN_STATUS = "damage_inspection_msgs/msg/ScanStatus"
DAMAGE_REPORT = "damage_inspection_msgs/msg/DamageReport"

#: 2024-01-01T00:00:00Z: a fixed default start, so the same scan gives the same bag bytes.
DEFAULT_START_NS = 1_704_067_200_000_000_000
#: Between a marker and the nearest line, ns (the driver's markers are not simultaneous).
_MARKER_GAP_NS = 10_000_000
#: Line period of converted point files: the RS4's 100 lines/s.
CONVERT_LINE_PERIOD_NS = 10_000_000
_STATE_NAMES = {0: "STARTED", 1: "COMPLETED", 2: "ABORTED"}
_STATE_CODES = {v: k for k, v in _STATE_NAMES.items()}


def truth_json_path(bag_path: str | os.PathLike[str]) -> Path:
    """``<bag stem>.truth.json`` beside a bag (``demo.mcap`` -> ``demo.truth.json``)."""
    path = Path(bag_path)
    return path.parent / f"{path.stem}.truth.json"


def _default_scan_id(path: Path) -> str:
    return path.name.removesuffix(".mcap") or "scan"


def _check_ns(name: str, value: int) -> int:
    value = int(value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0 ns, got {value}")
    return value


# --------------------------------------------------------------------------------------------
# parameters as JSON (millimetres and degrees, the unit in the key)
# --------------------------------------------------------------------------------------------

_ANGLE_FIELDS = {"angle_center", "direction", "angle_span", "max_incidence", "tilt_jitter",
                 "azimuths", "elevations", "line_angle"}  # fmt: skip
_MICRON_FIELDS = {"noise_sigma", "registration_sigma", "line_drift", "accuracy_2sigma",
                  "arm_volumetric_error", "min_point_spacing"}  # fmt: skip
_PLAIN_FIELDS = {"count", "seed", "profile", "passes", "points_per_line", "target_points",
                 "max_points_per_line", "spacing_jitter", "dropout_rate", "dropout_length",
                 "outlier_fraction", "outlier_clusters", "duplicate_fraction",
                 "pause_probability", "table", "scan_id", "top_cap", "pose_rotation"}  # fmt: skip
_RATE_FIELDS = {"point_rate": "point_rate_per_s", "max_line_rate": "max_line_rate_per_s"}


def _scaled(value: Any, scale: float, digits: int) -> Any:
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_scaled(v, scale, digits) for v in value]
    return round(float(value) * scale, digits)


def _fields_to_json(obj: Any) -> dict[str, Any]:
    """A dataclass of SI parameters as JSON: metres -> ``_mm``, radians -> ``_deg``..."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        name, value = f.name, getattr(obj, f.name)
        if name == "damages":
            continue
        if name in _ANGLE_FIELDS:
            out[f"{name}_deg"] = _scaled(value, 180.0 / math.pi, 6)
        elif name in _MICRON_FIELDS:
            out[f"{name}_um"] = _scaled(value, 1e6, 4)
        elif name in _RATE_FIELDS:
            out[_RATE_FIELDS[name]] = float(value)
        elif name in _PLAIN_FIELDS:
            if isinstance(value, np.ndarray):
                value = value.tolist()
            elif isinstance(value, (np.generic,)):
                value = value.item()
            out[name] = value
        else:  # lengths in metres
            out[f"{name}_mm"] = _scaled(value, 1e3, 7)
    return out


def damage_to_json(shape: DamageShape) -> dict[str, Any]:
    """A damage shape's parameters as specified, millimetres and degrees, with its kind."""
    return {"kind": shape.name, **_fields_to_json(shape)}


def simulation_record(
    mode: str,
    part: PartSpec,
    scanner: ScannerSpec | None = None,
    scan_spec: ScanSpec | None = None,
    seed: int | None = None,
    chosen: dict[str, float] | None = None,
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Every parameter of a simulation, for the ``simulation`` key of SCAN.truth.json.

    Parameters
    ----------
    mode : str
        ``"laser"`` (:func:`simulator.simulate_scan`), ``"random"`` or ``"ordered"`` (the
        thesis's two data sets).
    part : PartSpec
    scanner, scan_spec : optional
        The laser mode's scanner and scan specifications.
    seed : int, optional
    chosen : dict, optional
        ``SimulatedScan.info`` (density the simulator chose, SI).
    options : dict, optional
        Mode-specific options, already JSON (mm, degrees).
    """
    rec: dict[str, Any] = {
        "mode": mode,
        "seed": seed,
        "part": {"radius_mm": round(part.radius * 1e3, 7),
                 "length_mm": round(part.length * 1e3, 7), "top_cap": bool(part.top_cap)},
        "damages": [damage_to_json(s) for s in part.damages],
    }
    if scanner is not None:
        rec["scanner"] = _fields_to_json(scanner)
    if scan_spec is not None:
        rec["scan"] = _fields_to_json(scan_spec)
    if chosen:
        rec["chosen"] = {
            ("line_spacing_mm" if k == "line_spacing" else
             f"{k}_um" if k.endswith("sigma") else k):
            (round(v * 1e3, 7) if k == "line_spacing" else
             round(v * 1e6, 4) if k.endswith("sigma") else v)
            for k, v in chosen.items()
        }  # fmt: skip
    if options:
        rec["options"] = dict(options)
    return rec


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


def _status_msg(frame_id: str, stamp_ns: int, scan_id: str, state: int, lines: int,
                points: int) -> Any:
    from damage_inspection_msgs.msg import ScanStatus

    from damage_inspection.io.messages import header

    return ScanStatus(header=header(frame_id, stamp_ns), scan_id=scan_id, state=state,
                      lines_sent=int(lines), points_sent=int(points))


def _write_lines(writer: BagWriter, lines: Sequence[np.ndarray], stamps_ns: np.ndarray,
                 frame_id: str, extra: Sequence[dict[str, np.ndarray]] | None = None,
                 ) -> tuple[int, int, int | None]:
    """One PointCloud2 per non-empty line; returns lines, points and last stamp written."""
    from damage_inspection.io.pointcloud import xyz_to_cloud

    n_lines = n_points = 0
    last: int | None = None
    for i, (pts, t) in enumerate(zip(lines, stamps_ns, strict=True)):
        if len(pts) == 0:
            continue  # a line that saw nothing is not sent
        cloud = xyz_to_cloud(pts, frame_id, int(t), extra[i] if extra else None)
        writer.write(TOPIC_SCAN_LINES, cloud, int(t))
        n_lines += 1
        n_points += int(len(pts))
        last = int(t)
    return n_lines, n_points, last


def write_scan_sequence_bag(
    scans: Sequence[tuple[str, SimulatedScan]],
    path: str | os.PathLike[str],
    gap_ns: int = 0,
    frame_id: str = "aacmm_base",
    start_ns: int = DEFAULT_START_NS,
) -> Path:
    """Write several simulated scans one after another into one bag, as a production cell
    scans part after part: each ``(scan_id, scan)`` gets its STARTED, lines (the first 10 ms
    after STARTED), COMPLETED (10 ms after the last line) and ground truth; the next STARTED
    comes 2 ms after the truth plus ``gap_ns`` (0: back to back, no pause at all).

    Returns the bag path (no truth JSON: each scan's truth is in the bag).
    """
    from damage_inspection.io.messages import report_to_msg

    path = Path(path)
    t = _check_ns("start_ns", start_ns)
    gap_ns = _check_ns("gap_ns", gap_ns)
    path.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(path) as writer:
        for scan_id, scan in scans:
            stamps = np.asarray(scan.line_stamps_ns, dtype=np.int64)
            writer.write(TOPIC_SCAN_STATUS, _status_msg(frame_id, t, scan_id, 0, 0, 0), t)
            n_lines, n_points, last = _write_lines(writer, scan.lines,
                                                   t + _MARKER_GAP_NS + stamps, frame_id)
            t_end = (t if last is None else last) + _MARKER_GAP_NS
            writer.write(TOPIC_SCAN_STATUS,
                         _status_msg(frame_id, t_end, scan_id, 1, n_lines, n_points), t_end)
            truth = dataclasses.replace(scan.truth, scan_id=scan_id, detector="ground_truth",
                                        source=f"simulator: {path.name}")
            writer.write(TOPIC_TRUTH, report_to_msg(truth, frame_id, t_end + 1_000_000),
                         t_end + 1_000_000)
            t = t_end + 2_000_000 + gap_ns
    return path


def write_scan_bag(
    scan: SimulatedScan,
    path: str | os.PathLike[str],
    scan_id: str | None = None,
    frame_id: str = "aacmm_base",
    start_ns: int = DEFAULT_START_NS,
    simulation: dict[str, Any] | None = None,
    compression: str = "zstd",
    chunk_size: int = 768 * 1024,
) -> Path:
    """Write a simulated scan as a rosbag2 MCAP bag plus ``<stem>.truth.json`` beside it.

    Parameters
    ----------
    scan : SimulatedScan
        Lines (float32 metres, measurement frame) with ``line_stamps_ns`` from the scan start.
    path : path-like
        ``*.mcap`` file, or a bag folder (see :class:`bagio.BagWriter`).
    scan_id : str, optional
        ScanStatus and report scan id (default: the bag's name without ``.mcap``).
    frame_id : str
        Header frame of every message.
    start_ns : int
        Time of the STARTED marker, ns since the epoch (>= 0); line ``i`` is logged at
        ``start_ns + 10 ms + scan.line_stamps_ns[i]``, COMPLETED 10 ms after the last line,
        the ground truth 1 ms after COMPLETED.
    simulation : dict, optional
        :func:`simulation_record` of the parameters (default: the part and damages only).
    compression : {"zstd", "lz4", "none"}
    chunk_size : int
        MCAP chunk size, bytes (rosbag2's default 768 KiB).

    Returns
    -------
    Path
        The bag path. Empty lines are not written; COMPLETED counts what was.
    """
    from damage_inspection.io.messages import report_to_msg

    path = Path(path)
    start_ns = _check_ns("start_ns", start_ns)
    stamps = np.asarray(scan.line_stamps_ns, dtype=np.int64)
    if stamps.shape != (len(scan.lines),):
        raise ValueError(f"scan.line_stamps_ns must have one stamp per line ({len(scan.lines)}),"
                         f" got shape {stamps.shape}")
    scan_id = scan_id or _default_scan_id(path)
    t_lines = start_ns + _MARKER_GAP_NS + stamps
    truth = dataclasses.replace(scan.truth, scan_id=scan_id,
                                source=f"{scan.truth.source or 'simulator'}: {path.name}",
                                detector="ground_truth")
    path.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(path, compression=compression, chunk_size=chunk_size) as writer:
        writer.write(TOPIC_SCAN_STATUS, _status_msg(frame_id, start_ns, scan_id, 0, 0, 0),
                     start_ns)
        n_lines, n_points, last = _write_lines(writer, scan.lines, t_lines, frame_id)
        t_end = (start_ns if last is None else last) + _MARKER_GAP_NS
        writer.write(TOPIC_SCAN_STATUS,
                     _status_msg(frame_id, t_end, scan_id, 1, n_lines, n_points), t_end)
        t_truth = t_end + 1_000_000
        writer.write(TOPIC_TRUTH, report_to_msg(truth, frame_id, t_truth), t_truth)
    if simulation is None:
        simulation = simulation_record("unknown", scan.part, chosen=scan.info)
    truth.extra = {**truth.extra, "bag": path.name, "lines_sent": n_lines,
                   "points_sent": n_points, "simulation": simulation}
    report.write_report_json(truth, truth_json_path(path))
    return path


@dataclass
class ConvertSummary:
    """What :func:`convert_point_file` wrote.

    ``points`` and ``lines`` sent; ``skipped_lines`` text lines that were not numbers;
    ``nonfinite`` rows dropped; ``extra_fields`` per-point fields carried into the clouds.
    """

    path: Path
    source: Path
    points: int
    lines: int
    skipped_lines: int
    nonfinite: int
    source_format: str
    extra_fields: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def convert_point_file(
    input_path: str | os.PathLike[str],
    out_bag: str | os.PathLike[str],
    units: str = "mm",
    scan_id: str | None = None,
    frame_id: str = "aacmm_base",
    start_ns: int = DEFAULT_START_NS,
    compression: str = "zstd",
) -> ConvertSummary:
    """Turn a point file into a replayable scan bag (no ground truth).

    The points are read (:func:`pointfiles.read_point_file`, ``units`` the file's unit), cut
    into plausible laser lines (:func:`line_cuts.group_into_lines`) and written as a scan:
    STARTED, one PointCloud2 per line at 100 lines/s, COMPLETED. Scalar per-point fields of PCD
    and PLY files (intensity...) travel after x y z.

    Raises
    ------
    PointFileError
        The file cannot be read (the message names it).
    ValueError
        Bad ``units`` or ``start_ns``.
    """
    src, out = Path(input_path), Path(out_bag)
    start_ns = _check_ns("start_ns", start_ns)
    data = read_point_file(src, units=units)
    warnings = list(data.warnings)
    pts = data.points
    lines = group_into_lines(pts)
    extra_names: list[str] = []
    extras: list[dict[str, np.ndarray]] | None = None
    scalar = {k: v for k, v in data.fields.items()
              if v.ndim == 1 and v.dtype.kind in "iuf" and v.dtype.itemsize <= 8
              and k not in ("x", "y", "z")}  # fmt: skip
    for k in sorted(set(data.fields) - set(scalar) - {"x", "y", "z"}):
        warnings.append(f"field {k!r} not carried into the bag (not a numeric scalar)")
    if scalar:
        extra_names = list(scalar)
        bounds = np.cumsum([0] + [len(line) for line in lines])
        extras = [{k: v[a:b] for k, v in scalar.items()}
                  for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    scan_id = scan_id or _default_scan_id(out)
    stamps = start_ns + _MARKER_GAP_NS + CONVERT_LINE_PERIOD_NS * np.arange(len(lines),
                                                                          dtype=np.int64)
    out.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(out, compression=compression) as writer:
        writer.write(TOPIC_SCAN_STATUS, _status_msg(frame_id, start_ns, scan_id, 0, 0, 0),
                     start_ns)
        n_lines, n_points, last = _write_lines(writer, lines, stamps, frame_id, extras)
        t_end = (start_ns if last is None else last) + _MARKER_GAP_NS
        writer.write(TOPIC_SCAN_STATUS,
                     _status_msg(frame_id, t_end, scan_id, 1, n_lines, n_points), t_end)
    return ConvertSummary(path=out, source=src, points=n_points, lines=n_lines,
                          skipped_lines=data.skipped_lines, nonfinite=data.nonfinite,
                          source_format=data.source_format, extra_fields=extra_names,
                          warnings=warnings)


# --------------------------------------------------------------------------------------------
# random damages
# --------------------------------------------------------------------------------------------

KINDS = ("dent", "gouge", "flat", "scratch", "pits", "bump")


def _draw_damage(kind: str, radius: float, length: float, rng: np.random.Generator,
                 ) -> DamageShape:
    circ = 2.0 * math.pi * radius
    span = min(length, circ / 2.0)  # the largest footprint that still fits comfortably
    ang = float(rng.uniform(0.0, 2.0 * math.pi))

    def z_for(half: float) -> float:
        return float(rng.uniform(half, length - half)) if length > 2 * half else 0.5 * length

    if kind in ("dent", "bump"):
        w = float(rng.uniform(0.08, 0.25)) * span
        h = float(rng.uniform(0.08, 0.25)) * span
        depth = min(float(rng.uniform(0.05e-3, 0.5e-3)), 0.2 * radius, 0.4 * min(w, h))
        cls = Dent if kind == "dent" else Bump
        return cls(z_for(0.5 * h), ang, width=w, height=h, depth=depth)
    if kind in ("gouge", "scratch"):
        direction = float(rng.uniform(0.0, math.pi))
        ln = float(rng.uniform(0.2, 0.5)) * span
        if kind == "gouge":
            w = float(rng.uniform(0.5e-3, 1.5e-3))
            depth = min(float(rng.uniform(0.05e-3, 0.3e-3)), 0.2 * radius)
        else:
            w = float(rng.uniform(0.2e-3, 0.5e-3))
            depth = float(rng.uniform(0.03e-3, 0.08e-3))
        w = min(w, 0.1 * span)
        hz = 0.5 * ln * abs(math.sin(direction)) + 0.5 * w
        cls2 = Gouge if kind == "gouge" else Scratch
        return cls2(z_for(hz), ang, length=ln, width=w, depth=depth, direction=direction)
    if kind == "flat":
        h = float(rng.uniform(0.05, 0.2)) * length
        depth = min(float(rng.uniform(0.1e-3, 0.6e-3)), 0.2 * radius)
        return Flat(z_for(0.5 * h), ang, height=h, distance=radius - depth)
    # pits
    size = min(float(rng.uniform(2e-3, 4e-3)), 0.4 * span)
    lo = min(0.4e-3, 0.25 * size)
    return PitCluster(z_for(0.5 * size), ang, width=size, height=size,
                      count=int(rng.integers(5, 13)), pit_diameter=(lo, 2.0 * lo),
                      pit_depth=(0.04e-3, 0.15e-3), seed=int(rng.integers(0, 2**31)))


def random_damages(
    n: int, radius: float, length: float, rng: np.random.Generator | int | None = None,
    kinds: Sequence[str] = KINDS,
) -> list[DamageShape]:
    """``n`` random damages that fit a cylinder of ``radius`` and ``length`` (metres).

    Kinds go through ``kinds`` in a random order (so 6 draws give one of each); position is
    uniform on the surface, sizes scale with the part (footprints 8-25 % of
    ``min(length, circumference / 2)``, depths 0.03-0.6 mm and at most 0.2 radius). Each shape
    passes ``DamageShape.validate``; damages may overlap (they combine by largest magnitude).
    """
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not radius > 0 or not length > 0:
        raise ValueError(f"radius and length must be > 0 m, got {radius}, {length}")
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"kinds must be among {KINDS}, got {k!r}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    order: list[str] = []
    while len(order) < n:
        order.extend(rng.permutation(list(kinds)).tolist())
    out: list[DamageShape] = []
    for kind in order[:n]:
        for _ in range(50):  # a draw that does not fit a tiny part is drawn again
            shape = _draw_damage(kind, radius, length, rng)
            try:
                shape.validate(radius, length)
            except ValueError:
                continue
            out.append(shape)
            break
        else:
            raise ValueError(f"cannot place a random {kind} on a cylinder of radius {radius} m "
                             f"and length {length} m")
    return out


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


def _cloud_from_cdr(data: bytes) -> SimpleNamespace | None:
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
    default_id = scan_id or _default_scan_id(path)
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
                msg = _cloud_from_cdr(data)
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
                    xyz, _info = cloud_to_xyz(msg)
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
            state = _STATE_NAMES.get(int(msg.state))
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
    """Consecutive readable lines gathered for :meth:`ScanAssembler.add_lines`, in a reused
    float32 buffer of about :data:`lines.LINE_BATCH_POINTS` points."""

    def __init__(self, assembler: ScanAssembler, capacity: int | None = None) -> None:
        self.assembler = assembler
        self._buffer = np.empty((capacity or LINE_BATCH_POINTS, 3), dtype=np.float32)
        self._n = 0
        self._starts: list[int] = []
        self._declared: list[int] = []
        self._stamps: list[int | None] = []

    def add(self, points: np.ndarray, declared: int, stamp_ns: int | None = None) -> None:
        k = int(points.shape[0])
        if self._n + k > self._buffer.shape[0] or points.dtype != np.float32:
            self.flush()
            if k > self._buffer.shape[0] or points.dtype != np.float32:
                self.assembler.add_lines(points, np.zeros(1, dtype=np.int64),
                                         np.array([declared]),
                                         None if stamp_ns is None else np.array([stamp_ns]))
                return
        self._buffer[self._n:self._n + k] = points
        self._starts.append(self._n)
        self._declared.append(int(declared))
        self._stamps.append(stamp_ns)
        self._n += k

    def flush(self) -> None:
        if self._starts:
            stamps = (None if any(t is None for t in self._stamps)
                      else np.array(self._stamps, dtype=np.int64))
            self.assembler.add_lines(self._buffer[:self._n], np.array(self._starts),
                                     np.array(self._declared), stamps)
        self._n = 0
        self._starts.clear()
        self._declared.clear()
        self._stamps.clear()


def feed_bag_to_assembler(
    path: str | os.PathLike[str],
    assembler: ScanAssembler | None = None,
    scan_id: str | None = None,
) -> tuple[AssembledScan, BagFeedInfo]:
    """Drive a :class:`scan_assembly.ScanAssembler` with a bag, as the cleaner node is driven.

    The event sequence is the replayed one (module docstring): ``start`` at each STARTED
    (recorded or synthesised), ``add_line`` / ``add_malformed`` per line message, ``end`` at
    COMPLETED / ABORTED. Consecutive readable lines go in together
    (:meth:`ScanAssembler.add_lines`, batches of about :data:`lines.LINE_BATCH_POINTS`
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
    stream = _Stream(path)
    scans: list[AssembledScan] = []
    first = last = None
    pending = _LineBatch(assembler)
    for ev in _events(path, stream, scan_id):
        kind = ev[0]
        if kind == "line":
            pending.add(ev[1], ev[2], ev[4])
            first = ev[3] if first is None else first
            last = ev[3]
            continue
        pending.flush()  # the lines so far go in before the event that follows them
        if kind == "start":
            previous = assembler.start(ev[1])
            if previous is not None:
                scans.append(previous)
        elif kind == "malformed":
            assembler.add_malformed(ev[1], ev[2])
        elif assembler.end(ev[1], ev[2], ev[3], ev[4]):
            scans.append(assembler.finish())
    pending.flush()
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
    return ids or {_default_scan_id(Path(path))}
