"""``damage-inspect inspect [BAG]``: the example client of the suite's ``inspect`` action.

A planner asks the running suite (its ``inspector`` node, on the caller's DDS settings) to
inspect a bag, or the next live scan, prints the feedback as the scan goes through the stages
and the report at the end, and may write it as REPORT.json. Exit 0 with a report, 1 without.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any


def inspect_command(args: argparse.Namespace) -> int:
    """Send one Inspect goal and wait for its result."""
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.node import Node

    from damage_inspection.core.report import format_report, write_report_json
    from damage_inspection.io.messages import report_from_msg
    from damage_inspection.ros.env import ensure_ament_prefix
    from damage_inspection.ros.launcher import normalise_namespace

    if args.bag is not None and not args.bag.exists():
        raise FileNotFoundError(f"{args.bag}: no such bag")
    ensure_ament_prefix()
    from damage_inspection_msgs.action import Inspect

    rclpy.init()
    node = Node("damage_inspect_client", namespace=normalise_namespace(args.namespace))
    try:
        client = ActionClient(node, Inspect, "inspect")
        if not client.wait_for_server(timeout_sec=args.wait):
            print(f"damage-inspect inspect: error: no inspect action server in namespace "
                  f"{node.get_namespace()} within {args.wait:g} s (is the suite running?)",
                  file=sys.stderr)
            return 1
        last: list[Any] = [None]

        def on_feedback(feedback: Any) -> None:
            fb = feedback.feedback
            now = (fb.stage, fb.lines_received // 100)
            if now != last[0]:
                last[0] = now
                print(f"  {fb.stage}: {fb.lines_received} lines, {fb.points_received:,} points",
                      flush=True)

        goal = Inspect.Goal(bag_path=str(args.bag.resolve()) if args.bag else "",
                            scan_id=args.scan_id, timeout_s=float(args.timeout))
        sent = client.send_goal_async(goal, feedback_callback=on_feedback)
        rclpy.spin_until_future_complete(node, sent, timeout_sec=args.wait)
        handle = sent.result()
        if handle is None or not handle.accepted:
            print("damage-inspect inspect: error: the goal was refused (a bag that does not "
                  "exist on the suite's machine?)", file=sys.stderr)
            return 1
        result_future = handle.get_result_async()
        deadline = time.monotonic() + (args.timeout or 300.0) + args.wait
        while not result_future.done() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        if not result_future.done():
            print("damage-inspect inspect: error: no result in time", file=sys.stderr)
            return 1
        result = result_future.result().result
        print(f"inspect: {result.message}")
        if not result.success:
            return 1
        report = report_from_msg(result.report)
        print(format_report(report))
        if args.report is not None:
            print(f"report: {write_report_json(report, args.report)}")
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def add_inspect(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect inspect``."""
    p = sub.add_parser("inspect", help="ask the running suite to inspect a bag or the next "
                       "live scan (the Inspect action's example client)")
    p.add_argument("bag", nargs="?", type=Path, default=None,
                   help="bag to play through the suite (default: wait for a live scan)")
    p.add_argument("--scan-id", default="", help="the scan to report on (default: the bag's, "
                   "or the next live scan)")
    p.add_argument("--timeout", type=float, default=0.0,
                   help="give up after S seconds (0: the inspector's timeout_s)")
    p.add_argument("--wait", type=float, default=30.0,
                   help="seconds to find the action server")
    p.add_argument("--namespace", default="", help="the suite's namespace (e.g. arm1)")
    p.add_argument("--report", type=Path, default=None, help="REPORT.json to write")
    p.set_defaults(handler=inspect_command)
