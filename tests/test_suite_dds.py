"""The seven nodes in separate processes over real DDS, driven by the bundled bags.

Each test starts the suite through the rclpy-only launcher on this run's isolated domain,
replays a bag, and checks the DamageReport on ``/inspection/damage_report`` against the bag's
ground truth, or against what was done to the stream (a killed node, malformed lines).
"""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from damage_inspection.core.report import read_report_json
from damage_inspection.ros.launcher import (
    Launcher,
    default_node_table,
    default_params_file,
    load_node_table,
)
from tests.conftest import wait_for

pytestmark = [pytest.mark.dds, pytest.mark.slow]

BAGS = Path(__file__).resolve().parents[1] / "bags"


class LogTap:
    """Collects the launcher's prefixed output per node."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def __call__(self, node: str, line: str) -> None:
        self.lines.append((node, line))

    def text(self, node: str) -> str:
        return "\n".join(line for name, line in self.lines if name == node)


def start_suite(
    child_env: dict[str, str], overrides: dict[str, dict[str, Any]], tmp_path: Path,
    namespace: str = "",
) -> tuple[Launcher, LogTap]:
    tap = LogTap()
    log_name = f"suite{'_' + namespace if namespace else ''}.log"
    log = open(tmp_path / log_name, "w")  # noqa: SIM115 - closed at interpreter exit
    launcher = Launcher(load_node_table(default_node_table()), default_params_file(),
                        overrides=overrides, env=child_env, out=log, on_line=tap,
                        namespace=namespace)
    launcher.start()
    return launcher, tap


def receive_reports(predicate, timeout: float) -> list[Any]:  # noqa: ANN001
    """Spin a subscriber on /inspection/damage_report until ``predicate(reports)``."""
    import rclpy
    from damage_inspection_msgs.msg import DamageReport
    from rclpy.node import Node

    from damage_inspection.ros.qos import DAMAGE_REPORT, TOPIC_DAMAGE_REPORT

    rclpy.init()
    node = Node("test_suite_listener")
    reports: list[Any] = []
    try:
        node.create_subscription(DamageReport, TOPIC_DAMAGE_REPORT, reports.append,
                                 DAMAGE_REPORT)
        deadline = time.monotonic() + timeout
        while not predicate(reports) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return reports


def overlaps(a0: float, a1: float, b0: float, b1: float) -> bool:
    return a0 <= b1 and b0 <= a1


def deepest_over(report: Any, want: Any) -> Any:
    """The deepest reported range of ``want``'s kind over its z interval (asserts one)."""
    hits = [r for r in report.ranges
            if overlaps(r.z_start, r.z_end, want.z_start, want.z_end) and r.kind == want.kind]
    assert hits, f"damage {want.id} at z {want.z_start * 1e3:.2f} mm not reported"
    return max(hits, key=lambda r: r.max_depth)


def echo_once(topic: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    """``damage-inspect topics echo TOPIC --count 1 --full``, run to its end."""
    return subprocess.run(
        [sys.executable, "-m", "damage_inspection.cli.main", "topics", "echo", topic,
         "--count", "1", "--timeout", "20", "--full"],
        env=env, capture_output=True, text=True, timeout=60)


def test_suite_replays_the_validation_part_and_reports_its_damage(
    child_env, tmp_path: Path
) -> None:
    bag = BAGS / "validation_part.mcap"
    truth = read_report_json(BAGS / "validation_part.truth.json")
    zones = tmp_path / "tolerance.yaml"  # the 0.5 mm dent (z 1.8-4.7 mm) in a tight zone
    zones.write_text("tolerance_mm: 0.9\nzones:\n  - {name: seat, z_mm: [0, 6], dent_mm: 0.3}\n")
    launcher, tap = start_suite(
        child_env, {"scan_replayer": {"bag_path": str(bag), "rate": 0.0},
                    "damage_publisher": {"tolerance_file": str(zones)}}, tmp_path)
    try:
        reports = receive_reports(
            lambda rs: any(r.scan_id == "validation_part" for r in rs), 90)
        restarts = launcher.restarts()
        # One log line per range from the publisher (its output may trail the message).
        wait_for(lambda: "validation_part" in tap.text("damage_publisher"), 10,
                 "the damage publisher's log")
        # The passes' stamps crossed the cleaner and reached the slicer with the cloud.
        wait_for(lambda: "passes (from the stamps) registered to the cylinder"
                 in tap.text("slicer_cwt"), 10,
                 "the slicer's registration log")
        # The latched outputs, read the way a user would (`topics echo` joins late): the
        # markers, the part frame on /tf_static, the repair geometry, the rescan requests.
        echo, tf_echo, mesh_echo, rescan_echo = (echo_once(topic, child_env) for topic in (
            "/inspection/damage_markers", "/tf_static", "/inspection/repair_meshes",
            "/inspection/rescan_requests"))
    finally:
        codes = launcher.stop()
    assert reports, "no DamageReport within 90 s:\n" + (tmp_path / "suite.log").read_text()
    report = next(r for r in reports if r.scan_id == "validation_part")
    assert restarts == dict.fromkeys(restarts, 0)
    assert report.complete, list(report.warnings)
    assert report.header.frame_id == "aacmm_base"
    assert report.part.shape == "cylinder"
    assert report.part.radius == pytest.approx(truth.part.radius, abs=2e-5)
    # The verdict travels in the message: the shallow dent fails its zone, the deep one passes.
    (seat,) = [r.id for r in report.ranges if r.z_start < 6e-3]
    assert report.verdict == "fail" and list(report.out_of_tolerance) == [seat]
    assert report.tolerance_dent == pytest.approx(0.9e-3)
    assert "verdict fail" in tap.text("damage_publisher")
    assert report.part.length == pytest.approx(truth.part.length, abs=2e-4)
    assert report.slice_pitch == pytest.approx(5e-5)
    assert report.slice_count == len(report.slice_damage_probability) > 600
    # Every true damage is found where it is, with its depth.
    for want in truth.ranges:
        best = deepest_over(report, want)
        assert abs(best.z_start - want.z_start) <= 2.5e-4
        assert abs(best.z_end - want.z_end) <= 2.5e-4
        assert best.max_depth == pytest.approx(want.max_depth, abs=15e-6 + 0.1 * want.max_depth)
        mid = 0.5 * (best.angle_start + best.angle_end)
        assert abs(math.degrees(mid) - math.degrees(0.5 * (want.angle_start + want.angle_end))
                   ) <= 3.0
        assert best.volume > 0 and best.area > 0
    # The damaged slices are the ones over the damage.
    prob = np.asarray(report.slice_damage_probability)
    z = (np.arange(prob.size) + 0.5) * report.slice_pitch
    inside = np.zeros(prob.size, bool)
    for want in truth.ranges:
        inside |= (z >= want.z_start) & (z <= want.z_end)
    assert np.mean((prob >= 0.5) == inside) > 0.95
    assert tap.text("damage_publisher").count("  #") == len(report.ranges)
    assert echo.returncode == 0, echo.stderr
    markers = json.loads(echo.stdout.split("\n---\n")[0])["markers"]
    outlines = [m for m in markers if m["ns"] == "damage" and m["type"] == 4]  # LINE_STRIP
    labels = [m for m in markers if m["type"] == 9]  # TEXT_VIEW_FACING
    assert len(outlines) == len(labels) == len(report.ranges)
    assert [m for m in markers if m["ns"] == "nominal"][0]["scale"]["x"] == pytest.approx(
        2 * report.part.radius)
    assert all(m["header"]["frame_id"] == "aacmm_base" for m in markers)
    # Each outline lies on the nominal surface (lifted 0.2 mm), closed.
    axis = np.array([report.part.axis_direction.x, report.part.axis_direction.y,
                     report.part.axis_direction.z])
    origin = np.array([report.part.axis_origin.x, report.part.axis_origin.y,
                       report.part.axis_origin.z])
    for m in outlines:
        pts = np.array([[p["x"], p["y"], p["z"]] for p in m["points"]])
        rel = pts - origin
        rho = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
        np.testing.assert_allclose(rho, report.part.radius + 2e-4, atol=1e-6)
        np.testing.assert_allclose(pts[0], pts[-1])
    # The part frame on /tf_static: its origin and +z are the report's axis origin and axis.
    assert tf_echo.returncode == 0, tf_echo.stderr
    (tf,) = json.loads(tf_echo.stdout.split("\n---\n")[0])["transforms"]
    assert (tf["header"]["frame_id"], tf["child_frame_id"]) == ("aacmm_base", "inspected_part")
    t, q = tf["transform"]["translation"], tf["transform"]["rotation"]
    np.testing.assert_allclose([t["x"], t["y"], t["z"]], origin, atol=1e-9)
    from scipy.spatial.transform import Rotation

    z_axis = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(z_axis, axis, atol=1e-6)
    # One closed repair mesh per range, in the part frame, its volume the range's.
    assert mesh_echo.returncode == 0, mesh_echo.stderr
    repairs = json.loads(mesh_echo.stdout.split("\n---\n")[0])
    assert repairs["scan_id"] == "validation_part"
    assert repairs["header"]["frame_id"] == "inspected_part"
    by_id = {r.id: r for r in report.ranges}
    assert sorted(m["range_id"] for m in repairs["meshes"]) == sorted(by_id)
    from damage_inspection.io.repair_mesh import RepairMesh

    for item in repairs["meshes"]:
        mesh = RepairMesh(
            np.array([[p["x"], p["y"], p["z"]] for p in item["mesh"]["vertices"]]),
            np.array([t["vertex_indices"] for t in item["mesh"]["triangles"]]))
        rng = by_id[item["range_id"]]
        assert item["kind"] == rng.kind and mesh.boundary_edges() == 0
        assert item["volume"] == pytest.approx(mesh.volume, rel=1e-9)
        assert mesh.volume == pytest.approx(rng.volume, rel=0.05)
        # Part frame: the mesh lies at the range's z (its bins reach a few slices past the
        # refined boundaries) and around the nominal radius.
        zs = mesh.vertices[:, 2]
        assert rng.z_start - 2.5e-4 <= zs.min() and zs.max() <= rng.z_end + 2.5e-4
        rho = np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1])
        assert abs(np.median(rho) - report.part.radius) < 2 * rng.max_depth
    # Where a second scan would help: what detect asks of the same bag offline.
    assert rescan_echo.returncode == 0, rescan_echo.stderr
    rescans = json.loads(rescan_echo.stdout.split("\n---\n")[0])
    assert rescans["scan_id"] == "validation_part"
    assert rescans["header"]["frame_id"] == "aacmm_base"
    from damage_inspection.cli.detect_file import detect_input

    offline = detect_input(bag).report.extra["rescan_requests"]
    assert [(q["reason"], q["sweep"]) for q in rescans["requests"]] == [
        (q["reason"], q["sweep"]) for q in offline]
    for got, want in zip(rescans["requests"], offline, strict=True):
        assert got["z_start"] * 1e3 == pytest.approx(want["z_start_mm"], abs=0.11)
        assert got["area"] * 1e6 == pytest.approx(want["area_mm2"], rel=0.1)
    # All of them stopped on SIGINT.
    assert all(code is not None for code in codes.values())


def test_two_suites_in_two_namespaces_share_a_domain(child_env, tmp_path: Path) -> None:
    """Two suites (two arms) on one domain, each fed its own bag: each report reaches only the
    subscriber of its own namespace, and nothing is published in the root namespace."""
    import rclpy
    from damage_inspection_msgs.msg import DamageReport
    from rclpy.node import Node

    from damage_inspection.ros.qos import DAMAGE_REPORT

    bags = {"arm1": "undamaged_part", "arm2": "validation_part"}
    suites = [start_suite(child_env, {"scan_replayer": {
        "bag_path": str(BAGS / f"{bag}.mcap"), "rate": 0.0}}, tmp_path, namespace=ns)[0]
        for ns, bag in bags.items()]
    got: dict[str, list[Any]] = {"/arm1": [], "/arm2": [], "/": []}
    rclpy.init()
    node = Node("test_namespace_listener")
    try:
        for where, store in got.items():
            node.create_subscription(DamageReport, where.rstrip("/") + "/inspection/damage_report",
                                     store.append, DAMAGE_REPORT)
        deadline = time.monotonic() + 150
        while not (got["/arm1"] and got["/arm2"]) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        for _ in range(10):
            rclpy.spin_once(node, timeout_sec=0.1)
        nodes = set(node.get_node_names_and_namespaces())
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for launcher in suites:
            launcher.stop()
    logs = "".join(p.read_text() for p in tmp_path.glob("suite_*.log"))
    assert [r.scan_id for r in got["/arm1"]] == ["undamaged_part"], logs
    assert [r.scan_id for r in got["/arm2"]] == ["validation_part"], logs
    assert got["/"] == []
    assert len(got["/arm1"][0].ranges) == 0 and len(got["/arm2"][0].ranges) == 2
    assert {("cleaner", "/arm1"), ("cleaner", "/arm2")} <= nodes


def test_a_point_file_s_passes_are_registered_from_the_point_order_in_the_suite(
    child_env, tmp_path: Path
) -> None:
    """The validation part exported as a point file and converted back: even line stamps,
    no pauses. The slicer tells its passes apart by the point order and the damage reads as
    from the recorded bag."""
    from damage_inspection.io.pointfiles import write_point_file
    from damage_inspection.io.scan_bags import convert_point_file, feed_bag_to_assembler

    scan, _ = feed_bag_to_assembler(BAGS / "validation_part.mcap")
    xyz = tmp_path / "exported.xyz"
    write_point_file(xyz, scan.points, units="mm")
    bag = tmp_path / "exported.mcap"
    convert_point_file(xyz, bag, units="mm")
    truth = read_report_json(BAGS / "validation_part.truth.json")
    launcher, tap = start_suite(
        child_env, {"scan_replayer": {"bag_path": str(bag), "rate": 0.0}}, tmp_path)
    try:
        reports = receive_reports(lambda rs: any(r.scan_id == "exported" for r in rs), 90)
        wait_for(lambda: "passes (from the scan order) registered to the cylinder"
                 in tap.text("slicer_cwt"), 10, "the slicer's registration log")
        restarts = launcher.restarts()
    finally:
        launcher.stop()
    assert restarts == dict.fromkeys(restarts, 0)
    report = next((r for r in reports if r.scan_id == "exported"), None)
    assert report is not None, (tmp_path / "suite.log").read_text()
    for want in truth.ranges:
        best = deepest_over(report, want)
        assert best.max_depth == pytest.approx(want.max_depth, abs=15e-6 + 0.1 * want.max_depth)


def test_killed_cleaner_is_restarted_and_the_report_says_what_was_lost(
    child_env, tmp_path: Path
) -> None:
    bag = BAGS / "validation_part.mcap"
    # Recorded timing at 2x: about 8 s of lines, time to kill the cleaner in the middle.
    launcher, tap = start_suite(
        child_env, {"scan_replayer": {"bag_path": str(bag), "rate": 2.0}}, tmp_path)
    try:
        wait_for(lambda: "started" in tap.text("cleaner") or "scan 'validation_part' started"
                 in tap.text("cleaner"), 60, "the cleaner to see the scan start")
        time.sleep(2.0)
        pid = launcher.pid("cleaner")
        assert pid is not None
        import os

        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: launcher.restarts()["cleaner"] == 1, 20, "the launcher's restart")
        reports = receive_reports(
            lambda rs: any(r.scan_id == "validation_part" for r in rs), 90)
    finally:
        launcher.stop()
    report = next((r for r in reports if r.scan_id == "validation_part"), None)
    assert report is not None, (tmp_path / "suite.log").read_text()
    assert not report.complete
    lost = [w for w in report.warnings if w.startswith("lost ")]
    assert lost, list(report.warnings)
    # "lost N of 1116 lines (...)": some lines, not all, were lost.
    n_lost = int(lost[0].split()[1])
    assert 0 < n_lost < 1116


#: For each stage node: the node upstream of it and what that node logs once it has published
#: its output on the scan (the stage node is frozen until then, then killed: it dies holding
#: the scan, as if killed mid-stage).
MID_STAGE_KILLS = {
    "slicer_cwt": ("cleaner", "scan 'validation_part': "),
    "lstm_classifier": ("slicer_cwt", "scan 'validation_part': "),
    "damage_publisher": ("lstm_classifier", "scan 'validation_part': "),
}


@pytest.mark.parametrize("victim", sorted(MID_STAGE_KILLS))
def test_a_stage_node_killed_mid_stage_is_restarted_and_the_scan_still_gets_its_report(
    child_env, tmp_path: Path, victim: str
) -> None:
    import os

    bag = BAGS / "validation_part.mcap"
    truth = read_report_json(BAGS / "validation_part.truth.json")
    upstream, said = MID_STAGE_KILLS[victim]
    launcher, tap = start_suite(
        child_env, {"scan_replayer": {"bag_path": str(bag), "rate": 4.0}}, tmp_path)
    # One listener from the start to the end (it sees each report once, as it is published);
    # the faults are made from its predicate, between its spins.
    step: dict[str, Any] = {"state": "wait start"}

    def choreography(reports: list[Any]) -> bool:
        now = time.monotonic()
        if step["state"] == "wait start" and "scan 'validation_part' started" in tap.text(
                "cleaner"):
            step["pid"] = launcher.pid(victim)
            os.kill(step["pid"], signal.SIGSTOP)  # it still receives its input, never acts
            step["state"] = "frozen"
        elif step["state"] == "frozen" and said in tap.text(upstream):
            step["state"], step["t"] = "upstream done", now
        elif step["state"] == "upstream done" and now > step["t"] + 0.5:
            os.kill(step["pid"], signal.SIGKILL)  # dies holding the scan
            step["state"] = "killed"
        elif step["state"] == "killed" and any(r.scan_id == "validation_part" for r in reports):
            step["state"], step["t"] = "reported", now
        return step["state"] == "reported" and now > step["t"] + 3.0  # a second would come

    try:
        reports = receive_reports(choreography, 150)
    finally:
        launcher.stop()
    log = (tmp_path / "suite.log").read_text()
    assert step["state"] == "reported", (step, log[-6000:])
    assert launcher.restarts()[victim] == 1
    ours = [r for r in reports if r.scan_id == "validation_part"]
    assert len(ours) == 1, [list(r.warnings) for r in ours]  # exactly one report
    (report,) = ours
    assert f"{victim} restarted while this scan was in flight" in " ".join(report.warnings)
    assert "recovering scan 'validation_part'" in tap.text(victim)
    assert len(report.ranges) == len(truth.ranges)
    for want in truth.ranges:
        assert deepest_over(report, want).max_depth == pytest.approx(want.max_depth, rel=0.1)


def test_malformed_lines_are_counted_and_reported(child_env, tmp_path: Path) -> None:
    """A bad publisher joins the line stream: its messages are skipped, counted, reported."""
    import rclpy
    from damage_inspection_msgs.msg import ScanStatus
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2, PointField

    from damage_inspection.io.pointcloud import xyz_to_cloud
    from damage_inspection.ros.qos import (
        SCAN_LINES,
        SCAN_STATUS,
        TOPIC_SCAN_LINES,
        TOPIC_SCAN_STATUS,
    )
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    scan = simulate_scan(PartSpec(radius=0.008, length=0.02), scan=ScanSpec(target_points=60_000),
                         rng=5)
    lines = [ln for ln in scan.lines if ln.shape[0]]
    launcher, tap = start_suite(child_env, {"cleaner": {"max_line_points": 5000}}, tmp_path)
    rclpy.init()
    node = Node("test_bad_scanner")
    try:
        pub = node.create_publisher(PointCloud2, TOPIC_SCAN_LINES, SCAN_LINES)
        status = node.create_publisher(ScanStatus, TOPIC_SCAN_STATUS, SCAN_STATUS)
        wait_for(lambda: pub.get_subscription_count() > 0, 60, "the cleaner to subscribe")
        time.sleep(0.5)
        status.publish(ScanStatus(scan_id="bad-lines", state=ScanStatus.STARTED))
        time.sleep(0.2)
        no_xyz = xyz_to_cloud(lines[0], "aacmm_base", 0)
        no_xyz.fields = [PointField(name="i", offset=0, datatype=PointField.FLOAT32, count=1)]
        short = xyz_to_cloud(lines[1], "aacmm_base", 0)
        short.data = bytes(short.data)[:-7]
        nan_line = lines[2].copy()
        nan_line[::3] = np.nan
        points = 0
        for i, line in enumerate(lines):
            pub.publish(xyz_to_cloud(nan_line if i == 2 else line, "aacmm_base", 0))
            points += line.shape[0]
        pub.publish(no_xyz)
        pub.publish(short)
        # A line the size of a scan (over max_line_points): refused unread, counted.
        giant = np.tile(lines[3], (6000 // lines[3].shape[0] + 1, 1))[:6000]
        pub.publish(xyz_to_cloud(giant, "aacmm_base", 0))
        time.sleep(0.2)
        status.publish(ScanStatus(scan_id="bad-lines", state=ScanStatus.COMPLETED,
                                  lines_sent=len(lines) + 3,
                                  points_sent=points + lines[0].shape[0] + lines[1].shape[0]
                                  + 6000))
        node.destroy_node()
        rclpy.try_shutdown()
        reports = receive_reports(lambda rs: any(r.scan_id == "bad-lines" for r in rs), 60)
    finally:
        rclpy.try_shutdown()
        launcher.stop()
    report = next((r for r in reports if r.scan_id == "bad-lines"), None)
    assert report is not None, (tmp_path / "suite.log").read_text()
    assert not report.complete
    assert any("3 malformed line messages skipped" in w and "line of more than 5,000 points"
               in w for w in report.warnings), list(report.warnings)
    assert report.part.radius == pytest.approx(0.008, abs=3e-5)  # the good lines still count
    assert tap.text("cleaner").count("malformed PointCloud2 skipped") == 3  # once per kind


def test_a_converted_point_file_without_a_cylinder_gives_a_report_saying_so(
    child_env, tmp_path: Path
) -> None:
    """A bag with no ScanStatus markers (a converted point file) of a flat plate.

    The plate is written 1000x too large (metres taken for millimetres, a common export
    mistake): 40 m across. Whatever the stages make of it, the suite must report on it.
    """
    from damage_inspection.io.pointfiles import write_point_file
    from damage_inspection.io.scan_bags import convert_point_file

    rng = np.random.default_rng(8)
    x, y = np.meshgrid(np.linspace(0, 40, 300), np.linspace(0, 30, 200))
    plate = np.column_stack([x.ravel(), y.ravel(), rng.normal(0, 0.01, x.size)])
    xyz = tmp_path / "plate.xyz"
    write_point_file(xyz, plate, units="mm")  # plate is in mm, written as if metres
    bag = tmp_path / "plate.mcap"
    convert_point_file(xyz, bag, units="mm")
    from damage_inspection.io.bagio import read_bag

    # convert writes markers; strip them to test the replayer's synthesis.
    assert any(t == "/aacmm/scan_status" for t, _, _ in read_bag(bag))
    stripped = tmp_path / "plate_nomarkers.mcap"
    from damage_inspection.io.bagio import BagWriter

    with BagWriter(stripped) as writer:
        for topic, msg, stamp in read_bag(bag):
            if topic == "/aacmm/scan_lines":
                writer.write(topic, msg, stamp)
    launcher, _tap = start_suite(
        child_env, {"scan_replayer": {"bag_path": str(stripped), "rate": 0.0}}, tmp_path)
    try:
        reports = receive_reports(
            lambda rs: any(r.scan_id == "plate_nomarkers" for r in rs), 60)
        restarts = launcher.restarts()
    finally:
        launcher.stop()
    assert restarts == dict.fromkeys(restarts, 0), "a node died on the plate"
    report = next((r for r in reports if r.scan_id == "plate_nomarkers"), None)
    assert report is not None, (tmp_path / "suite.log").read_text()
    assert report.complete  # the synthesised COMPLETED announced exactly what was sent
    assert report.slice_count == 0 and list(report.ranges) == []
    assert any(w.startswith("no cylinder found") for w in report.warnings), \
        list(report.warnings)


def test_run_reports_on_the_callers_domain_to_an_independent_subscriber(
        start_process, ros_domain, tmp_path: Path) -> None:
    """``damage-inspect run`` uses the caller's DDS settings: a subscriber of the caller's
    domain (this test's, given to it as ROS_DOMAIN_ID) receives its report."""
    proc = start_process([sys.executable, "-m", "damage_inspection.cli.main", "run",
                          str(BAGS / "validation_part.mcap"), "--rate", "0",
                          "--out", str(tmp_path / "out"), "--quiet"], "run")
    reports = receive_reports(lambda rs: any(r.scan_id == "validation_part" for r in rs), 150.0)
    assert [r for r in reports if r.scan_id == "validation_part"], "no report on this domain"
    assert proc.wait(timeout=60) == 0
    log = (tmp_path / "run.log").read_text()
    assert f"ROS_DOMAIN_ID={ros_domain} (the caller's DDS settings)" in log
    # Its own phases: the replay's markers and the report, seen by run's node.
    timing = next(line for line in log.splitlines() if line.startswith("timing: nodes up"))
    assert "replay begun" in timing and "after it ended" in timing, timing


def test_run_with_sim_time_stamps_the_report_in_the_bags_time(start_process,
                                                               tmp_path: Path) -> None:
    """``run --sim-time``: the replayer publishes the bag's /clock and the nodes use it, so the
    report is stamped inside the bag's recorded time span, not at the wall-clock time."""
    from damage_inspection.io.bagio import bag_summary

    bag = BAGS / "undamaged_part.mcap"
    summary = bag_summary(bag)
    proc = start_process([sys.executable, "-m", "damage_inspection.cli.main", "run", str(bag),
                          "--rate", "0", "--sim-time", "--out", str(tmp_path / "out"),
                          "--quiet"], "run")
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    rclpy.init()
    listener = Node("test_clock_listener")  # an independent subscriber sees the bag's /clock
    clock: list[int] = []
    try:
        listener.create_subscription(
            Clock, "/clock", lambda m: clock.append(m.clock.sec * 1_000_000_000
                                                    + m.clock.nanosec),
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        deadline = time.monotonic() + 120
        while not clock and time.monotonic() < deadline:
            rclpy.spin_once(listener, timeout_sec=0.1)
    finally:
        listener.destroy_node()
        rclpy.try_shutdown()
    assert clock and summary.start_ns <= clock[0] <= summary.end_ns
    reports = receive_reports(lambda rs: any(r.scan_id == "undamaged_part" for r in rs), 150.0)
    mine = [r for r in reports if r.scan_id == "undamaged_part"]
    assert mine, (tmp_path / "run.log").read_text()
    stamp_ns = mine[0].header.stamp.sec * 1_000_000_000 + mine[0].header.stamp.nanosec
    assert summary.start_ns <= stamp_ns <= summary.end_ns + 1_000_000_000, (
        stamp_ns, summary.start_ns, summary.end_ns)
    assert time.time_ns() - stamp_ns > 86_400 * 1_000_000_000  # the bag is older than a day
    assert proc.wait(timeout=60) == 0


def test_ctrl_c_on_run_ends_it_cleanly(start_process, tmp_path: Path) -> None:
    """SIGINT mid-replay: exit status 130, no traceback from any node, no node left running."""
    import os

    proc = start_process([sys.executable, "-m", "damage_inspection.cli.main", "run",
                          str(BAGS / "validation_part.mcap"), "--isolated",
                          "--out", str(tmp_path / "out")], "run")
    log = tmp_path / "run.log"
    wait_for(lambda: "scan 'validation_part' started" in log.read_text(), 120,
             "the replay to start")
    children = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", log.read_text())]
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]
    for pid in children:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
