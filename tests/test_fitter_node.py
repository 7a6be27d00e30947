"""The feature_fitter node over real DDS: the stride sent ahead and the whole cloud give the
same nominal as ``detect``'s fit stage, whichever arrives first, and without the stride."""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
import pytest

from damage_inspection.fitting import FIT_SAMPLE_POINTS, fit_sample
from damage_inspection.pipeline import DetectParams, clean_stage, fit_stage
from damage_inspection.simulator import PartSpec, ScanSpec, simulate_scan

pytestmark = pytest.mark.dds


@pytest.fixture(scope="module")
def cleaned_points() -> np.ndarray:
    """A cleaned scan larger than the stride, so the fitter's two inputs really differ."""
    scan = simulate_scan(PartSpec(radius=0.011, length=0.03),
                         scan=ScanSpec(target_points=int(1.6 * FIT_SAMPLE_POINTS)), rng=21)
    points = clean_stage(np.asarray(scan.points(), np.float32), DetectParams()).points
    assert points.shape[0] > FIT_SAMPLE_POINTS
    return points


def _cleaned_msg(points: np.ndarray, scan_id: str) -> Any:
    from damage_inspection_msgs.msg import CleanedScan

    from damage_inspection.messages import header
    from damage_inspection.pointcloud import xyz_to_cloud

    stamp = time.time_ns()
    return CleanedScan(header=header("aacmm_base", stamp), scan_id=scan_id,
                       cloud=xyz_to_cloud(points, "aacmm_base", stamp), complete=True)


def test_fitter_gives_detects_nominal_with_and_without_the_stride(
    start_process, cleaned_points: np.ndarray
) -> None:
    import rclpy
    from damage_inspection_msgs.msg import CleanedScan, InspectedPart
    from rclpy.node import Node

    from damage_inspection.ros.qos import STAGE, TOPIC_CLEANED, TOPIC_FIT_SAMPLE, TOPIC_PART

    want = fit_stage(cleaned_points, DetectParams()).to_part_estimate()
    start_process([sys.executable, "-m", "damage_inspection.nodes.feature_fitter"], "fitter")
    rclpy.init()
    node = Node("test_fitter_feeder")
    got: dict[str, Any] = {}
    try:
        sample_pub = node.create_publisher(CleanedScan, TOPIC_FIT_SAMPLE, STAGE)
        cloud_pub = node.create_publisher(CleanedScan, TOPIC_CLEANED, STAGE)
        node.create_subscription(InspectedPart, TOPIC_PART,
                                 lambda m: got.__setitem__(m.scan_id, m), STAGE)

        def spin_until(done, timeout: float, what: str) -> None:
            deadline = time.monotonic() + timeout
            while not done():
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                rclpy.spin_once(node, timeout_sec=0.05)

        spin_until(lambda: sample_pub.get_subscription_count() and
                   cloud_pub.get_subscription_count() and node.count_publishers(TOPIC_PART),
                   60, "the fitter node")
        # Stride ahead, then the whole cloud: as the cleaner sends them.
        sample_pub.publish(_cleaned_msg(fit_sample(cleaned_points), "ahead"))
        cloud_pub.publish(_cleaned_msg(cleaned_points, "ahead"))
        # Only the whole cloud (the stride lost): the fitter takes the stride itself.
        cloud_pub.publish(_cleaned_msg(cleaned_points, "whole only"))
        # A stride with no whole cloud yet gives nothing: the fit needs every point.
        sample_pub.publish(_cleaned_msg(fit_sample(cleaned_points), "late"))
        spin_until(lambda: {"ahead", "whole only"} <= got.keys(), 60, "two InspectedParts")
        assert "late" not in got
        cloud_pub.publish(_cleaned_msg(cleaned_points, "late"))
        spin_until(lambda: "late" in got, 60, "the late scan's InspectedPart")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()

    for scan_id, msg in got.items():
        assert msg.part_found, scan_id
        part = msg.part
        assert part.radius == pytest.approx(want.radius, abs=1e-12), scan_id
        assert part.length == pytest.approx(want.length, abs=1e-12), scan_id
        np.testing.assert_allclose(
            [part.axis_origin.x, part.axis_origin.y, part.axis_origin.z], want.axis_origin,
            atol=1e-12)
        np.testing.assert_allclose(
            [part.axis_direction.x, part.axis_direction.y, part.axis_direction.z],
            want.axis_direction, atol=1e-12)
        assert (part.inlier_count, part.point_count) == (want.inlier_count, want.point_count)
        assert part.point_count == cleaned_points.shape[0]
        assert dict(zip(msg.stage_names, msg.stage_seconds, strict=True))["fit"] > 0.0
