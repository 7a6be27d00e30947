"""Tests for ranges.extract_ranges against synthetic damages with known exact support."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from damage_inspection.core import report
from damage_inspection.detect.boundaries import rim_offset
from damage_inspection.detect.ranges import RangeOptions, extract_ranges
from damage_inspection.detect.slicing import MapOptions, build_deviation_map
from damage_inspection.detect.threshold_detector import threshold_detect
from damage_inspection.geometry.frames import PartFrame
from tests.synthetic_maps import map_from_residual

R = 0.0125
L = 0.02
TWO_PI = 2 * math.pi


def _wrap(x):
    return np.mod(x + math.pi, TWO_PI) - math.pi


class Dent:
    """Elliptic dent (power 0.5: steep rim) or bump (power 1: paraboloid, sloped rim)."""

    def __init__(self, z0, a0, depth, half_z, half_s, sign=-1, power=0.5):
        self.z0, self.a0, self.depth, self.hz, self.hs = z0, a0, depth, half_z, half_s
        self.sign, self.power = sign, power

    def __call__(self, z, a):
        u = 1 - ((z - self.z0) / self.hz) ** 2 - (R * _wrap(a - self.a0) / self.hs) ** 2
        return self.sign * self.depth * np.clip(u, 0, None) ** self.power

    def truth(self):
        w = self.hs / R
        return (self.z0 - self.hz, self.z0 + self.hz, (self.a0 - w) % TWO_PI,
                (self.a0 + w) % TWO_PI, self.depth, report.DENT if self.sign < 0 else report.BUMP)


class Flat:
    """Chord cut (the thesis's flat) between z1 and z2, half angle ``half``."""

    def __init__(self, z1, z2, a0, half):
        self.z1, self.z2, self.a0, self.half = z1, z2, a0, half

    def __call__(self, z, a):
        t = _wrap(a - self.a0)
        inside = (np.abs(t) < self.half) & (z >= self.z1) & (z <= self.z2)
        return np.where(inside, R * math.cos(self.half) / np.cos(np.where(inside, t, 0)) - R, 0)

    def truth(self):
        return (self.z1, self.z2, (self.a0 - self.half) % TWO_PI, (self.a0 + self.half) % TWO_PI,
                R * (1 - math.cos(self.half)), report.DENT)


class Scratch:
    """Axial V-groove of given width and depth."""

    def __init__(self, z1, z2, a0, width, depth):
        self.z1, self.z2, self.a0, self.width, self.depth = z1, z2, a0, width, depth

    def __call__(self, z, a):
        s = np.abs(R * _wrap(a - self.a0))
        inside = (s < self.width / 2) & (z >= self.z1) & (z <= self.z2)
        return np.where(inside, -self.depth * (1 - s / (self.width / 2)), 0.0)

    def truth(self):
        w = self.width / 2 / R
        return (self.z1, self.z2, (self.a0 - w) % TWO_PI, (self.a0 + w) % TWO_PI, self.depth,
                report.DENT)


class Line:
    """V-groove along the straight line (z1, a1) -> (z2, a2) on the unrolled surface, of zero
    depth over the ``gaps`` (fractions of the way along it)."""

    def __init__(self, z1, a1, z2, a2, width, depth, gaps=()):
        self.p1, self.p2 = np.array([z1, R * a1]), np.array([z2, R * a2])
        self.width, self.depth, self.gaps = width, depth, gaps

    def __call__(self, z, a):
        p = np.stack([z, R * a], axis=-1)
        d = self.p2 - self.p1
        t = np.clip(((p - self.p1) @ d) / (d @ d), 0, 1)
        e = np.linalg.norm(p - (self.p1 + t[..., None] * d), axis=-1)
        out = np.where(e < self.width / 2, -self.depth * (1 - 2 * e / self.width), 0.0)
        for g0, g1 in self.gaps:
            out = np.where((t > g0) & (t < g1), 0.0, out)
        return out

    def z_support(self):
        # The groove's rounded ends reach width / 2 beyond the line's ends.
        d = self.p2 - self.p1
        reach = self.width / 2 * abs(d[0]) / np.linalg.norm(d)
        return self.p1[0] - reach, self.p2[0] + reach


def scan(damages, n=500_000, sigma=1.4e-5, seed=0, angle_bins=None):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    frame = PartFrame(rng.uniform(-0.2, 0.2, 3), axis / np.linalg.norm(axis))
    z = rng.uniform(0, L, n)
    z[0] = 0.0
    a = rng.uniform(0, TWO_PI, n)
    d = np.zeros(n)
    for dmg in damages:
        dd = dmg(z, a)
        d = np.where(np.abs(dd) > np.abs(d), dd, d)
    pts = frame.from_cylindrical(z, a, R + d + rng.normal(0, sigma, n))
    return build_deviation_map(pts, frame, R, MapOptions(angle_bins=angle_bins))


def _angle_err(a, b):
    return abs(math.degrees(_wrap(a - b)))


SHAPES = [
    Dent(0.010, 1.0, 3e-4, 1.5e-3, 2e-3),
    Dent(0.008, 2.5, 2e-4, 2e-3, 1.2e-3, sign=1, power=1.0),
    Dent(0.012, 4.0, 6e-4, 1e-3, 2.5e-3, power=1.0),
    Flat(0.006, 0.011, 5.0, 0.3),
    Scratch(0.004, 0.016, 3.3, 3e-4, 2e-4),
]


@pytest.mark.parametrize("index", range(len(SHAPES)))
def test_range_boundaries_depth_and_kind_against_exact_support(index):
    dmg = SHAPES[index]
    m = scan([dmg], seed=index)
    th = threshold_detect(m)
    warnings: list[str] = []
    (rng,) = extract_ranges(m, th.slice_probability, warnings=warnings)
    assert not any("lower bound" in w for w in warnings)  # all wider than the bins
    z1, z2, a1, a2, depth, kind = dmg.truth()
    assert rng.kind == kind
    assert abs(rng.z_start - z1) <= 2e-4 and abs(rng.z_end - z2) <= 2e-4
    assert _angle_err(rng.angle_start, a1) <= 3.0 and _angle_err(rng.angle_end, a2) <= 3.0
    assert abs(rng.max_depth - depth) <= 15e-6 + 0.1 * depth
    assert 0 < rng.mean_depth < rng.max_depth
    assert rng.slice_start <= rng.slice_end
    # The slices are those the (refined, sub-slice) z interval overlaps.
    assert m.z_edges[rng.slice_start] <= rng.z_start + 1e-12 < m.z_edges[rng.slice_start + 1]
    assert m.z_edges[rng.slice_end] < rng.z_end <= m.z_edges[rng.slice_end + 1] + 1e-12
    assert rng.confidence == pytest.approx(1.0)


def test_boundary_error_statistics_over_a_suite():
    errors = []
    for seed, dmg in enumerate(SHAPES):
        m = scan([dmg], seed=10 + seed, n=400_000)
        (rng,) = extract_ranges(m, threshold_detect(m).slice_probability)
        z1, z2, *_ = dmg.truth()
        errors += [abs(rng.z_start - z1), abs(rng.z_end - z2)]
    errors = np.array(errors) * 1e3
    assert np.median(errors) <= 0.1
    assert np.percentile(errors, 95) <= 0.25


def test_area_and_volume_of_a_box_damage():
    class Box:
        def __call__(self, z, a):
            return np.where((z > 0.005) & (z < 0.009) & (a > 1.0) & (a < 1.4), -2e-4, 0.0)

    m = scan([Box()], sigma=5e-6, seed=20)
    (rng,) = extract_ranges(m, threshold_detect(m).slice_probability)
    area = 0.004 * 0.4 * R
    assert rng.area == pytest.approx(area, rel=0.05)
    assert rng.volume == pytest.approx(area * 2e-4, rel=0.06)
    assert rng.mean_depth == pytest.approx(2e-4, rel=0.05)
    assert rng.max_depth == pytest.approx(2e-4, abs=1.5e-5)


def test_range_through_angle_zero_wraps():
    dmg = Dent(0.01, 0.02, 3e-4, 1.5e-3, 2e-3)
    m = scan([dmg], seed=21)
    (rng,) = extract_ranges(m, threshold_detect(m).slice_probability)
    _, _, a1, a2, _, _ = dmg.truth()
    assert rng.angle_end < rng.angle_start
    assert _angle_err(rng.angle_start, a1) <= 3.0 and _angle_err(rng.angle_end, a2) <= 3.0


def test_two_damages_at_the_same_z_are_two_ranges():
    d1, d2 = Dent(0.01, 1.0, 3e-4, 1.5e-3, 2e-3), Dent(0.01, 3.5, 2e-4, 1e-3, 1e-3, sign=1)
    m = scan([d1, d2], seed=22)
    ranges = extract_ranges(m, threshold_detect(m).slice_probability)
    assert len(ranges) == 2
    assert [r.id for r in ranges] == [0, 1]
    by_angle = sorted(ranges, key=lambda r: r.angle_start)
    assert by_angle[0].kind == report.DENT and by_angle[1].kind == report.BUMP
    for r, d in zip(by_angle, (d1, d2), strict=True):
        assert _angle_err(r.angle_start, d.truth()[2]) <= 3.0


def test_classifier_probabilities_select_regions():
    d1, d2 = Dent(0.005, 1.0, 3e-4, 1e-3, 2e-3), Dent(0.015, 4.0, 3e-4, 1e-3, 2e-3)
    m = scan([d1, d2], seed=23)
    prob = np.zeros(m.n_slices)
    prob[(m.z_centers > 0.0045) & (m.z_centers < 0.0055)] = 0.9  # only the first, partly
    (rng,) = extract_ranges(m, prob)
    # The map gives the whole extent of the region the classifier pointed at.
    assert abs(rng.z_start - 0.004) <= 2e-4 and abs(rng.z_end - 0.006) <= 2e-4
    assert rng.confidence < 0.9
    assert extract_ranges(m, np.zeros(m.n_slices)) == []
    # A given mask (e.g. from the threshold detector) is used as is.
    th = threshold_detect(m)
    assert len(extract_ranges(m, th.slice_probability, damage_mask=th.mask)) == 2


def test_damaged_slices_over_plain_noise_give_no_range_but_a_warning():
    m = scan([], seed=24, n=300_000)
    prob = np.zeros(m.n_slices)
    prob[100:120] = 1.0
    warnings: list[str] = []
    assert extract_ranges(m, prob, warnings=warnings) == []
    assert len(warnings) == 1 and "20 slices labelled damaged show no deviation" in warnings[0]


#: 80 um deep: under the 120 um tolerance floor, but far above the map noise.
SHALLOW = Dent(0.012, 2.0, 8e-5, 1.5e-3, 2e-3)


@pytest.fixture(scope="module")
def shallow_map():
    """The shallow dent's map and the classifier's slices over it (z 10.5-13.5 mm)."""
    m = scan([SHALLOW], seed=26, n=600_000)
    prob = np.zeros(m.n_slices)
    prob[(m.z_centers > 0.0105) & (m.z_centers < 0.0135)] = 1.0
    return m, prob


def test_a_shallow_damage_below_tolerance_is_found_inside_the_damaged_slices(shallow_map):
    # Inside the slices the classifier marks, the core level drops to the inside floor: the
    # map's region stands.
    m, prob = shallow_map
    shallow = SHALLOW
    warnings: list[str] = []
    (rng,) = extract_ranges(m, prob, warnings=warnings)
    assert rng.kind == report.DENT
    # The true support is z 10.5-13.5 mm (its steep rim stands out of the noise).
    assert abs(rng.z_start - shallow.truth()[0]) <= 1e-4
    assert abs(rng.z_end - shallow.truth()[1]) <= 1e-4
    mid = rng.angle_start + ((rng.angle_end - rng.angle_start) % TWO_PI) / 2
    assert _angle_err(mid, 2.0) <= 3.0
    assert rng.max_depth == pytest.approx(8e-5, abs=15e-6 + 8e-6)
    assert not any("no out-of-tolerance region" in w for w in warnings)
    # The same dent over slices the classifier did not mark is not reported: the floor holds.
    assert extract_ranges(m, np.zeros(m.n_slices)) == []


@pytest.mark.parametrize("registered", [True, False])
def test_the_inside_floor_is_lower_on_a_map_whose_passes_were_registered(registered):
    # A 45 um dent in the classifier's slices: a region of the map above the 30 um floor of a
    # registered map; below the 60 um one kept where the arm's pass offsets are still in the
    # map, so there only the classifier's slices are reported, with a warning.
    faint = Dent(0.012, 2.0, 4.5e-5, 1.5e-3, 2e-3)
    m = scan([faint], seed=31, n=800_000, sigma=5e-6)
    m.passes_registered = registered
    prob = np.zeros(m.n_slices)
    prob[(m.z_centers > 0.0105) & (m.z_centers < 0.0135)] = 1.0
    warnings: list[str] = []
    (rng,) = extract_ranges(m, prob, warnings=warnings)
    assert rng.kind == report.DENT
    assert rng.max_depth == pytest.approx(4.5e-5, abs=15e-6 + 4.5e-6)
    fallback = any("no out-of-tolerance region" in w for w in warnings)
    assert fallback is not registered, warnings


def test_one_level_everywhere_falls_back_to_the_classifiers_slices(shallow_map):
    m, prob = shallow_map
    warnings: list[str] = []
    (rng,) = extract_ranges(m, prob, options=RangeOptions(inside_min_tolerance=None),
                            warnings=warnings)
    assert abs(rng.z_start - 0.0105) <= 1e-4 and abs(rng.z_end - 0.0135) <= 1e-4
    assert rng.max_depth == pytest.approx(8e-5, abs=15e-6 + 8e-6)
    assert warnings and "no out-of-tolerance region" in warnings[0]


def test_classifier_slices_just_beyond_a_region_keep_the_maps_boundary():
    dent = Dent(0.010, 1.0, 3e-4, 1.5e-3, 2e-3)
    m = scan([dent], seed=27)
    prob = np.zeros(m.n_slices)
    prob[(m.z_centers > 0.0083) & (m.z_centers < 0.0117)] = 1.0  # four slices too wide
    warnings: list[str] = []
    (rng,) = extract_ranges(m, prob, warnings=warnings)
    assert abs(rng.z_start - 0.0085) <= 1e-4 and abs(rng.z_end - 0.0115) <= 1e-4
    assert any("keep the deviation map's boundaries" in w for w in warnings)


def test_degenerate_and_invalid_inputs():
    empty = build_deviation_map(np.zeros((0, 3)), PartFrame(np.zeros(3), np.array([0, 0, 1.0])),
                                R)
    assert extract_ranges(empty, np.zeros(0)) == []
    m = scan([], seed=25, n=50_000)
    with pytest.raises(ValueError, match="slice_probability"):
        extract_ranges(m, np.zeros(m.n_slices + 1))
    with pytest.raises(ValueError, match="threshold"):
        extract_ranges(m, np.zeros(m.n_slices), threshold=1.5)
    with pytest.raises(ValueError, match="damage_mask"):
        extract_ranges(m, np.zeros(m.n_slices), damage_mask=np.zeros((2, 2), bool))
    with pytest.raises(ValueError, match="tolerance"):
        extract_ranges(m, np.zeros(m.n_slices), options=RangeOptions(tolerance=-1.0))
    with pytest.raises(ValueError, match="merge_gap"):
        extract_ranges(m, np.zeros(m.n_slices), options=RangeOptions(merge_gap=-1e-3))
    with pytest.raises(ValueError, match="chain_gap"):
        extract_ranges(m, np.zeros(m.n_slices), options=RangeOptions(chain_gap=-1e-3))


def _damaged(m, z1, z2):
    prob = np.zeros(m.n_slices)
    prob[(m.z_centers > z1) & (m.z_centers < z2)] = 1.0
    return prob


def test_refined_z_boundaries_reach_a_sloped_rim():
    # A paraboloid bump: its rim slopes into the noise, so the hysteresis region stops short
    # of the support by (grow level / slope). The refined boundary follows the rim to the
    # surrounding level and lands closer to the support on average.
    refined, faces = [], []
    for seed in range(4):
        bump = Dent(0.010, 2.0, 1.5e-4, 2e-3, 2e-3, sign=1, power=1.0)
        m = scan([bump], seed=40 + seed, sigma=2e-5)
        prob = _damaged(m, 0.008, 0.012)
        (r1,) = extract_ranges(m, prob)
        (r0,) = extract_ranges(m, prob, options=RangeOptions(refine_boundaries=False))
        refined += [abs(r1.z_start - 0.008), abs(r1.z_end - 0.012)]
        faces += [abs(r0.z_start - 0.008), abs(r0.z_end - 0.012)]
        # The faces stay on slice boundaries; refined ones need not.
        assert r0.z_start == pytest.approx(m.z_edges[r0.slice_start])
    assert np.mean(refined) <= 1e-4
    assert np.mean(refined) < 0.8 * np.mean(faces)
    assert max(refined) <= 2.5e-4


def test_a_scratch_in_pieces_is_one_range():
    # A diagonal groove whose depth vanishes over two stretches (0.7 and 1.8 mm of its length):
    # three same-sign pieces along one line in damaged slices are one scratch.
    line = Line(0.004, 1.0, 0.016, 1.5, 3e-4, 1.2e-4, gaps=((0.3, 0.36), (0.6, 0.75)))
    z1, z2 = line.z_support()
    for seed in range(2):
        m = scan([line], seed=50 + seed)
        prob = _damaged(m, 0.004, 0.016)
        (rng,) = extract_ranges(m, prob)
        assert rng.kind == report.DENT
        assert abs(rng.z_start - z1) <= 1e-4 and abs(rng.z_end - z2) <= 1e-4
        assert _angle_err(rng.angle_start, 1.0) <= 3.0 and _angle_err(rng.angle_end, 1.5) <= 3.0
        # Without joining, the pieces are separate ranges.
        assert len(extract_ranges(m, prob, options=RangeOptions(merge_gap=0.0))) == 3


def test_separate_damages_of_one_sign_are_not_joined():
    d1, d2 = Dent(0.006, 2.0, 2e-4, 1e-3, 1.5e-3), Dent(0.0095, 2.0, 2e-4, 1e-3, 1.5e-3)
    m = scan([d1, d2], seed=60)
    # 1.5 mm apart with intact surface between: more than the merge gap, and round.
    assert len(extract_ranges(m, _damaged(m, 0.004, 0.0115))) == 2
    # Two aligned scratches 2 mm apart with undamaged slices between them stay two.
    a = Line(0.003, 1.0, 0.008, 1.0, 3e-4, 1.5e-4)
    b = Line(0.010, 1.0, 0.015, 1.0, 3e-4, 1.5e-4)
    m = scan([a, b], seed=61)
    prob = _damaged(m, 0.003, 0.008) + _damaged(m, 0.010, 0.015)
    ranges = extract_ranges(m, prob)
    assert len(ranges) == 2
    assert abs(ranges[0].z_end - a.z_support()[1]) <= 1e-4
    assert abs(ranges[1].z_start - b.z_support()[0]) <= 1e-4


def test_rim_offset_of_model_profiles():
    level = np.array([0.5, -0.5, 0.2, -0.2, 0.0, 0.1, -0.1, 0.0])  # median 0.0
    # A linear rim rising 2 sigma per bin from 1.5 bins outside the face (the first bin
    # outside is on it).
    x_in = np.arange(20) + 0.5
    outside = np.concatenate([[2.0], level[1:]])
    assert rim_offset(outside, 2.0 * (x_in + 1.5), 8) == pytest.approx(1.5)
    # ... but never more than max_out bins out (nothing measured just outside here).
    far = np.where(np.arange(8) >= 5, level, np.nan)
    assert rim_offset(far, 2.0 * (x_in + 6.0), 3) == pytest.approx(3.0)
    # A bin measured at the level just outside stops the line there (within 1 sigma).
    assert rim_offset(level, 2.0 * (x_in + 6.0), 8) == pytest.approx(0.5 + 1.5 / 2.0)
    # A step after two unresolved bins: a quarter of the way from the centre of the last bin
    # at the level (0.5) to the first deep one (3.5), 1.25 bins inside the face.
    step = np.full(20, 30.0)
    step[:3] = [0.1, np.nan, np.nan]
    assert rim_offset(level, step, 8) == pytest.approx(-1.25)
    # A steep-walled rim (square root profile) is not extrapolated far past a bin measured at
    # the surrounding level just outside it.
    sqrt_rim = np.concatenate([[0.0], 10.0 * np.sqrt(x_in[:19])])
    assert -1.0 < rim_offset(level, sqrt_rim, 8) <= 0.5
    # No surroundings to compare with, or nothing above them: no move.
    assert rim_offset(np.full(8, np.nan), step, 8) == 0.0
    assert rim_offset(level, np.full(20, 0.5), 8) == 0.0


def _sparse_map(n_rows=400, n_ang=360, sigma=2e-5, seed=0, crossings=()):
    """A sparse scan's map: measured bins only along every 4th row (laser lines) at 30 % of the
    columns, the rest filled by noise as interpolation would; ``crossings`` are (row, col,
    deviation) measured bins."""

    rng = np.random.default_rng(seed)
    res = rng.normal(0, sigma, (n_rows, n_ang))
    observed = np.zeros((n_rows, n_ang), bool)
    observed[::4] = rng.random((len(range(0, n_rows, 4)), n_ang)) < 0.3
    # Interpolated bins are smoother than measured ones.
    res[~observed] *= 0.3
    for r, c, v in crossings:
        res[r, c] = v
        observed[r, c] = True
    m = map_from_residual(res, sigma)
    m.observed = observed
    m.counts = observed.astype(np.int32)
    return m


def _scratch_crossings(r0=100, r1=300, step=8, c0=100, depth=-1.2e-4):
    # A diagonal scratch measured only where lines cross it: two measured bins per crossing.
    out = []
    for k, r in enumerate(range(r0, r1 + 1, step)):
        out += [(r, c0 + k // 2, depth), (r, c0 + k // 2 + 1, depth)]
    return out


def test_a_sparse_scratch_of_isolated_crossings_is_one_chain():
    m = _sparse_map(crossings=_scratch_crossings())
    prob = _damaged(m, 90 * 5e-5, 310 * 5e-5)
    warnings = []
    (rng,) = extract_ranges(m, prob, warnings=warnings)
    assert rng.kind == report.DENT
    # The chain's own z extent (crossings at rows 100..300), not the classifier's 90..310.
    assert abs(rng.z_start - 100 * 5e-5) <= 2e-4 and abs(rng.z_end - 301 * 5e-5) <= 2e-4
    assert 99 <= rng.angle_start / m.angle_step <= 101
    assert 112 <= rng.angle_end / m.angle_step <= 115
    assert not any("no out-of-tolerance region" in w for w in warnings)
    # Without chains no piece has 5 measured core bins: at most the classifier's fallback.
    unchained = extract_ranges(m, prob, options=RangeOptions(chain_gap=0.0))
    assert all(r.slice_start == 90 for r in unchained)


def test_crossings_too_far_apart_or_too_few_make_no_chain():
    # Crossings 1.5 mm apart (beyond CHAIN_GAP) and two crossings (4 core bins) are not chains.
    for crossings in (_scratch_crossings(step=30), _scratch_crossings(r1=108)):
        m = _sparse_map(crossings=crossings, seed=1)
        prob = _damaged(m, 90 * 5e-5, 310 * 5e-5)
        warnings = []
        ranges = extract_ranges(m, prob, warnings=warnings)
        assert all("no out-of-tolerance region" in w or "no deviation above" in w
                   or "just beyond" in w for w in warnings)
        assert all(r.slice_start == 90 for r in ranges)  # the fallback, if any


def test_sparse_noise_in_damaged_slices_gives_no_chain():
    # 4-sigma core level inside the damaged slices: chains of chance core bins do not occur.
    for seed in range(3):
        m = _sparse_map(seed=10 + seed, sigma=2e-5)
        prob = np.ones(m.n_slices)
        assert extract_ranges(m, prob) == []


def _cap_map(depth, half, sigma, seed, n=300, n_ang=360):

    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:n, 0:n_ang]
    u = 1 - ((rows - 150) / half) ** 2 - ((cols - 180) / half) ** 2
    res = -depth * np.clip(u, 0, None) + rng.normal(0, sigma, (n, n_ang))
    return map_from_residual(res, sigma)


def test_depth_of_a_wide_dent_is_averaged_not_its_deepest_noise(monkeypatch):
    import damage_inspection.detect.ranges as ranges_mod

    depth, sigma = 2.5e-4, 3e-5
    averaged, peak = [], []
    for seed in range(4):
        m = _cap_map(depth, 60, sigma, seed)
        prob = _damaged(m, 80 * 5e-5, 220 * 5e-5)
        (rng,) = extract_ranges(m, prob)
        averaged.append(rng.max_depth - depth)
        with monkeypatch.context() as mp:
            mp.setattr(ranges_mod, "DEPTH_NOISE_SIGMA", -math.inf)  # the 3-bin peak stands
            (rng0,) = extract_ranges(m, prob)
        peak.append(rng0.max_depth - depth)
    averaged, peak = np.array(averaged), np.array(peak)
    # The largest 3-bin mean of ~10000 noisy bins reads ~2 sigma deep; the averaged one not.
    assert peak.mean() > 1.5 * sigma
    assert np.all(np.abs(averaged) <= 15e-6 + 0.1 * depth)
    assert np.abs(averaged).mean() < 0.5 * np.abs(peak).mean()


def test_depth_of_a_narrow_deep_pit_keeps_its_peak():
    # Far deeper at its centre than any window's mean: the 3-bin peak stands.

    rng = np.random.default_rng(3)
    res = rng.normal(0, 1e-5, (200, 360))
    rows, cols = np.mgrid[0:200, 0:360]
    res -= 4e-4 * np.exp(-((rows - 100) ** 2 + (cols - 180) ** 2) / (2 * 1.5 ** 2))
    m = map_from_residual(res, 1e-5)
    (rng_,) = extract_ranges(m, _damaged(m, 90 * 5e-5, 110 * 5e-5))
    assert rng_.max_depth == pytest.approx(4e-4, rel=0.15)


def test_work_on_the_band_of_damaged_rows_gives_the_whole_maps_result(monkeypatch):
    import damage_inspection.detect.ranges as ranges_mod

    n = 1200
    # A dent in the middle of a long map, and a long bump that starts far below the damaged
    # rows and reaches into them (it must come out whole: the band is then given up).
    long_bump = Dent(0.032, 4.0, 2e-4, 0.014, 1.5e-3, sign=1, power=1.0)
    dent = Dent(0.045, 1.0, 2e-4, 1e-3, 1.5e-3)
    for damages in ([dent], [dent, long_bump]):
        rng = np.random.default_rng(7)

        z = (np.arange(n) + 0.5) * 5e-5
        a = (np.arange(360) + 0.5) * TWO_PI / 360
        zz, aa = np.meshgrid(z, a, indexing="ij")
        res = sum(d(zz, aa) for d in damages) + rng.normal(0, 1e-5, (n, 360))
        m = map_from_residual(res, 1e-5)
        prob = _damaged(m, 0.0435, 0.0465)
        w_band, w_full = [], []
        band = extract_ranges(m, prob, warnings=w_band)
        with monkeypatch.context() as mp:
            mp.setattr(ranges_mod, "BAND_MARGIN", 1.0)  # the whole map
            full = extract_ranges(m, prob, warnings=w_full)
        assert band == full and w_band == w_full
        assert len(band) == len(damages)
        # Slice indices are the whole map's.
        for r in band:
            assert m.z_edges[r.slice_start] <= r.z_start + 1e-12 < m.z_edges[r.slice_start + 1]
    assert min(r.z_start for r in band) < 0.02  # the long bump, whole


def _tip_map(seed, gap_rows):
    # A dense dent (rows 200-260) and, gap_rows before it, the one laser line that crossed its
    # tapering tip: two measured core bins, the rows between unmeasured.
    crossings = [(r, c, -1.5e-4) for r in range(200, 261) for c in range(100, 111)]
    crossings += [(200 - gap_rows, 105, -1.2e-4), (200 - gap_rows, 106, -1.2e-4)]
    return _sparse_map(crossings=crossings, seed=seed)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_tip_crossing_beside_a_region_joins_it(seed):
    m = _tip_map(seed, gap_rows=8)  # 0.4 mm: within CHAIN_GAP
    prob = _damaged(m, 180 * 5e-5, 270 * 5e-5)
    (rng,) = extract_ranges(m, prob)
    assert rng.kind == report.DENT
    assert rng.z_start == pytest.approx(192 * 5e-5, abs=1e-9)  # the crossing's row
    assert rng.z_end == pytest.approx(263.5 * 5e-5, abs=5e-5)
    # The crossing in slices the classifier did not mark stays out: the face, refined.
    (rng,) = extract_ranges(m, _damaged(m, 196 * 5e-5, 270 * 5e-5))
    assert 197 * 5e-5 <= rng.z_start <= 200 * 5e-5
    (rng,) = extract_ranges(m, prob, options=RangeOptions(attach_fringe=False))
    assert 197 * 5e-5 <= rng.z_start <= 200 * 5e-5


def test_a_crossing_beyond_the_chain_gap_does_not_join():
    m = _tip_map(0, gap_rows=12)  # 0.6 mm: beyond CHAIN_GAP
    (rng,) = extract_ranges(m, _damaged(m, 180 * 5e-5, 270 * 5e-5))
    assert 197 * 5e-5 <= rng.z_start <= 200 * 5e-5


def test_a_groove_narrower_than_a_bin_is_said_to_read_shallow():
    # 0.1 mm wide in 1-degree bins of 0.22 mm: every bin it crosses averages its floor with
    # the surface beside it.
    groove = Scratch(0.004, 0.016, 3.3, 1.5e-4, 4e-4)
    m = scan([groove], seed=5, angle_bins=360)
    prob = ((m.z_centers > 0.004) & (m.z_centers < 0.016)).astype(float)
    warnings: list[str] = []
    (rng,) = extract_ranges(m, prob, warnings=warnings)
    assert rng.max_depth < 0.75 * groove.depth
    (said,) = [w for w in warnings if "lower bound" in w]
    assert said.startswith("range 0 ") and "(0.22 mm) wide around the axis" in said
    # The same groove in bins it spans (1440 around: 0.055 mm) reads its depth, unflagged.
    m = scan([groove], seed=5, angle_bins=1440)
    warnings = []
    (rng,) = extract_ranges(m, prob, warnings=warnings)
    assert rng.max_depth == pytest.approx(groove.depth, abs=15e-6 + 0.1 * groove.depth)
    assert not any("lower bound" in w for w in warnings)


def test_a_fallback_range_takes_the_angle_where_the_damaged_slices_stand_out_row_after_row():
    # A sparse scan (one bin in four measured) across a narrow groove: lines 0.6 mm apart each
    # leave one deep measured bin on it, too far apart for a region or a chain. Elsewhere in
    # the same slices one wild bin (an outlier the cleaning missed) is ten times deeper. The
    # classifier marks the slices; the fallback range must take the groove's angle, and must
    # not be reported at the outlier's.
    rng = np.random.default_rng(7)
    sigma = 5e-6
    residual = rng.normal(0.0, sigma, (600, 360))
    residual[rng.random(residual.shape) > 0.25] = np.nan
    groove_rows = np.arange(100, 400, 12)
    residual[groove_rows, 130] = -15 * sigma
    residual[250, 222] = -300 * sigma
    m = map_from_residual(residual, sigma)
    prob = np.zeros(m.n_slices)
    prob[100:400] = 1.0
    warnings: list[str] = []
    ranges = extract_ranges(m, prob, warnings=warnings)
    assert any("no out-of-tolerance region" in w for w in warnings), warnings
    (fallback,) = ranges
    step = TWO_PI / 360
    groove = 130.5 * step
    inside = (groove - fallback.angle_start) % TWO_PI <= (
        fallback.angle_end - fallback.angle_start) % TWO_PI
    assert inside, (math.degrees(fallback.angle_start), math.degrees(fallback.angle_end))
    assert fallback.max_depth < 30 * sigma  # the groove's depth, not the outlier's
    assert (fallback.slice_start, fallback.slice_end) == (100, 399)


def test_a_fallback_range_over_one_deep_bin_keeps_its_angle():
    # Nothing stands out row after row: the one deep bin is what the classifier saw, and the
    # fallback range is reported there (noise above 3 sigmas adds next to nothing elsewhere).
    rng = np.random.default_rng(8)
    sigma = 5e-6
    residual = rng.normal(0.0, sigma, (600, 360))
    residual[rng.random(residual.shape) > 0.25] = np.nan
    residual[250, 40] = 40 * sigma
    m = map_from_residual(residual, sigma)
    prob = np.zeros(m.n_slices)
    prob[230:270] = 1.0
    (fallback,) = extract_ranges(m, prob)
    assert fallback.kind == report.BUMP
    assert math.floor(fallback.angle_start / (TWO_PI / 360)) <= 40
    assert math.ceil(fallback.angle_end / (TWO_PI / 360)) >= 41
    assert fallback.max_depth == pytest.approx(40 * sigma, rel=0.05)


def test_a_pit_on_one_line_of_a_sparse_scan_keeps_its_depth():
    # Lines 0.2 mm apart: every fourth slice measured, the three between interpolated along z.
    # A pit crossed by one line is one measured bin; the interpolated bins beside it repeat
    # the way down to it, not a measurement of it, and must not make it read shallow.
    rng = np.random.default_rng(9)
    sigma = 5e-6
    n = 400
    measured_rows = np.arange(0, n, 4)
    lines = rng.normal(0.0, sigma, (measured_rows.size, 360))
    lines[50, 100] = -3e-4  # row 200
    residual = np.empty((n, 360))
    for c in range(360):
        residual[:, c] = np.interp(np.arange(n), measured_rows, lines[:, c])
    m = map_from_residual(residual, sigma)
    observed = np.zeros((n, 360), bool)
    observed[measured_rows] = True
    m = dataclasses.replace(m, observed=observed, counts=observed.astype(np.int32))
    prob = np.zeros(n)
    prob[196:205] = 1.0
    (pit,) = extract_ranges(m, prob)
    assert pit.kind == report.DENT
    assert abs(pit.max_depth - 3e-4) <= 15e-6 + 0.1 * 3e-4


@pytest.mark.parametrize(("groove_col", "registered"), [(200, True), (56, True), (200, False)])
def test_damaged_slices_running_on_beyond_a_region_are_a_damage_of_their_own_elsewhere(
        groove_col, registered):
    # A dent (a region) ends at slice 160; the classifier's damaged slices run on to 400 along
    # a groove too sparse for a region (one deep bin every 0.6 mm). At other angles the groove
    # is a damage of its own and gets a fallback range; at the dent's angles it is taken for
    # the dent's own boundary, and the dent's range stands alone. So it is on a map whose
    # passes were not registered: there seams between passes make such lines along z.
    rng = np.random.default_rng(10)
    sigma = 5e-6
    residual = rng.normal(0.0, sigma, (600, 360))
    zz, cc = np.mgrid[100:161, 45:66]
    u = 1 - ((zz - 130) / 30.5) ** 2 - ((cc - 55) / 10.5) ** 2
    residual[100:161, 45:66] -= 40 * sigma * np.sqrt(np.clip(u, 0, None))
    groove_rows = np.arange(172, 400, 12)
    residual[groove_rows, groove_col] = -15 * sigma
    m = map_from_residual(residual, sigma)
    m.passes_registered = registered
    prob = np.zeros(m.n_slices)
    prob[100:400] = 1.0
    warnings: list[str] = []
    ranges = extract_ranges(m, prob, warnings=warnings)
    dent = ranges[0]
    assert 95 <= dent.slice_start <= 105 and 155 <= dent.slice_end <= 165
    if groove_col == 56 or not registered:
        assert len(ranges) == 1, ranges
        assert any("just beyond reported ranges" in w for w in warnings), warnings
        return
    assert len(ranges) == 2, ranges
    groove = ranges[1]
    assert dent.slice_end < groove.slice_start <= dent.slice_end + 8
    assert groove.slice_end == 399
    step = TWO_PI / 360
    assert groove.angle_start <= (groove_col + 0.5) * step <= groove.angle_end


def test_a_fallback_range_on_a_map_without_a_noise_figure_takes_the_largest_bin():
    # No map sigma (a noise-free synthetic map): no evidence to weigh, the largest bin stands.
    residual = np.zeros((200, 360))
    residual[99:102, 30] = -1e-4  # too small for a region
    m = map_from_residual(residual, 0.0)
    m.map_sigma = math.nan
    prob = np.zeros(m.n_slices)
    prob[90:110] = 1.0
    ranges = extract_ranges(m, prob, options=RangeOptions(tolerance=1e-5))
    assert len(ranges) == 1
    step = TWO_PI / 360
    assert ranges[0].angle_start <= 30.5 * step <= ranges[0].angle_end


def test_a_piece_beside_a_region_across_measured_surface_is_not_attached():
    # The tip crossing of ``_tip_map`` on a dense scan: the rows between it and the dent were
    # measured and show no damage, so the dent stops where the measured surface says.
    m = _tip_map(0, gap_rows=8)
    m.observed = np.isfinite(m.deviation)
    m.counts = m.observed.astype(np.int32)
    (rng,) = extract_ranges(m, _damaged(m, 180 * 5e-5, 270 * 5e-5))
    assert 197 * 5e-5 <= rng.z_start <= 200 * 5e-5


def _gouge_with_noise_pieces(seed):
    """A 0.9 mm gouge over columns 100-115 of rows 200-240 in 10 um noise on a registered
    map, and two pieces of the noise's own size (55 um: five and a half sigmas, over 3 x 3
    bins) within the merge gap of it but beyond the hysteresis's reach, one beside it
    around the axis and one along z beyond its end, in the damaged slices."""
    rng = np.random.default_rng(seed)
    res = rng.normal(0, 1e-5, (400, 360))
    res[200:241, 100:116] = -9e-4
    res[215:218, 120:123] = -5.5e-5  # 4 columns (0.87 mm of arc) beyond its side
    res[246:249, 107:110] = -5.5e-5  # 5 rows (0.25 mm) beyond its end
    m = map_from_residual(res, 1e-5)
    m.passes_registered = True
    return m


@pytest.mark.parametrize("seed", [0, 1])
def test_noise_beside_a_deep_damage_does_not_stretch_its_range(seed, monkeypatch):
    m = _gouge_with_noise_pieces(seed)
    prob = _damaged(m, 195 * 5e-5, 250 * 5e-5)
    deep = [r for r in extract_ranges(m, prob) if r.max_depth > 3e-4]
    assert len(deep) == 1
    (rng,) = deep
    step = TWO_PI / 360
    assert rng.angle_start == pytest.approx(100 * step, abs=1.01 * step)
    assert rng.angle_end == pytest.approx(116 * step, abs=1.01 * step)
    assert rng.z_end <= 244 * 5e-5
    # Joined regardless of depth, the pieces stretch the gouge's range over them.
    import damage_inspection.detect.regions as regions_mod

    monkeypatch.setattr(regions_mod, "MERGE_DEPTH_RATIO", 0.0)
    (stretched,) = [r for r in extract_ranges(m, prob) if r.max_depth > 3e-4]
    assert stretched.angle_end >= 122 * step and stretched.z_end >= 248 * 5e-5
