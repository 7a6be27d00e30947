"""Conversions of the internal stage messages (cleaner -> ... -> damage_publisher)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from damage_inspection.slicing import DeviationMap


def timing_fields(timing_s: dict[str, float]) -> dict[str, Any]:
    """``stage_names``/``stage_seconds`` message fields from a timing dict."""
    return {"stage_names": list(timing_s), "stage_seconds": [float(v) for v in timing_s.values()]}


def timing_from(msg: Any) -> dict[str, float]:
    """Timing dict from a stage message's ``stage_names``/``stage_seconds``."""
    return dict(zip(msg.stage_names, (float(s) for s in msg.stage_seconds), strict=False))


def _array(values: Any, dtype: type) -> np.ndarray:
    """A message array field (array.array, list or ndarray) as a numpy array, no copy if able."""
    if isinstance(values, np.ndarray):
        return values.astype(dtype, copy=False)
    try:
        return np.frombuffer(values, dtype=dtype)
    except TypeError:
        return np.asarray(values, dtype=dtype)


def dmap_to_fields(dmap: DeviationMap, features: np.ndarray) -> dict[str, Any]:
    """SliceProfiles fields describing a deviation map and its features."""
    feats = np.ascontiguousarray(features, dtype=np.float32)
    return {
        "slice_pitch": float(dmap.slice_pitch),
        "z_start": float(dmap.z_edges[0]) if dmap.z_edges.size else 0.0,
        "slice_count": int(dmap.n_slices),
        "angle_bins": int(dmap.angle_bins),
        "deviation": np.ascontiguousarray(dmap.deviation, dtype=np.float32).ravel(),
        "background": np.ascontiguousarray(dmap.background, dtype=np.float32).ravel(),
        "counts": np.ascontiguousarray(dmap.counts, dtype=np.uint32).ravel(),
        "feature_count": int(feats.shape[1]) if feats.ndim == 2 else 0,
        "features": feats.ravel(),
        "noise_sigma": float(dmap.noise_sigma),
        "map_sigma": float(dmap.map_sigma),
        "coverage": float(dmap.coverage),
        "observed_fraction": float(dmap.observed_fraction),
        "effective_pitch": float(dmap.effective_pitch),
        "effective_angle_step": float(dmap.effective_angle_step),
        "point_count": int(dmap.n_points),
    }


def dmap_from_msg(msg: Any, radius: float) -> tuple[DeviationMap, np.ndarray]:
    """The deviation map and features carried by a SliceProfiles message."""
    n, m = int(msg.slice_count), int(msg.angle_bins)
    shape = (n, m)
    deviation = _array(msg.deviation, np.float32).reshape(shape)
    counts = _array(msg.counts, np.uint32).astype(np.int32).reshape(shape)
    background = _array(msg.background, np.float32)
    background = background.reshape(shape) if background.size == n * m else None
    nf = int(msg.feature_count)
    features = _array(msg.features, np.float32).reshape(n, nf) if nf else np.zeros((n, 0))
    dmap = DeviationMap(
        deviation=deviation,
        counts=counts,
        observed=counts > 0,
        z_edges=float(msg.z_start) + np.arange(n + 1) * float(msg.slice_pitch),
        angle_bins=m,
        slice_pitch=float(msg.slice_pitch),
        radius=float(radius),
        noise_sigma=float(msg.noise_sigma),
        coverage=float(msg.coverage),
        warnings=list(msg.warnings),
        background=background,
        map_sigma=float(msg.map_sigma) if math.isfinite(msg.map_sigma) else math.nan,
        observed_fraction=float(msg.observed_fraction),
        effective_pitch=float(msg.effective_pitch),
        effective_angle_step=float(msg.effective_angle_step),
        n_points=int(msg.point_count),
    )
    return dmap, features

