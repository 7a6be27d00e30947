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
