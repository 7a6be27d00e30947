"""Example CAM-planner client: writes every DamageReport it receives to a JSON file.

Subscribes to ``/inspection/damage_report`` with the report's QoS (reliable, transient local,
depth 10), so it also receives the reports published before it joined. Each report becomes
``<output_dir>/<scan_id>.<n>.report.json`` in the REPORT.json format (mm, degrees).
"""

from __future__ import annotations

import re
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from damage_inspection.core.report import KIND_NAMES, write_report_json
from damage_inspection.io.messages import report_from_msg
from damage_inspection.ros.node_main import run_node
from damage_inspection.ros.qos import DAMAGE_REPORT, TOPIC_DAMAGE_REPORT, relative


class CamPlannerClient(Node):
    """Receives damage reports and files them for a repair planner."""

    def __init__(self) -> None:
        super().__init__("cam_planner_client")
        from damage_inspection_msgs.msg import DamageReport

        self.declare_parameter(
            "output_dir",
            "cam_reports",
            ParameterDescriptor(description="Folder the received reports are written to."),
        )
        self._output_dir = Path(self.get_parameter("output_dir").value)
        self._output_dir.mkdir(parents=True, exist_ok=True)
        self._received = 0
        self.create_subscription(DamageReport, relative(TOPIC_DAMAGE_REPORT), self._on_report,
                                 DAMAGE_REPORT)
        self.get_logger().info(f"writing damage reports to {self._output_dir}")

    def _on_report(self, msg) -> None:  # noqa: ANN001 - a DamageReport message
        report = report_from_msg(msg)
        safe_id = re.sub(r"[^A-Za-z0-9_.-]+", "_", report.scan_id) or "scan"
        path = write_report_json(
            report, self._output_dir / f"{safe_id}.{self._received}.report.json"
        )
        self._received += 1
        kinds = ", ".join(
            f"{KIND_NAMES.get(r.kind, r.kind)} z {r.z_start * 1e3:.2f}-{r.z_end * 1e3:.2f} mm"
            for r in report.ranges
        )
        self.get_logger().info(
            f"report {report.scan_id!r}: {len(report.ranges)} ranges"
            f"{' (' + kinds + ')' if kinds else ''}, complete={report.complete} -> {path}"
        )


def main(args: list[str] | None = None) -> None:
    """Console entry point ``cam_planner_client``."""
    run_node(CamPlannerClient, args)


if __name__ == "__main__":
    main()
