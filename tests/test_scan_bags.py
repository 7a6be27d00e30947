"""Tests of damage_inspection.io.scan_bags: scan bags written, read back two ways, cut, bundled."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages

from damage_inspection.clean.scan_assembly import ScanAssembler
from damage_inspection.core import report
from damage_inspection.io.bagio import BagError, BagWriter, bag_summary
from damage_inspection.io.pointcloud import xyz_to_cloud
from damage_inspection.io.scan_bags import (
    DEFAULT_START_NS,
    KINDS,
    TOPIC_SCAN_LINES,
    TOPIC_SCAN_STATUS,
    TOPIC_TRUTH,
    convert_point_file,
    damage_to_json,
    feed_bag_to_assembler,
    random_damages,
    read_scan_lines,
    simulation_record,
    truth_json_path,
    write_scan_bag,
)
from damage_inspection.sim import damage_shapes as ds
from damage_inspection.sim import simulator as sim

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / "bags"
BUNDLED = ("validation_part", "undamaged_part", "several_damages", "thesis_ordered_grid")
_MM = 1e-3


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[sim.SimulatedScan, Path]:
    part = sim.PartSpec(10e-3, 20e-3, [
        ds.Dent(12e-3, 1.5, width=3e-3, height=3e-3, depth=4e-4),
        ds.Gouge(5e-3, 0.0, length=6e-3, width=1e-3, depth=2e-4),  # wraps through angle 0
    ])
    spec = sim.ScanSpec(passes=2, target_points=6_000)
    scan = sim.simulate_scan(part, sim.ScannerSpec(), spec, rng=4)
    rec = simulation_record("laser", part, sim.ScannerSpec(), spec, 4, scan.info)
    path = write_scan_bag(scan, tmp_path_factory.mktemp("sim") / "demo.mcap", simulation=rec)
    return scan, path


def _nonempty(scan: sim.SimulatedScan) -> tuple[list[np.ndarray], np.ndarray]:
    keep = [i for i, line in enumerate(scan.lines) if len(line)]
    return [scan.lines[i] for i in keep], scan.line_stamps_ns[keep]


def test_truth_json_path() -> None:
    assert truth_json_path("a/demo.mcap") == Path("a/demo.truth.json")
    assert truth_json_path("a/folder_bag") == Path("a/folder_bag.truth.json")


def test_read_back_with_our_reader(simulated: tuple[sim.SimulatedScan, Path]) -> None:
    scan, path = simulated
    lines, stamps = _nonempty(scan)
    got = read_scan_lines(path)
    assert not got.truncated and got.error is None and not got.malformed
    assert len(got.lines) == len(lines) > 20
    for a, b in zip(lines, got.lines, strict=True):
        np.testing.assert_array_equal(a, b)
        assert b.dtype == np.float32
    np.testing.assert_array_equal(got.line_stamps_ns, DEFAULT_START_NS + 10_000_000 + stamps)
    assert [(m.state, m.scan_id, m.lines_sent, m.points_sent, m.synthesised)
            for m in got.markers] == [
        ("STARTED", "demo", 0, 0, False),
        ("COMPLETED", "demo", len(lines), scan.n_points, False)]
    assert got.complete and got.scan_id == "demo" and got.n_points == scan.n_points
    assert got.truth is not None and got.truth.detector == "ground_truth"
    assert got.truth.scan_id == "demo"
    assert len(got.truth.ranges) == 2
    for r, t in zip(got.truth.ranges, scan.truth.ranges, strict=True):
        for name in ("kind", "z_start", "z_end", "angle_start", "angle_end", "max_depth",
                     "slice_start", "slice_end"):
            assert getattr(r, name) == getattr(t, name), name
    assert got.truth.ranges[1].angle_end < got.truth.ranges[1].angle_start  # wraps


def test_read_back_with_independent_mcap_ros2_decoder(
    simulated: tuple[sim.SimulatedScan, Path],
) -> None:
    scan, path = simulated
    lines, stamps = _nonempty(scan)
    msgs = list(read_ros2_messages(str(path)))
    topics = [m.channel.topic for m in msgs]
    assert topics == ([TOPIC_SCAN_STATUS] + [TOPIC_SCAN_LINES] * len(lines)
                      + [TOPIC_SCAN_STATUS, TOPIC_TRUTH])
    start, end, truth = msgs[0].ros_msg, msgs[-2].ros_msg, msgs[-1].ros_msg
    assert (start.scan_id, start.state, start.lines_sent, start.points_sent) == ("demo", 0, 0, 0)
    assert (end.scan_id, end.state, end.lines_sent, end.points_sent) == (
        "demo", 1, len(lines), scan.n_points)
    assert msgs[-2].log_time_ns == DEFAULT_START_NS + 10_000_000 + stamps[-1] + 10_000_000
    for dec, pts, t in zip(msgs[1:-2], lines, stamps, strict=True):
        cloud = dec.ros_msg
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
        assert cloud.header.frame_id == "aacmm_base" and cloud.height == 1
        stamp = cloud.header.stamp.sec * 1_000_000_000 + cloud.header.stamp.nanosec
        assert stamp == dec.log_time_ns == DEFAULT_START_NS + 10_000_000 + t
        np.testing.assert_array_equal(
            np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(-1, 3), pts)
    # The ground-truth message agrees with SCAN.truth.json (mm, degrees, rounded there).
    doc = json.loads(truth_json_path(path).read_text())
    assert truth.detector == doc["detector"] == "ground_truth"
    assert truth.scan_id == doc["scan_id"] == "demo"
    assert math.isclose(truth.part.radius, doc["part"]["radius_mm"] * _MM)
    assert len(truth.ranges) == len(doc["ranges"]) == 2
    for r, j in zip(truth.ranges, doc["ranges"], strict=True):
        assert r.kind == report.KIND_CODES[j["kind"]]
        assert abs(r.z_start / _MM - j["z_start_mm"]) < 1e-4
        assert abs(r.z_end / _MM - j["z_end_mm"]) < 1e-4
        assert abs(math.degrees(r.angle_start) - j["angle_start_deg"]) < 1e-3
        assert abs(math.degrees(r.angle_end) - j["angle_end_deg"]) < 1e-3
        assert abs(r.max_depth / _MM - j["max_depth_mm"]) < 1e-5
        assert (r.slice_start, r.slice_end) == (j["slice_start"], j["slice_end"])


def test_truth_json_records_the_simulation(simulated: tuple[sim.SimulatedScan, Path]) -> None:
    scan, path = simulated
    doc = json.loads(truth_json_path(path).read_text())
    simrec = doc["simulation"]
    assert simrec["mode"] == "laser" and simrec["seed"] == 4
    assert simrec["part"] == {"radius_mm": 10.0, "length_mm": 20.0, "top_cap": True}
    assert simrec["damages"][0] == {"kind": "dent", "z_center_mm": 12.0,
                                    "angle_center_deg": pytest.approx(math.degrees(1.5)),
                                    "width_mm": 3.0, "height_mm": 3.0, "depth_mm": 0.4}
    assert simrec["scan"]["passes"] == 2 and simrec["scan"]["target_points"] == 6000
    assert simrec["scanner"]["accuracy_2sigma_um"] == 28.0
    assert simrec["chosen"]["noise_sigma_um"] == 14.0
    assert doc["points_sent"] == scan.n_points and doc["source"].endswith("demo.mcap")
    assert report.read_report_json(truth_json_path(path)).ranges[0].shape == "dent"


def test_damage_to_json_units() -> None:
    pits = ds.PitCluster(5e-3, math.pi, width=2e-3, height=3e-3, count=4,
                         pit_diameter=(2e-4, 4e-4), seed=9)
    j = damage_to_json(pits)
    assert j["kind"] == "pit_cluster" and j["angle_center_deg"] == 180.0
    assert j["pit_diameter_mm"] == [0.2, 0.4] and j["count"] == 4 and j["seed"] == 9
    g = damage_to_json(ds.Scratch(1e-3, 0.0, direction=math.pi / 2))
    assert g["direction_deg"] == 90.0 and g["profile"] == "V" and g["depth_mm"] == 0.02


@pytest.mark.parametrize("clean", [False, True])
def test_feed_bag_to_assembler_counts_like_the_node(
    simulated: tuple[sim.SimulatedScan, Path], clean: bool,
) -> None:
    scan, path = simulated
    lines, _ = _nonempty(scan)
    assembled, info = feed_bag_to_assembler(path, ScanAssembler(clean_lines=clean))
    assert assembled.scan_id == "demo" and assembled.complete
    assert assembled.lines_expected == assembled.lines_received == len(lines)
    assert assembled.points_expected == assembled.points_received == scan.n_points
    assert assembled.malformed_lines == 0 and assembled.warnings == []
    if clean:
        assert 0.9 * scan.n_points < assembled.points.shape[0] <= scan.n_points
    else:
        np.testing.assert_array_equal(assembled.points, scan.points())
    assert info.scans == [("demo", len(lines), True)] and not info.synthesised_markers
    assert info.truth is not None and len(info.truth.ranges) == 2
    assert not info.truncated


def _bare_bag(path: Path, n_lines: int, malformed_at: int | None = None) -> list[np.ndarray]:
    """Lines only, no ScanStatus (a bare scanner recording); one malformed if asked."""
    rng = np.random.default_rng(1)
    lines = [rng.normal(size=(50, 3)).astype(np.float32) for _ in range(n_lines)]
    with BagWriter(path) as w:
        for i, pts in enumerate(lines):
            cloud = xyz_to_cloud(pts, "aacmm_base", 1000 + i)
            if i == malformed_at:
                cloud.row_step = 12 * 60  # claims more bytes than it carries
            w.write(TOPIC_SCAN_LINES, cloud, 1000 + i)
    return lines


def test_markers_synthesised_for_a_bare_bag(tmp_path: Path) -> None:
    path = tmp_path / "bare_scan.mcap"
    lines = _bare_bag(path, 7)
    got = read_scan_lines(path)
    assert [(m.state, m.scan_id, m.lines_sent, m.points_sent, m.synthesised)
            for m in got.markers] == [("STARTED", "bare_scan", 0, 0, True),
                                      ("COMPLETED", "bare_scan", 7, 350, True)]
    assert got.complete and got.truth is None
    assembled, info = feed_bag_to_assembler(path, ScanAssembler(clean_lines=False),
                                            scan_id="given")
    assert info.synthesised_markers and assembled.scan_id == "given" and assembled.complete
    np.testing.assert_array_equal(assembled.points, np.concatenate(lines))


def test_malformed_line_is_counted_not_fatal(tmp_path: Path) -> None:
    path = tmp_path / "bad_line.mcap"
    _bare_bag(path, 5, malformed_at=2)
    got = read_scan_lines(path)
    assert len(got.lines) == 4 and len(got.malformed) == 1
    index, reason = got.malformed[0]
    assert index == 2 and "needs 720" in reason
    assert not got.complete
    assembled, _ = feed_bag_to_assembler(path, ScanAssembler(clean_lines=False))
    assert assembled.malformed_lines == 1 and assembled.lines_received == 5
    assert assembled.points_received == 250 and assembled.points.shape == (200, 3)
    assert not assembled.complete
    assert any("malformed" in w for w in assembled.warnings)


def test_a_line_the_size_of_a_scan_is_refused_unread_and_counted(tmp_path: Path) -> None:
    from damage_inspection.clean.scan_assembly import MAX_LINE_POINTS, oversized_line

    assert oversized_line(MAX_LINE_POINTS) is None and oversized_line(MAX_LINE_POINTS + 1)
    path = tmp_path / "giant_line.mcap"
    rng = np.random.default_rng(2)
    with BagWriter(path) as w:
        for i, n in enumerate((50, MAX_LINE_POINTS + 1, 50)):
            w.write(TOPIC_SCAN_LINES, xyz_to_cloud(rng.normal(size=(n, 3)).astype(np.float32),
                                                   "aacmm_base", 1000 + i), 1000 + i)
    got = read_scan_lines(path)
    assert len(got.lines) == 2 and [i for i, _ in got.malformed] == [1]
    assert "line of more than 1,000,000 points" in got.malformed[0][1]
    assembled, _ = feed_bag_to_assembler(path, ScanAssembler(clean_lines=False))
    assert assembled.malformed_lines == 1 and assembled.points.shape == (100, 3)
    assert any("line of more than 1,000,000 points" in w for w in assembled.warnings)


def test_converted_point_file_has_markers_and_line_timing(tmp_path: Path) -> None:
    # Two "laser lines" of 40 points each in file order, with a jump between them, in mm.
    t = np.linspace(0, 10, 40)
    pts = np.concatenate([np.column_stack([t, np.zeros(40), np.zeros(40)]),
                          np.column_stack([t, np.full(40, 50.0), np.zeros(40)])])
    src = tmp_path / "two_lines.xyz"
    body = "\n".join(f"{x:.4f} {y:.4f} {z:.4f}" for x, y, z in pts)
    src.write_text("# exported by a scanner\nX Y Z\n" + body + "\nend of data\n")
    summary = convert_point_file(src, tmp_path / "conv.mcap", units="mm")
    assert (summary.points, summary.lines, summary.skipped_lines) == (80, 2, 3)
    got = read_scan_lines(tmp_path / "conv.mcap")
    assert [(m.state, m.lines_sent, m.points_sent, m.synthesised) for m in got.markers] == [
        ("STARTED", 0, 0, False), ("COMPLETED", 2, 80, False)]
    assert got.scan_id == "conv" and got.truth is None and got.complete
    assert np.diff(got.line_stamps_ns).tolist() == [10_000_000]  # 100 lines/s
    np.testing.assert_allclose(got.points(), pts * 1e-3, atol=1e-7)


def test_truncated_bag_is_accounted_and_aborted(
    simulated: tuple[sim.SimulatedScan, Path], tmp_path: Path,
) -> None:
    scan, path = simulated
    lines, _ = _nonempty(scan)
    # Small chunks, as a long recording has many: the cut leaves whole chunks before it.
    data = write_scan_bag(scan, tmp_path / "demo.mcap", chunk_size=16_384).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    got = read_scan_lines(cut)
    assert got.truncated and "truncated" in got.error and str(cut) in got.error
    assert 0 < len(got.lines) < len(lines)
    for a, b in zip(lines, got.lines, strict=False):
        np.testing.assert_array_equal(a, b)
    assert got.markers[-1].state == "ABORTED" and got.markers[-1].synthesised
    assert got.markers[-1].lines_sent == len(got.lines)
    assert not got.complete and got.truth is None
    assembled, info = feed_bag_to_assembler(cut)
    assert assembled.scan_id == "demo" and not assembled.complete and info.truncated
    assert assembled.lines_received == len(got.lines)
    assert any("aborted" in w for w in assembled.warnings)
    # detect's report says why the scan is short: the bag's cut, not only "aborted".
    from damage_inspection.cli.detect_file import detect_input
    from damage_inspection.pipeline import DetectParams

    report = detect_input(cut, DetectParams(detector="threshold")).report
    assert not report.complete
    assert any("truncated" in w and str(cut) in w for w in report.warnings), report.warnings


@pytest.mark.parametrize(("content", "problem"), [
    (b"", "empty file"), (b"this is not a bag at all\n" * 20, "not an MCAP file")])
def test_empty_or_garbage_file_is_one_line_error(tmp_path: Path, content: bytes,
                                                 problem: str) -> None:
    path = tmp_path / "scan.mcap"
    path.write_bytes(content)
    for reader in (read_scan_lines, feed_bag_to_assembler):
        with pytest.raises(BagError) as err:
            reader(path)
        assert str(path) in str(err.value) and problem in str(err.value)
        assert "\n" not in str(err.value)


def test_bag_without_a_scan_is_an_error(tmp_path: Path) -> None:
    from std_msgs.msg import String

    path = tmp_path / "other.mcap"
    with BagWriter(path) as w:
        w.write("/chatter", String(data="hi"), 5)
    assert read_scan_lines(path).lines == []
    with pytest.raises(BagError, match="no scan in the bag"):
        feed_bag_to_assembler(path)


def test_write_scan_bag_validates(simulated: tuple[sim.SimulatedScan, Path],
                                  tmp_path: Path) -> None:
    scan, _ = simulated
    with pytest.raises(ValueError, match="start_ns"):
        write_scan_bag(scan, tmp_path / "x.mcap", start_ns=-1)


@pytest.mark.parametrize(("n", "radius", "length"), [(0, 5e-3, 10e-3), (6, 12.5e-3, 35e-3),
                                                     (13, 2e-3, 3e-3), (7, 40e-3, 200e-3)])
def test_random_damages_fit_and_cycle_kinds(n: int, radius: float, length: float) -> None:
    shapes = random_damages(n, radius, length, rng=3)
    assert len(shapes) == n
    names = [s.name for s in shapes]
    canonical = {"dent": "dent", "gouge": "gouge", "flat": "flat", "scratch": "scratch",
                 "pits": "pit_cluster", "bump": "bump"}
    if n >= 6:
        assert set(names[:6]) == {canonical[k] for k in KINDS}
    for s in shapes:
        s.validate(radius, length)  # raises if it does not fit
        z0, z1, _, _ = s.support(radius)
        assert 0.0 <= z0 < z1 <= length + 1e-12
        assert 0 < s.max_depth(radius) <= 0.2 * radius + 1e-12
    assert [damage_to_json(s) for s in shapes] == [damage_to_json(s) for s in
                                                   random_damages(n, radius, length, rng=3)]


def test_random_damages_validate() -> None:
    with pytest.raises(ValueError, match="n must be >= 0"):
        random_damages(-1, 5e-3, 10e-3)
    with pytest.raises(ValueError, match="kinds"):
        random_damages(1, 5e-3, 10e-3, kinds=("crack",))


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_bags_are_small_and_agree_with_their_truth(name: str) -> None:
    path = BAGS / f"{name}.mcap"
    assert path.stat().st_size < 3.2e6
    summary = bag_summary(path)
    assert not summary.truncated
    assert summary.topics[TOPIC_SCAN_STATUS].count == 2
    assert summary.topics[TOPIC_TRUTH].count == 1
    doc = json.loads(truth_json_path(path).read_text())
    assert summary.topics[TOPIC_SCAN_LINES].count == doc["lines_sent"]
    assert 150_000 <= doc["points_sent"] <= 250_000
    msg = next(m.ros_msg for m in read_ros2_messages(str(path), topics=[TOPIC_TRUTH]))
    assert msg.scan_id == doc["scan_id"] == name and msg.detector == "ground_truth"
    assert math.isclose(msg.part.radius / _MM, doc["part"]["radius_mm"], abs_tol=1e-5)
    assert len(msg.ranges) == len(doc["ranges"]) == len(doc["simulation"]["damages"])
    for r, j in zip(msg.ranges, doc["ranges"], strict=True):
        assert abs(r.z_start / _MM - j["z_start_mm"]) < 1e-4
        assert abs(r.z_end / _MM - j["z_end_mm"]) < 1e-4
        assert abs(math.degrees(r.angle_start) - j["angle_start_deg"]) < 1e-3
        assert abs(math.degrees(r.angle_end) - j["angle_end_deg"]) < 1e-3
        assert abs(r.max_depth / _MM - j["max_depth_mm"]) < 1e-5
    end = [m.ros_msg for m in read_ros2_messages(str(path), topics=[TOPIC_SCAN_STATUS])][-1]
    assert (end.state, end.lines_sent, end.points_sent) == (
        1, doc["lines_sent"], doc["points_sent"])


def test_bundled_bags_hold_what_the_readme_says() -> None:
    docs = {n: json.loads((BAGS / f"{n}.truth.json").read_text()) for n in BUNDLED}
    v = docs["validation_part"]
    assert v["part"]["radius_mm"] == 12.51 and v["part"]["length_mm"] == 35.0
    (a, b) = v["ranges"]
    assert (a["z_start_mm"], a["z_end_mm"], a["max_depth_mm"]) == (18.55, 20.95, 0.8)
    assert 80 < a["angle_start_deg"] < 90 < a["angle_end_deg"] < 100
    assert abs((a["angle_end_deg"] - a["angle_start_deg"]) * math.pi / 180 * 12.51 - 4.05) < 1e-3
    assert (b["z_start_mm"], b["z_end_mm"], b["max_depth_mm"]) == (1.8, 4.7, 0.5)
    assert b["angle_start_deg"] < 250 < b["angle_end_deg"]
    assert docs["undamaged_part"]["ranges"] == []
    assert docs["undamaged_part"]["part"]["radius_mm"] != 12.51
    several = docs["several_damages"]["ranges"]
    assert sorted(r["shape"] for r in several) == sorted(
        ["dent", "gouge", "flat", "scratch", "pit_cluster", "bump"])
    assert any(r["angle_end_deg"] < r["angle_start_deg"] for r in several)  # wraps through 0
    assert {r["kind"] for r in several} == {"dent", "bump"}
    grid = docs["thesis_ordered_grid"]
    assert (grid["part"]["radius_mm"], grid["part"]["length_mm"]) == (5.0, 10.0)
    assert [(r["z_start_mm"], r["z_end_mm"]) for r in grid["ranges"]] == [(4.6, 5.6),
                                                                          (9.0, 9.78)]
    assert [round(5.0 - r["max_depth_mm"], 6) for r in grid["ranges"]] == [3.4, 4.8]


def _marked_bag(path: Path, scans: list[tuple[str, int, int]]) -> None:
    """Scans as (scan_id, lines written, lines announced by COMPLETED), 20 points a line."""
    from damage_inspection.io.scan_bags.writing import status_msg as _status_msg

    rng = np.random.default_rng(0)
    t = 1000
    with BagWriter(path) as w:
        for scan_id, written, announced in scans:
            w.write(TOPIC_SCAN_STATUS, _status_msg("aacmm_base", t, scan_id, 0, 0, 0), t)
            for _ in range(written):
                t += 1
                w.write(TOPIC_SCAN_LINES,
                        xyz_to_cloud(rng.normal(size=(20, 3)), "aacmm_base", t), t)
            t += 1
            w.write(TOPIC_SCAN_STATUS,
                    _status_msg("aacmm_base", t, scan_id, 1, announced, 20 * announced), t)


def test_several_scans_in_one_bag(tmp_path: Path) -> None:
    path = tmp_path / "two.mcap"
    _marked_bag(path, [("a", 3, 3), ("b", 5, 5)])
    first, info = feed_bag_to_assembler(path, ScanAssembler(clean_lines=False))
    assert first.scan_id == "a" and first.points.shape == (60, 3) and first.complete
    assert info.scans == [("a", 3, True), ("b", 5, True)] and info.chosen == 0
    assert any("2 scans" in w for w in info.warnings)
    second, info = feed_bag_to_assembler(path, ScanAssembler(clean_lines=False), scan_id="b")
    assert second.scan_id == "b" and second.lines_received == 5 and info.chosen == 1


def test_lines_lost_before_completed_are_reported(tmp_path: Path) -> None:
    path = tmp_path / "lossy.mcap"
    _marked_bag(path, [("a", 8, 10)])
    scan, _ = feed_bag_to_assembler(path, ScanAssembler(clean_lines=False))
    assert not scan.complete and scan.lines_expected == 10 and scan.lines_received == 8
    assert any("lost 2 of 10 lines" in w for w in scan.warnings)
    assert not read_scan_lines(path).complete


@pytest.mark.parametrize("batch", [None, 150])
def test_feed_bag_cleans_lines_in_batches_as_one_by_one(
    simulated: tuple[sim.SimulatedScan, Path], tmp_path: Path, batch: int | None,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The bag's lines go through ScanAssembler.add_lines in batches (150 points: most lines
    # alone, some too long for the batch); the result is add_line's on each line in turn.
    from damage_inspection.io.scan_bags import reading

    if batch is not None:
        monkeypatch.setattr(reading, "LINE_BATCH_POINTS", batch)
    _, path = simulated
    bad = tmp_path / "bad_line.mcap"
    _bare_bag(bad, 5, malformed_at=2)
    for bag in (path, bad):
        got, _ = feed_bag_to_assembler(bag, ScanAssembler())
        ref = ScanAssembler()
        ref.start(got.scan_id)
        back = read_scan_lines(bag)
        for i, pts in enumerate(back.lines):
            if bag == bad and i == 2:
                ref.add_malformed(back.malformed[0][1], 50)
            ref.add_line(pts, len(pts))
        ref.end(got.scan_id, "COMPLETED", got.lines_expected, got.points_expected)
        want = ref.finish()
        np.testing.assert_array_equal(got.points, want.points)
        assert got.removed_counts() == want.removed_counts()
        assert (got.lines_received, got.points_received, got.malformed_lines, got.complete) \
            == (want.lines_received, want.points_received, want.malformed_lines, want.complete)
    assert want.malformed_lines == 1 and want.lines_received == 5


def test_point_cloud_cdr_reader_matches_rclpy() -> None:
    # Lines are read from their CDR directly; every attribute is rclpy's, and anything
    # unexpected is left to rclpy (None).
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2, PointField

    from damage_inspection.io.scan_bags.reading import cloud_from_cdr as _cloud_from_cdr

    rng = np.random.default_rng(3)
    plain = xyz_to_cloud(rng.normal(size=(7, 3)).astype(np.float32), "aacmm_base", 12345)
    extra = xyz_to_cloud(rng.normal(size=(5, 3)).astype(np.float32), "frame_é", 7,
                         {"intensity": rng.random(5).astype(np.float32)})
    odd = PointCloud2(height=2, width=3, is_bigendian=True, point_step=25, row_step=80,
                      is_dense=True, data=bytes(range(160)), fields=[
                          PointField(name=n, offset=o, datatype=8, count=1)
                          for n, o in (("x", 0), ("y", 8), ("zz", 16))])
    empty = PointCloud2()
    for msg in (plain, extra, odd, empty):
        data = serialize_message(msg)
        ref, got = deserialize_message(data, PointCloud2), _cloud_from_cdr(data)
        assert got is not None
        assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) == (
            ref.header.stamp.sec, ref.header.stamp.nanosec, ref.header.frame_id)
        assert [(f.name, f.offset, f.datatype, f.count) for f in got.fields] == [
            (f.name, f.offset, f.datatype, f.count) for f in ref.fields]
        assert (got.height, got.width, got.is_bigendian, got.point_step, got.row_step,
                got.is_dense) == (ref.height, ref.width, ref.is_bigendian, ref.point_step,
                                  ref.row_step, ref.is_dense)
        assert bytes(got.data) == bytes(ref.data)
    data = bytearray(serialize_message(plain))
    assert _cloud_from_cdr(bytes(data[:-3])) is None  # cut short
    data[-1] = 7  # is_dense neither 0 nor 1
    assert _cloud_from_cdr(bytes(data)) is None
    assert _cloud_from_cdr(b"\x00\x00" + bytes(data[2:])) is None  # big-endian CDR
