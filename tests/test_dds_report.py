"""DamageReports cross process boundaries over real DDS with every field intact."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.core.report import (
    BUMP,
    DENT,
    DamageRange,
    DamageReportData,
    PartEstimate,
    read_report_json,
    write_report_json,
)
from tests.conftest import wait_for

pytestmark = pytest.mark.dds


def sample_report() -> DamageReportData:
    """A report exercising every field: three ranges, one wrapping through angle 0."""
    ranges = [
        DamageRange(
            id=0, kind=DENT, z_start=0.0102, z_end=0.01425, angle_start=1.3963,
            angle_end=1.7715, max_depth=8.0e-4, mean_depth=4.1e-4, area=3.12e-5,
            volume=1.27e-8, slice_start=204, slice_end=284, confidence=0.98,
        ),
        DamageRange(
            id=1, kind=BUMP, z_start=0.002, z_end=0.0031, angle_start=6.1, angle_end=0.25,
            max_depth=1.5e-4, mean_depth=6.0e-5, area=2.0e-6, volume=1.1e-10,
            slice_start=40, slice_end=61, confidence=0.75,
        ),
        DamageRange(
            id=2, kind=DENT, z_start=0.03, z_end=0.0305, angle_start=3.0, angle_end=3.2,
            max_depth=2.5e-5, mean_depth=1.0e-5, area=1.0e-7, volume=1.0e-12,
            slice_start=600, slice_end=609, confidence=0.51,
        ),
    ]
    rng = np.random.default_rng(7)
    return DamageReportData(
        scan_id="validation-part-0001",
        part=PartEstimate(
            axis_origin=(0.101, -0.052, 0.0031), axis_direction=(0.1, 0.2, 0.9746794),
            radius=0.01251, length=0.035, rms_residual=1.2e-5, form_error=5.0e-5,
            inlier_count=812345, point_count=830000,
        ),
        slice_pitch=5e-5,
        slice_count=700,
        ranges=ranges,
        complete=False,
        warnings=["lost 3 of 1200 lines (0.25 %)", "table plane not found"],
        source="bags/validation_part.mcap",
        detector="lstm",
        slice_damage_probability=rng.random(700).round(4).tolist(),
        timing_s={"clean": 0.21, "fit": 0.12, "slice": 0.09},
    )


def test_report_reaches_a_subscriber_in_another_process(start_process, tmp_path: Path) -> None:
    import rclpy
    from damage_inspection_msgs.msg import DamageReport
    from rclpy.node import Node

    from damage_inspection.ros.qos import DAMAGE_REPORT, TOPIC_DAMAGE_REPORT

    expected = sample_report()
    path = write_report_json(expected, tmp_path / "sample.report.json")
    # The JSON keeps 4-5 significant decimals in mm; compare with what was written.
    expected = read_report_json(path)
    start_process(
        [sys.executable, "-m", "damage_inspection.cli.main", "publish-report", path,
         "--frame-id", "aacmm_base"],
        "publisher",
    )
    rclpy.init()
    node = Node("test_report_subscriber")
    got: list[DamageReport] = []
    try:
        node.create_subscription(DamageReport, TOPIC_DAMAGE_REPORT, got.append, DAMAGE_REPORT)
        deadline = time.monotonic() + 30
        while not got and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert got, "no DamageReport arrived within 30 s"
    msg = got[0]

    assert msg.header.frame_id == "aacmm_base"
    assert msg.header.stamp.sec > 1_600_000_000
    assert msg.scan_id == expected.scan_id
    assert msg.slice_pitch == pytest.approx(expected.slice_pitch)
    assert msg.slice_count == expected.slice_count
    assert msg.complete is False
    assert list(msg.warnings) == expected.warnings
    assert msg.detector == "lstm"
    assert msg.source == expected.source
    np.testing.assert_allclose(
        msg.slice_damage_probability, expected.slice_damage_probability, atol=1e-6
    )
    assert dict(zip(msg.stage_names, msg.stage_seconds, strict=True)) == pytest.approx(
        expected.timing_s
    )
    part, want = msg.part, expected.part
    assert part.header.frame_id == "aacmm_base"
    assert part.shape == "cylinder"
    assert (part.axis_origin.x, part.axis_origin.y, part.axis_origin.z) == pytest.approx(
        want.axis_origin
    )
    assert (part.axis_direction.x, part.axis_direction.y, part.axis_direction.z) == (
        pytest.approx(want.axis_direction)
    )
    for name in ("radius", "length", "rms_residual", "form_error"):
        assert getattr(part, name) == pytest.approx(getattr(want, name)), name
    assert part.inlier_count == want.inlier_count
    assert part.point_count == want.point_count

    assert len(msg.ranges) == 3
    for got_range, want_range in zip(msg.ranges, expected.ranges, strict=True):
        for name in ("id", "kind", "slice_start", "slice_end"):
            assert getattr(got_range, name) == getattr(want_range, name), name
        for name in ("z_start", "z_end", "angle_start", "angle_end", "max_depth",
                     "mean_depth", "area", "volume"):
            assert getattr(got_range, name) == pytest.approx(getattr(want_range, name)), name
        assert got_range.confidence == pytest.approx(want_range.confidence, abs=1e-6)
    wrapped = msg.ranges[1]
    assert wrapped.angle_end < wrapped.angle_start
    assert wrapped.kind == BUMP


def test_late_cam_planner_still_receives_the_latched_report(
    start_process, tmp_path: Path
) -> None:
    expected = sample_report()
    path = write_report_json(expected, tmp_path / "sample.report.json")
    publisher = start_process(
        [sys.executable, "-m", "damage_inspection.cli.main", "publish-report", path], "publisher"
    )
    # Let the publisher come up and publish before the planner exists.
    wait_for(
        lambda: "published" in (tmp_path / "publisher.log").read_text(), 30, "the publish"
    )
    assert publisher.poll() is None
    out_dir = tmp_path / "planner"
    start_process(
        [sys.executable, "-m", "damage_inspection.nodes.cam_planner_client",
         "--ros-args", "-p", f"output_dir:={out_dir}"],
        "cam_planner_client",
    )
    wait_for(lambda: any(out_dir.glob("*.report.json")), 30, "the planner's report file")
    files = sorted(out_dir.glob("*.report.json"))
    assert [f.name for f in files] == ["validation-part-0001.0.report.json"]
    got = read_report_json(files[0])
    want = read_report_json(path)
    assert got.scan_id == want.scan_id
    assert got.complete is False
    assert got.warnings == want.warnings
    assert len(got.ranges) == len(want.ranges)
    for a, b in zip(got.ranges, want.ranges, strict=True):
        assert (a.id, a.kind, a.slice_start, a.slice_end) == (
            b.id, b.kind, b.slice_start, b.slice_end
        )
        assert math.isclose(a.z_start, b.z_start, abs_tol=1e-9)
        assert math.isclose(a.angle_end, b.angle_end, abs_tol=1e-6)
        assert math.isclose(a.volume, b.volume, rel_tol=1e-3)
    assert got.part.radius == pytest.approx(want.part.radius)
    np.testing.assert_allclose(
        got.slice_damage_probability, want.slice_damage_probability, atol=1e-4
    )


def test_cam_planner_writes_the_latched_repair_meshes(start_process, tmp_path: Path) -> None:
    """A RepairMeshes published before the planner joins becomes its PLY (m) and STL (mm)."""
    import rclpy
    from damage_inspection_msgs.msg import RepairMeshes
    from plyfile import PlyData
    from rclpy.node import Node

    from damage_inspection.io.messages import repairs_to_msg
    from damage_inspection.io.repair_mesh import RangeRepair, RepairMesh
    from damage_inspection.ros.qos import REPAIR_MESHES, TOPIC_REPAIR_MESHES

    vertices = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0], [0, 0, 1e-3]], np.float64)
    tet = RepairMesh(vertices, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    rclpy.init()
    node = Node("test_repair_publisher")
    try:
        pub = node.create_publisher(RepairMeshes, TOPIC_REPAIR_MESHES, REPAIR_MESHES)
        pub.publish(repairs_to_msg("part 7", [RangeRepair(2, 0, tet)], "inspected_part", 0))
        out_dir = tmp_path / "planner"
        start_process(
            [sys.executable, "-m", "damage_inspection.nodes.cam_planner_client",
             "--ros-args", "-p", f"output_dir:={out_dir}"],
            "cam_planner_client",
        )
        deadline = time.monotonic() + 30
        while not list(out_dir.glob("*.stl")) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert sorted(f.name for f in out_dir.glob("*.range*")) == [
        "part_7.0.range2.ply", "part_7.0.range2.stl"]
    ply = PlyData.read(str(out_dir / "part_7.0.range2.ply"))
    got = np.column_stack([ply["vertex"][k] for k in "xyz"])
    np.testing.assert_allclose(got, vertices, atol=1e-12)
    assert len(ply["face"]) == 4
    assert (out_dir / "part_7.0.range2.stl").stat().st_size > 84  # header, count, 4 facets
    wait_for(lambda: "repair meshes 'part 7'" in (tmp_path / "cam_planner_client.log")
             .read_text(), 10, "the planner's log line")
