"""The laser-line scan simulator and the thesis's two data sets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.core import report
from damage_inspection.sim import damage_shapes as ds
from damage_inspection.sim import simulator as sim

R = 12.5e-3
L = 35e-3
#: float32 coordinates near 0.5 m are good to ~3e-8 m; secant hits to 1e-8 m.
TOL = 2.5e-7

DAMAGES = {
    "dent": ds.Dent(17e-3, 1.0, width=4e-3, height=4e-3, depth=8e-4),
    "bump": ds.Bump(12e-3, 2.5, width=3e-3, height=3e-3, depth=3e-4),
    "gouge": ds.Gouge(20e-3, 4.0, length=8e-3, width=1.5e-3, depth=2e-4, direction=0.6),
    "scratch": ds.Scratch(15e-3, 5.0, length=10e-3, width=6e-4, depth=4e-5, direction=1.2),
    "flat": ds.Flat(30e-3, 5.5, height=3e-3, distance=12e-3),
    "pits": ds.PitCluster(6e-3, 0.3, width=4e-3, height=3e-3, count=5,
                          pit_diameter=(6e-4, 1e-3), pit_depth=(5e-5, 1.5e-4), seed=4),
}


def _ideal(part: sim.PartSpec, target: int = 60_000, seed: int = 0, **kw) -> sim.SimulatedScan:
    return sim.simulate_scan(part, scan=sim.ScanSpec.ideal(target_points=target, **kw), rng=seed)


def _line_index(scan: sim.SimulatedScan) -> np.ndarray:
    return np.repeat(np.arange(len(scan.lines)), [len(x) for x in scan.lines])


@pytest.mark.parametrize("name", sorted(DAMAGES))
def test_points_follow_the_deviation_field(name: str) -> None:
    shape = DAMAGES[name]
    part = sim.PartSpec(R, L, [shape])
    scan = _ideal(part, target=80_000)
    pts, lab = scan.points(), scan.point_labels()
    z, ang, rho = scan.frame.to_cylindrical(pts[lab == sim.SURFACE])
    dev = part.deviation(z, ang)
    # Every surface point lies on rho = R + d(z, angle).
    assert np.max(np.abs(rho - R - dev)) < TOL
    z0, z1, a0, a1 = shape.support(R)
    da = np.mod(ang - a0, 2 * np.pi)
    inside = (z >= z0) & (z <= z1) & (da <= np.mod(a1 - a0, 2 * np.pi))
    assert np.count_nonzero(inside) > 20
    # Outside the support the surface is nominal.
    assert np.max(np.abs(rho[~inside] - R)) < TOL
    # Inside it the deepest point seen approaches max_depth and never exceeds it.
    deepest = np.max(np.abs(rho[inside] - R))
    assert deepest <= shape.max_depth(R) + TOL
    assert deepest >= 0.6 * shape.max_depth(R)
    sign = -1.0 if shape.kind == report.DENT else 1.0
    assert np.all(sign * (rho[inside] - R) > -TOL)


@pytest.mark.parametrize("name", ["dent", "bump", "flat"])
def test_first_hit_only(name: str) -> None:
    part = sim.PartSpec(R, L, [DAMAGES[name]])
    scan = _ideal(part, target=60_000)
    pts, lab = scan.points().astype(np.float64), scan.point_labels()
    origin = scan.scanner_origins[_line_index(scan)]
    keep = lab == sim.SURFACE
    p, o = pts[keep], origin[keep]
    # No sample of the ray from the scanner to the point lies inside the part.
    for frac in np.linspace(0.5, 0.99999, 200):
        q = o + frac * (p - o)
        z, ang, rho = scan.frame.to_cylindrical(q)
        inside = (z > 0) & (z < L) & (rho < R + part.deviation(z, ang) - TOL)
        assert not np.any(inside)


def test_occlusion_only_facing_surfaces() -> None:
    part = sim.PartSpec(R, L, [DAMAGES["dent"]])
    scan = _ideal(part, target=60_000)
    pts, lab = scan.points().astype(np.float64), scan.point_labels()
    origin = scan.scanner_origins[_line_index(scan)]
    local = (pts - scan.frame.origin) @ scan.frame.rotation().T
    to_scanner = (origin - scan.frame.origin) @ scan.frame.rotation().T - local
    side = lab == sim.SURFACE
    normal = np.zeros_like(local)
    normal[side, :2] = local[side, :2] / np.hypot(local[side, 0], local[side, 1])[:, None]
    normal[~side, 2] = 1.0
    facing = np.einsum("ij,ij->i", normal, to_scanner)
    assert np.all(facing > 0)
    # Each pass sees only part of the circumference (at most ~180 degrees + tolerance).
    for k in range(4):
        in_pass = (scan.line_pass[_line_index(scan)] == k) & side
        ang = np.mod(np.arctan2(local[in_pass, 1], local[in_pass, 0]), 2 * np.pi)
        hist = np.histogram(ang, bins=72, range=(0, 2 * np.pi))[0]
        assert 10 <= np.count_nonzero(hist) <= 40


def test_table_and_cap_geometry() -> None:
    scan = _ideal(sim.PartSpec(R, L), target=50_000)
    pts, lab = scan.points().astype(np.float64), scan.point_labels()
    normal, offset = scan.table_plane
    assert np.allclose(normal, scan.frame.axis)
    z, _, rho = scan.frame.to_cylindrical(pts)
    table = lab == sim.TABLE
    assert np.count_nonzero(table) > 1000
    assert np.max(np.abs(pts[table] @ normal - offset)) < TOL
    assert np.all(rho[table] > R - TOL)
    cap = lab == sim.CAP
    assert np.max(np.abs(z[cap] - L)) < TOL and np.all(rho[cap] <= R + TOL)
    side = lab == sim.SURFACE
    # Origin at the bottom of the part: surface z spans [0, L].
    assert np.min(z[side]) > -TOL and np.min(z[side]) < 2e-4
    assert np.max(z[side]) < L + TOL and np.max(z[side]) > L - 2e-4


def test_truth_record() -> None:
    part = sim.PartSpec(R, L, [DAMAGES["dent"], DAMAGES["bump"], DAMAGES["flat"]])
    scan = _ideal(part, target=20_000)
    t = scan.truth
    assert t.slice_pitch == 5e-5 and t.slice_count == 700
    assert [r.id for r in t.ranges] == [0, 1, 2]
    assert [r.kind for r in t.ranges] == [report.DENT, report.BUMP, report.DENT]
    assert [r.shape for r in t.ranges] == ["dent", "bump", "flat"]
    assert t.part.radius == R and t.part.length == L
    assert np.allclose(t.part.axis_direction, scan.frame.axis)
    assert np.allclose(t.part.axis_origin, scan.frame.origin)
    assert t.part.point_count == scan.n_points
    assert abs(scan.frame.axis[2]) < 0.9999  # the axis is not a frame axis
    back = report.report_from_json(report.report_to_json(t))
    assert back.ranges[0].z_start == pytest.approx(15e-3)


def test_reproducible_with_seed() -> None:
    part = sim.PartSpec(R, L, [DAMAGES["gouge"]])
    a = sim.simulate_scan(part, scan=sim.ScanSpec(target_points=30_000), rng=7)
    b = sim.simulate_scan(part, scan=sim.ScanSpec(target_points=30_000), rng=7)
    c = sim.simulate_scan(part, scan=sim.ScanSpec(target_points=30_000), rng=8)
    assert len(a.lines) == len(b.lines)
    assert np.array_equal(a.points(), b.points())
    assert np.array_equal(a.point_labels(), b.point_labels())
    assert np.array_equal(a.line_stamps_ns, b.line_stamps_ns)
    assert a.points().shape != c.points().shape or not np.array_equal(a.points(), c.points())


def test_artefacts_and_labels() -> None:
    part = sim.PartSpec(R, L)
    spec = sim.ScanSpec(target_points=100_000, outlier_fraction=1e-3, outlier_clusters=4,
                        duplicate_fraction=5e-3, pause_probability=1.0, registration_sigma=0.0,
                        line_drift=0.0)
    scan = sim.simulate_scan(part, scan=spec, rng=3)
    pts, lab = scan.points().astype(np.float64), scan.point_labels()
    counts = np.bincount(lab, minlength=5)
    assert counts[sim.OUTLIER] > 50 and counts[sim.DUPLICATE] > 400
    z, _, rho = scan.frame.to_cylindrical(pts)
    # Outliers float off every surface (ghosts at 0.3-6 mm along their rays).
    off_side = np.abs(rho - R)
    off_table = np.abs(z)
    off_cap = np.abs(z - L)
    off = np.minimum(np.minimum(off_side, off_table), off_cap)
    assert np.median(off[lab == sim.OUTLIER]) > 1e-4
    # Surface points carry the ray noise: radial residual sigma between 5 and 16 um.
    side = lab == sim.SURFACE
    assert 5e-6 < np.std(rho[side] - R) < 1.6e-5
    # Exact duplicates sit next to their source point in the same line.
    line_of = _line_index(scan)
    dup = np.flatnonzero(lab == sim.DUPLICATE)
    exact = dup[np.all(pts[dup] == pts[dup - 1], axis=1)]
    assert exact.size > 100 and np.all(line_of[exact] == line_of[exact - 1])
    # Float32 metres, stamps at <= 100 lines/s and strictly increasing.
    assert scan.lines[0].dtype == np.float32 and scan.lines[0].shape[1] == 3
    assert scan.line_stamps_ns.dtype == np.int64
    assert np.all(np.diff(scan.line_stamps_ns) >= 10_000_000)


def test_dropouts_remove_runs() -> None:
    part = sim.PartSpec(R, L)
    base = _ideal(part, target=50_000)
    dropped = sim.simulate_scan(
        part, scan=sim.ScanSpec.ideal(target_points=50_000, dropout_rate=2.0,
                                      dropout_length=40.0), rng=0)
    assert dropped.n_points < 0.9 * base.n_points
    assert len(dropped.lines) == len(base.lines)


@pytest.mark.parametrize(("angle_deg", "along"), [(0.0, False), (90.0, True), (45.0, None)])
def test_the_laser_line_crosses_the_axis_at_the_angle_asked(angle_deg: float, along) -> None:
    part = sim.PartSpec(R, L)
    scan = sim.simulate_scan(part, scan=sim.ScanSpec.ideal(
        target_points=60_000, passes=1, line_angle=math.radians(angle_deg)), rng=2)
    z_spans, a_spans = [], []
    for line in scan.lines:
        if line.shape[0] < 20:
            continue
        z, ang, rho = scan.frame.to_cylindrical(line.astype(np.float64))
        side = np.abs(rho - R) < 1e-4
        if side.sum() < 20:
            continue
        z_spans.append(np.ptp(z[side]))
        a_spans.append(R * np.ptp(np.unwrap(ang[side])))
    z_span, arc_span = np.median(z_spans), np.median(a_spans)
    if along is None:  # at 45 degrees a line runs as far along the axis as around it
        assert 0.5 < z_span / arc_span < 2.0
    elif along:
        assert z_span > 5 * arc_span  # lines along the axis, the sweep around it
    else:
        assert arc_span > 5 * z_span  # lines around the part, the sweep along it


@pytest.mark.parametrize("target", [2_000, 200_000])
def test_target_points(target: int) -> None:
    scan = sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(target_points=target),
                             rng=1)
    # Coarse scans quantise the line count, hence the wider band for the tiny target.
    slack = 0.4 if target < 10_000 else 0.2
    assert (1 - slack) * target < scan.n_points < (1 + slack) * target


def test_given_pose_and_tiny_part() -> None:
    c, s = math.cos(0.4), math.sin(0.4)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    part = sim.PartSpec(1e-3, 2e-3)
    scan = sim.simulate_scan(part, scan=sim.ScanSpec.ideal(
        pose_rotation=rot, pose_translation=[0.1, 0.2, 0.3], points_per_line=7520,
        line_spacing=1e-4, table_margin=2e-3), rng=0)
    assert np.allclose(scan.frame.axis, rot[:, 2])
    assert np.allclose(scan.frame.origin, [0.1, 0.2, 0.3])
    z, _, rho = scan.frame.to_cylindrical(scan.points()[scan.point_labels() == sim.SURFACE])
    assert z.size > 500 and np.max(np.abs(rho - 1e-3)) < TOL


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: sim.PartSpec(-1e-3, L), "radius"),
        (lambda: sim.PartSpec(R, 0.0), "length"),
        (lambda: sim.PartSpec(R, L, [ds.Dent(40e-3, 0.0)]), "outside the part"),
        (lambda: sim.PartSpec(R, L, [ds.Dent(10e-3, 0.0, depth=2e-2)]), "radius"),
        (lambda: sim.PartSpec(R, L, [ds.Flat(10e-3, 0.0, distance=R)]), "plane distance"),
        (lambda: sim.PartSpec(R, L, ["dent"]), "DamageShape"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(points_per_line=8000)),
         "points_per_line"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(line_spacing=0.0)),
         "line_spacing"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(noise_sigma=-1.0)),
         "noise_sigma"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(passes=0)), "passes"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L),
                                   scan=sim.ScanSpec(passes=2, azimuths=[0.0])), "azimuths"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(
            pose_rotation=np.diag([1.0, -1.0, -1.0]), pose_translation=[0, 0, 0])), "upright"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(
            pose_rotation=np.eye(3))), "together"),
        (lambda: sim.ScannerSpec(standoff=-0.1), "standoff"),
        (lambda: sim.simulate_scan(sim.PartSpec(R, L), scan=sim.ScanSpec(line_angle=2.0)),
         "line_angle"),
        (lambda: sim.simulate_random_cylinder(radius=0.0), "radius"),
        (lambda: sim.simulate_random_cylinder(damage_z=9.5e-3), "outside the part"),
        (lambda: sim.simulate_random_cylinder(damage_level=3e-3), "radius"),
        (lambda: sim.simulate_ordered_grid(flats=[(6e-3, 1e-3, 2e-3)]), "plane distance"),
        (lambda: sim.simulate_ordered_grid(flats=[(3e-3, 2e-3, 1e-3)]), "z_low"),
    ],
)
def test_refusals(make, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()


# -- the thesis data sets --------------------------------------------------------------------


def _appendix_g(literal: bool) -> np.ndarray:
    """Straight transcription of Appendix G's ``pointcloudcylinder`` (mm), loops as printed."""
    n = 1000
    theta = 2 * math.pi / n
    js = [k * theta for k in range(n + 1 if literal else n)]  # 0:theta:2*pi
    pts = []
    for k in range(101):  # i = 0 : 0.1 : 10
        i = round(k * 0.1, 10)
        pts += [(5 * math.cos(j), 5 * math.sin(j), i) for j in js]
    for level in (0.0, 10.0):
        for k in range(1, 51):  # R = 0.1 : 0.1 : 5
            r = round(k * 0.1, 10)
            pts += [(r * math.cos(j), r * math.sin(j), level) for j in js]
    p = np.array(pts)
    cut = (p[:, 1] > 3.4) & (p[:, 2] > 4.6) & (p[:, 2] < 5.6)
    p[cut, 1] = 3.4
    cut = (p[:, 1] > 4.8) & (p[:, 2] > 9) & (p[:, 2] < 9.78)
    p[cut, 2 if literal else 1] = 4.8
    return p


def _max_mismatch(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance from a point of either set to the nearest point of the other."""
    from scipy.spatial import cKDTree

    return max(float(np.max(cKDTree(b).query(a)[0])), float(np.max(cKDTree(a).query(b)[0])))


@pytest.mark.parametrize("literal", [False, True])
def test_ordered_grid_matches_appendix_g(literal: bool) -> None:
    scan = sim.simulate_ordered_grid(literal=literal)
    got = scan.points().astype(np.float64) * 1e3
    want = _appendix_g(literal)
    assert got.shape == want.shape
    assert _max_mismatch(got, want) < 1e-5  # mm (float32 storage)
    # Same multiplicity per ring height, cut points included.
    zs_got, n_got = np.unique(np.round(got[:, 2], 4), return_counts=True)
    zs_want, n_want = np.unique(np.round(want[:, 2], 4), return_counts=True)
    assert np.array_equal(zs_got, zs_want) and np.array_equal(n_got, n_want)
    # Truth: the two intended flats at 90 degrees.
    r0, r1 = scan.truth.ranges
    assert (r0.z_start, r0.z_end) == pytest.approx((4.6e-3, 5.6e-3))
    assert (r1.z_start, r1.z_end) == pytest.approx((9.0e-3, 9.78e-3))
    assert r0.max_depth == pytest.approx(1.6e-3) and r1.max_depth == pytest.approx(0.2e-3)
    assert r0.angle_start < math.pi / 2 < r0.angle_end
    assert len(scan.truth.warnings) == int(literal)


def test_ordered_grid_cut_points_on_plane() -> None:
    scan = sim.simulate_ordered_grid()
    p = scan.points().astype(np.float64)
    band = (p[:, 2] > 4.65e-3) & (p[:, 2] < 5.55e-3)  # rings 4.7 .. 5.5 mm
    assert np.max(p[band, 1]) == pytest.approx(3.4e-3, abs=1e-9)
    assert np.count_nonzero(np.isclose(p[band, 1], 3.4e-3, atol=1e-9)) > 100
    clear = (p[:, 2] < 4.55e-3) | ((p[:, 2] > 5.65e-3) & (p[:, 2] < 8.95e-3))
    assert np.max(p[clear, 1]) == pytest.approx(5e-3, abs=1e-9)


def test_random_cylinder_thesis_defaults() -> None:
    scan = sim.simulate_random_cylinder(rng=0)
    p = scan.points().astype(np.float64)
    assert p.shape == (100_000, 3)  # floor(1 / 1e-5)
    z, ang, rho = scan.frame.to_cylindrical(p)
    assert np.all(rho <= 5e-3 + 1e-9) and np.min(z) >= 0 and np.max(z) <= 10e-3
    (t,) = scan.truth.ranges
    assert (t.z_start, t.z_end) == pytest.approx((0.5e-3, 2.5e-3))
    assert (t.angle_start, t.angle_end) == pytest.approx((0.0, math.pi / 2), abs=1e-12)
    assert t.max_depth == pytest.approx(1e-3)
    inside = (z >= 0.5e-3) & (z <= 2.5e-3) & (ang <= math.pi / 2)
    assert np.max(np.abs(rho[~inside] - 5e-3)) < 1e-9
    assert np.max(5e-3 - rho[inside]) <= 1e-3 and np.max(5e-3 - rho[inside]) > 0.8e-3
    # Pseudo-lines are z rings of 0.1 mm ordered by angle.
    ring = scan.frame.to_cylindrical(scan.lines[3].astype(np.float64))
    assert np.all((ring[0] >= 0.3e-3 - 1e-9) & (ring[0] < 0.4e-3 + 1e-9))
    assert np.all(np.diff(ring[1]) >= 0)
    again = sim.simulate_random_cylinder(rng=0)
    assert np.array_equal(again.points(), scan.points())


def test_random_cylinder_spacing_and_no_damage() -> None:
    scan = sim.simulate_random_cylinder(point_spacing=1e-4, damage_angles=None, rng=1)
    assert scan.n_points == round(2 * math.pi * 5e-3 * 10e-3 / 1e-8)
    assert scan.truth.ranges == []
    _, _, rho = scan.frame.to_cylindrical(scan.points().astype(np.float64))
    assert np.allclose(rho, 5e-3, atol=1e-9)
