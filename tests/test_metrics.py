"""Tests for metrics: slice scores, wrapping angle intervals, range matching, summaries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.core.metrics import (
    accuracy_f1,
    angle_error,
    angle_overlap,
    match_ranges,
    scan_metrics,
    slice_confusion,
    summarise,
)
from damage_inspection.core.report import DamageRange

DEG = math.pi / 180


def rng_(z0, z1, a0, a1, depth=1e-4):
    return DamageRange(z_start=z0, z_end=z1, angle_start=a0 * DEG, angle_end=a1 * DEG,
                       max_depth=depth)


def test_slice_confusion_and_f1():
    pred = np.array([1, 1, 0, 0, 1], bool)
    truth = np.array([1, 0, 1, 0, 1], bool)
    c = slice_confusion(pred, truth)
    assert c == {"tp": 2, "fp": 1, "fn": 1, "tn": 1}
    acc, f1 = accuracy_f1(c)
    assert acc == pytest.approx(0.6) and f1 == pytest.approx(4 / 6)
    acc, f1 = accuracy_f1(slice_confusion(np.zeros(3, bool), np.zeros(3, bool)))
    assert acc == 1.0 and math.isnan(f1)
    with pytest.raises(ValueError, match="same shape"):
        slice_confusion(np.zeros(2, bool), np.zeros(3, bool))


@pytest.mark.parametrize("a,b,expect", [
    ((10, 20), (15, 30), 5),
    ((350, 10), (5, 20), 5),       # a wraps through 0
    ((350, 10), (340, 355), 5),
    ((350, 10), (355, 5), 10),     # both wrap
    ((10, 20), (30, 40), 0),
    ((350, 10), (20, 340), 0),
])
def test_angle_overlap_wraps(a, b, expect):
    got = angle_overlap((a[0] * DEG, a[1] * DEG), (b[0] * DEG, b[1] * DEG)) / DEG
    assert got == pytest.approx(expect, abs=1e-9)


def test_angle_error_is_circular():
    assert angle_error(359 * DEG, 1 * DEG) / DEG == pytest.approx(2)
    assert angle_error(0.0, math.pi) == pytest.approx(math.pi)


def test_matching_needs_z_and_angle_overlap_and_is_one_to_one():
    truth = [rng_(1e-3, 2e-3, 350, 10), rng_(5e-3, 6e-3, 90, 100)]
    det = [rng_(1.1e-3, 2.05e-3, 355, 8),   # matches truth 0 through the wrap
           rng_(5e-3, 6e-3, 200, 210),      # right z, wrong angle: a false range
           rng_(1.5e-3, 1.8e-3, 0, 5)]      # second piece of truth 0: covering, not false
    matches, covering = match_ranges(det, truth)
    assert matches == [(0, 0)]
    assert covering == {0, 2}
    m = scan_metrics(np.zeros(4, bool), np.zeros(4, bool), det, truth)
    assert (m.n_matched, m.n_false, m.found) == (1, 1, [True, False])
    assert sorted(m.z_errors) == pytest.approx([5e-5, 1e-4])
    assert sorted(np.degrees(m.angle_errors)) == pytest.approx([2, 5])


def test_no_detections_and_no_truth():
    none = scan_metrics(np.zeros(5, bool), np.zeros(5, bool), [], [])
    miss = scan_metrics(np.zeros(5, bool), np.array([0, 1, 1, 0, 0], bool), [],
                        [rng_(0, 1e-4, 0, 10)])
    alarm = scan_metrics(np.array([1, 0, 0, 0, 0], bool), np.zeros(5, bool),
                         [rng_(0, 5e-5, 0, 10)], [])
    s = summarise([none, miss, alarm])
    assert s["true_damages"] == 1 and s["range_recall"] == 0.0
    assert s["range_precision"] == 0.0 and s["false_ranges"] == 1
    assert s["undamaged_scans"] == 2 and s["undamaged_with_alarm"] == 1
    assert math.isnan(s["z_err_median_mm"])
    assert s["slice_accuracy"] == pytest.approx(12 / 15)
    empty = summarise([none])
    assert math.isnan(empty["range_recall"]) and math.isnan(empty["range_precision"])


def test_summary_units_mm_deg_um():
    truth = [rng_(1e-3, 2e-3, 10, 20, depth=2e-4)]
    det = [rng_(1.1e-3, 2.2e-3, 12, 23, depth=2.1e-4)]
    s = summarise([scan_metrics(np.ones(3, bool), np.ones(3, bool), det, truth)])
    assert s["z_err_median_mm"] == pytest.approx(0.15)
    assert s["angle_err_median_deg"] == pytest.approx(2.5)
    assert s["depth_err_median_um"] == pytest.approx(10)
    assert s["slice_f1"] == 1.0 and s["range_recall"] == 1.0


def test_unseen_damage_is_neither_missed_nor_a_false_alarm():
    seen = [rng_(1e-3, 2e-3, 10, 20)]
    unseen = [rng_(5e-3, 6e-3, 200, 210)]
    det = [rng_(1e-3, 2e-3, 10, 20), rng_(5.2e-3, 5.5e-3, 205, 208)]  # 2nd lies on the unseen
    m = scan_metrics(np.zeros(3, bool), np.zeros(3, bool), det, seen, unseen)
    assert (m.n_true, m.n_false, m.n_unseen, m.found) == (1, 0, 1, [True])
    s = summarise([m])
    assert s["unseen_damages"] == 1 and s["range_recall"] == 1.0
    assert s["range_precision"] == 1.0
    # Without the unseen list the second detection is a false range.
    assert scan_metrics(np.zeros(3, bool), np.zeros(3, bool), det, seen).n_false == 1
    # A part whose only damage went unseen is not an undamaged part: a range on that damage
    # is no alarm on an undamaged scan, and the scan is not counted as undamaged at all.
    only_unseen = scan_metrics(np.zeros(3, bool), np.zeros(3, bool), det[1:], [], unseen)
    clean = scan_metrics(np.zeros(3, bool), np.zeros(3, bool), [], [])
    s = summarise([only_unseen, clean])
    assert (s["undamaged_scans"], s["undamaged_with_alarm"], s["false_ranges"]) == (1, 0, 0)
    alarm = scan_metrics(np.zeros(3, bool), np.zeros(3, bool), det[:1], [])
    assert summarise([only_unseen, alarm])["undamaged_with_alarm"] == 1


def test_ignored_slices_get_a_score_apart():
    pred = np.array([1, 1, 0, 0, 0, 0], bool)
    true = np.array([1, 1, 1, 1, 0, 0], bool)  # slices 2-3: a faint damage, missed
    faint = np.array([0, 0, 1, 1, 0, 0], bool)
    m = scan_metrics(pred, true, [], [], ignore_slices=faint)
    assert m.confusion == {"tp": 2, "fp": 0, "fn": 2, "tn": 2}
    assert m.confusion_marked == {"tp": 2, "fp": 0, "fn": 0, "tn": 2}
    s = summarise([m])
    assert s["slice_f1"] == pytest.approx(2 / 3) and s["slice_f1_marked"] == 1.0
    # Without a mask both scores are the same.
    plain = summarise([scan_metrics(pred, true, [], [])])
    assert plain["slice_f1_marked"] == plain["slice_f1"]


def test_reliability_bins_and_expected_calibration_error() -> None:
    from damage_inspection.core.metrics import reliability

    # 10 ranges at 0.95 (9 real) and 4 at 0.6 (2 real): the first bin is calibrated to
    # 0.05, the second is 0.1 over-confident.
    conf = [0.95] * 10 + [0.6] * 4
    real = [True] * 9 + [False] + [True, True, False, False]
    bins, ece = reliability(conf, real)
    assert [(b.lo, b.hi, b.count) for b in bins] == [(0.5, 0.8, 4), (0.95, 0.99, 10)]
    assert bins[0].share_real == pytest.approx(0.5) and bins[1].share_real == pytest.approx(0.9)
    assert ece == pytest.approx((4 * 0.1 + 10 * 0.05) / 14)
    # Confidence 1 falls in the last bin; perfectly calibrated certainty has no error.
    bins, ece = reliability([1.0, 1.0], [True, True])
    assert [(b.lo, b.count) for b in bins] == [(0.99, 2)] and ece == 0.0
    assert math.isnan(reliability([], [])[1])
    with pytest.raises(ValueError, match="same length"):
        reliability([0.5], [True, False])
    with pytest.raises(ValueError, match="increasing"):
        reliability([0.5], [True], edges=[0.0, 0.0])


def test_the_evaluation_counts_a_range_real_when_it_overlaps_a_true_damage() -> None:
    from damage_inspection.learn.evaluation import CaseResult, calibration, calibration_table

    truth = [rng_(0.010, 0.012, 10, 20)]
    found = rng_(0.0105, 0.0115, 12, 18)
    found.confidence = 0.97
    phantom = rng_(0.020, 0.021, 200, 210)
    phantom.confidence = 0.97
    case = CaseResult("s", 1e-5, {}, {"lstm": [found, phantom], "threshold": []}, truth)
    bins, ece = calibration([case], "lstm")
    assert [(b.count, b.share_real) for b in bins] == [(2, 0.5)]
    assert ece == pytest.approx(0.47)
    table = calibration_table([case])
    assert "| lstm | 0.95-0.99 | 2 | 0.970 | 0.500 |" in table
    assert "Expected calibration error: lstm 0.470, threshold -." in table
