"""Seating the origin on the table and keeping end faces out of the slices."""

from __future__ import annotations

import numpy as np
import pytest

from damage_inspection.geometry.end_faces import end_face_mask, seat_on_table


def test_origin_moves_down_onto_the_table_when_the_part_stands_on_it() -> None:
    axis = np.array([0.0, 0.0, 1.0])
    origin, length, seated = seat_on_table(
        np.array([0.01, 0.02, 3e-4]), axis, 0.0347, np.array([0.0, 0.0, 1.0]), 0.0, 1e-3)
    assert seated
    np.testing.assert_allclose(origin, [0.01, 0.02, 0.0], atol=1e-12)
    assert length == pytest.approx(0.035)


@pytest.mark.parametrize(
    ("normal", "offset", "why"),
    [
        ((np.sin(0.2), 0.0, np.cos(0.2)), 0.0, "tilted 11 degrees: not standing on it"),
        ((0.0, 0.0, 1.0), -5e-3, "5 mm below: on a fixture, not on the table"),
        ((0.0, 0.0, 1.0), 1e-3, "above the lowest point"),
    ],
)
def test_origin_stays_when_the_part_does_not_stand_on_the_table(normal, offset, why) -> None:
    origin = np.array([0.0, 0.0, 3e-4])
    got, length, seated = seat_on_table(origin, np.array([0.0, 0.0, 1.0]), 0.03,
                                        np.array(normal), offset, 1e-3)
    assert not seated, why
    np.testing.assert_allclose(got, origin)
    assert length == 0.03


def test_top_face_points_are_found_and_its_slab_left_out() -> None:
    rng = np.random.default_rng(0)
    radius, length, noise = 0.0125, 0.035, 1.4e-5
    n_side, n_cap = 20000, 5000
    z_side = rng.uniform(0, length, n_side)
    rho_side = radius + rng.normal(0, noise, n_side)
    rho_cap = radius * np.sqrt(rng.uniform(0, 1, n_cap))
    z_cap = length + rng.normal(0, noise, n_cap)
    z = np.concatenate([z_side, z_cap])
    rho = np.concatenate([rho_side, rho_cap])
    mask, counts, (lo, hi) = end_face_mask(z, rho, radius, noise)
    assert counts["bottom_face"] == 0
    assert counts["top_face"] > 0.9 * n_cap
    assert not mask[:n_side][rho_side > radius - 3 * noise].any()  # side wall kept
    assert length - 2e-4 < hi < length
    assert lo == pytest.approx(z.min())


def test_no_face_on_an_open_tube() -> None:
    rng = np.random.default_rng(1)
    z = rng.uniform(0, 0.02, 5000)
    rho = 0.01 + rng.normal(0, 1e-5, 5000)
    mask, counts, (lo, hi) = end_face_mask(z, rho, 0.01, 1e-5)
    assert not mask.any() and counts == {"top_face": 0, "bottom_face": 0}
    assert (lo, hi) == (z.min(), z.max())


def _part_on_a_ring_of_table(rng, ring_points: int, tilt_deg: float = 0.0) -> np.ndarray:
    """Half the flank of a cylinder (R 20 mm, 15 mm tall) standing at the origin, a narrow ring
    of table around its foot (R 20.5-26 mm; tilted by ``tilt_deg`` about x), 20 um noise."""
    a = rng.uniform(0, np.pi, 60_000)
    z = rng.uniform(0, 0.015, a.size)
    flank = np.column_stack([0.02 * np.cos(a), 0.02 * np.sin(a), z])
    r = rng.uniform(0.0205, 0.026, ring_points)
    b = rng.uniform(0, np.pi, ring_points)
    ring = np.column_stack([r * np.cos(b), r * np.sin(b), np.zeros(ring_points)])
    t = np.radians(tilt_deg)
    ring = ring @ np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]]).T
    pts = np.vstack([flank, ring])
    return pts + rng.normal(0, 2e-5, pts.shape)


def test_a_narrow_ring_of_table_is_found_from_the_axis_and_left_out() -> None:
    from damage_inspection.pipeline import TABLE_FROM_AXIS, DetectParams, fit_stage, seat_stage

    pts = _part_on_a_ring_of_table(np.random.default_rng(0), 600)
    fit, (z, _ang, rho) = seat_stage(fit_stage(pts, DetectParams()), pts, DetectParams())
    assert fit.radius == pytest.approx(0.02, abs=2e-5)
    (said,) = [w for w in fit.warnings if w.startswith(TABLE_FROM_AXIS.split("(")[0])]
    import re

    assert 570 <= int(re.search(r"\((\d+) points", said).group(1)) <= 600
    ring = np.arange(60_000, pts.shape[0])
    assert np.isnan(z[ring]).mean() > 0.99  # the ring's points leave the slices
    assert np.isfinite(z[:60_000]).mean() > 0.97  # the flank's stay (but for its foot)
    assert abs(float(fit.origin[2])) < 1e-4  # the origin seated on the table


@pytest.mark.parametrize(("ring_points", "tilt_deg"), [(0, 0.0), (40, 0.0), (600, 20.0)])
def test_no_table_from_the_axis_without_one_normal_to_it(ring_points, tilt_deg) -> None:
    from damage_inspection.pipeline import TABLE_FROM_AXIS, DetectParams, fit_stage, seat_stage

    pts = _part_on_a_ring_of_table(np.random.default_rng(1), ring_points, tilt_deg)
    fit, _ = seat_stage(fit_stage(pts, DetectParams()), pts, DetectParams())
    assert fit and not any(w.startswith(TABLE_FROM_AXIS.split("(")[0]) for w in fit.warnings)
