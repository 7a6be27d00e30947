"""``/diagnostics`` of the nodes: OK while waiting or after a whole scan, WARN on an incomplete
scan or one with warnings, ERROR when a stage failed on it."""

from __future__ import annotations

import sys
import time
from typing import Any

import pytest

pytestmark = pytest.mark.dds


def test_the_status_follows_the_scans() -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.node import Node

    from damage_inspection.ros.diagnostics import NodeDiagnostics

    rclpy.init()
    node = Node("diag_test")
    try:
        diag = NodeDiagnostics(node)
        status = diag.status()
        assert (status.level, status.message) == (DiagnosticStatus.OK, "waiting for a scan")
        assert status.name == "damage_inspection: diag_test"
        diag.scan_done("a", 0.25)
        assert diag.status().level == DiagnosticStatus.OK
        diag.scan_done("b", 0.25, warnings=2)
        assert diag.status().level == DiagnosticStatus.WARN
        diag.scan_done("c", 0.25, complete=False, lines_lost=3)
        values = {kv.key: kv.value for kv in diag.status().values}
        assert diag.status().level == DiagnosticStatus.WARN and values["lines lost"] == "3"
        diag.failed("slicing", "slicing failed on this scan (ValueError: x)")
        diag.scan_done("d", 0.1, warnings=1)  # the failure's warning travels with the scan
        status = diag.status()
        assert status.level == DiagnosticStatus.ERROR and "slicing failed" in status.message
        values = {kv.key: kv.value for kv in status.values}
        assert values["scans"] == "4" and values["last scan"] == "d"
        assert "ValueError" in values["last error"]
        diag.scan_done("e", 0.1)  # the next whole scan clears it
        assert diag.status().level == DiagnosticStatus.OK
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def test_a_running_node_publishes_its_status(start_process) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from damage_inspection.ros.diagnostics import DIAGNOSTICS_QOS, TOPIC_DIAGNOSTICS

    start_process([sys.executable, "-m", "damage_inspection.nodes.cleaner"], "cleaner")
    rclpy.init()
    node = Node("diag_listener")
    got: list[Any] = []
    try:
        node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, got.append,
                                 DIAGNOSTICS_QOS)
        deadline = time.monotonic() + 60
        mine: list[Any] = []
        while not mine and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
            mine = [s for a in got for s in a.status if s.name == "damage_inspection: cleaner"]
        assert mine, "no diagnostics from the cleaner"
        assert mine[0].message == "waiting for a scan" and mine[0].hardware_id == "cleaner"
        # The cleaner adds its stream's figures: line rate, the open scan, lines waiting.
        values = {kv.key: kv.value for kv in mine[0].values}
        assert float(values["line rate (lines/s)"]) == 0.0 and values["open scan"] == ""
        assert values["open scan lines"] == values["lines waiting"] == "0"
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
