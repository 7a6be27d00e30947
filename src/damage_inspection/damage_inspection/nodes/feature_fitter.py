"""feature_fitter: estimates the nominal cylinder of each cleaned scan (no region of interest).

Robust sample consensus for the axis and radius, then a least-squares refinement with a robust
loss so damage does not pull the nominal (``fitting.fit_cylinder``). A scan with no cylinder in
it is handed on with ``part_found = false`` and the reason in its warnings.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np
from rclpy.node import Node

from damage_inspection.cleaning import PlaneFit
from damage_inspection.messages import header, part_to_msg
from damage_inspection.pipeline import fit_stage, part_estimate
from damage_inspection.pointcloud import cloud_to_xyz
from damage_inspection.ros.node_main import HistoryFilter, run_node, stage_failure
from damage_inspection.ros.params import declare_detect_params
from damage_inspection.ros.qos import STAGE, TOPIC_CLEANED, TOPIC_PART
from damage_inspection.ros.stage_msgs import timing_fields, timing_from


class FeatureFitter(Node):
    """CleanedScan -> InspectedPart."""

    def __init__(self) -> None:
        super().__init__("feature_fitter")
        from damage_inspection_msgs.msg import CleanedScan, InspectedPart

        self.params = declare_detect_params(self)
        self._history = HistoryFilter(self)
        self._publisher = self.create_publisher(InspectedPart, TOPIC_PART, STAGE)
        self.create_subscription(CleanedScan, TOPIC_CLEANED, self._on_scan, STAGE)

    def _on_scan(self, msg: Any) -> None:
        from damage_inspection_msgs.msg import InspectedPart

        if self._history.is_history(msg):
            return
        t0 = time.perf_counter()
        points, _ = cloud_to_xyz(msg.cloud)
        warnings = list(msg.warnings)
        table = params = None
        if msg.table_found:
            n = msg.table_normal
            table = PlaneFit(normal=np.array([n.x, n.y, n.z]), offset=msg.table_offset,
                             inlier_count=0, rms=msg.table_rms)
            # Seat the part with the band the cleaner really clipped.
            params = self.params.with_(clean=replace(self.params.clean,
                                                     table_band=msg.table_band))
        try:
            fit = fit_stage(points, params or self.params, table) if points.shape[0] else None
        except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the node
            warnings.append(stage_failure(self, "cylinder fit", exc))
            fit = None
        if fit:
            warnings += fit.warnings
        else:
            reason = getattr(fit, "reason", "no points left after cleaning")
            warnings.append(f"no cylinder found: {reason}")
        part = part_estimate(fit)
        stamp_ns = time.time_ns()
        frame_id = msg.header.frame_id or "aacmm_base"
        out = InspectedPart(
            header=header(frame_id, stamp_ns),
            scan_id=msg.scan_id,
            part=part_to_msg(part, frame_id, stamp_ns),
            part_found=bool(fit),
            complete=msg.complete,
            warnings=warnings,
            source=msg.source,
            **timing_fields(timing_from(msg) | {"fit": time.perf_counter() - t0}),
        )
        self._publisher.publish(out)
        if fit:
            self.get_logger().info(
                f"scan {msg.scan_id!r}: R = {part.radius * 1e3:.4f} mm, length "
                f"{part.length * 1e3:.2f} mm, rms {part.rms_residual * 1e6:.1f} um, "
                f"{part.inlier_count}/{part.point_count} inliers")
        else:
            self.get_logger().warning(f"scan {msg.scan_id!r}: {warnings[-1]}")


def main(args: list[str] | None = None) -> None:
    """Console entry point ``feature_fitter``."""
    run_node(FeatureFitter, args)


if __name__ == "__main__":
    main()
