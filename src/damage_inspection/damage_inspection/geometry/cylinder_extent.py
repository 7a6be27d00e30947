"""Step 4 of the cylinder search (``fitting``): where the fitted cylinder is, from the points'
cylindrical coordinates about its axis: the inliers in the main axial run, the arc they
cover, and the flat end faces that belong to the part. Metres and radians."""

from __future__ import annotations

import math

import numpy as np

from damage_inspection.core.robust import MAD_TO_SIGMA


def arc_coverage(angles: np.ndarray, bins: int = 360, min_share: float = 0.05) -> float:
    """Angle (rad) covered by ``angles``: 2 pi minus the largest circular run of bins holding
    less than ``min_share`` of the median occupied bin."""
    if angles.size == 0:
        return 0.0
    hist = np.bincount((np.mod(angles, 2 * np.pi) / (2 * np.pi) * bins).astype(np.int64)
                       % bins, minlength=bins)
    # Bins far thinner than the typical one hold stray points, not surface.
    thin = hist < min_share * float(np.median(hist[hist > 0]))
    empty = np.concatenate([thin, thin])
    if not empty.any():
        return 2 * np.pi
    if empty.all():
        return 0.0
    # Longest run of True in the doubled (circular) sequence.
    edges = np.diff(np.concatenate(([0], empty.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    gap = min(int((ends - starts).max()), bins)
    return 2 * np.pi * (bins - gap) / bins


def main_run(z: np.ndarray, bins: int = 400, min_share: float = 0.02, max_gap: int = 4
              ) -> tuple[float, float]:
    """Axial extent of the bulk of ``z``: the widest stretch of histogram bins holding at least
    ``min_share`` of the median occupied bin, bridging up to ``max_gap`` thin bins (so a few
    stray points beyond the part's ends do not stretch its length)."""
    lo, hi = float(z.min()), float(z.max())
    if hi <= lo:
        return lo, hi
    hist, edges = np.histogram(z, bins=bins, range=(lo, hi))
    thr = min_share * float(np.median(hist[hist > 0]))
    full = hist >= thr
    # Close gaps of up to max_gap bins between full bins.
    idx = np.flatnonzero(full)
    if idx.size == 0:
        return lo, hi
    breaks = np.flatnonzero(np.diff(idx) > max_gap + 1)
    run_starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    run_ends = np.concatenate((idx[breaks], [idx[-1]]))
    weights = np.array([hist[s:e + 1].sum() for s, e in zip(run_starts, run_ends, strict=True)])
    j = int(np.argmax(weights))
    return float(edges[run_starts[j]]), float(edges[run_ends[j] + 1])


def end_face_count(z: np.ndarray, rho: np.ndarray, radius: float, z_lo: float, z_hi: float,
                    tolerance: float, max_tilt: float = math.radians(2.0),
                    min_points: int = 50) -> int:
    """Number of points on the flat end faces of a fitted cylinder.

    A face is a plane nearly normal to the axis (tilted at most ``max_tilt``) at either end of
    the lateral inliers' run ``[z_lo, z_hi]``, inside the rim (``rho < radius - tolerance``,
    so no lateral inlier counts twice). ``z, rho`` (N,) are the points' axial coordinate and
    distance to the axis, ``tolerance`` the inlier threshold (metres). A short wide part (ring,
    flange, disc) shows more face than flank: its face points are part, not clutter.
    """
    reach = max(1e-3, 0.05 * (z_hi - z_lo))
    # The interior points near either end, once: the rest is work on that small subset.
    inside = rho < radius - tolerance
    inside &= (np.abs(z - z_lo) <= reach) | (np.abs(z - z_hi) <= reach)
    z_near = z[inside]
    count = 0
    for end in (z_lo, z_hi):
        near = np.abs(z_near - end) <= reach
        n_near = int(np.count_nonzero(near))
        if n_near < min_points:
            continue
        zn = z_near[near]
        dev = np.abs(zn - np.median(zn))
        # The face's own thickness (noise, a squareness error, passes registered apart), from
        # the points' spread about its median.
        half = max(tolerance, 3.0 * MAD_TO_SIGMA * float(np.median(dev)))
        if half > tolerance + radius * math.tan(max_tilt):
            continue  # a thick slab or a cone, not a face
        on_face = int(np.count_nonzero(dev <= half))
        # A face is flat: most interior points near the end lie in its slab.
        if on_face >= 0.5 * n_near:
            count += on_face
    return count


def inlier_run(z: np.ndarray, rho: np.ndarray, radius: float, threshold: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """Radial residuals, the inlier mask (within ``threshold`` and in the main axial run), the
    inliers' z and the run's ends, from cylindrical coordinates about the fitted axis."""
    res = rho - rho.dtype.type(radius)
    inl = np.abs(res) <= threshold
    z_in = z[inl]
    z_lo, z_hi = main_run(z_in) if z_in.size else (0.0, 0.0)
    in_run = (z_in >= z_lo) & (z_in <= z_hi)
    inl[np.flatnonzero(inl)[~in_run]] = False
    return res, inl, z_in[in_run], (z_lo, z_hi)
