"""Scans to bags: simulated scans (one, or several back to back) and point files to rosbag2
MCAP, with the ground truth and a record of every simulation parameter."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from damage_inspection.core import report
from damage_inspection.io.bagio import BagWriter
from damage_inspection.io.pointfiles import group_into_lines, read_point_file
from damage_inspection.io.scan_bags.contract import (
    CONVERT_LINE_PERIOD_NS,
    DEFAULT_START_NS,
    MARKER_GAP_NS,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    TOPIC_TRUTH,
    check_ns,
    default_scan_id,
    truth_json_path,
)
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


def status_msg(frame_id: str, stamp_ns: int, scan_id: str, state: int, lines: int,
                points: int) -> Any:
    from damage_inspection_msgs.msg import ScanStatus

    from damage_inspection.io.messages import header

    return ScanStatus(header=header(frame_id, stamp_ns), scan_id=scan_id, state=state,
                      lines_sent=int(lines), points_sent=int(points))


def write_lines(writer: BagWriter, lines: Sequence[np.ndarray], stamps_ns: np.ndarray,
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


def _write_scan(writer: BagWriter, scan: SimulatedScan, scan_id: str, start_ns: int,
                frame_id: str, bag_name: str) -> tuple[report.DamageReportData, int, int, int]:
    """One scan into an open bag: STARTED at ``start_ns``, its lines from 10 ms after,
    COMPLETED 10 ms after the last, the ground truth 1 ms after that. Returns the truth and
    the lines, points and time (ns) of the truth message written."""
    from damage_inspection.io.messages import report_to_msg

    stamps = np.asarray(scan.line_stamps_ns, dtype=np.int64)
    if stamps.shape != (len(scan.lines),):
        raise ValueError(f"scan.line_stamps_ns must have one stamp per line ({len(scan.lines)}),"
                         f" got shape {stamps.shape}")
    truth = dataclasses.replace(scan.truth, scan_id=scan_id,
                                source=f"{scan.truth.source or 'simulator'}: {bag_name}",
                                detector="ground_truth")
    writer.write(TOPIC_SCAN_STATUS, status_msg(frame_id, start_ns, scan_id, 0, 0, 0), start_ns)
    n_lines, n_points, last = write_lines(writer, scan.lines, start_ns + MARKER_GAP_NS + stamps,
                                          frame_id)
    t_end = (start_ns if last is None else last) + MARKER_GAP_NS
    writer.write(TOPIC_SCAN_STATUS, status_msg(frame_id, t_end, scan_id, 1, n_lines, n_points),
                 t_end)
    t_truth = t_end + 1_000_000
    writer.write(TOPIC_TRUTH, report_to_msg(truth, frame_id, t_truth), t_truth)
    return truth, n_lines, n_points, t_truth


def write_scan_sequence_bag(
    scans: Sequence[tuple[str, SimulatedScan]],
    path: str | os.PathLike[str],
    gap_ns: int = 0,
    frame_id: str = "aacmm_base",
    start_ns: int = DEFAULT_START_NS,
) -> Path:
    """Write several simulated scans one after another into one bag, as a production cell
    scans part after part: each ``(scan_id, scan)`` as :func:`write_scan_bag` writes one; the
    next STARTED comes 1 ms after the truth plus ``gap_ns`` (0: back to back, no pause at all).

    Returns the bag path (no truth JSON: each scan's truth is in the bag).
    """
    path = Path(path)
    t = check_ns("start_ns", start_ns)
    gap_ns = check_ns("gap_ns", gap_ns)
    path.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(path) as writer:
        for scan_id, scan in scans:
            t_truth = _write_scan(writer, scan, scan_id, t, frame_id, path.name)[3]
            t = t_truth + 1_000_000 + gap_ns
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
    path = Path(path)
    start_ns = check_ns("start_ns", start_ns)
    scan_id = scan_id or default_scan_id(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(path, compression=compression, chunk_size=chunk_size) as writer:
        truth, n_lines, n_points, _ = _write_scan(writer, scan, scan_id, start_ns, frame_id,
                                                  path.name)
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
    start_ns = check_ns("start_ns", start_ns)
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
    scan_id = scan_id or default_scan_id(out)
    stamps = start_ns + MARKER_GAP_NS + CONVERT_LINE_PERIOD_NS * np.arange(len(lines),
                                                                          dtype=np.int64)
    out.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(out, compression=compression) as writer:
        writer.write(TOPIC_SCAN_STATUS, status_msg(frame_id, start_ns, scan_id, 0, 0, 0),
                     start_ns)
        n_lines, n_points, last = write_lines(writer, lines, stamps, frame_id, extras)
        t_end = (start_ns if last is None else last) + MARKER_GAP_NS
        writer.write(TOPIC_SCAN_STATUS,
                     status_msg(frame_id, t_end, scan_id, 1, n_lines, n_points), t_end)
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
