"""Tests of damage_inspection.geometry.fitting: MSAC cylinder detection and robust refinement."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.core.report import PartEstimate
from damage_inspection.geometry.fitting import (
    CylinderFit,
    CylinderSearch,
    FailedFit,
    estimate_cylinder,
    finish_cylinder,
    fit_cylinder,
    fit_sample,
)
from damage_inspection.geometry.frames import PartFrame, canonical_axis


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def make_cylinder(
    seed: int,
    radius: float = 12.5e-3,
    length: float = 35e-3,
    n: int = 50_000,
    noise: float = 14e-6,
    arc_deg: float = 220.0,
    dent_depth: float = 0.8e-3,
    dent_fraction: float = 0.05,
    outlier_fraction: float = 0.01,
    extra: np.ndarray | None = None,
):
    """Points on the visible arc of a cylinder (axis +z, bottom at z = 0), with a round dent
    covering ``dent_fraction`` of the visible surface, radial noise and outliers in a box
    around the part, then posed at a random rotation and offset.

    Returns (points (N, 3), true axis (3,), true bottom centre (3,)).
    """
    rng = np.random.default_rng(seed)
    start = rng.uniform(0.0, 2 * np.pi)
    arc = math.radians(arc_deg)
    theta = start + rng.uniform(0.0, arc, n)
    z = rng.uniform(0.0, length, n)
    rho = np.full(n, radius)
    if dent_depth > 0:
        half = math.sqrt(arc * radius * length * dent_fraction / np.pi)
        du = np.angle(np.exp(1j * (theta - start - arc / 2))) * radius
        q = (du**2 + (z - length / 2) ** 2) / half**2
        rho -= np.where(q < 1.0, dent_depth * (1.0 - q), 0.0)
    rho += rng.normal(0.0, noise, n)
    pts = np.stack([rho * np.cos(theta), rho * np.sin(theta), z], axis=1)
    n_out = int(outlier_fraction * n)
    if n_out:
        box = rng.uniform(-1.5, 1.5, (n_out, 3)) * [radius, radius, length / 2]
        pts[rng.choice(n, n_out, replace=False)] = box + [0.0, 0.0, length / 2]
    if extra is not None:
        pts = np.concatenate([pts, extra])
    rot = random_rotation(rng)
    shift = rng.uniform(-0.3, 0.3, 3)
    return pts @ rot.T + shift, rot[:, 2], shift


def axis_error_deg(fit: CylinderFit, axis: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(fit.axis @ axis)))))


def test_thesis_part_within_5um():
    # Thesis 7.1 part: diameter 25 mm, 35 mm high, 0.8 mm deep dent; 14 um noise, 1 % outliers.
    pts, axis, bottom = make_cylinder(1, n=200_000, arc_deg=200.0)
    fit = fit_cylinder(pts, 1)
    assert fit
    assert abs(fit.radius - 12.5e-3) < 5e-6
    assert axis_error_deg(fit, axis) < 0.01
    assert abs(fit.length - 35e-3) < 0.1e-3
    assert 12e-6 < fit.rms_residual < 16e-6
    assert 12e-6 < fit.noise < 16e-6
    assert fit.form_error <= 2 * fit.inlier_threshold + 1e-12
    # About 94 % inliers: the dent (5 %) and the outliers (1 %) are out.
    assert 0.9 < fit.inlier_count / fit.point_count < 0.96
    assert math.radians(190) < fit.arc_coverage < math.radians(210)
    # The part frame: axis signed per frames.py, origin on the true axis at the end lowest
    # along that axis (the generator's bottom, or its top when the sign flips the axis).
    assert np.allclose(fit.axis, canonical_axis(axis))
    lowest = bottom if canonical_axis(axis) @ axis > 0 else bottom + 35e-3 * axis
    off = fit.origin - lowest
    assert np.linalg.norm(off - (off @ axis) * axis) < 10e-6
    assert abs(off @ axis) < 0.1e-3
    z, _, _ = fit.frame.to_cylindrical(pts[fit.inlier_mask])
    assert abs(z.min()) < 1e-9 and abs(z.max() - fit.length) < 1e-9
    assert fit.warnings == []


@pytest.mark.parametrize("radius", [5e-3, 25e-3, 60e-3])
@pytest.mark.parametrize("length", [10e-3, 100e-3])
def test_radii_and_lengths(radius, length):
    pts, axis, _ = make_cylinder(int(radius * 1e4 + length * 1e3), radius=radius,
                                 length=length, n=30_000)
    fit = fit_cylinder(pts, 0)
    assert fit
    assert abs(fit.radius - radius) < 5e-6
    assert axis_error_deg(fit, axis) < 0.01
    assert abs(fit.length - length) < 0.2e-3


@pytest.mark.parametrize("seed", range(3))
def test_partial_arc_120_degrees(seed):
    pts, axis, _ = make_cylinder(seed, arc_deg=120.0, n=50_000)
    fit = fit_cylinder(pts, seed)
    assert fit
    assert abs(fit.radius - 12.5e-3) < 5e-6
    assert axis_error_deg(fit, axis) < 0.01
    assert math.radians(110) < fit.arc_coverage < math.radians(130)


@pytest.mark.parametrize("n", [2_000, 5_000])
def test_sparse_scan(n):
    pts, axis, _ = make_cylinder(7, n=n)
    fit = fit_cylinder(pts, 7)
    assert fit
    assert abs(fit.radius - 12.5e-3) < 5e-6
    assert axis_error_deg(fit, axis) < 0.03


def test_noise_50um():
    pts, axis, _ = make_cylinder(3, noise=50e-6, n=100_000)
    fit = fit_cylinder(pts, 3)
    assert fit
    assert abs(fit.radius - 12.5e-3) < 5e-6
    assert axis_error_deg(fit, axis) < 0.01
    assert 45e-6 < fit.noise < 55e-6


def test_table_left_in_does_not_pull_the_cylinder():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-40e-3, 40e-3, (60_000, 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > 12.5e-3]
    table = np.column_stack([xy, rng.normal(0.0, 14e-6, len(xy))])
    pts, axis, _ = make_cylinder(5, n=60_000, extra=table)
    fit = fit_cylinder(pts, 5)
    assert fit
    assert abs(fit.radius - 12.5e-3) < 5e-6
    assert axis_error_deg(fit, axis) < 0.01
    assert abs(fit.length - 35e-3) < 0.2e-3


def test_float32_and_non_finite_rows():
    pts, axis, _ = make_cylinder(2, n=40_000)
    pts = pts.astype(np.float32)
    pts[::500] = np.nan
    fit = fit_cylinder(pts, 2)
    assert fit
    assert abs(fit.radius - 12.5e-3) < 5e-6
    assert fit.point_count == len(pts)
    assert not fit.inlier_mask[::500].any()
    assert fit.inlier_mask.sum() == fit.inlier_count


def test_to_part_estimate():
    pts, _, _ = make_cylinder(4, n=20_000)
    fit = fit_cylinder(pts, 4)
    est = fit.to_part_estimate()
    assert isinstance(est, PartEstimate)
    assert est.shape == "cylinder"
    assert est.radius == fit.radius and est.length == fit.length
    assert np.allclose(est.axis_direction, fit.axis)
    assert np.allclose(est.axis_origin, fit.origin)
    assert est.inlier_count == fit.inlier_count and est.point_count == len(pts)
    assert est.form_error == fit.form_error and est.rms_residual == fit.rms_residual
    assert isinstance(fit.frame, PartFrame)
    assert abs(float(np.median(fit.residuals(pts[fit.inlier_mask])))) < 2e-6


def test_return_mask_false():
    pts, _, _ = make_cylinder(4, n=5_000)
    assert fit_cylinder(pts, 4, return_mask=False).inlier_mask is None


def test_seeded_runs_repeat():
    pts, _, _ = make_cylinder(8, n=20_000)
    a, b = fit_cylinder(pts, 11), fit_cylinder(pts, np.random.default_rng(11))
    assert a.radius == b.radius and np.array_equal(a.axis, b.axis)


@pytest.mark.parametrize("n", [0, 1, 29])
def test_too_few_points(n):
    fit = fit_cylinder(np.zeros((n, 3)) + np.arange(n)[:, None] * 1e-3, 0)
    assert isinstance(fit, FailedFit) and not fit
    assert "too few points" in fit.reason


def test_all_nan_is_too_few():
    fit = fit_cylinder(np.full((100, 3), np.nan), 0)
    assert not fit and "too few" in fit.reason


def test_identical_points():
    fit = fit_cylinder(np.ones((500, 3)), 0)
    assert not fit and "coincide" in fit.reason


def test_plane_is_not_a_cylinder():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.02, 0.02, (20_000, 2)),
                           rng.normal(0.0, 14e-6, 20_000)])
    fit = fit_cylinder(pts @ random_rotation(rng).T, 0)
    assert not fit
    assert fit.reason


def test_sphere_is_not_a_cylinder():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(30_000, 3))
    v[:, 2] = np.abs(v[:, 2])  # the visible half
    pts = 12.5e-3 * v / np.linalg.norm(v, axis=1, keepdims=True)
    pts += rng.normal(0.0, 14e-6, pts.shape)
    fit = fit_cylinder(pts, 1)
    assert not fit
    assert "no cylinder" in fit.reason


def test_bad_arguments():
    pts, _, _ = make_cylinder(0, n=1000)
    with pytest.raises(ValueError, match="points"):
        fit_cylinder(pts[:, :2])
    with pytest.raises(ValueError, match="threshold"):
        fit_cylinder(pts, search=CylinderSearch(threshold=-1.0))
    with pytest.raises(ValueError, match="min_inlier_fraction"):
        fit_cylinder(pts, min_inlier_fraction=0.0)
    with pytest.raises(ValueError, match="min_arc"):
        fit_cylinder(pts, min_arc=7.0)
    with pytest.raises(ValueError, match="hypotheses"):
        fit_cylinder(pts, search=CylinderSearch(hypotheses=0))
    with pytest.raises(ValueError, match="max_radius"):
        fit_cylinder(pts, search=CylinderSearch(max_radius=0.0))


def make_short_wide(
    seed: int,
    radius: float = 50e-3,
    length: float = 12e-3,
    n_flank: int = 30_000,
    n_top: int = 70_000,
    n_table: int = 40_000,
    noise: float = 15e-6,
    arc_deg: float = 300.0,
    table_margin: float = 15e-3,
):
    """A ring / disc standing on a table: the visible arc of its flank, its whole top face and
    an annulus of table around it, with noise, posed at a random rotation and offset. The
    points come face first, then table, then flank, as a scan that starts above the part.

    Returns (points (N, 3), true axis (3,), true bottom centre (3,)).
    """
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 2 * np.pi) + rng.uniform(0.0, math.radians(arc_deg), n_flank)
    rho = radius + rng.normal(0.0, noise, n_flank)
    flank = np.stack([rho * np.cos(theta), rho * np.sin(theta),
                      rng.uniform(0.0, length, n_flank)], axis=1)
    r_top = radius * np.sqrt(rng.uniform(0.0, 1.0, n_top))
    a_top = rng.uniform(0.0, 2 * np.pi, n_top)
    top = np.stack([r_top * np.cos(a_top), r_top * np.sin(a_top),
                    length + rng.normal(0.0, noise, n_top)], axis=1)
    r_tab = np.sqrt(rng.uniform(radius**2, (radius + table_margin) ** 2, n_table))
    a_tab = rng.uniform(0.0, 2 * np.pi, n_table)
    table = np.stack([r_tab * np.cos(a_tab), r_tab * np.sin(a_tab),
                      rng.normal(0.0, noise, n_table)], axis=1)
    pts = np.concatenate([top, table, flank])
    rot = random_rotation(rng)
    shift = rng.uniform(-0.3, 0.3, 3)
    return pts @ rot.T + shift, rot[:, 2], shift


@pytest.mark.parametrize("seed", range(3))
def test_short_wide_part_with_top_face_and_table(seed):
    # Radius 50 mm, 12 mm high: the flank is a fifth of the points, the face and table the
    # rest (the fit used to take the face's tangent strip for a huge cylinder, or reject the
    # right one for explaining under 25 % of the points).
    pts, axis, bottom = make_short_wide(seed)
    fit = fit_cylinder(pts, seed)
    assert fit
    assert abs(fit.radius - 50e-3) < 10e-6
    assert axis_error_deg(fit, axis) < 0.02
    lowest = bottom if canonical_axis(axis) @ axis > 0 else bottom + 12e-3 * axis
    assert np.linalg.norm(fit.origin - lowest) < 0.1e-3
    assert abs(fit.length - 12e-3) < 0.1e-3
    # The table is no part of it; the lateral inliers are the flank (~21 % of the points).
    assert 0.19 < fit.inlier_count / fit.point_count < 0.25
    assert 12e-6 < fit.noise < 18e-6


@pytest.mark.parametrize(("radius", "length", "n_flank"), [
    (60e-3, 10e-3, 12_000),  # flange: the flank 10 % of the points
    (40e-3, 30e-3, 40_000),
    (30e-3, 6e-3, 8_000),  # disc
])
def test_face_dominated_parts(radius, length, n_flank):
    pts, axis, bottom = make_short_wide(int(radius * 1e3), radius=radius, length=length,
                                        n_flank=n_flank, n_top=60_000, n_table=40_000)
    fit = fit_cylinder(pts, 3)
    assert fit
    assert abs(fit.radius - radius) < 10e-6
    assert axis_error_deg(fit, axis) < 0.03
    lowest = bottom if canonical_axis(axis) @ axis > 0 else bottom + length * axis
    assert np.linalg.norm(fit.origin - lowest) < 0.1e-3


def test_face_points_count_only_on_a_face_normal_to_the_axis():
    # 8 000 flank points under a 47 000-point top face: explained when the face is normal to
    # the axis, not when it is tilted 10 deg (a cone, a chamfer, clutter): then the flank is
    # 15 % of the points, under the 25 % asked for.
    ring, axis, bottom = make_short_wide(4, n_flank=8_000, n_top=0, n_table=0)
    e1 = np.cross(axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(axis, e1), axis])
    rng = np.random.default_rng(4)
    uv = rng.uniform(-50e-3, 50e-3, (60_000, 2))
    uv = uv[np.hypot(uv[:, 0], uv[:, 1]) < 49.5e-3]
    height = 12e-3 + rng.normal(0.0, 15e-6, len(uv))
    for tilt_deg, found in ((0.0, True), (10.0, False)):
        face = np.column_stack([uv, height + math.tan(math.radians(tilt_deg)) * uv[:, 0]])
        fit = fit_cylinder(np.concatenate([bottom + face @ basis, ring]), 4)
        assert bool(fit) is found
        if found:
            assert abs(fit.radius - 50e-3) < 10e-6
            assert axis_error_deg(fit, axis) < 0.02
            assert 0.1 < fit.inlier_count / fit.point_count < 0.2
            assert fit.warnings == []
        else:
            assert "explains only" in fit.reason


@pytest.mark.parametrize(("n", "m"), [(10, 50), (1000, 200), (5_000_000, 100_000)])
def test_subsample_is_the_sorted_distinct_draws(n, m):
    from damage_inspection.geometry.cylinder_search import subsample

    got = subsample(n, m, np.random.default_rng(3))
    draws = np.random.default_rng(3).integers(0, n, m) if n > m else np.arange(n)
    np.testing.assert_array_equal(got, np.unique(draws))


def test_float32_cloud_far_from_the_origin_fits_as_float64():
    # Real clouds are float32 and lie ~0.4 m from the arm's base: the all-points pass works
    # in float32 there, and must give the float64 answer to within its round-off.
    pts, _, _ = make_cylinder(6, n=60_000)
    pts32 = (pts + [0.39, 0.22, -0.09]).astype(np.float32)
    f32 = fit_cylinder(pts32, 6)
    f64 = fit_cylinder(pts32.astype(np.float64), 6)
    assert f32.radius == pytest.approx(f64.radius, abs=1e-12)  # same refinement (float64)
    np.testing.assert_allclose(f32.axis, f64.axis, atol=1e-12)
    np.testing.assert_allclose(f32.origin, f64.origin, atol=5e-8)
    assert abs(f32.inlier_count - f64.inlier_count) <= 2
    assert f32.length == pytest.approx(f64.length, abs=5e-8)
    assert f32.rms_residual == pytest.approx(f64.rms_residual, rel=1e-4)
    assert f32.form_error == pytest.approx(f64.form_error, abs=5e-8)


def test_refinement_jacobian_matches_finite_differences():
    from damage_inspection.geometry.cylinder_refine import CylinderModel

    rng = np.random.default_rng(0)
    theta, z = rng.uniform(0, 6, 5000), rng.uniform(0, 0.03, 5000)
    pts = np.stack([0.0125 * np.cos(theta), 0.0125 * np.sin(theta), z], axis=1)
    pts += rng.normal(0, 1e-5, pts.shape)
    axis = np.array([0.01, 0.02, 1.0]) / np.linalg.norm([0.01, 0.02, 1.0])
    model = CylinderModel(pts, np.array([1e-4, -2e-4, 0.0]), axis, 0.0124)
    x = np.array([0.003, -0.002, 0.01, 0.005, 1.01])
    jac = model.jac(x)
    numeric = np.empty_like(jac)
    for k in range(5):
        step = np.zeros(5)
        step[k] = 1e-7
        numeric[:, k] = (model.fun(x + step) - model.fun(x - step)) / 2e-7
    np.testing.assert_allclose(jac, numeric, atol=1e-7)


@pytest.mark.parametrize(("n", "max_points", "step"), [(10, 200, 1), (1000, 200, 5),
                                                       (1001, 200, 6), (7, 1, 7)])
def test_fit_sample_is_an_even_stride_view(n, max_points, step):
    pts = np.arange(3 * n, dtype=np.float32).reshape(n, 3)
    sample = fit_sample(pts, max_points)
    assert sample.shape[0] <= max_points
    np.testing.assert_array_equal(sample, pts[::step])
    assert np.shares_memory(sample, pts)
    with pytest.raises(ValueError, match="max_points"):
        fit_sample(pts, 0)


def test_axis_from_a_stride_and_completion_on_all_points():
    pts, axis, bottom = make_cylinder(3, n=200_000, arc_deg=200.0)
    full = fit_cylinder(pts, 1)
    estimate = estimate_cylinder(fit_sample(pts, 20_000), 1)
    assert estimate
    fit = finish_cylinder(estimate, pts)
    # A tenth of the points finds the same axis and radius to well inside the noise ...
    assert abs(fit.radius - full.radius) < 1e-6
    assert axis_error_deg(fit, canonical_axis(full.axis)) < 0.01
    # ... and the completion over every point gives the whole scan's extent and counts.
    assert abs(fit.length - full.length) < 2e-6
    assert abs(fit.inlier_count - full.inlier_count) < 0.002 * full.point_count
    assert fit.point_count == pts.shape[0] and fit.inlier_mask.shape == (pts.shape[0],)
    z, _, _ = fit.frame.to_cylindrical(pts[fit.inlier_mask])
    assert abs(z.min()) < 1e-9 and abs(z.max() - fit.length) < 1e-9
    # fit_cylinder is exactly the two steps on the same points.
    again = finish_cylinder(estimate_cylinder(pts, 1), pts)
    assert again.radius == full.radius and again.length == full.length
    np.testing.assert_array_equal(again.origin, full.origin)


def test_completion_checks_every_point_not_only_the_stride():
    # The axis estimate of a part, completed on a cloud where the part is a small share (a
    # scan dominated by clutter): the share check over every point refuses it.
    pts, _, _ = make_cylinder(4, n=20_000, dent_depth=0.0, outlier_fraction=0.0)
    estimate = estimate_cylinder(pts, 0)
    assert estimate
    clutter = np.random.default_rng(4).uniform(-0.3, 0.3, (200_000, 3))
    fit = finish_cylinder(estimate, np.concatenate([pts, clutter]))
    assert not fit and "explains only" in fit.reason
    assert not finish_cylinder(estimate, np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="min_arc"):
        finish_cylinder(estimate, pts, min_arc=0.0)
    with pytest.raises(ValueError, match="shape"):
        finish_cylinder(estimate, pts[:, :2])



def test_completion_from_the_callers_cylindrical_coordinates_is_the_same():
    pts, _, _ = make_cylinder(5, n=100_000, arc_deg=200.0)
    pts = pts.astype(np.float32)
    pts[::997] = np.nan  # NaN rows: no inliers either way
    estimate = estimate_cylinder(fit_sample(pts, 20_000), 1)
    own = finish_cylinder(estimate, pts)
    z, ang, rho = PartFrame(estimate.centre, estimate.axis).to_cylindrical(pts, dtype=None)
    given = finish_cylinder(estimate, pts, cylindrical=(z, ang, rho))
    for name in ("radius", "length", "rms_residual", "form_error", "inlier_count",
                 "point_count", "arc_coverage"):
        assert getattr(given, name) == pytest.approx(getattr(own, name), rel=1e-9), name
    np.testing.assert_allclose(given.origin, own.origin, atol=1e-12)
    np.testing.assert_array_equal(given.inlier_mask, own.inlier_mask)
    with pytest.raises(ValueError, match="cylindrical"):
        finish_cylinder(estimate, pts, cylindrical=(z[1:], ang[1:], rho[1:]))


def test_axis_from_the_uncleaned_stride_completed_on_the_cleaned_points():
    # The fitter sees the scan before its whole-scan cleaning: table and clutter included.
    rng = np.random.default_rng(6)
    part, axis, bottom = make_cylinder(6, n=150_000, arc_deg=200.0, outlier_fraction=0.0)
    normal = axis
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    st = rng.uniform(-0.04, 0.04, (120_000, 2))
    table = bottom + st[:, :1] * u + st[:, 1:] * v - 3e-4 * normal
    clutter = bottom + rng.uniform(-0.03, 0.03, (3_000, 3))
    raw = np.concatenate([part, table, clutter])[rng.permutation(273_000)]
    estimate = estimate_cylinder(fit_sample(raw, 60_000), 2)
    assert estimate
    fit = finish_cylinder(estimate, part)
    clean = fit_cylinder(part, 2)
    assert abs(fit.radius - 12.5e-3) < 5e-6 and abs(fit.radius - clean.radius) < 2e-6
    assert axis_error_deg(fit, axis) < 0.02
    assert abs(fit.length - clean.length) < 5e-6
