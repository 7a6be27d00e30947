"""Tests of damage_inspection.core.tolerance: zones, the strictest limit, the YAML file."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from damage_inspection.core.report import BUMP, DENT, DamageRange, DamageReportData, PartEstimate
from damage_inspection.core.tolerance import (
    Tolerance,
    ToleranceZone,
    load_tolerance_yaml,
    verdict,
)


def _range(i: int, kind: int, z_mm: tuple[float, float], deg: tuple[float, float],
           depth_mm: float, area_mm2: float = 1.0) -> DamageRange:  # fmt: skip
    return DamageRange(id=i, kind=kind, z_start=z_mm[0] * 1e-3, z_end=z_mm[1] * 1e-3,
                       angle_start=math.radians(deg[0]), angle_end=math.radians(deg[1]),
                       max_depth=depth_mm * 1e-3, area=area_mm2 * 1e-6)  # fmt: skip


def _report(*ranges: DamageRange) -> DamageReportData:
    return DamageReportData(scan_id="s", part=PartEstimate(radius=0.01), slice_count=100,
                            ranges=list(ranges))  # fmt: skip


def test_zones_overlap_in_z_and_angle_and_across_zero() -> None:
    wrap = ToleranceZone("wrap", 0.0, 5e-3, math.radians(350), math.radians(10))
    assert wrap.overlaps(_range(0, DENT, (1, 2), (355, 358), 0.1))
    assert wrap.overlaps(_range(0, DENT, (1, 2), (5, 20), 0.1))
    assert wrap.overlaps(_range(0, DENT, (1, 2), (340, 5), 0.1))  # both wrap
    assert not wrap.overlaps(_range(0, DENT, (1, 2), (20, 340), 0.1))
    assert not wrap.overlaps(_range(0, DENT, (6, 7), (355, 358), 0.1))  # beyond in z
    whole = ToleranceZone("ring", 1e-3, 2e-3)
    assert whole.overlaps(_range(0, DENT, (1.5, 3), (100, 120), 0.1))


def test_a_range_is_judged_by_the_strictest_zone_it_reaches() -> None:
    tol = Tolerance(dent=0.5e-3, bump=0.2e-3, zones=(
        ToleranceZone("seat", 0.0, 5e-3, dent=0.05e-3),
        ToleranceZone("keyway side", 4e-3, 10e-3, 0.0, math.pi, dent=0.1e-3, min_area=2e-6),
    ))  # fmt: skip
    report = _report(
        _range(0, DENT, (4.5, 6), (10, 20), 0.08),   # reaches both: the seat's 0.05 judges
        _range(1, DENT, (6, 8), (10, 20), 0.08),     # keyway side only: 0.1, within
        _range(2, BUMP, (6, 8), (200, 220), 0.3),    # no zone: the part's bump limit 0.2
        _range(3, DENT, (6, 8), (10, 20), 0.2, 1.0),  # keyway side, deeper, but under 2 mm2
    )
    v = verdict(report, tol)
    by_id = {j["id"]: j for j in v["ranges"]}
    assert (by_id[0]["zone"], by_id[0]["limit_mm"], by_id[0]["in_tolerance"]) == ("seat", 0.05,
                                                                                  False)
    assert (by_id[1]["zone"], by_id[1]["in_tolerance"]) == ("keyway side", True)
    assert (by_id[2]["zone"], by_id[2]["limit_mm"], by_id[2]["in_tolerance"]) == ("default", 0.2,
                                                                                  False)
    assert by_id[3]["in_tolerance"] and by_id[3]["min_area_mm2"] == 2.0
    assert v["out_of_tolerance"] == [0, 2] and v["part"] == "fail"


def test_the_yaml_file_gives_the_same_tolerance(tmp_path: Path) -> None:
    path = tmp_path / "t.yaml"
    path.write_text("dent_mm: 0.5\nbump_mm: 0.2\nmin_area_mm2: 0.1\nzones:\n"
                    "  - name: seat\n    z_mm: [0, 5]\n    angle_deg: [350, 10]\n"
                    "    tolerance_mm: 0.05\n")  # fmt: skip
    tol = load_tolerance_yaml(path)
    assert (tol.dent, tol.bump) == pytest.approx((0.5e-3, 0.2e-3))
    assert tol.min_area == pytest.approx(0.1e-6)
    (zone,) = tol.zones
    assert zone.name == "seat" and zone.dent == pytest.approx(0.05e-3) == zone.bump
    assert math.degrees(zone.angle_start) == pytest.approx(350) and zone.min_area is None


@pytest.mark.parametrize(("text", "problem"), [
    ("dent_mm: 0.5\n", "give tolerance_mm, or both"),
    ("tolerance_mm: -1\n", "must be a finite number >= 0"),
    ("tolerance_mm: 0.1\nlimit: 2\n", "unknown keys ['limit']"),
    ("tolerance_mm: 0.1\nzones: {a: 1}\n", "zones must be a list"),
    ("tolerance_mm: 0.1\nzones:\n  - {name: a}\n", "z_mm [start, end] is required"),
    ("tolerance_mm: 0.1\nzones:\n  - {name: a, z_mm: [5, 1]}\n", "start < end"),
    ("tolerance_mm: 0.1\nzones:\n  - {name: a, z_mm: [1, 5], angle_deg: [0, 400]}\n", "0-360"),
    ("tolerance_mm: 0.1\nzones:\n  - {name: a, z_mm: [1, 5], dent_mm: x}\n", "must be a number"),
    ("tolerance_mm: 0.1\nzones:\n  - {name: a, z_mm: [1, 5]}\n  - {name: a, z_mm: [1, 5]}\n",
     "distinct names"),
    ("tolerance_mm: [0.1\n", "not YAML"),
    ("- 0.1\n", "expected a mapping"),
])  # fmt: skip
def test_a_bad_tolerance_file_is_one_error_naming_it(tmp_path: Path, text: str,
                                                     problem: str) -> None:  # fmt: skip
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_tolerance_yaml(path)
    assert problem in str(info.value) and "bad.yaml" in str(info.value)


def test_a_missing_tolerance_file_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot read the tolerance file"):
        load_tolerance_yaml(tmp_path / "none.yaml")
