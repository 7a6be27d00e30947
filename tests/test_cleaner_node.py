"""The cleaner node over real DDS: after COMPLETED it waits for lines still in flight as long as
they keep coming, and closes the scan as incomplete once they stop for ``completion_grace_s``."""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.dds

GRACE_S = 0.6


def _line(i: int) -> np.ndarray:
    """One 200-point laser line across a 12.5 mm cylinder, 0.1 mm above the last."""
    theta = np.linspace(-1.2, 1.2, 200)
    return np.column_stack([0.0125 * np.sin(theta), np.full(200, 1e-4 * i),
                            0.2 - 0.0125 * np.cos(theta)]).astype(np.float32)


def _marker(status: Any, scan_id: str, state: int, n_lines: int = 0,
            points_per_line: int = 200, stamp_ns: int = 0) -> None:
    """Publish a ScanStatus marker (stamped now unless ``stamp_ns``)."""
    from damage_inspection_msgs.msg import ScanStatus

    from damage_inspection.io.messages import header

    status.publish(ScanStatus(header=header("aacmm_base", stamp_ns or time.time_ns()),
                              scan_id=scan_id, state=state, lines_sent=n_lines,
                              points_sent=points_per_line * n_lines))


def _feeder(node: Any, got: list[Any], lines_qos: Any = None) -> tuple[Any, Any]:
    """The line and status publishers of a stand-in scanner, and a subscription collecting the
    cleaner's CleanedScan into ``got``, once the cleaner node is matched to all three."""
    import rclpy
    from damage_inspection_msgs.msg import CleanedScan, ScanStatus
    from sensor_msgs.msg import PointCloud2

    from damage_inspection.ros.qos import (
        SCAN_LINES,
        SCAN_STATUS,
        STAGE,
        TOPIC_CLEANED,
        TOPIC_SCAN_LINES,
        TOPIC_SCAN_STATUS,
    )

    lines = node.create_publisher(PointCloud2, TOPIC_SCAN_LINES, lines_qos or SCAN_LINES)
    status = node.create_publisher(ScanStatus, TOPIC_SCAN_STATUS, SCAN_STATUS)
    node.create_subscription(CleanedScan, TOPIC_CLEANED, got.append, STAGE)
    deadline = time.monotonic() + 60
    while not (lines.get_subscription_count() and status.get_subscription_count()
               and node.count_publishers(TOPIC_CLEANED)):
        assert time.monotonic() < deadline, "the cleaner node did not come up"
        rclpy.spin_once(node, timeout_sec=0.05)
    return lines, status


def _run_scan(start_process, scan_id: str, n_lines: int, before_marker: int,
              gap_s: float, stop_after: int | None = None, history_window_s: float = 1.0,
              settle_s: float = 1.2, lines_qos: Any = None,
              cleaner_args: tuple[str, ...] = (), stray_state: int | None = None) -> Any:
    """Send ``before_marker`` lines, COMPLETED announcing ``n_lines``, then the rest one every
    ``gap_s`` (only up to ``stop_after`` lines in all), ``settle_s`` after the cleaner is up;
    return the CleanedScan (None if none came). ``stray_state``: a marker of that state sent
    halfway through the lines before COMPLETED."""
    import rclpy
    from damage_inspection_msgs.msg import ScanStatus
    from rclpy.node import Node

    from damage_inspection.io.pointcloud import xyz_to_cloud

    start_process([sys.executable, "-m", "damage_inspection.nodes.cleaner", "--ros-args",
                   "-p", f"completion_grace_s:={GRACE_S}",
                   "-p", f"history_window_s:={history_window_s}", *cleaner_args], "cleaner")
    rclpy.init()
    node = Node("test_cleaner_feeder")
    got: list[Any] = []
    try:
        lines, status = _feeder(node, got, lines_qos)
        time.sleep(settle_s)  # past the cleaner's start-up history window, unless asked

        def marker(state: int, n: int) -> None:
            _marker(status, scan_id, state, n)

        def send(i: int) -> None:
            lines.publish(xyz_to_cloud(_line(i), "aacmm_base", time.time_ns()))

        marker(ScanStatus.STARTED, 0)
        time.sleep(0.2)
        for i in range(before_marker):
            send(i)
            if stray_state is not None and i == before_marker // 2:
                time.sleep(0.1)
                marker(stray_state, 0)
                time.sleep(0.1)
        time.sleep(0.2)
        marker(ScanStatus.COMPLETED, n_lines)
        last = n_lines if stop_after is None else stop_after
        for i in range(before_marker, last):
            t_next = time.monotonic() + gap_s
            while time.monotonic() < t_next:
                rclpy.spin_once(node, timeout_sec=0.02)
            send(i)
        deadline = time.monotonic() + 4 * GRACE_S + 3
        # (Transient-local history of other tests' cleaners may arrive too: only ours counts.)
        while not any(m.scan_id == scan_id for m in got) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return next((m for m in got if m.scan_id == scan_id), None)


def test_lines_trickling_in_after_completed_keep_the_scan_open(start_process) -> None:
    # Six lines arrive after the marker, 0.4 s apart: 2.4 s in all, four graces' worth, but
    # never one grace without a line.
    msg = _run_scan(start_process, "trickle", n_lines=30, before_marker=24, gap_s=0.4)
    assert msg is not None and msg.complete, msg and list(msg.warnings)
    assert (msg.lines_expected, msg.lines_received) == (30, 30)


def test_lines_that_stop_coming_leave_the_scan_incomplete(start_process) -> None:
    msg = _run_scan(start_process, "stalled", n_lines=30, before_marker=24, gap_s=0.3,
                    stop_after=27)
    assert msg is not None and not msg.complete
    assert (msg.lines_expected, msg.lines_received) == (30, 27)
    assert any("lost 3 of 30 lines" in w for w in msg.warnings), list(msg.warnings)


def test_a_marker_of_an_unknown_state_neither_starts_nor_ends_the_scan(start_process) -> None:
    # As offline reading does: it is skipped, and the scan's warnings say so.
    msg = _run_scan(start_process, "stray", n_lines=20, before_marker=20, gap_s=0.05,
                    stray_state=7)
    assert msg is not None and msg.complete, msg and list(msg.warnings)
    assert (msg.lines_expected, msg.lines_received) == (20, 20)
    assert "ScanStatus with unknown state 7 skipped" in list(msg.warnings)


def test_a_scan_replayed_at_start_up_with_its_lines_behind_the_marker_is_kept(
    start_process,
) -> None:
    # Within the start-up window an end marker with no line before it may be history from
    # before the node started, or a replay whose lines are queued behind it: the lines decide.
    msg = _run_scan(start_process, "at start-up", n_lines=12, before_marker=0, gap_s=0.05,
                    history_window_s=60.0, settle_s=0.0)
    assert msg is not None and msg.complete, msg and list(msg.warnings)
    assert (msg.scan_id, msg.lines_received) == ("at start-up", 12)


def test_an_end_marker_with_no_line_at_start_up_is_history(start_process) -> None:
    msg = _run_scan(start_process, "history", n_lines=12, before_marker=0, gap_s=0.05,
                    stop_after=0, history_window_s=60.0, settle_s=0.0)
    assert msg is None  # ignored as history, not reported as a scan that lost every line


def test_a_scan_whose_cleaning_fails_still_reaches_the_fitter(monkeypatch) -> None:
    # The cleaner node in this process, its cleaning made to fail: the fitter still gets a
    # (empty) stride, so it answers and the scan's report says why, instead of never coming.
    import rclpy
    from damage_inspection_msgs.msg import CleanedScan, ScanStatus
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2

    import damage_inspection.nodes.cleaner as cleaner_node
    from damage_inspection.io.messages import header
    from damage_inspection.io.pointcloud import xyz_to_cloud
    from damage_inspection.ros.qos import (
        SCAN_LINES,
        SCAN_STATUS,
        STAGE,
        TOPIC_CLEANED,
        TOPIC_FIT_SAMPLE,
        TOPIC_SCAN_LINES,
        TOPIC_SCAN_STATUS,
    )

    def failing_clean(*_args, **_kwargs):
        raise RuntimeError("cleaning exploded")

    monkeypatch.setattr(cleaner_node, "clean_stage", failing_clean)
    rclpy.init()
    executor = SingleThreadedExecutor()
    got: dict[str, Any] = {}
    made: list[Any] = []
    try:
        cleaner = cleaner_node.Cleaner()
        feeder = Node("test_cleaner_failure_feeder")
        made += [cleaner, feeder]
        for n in (cleaner, feeder):
            executor.add_node(n)
        lines = feeder.create_publisher(PointCloud2, TOPIC_SCAN_LINES, SCAN_LINES)
        status = feeder.create_publisher(ScanStatus, TOPIC_SCAN_STATUS, SCAN_STATUS)
        for topic in (TOPIC_FIT_SAMPLE, TOPIC_CLEANED):
            feeder.create_subscription(CleanedScan, topic,
                                       lambda m, t=topic: got.__setitem__(t, m), STAGE)

        def spin(seconds: float, done=lambda: False) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end and not done():
                executor.spin_once(timeout_sec=0.02)

        spin(1.5)  # discovery, and past the start-up history window
        status.publish(ScanStatus(header=header("aacmm_base", time.time_ns()), scan_id="boom",
                                  state=ScanStatus.STARTED))
        spin(0.2)
        for i in range(5):
            lines.publish(xyz_to_cloud(_line(i), "aacmm_base", time.time_ns()))
        spin(0.2)
        status.publish(ScanStatus(header=header("aacmm_base", time.time_ns()), scan_id="boom",
                                  state=ScanStatus.COMPLETED, lines_sent=5, points_sent=1000))
        spin(10, lambda: len(got) == 2)
    finally:
        executor.shutdown()
        for n in made:  # else this process's /cleaner stays on the graph for the next tests
            n.destroy_node()
        rclpy.try_shutdown()
    assert set(got) == {TOPIC_FIT_SAMPLE, TOPIC_CLEANED}
    sample, cleaned = got[TOPIC_FIT_SAMPLE], got[TOPIC_CLEANED]
    assert sample.scan_id == cleaned.scan_id == "boom"
    assert sample.cloud.width * sample.cloud.height == 0
    assert cleaned.cloud.width * cleaned.cloud.height == 0 and cleaned.lines_received == 5
    assert any("cleaning failed on this scan (RuntimeError: cleaning exploded)" in w
               for w in cleaned.warnings), list(cleaned.warnings)


def test_a_best_effort_scanner_driver_feeds_a_whole_scan(start_process) -> None:
    """A driver publishing with the sensor-data profile (best effort) cannot match the default
    reliable subscription; with ``scan_lines_reliability:=best_effort`` its scan arrives."""
    from rclpy.qos import qos_profile_sensor_data

    msg = _run_scan(start_process, "driver", n_lines=60, before_marker=60, gap_s=0.0,
                    lines_qos=qos_profile_sensor_data,
                    cleaner_args=("-p", "scan_lines_reliability:=best_effort"))
    assert msg is not None, "no CleanedScan: the best-effort lines did not reach the cleaner"
    assert (msg.lines_received, msg.complete) == (60, True), list(msg.warnings)


def test_a_best_effort_driver_the_default_cannot_match_is_named_in_the_log(
        start_process, tmp_path) -> None:
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from damage_inspection.ros.qos import TOPIC_SCAN_LINES

    start_process([sys.executable, "-m", "damage_inspection.nodes.cleaner"], "cleaner")
    rclpy.init()
    node = Node("test_incompatible_driver")
    log = tmp_path / "cleaner.log"
    try:
        node.create_publisher(PointCloud2, TOPIC_SCAN_LINES, qos_profile_sensor_data)
        deadline = time.monotonic() + 60
        while "scan_lines_reliability:=best_effort" not in log.read_text():
            assert time.monotonic() < deadline, log.read_text()
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def test_two_suites_on_one_domain_are_warned_about(start_process, tmp_path) -> None:
    for name in ("cleaner_a", "cleaner_b"):
        start_process([sys.executable, "-m", "damage_inspection.nodes.cleaner"], name)
    logs = [tmp_path / "cleaner_a.log", tmp_path / "cleaner_b.log"]
    deadline = time.monotonic() + 30
    while not any("two suites share it" in p.read_text() for p in logs):
        assert time.monotonic() < deadline, [p.read_text() for p in logs]
        time.sleep(0.2)


def test_back_to_back_scans_keep_their_own_lines(start_process) -> None:
    """Six scans with no gap between them, lines 1 ms apart: every scan gets exactly its lines
    (each scan's lines lie at their own height), though a STARTED can overtake the last lines
    of the scan before it and a COMPLETED trail the first lines of the next."""
    import rclpy
    from damage_inspection_msgs.msg import ScanStatus
    from rclpy.node import Node

    from damage_inspection.io.pointcloud import cloud_to_xyz, xyz_to_cloud

    n_lines, n_scans = 60, 6
    start_process([sys.executable, "-m", "damage_inspection.nodes.cleaner", "--ros-args",
                   "-p", "find_table:=false"], "cleaner")
    rclpy.init()
    node = Node("test_back_to_back_driver")
    got: list[Any] = []
    try:
        lines, status = _feeder(node, got)
        time.sleep(1.2)
        for k in range(n_scans):
            scan_id = f"back-to-back-{k}"
            _marker(status, scan_id, ScanStatus.STARTED)
            for i in range(n_lines):
                line = _line(i)
                line[:, 0] += 0.05 * k  # each scan's lines at their own x
                lines.publish(xyz_to_cloud(line, "aacmm_base", time.time_ns()))
                time.sleep(0.001)
            _marker(status, scan_id, ScanStatus.COMPLETED, n_lines)
        deadline = time.monotonic() + 30

        def ours() -> list[Any]:  # other tests' cleaners' history may arrive too
            return [m for m in got if m.scan_id.startswith("back-to-back-")]

        while len(ours()) < n_scans and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    got = ours()
    assert [m.scan_id for m in got] == [f"back-to-back-{k}" for k in range(n_scans)]
    for k, msg in enumerate(got):
        assert msg.complete and msg.lines_received == n_lines, (k, list(msg.warnings))
        xyz, _ = cloud_to_xyz(msg.cloud)
        assert np.all(np.abs(xyz[:, 0] - 0.05 * k) < 0.02), k  # none of another scan's lines


def test_lines_of_a_scan_that_arrive_after_the_next_one_started_still_reach_it(
        start_process) -> None:
    """The last lines of a scan come 0.5 s late, after its COMPLETED and the next scan's
    STARTED (longer than the reorder window): stamped before its end, they go to it, and the
    next scan gets only its own."""
    import rclpy
    from damage_inspection_msgs.msg import ScanStatus
    from rclpy.node import Node

    from damage_inspection.io.pointcloud import xyz_to_cloud

    start_process([sys.executable, "-m", "damage_inspection.nodes.cleaner", "--ros-args",
                   "-p", "find_table:=false", "-p", f"completion_grace_s:={GRACE_S * 5}"],
                  "cleaner")
    rclpy.init()
    node = Node("test_late_lines_driver")
    got: list[Any] = []
    try:
        lines, status = _feeder(node, got)
        time.sleep(1.2)

        def marker(scan_id: str, state: int, stamp_ns: int, n: int = 0) -> None:
            _marker(status, scan_id, state, n, stamp_ns=stamp_ns)

        first = [(_line(i), time.time_ns()) for i in range(30)]
        marker("late-a", ScanStatus.STARTED, first[0][1] - 1000)
        for line, stamp in first[:25]:
            lines.publish(xyz_to_cloud(line, "aacmm_base", stamp))
        marker("late-a", ScanStatus.COMPLETED, first[-1][1] + 1000, 30)
        marker("late-b", ScanStatus.STARTED, first[-1][1] + 2000)
        time.sleep(0.5)  # the last five lines of late-a were held up on the way
        for line, stamp in first[25:]:
            lines.publish(xyz_to_cloud(line, "aacmm_base", stamp))
        for i in range(20):
            line = _line(i)
            line[:, 0] += 0.05
            lines.publish(xyz_to_cloud(line, "aacmm_base", time.time_ns()))
        marker("late-b", ScanStatus.COMPLETED, time.time_ns(), 20)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and {"late-a", "late-b"} - {m.scan_id for m in got}:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    by_id = {m.scan_id: m for m in got if m.scan_id.startswith("late-")}
    assert (by_id["late-a"].lines_received, by_id["late-a"].complete) == (30, True), \
        list(by_id["late-a"].warnings)
    assert (by_id["late-b"].lines_received, by_id["late-b"].complete) == (20, True), \
        list(by_id["late-b"].warnings)


def test_a_best_effort_driver_at_ten_times_the_scanners_line_rate_loses_no_line(
        start_process) -> None:
    """1000 lines/s of 1,500 points (ten times the RS4's 100 lines/s, 1.5 M points/s) from a
    sensor-data publisher: with ``scan_lines_reliability:=best_effort`` every line arrives."""
    import rclpy
    from damage_inspection_msgs.msg import ScanStatus
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data

    from damage_inspection.io.pointcloud import xyz_to_cloud

    n_lines, rate = 800, 1000.0
    theta = np.linspace(-1.2, 1.2, 1500)
    start_process([sys.executable, "-m", "damage_inspection.nodes.cleaner", "--ros-args",
                   "-p", "scan_lines_reliability:=best_effort", "-p", "find_table:=false"],
                  "cleaner")
    rclpy.init()
    node = Node("test_fast_best_effort_driver")
    got: list[Any] = []
    try:
        lines, status = _feeder(node, got, qos_profile_sensor_data)
        time.sleep(1.2)
        _marker(status, "fast-driver", ScanStatus.STARTED)
        t0 = time.monotonic()
        for i in range(n_lines):
            while time.monotonic() < t0 + i / rate:
                pass
            line = np.column_stack([0.0125 * np.sin(theta), np.full(1500, 1e-4 * i),
                                    0.2 - 0.0125 * np.cos(theta)]).astype(np.float32)
            lines.publish(xyz_to_cloud(line, "aacmm_base", time.time_ns()))
        sent_rate = n_lines / (time.monotonic() - t0)
        _marker(status, "fast-driver", ScanStatus.COMPLETED, n_lines, points_per_line=1500)
        deadline = time.monotonic() + 30
        while not any(m.scan_id == "fast-driver" for m in got) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    msg = next(m for m in got if m.scan_id == "fast-driver")
    assert sent_rate > 0.8 * rate
    assert (msg.lines_received, msg.complete) == (n_lines, True), list(msg.warnings)
