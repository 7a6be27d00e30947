"""Example CAM-planner client: writes every DamageReport it receives to a JSON file.

Subscribes to ``/inspection/damage_report`` with the report's QoS (reliable, transient local,
depth 10), so it also receives the reports published before it joined. Each report becomes
``<output_dir>/<scan_id>.<n>.report.json`` in the REPORT.json format (mm, degrees). The repair
geometry of each scan (``/inspection/repair_meshes``, same QoS) becomes
``<output_dir>/<scan_id>.<n>.range<id>.ply`` (metres) and ``.stl`` (mm), part frame: what a
CAM planner machines away or deposits.
"""

from __future__ import annotations

import re
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from damage_inspection.core.report import KIND_NAMES, write_report_json
from damage_inspection.io.messages import repairs_from_msg, report_from_msg
from damage_inspection.io.repair_mesh import write_ply_mesh, write_stl
from damage_inspection.ros.node_main import run_node
from damage_inspection.ros.qos import (
    DAMAGE_REPORT,
    REPAIR_MESHES,
    TOPIC_DAMAGE_REPORT,
    TOPIC_REPAIR_MESHES,
    relative,
)


def _safe(scan_id: str) -> str:
    """A scan id as a file name's stem."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", scan_id) or "scan"


class CamPlannerClient(Node):
    """Receives damage reports and files them for a repair planner."""

    def __init__(self) -> None:
        super().__init__("cam_planner_client")
        from damage_inspection_msgs.msg import DamageReport, RepairMeshes

        self.declare_parameter(
            "output_dir",
            "cam_reports",
            ParameterDescriptor(description="Folder the received reports are written to."),
        )
        self._output_dir = Path(self.get_parameter("output_dir").value)
        self._output_dir.mkdir(parents=True, exist_ok=True)
        self._received = 0
        self._meshes_received = 0
        self.create_subscription(DamageReport, relative(TOPIC_DAMAGE_REPORT), self._on_report,
                                 DAMAGE_REPORT)
        self.create_subscription(RepairMeshes, relative(TOPIC_REPAIR_MESHES), self._on_meshes,
                                 REPAIR_MESHES)
        self.get_logger().info(f"writing damage reports to {self._output_dir}")

    def _on_report(self, msg) -> None:  # noqa: ANN001 - a DamageReport message
        report = report_from_msg(msg)
        safe_id = _safe(report.scan_id)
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

    def _on_meshes(self, msg) -> None:  # noqa: ANN001 - a RepairMeshes message
        stem = f"{_safe(msg.scan_id)}.{self._meshes_received}"
        self._meshes_received += 1
        written = []
        for repair in repairs_from_msg(msg):
            base = f"{stem}.range{repair.range_id}"
            write_ply_mesh(repair.mesh, self._output_dir / f"{base}.ply")
            write_stl(repair.mesh, self._output_dir / f"{base}.stl")
            written.append(f"range {repair.range_id} {repair.mesh.volume * 1e9:.3f} mm3")
        self.get_logger().info(
            f"repair meshes {msg.scan_id!r} (frame {msg.header.frame_id}): "
            f"{', '.join(written) or 'none'} -> {self._output_dir / stem}.range*.ply/.stl")


def main(args: list[str] | None = None) -> None:
    """Console entry point ``cam_planner_client``."""
    run_node(CamPlannerClient, args)


if __name__ == "__main__":
    main()
