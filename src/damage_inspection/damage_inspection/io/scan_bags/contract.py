"""What a scan bag holds (docs/CONTRACT.md, Scan bags): its topics, message types, marker states
and times, and where a bag's truth file lies."""

from __future__ import annotations

import os
from pathlib import Path

TOPIC_SCAN_LINES = "/aacmm/scan_lines"
TOPIC_SCAN_STATUS = "/aacmm/scan_status"
TOPIC_TRUTH = "/ground_truth/damage_report"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
SCAN_STATUS = "damage_inspection_msgs/msg/ScanStatus"
DAMAGE_REPORT = "damage_inspection_msgs/msg/DamageReport"

#: 2024-01-01T00:00:00Z: a fixed default start, so the same scan gives the same bag bytes.
DEFAULT_START_NS = 1_704_067_200_000_000_000
#: Between a marker and the nearest line, ns (the driver's markers are not simultaneous).
MARKER_GAP_NS = 10_000_000
#: Line period of converted point files: the RS4's 100 lines/s.
CONVERT_LINE_PERIOD_NS = 10_000_000
STATE_NAMES = {0: "STARTED", 1: "COMPLETED", 2: "ABORTED"}
STATE_CODES = {v: k for k, v in STATE_NAMES.items()}


def truth_json_path(bag_path: str | os.PathLike[str]) -> Path:
    """``<bag stem>.truth.json`` beside a bag (``demo.mcap`` -> ``demo.truth.json``)."""
    path = Path(bag_path)
    return path.parent / f"{path.stem}.truth.json"


def default_scan_id(path: Path) -> str:
    return path.name.removesuffix(".mcap") or "scan"


def check_ns(name: str, value: int) -> int:
    value = int(value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0 ns, got {value}")
    return value
