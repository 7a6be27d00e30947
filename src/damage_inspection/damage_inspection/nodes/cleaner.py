"""cleaner: assembles each scan from its laser lines, cleans it, hands it on whole.

Per line as it arrives (points along a laser line are ordered, so spikes and fragments are found
in one pass), handed to the assembler a few lines at a time (``ScanAssembler.add_lines``: the
same points and account as line by line, at about half the CPU): malformed messages counted and
skipped, non-finite points, spikes, fragments. At COMPLETED (or ABORTED, or when the stream goes
quiet): the whole-scan cleaning (table plane found and clipped, outliers, duplicates from
overlapping passes, optional decimation), then one ``CleanedScan`` with the account of every
line to the slicer. As soon as the table is clipped, an even stride of the scan
(``fitting.fit_sample``) goes to the fitter on ``/inspection/fit_sample``, so that the fit and
the rest of the cleaning run at once.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any

import numpy as np
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node

from damage_inspection.clean.cleaning import CleanResult
from damage_inspection.clean.scan_assembly import (
    MAX_LINE_POINTS,
    MAX_SCAN_POINTS,
    AssembledScan,
    ScanAssembler,
    StampOrder,
    oversized_line,
)
from damage_inspection.geometry.registration import PASS_FIELD
from damage_inspection.io.messages import header, stamp_to_ns
from damage_inspection.io.pointcloud import MalformedCloudError, cloud_to_xyz, xyz_to_cloud
from damage_inspection.pipeline import clean_stage, table_band
from damage_inspection.ros.diagnostics import report_scan
from damage_inspection.ros.node_main import run_node, stage_failure, steady_timer
from damage_inspection.ros.params import declare, declare_detect_params
from damage_inspection.ros.qos import (
    SCAN_LINES_BY_RELIABILITY,
    SCAN_STATUS,
    STAGE,
    TOPIC_CLEANED,
    TOPIC_FIT_SAMPLE,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    relative,
)
from damage_inspection.ros.stage_msgs import timing_fields

_STATE_NAMES = {0: "STARTED", 1: "COMPLETED", 2: "ABORTED"}


class Cleaner(Node):
    """Line-stream cleaner and scan assembler."""

    #: Lines handed to the assembler at a time while a scan streams in.
    LINE_BATCH = 64

    def __init__(self) -> None:
        super().__init__("cleaner")
        from damage_inspection_msgs.msg import CleanedScan, ScanStatus
        from sensor_msgs.msg import PointCloud2

        self.params = declare_detect_params(self, clean=True)
        self.clean_lines = declare(self, "clean_lines", True, "clean each line as it arrives "
                                   "(spikes, fragments along the line)")
        self.completion_grace_s = declare(
            self, "completion_grace_s", 2.0, "after COMPLETED, how long to wait since the "
            "last line for lines still in flight before closing the scan as incomplete, s",
            0.0, 60.0)
        self.quiet_timeout_s = declare(
            self, "quiet_timeout_s", 10.0, "close an open scan as incomplete when no line or "
            "marker arrived for this long, s (0: never)", 0.0, 3600.0)
        self.history_window_s = declare(
            self, "history_window_s", 1.0, "end markers of scans with no lines that arrive "
            "this soon after start-up are history from before this node, and ignored, unless "
            "the scan's lines follow within completion_grace_s, s",
            0.0, 60.0)
        self.reorder_window_s = declare(
            self, "reorder_window_s", 0.2, "lines and markers are held this long and taken in "
            "the order of their stamps (the two topics do not keep their order between them: "
            "back-to-back scans would trade lines), s (0: arrival order)", 0.0, 5.0)
        self.max_line_points = declare(
            self, "max_line_points", MAX_LINE_POINTS, "a line message with more points is "
            "refused unread and counted as malformed (a laser line holds a few thousand)",
            1000, 100_000_000)
        self.max_scan_points = declare(
            self, "max_scan_points", MAX_SCAN_POINTS, "a scan holds at most this many points: "
            "lines beyond are refused, counted, and the scan reported incomplete (bounds the "
            "cleaner's memory on a stream that never ends)", 10_000, 1_000_000_000)
        self.scan_lines_reliability = declare(
            self, "scan_lines_reliability", "reliable", "QoS reliability of the scan-line "
            "subscription: reliable (no line lost; reliable publishers only) or best_effort "
            "(also a driver publishing with the sensor-data profile)")
        if self.scan_lines_reliability not in SCAN_LINES_BY_RELIABILITY:
            raise ValueError(f"scan_lines_reliability must be one of "
                             f"{sorted(SCAN_LINES_BY_RELIABILITY)}, got "
                             f"{self.scan_lines_reliability!r}")
        self.assembler = ScanAssembler(clean_lines=self.clean_lines,
                                       max_points=self.max_scan_points)
        self._order = StampOrder(self.reorder_window_s)
        #: (stamp, msg) of the open scan's COMPLETED once it has arrived, held or handled.
        self._end_marker: tuple[int, Any] | None = None
        # A scan whose COMPLETED is in but not all its lines, when the next scan started: its
        # lines still on their way (stamped up to its end marker) go to it, not to the next.
        self._draining: ScanAssembler | None = None
        self._draining_until_ns = 0  # its end marker's stamp
        self._draining_deadline = 0.0
        self._end_stamp_ns = 0  # the current scan's end marker's stamp
        self._lines_since_report = 0  # lines received since the last diagnostics status
        self._rate_since = time.monotonic()
        self._pending: list[tuple[np.ndarray, int]] = []  # lines not yet handed over
        self._started_at = time.monotonic()
        # The state of an end marker that may be history (see _on_status), else None.
        self._maybe_history: str | None = None
        self._last_event = time.monotonic()
        self._close_deadline: float | None = None
        self._malformed_logged: Counter[str] = Counter()
        self._frame_id = "aacmm_base"
        self._publisher = self.create_publisher(CleanedScan, relative(TOPIC_CLEANED), STAGE)
        self._sample_publisher = self.create_publisher(CleanedScan, relative(TOPIC_FIT_SAMPLE),
                                                       STAGE)
        self.create_subscription(
            PointCloud2, relative(TOPIC_SCAN_LINES), self._on_line,
            SCAN_LINES_BY_RELIABILITY[self.scan_lines_reliability],
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible))
        self.create_subscription(ScanStatus, relative(TOPIC_SCAN_STATUS), self._on_status,
                                 SCAN_STATUS)
        steady_timer(self, 0.05, self._on_timer)

    # -- events ---------------------------------------------------------------------------
    def _on_incompatible(self, info: Any) -> None:
        """A scan-line publisher that cannot connect: say why and what to set, once a kind."""
        kind = getattr(info.last_policy_kind, "name", str(info.last_policy_kind))
        hint = (" (a best-effort publisher, e.g. the sensor-data profile: set "
                "scan_lines_reliability:=best_effort)" if "RELIABILITY" in kind else "")
        self.get_logger().error(f"a publisher on {TOPIC_SCAN_LINES} offers a QoS this "
                                f"subscription cannot match: {kind}{hint}")

    def diagnostic_values(self) -> dict[str, str]:
        """The open scan's progress and the line rate, for /diagnostics (and the inspector's
        feedback)."""
        now = time.monotonic()
        rate = self._lines_since_report / max(now - self._rate_since, 1e-3)
        self._lines_since_report, self._rate_since = 0, now
        return {"line rate (lines/s)": f"{rate:.1f}",
                "open scan": self.assembler.scan_id or "",
                "open scan lines": str(self.assembler.lines_received + len(self._pending)),
                "open scan points": str(self.assembler.points_received
                                        + sum(d for _, d, _ in self._pending)),
                "lines waiting": str(len(self._pending) + len(self._order)),
                "stamps on another clock": str(self._order.untrusted)}

    # Arrival: each line and marker goes through the stamp order before it is handled.
    def _on_line(self, msg: Any) -> None:
        self._last_event = time.monotonic()
        self._lines_since_report += 1
        stamp_ns = stamp_to_ns(msg.header.stamp)
        self._order.push(stamp_ns, ("line", msg), self._last_event)
        end = self._end_marker
        if end is not None and end[1].scan_id != self.assembler.scan_id:
            end = self._end_marker = None  # that scan is over
        if end is not None and 0 < stamp_ns <= end[0]:
            # A line of a scan whose end marker is already here: the marker fixed its place,
            # so it is handled now, with what came before it, not a window later.
            self._handle_events(self._order.pop_through(stamp_ns))
            self._end_if_all_here()
        self._drain()

    def _on_status(self, msg: Any) -> None:
        self._last_event = time.monotonic()
        stamp_ns = stamp_to_ns(msg.header.stamp)
        self._order.push(stamp_ns, ("status", msg), self._last_event)
        if (_STATE_NAMES.get(int(msg.state)) == "COMPLETED" and int(msg.lines_sent) > 0
                and stamp_ns > 0 and msg.scan_id == self.assembler.scan_id):
            self._end_marker = (stamp_ns, msg)
            self._end_if_all_here()
        self._drain()

    def _handle_events(self, events: list[tuple[str, Any]]) -> None:
        for kind, event in events:
            (self._handle_line if kind == "line" else self._handle_status)(event)

    def _end_if_all_here(self) -> None:
        """Hand on the open scan's end marker, and what came before it by stamp, as soon as
        every line it announced has arrived (handled, in the batch, or held in the stamp
        order before it): the report comes without the window's wait. Until then, and for any
        other end, the window still puts late lines and markers in their place."""
        if self._end_marker is None or self._draining is not None:
            return
        stamp_ns, msg = self._end_marker
        held = self._order.count_through(stamp_ns, lambda event: event[0] == "line")
        if self.assembler.lines_received + len(self._pending) + held >= int(msg.lines_sent):
            self._end_marker = None
            self._handle_events(self._order.pop_through(stamp_ns))

    def _drain(self) -> None:
        self._handle_events(self._order.pop_ready(time.monotonic()))

    def _handle_line(self, msg: Any) -> None:
        declared = int(msg.width) * int(msg.height)
        try:
            oversized = oversized_line(declared, self.max_line_points)
            if oversized:
                raise MalformedCloudError(f"{oversized}: {declared:,} declared")
            points, info = cloud_to_xyz(msg)
        except MalformedCloudError as exc:
            reason = str(exc).split(":")[0][:80]
            self._flush_lines()  # the account stays in arrival order
            self.assembler.add_malformed(reason, declared)
            if not self._malformed_logged[reason]:
                self.get_logger().warning(f"malformed PointCloud2 skipped (logged once per "
                                          f"kind, all counted): {exc}")
            self._malformed_logged[reason] += 1
            return
        self._frame_id = msg.header.frame_id or self._frame_id
        # The scanner's stamp of the line: the pauses between passes are read from it.
        stamp_ns = stamp_to_ns(msg.header.stamp)
        if self._draining is not None and 0 < stamp_ns <= self._draining_until_ns:
            self._draining.add_line(points, declared, stamp_ns)
            self._draining_deadline = time.monotonic() + self.completion_grace_s
            if self._draining.all_lines_in():
                self._finish_draining()
            return
        if points.shape[0] == 0:
            self._flush_lines()
            self.assembler.add_line(points, declared, stamp_ns)
        else:
            self._pending.append((points, declared, stamp_ns))
        # Lines are cleaned a batch at a time (half the CPU of one at a time at 10x the RS4's
        # rate, so the cleaner keeps up with the stream); one at a time once the end marker
        # is in and the last lines are awaited.
        if len(self._pending) >= self.LINE_BATCH or self._close_deadline is not None:
            self._flush_lines()
        if self._close_deadline is not None:
            if self.assembler.all_lines_in():
                self._close()
            else:
                # Lines still coming (a fast replay on a loaded machine queues hundreds behind
                # the marker): the grace runs from the last of them, not from the marker.
                self._close_deadline = time.monotonic() + self.completion_grace_s

    def _flush_lines(self) -> None:
        """Hand the lines that arrived since the last flush to the assembler, in order."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        if len(pending) == 1:
            self.assembler.add_line(*pending[0])
            return
        sizes = np.array([p.shape[0] for p, _, _ in pending])
        self.assembler.add_lines(np.concatenate([p for p, _, _ in pending]),
                                 np.cumsum(sizes) - sizes,
                                 np.array([d for _, d, _ in pending]),
                                 np.array([t for _, _, t in pending], dtype=np.int64))

    def _handle_status(self, msg: Any) -> None:
        self._flush_lines()  # lines before a marker belong to the scan they arrived in
        state = _STATE_NAMES.get(int(msg.state))
        if state is None:
            # As offline reading does (scan_bags): a marker of a state this contract does not
            # define neither starts nor ends a scan.
            warning = f"ScanStatus with unknown state {msg.state} skipped"
            self.assembler.note(warning)
            self.get_logger().warning(f"{warning} (scan {msg.scan_id!r})")
            return
        if state == "STARTED":
            if (self.assembler.active and self.assembler.ended
                    and not self.assembler.all_lines_in() and self._end_stamp_ns > 0
                    and stamp_to_ns(msg.header.stamp) >= self._end_stamp_ns):
                # The scan before ended and waits for lines still on their way: it keeps
                # waiting beside the new one rather than being cut short.
                self._finish_draining()
                self._draining, self.assembler = self.assembler, ScanAssembler(
                    clean_lines=self.clean_lines, max_points=self.max_scan_points)
                self._draining_until_ns = self._end_stamp_ns
                self._draining_deadline = time.monotonic() + self.completion_grace_s
            previous = self.assembler.start(msg.scan_id)
            self._close_deadline = None
            self._maybe_history = None
            if previous is not None:
                self._publish(previous)
            self.get_logger().info(f"scan {msg.scan_id!r} started")
            return
        fresh = time.monotonic() - self._started_at < self.history_window_s
        if fresh and self.assembler.lines_received == 0:
            if int(msg.lines_sent) == 0:
                self._ignore_history(state, msg.scan_id)
                return
            # Transient-local history of a scan that ended before this node (re)started, or a
            # scan replayed right at start-up whose lines are still queued behind its marker:
            # which one, the next completion_grace_s tells (no line at all: history).
            self._maybe_history = state
        self._end_stamp_ns = stamp_to_ns(msg.header.stamp)
        if self.assembler.end(msg.scan_id, state, int(msg.lines_sent), int(msg.points_sent)):
            self._close()
        else:
            self._close_deadline = time.monotonic() + self.completion_grace_s

    def _ignore_history(self, state: str, scan_id: str) -> None:
        self.assembler.discard()
        self._close_deadline = None
        self._maybe_history = None
        self.get_logger().info(f"ignoring {state} of scan {scan_id!r}: it ended before this "
                               "node started")

    def _on_timer(self) -> None:
        self._drain()
        self._flush_lines()  # a slow stream: no line waits longer than a timer period
        now = time.monotonic()
        if self._draining is not None and now >= self._draining_deadline:
            self._finish_draining()
        if self._close_deadline is not None and now >= self._close_deadline:
            if self._maybe_history and self.assembler.lines_received == 0:
                self._ignore_history(self._maybe_history, self.assembler.scan_id or "")
            else:
                self._close()
        elif (self.assembler.active and self.quiet_timeout_s > 0
              and self.assembler.lines_received
              and now - self._last_event > self.quiet_timeout_s):
            self._publish(self.assembler.finish(
                f"no line or marker for {self.quiet_timeout_s:g} s"))

    def _finish_draining(self, why_now: str | None = None) -> None:
        if self._draining is not None:
            draining, self._draining = self._draining, None
            self._publish(draining.finish(why_now))

    def _close(self) -> None:
        self._flush_lines()
        self._close_deadline = None
        self._maybe_history = None
        self._publish(self.assembler.finish())

    # -- output ---------------------------------------------------------------------------
    def _publish(self, scan: AssembledScan) -> None:
        from damage_inspection_msgs.msg import CleanedScan
        from geometry_msgs.msg import Vector3

        t0 = time.perf_counter()

        sent: list[bool] = []

        def send_sample(sample: np.ndarray) -> None:
            # The stride, once the table is clipped: the fitter fits it while this goes on.
            sent.append(True)
            stamp_ns = self.get_clock().now().nanoseconds
            self._sample_publisher.publish(CleanedScan(
                header=header(self._frame_id, stamp_ns), scan_id=scan.scan_id,
                cloud=xyz_to_cloud(sample, self._frame_id, stamp_ns), complete=scan.complete,
                lines_received=scan.lines_received, points_received=scan.points_received))

        warnings = list(scan.warnings)
        try:
            cleaned = clean_stage(scan.points, self.params, on_sample=send_sample,
                                  point_pass=scan.point_pass)
        except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the node
            warnings.append(stage_failure(self, "cleaning", exc))
            cleaned = CleanResult(points=scan.points[:0], input_count=int(scan.points.shape[0]))
        if not sent:  # the cleaning failed before the table step: the fitter still answers
            send_sample(cleaned.points[:0])
        removed = scan.removed_counts() | {k: v for k, v in cleaned.counts.items()}
        warnings += cleaned.warnings
        stamp_ns = self.get_clock().now().nanoseconds
        table = cleaned.table
        normal = table.normal if table is not None else (0.0, 0.0, 0.0)
        msg = CleanedScan(
            header=header(self._frame_id, stamp_ns),
            scan_id=scan.scan_id,
            # Each point's pass travels with it, for the slicer's per-pass registration.
            cloud=xyz_to_cloud(cleaned.points, self._frame_id, stamp_ns, None
                               if cleaned.point_pass is None
                               else {PASS_FIELD: cleaned.point_pass.astype(np.uint16)}),
            complete=scan.complete,
            lines_expected=scan.lines_expected if scan.lines_expected is not None else 0,
            lines_received=scan.lines_received,
            points_expected=scan.points_expected if scan.points_expected is not None else 0,
            points_received=scan.points_received,
            removed_reasons=list(removed),
            removed_counts=[int(v) for v in removed.values()],
            table_found=table is not None,
            table_normal=Vector3(x=float(normal[0]), y=float(normal[1]), z=float(normal[2])),
            table_offset=float(table.offset) if table is not None else 0.0,
            table_rms=float(table.rms) if table is not None else 0.0,
            table_band=table_band(self.params, table) if table is not None else 0.0,
            warnings=warnings,
            source="",
            **timing_fields({"clean": time.perf_counter() - t0}),
        )
        self._publisher.publish(msg)
        lost = max(0, (scan.lines_expected or 0) - scan.lines_received)
        report_scan(self, scan.scan_id, time.perf_counter() - t0, len(warnings), scan.complete,
                    lost)
        self.get_logger().info(
            f"scan {scan.scan_id!r}: {scan.lines_received} lines, {scan.points_received} "
            f"points in, {cleaned.kept_count} kept, complete={scan.complete}"
            + (f"; {'; '.join(warnings)}" if warnings else ""))


def main(args: list[str] | None = None) -> None:
    """Console entry point ``cleaner``."""
    run_node(Cleaner, args)


if __name__ == "__main__":
    main()
