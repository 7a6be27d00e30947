"""Rescan requests (detect.rescan): unseen surface and unsure ranges, with the sweep to cover
them; a rescan merged by ``detect FIRST SECOND`` fills what the first scan missed."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from damage_inspection.core.report import DamageRange, PartEstimate
from damage_inspection.detect.rescan import (
    LOW_CONFIDENCE,
    MIN_UNSEEN_AREA,
    PAD,
    rescan_requests,
)
from tests.synthetic_maps import map_from_residual

ROOT = Path(__file__).resolve().parents[1]
R = 0.0125


def _part(axis: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> PartEstimate:
    return PartEstimate(radius=R, length=0.01, axis_origin=np.zeros(3),
                        axis_direction=np.array(axis, float))


def _map(n_slices: int = 200, n_ang: int = 360) -> np.ndarray:
    return np.zeros((n_slices, n_ang))


def test_a_missed_sector_asks_for_a_sweep_along_the_axis_from_its_side() -> None:
    residual = _map()
    residual[20:150, 100:140] = np.nan  # 100-140 deg, z 1-7.5 mm
    (req,) = rescan_requests(map_from_residual(residual, 1e-5), [], _part())
    assert req.reason == "unseen" and req.range_id == -1 and req.sweep == "along the axis"
    assert (req.z_start, req.z_end) == pytest.approx((1e-3, 7.5e-3))
    assert math.degrees(req.angle_start) == pytest.approx(100)
    assert math.degrees(req.angle_end) == pytest.approx(140)
    assert req.area == pytest.approx(130 * 40 * 5e-5 * 2 * math.pi * R / 360)
    # The outward normal at 120 deg (part frame = measurement frame here), the axis to sweep.
    a = math.radians(120)
    np.testing.assert_allclose(req.view_direction, [math.cos(a), math.sin(a), 0], atol=1e-12)
    np.testing.assert_allclose(req.sweep_direction, [0, 0, 1])


def test_a_band_unseen_all_round_is_its_own_request_and_a_sector_beside_it_too() -> None:
    residual = _map()
    residual[:6] = np.nan  # by the table
    residual[6:100, 200:260] = np.nan  # a sector that touches the band
    got = rescan_requests(map_from_residual(residual, 1e-5), [], _part())
    assert [r.area for r in got] == sorted((r.area for r in got), reverse=True)
    (band,) = [r for r in got if r.sweep == "around the axis"]
    (sector,) = [r for r in got if r.sweep == "along the axis"]
    assert band.sweep == "around the axis" and band.view_direction is None
    assert (band.z_start, band.z_end, band.angle_start, band.angle_end) == pytest.approx(
        (0.0, 3e-4, 0.0, 2 * math.pi))
    assert sector.sweep == "along the axis"
    assert math.degrees(sector.angle_start) == pytest.approx(200)


def test_a_hole_across_angle_zero_is_one_region_and_small_holes_none() -> None:
    residual = _map()
    residual[50:90, 350:] = np.nan
    residual[50:90, :15] = np.nan
    residual[150, 180] = np.nan  # one bin: far below MIN_UNSEEN_AREA
    dmap = map_from_residual(residual, 1e-5)
    assert dmap.bin_area < MIN_UNSEEN_AREA
    (req,) = rescan_requests(dmap, [], _part())
    assert math.degrees(req.angle_start) == pytest.approx(350)
    assert math.degrees(req.angle_end) == pytest.approx(15)
    np.testing.assert_allclose(req.view_direction[:2],
                               [math.cos(math.radians(2.5)), math.sin(math.radians(2.5))])


def test_an_unsure_range_asks_for_a_closer_look_and_a_sure_one_does_not() -> None:
    dmap = map_from_residual(_map(), 1e-5)
    unsure = DamageRange(id=3, z_start=4e-3, z_end=5e-3, angle_start=1.0, angle_end=1.2,
                         confidence=LOW_CONFIDENCE - 0.1)
    sure = DamageRange(id=4, z_start=6e-3, z_end=7e-3, angle_start=2.0, angle_end=2.2,
                       confidence=0.95)
    (req,) = rescan_requests(dmap, [unsure, sure], _part())
    assert req.reason == "low_confidence" and req.range_id == 3
    assert (req.z_start, req.z_end) == pytest.approx((4e-3 - PAD, 5e-3 + PAD))
    assert req.angle_start == pytest.approx(1.0 - PAD / R)
    assert req.angle_end == pytest.approx(1.2 + PAD / R)
    assert req.area == pytest.approx((1e-3 + 2 * PAD) * (0.2 + 2 * PAD / R) * R)


def test_no_map_or_no_part_asks_nothing() -> None:
    empty = map_from_residual(np.zeros((0, 360)), 1e-5)
    assert rescan_requests(empty, [], _part()) == []
    assert rescan_requests(map_from_residual(_map(), 1e-5), [], PartEstimate()) == []


def _bags(folder: Path) -> tuple[Path, Path]:
    """A part scanned from one side (the dent at 200 deg unseen), and a rescan of the rest."""
    from damage_inspection.io.scan_bags import write_scan_bag
    from damage_inspection.sim.damage_shapes import make_damage
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    part = PartSpec(radius=R, length=0.03, damages=[make_damage(
        "dent", z_center=0.015, angle_center=math.radians(200), width=4e-3, height=2.4e-3,
        depth=3e-4)])
    pose = dict(pose_rotation=np.eye(3), pose_translation=np.array([0.0, 0.0, 0.165]),
                target_points=200_000, pause_probability=0.0)
    first = simulate_scan(part, scan=ScanSpec(passes=2, azimuths=[0.0, math.radians(70)],
                                              scan_id="first", **pose), rng=1)
    again = simulate_scan(part, scan=ScanSpec(
        passes=2, azimuths=[math.radians(160), math.radians(250)], scan_id="rescan", **pose),
        rng=2)
    return write_scan_bag(first, folder / "first.mcap"), write_scan_bag(again,
                                                                         folder / "again.mcap")


def _detect(inputs: list[Path], report: Path) -> dict:
    subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect",
                    *map(str, inputs), "--report", str(report), "--quiet"],
                   check=False, timeout=300)
    out = json.loads(report.read_text())
    jsonschema.validate(out, json.loads((ROOT / "docs" / "report.schema.json").read_text()))
    return out


def test_the_requested_rescan_merged_fills_the_sector_and_finds_the_damage_there(
        tmp_path: Path) -> None:
    first, again = _bags(tmp_path)
    alone = _detect([first], tmp_path / "first.json")
    assert alone["ranges"] == []  # the dent lies in the unseen sector
    (sector,) = [q for q in alone["rescan_requests"] if q["sweep"] == "along the axis"]
    assert sector["reason"] == "unseen" and sector["area_mm2"] > 500
    lo, hi = sector["angle_start_deg"], sector["angle_end_deg"]
    assert lo < 200 < hi  # the sector holds the dent
    # Looking at the sector's middle from outside: the normal there, in the measurement frame.
    mid = math.radians(0.5 * (lo + hi))
    assert abs(float(np.dot(sector["view_direction"][:2], [math.cos(mid), math.sin(mid)]))
               ) > 0.99
    merged = _detect([first, again], tmp_path / "merged.json")
    assert any("2 scans merged (first.mcap, again.mcap): 4 passes" in w
               for w in merged["warnings"])
    assert merged["source"] == f"{first} + {again}"
    assert merged["resolution"]["coverage"] > alone["resolution"]["coverage"] + 0.3
    assert not [q for q in merged["rescan_requests"]
                if q["sweep"] == "along the axis" and q["area_mm2"] > 50]
    (dent,) = merged["ranges"]
    assert dent["kind"] == "dent" and dent["angle_start_deg"] < 200 < dent["angle_end_deg"]
    assert dent["max_depth_mm"] == pytest.approx(0.3, abs=0.05)


def test_a_request_reads_back_from_its_json() -> None:
    residual = _map()
    residual[20:150, 100:140] = np.nan
    residual[:6] = np.nan
    for req in rescan_requests(map_from_residual(residual, 1e-5), [], _part()):
        back = type(req).from_json(req.to_json())
        assert (back.reason, back.range_id, back.sweep) == (req.reason, req.range_id, req.sweep)
        assert (back.z_start, back.z_end) == pytest.approx((req.z_start, req.z_end), abs=1e-7)
        assert back.angle_end == pytest.approx(req.angle_end, abs=1e-4)
        assert back.area == pytest.approx(req.area, abs=1e-10)
        assert (back.view_direction is None) == (req.view_direction is None)
