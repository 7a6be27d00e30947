"""The classical detector: a deviation colour map with a tolerance (CloudCompare, PolyWorks,
ZEISS INSPECT style), the baseline the LSTM is compared against.

A bin is out of tolerance when its residual deviation (deviation minus the map's robust
low-order background, :attr:`slicing.DeviationMap.residual`) exceeds the tolerance in magnitude.
Out-of-tolerance bins of one sign that touch (8-connected, wrapping through angle 0) form a
region core; a core of at least ``min_area`` is damage. Each region is then grown (hysteresis)
into the touching bins of the same sign whose residual is still above ``grow_sigma`` times the
map noise: the boundary of a damage is where its deviation leaves the noise, which is well
before it reaches the tolerance, and cutting at the tolerance would shrink every range.

Automatic tolerance: ``max(k_sigma * noise_sigma, min_tolerance)``. ``noise_sigma`` is the
per-point scatter (a bin median is less noisy than that, so ``k_sigma = 4`` on it is at least
4 sigma on the map). ``min_tolerance`` defaults to 3 x the arm's volumetric error
(:data:`ARM_VOLUMETRIC_ERROR`, 0.040 mm, thesis Appendix C): passes scanned from different arm
poses are offset from each other by up to about that error, in patches (a pass covers a whole
sector) far larger than any ``min_area``, which the map's low-order background cannot take out.
Measured on the project simulator's undamaged scans (pass registration sigma = 20 um per axis):
8 scans gave 6 false regions at a 60 um floor, 2 at 80 um, 1 at 100 um, none at 120 um.
Pass an explicit ``tolerance`` (or a lower ``min_tolerance``) for well-registered data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from damage_inspection.detect.slicing import DeviationMap

#: AACMM volumetric error (ROMER Absolute Arm, thesis Appendix C), metres.
ARM_VOLUMETRIC_ERROR = 4.0e-5
#: Default floor of the automatic tolerance, metres (see the module docstring).
MIN_TOLERANCE = 3.0 * ARM_VOLUMETRIC_ERROR
#: Default least core area, in bins (used when ``min_area`` is None); with k_sigma >= 4 a
#: chance cluster of 5 touching noise bins is vanishingly rare.
MIN_CORE_BINS = 5
_EIGHT = np.ones((3, 3), dtype=bool)
#: Bins a region grows beyond its core and its thick (3 x 3 wide) part, see hysteresis_regions.
_FRINGE_BINS = 3


@dataclass
class ThresholdResult:
    """Output of :func:`threshold_detect`.

    Attributes
    ----------
    slice_probability : (n_slices,) float32
        1 where a slice meets a damage region, else 0.
    mask : (n_slices, n_angles) bool
        Bins of the (grown) damage regions.
    tolerance : float
        Tolerance used, metres (NaN when the map was empty).
    grow_level : float
        Median over the map of the residual magnitude down to which regions were grown
        (the level is per bin, from its point count), metres.
    labels : (n_slices, n_angles) int32
        Region id per bin (0 = none), ids 1..n_regions; wrap-around merged.
    signs : (n_regions,) int8
        -1 for a region of missing material (dent), +1 for excess (bump).
    warnings : list of str
    """

    slice_probability: np.ndarray
    mask: np.ndarray
    tolerance: float
    grow_level: float = math.nan
    labels: np.ndarray | None = None
    signs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    warnings: list[str] = field(default_factory=list)

    @property
    def n_regions(self) -> int:
        """Number of damage regions."""
        return int(self.signs.size)


def _finite_positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return value


def auto_tolerance(dmap: DeviationMap, k_sigma: float = 4.0,
                   min_tolerance: float = MIN_TOLERANCE, sigma: float | None = None) -> float:
    """``max(k_sigma * sigma, min_tolerance)`` metres (``min_tolerance`` if no sigma).

    ``sigma`` defaults to the map's per-point noise (its map sigma when that is unknown).
    """
    if sigma is None or not math.isfinite(sigma):
        sigma = dmap.noise_sigma if math.isfinite(dmap.noise_sigma) else dmap.map_sigma
    if not math.isfinite(sigma):
        return float(min_tolerance)
    return float(max(k_sigma * sigma, min_tolerance))


def bin_noise(dmap: DeviationMap) -> np.ndarray:
    """(n_slices, n_angles) float32 noise of each bin's value, metres.

    From the per-point scatter and the bin's point count: ``sigma / sqrt(n)`` for one or two
    points (the median of two is their mean), ``sigma * sqrt(pi / (2 n))`` for a median of
    three or more; interpolated bins count as one point. Falls back on ``map_sigma``.
    """
    sigma = dmap.noise_sigma if math.isfinite(dmap.noise_sigma) else dmap.map_sigma
    if not math.isfinite(sigma):
        sigma = 0.0
    n = np.maximum(dmap.counts, 1).astype(np.float32)
    factor = np.where(n >= 3, np.sqrt(np.float32(math.pi / 2) / n), 1.0 / np.sqrt(n))
    return (np.float32(sigma) * factor).astype(np.float32)


def grow_level(dmap: DeviationMap, tolerance: float, grow_sigma: float = 2.5) -> np.ndarray:
    """Per-bin hysteresis level: ``grow_sigma`` bin-noise sigmas, at most half the tolerance.

    Returns (n_slices, n_angles) float32 metres. With 2.5 sigma, a noise bin next to a region
    is taken in with probability 0.6 %, so boundaries do not creep outward by chance.
    """
    return np.minimum(grow_sigma * bin_noise(dmap), np.float32(0.5 * tolerance))


def label_wrapped(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected components of a (slice, angle) mask, wrapping in angle.

    Returns ``(labels int32, n)`` with labels ``1..n`` (0 = background), numbered in order of
    their first bin (row-major), components touching through angle 0 merged.
    """
    labels, n = ndimage.label(mask, structure=_EIGHT)
    if n == 0 or mask.shape[1] < 2:
        return labels.astype(np.int32), int(n)
    first, last = labels[:, 0], labels[:, -1]
    pairs = []
    for shift in (-1, 0, 1):  # 8-connectivity across the seam: the row above, same, below
        a = first[max(0, shift):len(first) + min(0, shift)]
        b = last[max(0, -shift):len(last) + min(0, -shift)]
        both = (a > 0) & (b > 0)
        pairs.append(np.stack([a[both], b[both]]))
    p = np.concatenate(pairs, axis=1)
    if p.shape[1] == 0:
        return labels.astype(np.int32), int(n)
    graph = coo_matrix((np.ones(p.shape[1]), (p[0], p[1])), shape=(n + 1, n + 1))
    _, comp = connected_components(graph, directed=False)
    # Renumber merged components 1..k in order of their smallest original label.
    roots = comp[1:]
    _, first_idx, inverse = np.unique(roots, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first_idx))
    relabel = np.concatenate([[0], order[inverse] + 1]).astype(np.int32)
    return relabel[labels], int(first_idx.size)


def renumber_kept(pieces: np.ndarray, keep: np.ndarray, first: int = 0) -> np.ndarray:
    """The kept pieces of a label image, numbered ``first + 1 ...`` in order; the rest 0.

    ``pieces`` labels pieces ``1..n`` (0 = none); ``keep`` is ``(n + 1,)`` bool (``keep[0]``
    is ignored). New regions take ids after the ``first`` existing ones.
    """
    keep = np.asarray(keep, dtype=bool).copy()
    keep[0] = False
    new_id = np.zeros(keep.size, np.int32)
    new_id[keep] = np.arange(first + 1, first + int(keep.sum()) + 1)
    return new_id[pieces]


def _dilate_wrapped(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by a (2r+1)^2 square, wrapping in angle, not in z."""
    if radius <= 0:
        return mask
    pad = np.concatenate([mask[:, -radius:], mask, mask[:, :radius]], axis=1)
    out = ndimage.maximum_filter(pad, size=2 * radius + 1, mode="constant", cval=False)
    return out[:, radius:radius + mask.shape[1]]


def _open_wrapped(mask: np.ndarray) -> np.ndarray:
    """Binary opening by a 3 x 3 square, wrapping in angle, edges replicated in z: what is
    left is the union of the 3 x 3 blocks that fit in ``mask``."""
    pad = np.pad(mask, ((1, 1), (0, 0)), mode="edge")
    pad = np.concatenate([pad[:, -1:], pad, pad[:, :1]], axis=1)
    eroded = ndimage.minimum_filter(pad, size=3, mode="nearest")
    opened = ndimage.maximum_filter(eroded, size=3, mode="nearest")
    return opened[1:-1, 1:-1]


def hysteresis_regions(residual: np.ndarray, high: float | np.ndarray,
                       low: float | np.ndarray,
                       min_core_bins: int, bridge: int = 1, observed: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Signed hysteresis regions of a residual map.

    Parameters
    ----------
    residual : (n_slices, n_angles) float, metres, NaN unseen
    high : float or (n_slices, n_angles) array
        Core level: bins with ``|r| > high`` (metres).
    low : float or (n_slices, n_angles) array
        Growth level (< high): a region is the connected set of same-sign bins with
        ``|r| > low`` that contains at least ``min_core_bins`` core bins; it reaches at most
        :data:`_FRINGE_BINS` bins beyond its core and the parts of that set at least 3 x 3
        bins wide (thin streaks of noise bins do not carry it away).
    min_core_bins : int
        Least number of core bins, counting only ``observed`` ones when given: interpolated
        bins copy their neighbours, so one stray point in a sparse scan would otherwise
        make a core of several bins.
    bridge : int
        Same-sign pieces separated by at most ``2 * bridge`` bins are one region (a narrow
        scratch whose bins dip into the noise here and there is still one scratch), >= 0.
    observed : (n_slices, n_angles) bool or None
        Bins that hold points.

    Returns
    -------
    labels : (n_slices, n_angles) int32, 0 = none, 1..n regions (dents then bumps)
    signs : (n,) int8, -1 dent, +1 bump
    """
    labels = np.zeros(residual.shape, np.int32)
    signs: list[np.ndarray] = []
    n_total = 0
    with np.errstate(invalid="ignore"):
        for sign in (-1, 1):
            r = sign * residual
            # Growth runs freely through areas at least 3 x 3 bins wide (a damage's flank),
            # and only _FRINGE_BINS bins beyond them and beyond the core (a narrow scratch is
            # its core and that fringe): a thin streak of noise bins just above the level (a
            # laser line's drift, a pass boundary) would otherwise lead a region far off.
            above = r > low
            grown = (r > high) | _open_wrapped(above)
            for _ in range(_FRINGE_BINS):
                grown |= _dilate_wrapped(grown, 1) & above
            grown, n = label_wrapped(grown)
            if n == 0:
                continue
            is_core = r > high
            if observed is not None:
                is_core &= observed
            core = np.bincount(grown[is_core], minlength=n + 1)
            if bridge > 0:
                # Merge pieces that hold core bins and lie within 2*bridge bins of each other;
                # pieces without a core (noise) are never used as stepping stones.
                cand = (core > 0)[grown] & (grown > 0)
                joined, n = label_wrapped(_dilate_wrapped(cand, bridge))
                grown = np.where(cand, joined, 0)
                core = np.bincount(grown[is_core], minlength=n + 1)
            keep = core >= max(1, min_core_bins)
            keep[0] = False
            k = int(keep.sum())
            if k == 0:
                continue
            sel = renumber_kept(grown, keep, n_total)
            labels = np.where(sel > 0, sel, labels)
            signs.append(np.full(k, sign, np.int8))
            n_total += k
    return labels, (np.concatenate(signs) if signs else np.zeros(0, np.int8))


def threshold_detect(
    dmap: DeviationMap,
    tolerance: float | None = None,
    k_sigma: float = 4.0,
    min_area: float | None = None,
    *,
    min_tolerance: float = MIN_TOLERANCE,
    grow_sigma: float = 2.5,
) -> ThresholdResult:
    """Tolerance-threshold damage detection on a deviation map.

    Parameters
    ----------
    dmap : DeviationMap
    tolerance : float or None
        Out-of-tolerance level, metres, > 0. ``None``: :func:`auto_tolerance`.
    k_sigma : float
        Multiple of the per-point noise for the automatic tolerance, > 0 (default 4).
    min_area : float or None
        Least area of a region's out-of-tolerance core on the nominal surface, m^2, >= 0.
        ``None``: :data:`MIN_CORE_BINS` bins. Only bins that hold points count.
    min_tolerance : float
        Floor of the automatic tolerance, metres, >= 0 (default 3 x arm volumetric error).
    grow_sigma : float
        Hysteresis: regions grow into touching same-sign bins above ``grow_sigma`` times the
        bin's noise (:func:`bin_noise`; at most half the tolerance), >= 0.

    Returns
    -------
    ThresholdResult
    """
    k_sigma = _finite_positive("k_sigma", k_sigma)
    if not math.isfinite(float(min_tolerance)) or min_tolerance < 0:
        raise ValueError(f"min_tolerance must be a finite number >= 0 m, got {min_tolerance}")
    if not math.isfinite(float(grow_sigma)) or grow_sigma < 0:
        raise ValueError(f"grow_sigma must be a finite number >= 0, got {grow_sigma}")
    if min_area is not None and (not math.isfinite(float(min_area)) or min_area < 0):
        raise ValueError(f"min_area must be a finite number >= 0 m^2 or None, got {min_area}")
    tol = auto_tolerance(dmap, k_sigma, min_tolerance) if tolerance is None else \
        _finite_positive("tolerance", tolerance)
    shape = dmap.deviation.shape
    if dmap.n_slices == 0:
        return ThresholdResult(np.zeros(0, np.float32), np.zeros(shape, bool), math.nan,
                               labels=np.zeros(shape, np.int32),
                               warnings=["empty deviation map: nothing to threshold"])
    low = grow_level(dmap, tol, grow_sigma)
    min_bins = MIN_CORE_BINS if min_area is None else max(1, math.ceil(
        min_area / dmap.bin_area - 1e-9))
    labels, signs = hysteresis_regions(dmap.residual, tol, low, min_bins,
                                       observed=dmap.observed)
    mask = labels > 0
    prob = mask.any(axis=1).astype(np.float32)
    warnings = []
    if dmap.coverage < 1.0:
        warnings.append(f"{100 * (1 - dmap.coverage):.1f} % of the surface unseen: damage "
                        "there cannot be detected")
    return ThresholdResult(prob, mask, tol, float(np.median(low)), labels, signs, warnings)
