"""Deviation maps built directly from given deviations, for classifier and wavelet tests."""

from __future__ import annotations

import numpy as np

from damage_inspection.detect.slicing import DeviationMap


def map_from_residual(residual: np.ndarray, sigma: float) -> DeviationMap:
    """A DeviationMap around given deviations (every finite bin observed by one point)."""
    n_slices, n_ang = residual.shape
    finite = np.isfinite(residual)
    return DeviationMap(
        deviation=residual.astype(np.float32), counts=finite.astype(np.int32),
        observed=finite, z_edges=np.arange(n_slices + 1) * 5e-5, angle_bins=n_ang,
        slice_pitch=5e-5, radius=0.0125, noise_sigma=sigma,
        coverage=float(finite.mean()) if finite.size else 0.0, map_sigma=sigma)
