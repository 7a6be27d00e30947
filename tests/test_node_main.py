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
