"""Conversions between the library's SI records (report.py) and the ROS messages.

The only module besides the nodes that imports message types; they are imported lazily so the
library stays importable without ROS.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from damage_inspection.clean.table import PlaneFit
from damage_inspection.core.report import DamageRange, DamageReportData, PartEstimate
from damage_inspection.geometry.fitting import CylinderEstimate, FailedFit


def stamp_from_ns(stamp_ns: int) -> Any:
    """``builtin_interfaces/Time`` from integer nanoseconds."""
    from builtin_interfaces.msg import Time

    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds from a ``builtin_interfaces/Time``."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(frame_id: str, stamp_ns: int) -> Any:
    """``std_msgs/Header`` for a frame and a time."""
    from std_msgs.msg import Header

    return Header(frame_id=frame_id, stamp=stamp_from_ns(stamp_ns))


def part_to_msg(part: PartEstimate, frame_id: str, stamp_ns: int) -> Any:
    """``damage_inspection_msgs/PartGeometry`` from a :class:`PartEstimate`."""
    from damage_inspection_msgs.msg import PartGeometry
    from geometry_msgs.msg import Point, Vector3

    ox, oy, oz = (float(v) for v in part.axis_origin)
    dx, dy, dz = (float(v) for v in part.axis_direction)
    return PartGeometry(
        header=header(frame_id, stamp_ns),
        shape=part.shape,
        axis_origin=Point(x=ox, y=oy, z=oz),
        axis_direction=Vector3(x=dx, y=dy, z=dz),
        radius=float(part.radius),
        length=float(part.length),
        rms_residual=float(part.rms_residual),
        form_error=float(part.form_error),
        inlier_count=int(part.inlier_count),
        point_count=int(part.point_count),
    )


def part_from_msg(msg: Any) -> PartEstimate:
    """Inverse of :func:`part_to_msg`."""
    o, d = msg.axis_origin, msg.axis_direction
    return PartEstimate(
        shape=msg.shape,
        axis_origin=(o.x, o.y, o.z),
        axis_direction=(d.x, d.y, d.z),
        radius=msg.radius,
        length=msg.length,
        rms_residual=msg.rms_residual,
        form_error=msg.form_error,
        inlier_count=msg.inlier_count,
        point_count=msg.point_count,
    )


def estimate_to_fields(estimate: CylinderEstimate | FailedFit | None, frame_id: str,
                       stamp_ns: int) -> dict[str, Any]:
    """The ``part``, ``part_found`` and ``noise`` fields of ``InspectedPart``."""
    part = PartEstimate(shape="", radius=0.0, length=0.0)
    if estimate:
        part = PartEstimate(axis_origin=tuple(float(v) for v in estimate.centre),
                            axis_direction=tuple(float(v) for v in estimate.axis),
                            radius=float(estimate.radius), length=0.0)
    return {"part": part_to_msg(part, frame_id, stamp_ns), "part_found": bool(estimate),
            "noise": float(estimate.noise) if estimate else 0.0}


def estimate_from_msg(msg: Any) -> CylinderEstimate:
    """The :class:`fitting.CylinderEstimate` of an ``InspectedPart`` with ``part_found``."""
    o, d = msg.part.axis_origin, msg.part.axis_direction
    return CylinderEstimate(centre=np.array([o.x, o.y, o.z]), axis=np.array([d.x, d.y, d.z]),
                            radius=float(msg.part.radius), noise=float(msg.noise))


def table_from_msg(msg: Any) -> PlaneFit | None:
    """The table plane a ``CleanedScan`` carries (None when the cleaner found none)."""
    if not msg.table_found:
        return None
    n = msg.table_normal
    return PlaneFit(normal=np.array([n.x, n.y, n.z]), offset=float(msg.table_offset),
                    inlier_count=0, rms=float(msg.table_rms))


def range_to_msg(rng: DamageRange) -> Any:
    """``damage_inspection_msgs/DamageRange`` from a :class:`DamageRange`."""
    from damage_inspection_msgs.msg import DamageRange as DamageRangeMsg

    return DamageRangeMsg(
        id=int(rng.id),
        kind=int(rng.kind),
        z_start=float(rng.z_start),
        z_end=float(rng.z_end),
        angle_start=float(rng.angle_start),
        angle_end=float(rng.angle_end),
        max_depth=float(rng.max_depth),
        mean_depth=float(rng.mean_depth),
        area=float(rng.area),
        volume=float(rng.volume),
        slice_start=int(rng.slice_start),
        slice_end=int(rng.slice_end),
        confidence=float(rng.confidence),
    )


def range_from_msg(msg: Any) -> DamageRange:
    """Inverse of :func:`range_to_msg`."""
    return DamageRange(
        id=msg.id,
        kind=msg.kind,
        z_start=msg.z_start,
        z_end=msg.z_end,
        angle_start=msg.angle_start,
        angle_end=msg.angle_end,
        max_depth=msg.max_depth,
        mean_depth=msg.mean_depth,
        area=msg.area,
        volume=msg.volume,
        slice_start=msg.slice_start,
        slice_end=msg.slice_end,
        confidence=float(msg.confidence),
    )


def report_to_msg(report: DamageReportData, frame_id: str, stamp_ns: int) -> Any:
    """``damage_inspection_msgs/DamageReport`` from a :class:`DamageReportData`."""
    from damage_inspection_msgs.msg import DamageReport

    return DamageReport(
        header=header(frame_id, stamp_ns),
        scan_id=report.scan_id,
        part=part_to_msg(report.part, frame_id, stamp_ns),
        slice_pitch=float(report.slice_pitch),
        slice_count=int(report.slice_count),
        ranges=[range_to_msg(r) for r in report.ranges],
        complete=bool(report.complete),
        warnings=[str(w) for w in report.warnings],
        detector=report.detector,
        slice_damage_probability=np.asarray(report.slice_damage_probability, dtype=np.float32),
        source=report.source,
        stage_names=list(report.timing_s),
        stage_seconds=[float(v) for v in report.timing_s.values()],
        **_verdict_fields(report.extra.get("verdict")),
    )


def _verdict_fields(judged: dict[str, Any] | None) -> dict[str, Any]:
    """The DamageReport's acceptance fields from REPORT.json's ``verdict`` (mm) or none."""
    if not judged:
        return {}
    return {"verdict": str(judged["part"]),
            "out_of_tolerance": [int(i) for i in judged["out_of_tolerance"]],
            "tolerance_dent": float(judged["tolerance_mm"]["dent"]) * 1e-3,
            "tolerance_bump": float(judged["tolerance_mm"]["bump"]) * 1e-3}


def report_from_msg(msg: Any) -> DamageReportData:
    """Inverse of :func:`report_to_msg` (the verdict, when there is one, in ``extra``)."""
    extra: dict[str, Any] = {}
    if getattr(msg, "verdict", ""):
        extra["verdict"] = {
            "part": msg.verdict, "out_of_tolerance": [int(i) for i in msg.out_of_tolerance],
            "tolerance_mm": {"dent": round(float(msg.tolerance_dent) * 1e3, 6),
                             "bump": round(float(msg.tolerance_bump) * 1e3, 6)},
            "ranges": [],
        }
    return DamageReportData(
        scan_id=msg.scan_id,
        part=part_from_msg(msg.part),
        slice_pitch=msg.slice_pitch,
        slice_count=msg.slice_count,
        ranges=[range_from_msg(r) for r in msg.ranges],
        complete=msg.complete,
        warnings=list(msg.warnings),
        source=msg.source,
        detector=msg.detector,
        slice_damage_probability=[float(p) for p in msg.slice_damage_probability],
        timing_s=dict(zip(msg.stage_names, (float(s) for s in msg.stage_seconds), strict=False)),
        extra=extra,
    )


def repairs_to_msg(scan_id: str, repairs: list[Any], frame_id: str, stamp_ns: int) -> Any:
    """``damage_inspection_msgs/RepairMeshes`` of one scan's :class:`repair_mesh.RangeRepair`s
    (``frame_id``: the part frame the vertices are in)."""
    from damage_inspection_msgs.msg import RepairMesh, RepairMeshes
    from geometry_msgs.msg import Point
    from shape_msgs.msg import Mesh, MeshTriangle

    meshes = []
    for repair in repairs:
        mesh = Mesh(
            triangles=[MeshTriangle(vertex_indices=[int(a), int(b), int(c)])
                       for a, b, c in np.asarray(repair.mesh.triangles).tolist()],
            vertices=[Point(x=x, y=y, z=z)
                      for x, y, z in np.asarray(repair.mesh.vertices, np.float64).tolist()])
        meshes.append(RepairMesh(range_id=int(repair.range_id), kind=int(repair.kind),
                                 volume=float(repair.mesh.volume), mesh=mesh))
    return RepairMeshes(header=header(frame_id, stamp_ns), scan_id=scan_id, meshes=meshes)


def repairs_from_msg(msg: Any) -> list[Any]:
    """The :class:`repair_mesh.RangeRepair`s a ``RepairMeshes`` message carries."""
    from damage_inspection.io.repair_mesh import RangeRepair, RepairMesh

    out = []
    for item in msg.meshes:
        vertices = np.array([(p.x, p.y, p.z) for p in item.mesh.vertices],
                            dtype=np.float64).reshape(-1, 3)
        triangles = np.array([list(t.vertex_indices) for t in item.mesh.triangles],
                             dtype=np.int64).reshape(-1, 3)
        out.append(RangeRepair(int(item.range_id), int(item.kind),
                               RepairMesh(vertices, triangles)))
    return out


def rescans_to_msg(scan_id: str, requests: list[Any], frame_id: str, stamp_ns: int) -> Any:
    """``damage_inspection_msgs/RescanRequests`` of one scan's :class:`rescan.RescanRequest`s
    (``frame_id``: the measurement frame of their directions)."""
    from damage_inspection_msgs.msg import RescanRequest, RescanRequests
    from geometry_msgs.msg import Vector3

    def vector(v: Any) -> Any:
        x, y, z = (0.0, 0.0, 0.0) if v is None else (float(c) for c in v)
        return Vector3(x=x, y=y, z=z)

    items = [RescanRequest(
        reason=r.reason, range_id=int(r.range_id), z_start=float(r.z_start),
        z_end=float(r.z_end), angle_start=float(r.angle_start), angle_end=float(r.angle_end),
        area=float(r.area), sweep=r.sweep, view_direction=vector(r.view_direction),
        sweep_direction=vector(r.sweep_direction)) for r in requests]
    return RescanRequests(header=header(frame_id, stamp_ns), scan_id=scan_id, requests=items)


def msg_to_dict(msg: Any, max_array: int | None = None) -> Any:
    """Any ROS message as plain Python (nested dicts, lists, numbers, strings).

    Parameters
    ----------
    msg : ROS message, or a value inside one
    max_array : int, optional
        Longer arrays are cut to this many items plus a ``"... (N items)"`` marker (for echo).
    """
    if hasattr(msg, "get_fields_and_field_types"):
        return {
            name: msg_to_dict(getattr(msg, name), max_array)
            for name in msg.get_fields_and_field_types()
        }
    if isinstance(msg, (bytes, bytearray, memoryview)):
        msg = list(bytes(msg))
    if isinstance(msg, np.ndarray):
        msg = msg.tolist()
    if hasattr(msg, "tolist") and not isinstance(msg, (str, list)):
        msg = msg.tolist()  # array.array
    if isinstance(msg, (list, tuple)):
        items = [msg_to_dict(v, max_array) for v in msg]
        if max_array is not None and len(items) > max_array:
            return [*items[:max_array], f"... ({len(items)} items)"]
        return items
    if isinstance(msg, float) and not math.isfinite(msg):
        return str(msg)
    return msg
