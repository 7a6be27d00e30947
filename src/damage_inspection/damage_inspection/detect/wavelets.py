"""Fine-scale continuous-wavelet energy of deviation profiles, and per-slice features.

The thesis (6.2.5, Appendix G) took the CWT of each profile with MATLAB's analytic Morse wavelet,
summed ``|W|`` over the finest 20 scales and smoothed the result over 10 steps: energy at fine
scales marks where the surface stops being smooth. PyWavelets has no Morse wavelet; this module
uses the **Mexican hat** (``'mexh'``, the negated second derivative of a Gaussian) because

- it is real, so a transform costs half a complex one (``'cmor'``), and at these fine scales the
  10-step smoothing already does what the analytic envelope of a Morse wavelet did;
- it has two vanishing moments: a constant offset (radius error) and a linear trend (tilt,
  taper) give no response, only curvature does: the edges and floors of dents, bumps, flats
  and scratches;
- its support is short (about +-5 scales), so damage stays localised along the profile.

Scales are ``2 ** (k / 10)``, ``k = 0 .. n_scales - 1`` samples: ten voices per octave from a
period of 4 samples up, as MATLAB's ``cwt`` lays out its finest scales. Since the slicer keeps
angular bins near the slice pitch, a scale in samples is about the same length (0.05 mm-ish)
along both axes of the map.

The transform uses PyWavelets' own discretisation of the wavelet (the filter taps
:func:`pywt.cwt` applies at each scale, taken from its impulse response) and applies them with
one real FFT of the data for all scales, so rows and columns of a whole map go in one call; the
result equals ``pywt.cwt(..., method='fft')`` (tested) at a fraction of its time, because pywt
re-transforms the data with a complex FFT at every scale.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pywt
import scipy.fft
from scipy.ndimage import uniform_filter1d

from damage_inspection.core.robust import MAD_TO_SIGMA
from damage_inspection.detect.slicing import DeviationMap

#: The wavelet (see the module docstring for why not Morse / Morlet).
WAVELET = "mexh"
#: Samples per FFT block: keeps a block's spectra and transforms in cache (block x n_fft).
_BLOCK_CELLS = 65_536

#: Column names of :func:`slice_features`; ``s`` is the map noise (``DeviationMap.map_sigma``),
#: ``r`` the residual deviation (deviation minus the robust background) of one slice.
FEATURE_NAMES: tuple[str, ...] = (
    "max_abs_dev",        # max |r| / s over the slice's finite bins
    "min_dev",            # min r / s (dents: large negative)
    "max_dev",            # max r / s (bumps: large positive)
    "robust_std",         # 1.4826 * MAD(r) / s: ~1 on a good slice
    "frac_over_3sigma",   # fraction of finite bins with |r| > 3 s
    "frac_over_6sigma",   # fraction of finite bins with |r| > 6 s
    "row_energy_max",     # max along the slice of the row (around-the-axis) CWT energy, ~1 = noise
    "row_energy_mean",    # mean of the same over the slice's finite bins
    "col_energy_max",     # max over the slice of the column (along-z) CWT energy, ~1 = noise
    "col_energy_mean",    # mean of the same over the slice's finite bins
    "coverage",           # fraction of the slice's bins that are finite (seen or interpolated)
    "observed_fraction",  # fraction of the slice's bins that hold points
)


def scales(n_scales: int) -> np.ndarray:
    """The finest ``n_scales`` CWT scales, in samples: ``2 ** (arange(n_scales) / 10)``."""
    return 2.0 ** (np.arange(n_scales) / 10.0)


@lru_cache(maxsize=16)
def _kernels(n_scales: int) -> tuple[np.ndarray, int]:
    """Per-scale filter taps of ``pywt.cwt`` (its impulse response), centred.

    Returns ``(taps (n_scales, 2*h+1), h)``: ``coef[i] = sum_m taps[s, m + h] * x[i - m]``.
    """
    sc = scales(n_scales)
    h = int(math.ceil(8.0 * sc[-1])) + 2
    delta = np.zeros(4 * h + 1)
    delta[2 * h] = 1.0
    coef, _ = pywt.cwt(delta, sc, WAVELET, method="conv")
    return np.ascontiguousarray(coef[:, h:3 * h + 1]), h


@lru_cache(maxsize=16)
def noise_energy(n_scales: int) -> float:
    """Expected fine-scale energy of unit-variance white noise (``sum_s E|W_s|``).

    ``W_s`` of Gaussian white noise is normal with variance ``sum(taps_s ** 2)``, so
    ``E|W_s| = sqrt(2 / pi) * ||taps_s||``; energies divided by ``sigma * noise_energy`` are ~1
    on noise whatever the noise level, radius or point density.
    """
    taps, _ = _kernels(n_scales)
    return float(np.sqrt(2.0 / np.pi) * np.sqrt((taps**2).sum(axis=1)).sum())


def _fill_nan_lines(a: np.ndarray, periodic: bool) -> np.ndarray:
    """Linear interpolation across NaN runs along the last axis (wrapping when periodic).

    Edge runs of non-periodic lines take the nearest finite value; all-NaN lines become 0.
    A linear bridge gives no Mexican-hat response (two vanishing moments), so holes do not
    produce energy of their own. Returns ``a`` itself when it has no NaN, else a filled copy
    of the same dtype. Works run by run: a few boolean passes over the map, then work per NaN
    cell only (holes are a small part of a real map).
    """
    nan = ~np.isfinite(a)
    if not nan.any():
        return a
    m, n = a.shape
    first = nan.copy()
    first[:, 1:] &= ~nan[:, :-1]
    last = nan.copy()
    last[:, :-1] &= ~nan[:, 1:]
    row, s = np.divmod(np.flatnonzero(first), n)  # runs in row-major order, both lists
    e = np.flatnonzero(last) % n
    lo, hi = s - 1, e + 1  # the finite neighbours (columns) either side of each run
    at_lo, at_hi = s == 0, e == n - 1
    empty = at_lo & at_hi  # an all-NaN line is one run over it all
    if periodic:
        # Wrap: a run at the start of a line bridges from the line's last finite sample (to
        # the left of column 0), one at its end to the first finite sample (right of n-1).
        wrap = (at_lo | at_hi) & ~empty
        fin = ~nan[row[wrap]]
        lo[wrap & at_lo] = (n - 1 - np.argmax(fin[:, ::-1], axis=1) - n)[at_lo[wrap]]
        hi[wrap & at_hi] = (np.argmax(fin, axis=1) + n)[at_hi[wrap]]
    else:
        lo = np.where(at_lo, hi, lo)
        hi = np.where(at_hi, lo, hi)
    v_lo = a[row, np.where(empty, 0, lo % n)]
    v_hi = a[row, np.where(empty, 0, hi % n)]
    v_lo[empty] = 0.0
    v_hi[empty] = 0.0
    length = e - s + 1
    cells = np.flatnonzero(nan)
    pos = cells % n
    lo_c, span = np.repeat(lo, length), np.repeat(hi - lo, length)
    t = np.where(span != 0, (pos - lo_c) / np.where(span != 0, span, 1), 0.0)
    v0 = np.repeat(v_lo, length)
    out = a.copy()
    out.ravel()[cells] = v0 + t * (np.repeat(v_hi, length) - v0)
    return out


@lru_cache(maxsize=32)
def _kernel_spectra(n_scales: int, n_fft: int) -> np.ndarray:
    """(n_scales, n_fft // 2 + 1) complex64 real FFT of the taps, lag ``m`` at ``m mod n_fft``."""
    taps, h = _kernels(n_scales)
    kern = np.zeros((taps.shape[0], n_fft))
    np.add.at(kern, (slice(None), np.mod(np.arange(-h, h + 1), n_fft)), taps)
    kf = scipy.fft.rfft(kern, axis=-1).astype(np.complex64)
    kf.flags.writeable = False
    return kf


def fine_scale_energy(
    profiles: np.ndarray,
    axis: int = 1,
    n_scales: int = 20,
    smooth: int = 10,
    periodic: bool = True,
) -> np.ndarray:
    """Sum of ``|CWT|`` over the finest ``n_scales`` scales, per sample, smoothed.

    Parameters
    ----------
    profiles : (M, L) array_like
        Profiles (any unit; the energy has the same unit). NaN marks unseen samples.
    axis : {0, 1}
        Axis along which the profiles run: 1 for the rows of a deviation map (slice profiles
        around the axis), 0 for its columns (boundary profiles along z).
    n_scales : int
        Number of finest scales summed, >= 1 (thesis: 20).
    smooth : int
        Moving-average length along the profile, samples, >= 1 (thesis: 10).
    periodic : bool
        The profile is closed (a full slice around the axis): transform with wrap-around.
        Otherwise the ends are extended by odd reflection (which continues a linear trend).

    Returns
    -------
    (M, L) float32
        Energy per sample; exactly 0 at NaN samples, and NaN samples do not contribute to the
        smoothing of their neighbours (they are bridged linearly before the transform, which
        the wavelet does not see). Computed in float32 (relative round-off ~1e-6).
    """
    a = np.asarray(profiles)
    if a.ndim != 2:
        raise ValueError(f"profiles must be 2-D (M, L), got shape {a.shape}")
    if axis not in (0, 1, -1, -2):
        raise ValueError(f"axis must be 0 or 1, got {axis}")
    if int(n_scales) != n_scales or n_scales < 1:
        raise ValueError(f"n_scales must be an integer >= 1, got {n_scales}")
    if int(smooth) != smooth or smooth < 1:
        raise ValueError(f"smooth must be an integer >= 1, got {smooth}")
    # One cast-and-copy into contiguous float32 lines (profiles along the last axis).
    lines = np.ascontiguousarray(np.moveaxis(a, axis, -1), dtype=np.float32)
    return np.moveaxis(_line_energy(lines, int(n_scales), int(smooth), periodic), -1, axis)


def _line_energy(a: np.ndarray, n_scales: int, smooth: int, periodic: bool) -> np.ndarray:
    """:func:`fine_scale_energy` of C-contiguous float32 lines ``(M, L)`` (profiles in rows)."""
    m, n = a.shape
    if a.size == 0:
        return np.zeros((m, n), np.float32)
    valid = np.isfinite(a)
    all_valid = bool(valid.all())
    x = _fill_nan_lines(a, periodic)
    _, h = _kernels(n_scales)
    if periodic:
        # A closed profile is transformed circularly; a short one is tiled first so that the
        # filters (2h+1 taps) wrap onto the profile itself.
        reps = -(-(2 * h + 1) // n)
        n_fft, pad = n * reps, 0
    else:
        # Extend the ends (pad <= n-1 for np.pad's reflect), then zero-extend so that no tap
        # of an output sample wraps onto the data: n_fft >= n + pad + h suffices.
        reps, pad = 1, min(h, n - 1)
        n_fft = scipy.fft.next_fast_len(n + pad + h, real=True)
    kf = _kernel_spectra(n_scales, n_fft)
    energy = np.empty((m, n), np.float32)
    # Blocks of rows small enough for the spectra and transforms to stay in cache.
    block = max(1, _BLOCK_CELLS // n_fft)
    for r0 in range(0, m, block):
        xb = x[r0:r0 + block]
        if reps > 1:
            xb = np.tile(xb, (1, reps))
        elif pad:
            # Odd reflection continues a linear trend, which the wavelet does not see.
            xb = np.pad(xb, ((0, 0), (pad, pad)), mode="reflect", reflect_type="odd")
        xf = scipy.fft.rfft(xb, n=n_fft, axis=-1, workers=1)
        prod = np.empty_like(xf)
        acc = energy[r0:r0 + block]
        acc[...] = 0.0
        mag = np.empty_like(acc)
        for kfs in kf:
            np.multiply(xf, kfs, out=prod)
            w = scipy.fft.irfft(prod, n=n_fft, axis=-1, overwrite_x=True, workers=1)
            np.abs(w[:, pad:pad + n], out=mag)
            acc += mag
    if smooth > 1:
        mode = "wrap" if periodic else "nearest"
        if all_valid:
            energy = uniform_filter1d(energy, smooth, axis=-1, mode=mode)
        else:
            energy[~valid] = 0.0
            wsum = uniform_filter1d(valid.astype(np.float32), smooth, axis=-1, mode=mode)
            esum = uniform_filter1d(energy, smooth, axis=-1, mode=mode)
            with np.errstate(invalid="ignore", divide="ignore"):
                energy = np.where(wsum > 1e-6, esum / wsum, np.float32(0.0))
    if not all_valid:
        energy[~valid] = 0.0
    return energy


def _row_median(values: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Median of each row's finite entries (``count`` of them; 0 for empty rows)."""
    srt = np.sort(values, axis=1)  # NaN sort last
    rows = np.arange(values.shape[0])
    lo = srt[rows, np.maximum(count - 1, 0) // 2]
    hi = srt[rows, np.minimum(count // 2, values.shape[1] - 1)]
    return np.where(count > 0, 0.5 * (lo + hi), 0.0)


def slice_features(dmap: DeviationMap, n_scales: int = 20, smooth: int = 10) -> np.ndarray:
    """Per-slice features for a classifier, invariant to noise level, radius and density.

    Parameters
    ----------
    dmap : DeviationMap
    n_scales, smooth : int
        As :func:`fine_scale_energy`.

    Returns
    -------
    (n_slices, len(FEATURE_NAMES)) float32
        Columns as :data:`FEATURE_NAMES`. Deviations are the map's residual (deviation minus
        its robust low-order background, so a radius or axis misfit does not look like damage)
        divided by the map noise ``s = dmap.map_sigma``; wavelet energies are divided by
        ``s * noise_energy(n_scales)`` so that pure noise gives ~1. Rows with no finite bin
        give 0 everywhere (and ``coverage = 0``).
    """
    n_slices, n_ang = dmap.deviation.shape
    out = np.zeros((n_slices, len(FEATURE_NAMES)), np.float32)
    if n_slices == 0:
        return out
    sigma = dmap.map_sigma if math.isfinite(dmap.map_sigma) and dmap.map_sigma > 0 else (
        dmap.noise_sigma if math.isfinite(dmap.noise_sigma) and dmap.noise_sigma > 0 else 1e-6)
    r = dmap.residual.astype(np.float64) / sigma
    valid = np.isfinite(r)
    rz = np.where(valid, r, 0.0)
    abs_rz = np.abs(rz)
    count = valid.sum(axis=1)
    has = count > 0
    # |r| >= 0 and energies >= 0 are 0 at NaN bins, so plain row reductions equal the
    # reductions over the finite bins (and give 0 on empty rows).
    out[:, 0] = abs_rz.max(axis=1)
    out[:, 1] = np.where(has, np.fmin.reduce(r, axis=1), 0.0)
    out[:, 2] = np.where(has, np.fmax.reduce(r, axis=1), 0.0)
    out[:, 3] = MAD_TO_SIGMA * _row_median(np.abs(r - _row_median(r, count)[:, None]), count)
    denom = np.maximum(count, 1)
    out[:, 4] = (abs_rz > 3.0).sum(axis=1) / denom
    out[:, 5] = (abs_rz > 6.0).sum(axis=1) / denom
    norm = noise_energy(n_scales)
    r32 = r.astype(np.float32)
    e_row = _line_energy(r32, int(n_scales), int(smooth), periodic=True)
    # Column profiles as contiguous lines (n_ang, n_slices): reduce over axis 0.
    e_col = _line_energy(np.ascontiguousarray(r32.T), int(n_scales), int(smooth),
                         periodic=False)
    out[:, 6] = e_row.max(axis=1) / norm
    out[:, 7] = e_row.sum(axis=1, dtype=np.float64) / denom / norm
    out[:, 8] = e_col.max(axis=0) / norm
    out[:, 9] = e_col.sum(axis=0, dtype=np.float64) / denom / norm
    out[:, 10] = count / n_ang
    out[:, 11] = dmap.observed.sum(axis=1) / n_ang
    return out
