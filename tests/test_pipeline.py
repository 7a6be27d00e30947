"""The chained pipeline and the detect command: results, degenerate scans, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.geometry.registration import UNTOLD_PASSES
from damage_inspection.io.pointfiles import write_point_file
from damage_inspection.pipeline import DetectParams, detect_points
from damage_inspection.sim.damage_shapes import make_damage
from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan


@pytest.fixture(scope="module")
def dented_scan():
    part = PartSpec(radius=0.01, length=0.03, damages=[
        make_damage("dent", z_center=0.015, angle_center=1.0, width=3e-3, height=3e-3,
                    depth=5e-4)])
    return simulate_scan(part, scan=ScanSpec(target_points=300_000), rng=11)


def test_detect_points_finds_the_dent_where_it_is(dented_scan) -> None:
    result = detect_points(dented_scan.points(), DetectParams(detector="threshold"),
                           scan_id="dent")
    report = result.report
    truth = dented_scan.truth.ranges[0]
    assert report.part.radius == pytest.approx(0.01, abs=2e-5)
    assert report.slice_count == len(report.slice_damage_probability)
    hits = [r for r in report.ranges if r.z_start <= truth.z_end and truth.z_start <= r.z_end]
    assert len(hits) >= 1
    best = max(hits, key=lambda r: r.max_depth)
    assert best.kind == truth.kind
    assert abs(best.z_start - truth.z_start) < 3e-4 and abs(best.z_end - truth.z_end) < 3e-4
    assert best.max_depth == pytest.approx(truth.max_depth, abs=15e-6 + 0.1 * truth.max_depth)
    assert set(report.timing_s) >= {"clean", "fit", "slice", "classify", "ranges", "total"}


def test_a_scan_without_a_cylinder_gives_a_report_that_says_so() -> None:
    rng = np.random.default_rng(2)
    plane = np.column_stack([rng.uniform(0, 0.05, 20000), rng.uniform(0, 0.05, 20000),
                             rng.normal(0, 1e-5, 20000)])
    report = detect_points(plane, DetectParams(detector="threshold"), scan_id="plane").report
    assert report.ranges == [] and report.slice_count == 0
    assert any(w.startswith("no cylinder found") for w in report.warnings), report.warnings


def test_an_empty_scan_gives_a_report_that_says_so() -> None:
    report = detect_points(np.empty((0, 3)), DetectParams(detector="threshold")).report
    assert report.slice_count == 0
    assert any("no cylinder found" in w for w in report.warnings)


@pytest.mark.parametrize(
    ("change", "message"),
    [({"slice_pitch": 0.0}, "slice_pitch"), ({"angle_bins": 10}, "angle_bins"),
     ({"detector": "svm"}, "detector"), ({"probability_threshold": 1.0},
                                         "probability_threshold")],
)
def test_impossible_parameters_are_refused_by_name(change, message) -> None:
    with pytest.raises(ValueError, match=message):
        DetectParams(**change).validate()


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", *args],
                          capture_output=True, text=True, timeout=300)


def test_a_point_file_in_scan_order_has_its_passes_registered(dented_scan, tmp_path) -> None:
    from damage_inspection.cli.detect_file import detect_input

    points = dented_scan.points()
    path = tmp_path / "export.xyz"
    write_point_file(path, points, units="mm")
    result = detect_input(path, DetectParams(detector="threshold"))
    registration = result.slices.registration
    # No stamps: the four passes are told apart by where the points turn to another side.
    assert registration.passes_from == "scan order"
    assert registration.registered >= 4 and result.slices.dmap.passes_registered
    # Shuffled, the file says nothing about its passes: the map is left unregistered.
    shuffled = tmp_path / "shuffled.xyz"
    write_point_file(shuffled, points[np.random.default_rng(0).permutation(len(points))],
                     units="mm")
    result = detect_input(shuffled, DetectParams(detector="threshold"))
    assert result.slices.registration.registered == 0
    assert not result.slices.dmap.passes_registered
    assert UNTOLD_PASSES in result.report.warnings
    assert result.report.ranges, "the dent was not found"


def test_a_bag_converted_from_a_point_file_has_its_passes_registered(dented_scan,
                                                                     tmp_path) -> None:
    from damage_inspection.cli.detect_file import detect_input
    from damage_inspection.io.scan_bags import convert_point_file

    path = tmp_path / "export.xyz"
    write_point_file(path, dented_scan.points(), units="mm")
    bag = tmp_path / "export.mcap"
    convert_point_file(path, bag, units="mm")
    # The converted lines come at an even 100 lines/s: their stamps have no pauses, one pass.
    result = detect_input(bag, DetectParams(detector="threshold"))
    registration = result.slices.registration
    assert registration.passes_from == "scan order" and registration.registered >= 4
    assert result.slices.dmap.passes_registered


def test_detect_on_a_text_export_with_junk_lines_counts_them(dented_scan, tmp_path) -> None:
    path = tmp_path / "export.xyz"
    write_point_file(path, dented_scan.points(), units="mm")
    text = path.read_text().splitlines()
    text.insert(0, "# exported by a scanner, units mm")
    text.insert(500, "SCAN PAUSED")
    path.write_text("\n".join(text) + "\n")
    report_path = tmp_path / "r.json"
    result = run_cli("detect", str(path), "--report", str(report_path), "--plot",
                     str(tmp_path / "map.png"), "--detector", "threshold")
    assert result.returncode == 1, result.stderr  # damage found
    report = json.loads(report_path.read_text())
    assert [w for w in report["warnings"] if "skipped" in w] == [
        "export.xyz: skipped 2 line(s) that are not x y z numbers"]
    assert report["part"]["radius_mm"] == pytest.approx(10.0, abs=0.02)
    assert report["ranges"], "the dent was not found"
    assert (tmp_path / "map.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("name", "content", "expected"),
    [("garbage.mcap", b"\x00not a bag at all" * 10, "garbage.mcap"),
     ("empty.mcap", b"", "empty.mcap"),
     ("nothing.xyz", b"# header only\nno numbers here\n", "nothing.xyz"),
     ("scan.stl", b"solid x", "unknown input type")],
)
def test_bad_input_is_one_line_and_exit_status_2(tmp_path, name, content, expected) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    result = run_cli("detect", str(path), "--report", str(tmp_path / "r.json"))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and expected in lines[0], result.stderr
    assert not (tmp_path / "r.json").exists()


def test_missing_input_is_exit_status_2(tmp_path: Path) -> None:
    result = run_cli("detect", str(tmp_path / "absent.mcap"), "--report", "r.json")
    assert result.returncode == 2 and "no such file" in result.stderr


def test_a_model_file_that_is_not_ours_is_refused_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"PK\x03\x04 definitely not torch weights")
    result = run_cli("detect", str(Path(__file__).parents[1] / "bags" / "undamaged_part.mcap"),
                     "--report", str(tmp_path / "r.json"), "--model", str(bad))
    assert result.returncode == 2, result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "model.pt" in lines[0] and "Traceback" not in result.stderr


def test_detect_takes_the_evidence_options(tmp_path: Path) -> None:
    """``--evidence-alpha`` out of (0, 0.5] is refused in one line; ``--no-evidence-gate``
    reports every candidate, the gated run no more of them."""
    bag = str(Path(__file__).parents[1] / "bags" / "validation_part.mcap")
    bad = run_cli("detect", bag, "--report", str(tmp_path / "bad.json"),
                  "--evidence-alpha", "0.9")
    assert bad.returncode == 2 and "evidence_alpha" in bad.stderr
    counts = {}
    for name, extra in (("gated", ()), ("ungated", ("--no-evidence-gate",))):
        out = tmp_path / f"{name}.json"
        result = run_cli("detect", bag, "--report", str(out), "--detector", "threshold", *extra)
        assert result.returncode == 1, result.stderr  # damage found
        counts[name] = len(json.loads(out.read_text())["ranges"])
    assert counts["gated"] == 2 and counts["ungated"] >= counts["gated"]


def test_the_report_states_the_pitch_of_its_map_not_of_the_callers_parameters() -> None:
    from damage_inspection.core.report import PartEstimate
    from damage_inspection.pipeline import SliceStage, build_report
    from tests.synthetic_maps import map_from_residual

    dmap = map_from_residual(np.zeros((40, 360)), 1e-5)  # 0.05 mm slices
    stage = SliceStage(dmap, np.zeros((40, 1)))
    report = build_report("s", PartEstimate(radius=0.01), DetectParams(slice_pitch=1e-4), stage)
    assert report.slice_pitch == dmap.slice_pitch == 5e-5 and report.slice_count == 40
    assert build_report("s", PartEstimate(), DetectParams(slice_pitch=1e-4)).slice_pitch == 1e-4
