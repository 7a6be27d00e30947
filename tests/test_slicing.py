"""Tests for slicing.build_deviation_map: synthetic cylinders in arbitrary poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.detect.slicing import (
    MIN_ANGLE_BINS,
    MapOptions,
    _binned_median,
    auto_angle_bins,
    build_deviation_map,
    fill_gaps,
)
from damage_inspection.geometry.frames import PartFrame

R = 0.0125
L = 0.02


def _frame(rng: np.random.Generator) -> PartFrame:
    axis = rng.normal(size=3)
    return PartFrame(rng.uniform(-0.2, 0.2, 3), axis / np.linalg.norm(axis))


def make_scan(n, *, sigma=1e-5, seed=0, dent=None, theta=(0.0, 2 * math.pi), z=None,
              radius=R, length=L):
    """Points on a cylinder (part frame = returned frame); dent = (z0, a0, depth, half)."""
    rng = np.random.default_rng(seed)
    frame = _frame(rng)
    zz = rng.uniform(0.0, length, n) if z is None else z
    n = zz.size
    a = np.mod(rng.uniform(theta[0], theta[1], n), 2 * math.pi)
    d = np.zeros(n)
    if dent is not None:
        z0, a0, depth, half = dent
        s = radius * (np.mod(a - a0 + math.pi, 2 * math.pi) - math.pi)
        u = 1.0 - ((zz - z0) / half) ** 2 - (s / half) ** 2
        d = -depth * np.sqrt(np.clip(u, 0.0, None))
    rho = radius + d + rng.normal(0.0, sigma, n)
    zz = zz.copy()
    zz[0] = 0.0
    return frame.from_cylindrical(zz, a, rho), frame


def test_undamaged_map_is_flat_and_noise_is_measured():
    pts, frame = make_scan(400_000, sigma=1e-5, seed=1)
    m = build_deviation_map(pts, frame, R)
    assert m
    assert m.n_slices == math.ceil(L / 5e-5 - 1e-6)
    assert m.deviation.shape == m.counts.shape == (m.n_slices, m.angle_bins)
    assert m.deviation.dtype == np.float32 and m.counts.dtype == np.int32
    assert m.z_edges[0] == pytest.approx(0.0) and np.allclose(np.diff(m.z_edges), 5e-5)
    assert m.coverage == pytest.approx(1.0, abs=1e-3)  # edge rows: no extrapolation
    assert m.noise_sigma == pytest.approx(1e-5, rel=0.05)
    assert m.n_points == 400_000
    # Bin medians of ~1-2 points: noise of the map is at most the point noise.
    assert np.nanstd(m.residual) < 1.2e-5
    assert np.nanmax(np.abs(m.residual)) < 8e-5
    assert m.map_sigma == pytest.approx(np.nanstd(m.residual[m.observed]), rel=0.25)


def test_dent_depth_and_location():
    z0, a0, depth, half = 0.01, 2.0, 3e-4, 1.5e-3
    pts, frame = make_scan(800_000, sigma=5e-6, seed=2, dent=(z0, a0, depth, half))
    m = build_deviation_map(pts, frame, R)
    i, j = np.unravel_index(np.nanargmin(m.deviation), m.deviation.shape)
    assert m.deviation[i, j] == pytest.approx(-depth, abs=2e-5)
    assert m.z_centers[i] == pytest.approx(z0, abs=3e-4)
    assert m.angle_centers[j] == pytest.approx(a0, abs=0.03)
    # Far from the dent the surface is nominal.
    assert abs(float(np.nanmedian(m.deviation[:, (j + m.angle_bins // 2) % m.angle_bins]))) < 3e-6


@pytest.mark.parametrize("n", [1, 7, 1000])
def test_binned_median_matches_numpy(n):
    rng = np.random.default_rng(n)
    bins = rng.integers(0, 13, n)
    vals = rng.normal(0.0, 1e-4, n)
    counts = np.bincount(bins, minlength=13)
    med = _binned_median(bins, vals, 13, counts)
    for b in range(13):
        if counts[b]:
            assert med[b] == pytest.approx(np.median(vals[bins == b]), abs=1e-12)
        else:
            assert np.isnan(med[b])


@pytest.mark.parametrize(("radius", "expected"), [(0.002, 360), (0.0125, 1440),
                                                  (0.035, 5760), (0.2, 23040)])
def test_auto_angle_bins_follows_arc_length(radius, expected):
    assert auto_angle_bins(radius, 5e-5) == expected
    assert auto_angle_bins(radius, 5e-5) % MIN_ANGLE_BINS == 0


def test_angle_bins_limited_by_density():
    dense, frame = make_scan(2_000_000, seed=3, length=0.01)
    sparse, frame2 = make_scan(100_000, seed=3, length=0.01)
    m_dense = build_deviation_map(dense, frame, R)
    m_sparse = build_deviation_map(sparse, frame2, R)
    assert m_dense.angle_bins == 1440
    assert m_sparse.angle_bins == MIN_ANGLE_BINS  # never fewer than 360
    assert any("angular sampling" in w for w in m_sparse.warnings)
    fixed = build_deviation_map(sparse, frame2, R, MapOptions(angle_bins=500))
    assert fixed.angle_bins == 500


def test_partial_coverage_stays_nan_and_is_reported():
    pts, frame = make_scan(300_000, seed=4, theta=(0.0, math.radians(200)))
    m = build_deviation_map(pts, frame, R)
    assert m.coverage == pytest.approx(200 / 360, abs=0.01)
    j = int(math.radians(280) / m.angle_step)
    assert np.isnan(m.deviation[:, j]).all()
    assert len(m.unseen_sectors) == 1
    start, end = m.unseen_sectors[0]
    assert math.degrees(start) == pytest.approx(200, abs=1.5)
    assert math.degrees(end) == pytest.approx(360, abs=1.5) or end == pytest.approx(0, abs=0.03)
    assert any("unseen" in w for w in m.warnings)


def test_unseen_sector_through_zero_wraps():
    pts, frame = make_scan(300_000, seed=5, theta=(math.radians(30), math.radians(300)))
    m = build_deviation_map(pts, frame, R)
    (start, end), = m.unseen_sectors
    assert math.degrees(start) == pytest.approx(300, abs=1.5)
    assert math.degrees(end) == pytest.approx(30, abs=1.5)
    assert end < start


def test_coarse_laser_lines_are_filled_along_z_and_reported():
    # Lines every 0.15 mm (3 slice pitches): two slices in three have no points.
    rng = np.random.default_rng(6)
    lines = np.arange(0.0, L, 1.5e-4) + 1e-5
    z = np.repeat(lines, 2000) + rng.normal(0, 2e-6, lines.size * 2000)
    pts, frame = make_scan(z.size, seed=6, z=np.clip(z, 0, None))
    m = build_deviation_map(pts, frame, R, MapOptions(angle_bins=720))
    assert m.effective_pitch == pytest.approx(1.5e-4, rel=0.05)
    assert any("effective axial resolution" in w for w in m.warnings)
    assert m.coverage > 0.99
    assert m.observed_fraction < 0.5
    assert np.nanmax(np.abs(m.residual)) < 8e-5
    # The report's resolution block says the same, in millimetres and degrees.
    res = m.resolution()
    assert res["axial_mm"] == pytest.approx(0.15, rel=0.05) and res["slice_pitch_mm"] == 0.05
    assert res["angle_bins"] == 720 and res["angular_deg"] == pytest.approx(0.5, rel=0.01)
    assert res["observed_fraction"] < 0.5 and res["coverage"] > 0.99
    assert res["points_per_mm2"] == pytest.approx(
        m.n_points / (2e6 * math.pi * R * L * m.coverage), rel=0.05)


def test_a_dense_map_resolves_its_own_bins():
    pts, frame = make_scan(300_000, seed=7)
    res = build_deviation_map(pts, frame, R).resolution()
    assert res["axial_mm"] == res["slice_pitch_mm"] == 0.05
    assert res["angular_deg"] == pytest.approx(360 / res["angle_bins"])


def test_fill_gaps_interpolates_but_never_extrapolates():
    values = np.full((5, 8), np.nan)
    observed = np.zeros((5, 8), bool)
    values[:, 0], values[:, 4] = 1.0, 3.0
    observed[:, [0, 4]] = True
    out, _, _ = fill_gaps(values, observed, 1.0, 1.0, max_gap=10.0)
    assert np.allclose(out[:, 2], 2.0)  # linear between the neighbours
    assert np.allclose(out[:, 6], 2.0)  # through the seam: 3 at col 4, 1 at col 8 == 0
    out, _, _ = fill_gaps(values, observed, 1.0, 1.0, max_gap=2.0)
    assert np.isnan(out[:, 2]).all()  # hole wider than max_gap stays NaN
    col = np.full((6, 1), np.nan)
    obs = np.zeros((6, 1), bool)
    col[2], obs[2] = 5.0, True
    out, _, _ = fill_gaps(col, obs, 1.0, 1.0, max_gap=10.0)
    assert np.isnan(out[[0, 1, 3, 4, 5], 0]).all()  # one-sided: not extrapolated


def test_background_absorbs_nominal_misfit():
    pts, frame = make_scan(400_000, sigma=1e-5, seed=7, dent=(0.01, 1.0, 3e-4, 1e-3))
    tilted = PartFrame(frame.origin + 2e-5, frame.axis + np.array([3e-4, -2e-4, 1e-4]))
    m = build_deviation_map(pts, tilted.rebased(pts), R + 2e-5)
    assert np.nanmax(np.abs(m.deviation)) > 4e-5 + 2.5e-4
    far = m.residual.copy()
    i, j = np.unravel_index(np.nanargmin(m.residual), m.residual.shape)
    assert m.residual[i, j] == pytest.approx(-3e-4, abs=3e-5)  # dent kept by the robust fit
    far[max(0, i - 40):i + 40] = np.nan
    assert np.nanpercentile(np.abs(far), 99) < 3.5e-5


def test_end_face_points_and_nonfinite_rows_are_dropped():
    pts, frame = make_scan(200_000, seed=8)
    # Face points more than half the radius inside (the default inward limit: a flat can cut
    # deeper than the 0.2 R a point may stand proud).
    face = frame.from_cylindrical(np.full(5000, L), np.linspace(0, 6, 5000),
                                  np.linspace(0, R * 0.45, 5000))
    bad = np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]])
    m = build_deviation_map(np.vstack([pts, face, bad]), frame, R)
    assert m.n_points == 200_000
    assert any("non-finite" in w for w in m.warnings)
    assert any("not lateral surface" in w for w in m.warnings)


def test_a_flat_deeper_than_a_fifth_of_the_radius_is_kept():
    # The thesis's ordered-grid flat: a chord 1.6 mm deep on a 5 mm radius (0.32 R).
    rng = np.random.default_rng(3)
    radius, length, chord = 5e-3, 10e-3, 3.4e-3
    frame = _frame(rng)
    z = rng.uniform(0.0, length, 300_000)
    z[0] = 0.0
    a = rng.uniform(0.0, 2 * math.pi, z.size)
    rho = np.full(z.size, radius)
    cut = (z > 4.6e-3) & (z < 5.6e-3) & (np.sin(a) * radius > chord)
    rho[cut] = chord / np.sin(a[cut])
    rho += rng.normal(0.0, 5e-6, z.size)
    m = build_deviation_map(frame.from_cylindrical(z, a, rho), frame, radius,
                            MapOptions(detrend=False))
    assert m.n_points == z.size
    assert float(np.nanmin(m.deviation)) == pytest.approx(chord - radius, abs=2e-5)
    # Anything past half the radius inside, or 0.2 R outside, is still not lateral surface.
    far = frame.from_cylindrical(np.full(10, 5e-3), np.zeros(10), np.r_[[0.45 * radius] * 5,
                                                                        [1.25 * radius] * 5])
    m2 = build_deviation_map(np.vstack([frame.from_cylindrical(z, a, rho), far]), frame,
                             radius, MapOptions(detrend=False))
    assert m2.n_points == z.size


def test_mean_statistic_and_z_range():
    pts, frame = make_scan(200_000, seed=9)
    m = build_deviation_map(pts, frame, R,
                            MapOptions(statistic="mean", z_range=(0.005, 0.01)))
    assert m.n_slices == 100
    assert m.z_edges[0] == pytest.approx(0.005) and m.z_edges[-1] == pytest.approx(0.01)
    assert m.noise_sigma == pytest.approx(1e-5, rel=0.1)


@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.full((3, 3), np.nan)])
def test_degenerate_input_gives_falsy_map(points):
    m = build_deviation_map(points, PartFrame(np.zeros(3), np.array([0, 0, 1.0])), R)
    assert not m
    assert m.warnings


def test_single_point():
    frame = PartFrame(np.zeros(3), np.array([0, 0, 1.0]))
    m = build_deviation_map(np.array([[R, 0.0, 0.0]]), frame, R)
    assert m.n_slices == 1 and m.counts.sum() == 1
    assert m.deviation[0, 0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kwargs", [
    {"radius": 0.0}, {"radius": float("nan")}, {"slice_pitch": -1.0}, {"angle_bins": 8},
    {"angle_bins": 100.5}, {"statistic": "mode"}, {"min_fill": 0.0}, {"max_gap": -1.0},
    {"max_deviation": 0.0}, {"z_range": (0.01, 0.0)}, {"slice_pitch": 1e-9},
])
def test_invalid_parameters_raise(kwargs):
    pts, frame = make_scan(1000, seed=10)
    radius = kwargs.pop("radius", R)
    with pytest.raises(ValueError):
        build_deviation_map(pts, frame, radius, MapOptions(**kwargs))


def test_bad_points_shape_raises():
    with pytest.raises(ValueError, match="points"):
        build_deviation_map(np.zeros((5, 2)), PartFrame(np.zeros(3), np.array([0, 0, 1.0])),
                            R)


@pytest.mark.parametrize("n", [1, 50, 20_000])
def test_precomputed_cylindrical_gives_the_same_map(n):
    pts, frame = make_scan(n, seed=7, dent=(0.01, 1.0, 3e-4, 2e-3))
    ref = build_deviation_map(pts, frame, R)
    got = build_deviation_map(pts, frame, R, cylindrical=frame.to_cylindrical(pts))
    assert np.array_equal(ref.deviation, got.deviation, equal_nan=True)
    assert np.array_equal(ref.counts, got.counts)
    assert ref.warnings == got.warnings


def test_precomputed_cylindrical_of_wrong_length_is_refused():
    pts, frame = make_scan(100, seed=8)
    z, a, rho = frame.to_cylindrical(pts)
    with pytest.raises(ValueError, match="cylindrical"):
        build_deviation_map(pts, frame, R, cylindrical=(z[:-1], a[:-1], rho[:-1]))


def _fill_gaps_by_loops(values, observed, pitch, arc, max_gap):
    """fill_gaps written out bin by bin (the reference for the vectorised one)."""
    m, n = observed.shape
    out = np.where(observed, values, np.nan)
    for i, j in zip(*np.nonzero(~observed), strict=True):
        vz, gz = np.nan, np.inf
        up = [k for k in range(i - 1, -1, -1) if observed[k, j]]
        down = [k for k in range(i + 1, m) if observed[k, j]]
        if up and down and down[0] - up[0] <= max_gap / pitch + 1.0:
            p, q = up[0], down[0]
            vz, gz = values[p, j] + (i - p) / (q - p) * (values[q, j] - values[p, j]), q - p
        va, ga = np.nan, np.inf
        if observed[i].any():
            back = next(k for k in range(1, n + 1) if observed[i, (j - k) % n])
            fwd = next(k for k in range(1, n + 1) if observed[i, (j + k) % n])
            if back + fwd <= max_gap / arc + 1.0:
                vp, vq = values[i, (j - back) % n], values[i, (j + fwd) % n]
                va, ga = vp + back / (back + fwd) * (vq - vp), back + fwd
        out[i, j] = vz if gz * pitch <= ga * arc else va
    steps_z = [s for col in observed.T for s in np.diff(np.flatnonzero(col))]
    steps_a = []
    for row in observed:
        idx = np.flatnonzero(row)
        if idx.size >= 2:
            steps_a += list(np.diff(idx)) + [idx[0] + n - idx[-1]]
    med = [float(np.median(s)) if len(s) else math.nan for s in (steps_z, steps_a)]
    return out, med[0], med[1]


@pytest.mark.parametrize("seed", range(12))
def test_fill_gaps_matches_the_bin_by_bin_definition(seed):
    rng = np.random.default_rng(seed)
    m, n = int(rng.integers(1, 25)), int(rng.integers(2, 40))
    observed = rng.random((m, n)) < rng.uniform(0.1, 0.95)
    if seed % 3 == 0:
        observed[int(rng.integers(0, m))] = False  # an unseen slice
    if seed % 4 == 0:
        observed[:, :3] = False  # a sector through angle 0 seen nowhere
    values = np.where(observed, rng.normal(size=(m, n)), np.nan)
    arc = float(rng.choice([3e-5, 5e-5, 1e-4]))
    max_gap = float(rng.choice([0.0, 1e-4, 3e-4, 5e-4, 2e-3]))
    got, sz, sa = fill_gaps(values, observed, 5e-5, arc, max_gap)
    ref, rz, ra = _fill_gaps_by_loops(values, observed, 5e-5, arc, max_gap)
    np.testing.assert_allclose(got, ref, atol=1e-12, equal_nan=True)
    for a, b in ((sz, rz), (sa, ra)):
        assert a == b or (math.isnan(a) and math.isnan(b))


def test_binned_median_of_float32_is_exact():
    rng = np.random.default_rng(4)
    n = 5000
    bins = rng.integers(0, 40, n)
    vals = rng.normal(0.0, 1e-4, n).astype(np.float32)
    vals[:7] = [0.0, -0.0, -1e-3, 1e-3, -5.0, 5.0, 1e-30]
    counts = np.bincount(bins, minlength=41)
    med = _binned_median(bins, vals, 41, counts)
    for b in range(41):
        sel = np.sort(vals[bins == b]).astype(np.float64)
        if sel.size:
            assert med[b] == 0.5 * (sel[(sel.size - 1) // 2] + sel[sel.size // 2])
        else:
            assert np.isnan(med[b])


def test_excluded_points_are_left_out_and_not_reported():
    pts, frame = make_scan(30_000, seed=9, dent=(0.01, 2.0, 3e-4, 2e-3))
    face = frame.from_cylindrical(np.full(3000, 0.3 * L), np.linspace(0, 6, 3000),
                                  np.linspace(0, 0.9 * R, 3000))  # deep inside the rim
    both = np.vstack([pts, face])
    exclude = np.zeros(len(both), bool)
    exclude[len(pts):] = True
    ref = build_deviation_map(pts, frame, R)
    got = build_deviation_map(both, frame, R, exclude=exclude)
    assert np.array_equal(ref.deviation, got.deviation, equal_nan=True)
    assert np.array_equal(ref.counts, got.counts)
    assert ref.warnings == got.warnings  # the face points are not "not lateral surface"
    assert got.n_points == ref.n_points
    with pytest.raises(ValueError, match="exclude"):
        build_deviation_map(both, frame, R, exclude=exclude[:-1])


def test_float32_coordinates_give_the_float64_map_to_within_round_off():
    pts, frame = make_scan(100_000, seed=10, dent=(0.01, 1.0, 3e-4, 2e-3))
    pts = (pts + [0.3, 0.2, 0.0]).astype(np.float32)  # where a real scan lies: 0.4 m out
    frame = PartFrame(frame.origin + [0.3, 0.2, 0.0], frame.axis)
    ref = build_deviation_map(pts, frame, R, cylindrical=frame.to_cylindrical(pts))
    got = build_deviation_map(pts, frame, R, cylindrical=frame.to_cylindrical(pts, None))
    assert ref.deviation.shape == got.deviation.shape
    diff = np.abs(ref.deviation - got.deviation)[np.isfinite(ref.deviation)]
    # Bins agree to a few nm, except where a point within nm of a bin edge changed bins.
    assert np.mean(diff < 1e-8) > 0.995
    assert got.noise_sigma == pytest.approx(ref.noise_sigma, rel=1e-3)
