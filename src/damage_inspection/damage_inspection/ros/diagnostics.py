"""``/diagnostics`` of every node of the suite (``diagnostic_msgs/DiagnosticArray``, 1 Hz).

One status a node, named ``damage_inspection: <node>`` with the node's name as hardware id:

- **OK**: waiting for a scan, or the last scan went through whole;
- **WARN**: the last scan came incomplete (lines lost, aborted) or with warnings;
- **ERROR**: a stage failed on the last scan (:func:`node_main.stage_failure`).

Values: scans handled, the last scan's id, the seconds the node spent on it, the number of its
warnings, lines lost (where the node knows), and the last error; a node with a
``diagnostic_values()`` method adds what it returns (the cleaner: its line rate, the open scan,
its lines and points so far, the lines waiting to be cleaned). The topic's QoS is the diagnostics
convention: reliable, volatile, depth 10.
"""

from __future__ import annotations

import math
from typing import Any

from rclpy.node import Node
from rclpy.qos import QoSProfile

from damage_inspection.ros.node_main import steady_timer

TOPIC_DIAGNOSTICS = "/diagnostics"
DIAGNOSTICS_QOS = QoSProfile(depth=10)
PERIOD_S = 1.0


class NodeDiagnostics:
    """The diagnostic status of one node, published every :data:`PERIOD_S`."""

    def __init__(self, node: Node) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

        self._node = node
        self._array = DiagnosticArray
        self._status = DiagnosticStatus
        self._publisher = node.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                                DIAGNOSTICS_QOS)
        self.level = DiagnosticStatus.OK
        self.message = "waiting for a scan"
        self.scans = 0
        self.last_scan = ""
        self.last_seconds = math.nan
        self.last_warnings = 0
        self.lines_lost = 0
        self.last_error = ""
        self._failed_stage = ""  # a stage that failed on the scan in hand
        steady_timer(node, PERIOD_S, self.publish)

    def scan_done(self, scan_id: str, seconds: float, warnings: int = 0, complete: bool = True,
                  lines_lost: int = 0) -> None:
        """A scan went through this node."""
        self.scans += 1
        self.last_scan, self.last_seconds = scan_id, float(seconds)
        self.last_warnings, self.lines_lost = int(warnings), int(lines_lost)
        if self._failed_stage:
            self.level = self._status.ERROR
            self.message = f"{self._failed_stage} failed on scan {scan_id!r}"
            self._failed_stage = ""
        elif not complete or lines_lost:
            self.level, self.message = self._status.WARN, f"scan {scan_id!r} incomplete"
        elif warnings:
            self.level = self._status.WARN
            self.message = f"scan {scan_id!r} with {warnings} warning(s)"
        else:
            self.level, self.message = self._status.OK, f"scan {scan_id!r} done"

    def failed(self, stage: str, error: str) -> None:
        """A stage failed on the scan in hand."""
        self.level, self.message = self._status.ERROR, f"{stage} failed"
        self.last_error = error
        self._failed_stage = stage

    def status(self) -> Any:
        """The node's DiagnosticStatus now."""
        from diagnostic_msgs.msg import KeyValue

        values = {"scans": str(self.scans), "last scan": self.last_scan,
                  "last scan seconds": "" if math.isnan(self.last_seconds)
                  else f"{self.last_seconds:.3f}",
                  "last scan warnings": str(self.last_warnings),
                  "lines lost": str(self.lines_lost), "last error": self.last_error}
        extra = getattr(self._node, "diagnostic_values", None)
        if callable(extra):
            values.update(extra())
        return self._status(level=self.level, name=f"damage_inspection: {self._node.get_name()}",
                            message=self.message, hardware_id=self._node.get_name(),
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])

    def publish(self) -> None:
        """Publish the status now (the timer does, every :data:`PERIOD_S`)."""
        msg = self._array(status=[self.status()])
        msg.header.stamp = self._node.get_clock().now().to_msg()
        self._publisher.publish(msg)


def report_scan(node: Node, scan_id: str, seconds: float, warnings: int = 0,
                complete: bool = True, lines_lost: int = 0) -> None:
    """Tell a node's diagnostics a scan went through (nothing when it has none)."""
    diag = getattr(node, "diagnostics", None)
    if isinstance(diag, NodeDiagnostics):
        diag.scan_done(scan_id, seconds, warnings, complete, lines_lost)
