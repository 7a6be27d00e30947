"""Tests for threshold_detector: the tolerance-threshold baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.detect.slicing import build_deviation_map
from damage_inspection.detect.threshold_detector import (
    MIN_TOLERANCE,
    hysteresis_regions,
    label_wrapped,
    threshold_detect,
)
from damage_inspection.geometry.frames import PartFrame

R = 0.0125
L = 0.02


def make_scan(n, *, sigma=1e-5, seed=0, dents=(), outliers=0.0, misfit=False):
    """Points on a cylinder in a random pose; dents = [(z0, a0, depth, half)], depth<0: bump."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    frame = PartFrame(rng.uniform(-0.2, 0.2, 3), axis / np.linalg.norm(axis))
    z = rng.uniform(0.0, L, n)
    z[0] = 0.0
    a = rng.uniform(0.0, 2 * math.pi, n)
    d = np.zeros(n)
    for z0, a0, depth, half in dents:
        s = R * (np.mod(a - a0 + math.pi, 2 * math.pi) - math.pi)
        u = 1.0 - ((z - z0) / half) ** 2 - (s / half) ** 2
        d -= depth * np.sqrt(np.clip(u, 0.0, None))
    rho = R + d + rng.normal(0.0, sigma, n)
    k = int(outliers * n)
    rho[:k] += rng.choice([-1, 1], k) * rng.uniform(2e-4, 1e-3, k)
    pts = frame.from_cylindrical(z, a, rho)
    if misfit:  # what a fitter can leave: radius, axis direction and position errors
        frame = PartFrame(frame.origin + rng.normal(0, 1e-5, 3),
                          frame.axis + rng.normal(0, 2e-4, 3)).rebased(pts)
        return pts, frame, R + 1.5e-5
    return pts, frame, R


@pytest.mark.parametrize("sigma", [5e-6, 1.4e-5, 2.8e-5, 5e-5])
@pytest.mark.parametrize("n", [60_000, 600_000])
def test_no_false_alarms_on_undamaged_noisy_scans(sigma, n):
    for seed in range(2):
        pts, frame, radius = make_scan(n, sigma=sigma, seed=seed, misfit=True, outliers=1e-3)
        res = threshold_detect(build_deviation_map(pts, frame, radius))
        assert res.n_regions == 0
        assert res.slice_probability.sum() == 0
        assert res.tolerance == pytest.approx(max(4 * sigma, MIN_TOLERANCE), rel=0.08)


def test_detects_a_dent_on_the_right_slices_and_angles():
    z0, a0, depth, half = 0.01, 4.0, 2e-4, 1e-3
    pts, frame, radius = make_scan(600_000, sigma=1.4e-5, seed=3, dents=[(z0, a0, depth, half)])
    m = build_deviation_map(pts, frame, radius)
    res = threshold_detect(m)
    assert res.n_regions == 1 and res.signs.tolist() == [-1]
    truth = (m.z_edges[1:] > z0 - half) & (m.z_edges[:-1] < z0 + half)
    pred = res.slice_probability > 0.5
    f1 = 2 * (pred & truth).sum() / (pred.sum() + truth.sum())
    assert f1 > 0.9
    cols = np.flatnonzero(res.mask.any(axis=0))
    assert np.all(np.abs(m.angle_centers[cols] - a0) < half / R + 0.02)
    assert res.mask.shape == m.deviation.shape and res.mask.dtype == bool


def test_bump_and_dent_are_separate_signed_regions():
    pts, frame, radius = make_scan(600_000, seed=4, dents=[(0.006, 1.0, 2e-4, 1e-3),
                                                           (0.014, 1.0, -2e-4, 1e-3)])
    res = threshold_detect(build_deviation_map(pts, frame, radius))
    assert sorted(res.signs.tolist()) == [-1, 1]


def test_explicit_tolerance_and_min_area():
    pts, frame, radius = make_scan(600_000, sigma=5e-6, seed=5, dents=[(0.01, 2.0, 1e-4, 6e-4)])
    m = build_deviation_map(pts, frame, radius)
    assert threshold_detect(m, tolerance=3e-5).n_regions == 1
    assert threshold_detect(m, tolerance=2e-4).n_regions == 0  # shallower than the tolerance
    # The dent covers ~1 mm^2: a 2 mm^2 least core area rejects it.
    assert threshold_detect(m, tolerance=3e-5, min_area=2e-6).n_regions == 0


def test_label_wrapped_merges_through_angle_zero():
    mask = np.zeros((6, 10), bool)
    mask[2, 0] = mask[3, 9] = True  # diagonal neighbours through the seam
    mask[0, 5] = True
    labels, n = label_wrapped(mask)
    assert n == 2
    assert labels[2, 0] == labels[3, 9] != labels[0, 5]
    assert set(np.unique(labels)) == {0, 1, 2}


def test_hysteresis_grows_from_core_only_and_bridges_pieces():
    r = np.zeros((20, 40))
    r[5:8, 10:14] = -10.0  # core
    r[8:10, 10:14] = -2.0  # below core, above growth level: grown into
    r[15, 30] = -2.0  # isolated sub-core bin: not a region
    r[5:8, 16:19] = -10.0  # a second core piece 2 bins away: bridged to the first
    labels, signs = hysteresis_regions(r, 5.0, 1.0, min_core_bins=5)
    assert signs.tolist() == [-1]
    assert (labels[8:10, 10:14] == 1).all() and labels[15, 30] == 0
    assert (labels[5:8, 16:19] == 1).all()
    labels, signs = hysteresis_regions(r, 5.0, 1.0, min_core_bins=5, bridge=0)
    assert signs.tolist() == [-1, -1]


def test_growth_does_not_run_along_a_thin_streak_but_keeps_a_narrow_scratch():
    r = np.zeros((60, 80))
    r[20:30, 30:40] = -10.0  # core of a dent
    r[18:32, 28:42] = np.where(r[18:32, 28:42] < 0, r[18:32, 28:42], -2.0)  # its flank
    # A one-bin-wide streak just above the growth level leaving the flank diagonally (a
    # laser line's drift): the region may take at most a few bins of it.
    for k in range(25):
        r[32 + k // 2, 40 + k] = -2.0
    # A narrow scratch: one bin wide, its core broken by gaps of sub-core bins.
    r[5:55, 70] = -2.0
    r[5:55:4, 70] = -10.0
    labels, signs = hysteresis_regions(r, 5.0, 1.0, min_core_bins=5)
    assert signs.tolist() == [-1, -1]
    dent, scratch = labels[25, 35], labels[20, 70]
    assert dent != scratch and dent > 0 and scratch > 0
    assert (labels[18:32, 28:42] == dent).all()
    rows = np.flatnonzero((labels == dent).any(axis=1))
    assert rows.max() <= 31 + 2  # the streak's bins beyond the flank: 3 at most
    assert (labels[5:54, 70] == scratch).all()  # the whole scratch, gaps included


def test_empty_map_and_bad_parameters():
    m = build_deviation_map(np.zeros((0, 3)), PartFrame(np.zeros(3), np.array([0, 0, 1.0])), R)
    res = threshold_detect(m)
    assert res.slice_probability.size == 0 and res.n_regions == 0 and res.warnings
    pts, frame, radius = make_scan(20_000, seed=6)
    m = build_deviation_map(pts, frame, radius)
    for kwargs in ({"tolerance": 0.0}, {"k_sigma": -1.0}, {"min_area": -1.0},
                   {"min_tolerance": float("nan")}, {"grow_sigma": -1.0}):
        with pytest.raises(ValueError):
            threshold_detect(m, **kwargs)
