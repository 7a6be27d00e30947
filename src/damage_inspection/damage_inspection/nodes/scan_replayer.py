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

from rclpy.node import Node

from damage_inspection.io.bagio import BagError
from damage_inspection.ros.bag_player import BagPlayer
from damage_inspection.ros.node_main import run_node
from damage_inspection.ros.params import declare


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
        self.player = BagPlayer(self, self.frame_id, publish_clock=self.publish_clock)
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
    def _wait_for_subscribers(self) -> None:
        if self.wait_for_subscribers > 0:
            deadline = time.monotonic() + self.wait_timeout_s
            while (self.player.line_subscribers() < self.wait_for_subscribers
                   and time.monotonic() < deadline and not self._stop.is_set()):
                time.sleep(0.05)
            if self.player.line_subscribers() < self.wait_for_subscribers:
                self.get_logger().warning(
                    f"starting with {self.player.line_subscribers()} of "
                    f"{self.wait_for_subscribers} subscribers after {self.wait_timeout_s:g} s")
        self._stop.wait(self.start_delay_s)

    def _run(self) -> None:
        try:
            self.player.start_clock(self.bag_path)
            self._wait_for_subscribers()
            iteration = 0
            while not self._stop.is_set():
                self.player.play(self.bag_path, self.rate, self.scan_id,
                                 suffix=f"-{iteration}" if self.loop else "", stop=self._stop)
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


def main(args: list[str] | None = None) -> None:
    """Console entry point ``scan_replayer``."""
    run_node(ScanReplayer, args)


if __name__ == "__main__":
    main()
