"""Range outlines for the markers: a range's angular span, a full turn included."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.core.metrics import angle_span
from damage_inspection.core.report import DamageRange, PartEstimate
from damage_inspection.ros.marker_geometry import (
    part_frame,
    part_transform,
    range_label_point,
    range_outline,
)

PART = PartEstimate(shape="cylinder", radius=0.01, length=0.03, axis_origin=(0.0, 0.0, 0.0),
                    axis_direction=(0.0, 0.0, 1.0))


def _range(a0: float, a1: float) -> DamageRange:
    return DamageRange(z_start=0.005, z_end=0.007, angle_start=a0, angle_end=a1)


@pytest.mark.parametrize(("a0", "a1", "span"), [
    (0.2, 0.5, 0.3), (6.0, 0.3, 0.3 + 2 * math.pi - 6.0), (0.0, 2 * math.pi, 2 * math.pi)])
def test_the_span_of_a_range_wraps_and_a_full_turn_is_a_full_turn(a0, a1, span) -> None:
    rng = _range(a0, a1)
    assert angle_span(rng.angle_start, rng.angle_end) == pytest.approx(span)


def test_the_outline_of_a_full_turn_goes_all_round() -> None:
    outline = range_outline(PART, _range(0.0, 2 * math.pi), samples=9)
    lower = outline[:9]
    angles = np.unwrap(np.arctan2(lower[:, 1], lower[:, 0]))
    assert angles[-1] - angles[0] == pytest.approx(2 * math.pi)
    np.testing.assert_allclose(np.hypot(lower[:, 0], lower[:, 1]), 0.01 + 2e-4)
    assert np.allclose(lower[:, 2], 0.005) and np.allclose(outline[9:18, 2], 0.007)
    np.testing.assert_allclose(outline[0], outline[-1])  # closed


def test_the_label_sits_at_the_middle_of_a_wrapping_range() -> None:
    p = range_label_point(PART, _range(6.0, 0.3))
    mid = (6.0 + 0.5 * (0.3 + 2 * math.pi - 6.0)) % (2 * math.pi)
    assert math.atan2(p[1], p[0]) % (2 * math.pi) == pytest.approx(mid)
    assert p[2] == pytest.approx(0.006)


@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (0.3, -0.2, 0.93), (1.0, 0.0, 0.0)])
def test_the_part_transform_carries_part_coordinates_into_the_measurement_frame(axis) -> None:
    from scipy.spatial.transform import Rotation

    part = PartEstimate(shape="cylinder", axis_origin=(0.4, -0.1, 0.05),
                        axis_direction=tuple(np.asarray(axis) / np.linalg.norm(axis)),
                        radius=0.0125, length=0.03)
    translation, quaternion = part_transform(part)
    assert np.linalg.norm(quaternion) == pytest.approx(1.0)
    rotation = Rotation.from_quat(quaternion)
    frame = part_frame(part)
    # A point 5 mm up the axis at angle 30 deg on the surface, both ways.
    z, ang, rho = 0.005, math.radians(30.0), part.radius
    local = np.array([rho * math.cos(ang), rho * math.sin(ang), z])
    expected = frame.from_cylindrical(np.array([z]), np.array([ang]), np.array([rho]))[0]
    np.testing.assert_allclose(rotation.apply(local) + translation, expected, atol=1e-12)
    np.testing.assert_allclose(rotation.apply([0.0, 0.0, 1.0]), frame.axis, atol=1e-12)
