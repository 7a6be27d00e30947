"""A point file scores as the bag of the same points.

The bundled validation part's raw laser lines (ghost returns, spikes and all), written in
every point-file format ``detect`` reads, give the bag's ranges: the same count, each boundary
within one slice and 1 degree, each depth within 5 um. The file has no line messages, so the
points are cut into laser lines by their order and cleaned line by line, as the cleaner node
cleans the bag's lines; without that the ghost returns read as deep bumps.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.cli.detect_file import detect_input
from damage_inspection.core.metrics import angle_error
from damage_inspection.io.pointfiles import write_point_file
from damage_inspection.io.scan_bags import read_scan_lines
from damage_inspection.pipeline import DetectParams

BAG = Path(__file__).resolve().parent.parent / "bags" / "validation_part.mcap"
SLICE = DetectParams().slice_pitch
FORMATS = [
    ("xyz", {}),
    ("csv", {}),
    ("pcd", {"encoding": "ascii"}),
    ("pcd", {"encoding": "binary"}),
    ("pcd", {"encoding": "binary_compressed"}),
    ("ply", {"encoding": "ascii"}),
    ("ply", {"encoding": "binary"}),
    ("ply", {"encoding": "binary_big_endian"}),
    ("e57", {}),  # metres by the standard (pye57)
]


@pytest.fixture(scope="module")
def bag_ranges():
    ranges = detect_input(BAG).report.ranges
    assert len(ranges) == 2, "the validation part's bag must give its two dents"
    return sorted(ranges, key=lambda r: r.z_start)


@pytest.fixture(scope="module")
def raw_points() -> np.ndarray:
    return np.concatenate(read_scan_lines(BAG).lines).astype(np.float64)


@pytest.mark.parametrize(("suffix", "options"), FORMATS,
                         ids=[f"{s}-{o.get('encoding', 'text')}" for s, o in FORMATS])
def test_a_point_file_gives_the_ranges_of_its_bag(suffix, options, bag_ranges, raw_points,
                                                  tmp_path) -> None:
    path = write_point_file(tmp_path / f"validation_part.{suffix}", raw_points, units="mm",
                            **options)
    result = detect_input(path, DetectParams())
    ranges = sorted(result.report.ranges, key=lambda r: r.z_start)
    assert len(ranges) == len(bag_ranges), [(r.z_start, r.max_depth) for r in ranges]
    for got, want in zip(ranges, bag_ranges, strict=True):
        assert got.kind == want.kind
        assert abs(got.z_start - want.z_start) <= SLICE + 1e-9
        assert abs(got.z_end - want.z_end) <= SLICE + 1e-9
        assert angle_error(got.angle_start, want.angle_start) <= math.radians(1.0)
        assert angle_error(got.angle_end, want.angle_end) <= math.radians(1.0)
        assert abs(got.max_depth - want.max_depth) <= 5e-6


def test_a_shuffled_point_file_says_it_could_not_be_cleaned_line_by_line(raw_points,
                                                                         tmp_path) -> None:
    shuffled = raw_points[np.random.default_rng(0).permutation(raw_points.shape[0])]
    path = write_point_file(tmp_path / "shuffled.pcd", shuffled, units="mm")
    warnings = detect_input(path, DetectParams(detector="threshold")).report.warnings
    assert any("not in scan order" in w for w in warnings), warnings


def test_a_pcd_in_metres_gives_the_ranges_of_its_bag_without_being_told(bag_ranges,
                                                                        raw_points,
                                                                        tmp_path) -> None:
    """PCD's convention is metres; the default ``--units auto`` reads it so (and says so)."""
    path = write_point_file(tmp_path / "metres.pcd", raw_points, units="m")
    report = detect_input(path, DetectParams()).report
    ranges = sorted(report.ranges, key=lambda r: r.z_start)
    assert len(ranges) == len(bag_ranges)
    for got, want in zip(ranges, bag_ranges, strict=True):
        assert abs(got.z_start - want.z_start) <= SLICE + 1e-9
        assert abs(got.max_depth - want.max_depth) <= 5e-6
    assert any(w.startswith("units: read as metres") for w in report.warnings)


def test_an_e57_file_s_scans_are_its_passes(bag_ranges, tmp_path) -> None:
    """The validation part's lines as an E57 file of one scan a pass: the passes are told apart
    by the file's scans (stamps a pause apart between them, as a bag's), registered to the
    cylinder, and the ranges are the bag's."""
    from damage_inspection.clean.scan_assembly import passes_from_stamps

    scan = read_scan_lines(BAG)
    line_pass = passes_from_stamps(np.asarray(scan.line_stamps_ns, dtype=np.int64))
    sizes = [line.shape[0] for line in scan.lines]
    points = np.concatenate(scan.lines).astype(np.float64)
    path = write_point_file(tmp_path / "by_pass.e57", points,
                            fields={"scan": np.repeat(line_pass, sizes).astype(np.uint16)})
    result = detect_input(path, DetectParams())
    registration = result.slices.registration
    assert registration is not None and registration.passes_from == "stamps"
    assert registration.points.size == np.unique(line_pass).size > 1
    ranges = sorted(result.report.ranges, key=lambda r: r.z_start)
    assert len(ranges) == len(bag_ranges)
    for got, want in zip(ranges, bag_ranges, strict=True):
        assert abs(got.z_start - want.z_start) <= SLICE + 1e-9
        assert abs(got.max_depth - want.max_depth) <= 5e-6
