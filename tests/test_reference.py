"""A good part's scan as the reference (detect.reference): its designed features, aligned onto
the scan, are taken out of the map; only departures from the design are damage."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.detect.reference import align, resample_angles, subtract_reference
from tests.synthetic_maps import map_from_residual

SIGMA = 5e-6


def _design(n_slices: int = 300, n_ang: int = 720, at: int = 100) -> np.ndarray:
    """A keyway-like slot 0.3 mm deep, 40 slices long and 30 bins wide at bin ``at``."""
    m = np.zeros((n_slices, n_ang))
    m[120:160, at:at + 30] = -3e-4
    return m


def _noisy(m: np.ndarray, seed: int) -> np.ndarray:
    return m + np.random.default_rng(seed).normal(0.0, SIGMA, m.shape)


def test_the_shift_between_two_scans_of_one_design_is_found() -> None:
    ref = _noisy(_design(), 1)
    scan = np.roll(np.roll(_noisy(_design(), 2), 37, axis=1), 3, axis=0)
    found = align(scan, ref, max_rows=10)
    assert (found.rows, found.cols) == (3, 37) and found.correlation > 0.95
    assert abs(found.fraction) < 0.2


def test_angles_are_resampled_to_the_scans_bins() -> None:
    coarse = np.arange(360, dtype=float)[None, :]
    fine = resample_angles(coarse, 720)
    assert fine.shape == (1, 720) and fine[0, 0] == fine[0, 1] == 0.0 and fine[0, -1] == 359.0


def test_the_design_goes_and_the_damage_stays() -> None:
    reference = map_from_residual(_noisy(_design(at=100), 3), SIGMA)
    worn = _design(at=400)  # the part stands 150 deg further round
    worn[200:215, 600:615] -= 1e-4  # a dent 0.1 mm deep elsewhere
    scan = map_from_residual(_noisy(worn, 4), SIGMA)
    out, said = subtract_reference(scan, reference)
    assert "aligned by 150.0 deg" in said[0]
    left = out.residual
    assert np.abs(left[125:155, 405:425]).max() < 10 * SIGMA  # the slot's inside: gone
    assert left[205, 607] == pytest.approx(-1e-4, abs=5 * SIGMA)  # the dent: kept
    # Only the slot's edges, where the design steps, keep anything above 10 sigma.
    outside = np.ones(left.shape, bool)
    outside[115:165, 395:435] = False
    outside[200:215, 600:615] = False
    assert np.abs(left[outside]).max() < 10 * SIGMA


@pytest.mark.parametrize("case", ["featureless", "pitch", "other design"])
def test_a_reference_that_cannot_serve_is_said_and_not_subtracted(case: str) -> None:
    scan = map_from_residual(_noisy(_design(), 5), SIGMA)
    if case == "featureless":
        reference = map_from_residual(_noisy(np.zeros((300, 720)), 6), SIGMA)
        why = "no designed feature"
    elif case == "pitch":
        reference = map_from_residual(_noisy(_design(), 6), SIGMA)
        reference.slice_pitch = 1e-4
        why = "slice pitch"
    else:
        other = np.zeros((300, 720))
        other[::7, ::5] = -3e-4  # a pattern with nothing of the slot
        reference = map_from_residual(other, SIGMA)
        why = "does not match"
    out, said = subtract_reference(scan, reference)
    assert out is scan and why in said[0]


def test_detect_with_a_reference_reports_the_dent_and_not_the_designed_flat(
        tmp_path: Path) -> None:
    from damage_inspection.io.scan_bags import write_scan_bag
    from damage_inspection.sim.damage_shapes import make_damage
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    radius = 0.0125

    def part(flat_deg: float, dent: bool) -> PartSpec:
        shapes = [make_damage("flat", z_center=0.012, angle_center=math.radians(flat_deg),
                              height=4e-3, distance=radius - 3e-4)]
        if dent:
            shapes.append(make_damage("dent", z_center=0.02,
                                      angle_center=math.radians(flat_deg + 160), width=3e-3,
                                      height=2.4e-3, depth=2e-4))
        return PartSpec(radius=radius, length=0.03, damages=shapes)

    good = write_scan_bag(simulate_scan(part(50, False), scan=ScanSpec(
        scan_id="good", target_points=400_000), rng=11), tmp_path / "good.mcap")
    worn = write_scan_bag(simulate_scan(part(90, True), scan=ScanSpec(
        scan_id="worn", target_points=400_000), rng=12), tmp_path / "worn.mcap")

    def detect(*extra: str) -> dict:
        out = tmp_path / f"r{len(extra)}.json"
        subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect",
                        str(worn), "--report", str(out), "--quiet", *extra],
                       check=False, timeout=300)
        return json.loads(out.read_text())

    plain = detect()
    assert len(plain["ranges"]) == 2  # the flat (a dent at 90 deg) and the dent at 250 deg
    judged = detect("--reference", str(good))
    (dent,) = judged["ranges"]
    assert dent["angle_start_deg"] < 250 < dent["angle_end_deg"]
    assert dent["max_depth_mm"] == pytest.approx(0.2, abs=0.04)
    import jsonschema

    root = Path(__file__).resolve().parents[1]
    jsonschema.validate(judged, json.loads((root / "docs" / "report.schema.json").read_text()))
    assert judged["reference"] == str(good)
    said = [w for w in judged["warnings"] if w.startswith("reference")]
    assert "1 designed feature" in said[0]
    assert "aligned by 40.0 deg" in said[1]


def test_a_reference_without_a_part_is_an_error(tmp_path: Path) -> None:
    junk = tmp_path / "plate.xyz"
    rng = np.random.default_rng(0)
    junk.write_text("\n".join(f"{x:.4f} {y:.4f} 0.0" for x, y in rng.uniform(0, 50, (500, 2))))
    bag = Path(__file__).resolve().parents[1] / "bags" / "validation_part.mcap"
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect",
                          str(bag), "--report", str(tmp_path / "r.json"),
                          "--reference", str(junk)], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 2 and "not usable as a reference" in res.stderr
