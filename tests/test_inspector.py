"""The inspector node over real DDS: a planner's Inspect goal plays a bag through the suite and
returns its report with feedback on the way; a live scan started and aborted through the
Trigger services is reported incomplete."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.test_suite_dds import BAGS, start_suite

pytestmark = [pytest.mark.dds, pytest.mark.slow]

CLI = [sys.executable, "-m", "damage_inspection.cli.main"]


def test_an_inspect_goal_plays_the_bag_and_returns_its_report(child_env, tmp_path: Path) -> None:
    launcher, _tap = start_suite(child_env, {}, tmp_path)
    try:
        res = subprocess.run([*CLI, "inspect", str(BAGS / "validation_part.mcap"),
                              "--report", str(tmp_path / "r.json"), "--timeout", "120"],
                             env=child_env, capture_output=True, text=True, timeout=240)
    finally:
        launcher.stop()
    assert res.returncode == 0, res.stdout + res.stderr + (tmp_path / "suite.log").read_text()
    stages = [line.split(":")[0].strip() for line in res.stdout.splitlines()
              if line.startswith("  ") and " lines, " in line]
    assert stages[0] == "replaying" and len(set(stages)) >= 2, stages
    assert "inspect: scan 'validation_part': 2 damage ranges" in res.stdout
    from damage_inspection.core.report import read_report_json

    report = read_report_json(tmp_path / "r.json")
    assert report.scan_id == "validation_part" and len(report.ranges) == 2 and report.complete


def test_a_goal_for_a_bag_that_is_not_there_is_refused(child_env, tmp_path: Path) -> None:
    """The client checks its own side; a goal naming a missing bag on the suite's side is
    rejected by the server (sent here directly)."""
    import rclpy
    from damage_inspection_msgs.action import Inspect
    from rclpy.action import ActionClient
    from rclpy.node import Node

    launcher, _tap = start_suite(child_env, {}, tmp_path)
    rclpy.init()
    node = Node("test_inspect_client")
    try:
        client = ActionClient(node, Inspect, "inspect")
        assert client.wait_for_server(timeout_sec=60)
        sent = client.send_goal_async(Inspect.Goal(bag_path=str(tmp_path / "absent.mcap")))
        rclpy.spin_until_future_complete(node, sent, timeout_sec=30)
        assert sent.result() is not None and not sent.result().accepted
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        launcher.stop()


def _call(node: Any, client: Any, timeout: float = 30.0) -> Any:
    import rclpy
    from std_srvs.srv import Trigger

    assert client.wait_for_service(timeout_sec=timeout)
    future = client.call_async(Trigger.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    assert future.result() is not None
    return future.result()


def test_a_live_scan_started_and_aborted_by_service_is_reported_incomplete(
        child_env, tmp_path: Path) -> None:
    import rclpy
    from damage_inspection_msgs.action import Inspect
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.action import ActionClient
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger

    from damage_inspection.io.pointcloud import xyz_to_cloud
    from damage_inspection.ros.qos import SCAN_LINES, TOPIC_SCAN_LINES
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    scan = simulate_scan(PartSpec(radius=0.01, length=0.02), scan=ScanSpec(target_points=60_000),
                         rng=3)
    lines = [ln for ln in scan.lines if ln.shape[0]]
    half = len(lines) // 2
    launcher, _tap = start_suite(child_env, {}, tmp_path)
    rclpy.init()
    node = Node("test_live_driver")
    feedback: list[Any] = []
    counted: list[int] = []
    try:
        pub = node.create_publisher(PointCloud2, TOPIC_SCAN_LINES, SCAN_LINES)
        start = node.create_client(Trigger, "/inspector/start")
        abort = node.create_client(Trigger, "/inspector/abort")
        client = ActionClient(node, Inspect, "inspect")
        assert client.wait_for_server(timeout_sec=60)
        # A planner waits for the next live scan (no bag, no scan id).
        sent = client.send_goal_async(Inspect.Goal(timeout_s=120.0),
                                      feedback_callback=lambda f: feedback.append(f.feedback))
        rclpy.spin_until_future_complete(node, sent, timeout_sec=30)
        assert sent.result() is not None and sent.result().accepted
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0:
            assert time.monotonic() < deadline, "the cleaner did not subscribe"
            rclpy.spin_once(node, timeout_sec=0.05)
        started = _call(node, start)
        assert started.success and started.message.startswith("scan-")

        def on_diagnostics(msg: Any) -> None:  # the cleaner counts the open scan's lines
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if values.get("open scan") == started.message:
                    counted.append(int(values["open scan lines"]))

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
        time.sleep(0.5)
        for line in lines[:half]:
            pub.publish(xyz_to_cloud(line, "aacmm_base", 0))
            time.sleep(0.002)
        deadline = time.monotonic() + 30
        while not (counted and counted[-1] == half) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        assert counted and counted[-1] == half, counted
        deadline = time.monotonic() + 10  # the inspector's feedback carries the count too
        while not any(f.lines_received == half for f in feedback) and \
                time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        aborted = _call(node, abort)
        assert aborted.success, aborted.message
        result_future = sent.result().get_result_async()
        rclpy.spin_until_future_complete(node, result_future, timeout_sec=120)
        result = result_future.result().result
        assert not _call(node, abort).success  # nothing open any more
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        launcher.stop()
    assert result.success, result.message
    assert result.report.scan_id == started.message and not result.report.complete
    assert any("aborted" in w for w in result.report.warnings), list(result.report.warnings)
    stages = [f.stage for f in feedback]
    assert "scanning" in stages and stages[-1] in ("scanning", "part", "labels", "report")
    assert any(f.lines_received == half and f.stage == "scanning" for f in feedback)
