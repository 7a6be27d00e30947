"""Tests for wavelets: fine-scale CWT energy and per-slice features."""

from __future__ import annotations

import math

import numpy as np
import pytest
import pywt

from damage_inspection.detect.wavelets import (
    FEATURE_NAMES,
    fine_scale_energy,
    noise_energy,
    scales,
    slice_features,
)
from tests.synthetic_maps import map_from_residual

_map = map_from_residual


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


# --------------------------------------------------------------------------------------------
# Frozen copy of the pre-optimisation implementation (float64 filling, one zero-extended FFT
# size, full-map where/reductions): the optimised code must equal it to float32 round-off,
# because the LSTM classifier was trained on these features.


def _ref_fill_nan_lines(a: np.ndarray, periodic: bool) -> np.ndarray:
    finite = np.isfinite(a)
    if finite.all():
        return a
    m, n = a.shape
    big = 1 << 40
    if periodic:
        f2 = np.concatenate([finite, finite], axis=1)
        idx = np.arange(-n, n)
        prev = np.maximum.accumulate(np.where(f2, idx, -big), axis=1)[:, n:]
        idx = np.arange(0, 2 * n)
        nxt = np.minimum.accumulate(np.where(f2, idx, big)[:, ::-1], axis=1)[:, ::-1][:, :n]
    else:
        idx = np.arange(n)
        prev = np.maximum.accumulate(np.where(finite, idx, -big), axis=1)
        nxt = np.minimum.accumulate(np.where(finite, idx, big)[:, ::-1], axis=1)[:, ::-1]
        prev = np.where(prev < 0, nxt, prev)
        nxt = np.where(nxt >= big, prev, nxt)
    ok = (prev > -big) & (nxt < big)
    rows = np.arange(m)[:, None]
    vp = np.where(ok, a[rows, np.where(ok, np.mod(prev, n), 0)], 0.0)
    vq = np.where(ok, a[rows, np.where(ok, np.mod(nxt, n), 0)], 0.0)
    pos = np.arange(n)[None, :]
    span = np.where(ok & (nxt != prev), nxt - prev, 1)
    t = np.where(nxt != prev, (pos - prev) / span, 0.0)
    return np.where(finite, a, np.where(ok, vp + t * (vq - vp), 0.0))


def _ref_energy(profiles, axis=1, n_scales=20, smooth=10, periodic=True):
    from scipy.fft import irfft, next_fast_len, rfft
    from scipy.ndimage import uniform_filter1d

    a = np.moveaxis(np.asarray(profiles, dtype=np.float64), axis, -1)
    m, n = a.shape
    if a.size == 0:
        return np.zeros(np.moveaxis(a, -1, axis).shape, np.float32)
    valid = np.isfinite(a)
    x = _ref_fill_nan_lines(a, periodic)
    sc = scales(n_scales)
    h = int(math.ceil(8.0 * sc[-1])) + 2
    delta = np.zeros(4 * h + 1)
    delta[2 * h] = 1.0
    taps = pywt.cwt(delta, sc, "mexh", method="conv")[0][:, h:3 * h + 1]
    if periodic:
        reps = -(-(2 * h + 1) // n)
        n_fft, pad = n * reps, 0
    else:
        pad = min(h, n - 1)
        n_fft = next_fast_len(n + 2 * pad + 2 * h, real=True)
    kern = np.zeros((n_scales, n_fft))
    kern[:, np.mod(np.arange(-h, h + 1), n_fft)] = taps
    kf = rfft(kern, axis=-1).astype(np.complex64)
    xb = x.astype(np.float32)
    if periodic and reps > 1:
        xb = np.tile(xb, (1, reps))
    elif pad:
        xb = np.pad(xb, ((0, 0), (pad, pad)), mode="reflect", reflect_type="odd")
    xf = rfft(xb, n=n_fft, axis=-1)
    energy = np.zeros((m, n), np.float32)
    for kfs in kf:
        energy += np.abs(irfft(xf * kfs, n=n_fft, axis=-1)[:, pad:pad + n])
    if smooth > 1:
        mode = "wrap" if periodic else "nearest"
        wsum = uniform_filter1d(valid.astype(np.float32), smooth, axis=-1, mode=mode)
        esum = uniform_filter1d(np.where(valid, energy, 0.0).astype(np.float32), smooth,
                                axis=-1, mode=mode)
        with np.errstate(invalid="ignore", divide="ignore"):
            energy = np.where(wsum > 1e-6, esum / wsum, 0.0).astype(np.float32)
    energy[~valid] = 0.0
    return np.moveaxis(energy, -1, axis)


def _ref_row_stat(values, valid, fn):
    count = valid.sum(axis=1)
    if fn == "max":
        out = np.where(valid, values, -np.inf).max(axis=1, initial=-np.inf)
    elif fn == "min":
        out = np.where(valid, values, np.inf).min(axis=1, initial=np.inf)
    else:
        out = np.where(valid, values, 0.0).sum(axis=1) / np.maximum(count, 1)
    return np.where(count > 0, out, 0.0)


def _ref_row_median(values, count):
    srt = np.sort(values, axis=1)
    rows = np.arange(values.shape[0])
    lo = srt[rows, np.maximum(count - 1, 0) // 2]
    hi = srt[rows, np.minimum(count // 2, values.shape[1] - 1)]
    return np.where(count > 0, 0.5 * (lo + hi), 0.0)


def _ref_slice_features(dmap, n_scales=20, smooth=10):
    n_slices, n_ang = dmap.deviation.shape
    out = np.zeros((n_slices, len(FEATURE_NAMES)), np.float32)
    if n_slices == 0:
        return out
    sigma = dmap.map_sigma if math.isfinite(dmap.map_sigma) and dmap.map_sigma > 0 else (
        dmap.noise_sigma if math.isfinite(dmap.noise_sigma) and dmap.noise_sigma > 0 else 1e-6)
    r = dmap.residual.astype(np.float64) / sigma
    valid = np.isfinite(r)
    rz = np.where(valid, r, 0.0)
    count = valid.sum(axis=1)
    out[:, 0] = _ref_row_stat(np.abs(rz), valid, "max")
    out[:, 1] = _ref_row_stat(rz, valid, "min")
    out[:, 2] = _ref_row_stat(rz, valid, "max")
    out[:, 3] = 1.4826 * _ref_row_median(np.abs(r - _ref_row_median(r, count)[:, None]), count)
    denom = np.maximum(count, 1)
    out[:, 4] = (valid & (np.abs(rz) > 3.0)).sum(axis=1) / denom
    out[:, 5] = (valid & (np.abs(rz) > 6.0)).sum(axis=1) / denom
    norm = noise_energy(n_scales)
    e_row = _ref_energy(r, 1, n_scales, smooth, periodic=True) / norm
    e_col = _ref_energy(r, 0, n_scales, smooth, periodic=False) / norm
    out[:, 6] = _ref_row_stat(e_row, valid, "max")
    out[:, 7] = _ref_row_stat(e_row, valid, "mean")
    out[:, 8] = _ref_row_stat(e_col, valid, "max")
    out[:, 9] = _ref_row_stat(e_col, valid, "mean")
    out[:, 10] = count / n_ang
    out[:, 11] = dmap.observed.sum(axis=1) / n_ang
    return out


def _holey_map(shape: tuple[int, int], seed: int) -> np.ndarray:
    """Noise + a dent + a scratch, with every kind of hole: seam-crossing runs, runs at the
    ends of rows and columns, isolated NaN, an all-NaN slice and an all-NaN column."""
    rng = np.random.default_rng(seed)
    m, n = shape
    d = rng.normal(0.0, 1e-5, shape)
    zz, aa = np.mgrid[0:m, 0:n]
    u = 1.0 - ((zz - m / 2) / max(m / 8, 1)) ** 2 - ((aa - n / 3) / max(n / 20, 1)) ** 2
    d -= 2e-4 * np.sqrt(np.clip(u, 0.0, None))
    d[:, (2 * n) // 3] += 8e-5  # a scratch along z
    d += 3e-5 * np.sin(2 * np.pi * aa / n)  # a smooth misfit
    d[rng.random(shape) < 0.02] = np.nan
    d[: m // 3, n - n // 10:] = np.nan  # crosses the seam with the next line
    d[: m // 3, : n // 12] = np.nan
    d[m // 2: m // 2 + 3, n // 2: n // 2 + n // 5] = np.nan  # unseen patch
    d[: max(m // 20, 1), n // 4] = np.nan  # a run at the start of a column
    d[m - max(m // 20, 1):, n // 5] = np.nan  # and at its end
    d[m - 2] = np.nan  # an all-NaN slice
    d[:, n // 7] = np.nan  # an all-NaN column
    return d


def _rel_err(new: np.ndarray, ref: np.ndarray) -> float:
    """Max |new - ref| per column relative to that column's scale (max |ref|, or 1 if 0)."""
    scale = np.abs(ref).max(axis=0) if ref.size else np.ones(ref.shape[1:])
    scale = np.where(scale > 0, scale, 1.0)
    return float((np.abs(new - ref) / scale).max()) if ref.size else 0.0


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("shape", [(1, 1), (2, 3), (6, 40), (50, 70), (120, 360)])
def test_fill_nan_lines_equals_the_frozen_one(periodic, shape):
    from damage_inspection.detect.wavelets import _fill_nan_lines

    rng = np.random.default_rng(shape[0] * 7 + shape[1])
    a = rng.normal(0.0, 1.0, shape) + np.arange(shape[1]) * 0.1
    a[rng.random(shape) < 0.3] = np.nan
    a[rng.random(shape[0]) < 0.2] = np.nan  # some all-NaN lines
    a[:, -1] = np.nan  # runs at the ends, crossing the seam when periodic
    got = _fill_nan_lines(a, periodic)
    assert got.dtype == a.dtype and np.isfinite(got).all()
    assert np.allclose(got, _ref_fill_nan_lines(a, periodic), rtol=0, atol=1e-12)
    clean = np.nan_to_num(a)
    assert _fill_nan_lines(clean, periodic) is clean  # nothing to fill: no copy


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("shape", [(3, 5), (5, 70), (40, 33), (150, 720)])
def test_energy_equals_the_frozen_implementation(shape, axis, periodic):
    d = _holey_map(shape, shape[0] + shape[1])
    ref = _ref_energy(d, axis=axis, periodic=periodic)
    got = fine_scale_energy(d, axis=axis, periodic=periodic)
    assert got.shape == ref.shape and got.dtype == np.float32
    assert np.abs(got - ref).max() <= 1e-4 * max(float(ref.max()), 1e-30)


@pytest.mark.parametrize("shape", [(0, 360), (1, 360), (5, 360), (80, 720), (300, 1440)])
def test_slice_features_equal_the_frozen_implementation(shape):
    d = _holey_map(shape, 11) if shape[0] else np.zeros(shape)
    dm = _map(d, 1e-5)
    ref = _ref_slice_features(dm)
    got = slice_features(dm)
    assert got.shape == ref.shape and got.dtype == np.float32
    assert _rel_err(got, ref) < 1e-4
    # Counting features (fractions, coverage) are exact, not merely close.
    exact = [FEATURE_NAMES.index(k) for k in ("frac_over_3sigma", "frac_over_6sigma",
                                              "coverage", "observed_fraction")]
    assert np.array_equal(got[:, exact], ref[:, exact])
