"""Tests for wavelets: fine-scale CWT energy and per-slice features."""

from __future__ import annotations

import math

import numpy as np
import pytest
import pywt

from damage_inspection.slicing import DeviationMap
from damage_inspection.wavelets import (
    FEATURE_NAMES,
    fine_scale_energy,
    noise_energy,
    scales,
    slice_features,
)


def _map(residual: np.ndarray, sigma: float) -> DeviationMap:
    """A DeviationMap around given deviations (every finite bin observed by one point)."""
    n_slices, n_ang = residual.shape
    finite = np.isfinite(residual)
    return DeviationMap(
        deviation=residual.astype(np.float32), counts=finite.astype(np.int32),
        observed=finite, z_edges=np.arange(n_slices + 1) * 5e-5, angle_bins=n_ang,
        slice_pitch=5e-5, radius=0.0125, noise_sigma=sigma,
        coverage=float(finite.mean()) if finite.size else 0.0,
        map_sigma=sigma)


@pytest.mark.parametrize("periodic", [True, False])
def test_energy_equals_pywt_cwt_in_the_interior(periodic):
    rng = np.random.default_rng(0)
    x = rng.standard_normal((4, 400))
    ref, _ = pywt.cwt(x, scales(20), "mexh", method="fft", axis=1)
    ref_energy = np.abs(ref).sum(axis=0)
    e = fine_scale_energy(x, axis=1, smooth=1, periodic=periodic)
    assert e.shape == x.shape and e.dtype == np.float32
    inner = slice(40, -40)
    assert np.max(np.abs(e[:, inner] - ref_energy[:, inner])) < 1e-4 * ref_energy.mean()
    # Columns give the same as rows of the transpose.
    e_t = fine_scale_energy(x.T, axis=0, smooth=1, periodic=periodic)
    assert np.allclose(e_t.T, e, atol=1e-4)


def test_white_noise_energy_is_normalised():
    rng = np.random.default_rng(1)
    for sigma in (1e-6, 3e-5):
        e = fine_scale_energy(rng.normal(0, sigma, (200, 720)), axis=1)
        assert e.mean() / (sigma * noise_energy(20)) == pytest.approx(1.0, abs=0.05)


def test_constant_and_linear_profiles_give_no_energy():
    ramp = np.linspace(0.0, 1e-4, 500)[None, :] + np.array([[0.0], [5e-3]])
    e = fine_scale_energy(ramp, axis=1, periodic=False)
    assert e.max() < 1e-3 * 1e-4  # float32 round-off only
    flat = np.full((3, 360), 2e-4)
    assert fine_scale_energy(flat, axis=1).max() < 1e-9


def test_energy_is_localised_at_the_damage():
    x = np.zeros((2, 720))
    x[:, 300:306] = -1e-4  # a narrow dent in both rows
    x[1, 0:4] = -1e-4  # and one across the seam in the second row
    x[1, 716:] = -1e-4
    e = fine_scale_energy(x, axis=1)
    assert abs(int(np.argmax(e[0])) - 303) <= 6
    assert e[0, 100] < 1e-3 * e[0].max()
    assert e[1, 0] > 0.3 * e[1].max()  # periodic: the seam sees the dent


def test_nan_samples_get_no_energy_and_do_not_make_any():
    x = np.zeros((3, 360))
    x[:, 100:160] = np.nan  # unseen sector in an otherwise perfect slice
    e = fine_scale_energy(x, axis=1)
    assert (e[:, 100:160] == 0).all()
    assert e.max() < 1e-12
    x2 = np.full((2, 50), np.nan)
    assert (fine_scale_energy(x2, axis=1) == 0).all()


@pytest.mark.parametrize("shape", [(0, 360), (5, 1), (1, 3), (3, 17)])
def test_tiny_shapes(shape):
    x = np.random.default_rng(2).normal(0, 1e-5, shape)
    for axis in (0, 1):
        for periodic in (True, False):
            e = fine_scale_energy(x, axis=axis, periodic=periodic)
            assert e.shape == shape
            assert np.isfinite(e).all() and (e >= 0).all()


@pytest.mark.parametrize("kwargs", [{"axis": 2}, {"n_scales": 0}, {"smooth": 0},
                                    {"n_scales": 2.5}])
def test_invalid_parameters_raise(kwargs):
    with pytest.raises(ValueError):
        fine_scale_energy(np.zeros((2, 10)), **kwargs)
    with pytest.raises(ValueError):
        fine_scale_energy(np.zeros(10))


def _damaged_map(sigma: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(0.0, sigma, (300, 720))
    zz, aa = np.mgrid[0:300, 0:720]
    u = 1.0 - ((zz - 150) / 20.0) ** 2 - ((aa - 400) / 25.0) ** 2
    d -= 3e-4 * np.sqrt(np.clip(u, 0.0, None))
    d[:, 600:650] = np.nan
    return d


def test_slice_features_separate_damaged_slices():
    f = slice_features(_map(_damaged_map(1e-5, 3), 1e-5))
    assert f.shape == (300, len(FEATURE_NAMES)) and f.dtype == np.float32
    col = {name: i for i, name in enumerate(FEATURE_NAMES)}
    good, bad = f[:100], f[140:160]
    for name in ("max_abs_dev", "frac_over_6sigma"):
        assert bad[:, col[name]].min() > 3 * good[:, col[name]].max(), name
    # A broad smooth dent has little energy at the finest scales, but still well above noise.
    for name in ("row_energy_max", "col_energy_max"):
        assert bad[:, col[name]].min() > 1.5 * good[:, col[name]].max(), name
    assert bad[:, col["min_dev"]].max() < -10
    assert good[:, col["robust_std"]].mean() == pytest.approx(1.0, abs=0.15)
    assert good[:, col["row_energy_mean"]].mean() == pytest.approx(1.0, abs=0.15)
    assert f[:, col["coverage"]] == pytest.approx(np.full(300, 670 / 720))


def test_slice_features_are_noise_invariant():
    rng = np.random.default_rng(4)
    a = slice_features(_map(rng.normal(0, 5e-6, (200, 360)), 5e-6))
    b = slice_features(_map(rng.normal(0, 5e-5, (200, 360)), 5e-5))
    assert np.allclose(a.mean(axis=0), b.mean(axis=0), rtol=0.1, atol=0.02)


def test_slice_features_of_empty_and_unseen_maps():
    assert slice_features(_map(np.zeros((0, 360)), 1e-5)).shape == (0, len(FEATURE_NAMES))
    f = slice_features(_map(np.full((4, 360), np.nan), math.nan))
    assert (f == 0).all()
