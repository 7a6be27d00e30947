"""The standard rclpy ``main`` for every node of the suite (ros2/examples style)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from damage_inspection.core.allocator import keep_freed_memory
from damage_inspection.ros.env import ensure_ament_prefix

#: Free heap a node keeps between scans (core.allocator): a scan's working set of a few
#: hundred MB, not a 10 M-point scan's peak for good.
NODE_TRIM_THRESHOLD = 256 * 1024 * 1024


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> None:
    """Init rclpy, build the node, spin until Ctrl-C or shutdown, then clean up."""
    ensure_ament_prefix()
    keep_freed_memory(NODE_TRIM_THRESHOLD)
    rclpy.init(args=args)
    node = None
    try:
        node = factory()
        reject_runtime_updates(node)
        warn_on_namesakes(node)
        from damage_inspection.ros.diagnostics import NodeDiagnostics

        node.diagnostics = NodeDiagnostics(node)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # Ctrl-C can shut the context down while the executor is taking a message; rclpy
        # then raises from inside the take. That is the end asked for, not a failure.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


#: Parameters a running node may take: rclpy's own.
RUNTIME_PARAMETERS = frozenset({"use_sim_time"})


def reject_runtime_updates(node: Node) -> None:
    """Refuse, with the reason, a parameter set on the running node: the suite's nodes read
    their parameters once, at start-up (a new value would otherwise be stored and silently
    not used)."""
    from rcl_interfaces.msg import SetParametersResult

    def on_set(params: list) -> SetParametersResult:
        names = [p.name for p in params if p.name not in RUNTIME_PARAMETERS]
        if not names:
            return SetParametersResult(successful=True)
        return SetParametersResult(
            successful=False,
            reason=f"{', '.join(names)}: read at start-up only; restart {node.get_name()} "
                   "(or the suite) with the new value")

    node.add_on_set_parameters_callback(on_set)


#: Seconds after start-up a node looks for another node of its name (discovery takes a moment).
NAMESAKE_CHECK_S = (2.0, 10.0)


def namesakes(node: Node) -> int:
    """How many other nodes of this node's name and namespace the graph holds."""
    me = (node.get_name(), node.get_namespace())
    return sum(1 for entry in node.get_node_names_and_namespaces() if tuple(entry) == me) - 1


def warn_on_namesakes(node: Node) -> None:
    """Warn (twice at most, a few seconds after start-up) when another node of this name runs
    on the same domain and namespace: two suites sharing it would answer each other's scans
    and publish every report twice."""
    pending = list(NAMESAKE_CHECK_S)
    started = time.monotonic()

    def check() -> None:
        if not pending or time.monotonic() - started < pending[0]:
            return
        pending.pop(0)
        others = namesakes(node)
        if others > 0:
            node.get_logger().warning(
                f"{others} other node(s) named {node.get_fully_qualified_name()} on this "
                "ROS domain: two suites share it and will answer each other's scans; give "
                "each its own ROS_DOMAIN_ID (or `damage-inspect run --isolated`)")
            pending.clear()
        if not pending:
            timer.cancel()

    timer = steady_timer(node, 0.5, check)


_IMPORTED_NS = time.time_ns()


def steady_timer(node: Node, period_s: float, callback: Callable[[], Any]) -> Any:
    """A timer on the steady clock: periods, graces and timeouts are real seconds, also with
    ``use_sim_time``, where a bag's ``/clock`` stands still once the bag has ended."""
    from rclpy.clock import Clock, ClockType

    return node.create_timer(period_s, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def process_start_ns() -> int:
    """Wall-clock time this process started, ns (Linux /proc; else when this module loaded).

    Taken from the kernel rather than from the node's constructor, so a message published
    while this process was still importing is not mistaken for history.
    """
    try:
        with open("/proc/self/stat") as stat:
            # Field 22 (starttime, clock ticks since boot), after the parenthesised command.
            ticks = int(stat.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/stat") as kernel:
            boot_s = next(int(ln.split()[1]) for ln in kernel if ln.startswith("btime"))
        start_ns = int((boot_s + ticks / os.sysconf("SC_CLK_TCK")) * 1e9)
    except (OSError, ValueError, IndexError, StopIteration):
        return _IMPORTED_NS
    # btime has one-second resolution: never later than what this process has seen itself.
    return min(start_ns, _IMPORTED_NS)


#: Seconds a restarted stage node waits, after the first message from before its start, for
#: the reports already made (transient local, like the stage topics) before it decides which
#: scan was in flight when it died.
RECOVERY_GRACE_S = 2.0
#: Messages of one input held from before a restart at most (the stage topics keep 4).
HELD_PER_INPUT = 8


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


class HistoryFilter:
    """Tells stage messages published before this node started (transient-local history), and
    recovers the scan that was in flight when an earlier process of this node died.

    A stage node that is restarted must not redo, and republish, scans that were finished
    before it came up; one that was merely slow to start must still get the scan it missed.
    The stage messages' header stamps are the publishing nodes' clock: the system clock on
    this machine, against this process's start; or, with ``use_sim_time``, the ``/clock`` of
    a replayed bag, against the node's clock at construction (0 before the first ``/clock``
    arrives, when nothing is taken for history).

    Recovery: a history message handed in with ``again`` (the callback that processes it) is
    held; :data:`RECOVERY_GRACE_S` after the first one, the newest held message of each input
    is handed back to its callback unless a DamageReport of its scan stamped after it has been
    seen (the reports are transient local too: a restarted node sees the last ten). So a
    slicer, classifier or fitter killed mid-stage finishes the scan it was on when the
    launcher restarts it, and never redoes a reported one. A node of two inputs whose newest
    messages belong to different scans (the publisher killed while the slicer was already on
    the next scan) also gets back its other input's message of each of those scans, oldest
    first, so that every scan it was joining is completed, not only the newest. While a
    message is handed back, :attr:`recovering` is the warning the node adds to what it
    publishes, so the report says the scan was recovered.
    """

    def __init__(self, node: Node, grace_s: float = RECOVERY_GRACE_S) -> None:
        self._node = node
        clock = node.get_clock()
        sim_time = bool(getattr(clock, "ros_time_is_active", False))
        self._started_ns = clock.now().nanoseconds if sim_time else process_start_ns()
        self._grace_s = grace_s
        self._reported: dict[str, int] = {}
        self._held: dict[Callable[[Any], Any], list[Any]] = {}
        self._timer: Any = None
        self._handing_back: Any = None
        #: The warning to carry while a recovered message is being processed, else None.
        self.recovering: str | None = None
        self._reports_sub: Any = None

    def _watch_reports(self) -> None:
        from damage_inspection_msgs.msg import DamageReport

        from damage_inspection.ros.qos import DAMAGE_REPORT, TOPIC_DAMAGE_REPORT, relative

        self._reports_sub = self._node.create_subscription(
            DamageReport, relative(TOPIC_DAMAGE_REPORT), self._on_report, DAMAGE_REPORT)

    def _on_report(self, msg: Any) -> None:
        stamp = _stamp_ns(msg)
        if stamp > self._reported.get(msg.scan_id, -1):
            self._reported[msg.scan_id] = stamp

    def is_history(self, msg: Any, again: Callable[[Any], Any] | None = None) -> bool:
        """True for a message stamped before this node started (the caller then ignores it
        now); with ``again``, the message may be handed back to it later (see the class)."""
        if msg is self._handing_back:
            return False
        stamp = _stamp_ns(msg)
        if stamp >= self._started_ns:
            return False
        if again is None:
            self._ignore(msg, "published before this node started")
            return True
        if self._reports_sub is None:
            self._watch_reports()
        held = self._held.setdefault(again, [])
        held.append(msg)
        held.sort(key=_stamp_ns)
        del held[:-HELD_PER_INPUT]  # a topic's transient-local depth at most
        if self._timer is None:
            self._timer = steady_timer(self._node, self._grace_s, self._decide)
        return True

    def _to_hand_back(self, held: dict[Callable[[Any], Any], list[Any]]
                      ) -> list[tuple[int, Callable[[Any], Any], Any]]:
        """``(stamp, callback, message)`` to hand back, oldest first: the newest message of each
        input, and each input's message of the scans those belong to (the newest of a scan)."""
        scans = {getattr(msgs[-1], "scan_id", "") for msgs in held.values() if msgs}
        out = []
        for again, msgs in held.items():
            chosen = {getattr(msgs[-1], "scan_id", ""): msgs[-1]} if msgs else {}
            for msg in reversed(msgs[:-1]):
                scan_id = getattr(msg, "scan_id", "")
                if scan_id in scans and scan_id not in chosen:
                    chosen[scan_id] = msg
            for msg in msgs:
                if all(msg is not kept for kept in chosen.values()):
                    self._ignore(msg, "a newer one came from before this node started")
            out += [(_stamp_ns(msg), again, msg) for msg in chosen.values()]
        out.sort(key=lambda item: item[0])
        return out

    def _ignore(self, msg: Any, why: str) -> None:
        self._node.get_logger().info(
            f"ignoring {type(msg).__name__} of scan {getattr(msg, 'scan_id', '?')!r}: {why}")

    def _decide(self) -> None:
        self._timer.cancel()
        self._node.destroy_timer(self._timer)
        held, self._held = self._held, {}
        for stamp, again, msg in self._to_hand_back(held):
            scan_id = getattr(msg, "scan_id", "")
            if self._reported.get(scan_id, -1) >= stamp:
                self._ignore(msg, "published before this node started, and reported since")
                continue
            name = self._node.get_name()
            self._node.get_logger().warning(
                f"recovering scan {scan_id!r}: its {type(msg).__name__} came before this node "
                "started and no report on it has come (a restart mid-scan)")
            self.recovering = (f"{name} restarted while this scan was in flight: the scan was "
                               f"recovered from the {type(msg).__name__} kept on its topic")
            self._handing_back = msg
            try:
                again(msg)
            finally:
                self._handing_back = None
                self.recovering = None
        self._timer = None


def stage_failure(node: Node, stage: str, exc: BaseException) -> str:
    """Log a stage's unexpected failure on one scan; the warning to carry into its report.

    A stage node must outlive one bad scan: the failure travels downstream as a warning, so the
    report on that scan says what went wrong instead of never coming.
    """
    import traceback

    node.get_logger().error(f"{stage} failed on this scan: {exc!r}\n"
                            + "".join(traceback.format_exception(exc))[-2000:])
    said = f"{stage} failed on this scan ({type(exc).__name__}: {exc})"
    diagnostics = getattr(node, "diagnostics", None)
    if diagnostics is not None:
        diagnostics.failed(stage, said)
    return said
