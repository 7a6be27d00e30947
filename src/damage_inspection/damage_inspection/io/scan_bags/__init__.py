"""Scan bags: simulated scans and point files to rosbag2 MCAP, and scan bags back to lines.

A scan bag holds what the scanner driver would publish (docs/CONTRACT.md, Scan bags):

- ``/aacmm/scan_status`` ``ScanStatus`` STARTED (``lines_sent = points_sent = 0``);
- ``/aacmm/scan_lines`` one ``sensor_msgs/PointCloud2`` per laser line (fields x y z FLOAT32,
  frame ``aacmm_base``, metres), header stamp = log time = the line's time at the scanner's
  line rate;
- ``/aacmm/scan_status`` COMPLETED with the lines and points written;
- for simulated scans, ``/ground_truth/damage_report`` (``DamageReport``, detector
  ``"ground_truth"``) and ``<bag stem>.truth.json`` beside the bag (REPORT.json layout plus a
  ``simulation`` key with every parameter of the simulation, millimetres and degrees).

Reading (:func:`read_scan_lines`, :func:`feed_bag_to_assembler`) goes through one event stream
that sees the bag as the cleaner node sees the replayed topics: a bag without ScanStatus markers
gets STARTED before its first line and COMPLETED after its last (as ``scan_replayer`` does), a
truncated or corrupt bag ends its open scan with ABORTED, and a line message that cannot be read
is counted with its reason, not fatal. Messages are deserialised one at a time (streaming);
laser lines straight from their CDR (:func:`reading.cloud_from_cdr`, rclpy when that declines).

ROS message packages are imported lazily; the module itself imports no rclpy.
"""

from damage_inspection.io.scan_bags.contract import (
    DAMAGE_REPORT,
    DEFAULT_START_NS,
    POINTCLOUD2,
    SCAN_STATUS,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    TOPIC_TRUTH,
    truth_json_path,
)
from damage_inspection.io.scan_bags.reading import (
    BagFeedInfo,
    ScanFromBag,
    StatusMarker,
    bag_scan_ids,
    feed_bag_to_assembler,
    read_scan_lines,
)
from damage_inspection.io.scan_bags.writing import (
    KINDS,
    ConvertSummary,
    convert_point_file,
    damage_to_json,
    random_damages,
    simulation_record,
    write_scan_bag,
    write_scan_sequence_bag,
)

__all__ = [
    "DAMAGE_REPORT",
    "DEFAULT_START_NS",
    "KINDS",
    "POINTCLOUD2",
    "SCAN_STATUS",
    "TOPIC_SCAN_LINES",
    "TOPIC_SCAN_STATUS",
    "TOPIC_TRUTH",
    "BagFeedInfo",
    "ConvertSummary",
    "ScanFromBag",
    "StatusMarker",
    "bag_scan_ids",
    "convert_point_file",
    "damage_to_json",
    "feed_bag_to_assembler",
    "random_damages",
    "read_scan_lines",
    "simulation_record",
    "truth_json_path",
    "write_scan_bag",
    "write_scan_sequence_bag",
]
