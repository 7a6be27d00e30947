"""``damage-inspect publish-report REPORT.json``: publish a stored report on the live topic.

For CAM-planner developers: replays a REPORT.json (or a simulator's SCAN.truth.json) as a
latched ``/inspection/damage_report``, so a planner can be tested without a scanner or the
pipeline. Keeps publishing (latched) until Ctrl-C or ``--duration`` seconds.
"""

from __future__ import annotations

import time
from pathlib import Path

import rclpy
from rclpy.node import Node

from damage_inspection.core.report import read_report_json
from damage_inspection.io.messages import report_to_msg
from damage_inspection.ros.env import ensure_ament_prefix
from damage_inspection.ros.qos import DAMAGE_REPORT, TOPIC_DAMAGE_REPORT, relative


def publish_report(path: Path, frame_id: str, duration_s: float) -> int:
    """Publish the report at ``path`` once (latched) and keep serving it."""
    from damage_inspection_msgs.msg import DamageReport

    report = read_report_json(path)
    ensure_ament_prefix()
    rclpy.init()
    node = Node("report_publisher")
    try:
        publisher = node.create_publisher(DamageReport, relative(TOPIC_DAMAGE_REPORT),
                                          DAMAGE_REPORT)
        publisher.publish(report_to_msg(report, frame_id, node.get_clock().now().nanoseconds))
        node.get_logger().info(
            f"published {report.scan_id!r} ({len(report.ranges)} ranges) from {path}"
        )
        start = time.monotonic()
        while duration_s <= 0 or time.monotonic() - start < duration_s:
            rclpy.spin_once(node, timeout_sec=0.1)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
