"""QoS of every topic of the suite, stated in one place (docs/CONTRACT.md, Topics)."""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

#: /aacmm/scan_lines: reliable, and KEEP_ALL so the writer's history never overwrites a line
#: that was not yet acknowledged (KEEP_LAST lost 60 % of lines in the measurements of the notes).
SCAN_LINES = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: The same, best effort: what a scanner driver publishing with the sensor-data profile can
#: connect to (a reliable subscription cannot match a best-effort publisher). Reliable
#: publishers match it too, delivered best effort; lines lost on the way are counted against
#: COMPLETED's announced count, as always.
SCAN_LINES_BEST_EFFORT = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

#: The cleaner's ``scan_lines_reliability`` parameter: its values and their profiles.
SCAN_LINES_BY_RELIABILITY = {"reliable": SCAN_LINES, "best_effort": SCAN_LINES_BEST_EFFORT}

#: /aacmm/scan_status: reliable, transient local, so a late cleaner still learns a scan started.
SCAN_STATUS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: Internal whole-scan stage topics: reliable, keep the last 4 (a scan is one message a stage),
#: transient local so a stage node still starting up (the classifier loads torch) gets the scan
#: it missed; history from before a node (re)started is dropped by ``ros.node_main.is_history``.
STAGE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=4,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: /inspection/damage_report: reliable, transient local, depth 10: a CAM planner that joins late
#: still gets the last reports.
DAMAGE_REPORT = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: /inspection/repair_meshes: as the report (reliable, transient local, depth 10), so a planner
#: joining late gets the geometry of the reports it gets.
REPAIR_MESHES = DAMAGE_REPORT
#: /inspection/rescan_requests: as the report.
RESCAN_REQUESTS = DAMAGE_REPORT

#: /tf_static: tf2's static broadcaster profile (reliable, transient local, depth 1).
TF_STATIC = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: /inspection/damage_markers: reliable, transient local (RViz/Foxglove joining late see them).
DAMAGE_MARKERS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# The topics as the contract and the bags name them: absolute, the names with no namespace.
# Nodes subscribe and publish them as relative names (:func:`relative`), so a node started
# in a namespace (``damage-inspect run --namespace arm1``) uses /arm1/aacmm/scan_lines.
TOPIC_SCAN_LINES = "/aacmm/scan_lines"
#: The part frame of the last report, for RViz and planners (global, as tf2 has it).
TOPIC_TF_STATIC = "/tf_static"
TOPIC_SCAN_STATUS = "/aacmm/scan_status"
TOPIC_CLEANED = "/inspection/cleaned_cloud"
#: An even stride of each cleaned scan (CleanedScan, at most 200 k points) for the fitter, sent
#: ahead of the whole cloud, which only the slicer needs.
TOPIC_FIT_SAMPLE = "/inspection/fit_sample"
TOPIC_PART = "/inspection/part"
TOPIC_SLICES = "/inspection/slices"
TOPIC_LABELS = "/inspection/slice_labels"
TOPIC_DAMAGE_REPORT = "/inspection/damage_report"
TOPIC_DAMAGE_MARKERS = "/inspection/damage_markers"
#: Each report's repair geometry (RepairMeshes), in the part frame.
TOPIC_REPAIR_MESHES = "/inspection/repair_meshes"
#: Each report's rescan requests (RescanRequests): where a second sweep would help, and how.
TOPIC_RESCAN_REQUESTS = "/inspection/rescan_requests"


def relative(topic: str) -> str:
    """``topic`` as a node names it: relative, so that the node's namespace applies (in the
    root namespace it resolves to the absolute name itself)."""
    return topic.lstrip("/")
