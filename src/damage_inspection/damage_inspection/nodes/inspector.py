"""inspector: the suite's command interface for planners.

- Action ``inspect`` (``damage_inspection_msgs/action/Inspect``): with ``bag_path`` the bag is
  played through the suite (as the replayer plays it, as fast as the nodes take it) and the
  result is the DamageReport of its scan; without, the live scan ``scan_id`` (or the next scan
  that starts) is waited for. Feedback on the way: the stage the scan has reached and its
  lines and points so far (sent, or as the cleaner's diagnostics count them live).
- Service ``~/start`` (``std_srvs/Trigger``): announce a new scan (STARTED, id
  ``scan-<UTC time>``) on the scan status, for a scanner driver that sends lines only.
- Service ``~/abort`` (``std_srvs/Trigger``): end the open scan as ABORTED; its report still
  comes, marked incomplete, with what was received.

The node never subscribes to the scan lines themselves (the replayer waits for the cleaner's
subscription there): live progress comes from the cleaner's ``/diagnostics``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.node import Node
from rclpy.task import Future

from damage_inspection.io.bagio import BagError
from damage_inspection.io.scan_bags import bag_scan_ids
from damage_inspection.ros.bag_player import BagPlayer
from damage_inspection.ros.diagnostics import DIAGNOSTICS_QOS, TOPIC_DIAGNOSTICS
from damage_inspection.ros.node_main import run_node, steady_timer
from damage_inspection.ros.params import declare
from damage_inspection.ros.qos import (
    DAMAGE_REPORT,
    SCAN_STATUS,
    STAGE,
    TOPIC_DAMAGE_REPORT,
    TOPIC_LABELS,
    TOPIC_PART,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    relative,
)

#: Feedback stages, in the order a scan reaches them.
STAGES = ("replaying", "waiting", "scanning", "part", "labels", "report")


@dataclass
class _Job:
    """One goal in hand."""

    scan_ids: set[str]  # the scans it reports on (empty: the next that starts)
    done: Future
    stage: str = "waiting"
    lines: int = 0
    points: int = 0
    stop: threading.Event = field(default_factory=threading.Event)
    message: str = ""

    def wants(self, scan_id: str) -> bool:
        return scan_id in self.scan_ids


class Inspector(Node):
    """The Inspect action and the start/abort services over the running suite."""

    def __init__(self) -> None:
        super().__init__("inspector")
        from damage_inspection_msgs.action import Inspect
        from damage_inspection_msgs.msg import DamageReport, InspectedPart, ScanStatus, SliceLabels
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import PointCloud2
        from std_srvs.srv import Trigger

        self.default_timeout_s = declare(self, "timeout_s", 300.0, "an inspection gives up "
                                         "after this long when its goal sets no timeout, s",
                                         1.0, 86_400.0)
        self.frame_id = declare(self, "frame_id", "aacmm_base", "frame of the markers this "
                                "node sends (start, abort, a bag without markers)")
        self._inspect = Inspect
        self.player = BagPlayer(self, self.frame_id)
        # The input publishers exist from the start: one made when a goal comes would not yet
        # be matched to the cleaner, and its first messages would be lost.
        self.player.publisher(TOPIC_SCAN_LINES, PointCloud2)
        self.player.publisher(TOPIC_SCAN_STATUS, ScanStatus)
        self._jobs: list[_Job] = []
        self._lock = threading.Lock()
        self._open_scan = ""  # the last STARTED without its end, as the status topic says
        self.create_subscription(ScanStatus, relative(TOPIC_SCAN_STATUS), self._on_status,
                                 SCAN_STATUS)
        self.create_subscription(InspectedPart, relative(TOPIC_PART),
                                 lambda m: self._reached(m.scan_id, "part"), STAGE)
        self.create_subscription(SliceLabels, relative(TOPIC_LABELS),
                                 lambda m: self._reached(m.scan_id, "labels"), STAGE)
        self.create_subscription(DamageReport, relative(TOPIC_DAMAGE_REPORT), self._on_report,
                                 DAMAGE_REPORT)
        self.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, self._on_diagnostics,
                                 DIAGNOSTICS_QOS)
        self._server = ActionServer(self, Inspect, "inspect", execute_callback=self._execute,
                                    goal_callback=self._on_goal,
                                    cancel_callback=lambda _goal: CancelResponse.ACCEPT)
        self.create_service(Trigger, "~/start", self._on_start)
        self.create_service(Trigger, "~/abort", self._on_abort)

    def destroy_node(self) -> None:
        """Stop any replay before the node goes."""
        for job in list(self._jobs):
            job.stop.set()
        self._server.destroy()
        super().destroy_node()

    # -- graph events ----------------------------------------------------------------------
    def _on_status(self, msg: Any) -> None:
        if msg.state == 0:  # STARTED
            self._scan_started(msg.scan_id)
        elif msg.scan_id == self._open_scan:
            self._open_scan = ""

    def _scan_started(self, scan_id: str) -> None:
        self._open_scan = scan_id
        for job in self._jobs:
            if not job.scan_ids:  # "the next scan": this one
                job.scan_ids.add(scan_id)
            if job.wants(scan_id) and job.stage == "waiting":
                job.stage = "scanning"

    def _reached(self, scan_id: str, stage: str) -> None:
        for job in self._jobs:
            if job.wants(scan_id) and STAGES.index(stage) > STAGES.index(job.stage):
                job.stage = stage

    def _on_diagnostics(self, msg: Any) -> None:
        for status in msg.status:
            if not status.name.endswith(": cleaner"):
                continue
            values = {kv.key: kv.value for kv in status.values}
            for job in self._jobs:
                if job.wants(values.get("open scan", "")) and job.stage != "replaying":
                    # Counts only grow within a scan (the cleaner's reset after it closes).
                    job.lines = max(job.lines, int(values.get("open scan lines", "0") or 0))
                    job.points = max(job.points,
                                     int(values.get("open scan points", "0") or 0))

    def _on_report(self, msg: Any) -> None:
        for job in self._jobs:
            if job.wants(msg.scan_id) and not job.done.done():
                job.stage = "report"
                job.done.set_result(msg)

    # -- services --------------------------------------------------------------------------
    def _on_start(self, _request: Any, response: Any) -> Any:
        from damage_inspection_msgs.msg import ScanStatus

        scan_id = "scan-" + time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + \
            f".{time.time_ns() // 1_000_000 % 1000:03d}Z"
        self.player.status(scan_id, ScanStatus.STARTED)
        self._scan_started(scan_id)  # without waiting for our own marker to come back
        response.success, response.message = True, scan_id
        return response

    def _on_abort(self, _request: Any, response: Any) -> Any:
        from damage_inspection_msgs.msg import ScanStatus

        if not self._open_scan:
            response.success, response.message = False, "no scan is open"
            return response
        scan_id = self._open_scan
        for job in self._jobs:
            if job.wants(scan_id):
                job.stop.set()  # a replay of it stops
        self.player.status(scan_id, ScanStatus.ABORTED)
        response.success, response.message = True, f"scan {scan_id!r} aborted"
        return response

    # -- the action ------------------------------------------------------------------------
    def _on_goal(self, goal: Any) -> GoalResponse:
        if goal.bag_path and not Path(goal.bag_path).exists():
            self.get_logger().warning(f"inspect: refused, no such bag {goal.bag_path!r}")
            return GoalResponse.REJECT
        if goal.timeout_s < 0:
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    async def _execute(self, goal_handle: Any) -> Any:
        goal = goal_handle.request
        timeout_s = goal.timeout_s or self.default_timeout_s
        job = _Job(scan_ids={goal.scan_id} if goal.scan_id else set(), done=Future())
        if goal.bag_path:
            try:
                job.scan_ids = {goal.scan_id} if goal.scan_id else bag_scan_ids(goal.bag_path)
            except BagError as exc:
                return self._finish(goal_handle, job, False, f"cannot read the bag: {exc}")
            job.stage = "replaying"
        self._jobs.append(job)
        timer = steady_timer(self, timeout_s, lambda: job.done.done() or job.done.set_result(
            None))
        feedback = steady_timer(self, 0.2, lambda: self._feedback(goal_handle, job))
        cancel = steady_timer(self, 0.1, lambda: self._check_cancel(goal_handle, job))
        if goal.bag_path:
            threading.Thread(target=self._replay, args=(goal.bag_path, goal.scan_id, job),
                             name="inspect-replay", daemon=True).start()
        try:
            report = await job.done
        finally:
            for t in (timer, feedback, cancel):
                self.destroy_timer(t)
            job.stop.set()
            self._jobs.remove(job)
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
            return self._result(False, "canceled", None)
        if report is None:
            return self._finish(goal_handle, job, False, job.message or (
                f"no report for scan {sorted(job.scan_ids) or '(none started)'} within "
                f"{timeout_s:g} s"))
        return self._finish(goal_handle, job, True, f"scan {report.scan_id!r}: "
                            f"{len(report.ranges)} damage ranges", report)

    def _replay(self, bag_path: str, scan_id: str, job: _Job) -> None:
        def sent(_scan: str, lines: int, points: int) -> None:
            job.lines, job.points = lines, points

        deadline = time.monotonic() + 10.0  # the cleaner matched before the first line
        while self.player.line_subscribers() == 0 and time.monotonic() < deadline:
            job.stop.wait(0.05)
        job.stop.wait(0.3)
        try:
            played = self.player.play(bag_path, 0.0, scan_id, stop=job.stop, on_line=sent)
        except BagError as exc:
            job.message = f"cannot replay: {exc}"
            job.done.done() or job.done.set_result(None)
            return
        except Exception:  # noqa: BLE001 - a shutdown while a message was on its way
            if self.context.ok() and not job.stop.is_set():
                raise
            return
        if job.stage == "replaying":
            job.stage = "scanning"
        if played.stopped and self._open_scan in job.scan_ids:
            from damage_inspection_msgs.msg import ScanStatus

            self.player.status(self._open_scan, ScanStatus.ABORTED, job.lines, job.points)

    def _feedback(self, goal_handle: Any, job: _Job) -> None:
        fb = self._inspect.Feedback(stage=job.stage, lines_received=job.lines,
                                    points_received=job.points)
        goal_handle.publish_feedback(fb)

    def _check_cancel(self, goal_handle: Any, job: _Job) -> None:
        if goal_handle.is_cancel_requested and not job.done.done():
            job.stop.set()
            job.done.set_result(None)

    def _result(self, success: bool, message: str, report: Any) -> Any:
        result = self._inspect.Result(success=success, message=message)
        if report is not None:
            result.report = report
        return result

    def _finish(self, goal_handle: Any, job: _Job, success: bool, message: str,
                report: Any = None) -> Any:
        (goal_handle.succeed if success else goal_handle.abort)()
        log = self.get_logger()
        (log.info if success else log.warning)(f"inspect: {message}")
        return self._result(success, message, report)


def main(args: list[str] | None = None) -> None:
    """Console entry point ``inspector``."""
    run_node(Inspector, args)


if __name__ == "__main__":
    main()
