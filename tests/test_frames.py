"""The part frame (docs/CONTRACT.md, Part frame): axis sign, angle 0, handedness, origin."""

from __future__ import annotations

import numpy as np
import pytest

from damage_inspection.geometry.frames import PartFrame, angle_basis, canonical_axis


@pytest.mark.parametrize(
    ("direction", "expected"),
    [
        ((0, 0, -2), (0, 0, 1)),
        ((0.3, 0.1, -0.5), -np.array([0.3, 0.1, -0.5]) / np.linalg.norm([0.3, 0.1, -0.5])),
        ((-1, 0, 0), (1, 0, 0)),  # perpendicular to +z: signed by +x
        ((0, -1, 0), (0, 1, 0)),  # perpendicular to +z and +x: signed by +y
    ],
)
def test_axis_is_signed_towards_plus_z_then_plus_x(direction, expected) -> None:
    np.testing.assert_allclose(canonical_axis(direction), expected, atol=1e-12)


@pytest.mark.parametrize("bad", [(0, 0, 0), (np.nan, 0, 1), (np.inf, 0, 0)])
def test_degenerate_axis_is_refused(bad) -> None:
    with pytest.raises(ValueError, match="axis direction"):
        canonical_axis(bad)


def test_angle_zero_is_plus_x_projected_and_angles_are_right_handed() -> None:
    axis = canonical_axis((0.2, -0.1, 1.0))
    e1, e2 = angle_basis(axis)
    x = np.array([1.0, 0.0, 0.0])
    projected = x - (x @ axis) * axis
    np.testing.assert_allclose(e1, projected / np.linalg.norm(projected), atol=1e-12)
    np.testing.assert_allclose(np.cross(e1, e2), axis, atol=1e-12)  # right hand about the axis


def test_plus_y_is_used_when_plus_x_is_within_10_degrees_of_the_axis() -> None:
    tilt = np.deg2rad(8.0)
    axis = canonical_axis((np.cos(tilt), 0.0, np.sin(tilt)))
    e1, _ = angle_basis(axis)
    y = np.array([0.0, 1.0, 0.0])
    projected = y - (y @ axis) * axis
    np.testing.assert_allclose(e1, projected / np.linalg.norm(projected), atol=1e-12)


@pytest.mark.parametrize("n", [0, 1, 1000])
def test_cylindrical_round_trip_on_an_oblique_frame(n: int) -> None:
    rng = np.random.default_rng(3)
    frame = PartFrame(origin=(0.1, -0.2, 0.05), axis=(0.3, 0.4, 0.8))
    z = rng.uniform(0, 0.05, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    rho = rng.uniform(0.005, 0.06, n)
    points = frame.from_cylindrical(z, angle, rho)
    z2, angle2, rho2 = frame.to_cylindrical(points.astype(np.float64))
    np.testing.assert_allclose(z2, z, atol=1e-12)
    np.testing.assert_allclose(rho2, rho, atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (angle2 - angle))), 0.0, atol=1e-9)
    assert np.all((angle2 >= 0) & (angle2 < 2 * np.pi))


def test_counter_clockwise_looking_down_the_axis() -> None:
    frame = PartFrame(origin=(0, 0, 0), axis=(0, 0, 1))
    # +y is a quarter turn counter-clockwise from +x seen from +z looking down.
    _, angle, _ = frame.to_cylindrical(np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]))
    np.testing.assert_allclose(angle, [np.pi / 2, 3 * np.pi / 2])


def test_rebased_origin_is_at_the_lowest_axial_coordinate() -> None:
    frame = PartFrame(origin=(0, 0, 0), axis=(0, 0, 1))
    points = np.array([[1.0, 0, 0.3], [0, 1.0, 0.1], [0, -1, 0.7]])
    rebased = frame.rebased(points)
    np.testing.assert_allclose(rebased.origin, [0, 0, 0.1])
    z, _, _ = rebased.to_cylindrical(points)
    assert z.min() == pytest.approx(0.0)
    with pytest.raises(ValueError, match="no points"):
        frame.rebased(np.empty((0, 3)))


def test_float32_coordinates_agree_with_float64_to_nanometres() -> None:
    # A part 0.4 m from the arm's base, as in a real scan: the cloud itself is float32.
    rng = np.random.default_rng(5)
    frame = PartFrame(origin=(0.39, 0.22, -0.09), axis=(0.37, -0.12, 0.92))
    n = 200_000  # more than one chunk
    z = rng.uniform(0, 0.035, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    rho = 0.0125 + rng.normal(0, 2e-5, n)
    pts32 = frame.from_cylindrical(z, angle, rho).astype(np.float32)
    z64, a64, r64 = frame.to_cylindrical(pts32)
    z32, a32, r32 = frame.to_cylindrical(pts32, dtype=None)
    assert z32.dtype == a32.dtype == r32.dtype == np.float32
    assert z64.dtype == np.float64  # the default stays float64
    np.testing.assert_allclose(z32, z64, rtol=0, atol=2e-8)
    np.testing.assert_allclose(r32, r64, rtol=0, atol=2e-8)
    np.testing.assert_allclose(np.angle(np.exp(1j * (a32 - a64))), 0.0, atol=2e-6)
    assert np.all((a32 >= 0) & (a32 < 2 * np.pi))
    # No bias: the origin's rounding to float32 is compensated.
    assert abs(float(np.mean(r32.astype(np.float64) - r64))) < 1e-9
    z_only, none, rho_only = frame.to_cylindrical(pts32, dtype=None, angle=False)
    assert none is None
    np.testing.assert_array_equal(z_only, z32)
    np.testing.assert_array_equal(rho_only, r32)


def test_float64_input_stays_float64_with_dtype_none_and_bad_dtype_is_refused() -> None:
    frame = PartFrame(origin=(0, 0, 0), axis=(0, 0, 1))
    z, a, r = frame.to_cylindrical(np.array([[1.0, 0.0, 2.0]]), dtype=None)
    assert z.dtype == np.float64
    np.testing.assert_allclose([z[0], a[0], r[0]], [2.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="dtype"):
        frame.to_cylindrical(np.zeros((2, 3)), dtype=np.int32)
