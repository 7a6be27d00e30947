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
from typing import Any

from damage_inspection.cli.inspect import add_inspect
from damage_inspection.cli.model import (
    add_domain,
    add_ensemble,
    add_evaluate,
    add_train,
    add_unpack,
)
from damage_inspection.cli.scan import add_convert, add_simulate
from damage_inspection.core.allocator import keep_freed_memory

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


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the main job: the node suite on a bag, report printed")
    p.add_argument("bag", nargs="?", type=Path, default=None,
                   help="rosbag2 MCAP scan (default: the bundled bags/validation_part.mcap)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="replay speed: 1 = recorded timing, 0 = as fast as the nodes take it")
    p.add_argument("--out", type=Path, default=Path("out"), help="folder for report and picture")
    p.add_argument("--timeout", type=float, default=180.0, help="give up after S seconds")
    p.add_argument("--detector", choices=("auto", "lstm", "threshold"), default=None)
    p.add_argument("--quiet", action="store_true", help="do not forward the nodes' logs")
    p.add_argument("--isolated", action="store_true",
                   help="claim a free ROS domain of its own, discovery on this host only "
                        "(default: the caller's ROS_DOMAIN_ID and discovery settings)")
    p.add_argument("--namespace", default="", help="namespace of the nodes and topics (e.g. "
                   "arm1: the report on /arm1/inspection/damage_report)")
    p.add_argument("--sim-time", action="store_true",
                   help="the bag's /clock for every node (use_sim_time): stamps in bag time")

    def run(args: argparse.Namespace) -> int:
        from damage_inspection.ros.run_suite import run_command

        if args.rate < 0:
            raise ValueError(f"--rate must be >= 0, got {args.rate}")
        return run_command(args)

    p.set_defaults(handler=run)


def _add_detect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detect", help="the whole pipeline in one process on a bag or point file")
    p.add_argument("input", type=Path, nargs="+",
                   help=".mcap bag or .xyz .txt .csv .asc .pcd .ply .e57 file; several: scans "
                        "of one part in one measurement frame (a scan and the rescans its "
                        "report's rescan_requests asked for), merged as further passes")
    p.add_argument("--reference", type=Path, default=None, metavar="GOOD",
                   help="a scan (bag or point file) of a good part of the same design: its "
                        "designed grooves and flats, aligned onto this scan, are taken out of "
                        "the map, so that only departures from the design are damage")
    p.add_argument("--report", type=Path, required=True,
                   help="REPORT.json to write; - for standard output (the table then goes to "
                        "standard error)")
    p.add_argument("--csv", type=Path, default=None, help="the ranges as CSV, one row a range")
    p.add_argument("--plot", type=Path, default=None, help="deviation-map picture (.png)")
    p.add_argument("--repair-meshes", type=Path, default=None, metavar="DIR",
                   help="write each range's repair geometry into DIR: a closed mesh of the "
                        "material to add (dent) or remove (bump), part frame, as PLY (metres) "
                        "and STL (mm)")
    p.add_argument("--html", type=Path, default=None,
                   help="a self-contained HTML inspection report (one file, nothing fetched): "
                        "verdict, part, map, ranges, warnings, resolution, provenance")
    p.add_argument("--units", choices=("auto", "mm", "m", "um", "in"), default="auto",
                   help="unit of a point file (bags are metres); auto: mm or m, whichever makes "
                        "the points the size of a scanned part (PCD and PLY: m when both do), "
                        "said in the report")
    p.add_argument("--slice-pitch-mm", type=float, default=0.05, help="slice thickness, mm")
    p.add_argument("--angle-bins", type=int, default=0, help="samples per slice (0: auto)")
    p.add_argument("--no-pass-registration", dest="register_passes", action="store_false",
                   help="leave each pass where the arm put it (default: moved onto the fitted "
                        "cylinder, passes told apart by the pauses between lines, or by the "
                        "point order in a point file)")
    p.add_argument("--detector", choices=("auto", "lstm", "threshold"), default="auto")
    p.add_argument("--model", default=None, help="LSTM weights (default: the shipped model)")
    p.add_argument("--no-evidence-gate", dest="evidence_gate", action="store_false",
                   help="report every range the damaged slices give, also those the points "
                        "do not show above the scan's own noise (default: left out, counted "
                        "in the warnings)")
    p.add_argument("--evidence-alpha", type=float, default=None,
                   help="false-discovery rate of the evidence test over a scan's ranges "
                        "(default: DetectParams.evidence_alpha, 0.01)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sample-consensus stages")
    p.add_argument("--tolerance", default=None, metavar="MM|FILE.yaml",
                   help="acceptance limit of a range's depth, mm (dents and bumps), or a YAML "
                        "file of limits per kind and per zone of the part (docs/CONTRACT.md): "
                        "the report gets a verdict, and the exit status is 0 pass, 1 fail, 3 "
                        "not inspected (no part, or an incomplete scan); without a tolerance "
                        "it is 0 no damage, 1 damage found, 3 not inspected")
    p.add_argument("--tolerance-dent", type=float, default=None, metavar="MM",
                   help="the limit for material missing (default: --tolerance's)")
    p.add_argument("--tolerance-bump", type=float, default=None, metavar="MM",
                   help="the limit for material in excess (default: --tolerance's)")
    p.add_argument("--min-area-mm2", type=float, default=None,
                   help="ranges smaller than this are within tolerance whatever their depth "
                        "(default: 0, or the tolerance file's)")
    talk = p.add_mutually_exclusive_group()
    talk.add_argument("--quiet", action="store_true",
                      help="print nothing but errors: the report, the exit status and the "
                           "files written carry the result")
    talk.add_argument("--verbose", action="store_true",
                      help="also print the map's resolution and the parameters used")

    def run(args: argparse.Namespace) -> int:
        from damage_inspection.cli.detect_file import detect_command

        for path in [*args.input, *([args.reference] if args.reference else [])]:
            if not path.exists():
                raise FileNotFoundError(f"{path}: no such file")
        return detect_command(args)

    p.set_defaults(handler=run)


def _add_launch(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("launch", help="start the seven nodes (rclpy-only launcher) until Ctrl-C")
    p.add_argument("--nodes", type=Path, default=None, help="node table (YAML)")
    p.add_argument("--params", type=Path, default=None, help="ROS 2 parameter file (YAML)")
    p.add_argument("--namespace", default="", help="namespace of every node and topic (e.g. "
                   "arm1: /arm1/aacmm/scan_lines); two suites in two namespaces share a domain")

    def run(args: argparse.Namespace) -> int:
        from damage_inspection.ros.launcher import main as launch_main

        argv = ["--namespace", args.namespace] if args.namespace else []
        if args.nodes:
            argv += ["--nodes", str(args.nodes)]
        if args.params:
            argv += ["--params", str(args.params)]
        return launch_main(argv)

    p.set_defaults(handler=run)


#: Subcommand registrars; each adds its parser and sets ``handler``.
REGISTRARS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_run,
    _add_detect,
    _add_launch,
    add_inspect,
    _add_topics,
    _add_publish_report,
    add_simulate,
    add_convert,
    add_train,
    add_evaluate,
    add_ensemble,
    add_unpack,
    add_domain,
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``damage-inspect``."""
    parser = argparse.ArgumentParser(
        prog="damage-inspect",
        description="Surface damage detection on laser-scanned cylinders (ROS 2 Jazzy suite).",
    )
    from damage_inspection import __version__

    parser.add_argument("--version", action="version", version=f"damage-inspect {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser = sub.add_parser

    def with_defaults(*args: Any, **kwargs: Any) -> argparse.ArgumentParser:
        # Every subcommand's --help shows each option's default.
        kwargs.setdefault("formatter_class", _DefaultsHelp)
        return add_parser(*args, **kwargs)

    sub.add_parser = with_defaults  # type: ignore[method-assign]
    for register in REGISTRARS:
        register(sub)
    return parser


class _DefaultsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """``(default: X)`` after an option's help, unless it has no default to show."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    keep_freed_memory()
    try:
        return int(args.handler(args) or 0)
    except InputErrors as exc:
        print(f"damage-inspect {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
