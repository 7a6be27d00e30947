"""The standard rclpy ``main`` for every node of the suite (ros2/examples style)."""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from damage_inspection.ros_env import ensure_ament_prefix


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> None:
    """Init rclpy, build the node, spin until Ctrl-C or shutdown, then clean up."""
    ensure_ament_prefix()
    rclpy.init(args=args)
    node = None
    try:
        node = factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def stage_failure(node: Node, stage: str, exc: BaseException) -> str:
    """Log a stage's unexpected failure on one scan; the warning to carry into its report.

    A stage node must outlive one bad scan: the failure travels downstream as a warning, so the
    report on that scan says what went wrong instead of never coming.
    """
    import traceback

    node.get_logger().error(f"{stage} failed on this scan: {exc!r}\n"
                            + "".join(traceback.format_exception(exc))[-2000:])
    return f"{stage} failed on this scan ({type(exc).__name__}: {exc})"
