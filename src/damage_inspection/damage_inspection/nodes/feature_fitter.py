"""feature_fitter: estimates the nominal cylinder of each cleaned scan (no region of interest).

Robust sample consensus for the axis and radius, then a least-squares refinement with a robust
loss so damage does not pull the nominal (``fitting``). A scan with no cylinder in it is handed
on with ``part_found = false`` and the reason in its warnings.

The axis is found on an even stride of the scan (``pipeline.axis_stage``) that the cleaner sends
ahead on ``/inspection/fit_sample``; the whole cloud arrives meanwhile and the fit is completed
over every point (``pipeline.seat_stage``). Should the whole cloud come first, or the stride
never, the fitter takes the same stride from the whole cloud: the result is the same.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import replace
from typing import Any

import numpy as np
from rclpy.node import Node

from damage_inspection.cleaning import PlaneFit
from damage_inspection.fitting import fit_sample
from damage_inspection.messages import header, part_to_msg
from damage_inspection.pipeline import axis_stage, part_estimate, seat_stage
from damage_inspection.pointcloud import cloud_to_xyz
from damage_inspection.ros.node_main import HistoryFilter, run_node, stage_failure
from damage_inspection.ros.params import declare_detect_params
from damage_inspection.ros.qos import STAGE, TOPIC_CLEANED, TOPIC_FIT_SAMPLE, TOPIC_PART
from damage_inspection.ros.stage_msgs import timing_fields, timing_from

#: Scans whose axis estimate waits for the whole cloud, and scans remembered as done (a stride
#: arriving after its scan was fitted is ignored).
_KEPT_SCANS = 8


class FeatureFitter(Node):
    """CleanedScan (the stride, then the whole scan) -> InspectedPart."""

    def __init__(self) -> None:
        super().__init__("feature_fitter")
        from damage_inspection_msgs.msg import CleanedScan, InspectedPart

        self.params = declare_detect_params(self)
        self._history = HistoryFilter(self)
        self._estimates: OrderedDict[str, tuple[Any, float]] = OrderedDict()
        self._done: OrderedDict[str, None] = OrderedDict()
        self._publisher = self.create_publisher(InspectedPart, TOPIC_PART, STAGE)
        self.create_subscription(CleanedScan, TOPIC_FIT_SAMPLE, self._on_sample, STAGE)
        self.create_subscription(CleanedScan, TOPIC_CLEANED, self._on_scan, STAGE)

    def _axis(self, sample: np.ndarray) -> tuple[Any, float]:
        """The axis estimate (or the failure, as an exception) and the seconds it took."""
        t0 = time.perf_counter()
        try:
            estimate: Any = axis_stage(sample, self.params)
        except Exception as exc:  # noqa: BLE001 - reported with the scan in _on_scan
            estimate = exc
        return estimate, time.perf_counter() - t0

    def _on_sample(self, msg: Any) -> None:
        if self._history.is_history(msg) or msg.scan_id in self._done:
            return
        sample, _ = cloud_to_xyz(msg.cloud)
        self._estimates[msg.scan_id] = self._axis(sample)
        while len(self._estimates) > _KEPT_SCANS:
            self._estimates.popitem(last=False)

    def _on_scan(self, msg: Any) -> None:
        from damage_inspection_msgs.msg import InspectedPart

        if self._history.is_history(msg):
            return
        t0 = time.perf_counter()
        points, _ = cloud_to_xyz(msg.cloud)
        self._done[msg.scan_id] = None
        while len(self._done) > _KEPT_SCANS:
            self._done.popitem(last=False)
        estimate, axis_s = self._estimates.pop(msg.scan_id, (None, 0.0))
        if estimate is None and points.shape[0]:
            estimate, axis_s = self._axis(fit_sample(points))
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
            if isinstance(estimate, Exception):
                raise estimate
            fit = (seat_stage(estimate, points, params or self.params, table)
                   if points.shape[0] else None)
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
        fit_s = axis_s + time.perf_counter() - t0
        out = InspectedPart(
            header=header(frame_id, stamp_ns),
            scan_id=msg.scan_id,
            part=part_to_msg(part, frame_id, stamp_ns),
            part_found=bool(fit),
            complete=msg.complete,
            warnings=warnings,
            source=msg.source,
            **timing_fields(timing_from(msg) | {"fit": fit_s}),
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
