"""Playing a scan bag onto the suite's input topics, for the replayer and the inspector nodes.

A bag's scan topics are published in the node's namespace with the contract's QoS, any other
topic under the name the bag gives it; a bag without markers gets STARTED and COMPLETED
synthesised around its lines; a bag cut inside a scan ends it ABORTED; a topic of a type not
installed here is left out with a warning. With a ``/clock`` publisher the bag's log times are
the clock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from damage_inspection.io.bagio import read_bag
from damage_inspection.io.messages import header, stamp_to_ns
from damage_inspection.ros.node_main import steady_timer
from damage_inspection.ros.qos import (
    DAMAGE_REPORT,
    SCAN_LINES,
    SCAN_STATUS,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    relative,
)

#: The QoS of each topic of the contract a bag may hold; any other: rclpy's default, depth 100.
QOS_BY_TOPIC: dict[str, QoSProfile] = {
    TOPIC_SCAN_LINES: SCAN_LINES,
    TOPIC_SCAN_STATUS: SCAN_STATUS,
    "/ground_truth/damage_report": DAMAGE_REPORT,
}


@dataclass
class PlayedBag:
    """What one play of a bag sent: its scans (ids in order), lines and messages."""

    scan_ids: list[str] = field(default_factory=list)
    lines: int = 0
    messages: int = 0
    synthesised: bool = False
    error: str | None = None
    stopped: bool = False


class BagPlayer:
    """Publishes bags for ``node``; the publishers are made once and kept.

    Parameters
    ----------
    node : rclpy Node
    frame_id : str
        Header frame of synthesised markers.
    publish_clock : bool
        Publish ``/clock`` (best effort, depth 1: rclpy's time source profile) at each
        message's log time, and at 10 Hz while the node lives, so a node matched late still
        learns the time.
    """

    def __init__(self, node: Node, frame_id: str = "aacmm_base",
                 publish_clock: bool = False) -> None:
        self._node = node
        self.frame_id = frame_id
        self._publishers: dict[str, Any] = {}
        self._clock_pub = None
        self._clock_ns: int | None = None
        if publish_clock:
            from rosgraph_msgs.msg import Clock

            self._clock_pub = node.create_publisher(
                Clock, "/clock", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
            steady_timer(node, 0.1, self._tick_clock)

    # -- publishers -----------------------------------------------------------------------
    def publisher(self, topic: str, msg_type: type) -> Any:
        """The publisher of a bag topic (the contract's in the node's namespace)."""
        if topic not in self._publishers:
            qos = QOS_BY_TOPIC.get(topic, QoSProfile(depth=100))
            name = relative(topic) if topic in QOS_BY_TOPIC else topic
            self._publishers[topic] = self._node.create_publisher(msg_type, name, qos)
        return self._publishers[topic]

    def line_subscribers(self) -> int:
        """Subscribers matched on the scan lines."""
        from sensor_msgs.msg import PointCloud2

        return self.publisher(TOPIC_SCAN_LINES, PointCloud2).get_subscription_count()

    def status(self, scan_id: str, state: int, lines: int = 0, points: int = 0,
               stamp_ns: int = 0) -> None:
        """Publish a ScanStatus marker stamped ``stamp_ns`` (0: the node's clock now)."""
        from damage_inspection_msgs.msg import ScanStatus

        stamp_ns = stamp_ns or self._node.get_clock().now().nanoseconds
        msg = ScanStatus(header=header(self.frame_id, stamp_ns),
                         scan_id=scan_id, state=state, lines_sent=lines, points_sent=points)
        self.publisher(TOPIC_SCAN_STATUS, ScanStatus).publish(msg)

    # -- clock ----------------------------------------------------------------------------
    def start_clock(self, bag_path: str | Path) -> None:
        """Set /clock to the bag's start before its first message (with ``publish_clock``)."""
        if self._clock_pub is not None:
            from damage_inspection.io.bagio import bag_summary

            self._clock_ns = bag_summary(bag_path).start_ns

    def _tick_clock(self) -> None:
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        now = self._clock_ns
        if now is not None and self._clock_pub is not None:
            self._clock_pub.publish(Clock(clock=Time(sec=now // 1_000_000_000,
                                                     nanosec=now % 1_000_000_000)))

    # -- play -----------------------------------------------------------------------------
    def play(self, bag_path: str | Path, rate: float = 0.0, scan_id: str = "",
             suffix: str = "", stop: threading.Event | None = None,
             on_line: Callable[[str, int, int], None] | None = None) -> PlayedBag:
        """Publish the bag once; returns what was sent.

        Parameters
        ----------
        bag_path : path
        rate : float
            1: the recorded timing; 0: as fast as the subscribers take the lines.
        scan_id : str
            Id of synthesised markers (default: the bag's file name without ``.mcap``).
        suffix : str
            Appended to every scan id (a looping replay: ``-<n>``).
        stop : threading.Event, optional
            Set to stop between two messages.
        on_line : callable, optional
            ``(scan_id, lines, points)`` of the open scan after each line sent.
        """
        from damage_inspection_msgs.msg import ScanStatus

        stop = stop or threading.Event()
        log = self._node.get_logger()
        reader = read_bag(bag_path, strict=False, skip_unknown=True)
        played = PlayedBag()
        current = (scan_id or Path(bag_path).name.removesuffix(".mcap")) + suffix
        recorded_markers = False
        scan_open = False  # a STARTED (recorded or synthesised) not yet ended
        lines = points = 0  # of the current scan
        line_stamp = 0  # of the last line: synthesised markers take the lines' clock
        first_log: int | None = None
        wall_start = time.monotonic()
        for topic, msg, log_ns in reader:
            if stop.is_set():
                played.stopped = True
                return played
            if rate > 0:
                first_log = log_ns if first_log is None else first_log
                delay = wall_start + (log_ns - first_log) * 1e-9 / rate - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
            if topic == TOPIC_SCAN_STATUS:
                recorded_markers = True
                msg.scan_id = f"{msg.scan_id}{suffix}"
                current = msg.scan_id
                scan_open = msg.state == ScanStatus.STARTED
                if scan_open:
                    lines = points = 0
                    played.scan_ids.append(current)
            elif topic == TOPIC_SCAN_LINES:
                line_stamp = stamp_to_ns(msg.header.stamp)
                if not recorded_markers and not scan_open:
                    self.status(current, ScanStatus.STARTED, stamp_ns=line_stamp)
                    scan_open = played.synthesised = True
                    played.scan_ids.append(current)
                lines += 1
                played.lines += 1
                points += int(msg.width) * int(msg.height)
            if self._clock_pub is not None:
                self._clock_ns = log_ns
                self._tick_clock()
            self.publisher(topic, type(msg)).publish(msg)
            if topic == TOPIC_SCAN_LINES and on_line is not None:
                on_line(current, lines, points)
        played.messages = reader.messages_read
        played.error = reader.error
        if scan_open and (reader.truncated or reader.error):
            # The bag ends inside a scan: say so, so the report is marked incomplete.
            log.error(f"bag damaged: {reader.error}; ending scan {current!r} as ABORTED")
            self.status(current, ScanStatus.ABORTED, lines, points, line_stamp)
        elif scan_open and played.synthesised:
            self.status(current, ScanStatus.COMPLETED, lines, points, line_stamp)
        elif reader.error:
            log.warning(f"bag damaged after its last scan: {reader.error}")
        for warning in reader.warnings:
            if warning != reader.error:
                log.warning(warning)
        log.info(f"replayed {reader.messages_read} messages ({played.lines} lines) from "
                 f"{bag_path}" + (" with synthesised markers" if played.synthesised else ""))
        return played
