"""slicer_cwt: cuts each part into slices and unwraps them into the deviation map.

Completes the fitter's estimate (found on a stride of the scan mid-cleaning) over every
cleaned point: inliers, the part's extent, the checks that it is a cylinder, the origin seated
on the table (``pipeline.seat_stage``). Then transforms into the part frame, slices along z at
``slice_pitch``, unwraps each slice at ``angle_bins`` samples (chosen from the arc length when
0), regularises it, subtracts the nominal radius, and computes the wavelet-energy features of
every slice (``slicing`` and ``wavelets``), all as array operations over the whole scan.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

from rclpy.node import Node

from damage_inspection.geometry.registration import PASS_FIELD
from damage_inspection.io.messages import estimate_from_msg, header, part_to_msg, table_from_msg
from damage_inspection.io.pointcloud import cloud_field, cloud_to_xyz
from damage_inspection.pipeline import part_estimate, seat_stage, slice_stage, without_no_table
from damage_inspection.ros.diagnostics import report_scan
from damage_inspection.ros.node_main import HistoryFilter, run_node, stage_failure
from damage_inspection.ros.params import declare, declare_detect_params
from damage_inspection.ros.qos import STAGE, TOPIC_CLEANED, TOPIC_PART, TOPIC_SLICES, relative
from damage_inspection.ros.scan_join import ScanJoiner
from damage_inspection.ros.stage_msgs import dmap_to_fields, timing_fields, timing_from


class SlicerCwt(Node):
    """CleanedScan + InspectedPart (joined by scan_id) -> SliceProfiles."""

    def __init__(self) -> None:
        super().__init__("slicer_cwt")
        from damage_inspection_msgs.msg import CleanedScan, InspectedPart, SliceProfiles

        self.params = declare_detect_params(self)
        pending = declare(self, "pending_scans", 4, "scans kept while waiting for their other "
                          "half (cloud or nominal)", 1, 64)
        self._joiner = ScanJoiner(self._on_pair, pending, self._dropped)
        self._publisher = self.create_publisher(SliceProfiles, relative(TOPIC_SLICES), STAGE)
        self._history = HistoryFilter(self)
        self.create_subscription(CleanedScan, relative(TOPIC_CLEANED), self._on_cleaned, STAGE)
        self.create_subscription(InspectedPart, relative(TOPIC_PART), self._on_part, STAGE)

    def _on_cleaned(self, msg: Any) -> None:
        if self._history.is_history(msg, self._on_cleaned):
            return
        # Read the cloud now, not once the nominal has come; a failure is reported with the
        # scan.
        point_pass: Any = None
        try:
            points: Any = cloud_to_xyz(msg.cloud)[0]
        except Exception as exc:  # noqa: BLE001 - reported in _on_pair, as any slicing failure
            points = exc
        else:
            try:
                point_pass = cloud_field(msg.cloud, PASS_FIELD)
            except Exception as exc:  # noqa: BLE001 - the scan is sliced unregistered
                point_pass = exc
        self._joiner.add_first(msg.scan_id, (msg, points, point_pass))

    def _on_part(self, msg: Any) -> None:
        if not self._history.is_history(msg, self._on_part):
            self._joiner.add_second(msg.scan_id, msg)

    def _dropped(self, scan_id: str) -> None:
        self.get_logger().warning(f"scan {scan_id!r}: gave up waiting for its other half")

    def _on_pair(self, cleaned: tuple[Any, Any, Any], msg: Any) -> None:
        from damage_inspection_msgs.msg import SliceProfiles

        cleaned_msg, points, point_pass = cleaned
        t0 = time.perf_counter()
        # The cleaner's account and warnings, then the fitter's own.
        warnings = list(cleaned_msg.warnings) + list(msg.warnings)
        if self._history.recovering:
            warnings.append(self._history.recovering)
        if isinstance(point_pass, Exception):
            warnings.append(f"the cloud's {PASS_FIELD!r} field is unreadable ({point_pass}): "
                            "passes told apart by the point order, if at all")
            point_pass = None
        timing = timing_from(cleaned_msg) | timing_from(msg)
        fields: dict[str, Any] = {"slice_pitch": self.params.slice_pitch}
        part_msg, part_found = msg.part, msg.part_found
        if part_found:
            try:
                if isinstance(points, Exception):
                    raise points
                table = table_from_msg(cleaned_msg)
                # Seat the part with the band the cleaner really clipped.
                params = self.params if table is None else self.params.with_(
                    clean=replace(self.params.clean, table_band=cleaned_msg.table_band))
                fit, cylindrical = seat_stage(estimate_from_msg(msg), points, params, table)
                part = part_estimate(fit)
                part_msg = part_to_msg(part, msg.header.frame_id,
                                       self.get_clock().now().nanoseconds)
                part_found = bool(fit)
                # Completing the fit is the fitter's stage, done here over the cleaned points.
                timing["fit"] = timing.get("fit", 0.0) + time.perf_counter() - t0
                t0 = time.perf_counter()
                if fit:
                    warnings = without_no_table(warnings + fit.warnings)
                    stage = slice_stage(points, part, params, cylindrical, point_pass)
                    del cylindrical
                    warnings += stage.warnings
                    registered = stage.registration
                    if registered is not None and registered.registered:
                        self.get_logger().info(
                            f"scan {msg.scan_id!r}: {registered.registered} passes (from the "
                            f"{registered.passes_from}) registered to the cylinder, largest "
                            f"correction {1e3 * float(registered.max_offset.max()):.3f} mm")
                    fields = dmap_to_fields(stage.dmap, stage.features)
                else:
                    warnings.append(f"no cylinder found: {fit.reason}")
            except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the node
                warnings.append(stage_failure(self, "slicing", exc))
        out = SliceProfiles(
            header=header(msg.header.frame_id, self.get_clock().now().nanoseconds),
            scan_id=msg.scan_id,
            part=part_msg,
            part_found=part_found,
            complete=cleaned_msg.complete,
            warnings=warnings,
            source=cleaned_msg.source,
            **fields,
            **timing_fields(timing | {"slice": time.perf_counter() - t0}),
        )
        self._publisher.publish(out)
        report_scan(self, msg.scan_id, time.perf_counter() - t0, len(warnings),
                    cleaned_msg.complete)
        self.get_logger().info(f"scan {msg.scan_id!r}: {out.slice_count} slices x "
                               f"{out.angle_bins} angles")


def main(args: list[str] | None = None) -> None:
    """Console entry point ``slicer_cwt``."""
    run_node(SlicerCwt, args)


if __name__ == "__main__":
    main()
