"""The replayer node over real DDS: a bag topic of a type not installed here is left out with a
warning, and the scan's own topics still play (as offline reading does)."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.dds

LINES = 6


def _bag_with_a_foreign_topic(path: Path) -> None:
    """A scan of ``LINES`` lines between its markers, and one message of an unknown type."""
    from damage_inspection_msgs.msg import ScanStatus
    from mcap.writer import Writer
    from rclpy.serialization import serialize_message

    from damage_inspection.io.messages import header
    from damage_inspection.io.pointcloud import xyz_to_cloud

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        status_schema = w.register_schema("damage_inspection_msgs/msg/ScanStatus", "ros2msg", b"")
        lines_schema = w.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", b"")
        foreign_schema = w.register_schema("vendor_msgs/msg/ArmPose", "ros2msg", b"int32 a\n")
        status = w.register_channel("/aacmm/scan_status", "cdr", status_schema)
        lines = w.register_channel("/aacmm/scan_lines", "cdr", lines_schema)
        foreign = w.register_channel("/vendor/arm_pose", "cdr", foreign_schema)
        t = 1_000_000_000

        def add(channel: int, data: bytes) -> None:
            nonlocal t
            t += 10_000_000
            w.add_message(channel, log_time=t, data=data, publish_time=t)

        add(status, serialize_message(ScanStatus(header=header("aacmm_base", t),
                                                 scan_id="foreign-topic",
                                                 state=ScanStatus.STARTED)))
        add(foreign, b"\0\1\0\0\7\0\0\0")
        xyz = np.column_stack([np.linspace(0, 0.01, 50), np.zeros(50), np.zeros(50)])
        for _ in range(LINES):
            add(lines, serialize_message(xyz_to_cloud(xyz.astype(np.float32), "aacmm_base", t)))
        add(status, serialize_message(ScanStatus(header=header("aacmm_base", t),
                                                 scan_id="foreign-topic",
                                                 state=ScanStatus.COMPLETED,
                                                 lines_sent=LINES, points_sent=50 * LINES)))
        w.finish()


def test_a_topic_of_an_unknown_type_is_skipped_and_the_scan_plays(start_process,
                                                                  tmp_path: Path) -> None:
    import rclpy
    from damage_inspection_msgs.msg import ScanStatus
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2

    from damage_inspection.ros.qos import (
        SCAN_LINES,
        SCAN_STATUS,
        TOPIC_SCAN_LINES,
        TOPIC_SCAN_STATUS,
    )

    bag = tmp_path / "foreign_topic.mcap"
    _bag_with_a_foreign_topic(bag)
    rclpy.init()
    node = Node("test_replay_listener")
    lines: list[Any] = []
    markers: list[Any] = []
    try:
        node.create_subscription(PointCloud2, TOPIC_SCAN_LINES, lines.append, SCAN_LINES)
        node.create_subscription(ScanStatus, TOPIC_SCAN_STATUS, markers.append, SCAN_STATUS)
        start_process([sys.executable, "-m", "damage_inspection.nodes.scan_replayer",
                       "--ros-args", "-p", f"bag_path:={bag}", "-p", "rate:=0.0",
                       "-p", "start_delay_s:=0.3"], "replayer")
        deadline = time.monotonic() + 60
        while not any(m.state == ScanStatus.COMPLETED for m in markers):
            assert time.monotonic() < deadline, (tmp_path / "replayer.log").read_text()
            rclpy.spin_once(node, timeout_sec=0.05)
        for _ in range(20):  # lines still in flight behind the marker
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert len(lines) == LINES
    assert [m.scan_id for m in markers] == ["foreign-topic", "foreign-topic"]
    deadline = time.monotonic() + 10
    log = tmp_path / "replayer.log"
    while "replayed" not in log.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    text = log.read_text()
    assert "/vendor/arm_pose: unknown schema" in text and "skipped" in text, text
