"""Conversions of the internal stage messages (cleaner -> ... -> damage_publisher).

Array fields go into messages as ``array.array`` filled from the numpy buffer in one copy:
rclpy's generated setters turn anything else (an ndarray included) into ``array.array`` by
iterating over its elements in Python, which cost 0.3 s for the 1 M cells of a deviation map
(the serialisation itself takes the ``array.array``'s buffer as it is). Received arrays are
read back with ``np.frombuffer``, without a copy.
"""

from __future__ import annotations

import array
import math
from typing import Any

import numpy as np

from damage_inspection.detect.slicing import DeviationMap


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


#: numpy dtype -> ``array.array`` typecode of the message field types used here.
_TYPECODES = {np.dtype(np.float32): "f", np.dtype(np.float64): "d", np.dtype(np.uint32): "I",
              np.dtype(np.int32): "i", np.dtype(np.uint8): "B"}


def msg_array(values: Any, dtype: type) -> array.array:
    """``values`` as the ``array.array`` a message array field of ``dtype`` stores, one copy.

    Parameters
    ----------
    values : array_like
        Any shape (flattened in C order).
    dtype : float32, float64, uint32, int32 or uint8

    Returns
    -------
    array.array
        With the typecode rclpy expects for the field (``'f'`` for float32[], ...).
    """
    dt = np.dtype(dtype)
    out = array.array(_TYPECODES[dt])
    if out.itemsize != dt.itemsize:  # a platform whose C int is not 32 bits
        raise TypeError(f"array.array({out.typecode!r}) is {out.itemsize} bytes, "
                        f"{dt} needs {dt.itemsize}")
    out.frombytes(memoryview(np.ascontiguousarray(values, dtype=dt).reshape(-1)).cast("B"))
    return out


def dmap_to_fields(dmap: DeviationMap, features: np.ndarray) -> dict[str, Any]:
    """SliceProfiles fields describing a deviation map and its features."""
    feats = np.ascontiguousarray(features, dtype=np.float32)
    return {
        "slice_pitch": float(dmap.slice_pitch),
        "z_start": float(dmap.z_edges[0]) if dmap.z_edges.size else 0.0,
        "slice_count": int(dmap.n_slices),
        "angle_bins": int(dmap.angle_bins),
        "deviation": msg_array(dmap.deviation, np.float32),
        "background": msg_array(dmap.background, np.float32),
        "counts": msg_array(dmap.counts, np.uint32),
        "feature_count": int(feats.shape[1]) if feats.ndim == 2 else 0,
        "features": msg_array(feats, np.float32),
        "noise_sigma": float(dmap.noise_sigma),
        "map_sigma": float(dmap.map_sigma),
        "coverage": float(dmap.coverage),
        "observed_fraction": float(dmap.observed_fraction),
        "effective_pitch": float(dmap.effective_pitch),
        "effective_angle_step": float(dmap.effective_angle_step),
        "point_count": int(dmap.n_points),
        "passes_registered": bool(dmap.passes_registered),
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
        passes_registered=bool(msg.passes_registered),
    )
    return dmap, features

