"""ROS-free records of a part estimate, damage ranges and a damage report.

All fields are SI (metres, radians), as in the messages. :func:`report_to_json` and
:func:`report_from_json` give the human-facing form of docs/CONTRACT.md, Report (millimetres
and degrees, the unit in each key's name). The simulator writes ground truth with the same
records, so truth and detections compare field by field.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DENT = 0
BUMP = 1
KIND_NAMES = {DENT: "dent", BUMP: "bump"}
KIND_CODES = {name: code for code, name in KIND_NAMES.items()}

_MM = 1e3


@dataclass
class PartEstimate:
    """The estimated nominal cylinder (PartGeometry.msg), SI units."""

    shape: str = "cylinder"
    axis_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis_direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    radius: float = 0.0
    length: float = 0.0
    rms_residual: float = 0.0
    form_error: float = 0.0
    inlier_count: int = 0
    point_count: int = 0


@dataclass
class DamageRange:
    """One damaged region (DamageRange.msg), SI units, part frame.

    ``angle_end < angle_start`` means the range wraps through angle 0. ``max_depth`` and
    ``mean_depth`` are magnitudes (>= 0); ``kind`` says whether material is missing or in excess.
    ``shape`` is informative only (the simulator's damage shape, or "" for detections).
    """

    id: int = 0
    kind: int = DENT
    z_start: float = 0.0
    z_end: float = 0.0
    angle_start: float = 0.0
    angle_end: float = 0.0
    max_depth: float = 0.0
    mean_depth: float = 0.0
    area: float = 0.0
    volume: float = 0.0
    slice_start: int = 0
    slice_end: int = 0
    confidence: float = 1.0
    shape: str = ""
    #: (K, 2) slice and angle-bin indices of the deviation-map bins whose depths make up
    #: ``area`` and ``volume`` (detections only; not in messages or REPORT.json): the repair
    #: geometry is built on them (``io/repair_mesh.py``).
    footprint: np.ndarray | None = field(default=None, repr=False, compare=False)


@dataclass
class DamageReportData:
    """A whole damage report (DamageReport.msg) plus the JSON-only extras."""

    scan_id: str = ""
    part: PartEstimate = field(default_factory=PartEstimate)
    slice_pitch: float = 5e-5
    slice_count: int = 0
    ranges: list[DamageRange] = field(default_factory=list)
    complete: bool = True
    warnings: list[str] = field(default_factory=list)
    source: str = ""
    detector: str = ""
    slice_damage_probability: list[float] = field(default_factory=list)
    timing_s: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def _r(value: float, digits: int = 4) -> float:
    return round(float(value), digits)


def range_to_json(rng: DamageRange) -> dict[str, Any]:
    """One range in millimetres and degrees."""
    out = {
        "id": int(rng.id),
        "kind": KIND_NAMES.get(rng.kind, str(rng.kind)),
        "z_start_mm": _r(rng.z_start * _MM),
        "z_end_mm": _r(rng.z_end * _MM),
        "angle_start_deg": _r(math.degrees(rng.angle_start), 3),
        "angle_end_deg": _r(math.degrees(rng.angle_end), 3),
        "max_depth_mm": _r(rng.max_depth * _MM, 5),
        "mean_depth_mm": _r(rng.mean_depth * _MM, 5),
        "area_mm2": _r(rng.area * _MM**2, 4),
        "volume_mm3": _r(rng.volume * _MM**3, 5),
        "slice_start": int(rng.slice_start),
        "slice_end": int(rng.slice_end),
        "confidence": _r(rng.confidence, 4),
    }
    if rng.shape:
        out["shape"] = rng.shape
    return out


def range_from_json(data: dict[str, Any]) -> DamageRange:
    """Inverse of :func:`range_to_json`."""
    kind = data.get("kind", "dent")
    return DamageRange(
        id=int(data.get("id", 0)),
        kind=KIND_CODES[kind] if isinstance(kind, str) else int(kind),
        z_start=float(data["z_start_mm"]) / _MM,
        z_end=float(data["z_end_mm"]) / _MM,
        angle_start=math.radians(float(data["angle_start_deg"])),
        angle_end=math.radians(float(data["angle_end_deg"])),
        max_depth=float(data.get("max_depth_mm", 0.0)) / _MM,
        mean_depth=float(data.get("mean_depth_mm", 0.0)) / _MM,
        area=float(data.get("area_mm2", 0.0)) / _MM**2,
        volume=float(data.get("volume_mm3", 0.0)) / _MM**3,
        slice_start=int(data.get("slice_start", 0)),
        slice_end=int(data.get("slice_end", 0)),
        confidence=float(data.get("confidence", 1.0)),
        shape=str(data.get("shape", "")),
    )


def part_to_json(part: PartEstimate) -> dict[str, Any]:
    """The part estimate in millimetres."""
    return {
        "shape": part.shape,
        "axis_origin_mm": [_r(v * _MM) for v in part.axis_origin],
        "axis_direction": [_r(v, 9) for v in part.axis_direction],
        "radius_mm": _r(part.radius * _MM, 5),
        "length_mm": _r(part.length * _MM),
        "rms_residual_mm": _r(part.rms_residual * _MM, 5),
        "form_error_mm": _r(part.form_error * _MM, 5),
        "points_used": int(part.inlier_count),
        "point_count": int(part.point_count),
    }


def part_from_json(data: dict[str, Any]) -> PartEstimate:
    """Inverse of :func:`part_to_json`."""
    return PartEstimate(
        shape=data.get("shape", "cylinder"),
        axis_origin=tuple(float(v) / _MM for v in data["axis_origin_mm"]),
        axis_direction=tuple(float(v) for v in data["axis_direction"]),
        radius=float(data["radius_mm"]) / _MM,
        length=float(data["length_mm"]) / _MM,
        rms_residual=float(data.get("rms_residual_mm", 0.0)) / _MM,
        form_error=float(data.get("form_error_mm", 0.0)) / _MM,
        inlier_count=int(data.get("points_used", 0)),
        point_count=int(data.get("point_count", 0)),
    )


def report_to_json(report: DamageReportData) -> dict[str, Any]:
    """The REPORT.json document of docs/CONTRACT.md, Report."""
    out: dict[str, Any] = {
        "scan_id": report.scan_id,
        "source": report.source,
        "detector": report.detector,
        "complete": bool(report.complete),
        "warnings": list(report.warnings),
        "part": part_to_json(report.part),
        "slice_pitch_mm": _r(report.slice_pitch * _MM, 6),
        "slice_count": int(report.slice_count),
        "slice_damage_probability": [_r(p, 4) for p in report.slice_damage_probability],
        "ranges": [range_to_json(r) for r in report.ranges],
        "timing_s": {k: _r(v, 4) for k, v in report.timing_s.items()},
    }
    out.update(report.extra)
    return out


def report_from_json(data: dict[str, Any]) -> DamageReportData:
    """Inverse of :func:`report_to_json` (unknown keys land in ``extra``)."""
    known = {
        "scan_id", "source", "detector", "complete", "warnings", "part", "slice_pitch_mm",
        "slice_count", "slice_damage_probability", "ranges", "timing_s",
    }
    return DamageReportData(
        scan_id=data.get("scan_id", ""),
        part=part_from_json(data["part"]) if "part" in data else PartEstimate(),
        slice_pitch=float(data.get("slice_pitch_mm", 0.05)) / _MM,
        slice_count=int(data.get("slice_count", 0)),
        ranges=[range_from_json(r) for r in data.get("ranges", [])],
        complete=bool(data.get("complete", True)),
        warnings=list(data.get("warnings", [])),
        source=data.get("source", ""),
        detector=data.get("detector", ""),
        slice_damage_probability=[float(p) for p in data.get("slice_damage_probability", [])],
        timing_s={k: float(v) for k, v in data.get("timing_s", {}).items()},
        extra={k: v for k, v in data.items() if k not in known},
    )


def write_report_json(report: DamageReportData, path: str | Path) -> Path:
    """Write REPORT.json (creating parent folders); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report_to_json(report), indent=2) + "\n")
    return path


#: Columns of :func:`write_ranges_csv` (REPORT.json's range keys, in that order).
RANGE_CSV_COLUMNS = ("id", "kind", "z_start_mm", "z_end_mm", "angle_start_deg", "angle_end_deg",
                     "max_depth_mm", "mean_depth_mm", "area_mm2", "volume_mm3", "confidence")


def write_ranges_csv(report: DamageReportData, path: str | Path) -> Path:
    """The report's ranges as CSV (one row a range, :data:`RANGE_CSV_COLUMNS`; with a verdict
    also ``in_tolerance``, the judging ``zone`` and its ``limit_mm``), for a spreadsheet or a
    CAM import."""
    import csv

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    judged = {j["id"]: j for j in (report.extra.get("verdict") or {}).get("ranges", [])}
    verdict_columns = ["in_tolerance", "zone", "limit_mm"] if "verdict" in report.extra else []
    with path.open("w", newline="") as out:
        writer = csv.writer(out)
        writer.writerow([*RANGE_CSV_COLUMNS, *verdict_columns])
        for rng in report.ranges:
            row = range_to_json(rng)
            extra = []
            if verdict_columns:
                j = judged.get(rng.id, {})
                extra = [str(j.get("in_tolerance", True)).lower(), j.get("zone", ""),
                         j.get("limit_mm", "")]  # fmt: skip
            writer.writerow([row[c] for c in RANGE_CSV_COLUMNS] + extra)
    return path


def read_report_json(path: str | Path) -> DamageReportData:
    """Read a REPORT.json or SCAN.truth.json file."""
    return report_from_json(json.loads(Path(path).read_text()))


def as_plain(obj: Any) -> Any:
    """Dataclass tree to plain Python (numpy scalars become floats)."""
    if hasattr(obj, "__dataclass_fields__"):
        return as_plain(asdict(obj))
    if isinstance(obj, dict):
        return {k: as_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [as_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def format_report(report: DamageReportData, truth: DamageReportData | None = None) -> str:
    """A human-readable table of a report's ranges (mm, degrees), with the truth if given."""
    part = report.part
    lines = [
        f"scan {report.scan_id!r}  source {report.source or '-'}  detector "
        f"{report.detector or '-'}  complete {report.complete}",
        f"part: {part.shape or 'none'}  R {part.radius * _MM:.4f} mm  length "
        f"{part.length * _MM:.3f} mm  rms {part.rms_residual * 1e6:.1f} um  form error "
        f"{part.form_error * 1e6:.1f} um  points {part.inlier_count}/{part.point_count}",
        f"slices: {report.slice_count} x {report.slice_pitch * _MM:.3f} mm",
    ]
    header = (f"{'':6}{'id':>3} {'kind':<5} {'z_start':>8} {'z_end':>8} {'ang_start':>9} "
              f"{'ang_end':>8} {'max_depth':>9} {'mean_dep':>8} {'area':>8} {'volume':>9} "
              f"{'conf':>5}")
    units = (f"{'':6}{'':>3} {'':<5} {'mm':>8} {'mm':>8} {'deg':>9} {'deg':>8} {'mm':>9} "
             f"{'mm':>8} {'mm2':>8} {'mm3':>9} {'':>5}")

    def row(tag: str, r: DamageRange) -> str:
        return (f"{tag:<6}{r.id:>3} {KIND_NAMES.get(r.kind, str(r.kind)):<5} "
                f"{r.z_start * _MM:>8.3f} {r.z_end * _MM:>8.3f} "
                f"{math.degrees(r.angle_start):>9.2f} {math.degrees(r.angle_end):>8.2f} "
                f"{r.max_depth * _MM:>9.4f} {r.mean_depth * _MM:>8.4f} "
                f"{r.area * _MM**2:>8.3f} {r.volume * _MM**3:>9.4f} {r.confidence:>5.2f}")

    lines += [header, units]
    lines += [row("found", r) for r in report.ranges] or ["      (no damage found)"]
    if truth is not None:
        lines += [row("truth", r) for r in truth.ranges] or ["truth (no damage)"]
    lines += [f"warning: {w}" for w in report.warnings]
    lines += [f"rescan: {q['reason'].replace('_', ' ')} z {q['z_start_mm']:.2f}-"
              f"{q['z_end_mm']:.2f} mm, {q['angle_start_deg']:.0f}-{q['angle_end_deg']:.0f} deg"
              f" ({q['area_mm2']:.1f} mm2): sweep {q['sweep']}"
              for q in report.extra.get("rescan_requests") or []]
    if report.timing_s:
        lines.append("timing: " + "  ".join(f"{k} {v:.3f} s" for k, v in report.timing_s.items()))
    return "\n".join(lines)
