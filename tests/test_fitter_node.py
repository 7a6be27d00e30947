"""The feature_fitter node over real DDS: from the stride of a scan that the cleaner sends once
the table is clipped it gives the estimate ``detect``'s fit stage gives, and the slicer's
completion of it over every cleaned point (from the message) is ``detect``'s too."""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
import pytest

from damage_inspection.geometry.fitting import FIT_SAMPLE_POINTS, fit_cylinder
from damage_inspection.pipeline import DetectParams, clean_stage, fit_stage, seat_stage
from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

pytestmark = pytest.mark.dds


@pytest.fixture(scope="module")
def scan():
    """A scan (its table in view) larger than the stride, so the stride is a real one, and
    the scan cleaned."""
    sim = simulate_scan(PartSpec(radius=0.011, length=0.03),
                        scan=ScanSpec(target_points=int(1.6 * FIT_SAMPLE_POINTS)), rng=21)
    samples: list[np.ndarray] = []
    result = clean_stage(np.asarray(sim.points(), np.float32), DetectParams(),
                         on_sample=samples.append)
    assert result.table is not None and len(samples) == 1
    stride = samples[0]
    # A real stride of the scan with its table clipped (outliers and duplicates still in).
    assert FIT_SAMPLE_POINTS // 2 < stride.shape[0] <= FIT_SAMPLE_POINTS < result.input_count
    return stride, result


def _stride_msg(points: np.ndarray, scan_id: str) -> Any:
    from damage_inspection_msgs.msg import CleanedScan

    from damage_inspection.io.messages import header
    from damage_inspection.io.pointcloud import xyz_to_cloud

    stamp = time.time_ns()
    return CleanedScan(header=header("aacmm_base", stamp), scan_id=scan_id,
                       cloud=xyz_to_cloud(points, "aacmm_base", stamp), complete=True,
                       warnings=["carried"])


def test_fitter_fits_the_stride_as_detect_does(start_process, scan) -> None:
    import rclpy
    from damage_inspection_msgs.msg import CleanedScan, InspectedPart
    from rclpy.node import Node

    from damage_inspection.io.messages import estimate_from_msg
    from damage_inspection.ros.qos import STAGE, TOPIC_FIT_SAMPLE, TOPIC_PART

    stride, cleaned = scan
    params = DetectParams()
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
    assert list(msg.warnings) == []  # its own only: the slicer joins the cleaner's
    assert list(msg.stage_names) == ["fit"] and msg.stage_seconds[0] > 0.0
    estimate = estimate_from_msg(msg)
    assert (estimate.radius, estimate.noise) == (want.radius, want.noise)
    np.testing.assert_array_equal(estimate.centre, want.centre)
    np.testing.assert_array_equal(estimate.axis, want.axis)
    # The slicer completes the message's estimate over the cleaned points as detect does.
    fit, (z, _, _) = seat_stage(estimate, cleaned.points, params, cleaned.table)
    expected, (z_want, _, _) = seat_stage(want, cleaned.points, params, cleaned.table)
    assert fit and fit.radius == expected.radius and fit.length == expected.length
    np.testing.assert_array_equal(fit.origin, expected.origin)
    assert fit.point_count == cleaned.points.shape[0]
    np.testing.assert_array_equal(z, z_want)
    # The table and clutter in the stride do not pull it: as good as a fit of the cleaned scan.
    assert abs(fit.radius - fit_cylinder(cleaned.points, 1).radius) < 1e-6
    assert abs(fit.radius - 0.011) < 10e-6
    # An empty stride is no crash: a report-able "no cylinder" with the reason.
    empty = got["empty"]
    assert not empty.part_found and empty.part.radius == 0.0
    assert "no cylinder found" in empty.warnings[-1]
