"""feature_fitter: estimates the nominal cylinder of each cleaned scan (no region of interest).

Robust sample consensus for the axis and radius, then a least-squares refinement with a robust
loss so damage does not pull the nominal (``fitting.estimate_cylinder``). A scan with no
cylinder in it is handed on with ``part_found = false`` and the reason in its warnings.

It works on the even stride of the scan (at most 200 k points, ``fitting.fit_sample``) that the
cleaner sends on ``/inspection/fit_sample`` as soon as the table is clipped, so the fit and the
rest of the cleaning (outliers, duplicates) run at once. The cleaned cloud goes to the slicer
only, which completes the fit over every cleaned point (``pipeline.seat_stage``).
"""

from __future__ import annotations

import time
from typing import Any

from rclpy.node import Node

from damage_inspection.io.messages import estimate_to_fields, header
from damage_inspection.io.pointcloud import cloud_to_xyz
from damage_inspection.pipeline import fit_stage
from damage_inspection.ros.diagnostics import report_scan
from damage_inspection.ros.node_main import HistoryFilter, run_node, stage_failure
from damage_inspection.ros.params import declare_detect_params
from damage_inspection.ros.qos import STAGE, TOPIC_FIT_SAMPLE, TOPIC_PART, relative
from damage_inspection.ros.stage_msgs import timing_fields


class FeatureFitter(Node):
    """CleanedScan (the stride of the scan) -> InspectedPart."""

    def __init__(self) -> None:
        super().__init__("feature_fitter")
        from damage_inspection_msgs.msg import CleanedScan, InspectedPart

        self.params = declare_detect_params(self)
        self._history = HistoryFilter(self)
        self._publisher = self.create_publisher(InspectedPart, relative(TOPIC_PART), STAGE)
        self.create_subscription(CleanedScan, relative(TOPIC_FIT_SAMPLE), self._on_sample, STAGE)

    def _on_sample(self, msg: Any) -> None:
        from damage_inspection_msgs.msg import InspectedPart

        if self._history.is_history(msg, self._on_sample):
            return
        t0 = time.perf_counter()
        sample, _ = cloud_to_xyz(msg.cloud)
        # The fitter's own warnings; the slicer joins the cleaner's.
        warnings: list[str] = [self._history.recovering] if self._history.recovering else []
        try:
            fit = fit_stage(sample, self.params) if sample.shape[0] else None
        except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the node
            warnings.append(stage_failure(self, "cylinder fit", exc))
            fit = None
        if not fit:
            reason = getattr(fit, "reason", "no points left after cleaning")
            warnings.append(f"no cylinder found: {reason}")
        stamp_ns = self.get_clock().now().nanoseconds
        frame_id = msg.header.frame_id or "aacmm_base"
        out = InspectedPart(
            header=header(frame_id, stamp_ns),
            scan_id=msg.scan_id,
            complete=msg.complete,
            warnings=warnings,
            source=msg.source,
            **estimate_to_fields(fit, frame_id, stamp_ns),
            **timing_fields({"fit": time.perf_counter() - t0}),
        )
        self._publisher.publish(out)
        report_scan(self, msg.scan_id, time.perf_counter() - t0, len(warnings), msg.complete)
        if fit:
            self.get_logger().info(
                f"scan {msg.scan_id!r}: R = {fit.radius * 1e3:.4f} mm, noise "
                f"{fit.noise * 1e6:.1f} um (on {sample.shape[0]} points of the stride)")
        else:
            self.get_logger().warning(f"scan {msg.scan_id!r}: {warnings[-1]}")


def main(args: list[str] | None = None) -> None:
    """Console entry point ``feature_fitter``."""
    run_node(FeatureFitter, args)


if __name__ == "__main__":
    main()
