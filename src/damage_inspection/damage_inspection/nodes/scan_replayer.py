"""scan_replayer: plays a rosbag2 MCAP scan onto the live topics, as ``ros2 bag play`` does.

Every recorded topic is republished at the recorded timing scaled by ``rate`` (0: as fast as
the subscribers take them; the line topic is reliable KEEP_ALL, so nothing is overwritten). A bag
without ScanStatus markers (a converted point file, a bare scanner recording) gets them
synthesised: STARTED before its first line and COMPLETED, with the counts sent, after its last.
A bag that ends early (truncated) ends its scan with ABORTED, so later stages mark the report
incomplete instead of pretending.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from damage_inspection.io.bagio import BagError, read_bag
from damage_inspection.io.messages import header
from damage_inspection.ros.node_main import run_node
from damage_inspection.ros.params import declare
from damage_inspection.ros.qos import (
    DAMAGE_REPORT,
    SCAN_LINES,
    SCAN_STATUS,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    relative,
)

_QOS_BY_TOPIC: dict[str, QoSProfile] = {
    TOPIC_SCAN_LINES: SCAN_LINES,
    TOPIC_SCAN_STATUS: SCAN_STATUS,
    "/ground_truth/damage_report": DAMAGE_REPORT,
}


class ScanReplayer(Node):
    """Replays one bag (optionally looping) from a background thread."""

    def __init__(self) -> None:
        super().__init__("scan_replayer")
        self.bag_path = declare(self, "bag_path", "", "rosbag2 MCAP file or bag folder to play; "
                                "empty: idle until set at start-up")
        self.rate = declare(self, "rate", 1.0, "playback speed: 1 = recorded timing, "
                            "0 = as fast as subscribers take the lines", 0.0, 1000.0)
        self.loop = declare(self, "loop", False, "replay the bag again when it ends")
        self.wait_for_subscribers = declare(
            self, "wait_for_subscribers", 1, "start once /aacmm/scan_lines has this many "
            "subscribers (0: start at once)", 0, 64)
        self.wait_timeout_s = declare(self, "wait_timeout_s", 30.0, "start anyway after this "
                                      "long waiting for subscribers, s", 0.0, 3600.0)
        self.start_delay_s = declare(self, "start_delay_s", 0.5, "pause after subscribers are "
                                     "matched, before the first message, s", 0.0, 60.0)
        self.scan_id = declare(self, "scan_id", "", "scan id of synthesised markers "
                               "(default: the bag's file name)")
        self.frame_id = declare(self, "frame_id", "aacmm_base", "frame of synthesised markers")
        self.publish_clock = declare(self, "publish_clock", False, "publish /clock from the "
                                     "bag's log times, for nodes run with use_sim_time (this "
                                     "node keeps the system clock)")
        self._clock_pub = None
        self._clock_ns: int | None = None  # the bag time /clock says now
        if self.publish_clock:
            from rosgraph_msgs.msg import Clock

            # The profile rclpy's time source subscribes /clock with.
            self._clock_pub = self.create_publisher(
                Clock, "/clock", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
            # Best effort and volatile: a node matched late (or one that missed a message)
            # learns the time from the next tick, also after the bag has ended.
            self.create_timer(0.1, self._tick_clock)
        self._topic_publishers: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self.bag_path:
            self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
            self._thread.start()
        else:
            self.get_logger().warning("no bag_path given: nothing to replay")

    def destroy_node(self) -> None:
        """Stop the replay thread before the node goes."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        super().destroy_node()

    # -- replay ---------------------------------------------------------------------------
    def _publisher(self, topic: str, msg_type: type) -> Any:
        if topic not in self._topic_publishers:
            qos = _QOS_BY_TOPIC.get(topic, QoSProfile(depth=100))
            # The contract's topics in this node's namespace; any other as the bag names it.
            name = relative(topic) if topic in _QOS_BY_TOPIC else topic
            self._topic_publishers[topic] = self.create_publisher(msg_type, name, qos)
        return self._topic_publishers[topic]

    def _wait_for_subscribers(self) -> None:
        from sensor_msgs.msg import PointCloud2

        lines = self._publisher(TOPIC_SCAN_LINES, PointCloud2)
        if self.wait_for_subscribers > 0:
            deadline = time.monotonic() + self.wait_timeout_s
            while (lines.get_subscription_count() < self.wait_for_subscribers
                   and time.monotonic() < deadline and not self._stop.is_set()):
                time.sleep(0.05)
            if lines.get_subscription_count() < self.wait_for_subscribers:
                self.get_logger().warning(
                    f"starting with {lines.get_subscription_count()} of "
                    f"{self.wait_for_subscribers} subscribers after {self.wait_timeout_s:g} s")
        self._stop.wait(self.start_delay_s)

    def _run(self) -> None:
        try:
            if self._clock_pub is not None:
                from damage_inspection.io.bagio import bag_summary

                self._clock_ns = bag_summary(self.bag_path).start_ns  # before the first line
            self._wait_for_subscribers()
            iteration = 0
            while not self._stop.is_set():
                self._play_once(iteration)
                iteration += 1
                if not self.loop:
                    break
            self.get_logger().info("replay finished")
        except BagError as exc:
            self.get_logger().error(f"cannot replay: {exc}")
        except Exception:  # noqa: BLE001 - below: only a shutdown is let pass quietly
            # Ctrl-C or a stop while a message was on its way: the context is gone, and the
            # replay ends with it (a traceback would only say so in forty lines).
            if self.context.ok() and not self._stop.is_set():
                raise

    def _tick_clock(self) -> None:
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        now = self._clock_ns
        if now is not None and self._clock_pub is not None:
            self._clock_pub.publish(Clock(clock=Time(sec=now // 1_000_000_000,
                                                     nanosec=now % 1_000_000_000)))

    def _status(self, scan_id: str, state: int, lines: int, points: int) -> None:
        from damage_inspection_msgs.msg import ScanStatus

        msg = ScanStatus(header=header(self.frame_id, self.get_clock().now().nanoseconds),
                         scan_id=scan_id, state=state, lines_sent=lines, points_sent=points)
        self._publisher(TOPIC_SCAN_STATUS, ScanStatus).publish(msg)

    def _play_once(self, iteration: int) -> None:
        from damage_inspection_msgs.msg import ScanStatus

        # A topic of a type not installed here is left out, as offline reading does; the
        # scan's own topics still play.
        reader = read_bag(self.bag_path, strict=False, skip_unknown=True)
        scan_id = self.scan_id or Path(self.bag_path).name.removesuffix(".mcap")
        if self.loop:
            scan_id = f"{scan_id}-{iteration}"
        recorded_markers = synthesised = False
        scan_open = False  # a STARTED (recorded or synthesised) not yet ended
        lines = points = 0  # of the current scan
        total_lines = 0
        first_log: int | None = None
        wall_start = time.monotonic()
        for topic, msg, log_ns in reader:
            if self._stop.is_set():
                return
            if self.rate > 0:
                first_log = log_ns if first_log is None else first_log
                due = wall_start + (log_ns - first_log) * 1e-9 / self.rate
                delay = due - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
            if topic == TOPIC_SCAN_STATUS:
                recorded_markers = True
                if self.loop:
                    msg.scan_id = f"{msg.scan_id}-{iteration}"
                scan_id = msg.scan_id
                scan_open = msg.state == ScanStatus.STARTED
                if scan_open:
                    lines = points = 0
            elif topic == TOPIC_SCAN_LINES:
                if not recorded_markers and not scan_open:
                    self._status(scan_id, ScanStatus.STARTED, 0, 0)
                    scan_open = synthesised = True
                lines += 1
                total_lines += 1
                points += int(msg.width) * int(msg.height)
            if self._clock_pub is not None:
                self._clock_ns = log_ns
                self._tick_clock()
            self._publisher(topic, type(msg)).publish(msg)
        if scan_open and (reader.truncated or reader.error):
            # The bag ends inside a scan: say so, so the report is marked incomplete.
            self.get_logger().error(f"bag damaged: {reader.error}; ending scan {scan_id!r} "
                                    "as ABORTED")
            self._status(scan_id, ScanStatus.ABORTED, lines, points)
        elif scan_open and synthesised:
            self._status(scan_id, ScanStatus.COMPLETED, lines, points)
        elif reader.error:
            self.get_logger().warning(f"bag damaged after its last scan: {reader.error}")
        for warning in reader.warnings:
            if warning != reader.error:
                self.get_logger().warning(warning)
        self.get_logger().info(
            f"replayed {reader.messages_read} messages ({total_lines} lines) from "
            f"{self.bag_path}" + (" with synthesised markers" if synthesised else ""))


def main(args: list[str] | None = None) -> None:
    """Console entry point ``scan_replayer``."""
    run_node(ScanReplayer, args)


if __name__ == "__main__":
    main()
