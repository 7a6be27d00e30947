"""Damage shapes: deviation fields, exact supports, deepest deviations, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.core import report
from damage_inspection.sim import damage_shapes as ds

R = 12.5e-3
L = 35e-3

SHAPES = {
    "dent": ds.Dent(17e-3, 1.0, width=4e-3, height=3e-3, depth=8e-4),
    "bump": ds.Bump(10e-3, 2.0, width=2e-3, height=2.5e-3, depth=3e-4),
    "gouge_u": ds.Gouge(20e-3, 3.0, length=8e-3, width=1e-3, depth=2e-4, direction=0.6),
    "groove_v": ds.Gouge(20e-3, 4.0, length=6e-3, width=8e-4, depth=1e-4, direction=1.4,
                         profile="V"),
    "scratch": ds.Scratch(15e-3, 5.0, direction=0.3),
    "flat": ds.Flat(30e-3, 5.5, height=2e-3, distance=12e-3),
    "pits": ds.PitCluster(6e-3, 0.5, width=3e-3, height=2e-3, count=6, seed=4),
}


def _grid(shape: ds.DamageShape, n: int = 801, pad: float = 0.0):
    """Fine (z, angle) grid over the support, optionally padded by ``pad`` metres."""
    s_min, s_max, z_min, z_max = shape._local_box(R)
    s = np.linspace(s_min - pad, s_max + pad, n)
    z = np.linspace(z_min - pad, z_max + pad, n)
    ss, zz = np.meshgrid(s, z, indexing="ij")
    return (shape.z_center + zz).ravel(), (shape.angle_center + ss / R).ravel()


def _deepest_points(shape: ds.DamageShape):
    """Points where the field is deepest by construction."""
    if isinstance(shape, ds.PitCluster):
        p = shape.pits()
        k = int(np.argmax(p[:, 3]))
        return np.array([shape.z_center + p[k, 1]]), np.array([shape.angle_center + p[k, 0] / R])
    return np.array([shape.z_center]), np.array([shape.angle_center])


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_max_deviation_equals_max_depth(name: str) -> None:
    shape = SHAPES[name]
    shape.validate(R, L)
    z, a = _grid(shape)
    d = shape.deviation(z, a, R)
    zc, ac = _deepest_points(shape)
    peak = np.abs(shape.deviation(zc, ac, R))
    assert peak[0] == pytest.approx(shape.max_depth(R), rel=1e-9)
    assert np.max(np.abs(d)) <= shape.max_depth(R) * (1 + 1e-9)
    assert np.max(np.abs(d)) >= 0.97 * shape.max_depth(R)
    sign = -1 if shape.kind == report.DENT else 1
    assert np.all(sign * d >= 0.0)


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_support_is_exact(name: str) -> None:
    shape = SHAPES[name]
    z, a = _grid(shape, n=1201, pad=1e-3)
    d = shape.deviation(z, a, R)
    z0, z1, a0, a1 = shape.support(R)
    s = (np.mod(a - shape.angle_center + np.pi, 2 * np.pi) - np.pi) * R
    s_min = (np.mod(a0 - shape.angle_center + np.pi, 2 * np.pi) - np.pi) * R
    s_max = (np.mod(a1 - shape.angle_center + np.pi, 2 * np.pi) - np.pi) * R
    outside = (z < z0) | (z > z1) | (s < s_min) | (s > s_max)
    assert np.all(d[outside] == 0.0)
    hit = d != 0.0
    # Tight: the non-zero region reaches within two grid cells of every side of the box.
    cell_z = (z1 - z0 + 2e-3) / 1200
    cell_s = (s_max - s_min + 2e-3) / 1200
    assert np.min(z[hit]) - z0 < 2.5 * cell_z and z1 - np.max(z[hit]) < 2.5 * cell_z
    assert np.min(s[hit]) - s_min < 2.5 * cell_s and s_max - np.max(s[hit]) < 2.5 * cell_s


def test_wrap_through_zero() -> None:
    shape = ds.Dent(10e-3, 0.05, width=4e-3, height=2e-3, depth=1e-4)
    z0, z1, a0, a1 = shape.support(R)
    assert a1 < a0  # wraps through 0
    assert a0 == pytest.approx(2 * math.pi + 0.05 - 2e-3 / R)
    assert a1 == pytest.approx(0.05 + 2e-3 / R)
    d = shape.deviation(np.full(3, 10e-3), np.array([2 * math.pi - 0.05, 0.0, 0.1]), R)
    assert np.all(d < 0)
    truth = shape.truth(R, damage_id=3)
    assert truth.angle_end < truth.angle_start and truth.id == 3


def test_truth_area_volume_dent_and_flat() -> None:
    # A dent on a large radius is nearly a spherical cap: V = pi h (3 a^2 + h^2) / 6.
    big = 1.0
    a, h = 2e-3, 5e-4
    dent = ds.Dent(0.05, 1.0, width=2 * a, height=2 * a, depth=h)
    t = dent.truth(big)
    assert t.volume == pytest.approx(math.pi * h * (3 * a * a + h * h) / 6, rel=1e-2)
    assert t.area == pytest.approx(math.pi * a * a, rel=1e-2)
    assert t.kind == report.DENT and t.shape == "dent" and t.max_depth == h
    # A flat removes a circular segment over its height.
    flat = SHAPES["flat"]
    hh = flat.distance
    seg = R * R * math.acos(hh / R) - hh * math.sqrt(R * R - hh * hh)
    tf = flat.truth(R)
    assert tf.volume == pytest.approx(seg * flat.height, rel=1e-3)
    assert tf.max_depth == pytest.approx(R - hh)
    assert tf.angle_end - tf.angle_start == pytest.approx(2 * math.acos(hh / R))
    # The flat's surface is the plane: rho cos(dtheta) = distance.
    ang = flat.angle_center + np.linspace(-0.2, 0.2, 51)
    rho = R + flat.deviation(np.full(51, flat.z_center), ang, R)
    assert np.allclose(rho * np.cos(ang - flat.angle_center), hh, atol=1e-12)


def test_truth_slices() -> None:
    t = ds.Dent(10e-3, 1.0, width=1e-3, height=1e-3, depth=1e-4).truth(R, slice_pitch=5e-5,
                                                                       slice_count=700)
    assert (t.slice_start, t.slice_end) == (190, 209)
    assert t.z_start == pytest.approx(9.5e-3) and t.z_end == pytest.approx(10.5e-3)


def test_bump_is_positive_dent_negative() -> None:
    z, a = np.array([10e-3]), np.array([2.0])
    assert SHAPES["bump"].deviation(z, a, R)[0] == pytest.approx(3e-4)
    assert SHAPES["bump"].kind == report.BUMP
    assert SHAPES["dent"].kind == report.DENT


def test_gouge_profiles() -> None:
    u = ds.Gouge(20e-3, 3.0, length=4e-3, width=1e-3, depth=2e-4, direction=0.0)
    v = ds.Gouge(20e-3, 3.0, length=4e-3, width=1e-3, depth=2e-4, direction=0.0, profile="V")
    # Across the channel (axial offset 0.25 mm = half of the half width).
    z = np.array([20e-3 + 2.5e-4])
    a = np.array([3.0])
    assert u.deviation(z, a, R)[0] == pytest.approx(-2e-4 * math.sqrt(0.75))
    assert v.deviation(z, a, R)[0] == pytest.approx(-1e-4)
    # Along the channel the depth is constant until the rounded end.
    along = 3.0 + np.linspace(-1.9e-3, 1.9e-3, 9) / R
    assert np.allclose(u.deviation(np.full(9, 20e-3), along, R), -2e-4)


def test_combination_largest_magnitude() -> None:
    dent = ds.Dent(10e-3, 1.0, width=4e-3, height=4e-3, depth=3e-4)
    bump = ds.Bump(10e-3, 1.0, width=2e-3, height=2e-3, depth=1e-4)
    z, a = np.array([10e-3, 10e-3]), np.array([1.0, 1.0 + 1.5e-3 / R])
    d = ds.combined_deviation([dent, bump], z, a, R)
    assert d[0] == pytest.approx(-3e-4)  # the dent is larger at its centre
    assert np.all(ds.combined_deviation([], z, a, R) == 0.0)


def test_pit_cluster_seeded() -> None:
    a = ds.PitCluster(6e-3, 0.5, seed=1).pits()
    b = ds.PitCluster(6e-3, 0.5, seed=1).pits()
    c = ds.PitCluster(6e-3, 0.5, seed=2).pits()
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.shape == (8, 4)


def test_make_damage() -> None:
    shape = ds.make_damage("groove", z_center=5e-3, angle_center=1.0, profile="V")
    assert isinstance(shape, ds.Gouge) and shape.profile == "V"
    with pytest.raises(ValueError, match="kind must be one of"):
        ds.make_damage("crater", z_center=0.0, angle_center=0.0)


@pytest.mark.parametrize(
    ("shape", "match"),
    [
        (ds.Dent(1e-3, 0.0, width=4e-3, height=4e-3, depth=1e-4), "outside the part"),
        (ds.Dent(34.9e-3, 0.0, width=1e-3, height=1e-3, depth=1e-4), "outside the part"),
        (ds.Dent(10e-3, 0.0, width=4e-3, height=4e-3, depth=13e-3), "must be < the radius"),
        (ds.Dent(10e-3, 0.0, width=-1e-3, height=4e-3, depth=1e-4), "width must be"),
        (ds.Dent(10e-3, 0.0, width=1e-3, height=1e-3, depth=0.0), "depth must be"),
        (ds.Dent(10e-3, 0.0, width=90e-3, height=1e-3, depth=1e-4), "angular extent"),
        (ds.Flat(10e-3, 0.0, height=1e-3, distance=12.5e-3), "plane distance"),
        (ds.Flat(10e-3, 0.0, height=1e-3, distance=20e-3), "plane distance"),
        (ds.Flat(10e-3, 0.0, height=1e-3, distance=0.0), "plane distance"),
        (ds.Gouge(10e-3, 0.0, profile="W"), "profile"),
        (ds.Gouge(10e-3, 0.0, length=40e-3, direction=math.pi / 2), "outside the part"),
        (ds.PitCluster(10e-3, 0.0, count=0), "count"),
        (ds.PitCluster(10e-3, 0.0, pit_diameter=(5e-3, 6e-3)), "pit_diameter"),
        (ds.Dent(float("nan"), 0.0), "z_center"),
    ],
)
def test_refusals(shape: ds.DamageShape, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        shape.validate(R, L)


@pytest.mark.parametrize(("radius", "length"), [(0.0, L), (-1.0, L), (R, 0.0)])
def test_refuses_bad_part(radius: float, length: float) -> None:
    with pytest.raises(ValueError, match="must be a finite number > 0"):
        SHAPES["dent"].validate(radius, length)
