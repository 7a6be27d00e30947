"""damage_publisher: turns damaged slices into ranges and publishes the DamageReport.

Joins each scan's SliceProfiles (the deviation map) with its SliceLabels (per-slice damage
probability) by ``scan_id``; consecutive damaged slices give the z interval, the map inside
them the angular interval, kind, depths, area and volume (``ranges.extract_ranges``). Publishes
the report (reliable, transient local, depth 10), RViz/Foxglove markers, the part frame on
/tf_static (``part_frame_id`` under the report's frame), each range's repair geometry (the
closed mesh of the material to add or remove, ``io.repair_mesh``) on
/inspection/repair_meshes in the part frame, where a second scan would help on
/inspection/rescan_requests (the report's, ``detect.rescan``), and one log line per range.
With a tolerance (``tolerance_file`` or ``tolerance_mm``) every report carries its verdict.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from rclpy.node import Node

from damage_inspection.core.report import BUMP, KIND_NAMES, DamageReportData
from damage_inspection.core.tolerance import Tolerance, load_tolerance_yaml, verdict
from damage_inspection.detect.rescan import RescanRequest
from damage_inspection.io.messages import (
    header,
    part_from_msg,
    repairs_to_msg,
    report_to_msg,
    rescans_to_msg,
)
from damage_inspection.io.repair_mesh import range_repairs
from damage_inspection.pipeline import Classification, SliceStage, build_report, ranges_stage
from damage_inspection.ros.diagnostics import report_scan
from damage_inspection.ros.marker_geometry import part_transform, range_label_point, range_outline
from damage_inspection.ros.node_main import HistoryFilter, run_node, stage_failure
from damage_inspection.ros.params import declare, declare_detect_params
from damage_inspection.ros.qos import (
    DAMAGE_MARKERS,
    DAMAGE_REPORT,
    REPAIR_MESHES,
    RESCAN_REQUESTS,
    STAGE,
    TF_STATIC,
    TOPIC_DAMAGE_MARKERS,
    TOPIC_DAMAGE_REPORT,
    TOPIC_LABELS,
    TOPIC_REPAIR_MESHES,
    TOPIC_RESCAN_REQUESTS,
    TOPIC_SLICES,
    TOPIC_TF_STATIC,
    relative,
)
from damage_inspection.ros.scan_join import ScanJoiner
from damage_inspection.ros.stage_msgs import dmap_from_msg, timing_from


class DamagePublisher(Node):
    """SliceProfiles + SliceLabels -> DamageReport + MarkerArray + RepairMeshes +
    RescanRequests."""

    def __init__(self) -> None:
        super().__init__("damage_publisher")
        from damage_inspection_msgs.msg import (
            DamageReport,
            RepairMeshes,
            RescanRequests,
            SliceLabels,
            SliceProfiles,
        )
        from visualization_msgs.msg import MarkerArray

        self.params = declare_detect_params(self)
        self.pending_limit = declare(self, "pending_scans", 4, "scans kept while waiting for "
                                     "their other half (slices or labels)", 1, 64)
        namespace = self.get_namespace().strip("/")
        self.part_frame_id = declare(
            self, "part_frame_id", "", "child frame of the part on /tf_static, under the "
            "report's frame; empty: inspected_part (NAMESPACE/inspected_part in a namespace)"
            ) or (f"{namespace}/inspected_part" if namespace else "inspected_part")
        from tf2_msgs.msg import TFMessage

        self._tolerance, self._tolerance_problem = self._declare_tolerance()
        self._tf_pub = self.create_publisher(TFMessage, TOPIC_TF_STATIC, TF_STATIC)
        self._joiner = ScanJoiner(self._publish, self.pending_limit, self._dropped)
        self._history = HistoryFilter(self)
        self._report_pub = self.create_publisher(DamageReport, relative(TOPIC_DAMAGE_REPORT),
                                                 DAMAGE_REPORT)
        self._marker_pub = self.create_publisher(MarkerArray, relative(TOPIC_DAMAGE_MARKERS),
                                                 DAMAGE_MARKERS)
        self._repair_pub = self.create_publisher(RepairMeshes, relative(TOPIC_REPAIR_MESHES),
                                                 REPAIR_MESHES)
        self._rescan_pub = self.create_publisher(
            RescanRequests, relative(TOPIC_RESCAN_REQUESTS), RESCAN_REQUESTS)
        self.create_subscription(SliceProfiles, relative(TOPIC_SLICES), self._on_slices, STAGE)
        self.create_subscription(SliceLabels, relative(TOPIC_LABELS), self._on_labels, STAGE)

    def _declare_tolerance(self) -> tuple[Tolerance | None, str | None]:
        """The acceptance limits the reports are judged by, from ``tolerance_file`` (YAML,
        ``core.tolerance.load_tolerance_yaml``) or ``tolerance_mm`` (one depth limit for dents
        and bumps); (None, None) without either, (None, the reason) when the file is bad."""
        path = declare(self, "tolerance_file", "", "YAML of acceptance limits per kind and per "
                       "zone (docs/CONTRACT.md, Tolerances): each report gets a verdict; "
                       "empty: tolerance_mm")
        limit_mm = declare(self, "tolerance_mm", 0.0, "one depth limit for dents and bumps, "
                           "mm, when no tolerance_file is given; 0: no verdict", 0.0, 100.0)
        try:
            if path:
                return load_tolerance_yaml(path), None
            if limit_mm > 0:
                return Tolerance(dent=limit_mm * 1e-3, bump=limit_mm * 1e-3), None
        except ValueError as exc:
            self.get_logger().error(f"no verdicts: {exc}")
            return None, f"no verdict: the tolerance is not usable ({exc})"
        return None, None

    def _dropped(self, scan_id: str) -> None:
        self.get_logger().warning(f"scan {scan_id!r}: gave up waiting for its other half")

    def _on_slices(self, msg: Any) -> None:
        if not self._history.is_history(msg, self._on_slices):
            self._joiner.add_first(msg.scan_id, msg)

    def _on_labels(self, msg: Any) -> None:
        if not self._history.is_history(msg, self._on_labels):
            self._joiner.add_second(msg.scan_id, msg)

    def _publish(self, slices: Any, labels: Any) -> None:
        t0 = time.perf_counter()
        part = part_from_msg(slices.part)
        warnings = list(slices.warnings) + list(labels.warnings)
        if self._history.recovering:
            warnings.append(self._history.recovering)
        timing = timing_from(labels)
        stage = classification = None
        ranges = []
        if slices.part_found and slices.slice_count and len(labels.damage_probability):
            try:
                dmap, features = dmap_from_msg(slices, part.radius)
                stage = SliceStage(dmap, features)
                classification = Classification(
                    np.asarray(labels.damage_probability, np.float32), labels.detector)
                ranges = ranges_stage(stage, classification, self.params, warnings)
            except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the node
                warnings.append(stage_failure(self, "range extraction", exc))
                stage = classification = None
                ranges = []
        timing["ranges"] = time.perf_counter() - t0
        report = build_report(
            slices.scan_id, part, self.params, stage, classification, ranges,
            complete=slices.complete, warnings=warnings, source=slices.source,
            timing_s=timing)
        if self._tolerance is not None:
            report.extra["verdict"] = verdict(report, self._tolerance)
        elif self._tolerance_problem:
            report.warnings.append(self._tolerance_problem)
        frame_id = slices.header.frame_id or "aacmm_base"
        stamp_ns = self.get_clock().now().nanoseconds
        self._report_pub.publish(report_to_msg(report, frame_id, stamp_ns))
        report_scan(self, report.scan_id, time.perf_counter() - t0, len(report.warnings),
                    report.complete)
        self._marker_pub.publish(self._markers(report, frame_id, stamp_ns))
        if report.part.radius > 0:
            self._tf_pub.publish(self._part_tf(report, frame_id, stamp_ns))
        self._publish_repairs(report, stage, stamp_ns)
        self._publish_rescans(report, frame_id, stamp_ns)
        self._log(report)

    def _publish_repairs(self, report: DamageReportData, stage: SliceStage | None,
                         stamp_ns: int) -> None:
        """The report's repair meshes, in the part frame (none without a map or ranges)."""
        repairs = []
        if stage is not None and report.ranges:
            try:
                repairs = range_repairs(report.ranges, stage.dmap)
            except Exception as exc:  # noqa: BLE001 - the report is out; the meshes are extra
                stage_failure(self, "repair meshes", exc)
        self._repair_pub.publish(repairs_to_msg(report.scan_id, repairs, self.part_frame_id,
                                                stamp_ns))

    def _publish_rescans(self, report: DamageReportData, frame_id: str, stamp_ns: int
                         ) -> None:
        """Where a second scan would help: the requests ``build_report`` made (none without
        a map)."""
        requests = [RescanRequest.from_json(q) for q in report.extra.get("rescan_requests", [])]
        self._rescan_pub.publish(rescans_to_msg(report.scan_id, requests, frame_id, stamp_ns))

    def _part_tf(self, report: DamageReportData, frame_id: str, stamp_ns: int) -> Any:
        """The part frame as a static transform (the last scan's part)."""
        from geometry_msgs.msg import TransformStamped
        from tf2_msgs.msg import TFMessage

        translation, quaternion = part_transform(report.part)
        tf = TransformStamped(header=header(frame_id, stamp_ns),
                              child_frame_id=self.part_frame_id)
        tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = (
            float(v) for v in translation)
        r = tf.transform.rotation
        r.x, r.y, r.z, r.w = (float(v) for v in quaternion)
        return TFMessage(transforms=[tf])

    def _log(self, report: DamageReportData) -> None:
        log = self.get_logger()
        judged = report.extra.get("verdict")
        log.info(f"scan {report.scan_id!r}: {len(report.ranges)} damage ranges, "
                 f"complete={report.complete}, detector={report.detector or '-'}"
                 + (f", verdict {judged['part']}" if judged else ""))
        for rng in report.ranges:
            log.info(
                f"  #{rng.id} {KIND_NAMES.get(rng.kind, rng.kind)}: z {rng.z_start * 1e3:.2f}"
                f"-{rng.z_end * 1e3:.2f} mm, angle {math.degrees(rng.angle_start):.1f}-"
                f"{math.degrees(rng.angle_end):.1f} deg, max depth "
                f"{rng.max_depth * 1e3:.3f} mm, volume {rng.volume * 1e9:.3f} mm3")
        for warning in report.warnings:
            log.warning(f"  {warning}")

    @staticmethod
    def _markers(report: DamageReportData, frame_id: str, stamp_ns: int) -> Any:
        from geometry_msgs.msg import Point
        from visualization_msgs.msg import Marker, MarkerArray

        hdr = header(frame_id, stamp_ns)
        markers = [Marker(header=hdr, ns="damage", id=0, action=Marker.DELETEALL)]
        part = report.part
        if part.radius > 0:
            axis = np.asarray(part.axis_direction, float)
            centre = np.asarray(part.axis_origin, float) + 0.5 * part.length * axis
            nominal = Marker(header=hdr, ns="nominal", id=0, type=Marker.CYLINDER,
                             action=Marker.ADD)
            nominal.pose.position.x, nominal.pose.position.y, nominal.pose.position.z = (
                float(v) for v in centre)
            # Rotate the marker's +z onto the axis (shortest-arc quaternion).
            w = 1.0 + float(axis[2])
            q = np.array([-axis[1], axis[0], 0.0, w]) if w > 1e-9 else np.array([1.0, 0, 0, 0])
            q /= np.linalg.norm(q)
            o = nominal.pose.orientation
            o.x, o.y, o.z, o.w = (float(v) for v in q)
            nominal.scale.x = nominal.scale.y = 2.0 * part.radius
            nominal.scale.z = max(part.length, 1e-6)
            nominal.color.r = nominal.color.g = nominal.color.b = 0.7
            nominal.color.a = 0.25
            markers.append(nominal)
        for rng in report.ranges:
            bump = rng.kind == BUMP
            outline = Marker(header=hdr, ns="damage", id=2 * rng.id + 1, type=Marker.LINE_STRIP,
                             action=Marker.ADD)
            outline.pose.orientation.w = 1.0
            outline.scale.x = 2e-4
            outline.color.r, outline.color.g, outline.color.b = (
                (0.85, 0.1, 0.1) if bump else (0.1, 0.3, 0.9))
            outline.color.a = 1.0
            outline.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                              for p in range_outline(part, rng)]
            label = Marker(header=hdr, ns="damage", id=2 * rng.id + 2,
                           type=Marker.TEXT_VIEW_FACING, action=Marker.ADD)
            px, py, pz = (float(v) for v in range_label_point(part, rng))
            label.pose.position.x, label.pose.position.y, label.pose.position.z = px, py, pz
            label.pose.orientation.w = 1.0
            label.scale.z = 1.5e-3
            label.color.r = label.color.g = label.color.b = label.color.a = 1.0
            label.text = (f"#{rng.id} {KIND_NAMES.get(rng.kind, rng.kind)} "
                          f"{rng.max_depth * 1e3:.2f} mm")
            markers += [outline, label]
        return MarkerArray(markers=markers)


def main(args: list[str] | None = None) -> None:
    """Console entry point ``damage_publisher``."""
    run_node(DamagePublisher, args)


if __name__ == "__main__":
    main()
