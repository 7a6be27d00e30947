"""The feature_fitter node over real DDS: from the stride of a scan alone it gives the nominal
that ``detect``'s fit stage gives, and the slicer's completion of it over every point (from
the message) is ``detect``'s too."""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
import pytest

from damage_inspection.fitting import FIT_SAMPLE_POINTS, fit_sample
from damage_inspection.pipeline import DetectParams, clean_stage, fit_stage, seat_stage
from damage_inspection.simulator import PartSpec, ScanSpec, simulate_scan

pytestmark = pytest.mark.dds


@pytest.fixture(scope="module")
def cleaned():
    """A cleaned scan (with its table) larger than the stride, so the stride is a real one."""
    scan = simulate_scan(PartSpec(radius=0.011, length=0.03),
                         scan=ScanSpec(target_points=int(1.6 * FIT_SAMPLE_POINTS)), rng=21)
    result = clean_stage(np.asarray(scan.points(), np.float32), DetectParams())
    assert result.points.shape[0] > FIT_SAMPLE_POINTS and result.table is not None
    return result


def _stride_msg(points: np.ndarray, scan_id: str) -> Any:
    from damage_inspection_msgs.msg import CleanedScan

    from damage_inspection.messages import header
    from damage_inspection.pointcloud import xyz_to_cloud

    stamp = time.time_ns()
    return CleanedScan(header=header("aacmm_base", stamp), scan_id=scan_id,
                       cloud=xyz_to_cloud(points, "aacmm_base", stamp), complete=True,
                       warnings=["carried"])


def test_fitter_fits_the_stride_as_detect_does(start_process, cleaned) -> None:
    import rclpy
    from damage_inspection_msgs.msg import CleanedScan, InspectedPart
    from rclpy.node import Node

    from damage_inspection.messages import fit_from_msg
    from damage_inspection.ros.qos import STAGE, TOPIC_FIT_SAMPLE, TOPIC_PART

    params = DetectParams()
    stride = fit_sample(cleaned.points)
    want = fit_stage(stride, params)
    start_process([sys.executable, "-m", "damage_inspection.nodes.feature_fitter"], "fitter")
    rclpy.init()
    node = Node("test_fitter_feeder")
    got: dict[str, Any] = {}
    try:
        pub = node.create_publisher(CleanedScan, TOPIC_FIT_SAMPLE, STAGE)
        node.create_subscription(InspectedPart, TOPIC_PART,
                                 lambda m: got.__setitem__(m.scan_id, m), STAGE)
        deadline = time.monotonic() + 60
        while not (pub.get_subscription_count() and node.count_publishers(TOPIC_PART)):
            assert time.monotonic() < deadline, "the fitter node did not come up"
            rclpy.spin_once(node, timeout_sec=0.05)
        pub.publish(_stride_msg(stride, "part"))
        pub.publish(_stride_msg(np.zeros((0, 3), np.float32), "empty"))
        while got.keys() != {"part", "empty"}:
            assert time.monotonic() < deadline + 60, f"InspectedParts: got {sorted(got)}"
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()

    msg = got["part"]
    assert msg.part_found and msg.complete
    assert msg.warnings[0] == "carried"
    assert dict(zip(msg.stage_names, msg.stage_seconds, strict=True))["fit"] > 0.0
    fit = fit_from_msg(msg)
    for name in ("radius", "length", "rms_residual", "form_error", "noise",
                 "inlier_threshold", "arc_coverage"):
        assert getattr(fit, name) == pytest.approx(getattr(want, name), abs=1e-12), name
    np.testing.assert_allclose(fit.origin, want.origin, atol=1e-12)
    np.testing.assert_allclose(fit.axis, want.axis, atol=1e-12)
    assert (fit.inlier_count, fit.point_count) == (want.inlier_count, stride.shape[0])
    # The slicer completes the message's fit over every point exactly as detect does.
    seated, (z, _, _) = seat_stage(fit, cleaned.points, params, cleaned.table)
    expected, (z_want, _, _) = seat_stage(want, cleaned.points, params, cleaned.table)
    assert seated.length == pytest.approx(expected.length, abs=1e-12)
    np.testing.assert_allclose(seated.origin, expected.origin, atol=1e-12)
    assert seated.point_count == cleaned.points.shape[0]
    np.testing.assert_allclose(z, z_want, atol=1e-9)
    # An empty stride is no crash: a report-able "no cylinder" with the reason.
    empty = got["empty"]
    assert not empty.part_found and empty.part.radius == 0.0
    assert "no cylinder found" in empty.warnings[-1]
