"""The threshold detector on the bundled bags, against their exact ground truth.

Every true damage the classical detector can see is found as one range of the right kind,
with its z boundaries within 0.25 mm, its angle boundaries within 3 degrees and its depth
within 15 um + 10 %; no range is reported where there is no damage (the simulator's ghost
returns and outlier clusters included).

What it cannot see, by design, on ``several_damages``: the scratch is 0.06 mm deep and the
pits at most 0.15 mm deep and 0.8 mm across, below or at the tolerance floor of 0.12 mm (3 x the
arm's volumetric error, see ``threshold_detector``) over too few bins of the sparse map. They
may be found (then they must be of the right kind and depth) but are not required. Their
boundaries are not held to the tolerances: inside slices another damage made damaged the range
stage's core level drops to 30 um (``ranges.INSIDE_MIN_TOLERANCE``), so the scratch, which
crosses the flat's slices, is found over those slices only (z 18.1-21.95 of 17.47-26.53 mm).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from damage_inspection.cli.detect_file import detect_input
from damage_inspection.core.metrics import angle_error, match_ranges
from damage_inspection.core.report import read_report_json
from damage_inspection.pipeline import DetectParams

BAGS = Path(__file__).resolve().parent.parent / "bags"
#: Truth ids the threshold detector is not required to find, per bag (see the docstring).
OPTIONAL = {"several_damages": {3, 4}}
Z_TOL = 0.25e-3
ANGLE_TOL_DEG = 3.0


@pytest.mark.parametrize(
    "name", ["validation_part", "undamaged_part", "several_damages", "thesis_ordered_grid"])
def test_threshold_detector_on_bundled_bag(name):
    result = detect_input(BAGS / f"{name}.mcap", DetectParams(detector="threshold"))
    truth = read_report_json(BAGS / f"{name}.truth.json").ranges
    found = result.report.ranges
    matches, _ = match_ranges(found, truth)
    matched = {i for i, _ in matches}
    extra = [(r.kind, round(r.z_start * 1e3, 2), round(r.z_end * 1e3, 2))
             for i, r in enumerate(found) if i not in matched]
    assert extra == [], f"false ranges: {extra}"
    by_truth = {j: found[i] for i, j in matches}
    optional = OPTIONAL.get(name, set())
    missed = [j for j in range(len(truth)) if j not in by_truth and j not in optional]
    assert missed == [], f"missed true damages {missed}"
    for j, rng in by_truth.items():
        t = truth[j]
        assert rng.kind == t.kind, j
        if j in optional:
            assert abs(rng.max_depth - t.max_depth) <= 15e-6 + 0.1 * t.max_depth, (
                j, rng.max_depth, t.max_depth)
            continue
        assert abs(rng.z_start - t.z_start) <= Z_TOL, (j, rng.z_start, t.z_start)
        assert abs(rng.z_end - t.z_end) <= Z_TOL, (j, rng.z_end, t.z_end)
        assert math.degrees(angle_error(rng.angle_start, t.angle_start)) <= ANGLE_TOL_DEG, j
        assert math.degrees(angle_error(rng.angle_end, t.angle_end)) <= ANGLE_TOL_DEG, j
        assert abs(rng.max_depth - t.max_depth) <= 15e-6 + 0.1 * t.max_depth, (
            j, rng.max_depth, t.max_depth)
