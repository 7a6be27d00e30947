"""Stage nodes tell transient-local history from scans they merely started late for."""

from __future__ import annotations

import time

import pytest

from damage_inspection.ros.node_main import HistoryFilter, process_start_ns

pytestmark = pytest.mark.dds


def test_process_start_is_before_now_and_not_in_the_distant_past() -> None:
    start = process_start_ns()
    assert start <= time.time_ns()
    assert time.time_ns() - start < 3600 * 1_000_000_000  # this pytest run started recently


def test_messages_from_before_the_process_started_are_history() -> None:
    import rclpy
    from damage_inspection_msgs.msg import SliceLabels
    from rclpy.node import Node

    from damage_inspection.io.messages import header

    rclpy.init()
    node = Node("test_history_filter")
    try:
        history = HistoryFilter(node)
        old = SliceLabels(scan_id="old", header=header("aacmm_base",
                                                      process_start_ns() - 5_000_000_000))
        fresh = SliceLabels(scan_id="fresh", header=header("aacmm_base", time.time_ns()))
        # Published after this process started but before the node existed: not history.
        early = SliceLabels(scan_id="early", header=header("aacmm_base",
                                                          process_start_ns() + 1_000_000))
        assert history.is_history(old)
        assert not history.is_history(fresh)
        assert not history.is_history(early)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def test_a_parameter_set_on_a_running_node_is_refused_with_the_reason() -> None:
    import rclpy
    from rclpy.parameter import Parameter

    from damage_inspection.nodes.feature_fitter import FeatureFitter
    from damage_inspection.ros.node_main import reject_runtime_updates

    rclpy.init()
    node = FeatureFitter()
    try:
        reject_runtime_updates(node)
        (result,) = node.set_parameters([Parameter("seed", value=7)])
        assert not result.successful and "read at start-up only" in result.reason
        assert node.get_parameter("seed").value == 0  # unchanged, as the node uses it
        (result,) = node.set_parameters([Parameter("use_sim_time", value=False)])
        assert result.successful
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def test_an_integer_for_a_double_parameter_is_that_number() -> None:
    import rclpy

    from damage_inspection.nodes.scan_replayer import ScanReplayer

    rclpy.init(args=["--ros-args", "-p", "rate:=2", "-p", "wait_timeout_s:=5"])
    node = ScanReplayer()
    try:
        assert node.get_parameter("rate").value == 2.0
        assert isinstance(node.get_parameter("wait_timeout_s").value, float)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def test_two_nodes_of_one_name_on_a_domain_are_told_apart() -> None:
    import rclpy
    from rclpy.node import Node

    from damage_inspection.ros.node_main import namesakes

    rclpy.init()
    a, b, c = Node("twin"), Node("twin"), Node("single")
    try:
        deadline = time.monotonic() + 10
        while namesakes(a) < 1 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert namesakes(a) == 1 and namesakes(c) == 0
    finally:
        for n in (a, b, c):
            n.destroy_node()
        rclpy.try_shutdown()


def test_a_restarted_joiner_gets_back_both_halves_of_every_scan_it_was_joining() -> None:
    """The publisher killed while the slicer was already on the next scan: the newest slices
    are of scan B, the newest labels of scan A. Both scans are handed back whole (A's slices
    too), oldest first; a reported scan and older history are not."""
    import rclpy
    from damage_inspection_msgs.msg import DamageReport, SliceLabels, SliceProfiles
    from rclpy.node import Node

    from damage_inspection.io.messages import header

    t0 = process_start_ns() - 60_000_000_000
    rclpy.init()
    node = Node("test_history_joiner")
    try:
        history = HistoryFilter(node)
        got: list[tuple[str, str]] = []

        def on_slices(msg) -> None:  # noqa: ANN001
            if not history.is_history(msg, on_slices):
                got.append(("slices", msg.scan_id))

        def on_labels(msg) -> None:  # noqa: ANN001
            if not history.is_history(msg, on_labels):
                got.append(("labels", msg.scan_id))

        def at(scan: str, k: int, cls: type) -> object:
            return cls(scan_id=scan, header=header("aacmm_base", t0 + k * 1_000_000_000))

        for scan, k in (("Z", 0), ("A", 2), ("B", 4)):
            on_slices(at(scan, k, SliceProfiles))
        for scan, k in (("Z", 1), ("A", 3)):
            on_labels(at(scan, k, SliceLabels))
        history._on_report(at("Z", 1, DamageReport))  # Z was reported before the restart
        assert got == []  # all of it history, held
        history._decide()
        assert got == [("slices", "A"), ("labels", "A"), ("slices", "B")]
        # One input: only its newest scan, as before.
        single = HistoryFilter(node)
        again: list[str] = []

        def on_one(msg) -> None:  # noqa: ANN001
            if not single.is_history(msg, on_one):
                again.append(msg.scan_id)

        for scan, k in (("A", 2), ("B", 4)):
            on_one(at(scan, k, SliceProfiles))
        single._decide()
        assert again == ["B"]
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
