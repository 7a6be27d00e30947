"""``damage-inspect run [BAG]``: the main job.

Starts the seven nodes through the launcher on a ROS domain of its own (localhost discovery),
replays BAG, waits for the DamageReport of that scan on ``/inspection/damage_report``, prints
its ranges (mm, degrees), writes ``DIR/NAME.report.json`` and the deviation-map picture
``DIR/NAME.deviation_map.png``, and stops the nodes. Any subscriber on the same domain sees the
same report while it runs (the domain is printed).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from damage_inspection.core.report import format_report, read_report_json, write_report_json
from damage_inspection.io.scan_bags import bag_scan_ids
from damage_inspection.ros.env import ensure_ament_prefix, isolated_environment
from damage_inspection.ros.launcher import (
    Launcher,
    default_node_table,
    default_params_file,
    load_node_table,
    normalise_namespace,
)

REPO = Path(__file__).resolve().parents[4]
DEFAULT_BAG = REPO / "bags" / "validation_part.mcap"


def truth_path(bag: Path) -> Path:
    """``SCAN.truth.json`` beside a bag."""
    return bag.with_name(bag.name.removesuffix(".mcap") + ".truth.json")


def run_suite(
    bag: Path,
    rate: float,
    out_dir: Path,
    timeout_s: float = 180.0,
    detector: str | None = None,
    quiet: bool = False,
    isolated: bool = False,
    namespace: str = "",
    sim_time: bool = False,
) -> int:
    """Run the suite on one bag; returns the exit status (0: report received).

    The nodes and this process use the caller's DDS settings (``ROS_DOMAIN_ID``,
    ``ROS_AUTOMATIC_DISCOVERY_RANGE``, ``ROS_LOCALHOST_ONLY`` as given), so that a planner on
    the cell's domain receives the report. ``isolated``: a free domain of its own, discovery on
    this host only, instead (tests, and a demo that must not meet other ROS software).
    ``namespace``: the nodes' and this process's (two suites in two namespaces share a
    domain). ``sim_time``: the replayer publishes the bag's ``/clock`` and every other node
    runs with ``use_sim_time``, so the report is stamped in the bag's time.
    """
    bag = Path(bag)
    if not bag.exists():
        raise FileNotFoundError(f"{bag}: no such bag")
    from damage_inspection.io.bagio import bag_summary

    summary = bag_summary(bag)  # a bag that is not MCAP fails here, with one line
    name = bag.name.removesuffix(".mcap")
    if isolated:
        env = isolated_environment()
        os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID",
                                               "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
    else:
        env = dict(os.environ)
    ensure_ament_prefix()
    env["AMENT_PREFIX_PATH"] = os.environ.get("AMENT_PREFIX_PATH", "")
    domain = env.get("ROS_DOMAIN_ID") or "0 (unset: the default)"
    where = ("isolated, discovery on this host" if isolated else
             "the caller's DDS settings")
    ns = normalise_namespace(namespace)
    print(f"damage-inspect run: {bag} ({summary.message_count} messages, "
          f"{summary.duration_s:.2f} s recorded) at rate {rate:g} on ROS_DOMAIN_ID="
          f"{domain} ({where})" + (f", namespace {ns}" if ns != "/" else ""), flush=True)
    overrides: dict[str, dict[str, Any]] = {
        "scan_replayer": {"bag_path": str(bag.resolve()), "rate": float(rate)},
    }
    if detector:
        overrides["lstm_classifier"] = {"detector": detector}
    specs = load_node_table(default_node_table())
    if sim_time:
        overrides["scan_replayer"]["publish_clock"] = True
        for spec in specs:
            if spec.name != "scan_replayer":
                overrides.setdefault(spec.name, {})["use_sim_time"] = True
    sink = open(os.devnull, "w") if quiet else sys.stdout  # noqa: SIM115
    launcher = Launcher(specs, default_params_file(), overrides=overrides, env=env, out=sink,
                        namespace=namespace)
    import rclpy
    from rclpy.node import Node

    rclpy.init()
    node = Node("damage_inspect_run", namespace=normalise_namespace(namespace))
    reports: list[Any] = []
    slices: dict[str, Any] = {}
    try:
        from damage_inspection_msgs.msg import DamageReport, ScanStatus, SliceProfiles

        from damage_inspection.ros.qos import (
            DAMAGE_REPORT,
            SCAN_STATUS,
            STAGE,
            TOPIC_DAMAGE_REPORT,
            TOPIC_SCAN_STATUS,
            TOPIC_SLICES,
            relative,
        )

        phases = RunPhases(time.monotonic())
        node.create_subscription(DamageReport, relative(TOPIC_DAMAGE_REPORT),
                                 lambda m: (reports.append(m), phases.report(m.scan_id)),
                                 DAMAGE_REPORT)
        node.create_subscription(ScanStatus, relative(TOPIC_SCAN_STATUS), phases.status,
                                 SCAN_STATUS)
        node.create_subscription(SliceProfiles, relative(TOPIC_SLICES),
                                 lambda m: slices.__setitem__(m.scan_id, m), STAGE)
        expected = bag_scan_ids(bag)
        launcher.start()
        deadline = time.monotonic() + timeout_s
        mine: list[Any] = []
        while not mine and time.monotonic() < deadline and not launcher.lost():
            rclpy.spin_once(node, timeout_sec=0.1)
            mine = [r for r in reports if r.scan_id in expected]
        if not mine and launcher.lost():
            print(f"damage-inspect run: error: {', '.join(launcher.lost())} down for good "
                  f"(restarts: {launcher.restarts()}): no report for scan {sorted(expected)}",
                  file=sys.stderr)
            return 1
        if not mine:
            print(f"damage-inspect run: error: no DamageReport for scan {sorted(expected)} "
                  f"within {timeout_s:g} s (restarts: {launcher.restarts()})", file=sys.stderr)
            return 1
        # The slices message of the same scan travels alongside; give it a moment.
        msg = mine[0]
        settle = time.monotonic() + 2.0
        while msg.scan_id not in slices and time.monotonic() < settle:
            rclpy.spin_once(node, timeout_sec=0.05)
        status = _write_outputs(msg, slices.get(msg.scan_id), bag, name, out_dir)
        print(phases.line(msg.scan_id))
        return status
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        launcher.stop()
        if sink is not sys.stdout:
            sink.close()


@dataclass
class RunPhases:
    """When the replay of each scan began and ended and its report came, as this process saw
    them (monotonic seconds), for the timing line ``run`` prints."""

    launched: float
    started: dict[str, float] = field(default_factory=dict)
    ended: dict[str, float] = field(default_factory=dict)
    reported: dict[str, float] = field(default_factory=dict)

    def status(self, msg: Any) -> None:
        now = time.monotonic()
        if int(msg.state) == 0:
            self.started.setdefault(msg.scan_id, now)
        else:
            self.ended.setdefault(msg.scan_id, now)

    def report(self, scan_id: str) -> None:
        self.reported.setdefault(scan_id, time.monotonic())

    def line(self, scan_id: str) -> str:
        """``timing: nodes up ... s after launch, replay ... s, report ... s after its end``
        (what was not seen is left out)."""
        parts = []
        start, end = self.started.get(scan_id), self.ended.get(scan_id)
        done = self.reported.get(scan_id)
        if start is not None:
            parts.append(f"nodes up and replay begun {start - self.launched:.2f} s after launch")
            if end is not None:
                parts.append(f"replay {end - start:.2f} s")
            if done is not None:
                parts.append(f"report {done - start:.2f} s after the replay began")
        if end is not None and done is not None:
            parts.append(f"{done - end:.2f} s after it ended" if start is not None
                         else f"report {done - end:.2f} s after the replay ended")
        return "timing: " + (", ".join(parts) or "no scan marker seen")


def _write_outputs(msg: Any, slices: Any, bag: Path, name: str, out_dir: Path) -> int:
    from damage_inspection.io.messages import report_from_msg
    from damage_inspection.pipeline import report_provenance

    report = report_from_msg(msg)
    report.source = report.source or str(bag)
    # The nodes' parameters are the parameter file's: not known here, so not stated.
    report.extra.update(report_provenance(None, report.detector))
    truth_file = truth_path(bag)
    truth = read_report_json(truth_file) if truth_file.is_file() else None
    out_dir.mkdir(parents=True, exist_ok=True)
    report_file = write_report_json(report, out_dir / f"{name}.report.json")
    print()
    print(format_report(report, truth))
    print(f"report: {report_file}")
    if slices is not None and slices.slice_count:
        from damage_inspection.io.plotting import plot_report
        from damage_inspection.ros.stage_msgs import dmap_from_msg

        dmap, _ = dmap_from_msg(slices, report.part.radius)
        picture = plot_report(dmap, report, out_dir / f"{name}.deviation_map.png")
        print(f"picture: {picture}")
    else:
        print("picture: none (no deviation map for this scan)")
    return 0


def run_command(args: Any) -> int:
    """Entry of the CLI's ``run`` subcommand."""
    return run_suite(args.bag or DEFAULT_BAG, args.rate, args.out, args.timeout,
                     args.detector, args.quiet, isolated=args.isolated,
                     namespace=args.namespace, sim_time=args.sim_time)
