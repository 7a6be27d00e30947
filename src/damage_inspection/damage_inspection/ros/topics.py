"""``damage-inspect topics list | echo TOPIC | hz TOPIC``: the pip route has no ``ros2`` command.

Behaves like ``ros2 topic``: QoS for echo and hz is chosen from the publishers found on the
graph (as ros2cli's ``choose_qos`` does), so latched (transient local) topics such as
``/inspection/damage_report`` are received by a late echo too.
"""

from __future__ import annotations

import importlib
import json
import statistics
import sys
import time
from typing import Any, TextIO

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from damage_inspection.io.messages import msg_to_dict
from damage_inspection.ros.env import ensure_ament_prefix


class TopicError(RuntimeError):
    """A topic that cannot be listed, typed or subscribed (message for the user)."""


def message_class(type_name: str) -> type:
    """The Python class of ``pkg/msg/Type``."""
    try:
        package, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ValueError, ImportError, AttributeError) as exc:
        raise TopicError(f"message type {type_name!r} is not importable here ({exc})") from exc


def _wait_for_graph(node: Node, seconds: float, topic: str | None = None) -> dict[str, list[str]]:
    """Spin until discovery settles (or ``topic`` appears); returns {topic: [types]}."""
    deadline = time.monotonic() + seconds
    topics: dict[str, list[str]] = {}
    stable_since = time.monotonic()
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        current = dict(node.get_topic_names_and_types())
        if current != topics:
            topics, stable_since = current, time.monotonic()
        if topic is not None and topic in topics:
            break
        if topic is None and topics and time.monotonic() - stable_since > 0.5:
            break
    return topics


def choose_qos(node: Node, topic: str) -> QoSProfile:
    """Subscriber QoS matching the topic's publishers (reliable/transient local if all are)."""
    infos = node.get_publishers_info_by_topic(topic)
    reliable = bool(infos) and all(
        i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos
    )
    latched = bool(infos) and all(
        i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _topic_type(node: Node, topic: str, wait_s: float) -> str:
    topics = _wait_for_graph(node, wait_s, topic)
    if topic not in topics:
        raise TopicError(f"topic {topic} not found on ROS domain (waited {wait_s:g} s)")
    return topics[topic][0]


def list_topics(wait_s: float = 2.0, out: TextIO = sys.stdout) -> int:
    """Print every topic with its type and publisher/subscriber counts."""
    node = Node("damage_inspect_topics")
    try:
        topics = _wait_for_graph(node, wait_s)
        for name in sorted(topics):
            pubs = node.count_publishers(name)
            subs = node.count_subscribers(name)
            out.write(f"{name} [{', '.join(topics[name])}] pub={pubs} sub={subs}\n")
        return 0
    finally:
        node.destroy_node()


def echo_topic(
    topic: str,
    count: int = 0,
    timeout_s: float = 0.0,
    max_array: int | None = 16,
    wait_s: float = 5.0,
    out: TextIO = sys.stdout,
) -> int:
    """Print messages of ``topic`` as JSON, one document per message.

    Stops after ``count`` messages (0: never) or ``timeout_s`` seconds (0: never); exit
    status 0 when at least one message was printed, 1 otherwise.
    """
    node = Node("damage_inspect_echo")
    try:
        cls = message_class(_topic_type(node, topic, wait_s))
        received: list[int] = [0]

        def on_message(msg: Any) -> None:
            out.write(json.dumps(msg_to_dict(msg, max_array), indent=1) + "\n---\n")
            out.flush()
            received[0] += 1

        node.create_subscription(cls, topic, on_message, choose_qos(node, topic))
        deadline = time.monotonic() + timeout_s if timeout_s > 0 else float("inf")
        while (count == 0 or received[0] < count) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        return 0 if received[0] else 1
    finally:
        node.destroy_node()


def hz_topic(
    topic: str,
    window: int = 100,
    duration_s: float = 0.0,
    wait_s: float = 5.0,
    out: TextIO = sys.stdout,
) -> int:
    """Print the receive rate of ``topic`` once a second (messages are not deserialised)."""
    node = Node("damage_inspect_hz")
    try:
        cls = message_class(_topic_type(node, topic, wait_s))
        arrivals: list[float] = []

        def on_message(_raw: bytes) -> None:
            arrivals.append(time.monotonic())

        node.create_subscription(cls, topic, on_message, choose_qos(node, topic), raw=True)
        start = time.monotonic()
        next_print = start + 1.0
        while duration_s <= 0 or time.monotonic() - start < duration_s:
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() >= next_print:
                next_print += 1.0
                recent = arrivals[-(window + 1):]
                if len(recent) < 2:
                    out.write("no new messages\n")
                    continue
                gaps = [b - a for a, b in zip(recent, recent[1:], strict=False)]
                mean = statistics.fmean(gaps)
                out.write(
                    f"average rate: {1.0 / mean:.3f}\n\tmin: {min(gaps):.4f}s "
                    f"max: {max(gaps):.4f}s std dev: {statistics.pstdev(gaps):.5f}s "
                    f"window: {len(gaps)}\n"
                )
                out.flush()
        return 0 if arrivals else 1
    finally:
        node.destroy_node()


def run_topics_command(args: Any) -> int:
    """Entry for the CLI's ``topics`` subcommand (args from argparse)."""
    ensure_ament_prefix()
    rclpy.init()
    try:
        if args.topics_command == "list":
            return list_topics(wait_s=args.wait)
        if args.topics_command == "echo":
            return echo_topic(
                args.topic,
                count=args.count,
                timeout_s=args.timeout,
                max_array=None if args.full else 16,
                wait_s=args.wait,
            )
        return hz_topic(args.topic, window=args.window, duration_s=args.duration, wait_s=args.wait)
    except TopicError as exc:
        print(f"damage-inspect topics: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        rclpy.try_shutdown()
