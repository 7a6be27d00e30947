"""``damage-inspect``: the offline command line (same library code as the nodes).

Each subcommand's work lives in its own module; this file only parses arguments and turns
expected failures (bad input files, impossible parameters) into a one-line error and exit
status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

#: Exceptions that mean "bad input", answered with one line and exit status 2.
InputErrors: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, IsADirectoryError)


def _add_topics(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("topics", help="list, echo or measure topics (like `ros2 topic`)")
    tsub = p.add_subparsers(dest="topics_command", required=True)
    lst = tsub.add_parser("list", help="topics on this ROS domain with types and counts")
    lst.add_argument("--wait", type=float, default=2.0, help="discovery time, s")
    echo = tsub.add_parser("echo", help="print messages of a topic as JSON")
    echo.add_argument("topic")
    echo.add_argument("--count", type=int, default=0, help="stop after N messages (0: never)")
    echo.add_argument("--timeout", type=float, default=0.0, help="stop after S seconds")
    echo.add_argument("--full", action="store_true", help="print whole arrays")
    echo.add_argument("--wait", type=float, default=5.0, help="time to find the topic, s")
    hz = tsub.add_parser("hz", help="print the receive rate of a topic")
    hz.add_argument("topic")
    hz.add_argument("--window", type=int, default=100, help="messages averaged")
    hz.add_argument("--duration", type=float, default=0.0, help="stop after S seconds")
    hz.add_argument("--wait", type=float, default=5.0, help="time to find the topic, s")

    def run(args: argparse.Namespace) -> int:
        from damage_inspection.ros.topics import run_topics_command

        return run_topics_command(args)

    p.set_defaults(handler=run)


def _add_publish_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "publish-report", help="publish a REPORT.json as a latched /inspection/damage_report"
    )
    p.add_argument("report", type=Path, help="REPORT.json or SCAN.truth.json")
    p.add_argument("--frame-id", default="aacmm_base", help="header frame of the message")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0: never)")

    def run(args: argparse.Namespace) -> int:
        from damage_inspection.ros.publish_report import publish_report

        if not args.report.is_file():
            raise FileNotFoundError(f"{args.report}: no such file")
        return publish_report(args.report, args.frame_id, args.duration)

    p.set_defaults(handler=run)


#: Subcommand registrars; each adds its parser and sets ``handler``.
REGISTRARS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_topics,
    _add_publish_report,
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``damage-inspect``."""
    parser = argparse.ArgumentParser(
        prog="damage-inspect",
        description="Surface damage detection on laser-scanned cylinders (ROS 2 Jazzy suite).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for register in REGISTRARS:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except InputErrors as exc:
        print(f"damage-inspect {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
