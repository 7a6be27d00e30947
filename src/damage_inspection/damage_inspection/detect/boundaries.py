"""A damage range's z boundaries refined to where the damage meets the surrounding surface.

Hysteresis stops where the deviation sinks under the grow level, short of the true rim by
``level / slope``: a sloped or shallow rim loses bins there. :func:`refine_z` extrapolates the
deviation profile across each z face (:func:`edge_profile`) to where it meets the surrounding
surface's level (:func:`rim_offset`), at most :data:`REFINE_MAX_BINS` beyond the region; a step
(the first measured bin inside is already deep) is put inside the unmeasured gap before it
rather than at the gap's outer end, since interpolated bins there only join the two measured
ends.
"""

from __future__ import annotations

import math

import numpy as np

from damage_inspection.core import report
from damage_inspection.detect.slicing import DeviationMap

#: Bins beyond a region's face that a refined z boundary may move (see :func:`rim_offset`).
REFINE_MAX_BINS = 8
#: Bins outside a face whose profile gives the level of the surrounding surface.
OUTER_BINS = 8
#: Most bins inside a face that the rim fit looks at (and at most half the region).
INNER_MAX_BINS = 40
#: The rim is the part of the profile below this fraction of its rise above the surroundings.
RAMP_FRACTION = 0.5
#: Profile values at least this many map sigmas above the surrounding level are on the rim.
RAMP_MARGIN = 1.0
#: How far (map sigmas) the fitted rim line may pass above a resolved bin outward of it.
RIM_TOLERANCE = 1.0
#: Bins at a region's tip (first rows) whose columns, widened by one, carry the edge profile.
TIP_BINS = 3
#: Where in an unresolved gap before a step its boundary is put, from the gap's outer end.
STEP_FRACTION = 0.25


def refine_z(rng: report.DamageRange, dmap: DeviationMap, norm: np.ndarray,
             labels: np.ndarray, lab: int, rows: slice, sign: int) -> None:
    """Move ``rng``'s z boundaries to where the region's rim meets the surrounding level.

    ``norm`` is the residual in map sigmas. Each end is refined on its own profile
    (:func:`edge_profile`, :func:`rim_offset`); ``slice_start``/``slice_end`` follow.
    """
    r0, r1 = rows.start, rows.stop - 1
    n = dmap.n_slices
    lo = max(0, r0 - OUTER_BINS)
    hi = min(n, r1 + 1 + OUTER_BINS)
    window = labels[lo:hi]
    with np.errstate(invalid="ignore"):
        # Other regions' bins are not this damage's surroundings.
        v = np.where((window == 0) | (window == lab), sign * norm[lo:hi], np.nan)
    mine = window == lab
    obs = dmap.observed[lo:hi]
    start = edge_offset(v, obs, mine, r0 - lo, r1 - lo)
    end = edge_offset(v[::-1], obs[::-1], mine[::-1], hi - 1 - r1, hi - 1 - r0)
    pitch = dmap.slice_pitch
    z_lo, z_hi = float(dmap.z_edges[0]), float(dmap.z_edges[-1])
    z_start = max(z_lo, float(dmap.z_edges[r0]) - start * pitch)
    z_end = min(z_hi, float(dmap.z_edges[r1 + 1]) + end * pitch)
    if not z_start < z_end:
        return
    rng.z_start, rng.z_end = z_start, z_end
    # The slices the interval overlaps (a boundary on a slice face does not reach past it).
    rng.slice_start = int(np.clip(math.floor((z_start - z_lo) / pitch + 1e-9), 0, n - 1))
    rng.slice_end = int(np.clip(math.ceil((z_end - z_lo) / pitch - 1e-9) - 1,
                                rng.slice_start, n - 1))


def edge_offset(v: np.ndarray, obs: np.ndarray, mine: np.ndarray, first: int, last: int
                ) -> float:
    """Bins outward of the face before row ``first`` (region in rows ``first..last``) at which
    the region's rim meets the surrounding level; see :func:`rim_offset`.

    The profile runs over the columns where the region reaches furthest in z (its first
    :data:`TIP_BINS` rows, then as far in as the rim goes, widened by a column): beyond the
    boundary that is where the damage ends last, and other columns would only add noise.
    """
    n_in = max(1, min(INNER_MAX_BINS, (last - first + 2) // 2))
    tip = mine[first:first + TIP_BINS].any(axis=0)
    cols = widen(tip)
    inner = slice(first, first + n_in)
    e_in = edge_profile(v[inner], obs[inner], cols)
    fin = np.isfinite(e_in)
    if fin.any():
        # The columns of the rim as far in as the fit reaches, not only of the tip rows.
        deep = np.flatnonzero(fin & (e_in >= RAMP_FRACTION * np.nanmax(e_in)))
        k_rim = int(deep[0]) if deep.size else 0
        cols = widen(mine[first:first + max(k_rim + 1, TIP_BINS)].any(axis=0))
        e_in = edge_profile(v[inner], obs[inner], cols)
    lo = max(0, first - OUTER_BINS)
    e_out = edge_profile(v[lo:first], obs[lo:first], cols)[::-1]
    return rim_offset(e_out, e_in, REFINE_MAX_BINS)


def widen(cols: np.ndarray) -> np.ndarray:
    """Columns and their neighbours (wrapping through angle 0)."""
    return cols | np.roll(cols, 1) | np.roll(cols, -1)


def edge_profile(v: np.ndarray, obs: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Per row, the largest measured value of ``v`` over ``cols``; NaN where not resolved.

    A row is resolved when its largest finite value over ``cols`` (interpolated bins
    included) is a measured bin or lies next to one in the same row. An interpolated bin
    only joins measured bins along z; where the deepest bin of a row is such a bin with no
    measurement beside it, the row's measured bins say nothing about the damage there (they
    may lie beside a narrow tip), and the row is left out. Beside a measured bin the surface
    is smooth on the scale of a bin, and the measurement overrules the interpolation.
    """
    if not cols.any():
        return np.full(len(v), np.nan)
    vv = v[:, cols]
    fin = np.isfinite(vv)
    near = obs.copy()
    near[:, 1:] |= obs[:, :-1]
    near[:, :-1] |= obs[:, 1:]
    near[:, 0] |= obs[:, -1]
    near[:, -1] |= obs[:, 0]
    measured = np.where(fin & obs[:, cols], vv, -np.inf).max(axis=1)
    k = np.argmax(np.where(fin, vv, -np.inf), axis=1)
    rows = np.arange(len(v))
    resolved = fin[rows, k] & near[:, cols][rows, k] & np.isfinite(measured)
    return np.where(resolved, measured, np.nan)


def rim_offset(e_out: np.ndarray, e_in: np.ndarray, max_out: float) -> float:
    """Where a rim meets the surrounding level, in bins outward of the region's face.

    Parameters
    ----------
    e_out : (k,) float
        Edge profile (map sigmas, NaN unresolved) of the bins outside the face, nearest first:
        bin ``j`` is centred at ``-(j + 0.5)``.
    e_in : (m,) float
        Of the bins inside, from the face inward: bin ``j`` centred at ``j + 0.5``.
    max_out : float
        Farthest the boundary may move outward, bins.

    The surrounding level is the median of ``e_out`` (a maximum over several columns of noise
    sits above zero, and a registration offset may shift it). The rim is the part of
    ``e_in`` below :data:`RAMP_FRACTION` of its peak and at least :data:`RAMP_MARGIN` above
    that level; a straight line fitted to it is followed outward to the level (a cap's
    profile is close to linear near its rim), but not beyond the first rim bin inward, nor
    more than ``max_out`` bins out, nor where it would pass more than :data:`RIM_TOLERANCE`
    above the nearest resolved bin outward of the rim. With fewer than two rim bins the edge
    is a step: the boundary lies in the gap between the last resolved bin before it and the
    first deep one, and is put :data:`STEP_FRACTION` of the way in from the outer end. Nothing
    was measured in the gap: a sloped rim hidden there ends near its outer end (the map's
    interpolation across it is then right), a true step lies anywhere in it; a quarter of the
    way did better on the evaluation scans than either end or the middle. The gap may lie
    inside the region when its edge bins are interpolated. Returns 0 when the profile cannot
    say (fewer than two resolved bins outside, nothing above the level).
    """
    fin_out = np.isfinite(e_out)
    fin_in = np.isfinite(e_in)
    if np.count_nonzero(fin_out) < 2 or not fin_in.any():
        return 0.0
    level = float(np.median(e_out[fin_out]))
    peak = float(np.nanmax(e_in))
    if peak <= level + RAMP_MARGIN:
        return 0.0  # nothing inside stands above the surroundings
    k_deep = int(np.flatnonzero(fin_in & (e_in - level >= RAMP_FRACTION * (peak - level)))[0])
    x = np.arange(k_deep + 1) + 0.5
    e = e_in[:k_deep + 1]
    rim = np.isfinite(e) & (e >= level + RAMP_MARGIN)
    k_rim = int(np.flatnonzero(rim)[0]) if rim.any() else k_deep
    # The nearest resolved bin outward of the rim: the surface there is at its level.
    before = np.flatnonzero(np.isfinite(e[:k_rim]))
    if before.size:
        x_lo, e_lo = before[-1] + 0.5, float(e[before[-1]])
    else:
        j = int(np.flatnonzero(fin_out)[0])
        x_lo, e_lo = -(j + 0.5), float(e_out[j])
    if np.count_nonzero(rim) < 2:
        return float(min(-(x_lo + STEP_FRACTION * (x[k_deep] - x_lo)), max_out))
    x, e = x[rim], e[rim]
    xm, em = float(x.mean()), float(e.mean())
    slope = float(((x - xm) * (e - em)).sum() / ((x - xm) ** 2).sum())
    if slope <= 0.0:
        return 0.0
    # The line may not run more than RIM_TOLERANCE above the resolved bin outward of the rim:
    # a rim steeper at its foot than further in (a steep-walled dent) is not extrapolated
    # past surface measured at its level.
    x0 = max(xm - (em - level) / slope, x_lo - (e_lo - level + RIM_TOLERANCE) / slope)
    x0 = min(max(x0, -max_out), float(x[0]))
    return float(-x0)
