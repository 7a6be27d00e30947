"""The deviation map ``D[slice, angle]``: a scan unwrapped onto its nominal cylinder.

The cleaned points go into the part frame (:meth:`frames.PartFrame.to_cylindrical`), are cut into
slices along ``z`` at ``slice_pitch`` (0.05 mm, thesis 6.2.6) and into ``angle_bins`` sectors
around the axis. Each (slice, sector) bin gets a robust statistic of its points' radii (the median
by default), bins without points are interpolated from their neighbours around the slice
(wrapping through angle 0) and along ``z`` when observed data lies on both sides within
``max_gap``, and the nominal radius is subtracted: positive deviation = material in excess.
Bins that cannot be interpolated (the part was not seen there) stay NaN and are reported.

A low-order robust background (radius offset, axis tilt and offset, ovality, taper: what a fit
of the nominal can leave behind) is estimated as well; :attr:`DeviationMap.residual` is the
deviation minus it and is what the detectors threshold.

Everything is whole-scan array work: one ``np.sort`` of packed (bin, value) keys gives every
bin's median, ``np.bincount`` gives counts and variances, the runs of empty bins along each axis
give the gap filling. float32 part-frame coordinates (a float32 scan) are worked on in float32.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field

import numpy as np

from damage_inspection.core.robust import MAD_TO_SIGMA
from damage_inspection.geometry.frames import PartFrame

#: The least number of angular bins (1 degree per bin, thesis 6.2.5).
MIN_ANGLE_BINS = 360
#: Largest map the slicer builds (cells); beyond this slice_pitch / angle_bins are unreasonable.
MAX_CELLS = 60_000_000
#: MAD to standard deviation for a normal distribution.
#: Bins whose within-bin variance exceeds this multiple of the median bin variance are left out
#: of the noise estimate (damage walls, outliers); at 20x a chi-square(1) tail loses 0.3 %.
_VAR_TRIM = 20.0
#: Bins used for the background fit (a strided subsample; the fit has 15 parameters).
_BACKGROUND_SAMPLES = 25_000
#: "No neighbour" sentinel for the running-index gap search.
_BIG = 1 << 40


@dataclass
class DeviationMap:
    """Radial deviation of a scan from its nominal cylinder, per (slice, angle) bin.

    Attributes
    ----------
    deviation : (n_slices, n_angles) float32, metres
        Robust statistic of the radii in each bin minus ``radius`` (positive = material in
        excess); interpolated where a bin had no points but neighbours on both sides did; NaN
        where the part was not seen.
    counts : (n_slices, n_angles) int32
        Points in each bin.
    observed : (n_slices, n_angles) bool
        ``counts > 0``: the bin's value is measured, not interpolated.
    z_edges : (n_slices + 1,) float64, metres
        Slice boundaries in the part frame; slice ``i`` is ``[z_edges[i], z_edges[i+1])``.
    angle_bins : int
        Number of angular bins; bin ``j`` covers ``[j, j+1) * 2*pi / angle_bins`` radians.
    slice_pitch : float
        Slice thickness, metres.
    radius : float
        Nominal radius, metres.
    noise_sigma : float
        Robust per-point scatter about the local surface (pooled within-bin standard
        deviation, trimmed), metres; NaN when no bin had two points.
    coverage : float
        Fraction of bins with a finite deviation (measured or interpolated), in [0, 1].
    warnings : list of str
        What the data could not support (sparse slices, coarse line spacing, unseen sectors).
    background : (n_slices, n_angles) float32, metres
        Robust low-order fit of the deviation (see :func:`robust_background`); zeros when
        detrending was off or impossible.
    map_sigma : float
        Robust noise of the bin values themselves (from differences of neighbouring measured
        bins), metres; what thresholds on the map compare against. NaN when unknown.
    observed_fraction : float
        Fraction of the finite bins that were measured (not interpolated).
    effective_pitch : float
        Median axial distance between measured bins in a column, metres (the axial resolution
        the data supports; equals ``slice_pitch`` on dense data).
    effective_angle_step : float
        Median angular distance between measured bins in a slice, radians.
    unseen_sectors : list of (float, float)
        Angular intervals ``[start, end)`` (radians, ``end < start`` wraps through 0) with no
        finite bin in any slice.
    n_points : int
        Points that went into the map.
    passes_registered : bool
        The arm's pass-to-pass offsets are out of the map: its passes (two or more, told apart
        by the pauses between lines or by the point order) were registered to the cylinder
        (:mod:`registration`). False when they could not be told apart (shuffled or decimated
        points, one pass) or registration was off; the range stage then keeps a higher floor
        (:data:`ranges.UNREGISTERED_INSIDE_MIN_TOLERANCE`).
    """

    deviation: np.ndarray
    counts: np.ndarray
    observed: np.ndarray
    z_edges: np.ndarray
    angle_bins: int
    slice_pitch: float
    radius: float
    noise_sigma: float
    coverage: float
    warnings: list[str] = field(default_factory=list)
    background: np.ndarray | None = None
    map_sigma: float = math.nan
    observed_fraction: float = 0.0
    effective_pitch: float = math.nan
    effective_angle_step: float = math.nan
    unseen_sectors: list[tuple[float, float]] = field(default_factory=list)
    n_points: int = 0
    passes_registered: bool = False

    def __post_init__(self) -> None:
        if self.background is None:
            self.background = np.zeros_like(self.deviation)

    def __bool__(self) -> bool:
        return self.n_slices > 0 and self.coverage > 0.0

    @property
    def n_slices(self) -> int:
        """Number of slices."""
        return int(self.deviation.shape[0])

    @property
    def angle_step(self) -> float:
        """Angular bin width, radians."""
        return 2.0 * math.pi / self.angle_bins

    @property
    def angle_centers(self) -> np.ndarray:
        """(n_angles,) float64 bin-centre angles, radians."""
        return (np.arange(self.angle_bins) + 0.5) * self.angle_step

    @property
    def z_centers(self) -> np.ndarray:
        """(n_slices,) float64 slice-centre z, metres."""
        return 0.5 * (self.z_edges[:-1] + self.z_edges[1:])

    @property
    def bin_area(self) -> float:
        """Area of one bin on the nominal surface, ``R * dtheta * dz``, m^2."""
        return self.radius * self.angle_step * self.slice_pitch

    @property
    def surface_density(self) -> float:
        """Points per square metre of the seen (finite) part of the lateral surface; NaN when
        nothing was seen."""
        area = 2.0 * math.pi * self.radius * self.n_slices * self.slice_pitch * self.coverage
        return self.n_points / area if area > 0 else math.nan

    def resolution(self) -> dict[str, float | int]:
        """What this map can resolve, in the report's units (millimetres, degrees).

        ``axial_mm`` and ``angular_deg`` are the effective resolutions (the spacing of
        measured bins; never finer than the bins themselves), ``slice_pitch_mm`` and
        ``bin_arc_mm`` the sampling asked of the map, ``coverage`` and ``observed_fraction``
        how much of it is seen and how much of that measured rather than interpolated.
        """
        arc = self.angle_step * self.radius

        def finite(value: float, floor: float) -> float:
            return max(value, floor) if math.isfinite(value) else math.nan

        return {
            "slice_pitch_mm": round(self.slice_pitch * 1e3, 6),
            "angle_bins": int(self.angle_bins),
            "bin_arc_mm": round(arc * 1e3, 5),
            "axial_mm": round(finite(self.effective_pitch, self.slice_pitch) * 1e3, 5),
            "angular_deg": round(math.degrees(finite(self.effective_angle_step,
                                                     self.angle_step)), 4),
            "coverage": round(self.coverage, 4),
            "observed_fraction": round(self.observed_fraction, 4),
            "points_per_mm2": round(self.surface_density * 1e-6, 4),
            "noise_um": round(self.noise_sigma * 1e6, 3),
            "map_noise_um": round(self.map_sigma * 1e6, 3),
        }

    @property
    def residual(self) -> np.ndarray:
        """(n_slices, n_angles) float32 deviation minus background, metres (NaN unseen)."""
        return self.deviation - self.background

    @property
    def filled(self) -> np.ndarray:
        """(n_slices, n_angles) bool: finite but interpolated (no points in the bin)."""
        return np.isfinite(self.deviation) & ~self.observed


# --------------------------------------------------------------------------------------------
# helpers


def _positive(name: str, value: float, unit: str = "m") -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value}")
    return value


def auto_angle_bins(radius: float, slice_pitch: float) -> int:
    """Angular bins whose arc is nearest the slice pitch: ``360 * 2**k``, at least 360.

    Powers of two times 360 keep whole bins per degree and let coarser levels be formed by
    merging neighbour pairs (how the density limit in :func:`build_deviation_map` is applied).
    """
    target = 2.0 * math.pi * radius / slice_pitch
    k = max(0, round(math.log2(max(target, 1.0) / MIN_ANGLE_BINS)))
    return MIN_ANGLE_BINS * 2 ** min(k, 8)


def _density_limited_bins(counts_fine: np.ndarray, n_fine: int, min_fill: float
                          ) -> tuple[int, float]:
    """Finest ``360 * 2**j <= n_fine`` at which ``min_fill`` of the bins have points.

    The fill fraction is counted only inside 1-degree sectors of a slice that had any point, so
    occlusion and empty slices (coarse line spacing, handled along z) do not count against it.
    Returns the chosen bin count and its fill fraction.
    """
    n = n_fine
    c = counts_fine.reshape(-1)
    levels = [c]
    while n > MIN_ANGLE_BINS:  # counts at every coarser level (pairs of neighbours merged)
        c = _merge_pairs(c)
        levels.append(c)
        n //= 2
    parents = int(np.count_nonzero(levels[-1]))  # 1-degree sectors holding points
    if parents == 0:
        return MIN_ANGLE_BINS, 0.0
    n = n_fine
    for level in levels:
        fill = np.count_nonzero(level) / (parents * (n // MIN_ANGLE_BINS))
        if fill >= min_fill or n == MIN_ANGLE_BINS:
            return n, float(fill)
        n //= 2
    raise AssertionError("unreachable")  # the last level is MIN_ANGLE_BINS


def _merge_pairs(counts: np.ndarray) -> np.ndarray:
    """Sums of neighbouring pairs ``counts[0::2] + counts[1::2]`` (a sum over a length-2
    axis is several times slower in numpy)."""
    return counts[0::2] + counts[1::2]


def _binned_median(bins: np.ndarray, values: np.ndarray, n_cells: int, counts: np.ndarray
                   ) -> np.ndarray:
    """Median of ``values`` per bin, fully vectorised (one sort of packed int64 keys).

    Each value becomes a 32-bit key that sorts as the value does, packed below the bin index,
    so a single ``np.sort`` orders by (bin, value); the middle element(s) of every bin are then
    picked by index and only those are decoded. float32 values are keyed exactly (their bit
    pattern, sign-adjusted); other values are quantised to 32 bits over their range (steps of
    ``range / 4e9``: sub-nanometre for any sane deviation range). Empty bins are NaN.
    """
    if values.dtype == np.float32:
        # IEEE order as unsigned integers: flip every bit of a negative number, only the sign
        # bit of the others (values here are finite, so NaN ordering does not matter).
        u = values.view(np.uint32)
        flip = (values.view(np.int32) >> 31).view(np.uint32) | np.uint32(0x80000000)
        q = np.bitwise_xor(u, flip)
        del flip
        lo = step = 0.0
    else:
        lo = float(values.min())
        span = float(values.max()) - lo
        step = span / (2.0**32 - 1.0) if span > 0 else 1.0
        q = np.rint((values - lo) / step)
    keys = np.empty(bins.shape[0], np.int64)
    if sys.byteorder == "little":
        # The two 32-bit halves written in place: no int64 temporaries of the whole scan.
        halves = keys.view(np.uint32)
        halves[0::2] = q
        halves[1::2] = bins
    else:
        keys[:] = bins.astype(np.int64) << 32
        keys |= q.astype(np.int64)
    del q
    keys.sort()
    starts = np.cumsum(counts, dtype=np.int64) - counts
    occupied = counts > 0
    n = counts[occupied].astype(np.int64)
    s = starts[occupied]
    picked = keys[np.concatenate([s + (n - 1) // 2, s + n // 2])] & 0xFFFFFFFF
    if values.dtype == np.float32:
        k = picked.astype(np.uint32)
        k ^= np.where(k >> 31 == 1, np.uint32(0x80000000), np.uint32(0xFFFFFFFF))
        picked_vals = k.view(np.float32).astype(np.float64)
    else:
        picked_vals = picked.astype(np.float64) * step + lo
    out = np.full(n_cells, np.nan)
    out[occupied] = 0.5 * (picked_vals[:n.size] + picked_vals[n.size:])
    return out


def _pooled_sigma(bins: np.ndarray, values: np.ndarray, n_cells: int, counts: np.ndarray
                  ) -> float:
    """Trimmed pooled within-bin standard deviation (unbiased for any bin occupancy)."""
    multi = counts >= 2
    if not np.any(multi):
        return math.nan
    v = values.astype(np.float64)  # bincount sums in float64 anyway; squares too
    s1 = np.bincount(bins, weights=v, minlength=n_cells)[multi]
    v *= v
    s2 = np.bincount(bins, weights=v, minlength=n_cells)[multi]
    del v
    n = counts[multi].astype(np.float64)
    var = np.maximum(s2 - s1 * s1 / n, 0.0) / (n - 1.0)
    med = float(np.median(var))
    if med <= 0.0:
        return 0.0
    keep = var <= _VAR_TRIM * med
    return float(math.sqrt(np.sum(var[keep] * (n[keep] - 1.0)) / np.sum(n[keep] - 1.0)))


def _median_step(n_ones: int, steps: np.ndarray) -> float:
    """Median of ``n_ones`` ones and ``steps`` (all >= 2), without building the multiset."""
    total = n_ones + steps.size
    if total == 0:
        return math.nan
    srt = np.sort(steps)

    def kth(k: int) -> float:
        return 1.0 if k < n_ones else float(srt[k - n_ones])

    return 0.5 * (kth((total - 1) // 2) + kth(total // 2))


def _interpolate_lines(values: np.ndarray, observed: np.ndarray, periodic: bool,
                       max_gap_bins: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Linear interpolation across the holes of each row, between observed bins.

    Works run by run: a run of unobserved bins ``[s, e]`` in a row lies between the observed
    bins ``s - 1`` and ``e + 1`` (through the seam when ``periodic``), so two boolean passes
    over the map find every run and the rest is work per hole (a small part of a real map).

    Parameters
    ----------
    values : (m, n) float64, finite where observed
    observed : (m, n) bool
    periodic : bool
        Rows are closed (around the axis): a hole at either end is bridged through the seam.
    max_gap_bins : float
        Only holes whose two observed neighbours are at most this many bins apart are
        interpolated: never extrapolated.

    Returns
    -------
    value : (H,) float64, per unobserved bin in row-major order; NaN where not fillable
    gap : (H,) float64, bins between its two observed neighbours; inf where not fillable
    flat : (H,) int64, the unobserved bins' flat indices (``np.flatnonzero(~observed)``)
    spacing : float, median distance in bins from a measured bin to the next measured one
        along the rows (the effective sampling; NaN when no row has two measured bins)
    """
    m, n = observed.shape
    hole = ~observed
    first = hole.copy()
    first[:, 1:] &= observed[:, :-1]
    hole[:, :-1] &= observed[:, 1:]  # now: last bin of each run
    row, s = np.divmod(np.flatnonzero(first), n)  # runs in row-major order
    e = np.flatnonzero(hole) % n
    del first, hole
    length = e - s + 1
    at_lo, at_hi = s == 0, e == n - 1
    empty = at_lo & at_hi  # a row without any observed bin
    lo, hi = s - 1, e + 1  # the observed neighbours (columns), unrolled through the seam
    n_adjacent = int(np.count_nonzero(observed[:, :-1] & observed[:, 1:]))
    if periodic:
        if n > 1:  # a step through the seam (from the last bin to the first)
            n_adjacent += int(np.count_nonzero(observed[:, -1] & observed[:, 0]))
        wrap = (at_lo | at_hi) & ~empty
        seen = observed[row[wrap]]
        first_seen = np.argmax(seen, axis=1)
        last_seen = n - 1 - np.argmax(seen[:, ::-1], axis=1)
        lo[wrap & at_lo] = (last_seen - n)[at_lo[wrap]]
        hi[wrap & at_hi] = (first_seen + n)[at_hi[wrap]]
        # Distance between the measured bins either side of each run; a run through the seam
        # is split in two (at the row's start and end) with the same neighbours: count it once.
        twice = at_hi & ~at_lo & np.isin(row, row[at_lo & ~empty])
        steps = (hi - lo)[~empty & ~twice]
    else:
        lo[at_lo] = -_BIG
        hi[at_hi] = _BIG
        steps = (hi - lo)[~at_lo & ~at_hi]
    lo[empty], hi[empty] = -_BIG, _BIG
    spacing = _median_step(n_adjacent, steps[steps < n])
    gap = hi - lo
    ok = (lo > -_BIG) & (hi < _BIG) & (gap <= max_gap_bins)
    v_lo = np.where(ok, values[row, np.mod(lo, n)], np.nan)
    v_hi = np.where(ok, values[row, np.mod(hi, n)], np.nan)
    # Per hole: its run's data repeated, and its column.
    starts = np.cumsum(length) - length
    col = np.arange(int(starts[-1] + length[-1]) if length.size else 0)
    col -= np.repeat(starts - s, length)
    lo_h = np.repeat(lo, length)
    gap_h = np.repeat(np.where(ok, gap, 1), length).astype(np.float64)
    v0 = np.repeat(v_lo, length)
    value = v0 + (col - lo_h) / gap_h * (np.repeat(v_hi, length) - v0)
    gap_h[~np.repeat(ok, length)] = np.inf
    flat = np.repeat(row * n, length) + col
    return value, gap_h, flat, spacing


def fill_gaps(values: np.ndarray, observed: np.ndarray, slice_pitch: float, arc_step: float,
              max_gap: float) -> tuple[np.ndarray, float, float]:
    """Fill unobserved bins by linear interpolation along z or around the slice.

    Parameters
    ----------
    values : (n_slices, n_angles) float64, NaN where not observed
    observed : (n_slices, n_angles) bool
    slice_pitch, arc_step : float
        Bin size along z and around the slice (arc length on the nominal), metres.
    max_gap : float
        Largest distance between the two measured neighbours across a hole, metres. A hole is
        filled along whichever axis (z, or angle with wrap-around) gives the shorter span;
        holes with no measured bins on both sides within ``max_gap`` stay NaN.

    Returns
    -------
    filled : (n_slices, n_angles) float64, NaN where not fillable
    z_spacing, angle_spacing : float
        Median distance in bins between consecutive measured bins along z and around a slice
        (NaN when undefined): the resolution the data supports.
    """
    out = np.ascontiguousarray(np.where(observed, values, np.nan))
    if values.size == 0 or not observed.any():
        return out, math.nan, math.nan
    # Around the slice on the map itself (holes in row-major order), along z on the transposed
    # map (its columns as rows), whose holes are put back into row-major order.
    va, ga, holes, sa = _interpolate_lines(out, observed, True, max_gap / arc_step + 1.0)
    vz_t, gz_t, flat_t, sz = _interpolate_lines(np.ascontiguousarray(out.T),
                                                np.ascontiguousarray(observed.T), False,
                                                max_gap / slice_pitch + 1.0)
    n_slices, n_ang = observed.shape
    rows_t, cols_t = np.divmod(flat_t, n_slices)  # (angle, slice) in the transposed map
    order = np.empty(out.size, np.int64)
    order[cols_t * n_ang + rows_t] = np.arange(flat_t.size)
    pick = order[holes]
    vz, gz = vz_t[pick], gz_t[pick]
    # Each hole from the axis whose measured neighbours are closer (in metres).
    out.ravel()[holes] = np.where(gz * slice_pitch <= ga * arc_step, vz, va)
    return out, sz, sa


def robust_background(deviation: np.ndarray, z_centers: np.ndarray, n_angles: int,
                      scale_hint: float = math.nan) -> tuple[np.ndarray, bool]:
    """Robust low-order fit of a deviation map: what the nominal fit may have left behind.

    Model: ``{1, zeta, zeta^2} x {1, cos a, sin a, cos 2a, sin 2a}`` (``zeta`` = z scaled to
    [-1, 1]): radius offset and taper, axis offset and tilt (first harmonic, linear in z),
    ovality. Fitted by iteratively reweighted least squares with Tukey's biweight (c = 4.685
    robust sigma) on a strided subsample of the finite bins, so damage (far above the noise)
    carries no weight. A full-circumference groove or a damage shorter than the part is not
    representable by this basis and stays in the residual.

    Returns
    -------
    background : (n_slices, n_angles) float32, metres (zeros if the fit was not possible)
    ok : bool
    """
    n_slices = deviation.shape[0]
    bg = np.zeros(deviation.shape, dtype=np.float32)
    finite = np.flatnonzero(np.isfinite(deviation).ravel())
    if finite.size < 100:
        return bg, False
    stride = max(1, finite.size // _BACKGROUND_SAMPLES)
    sel = finite[::stride]
    rows, cols = np.divmod(sel, n_angles)
    z = z_centers
    zspan = float(z[-1] - z[0]) if n_slices > 1 else 1.0
    zeta_all = (2.0 * (z - z[0]) / zspan - 1.0) if n_slices > 1 else np.zeros(1)
    ang = (np.arange(n_angles) + 0.5) * (2.0 * math.pi / n_angles)
    zb = np.stack([np.ones_like(zeta_all), zeta_all, zeta_all**2], axis=1)
    ab = np.stack([np.ones_like(ang), np.cos(ang), np.sin(ang), np.cos(2 * ang),
                   np.sin(2 * ang)], axis=1)
    if n_slices < 3:
        zb = zb[:, :n_slices]
    design = (zb[rows][:, :, None] * ab[cols][:, None, :]).reshape(sel.size, -1)
    # The normal matrix sum_n w_n d_n d_n^T of the product basis d_n = zb_n (x) ab_n is
    # sum_n w_n (zb_n zb_n^T) (x) (ab_n ab_n^T): from the distinct products of each factor
    # (6 and 15 of them) it costs 90 multiply-adds per sample instead of 225.
    nz, na = zb.shape[1], ab.shape[1]
    zi, zj = np.triu_indices(nz)
    ai, aj = np.triu_indices(na)
    # Products per slice and per angle first, then gathered per sample (a row gather is
    # several times faster than gathering columns of a gathered array).
    zz = (zb[:, zi] * zb[:, zj])[rows]
    aa = (ab[:, ai] * ab[:, aj])[cols]
    zpair = np.zeros((nz, nz), np.int64)
    zpair[zi, zj] = zpair[zj, zi] = np.arange(zi.size)
    apair = np.zeros((na, na), np.int64)
    apair[ai, aj] = apair[aj, ai] = np.arange(ai.size)
    iz, ia = np.divmod(np.arange(nz * na), na)  # design column -> (z factor, angle factor)
    pick_z = zpair[iz[:, None], iz[None, :]]
    pick_a = apair[ia[:, None], ia[None, :]]
    y = deviation.ravel()[sel].astype(np.float64)
    coef = np.zeros(design.shape[1])
    coef[0] = float(np.median(y))
    fit = np.full(y.shape, coef[0])
    ridge = 1e-9 * sel.size
    for _ in range(10):
        r = y - fit
        scale = MAD_TO_SIGMA * float(np.median(np.abs(r - np.median(r))))
        if math.isfinite(scale_hint):
            scale = max(scale, 0.25 * scale_hint)
        if scale <= 0.0:
            break
        u = r / (4.685 * scale)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        # einsum, not BLAS: threaded BLAS on small products stalls on a busy 2-core host.
        blocks = np.einsum("ni,nj->ij", zz * w[:, None], aa)
        a = blocks[pick_z, pick_a] + ridge * np.eye(design.shape[1])
        b = np.einsum("ni,n->i", design, w * y)
        try:
            new = np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            break
        fit = np.einsum("ni,i->n", design, new)
        converged = np.max(np.abs(new - coef)) < 1e-3 * scale
        coef = new
        if converged:
            break
    c = coef.reshape(zb.shape[1], ab.shape[1])
    # bg = (zb c) ab^T as a sum of a few outer products, in the map's float32 (einsum is slow
    # at this size, BLAS threads stall on a busy host).
    per_slice = (zb @ c).astype(np.float32)
    ab32 = ab.astype(np.float32)
    term = np.empty_like(bg)
    for k in range(ab.shape[1]):
        np.multiply(per_slice[:, k:k + 1], ab32[:, k], out=term)
        bg += term
    return bg, True


def _unseen_sectors(finite: np.ndarray, angle_step: float) -> list[tuple[float, float]]:
    """Angular intervals of columns with no finite bin (wrap-around merged)."""
    seen = finite.any(axis=0) if finite.shape[0] else np.zeros(finite.shape[1], bool)
    if seen.all():
        return []
    if not seen.any():
        return [(0.0, 2.0 * math.pi)]
    # Rotate so that index 0 is seen: then no unseen run crosses the seam.
    n = seen.size
    shift = int(np.argmax(seen))
    unseen = ~np.roll(seen, -shift)
    edges = np.diff(np.concatenate([[0], unseen.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)  # one past the last unseen column
    return [(float(((a + shift) % n) * angle_step), float(((b + shift) % n) * angle_step))
            for a, b in zip(starts, stops, strict=True)]


def _empty_map(angle_bins: int, slice_pitch: float, radius: float, z0: float,
               warnings: list[str], n_points: int = 0) -> DeviationMap:
    shape = (0, angle_bins)
    return DeviationMap(
        deviation=np.zeros(shape, np.float32), counts=np.zeros(shape, np.int32),
        observed=np.zeros(shape, bool), z_edges=np.array([z0], dtype=np.float64),
        angle_bins=angle_bins, slice_pitch=slice_pitch, radius=radius,
        noise_sigma=math.nan, coverage=0.0, warnings=warnings, n_points=n_points)


# --------------------------------------------------------------------------------------------
# the map


@dataclass(frozen=True)
class MapOptions:
    """How a scan is unwrapped into its deviation map (:func:`build_deviation_map`).

    Attributes
    ----------
    slice_pitch : float
        Slice thickness along the axis, metres, > 0 (default 0.05 mm, thesis 6.2.6).
    angle_bins : int or None
        Angular bins per slice (>= 16). ``None``: the arc of a bin is chosen near the slice pitch
        (``360 * 2**k``, see :func:`auto_angle_bins`), then halved until at least ``min_fill`` of
        the bins in the seen sectors of non-empty slices have points; never fewer than 360.
    z_range : (float, float) or None
        ``(z_min, z_max)`` metres covered by the slices; points outside are ignored. ``None``:
        from the lowest point (rounded down to a whole pitch) to the highest.
    statistic : {"median", "mean"}
        Per-bin statistic of the radii; the median shrugs off outliers and damage edges.
    min_fill : float
        Fraction in (0, 1] of bins that must hold points for an automatic ``angle_bins``.
    max_gap : float
        Holes whose measured neighbours (along z or around the slice) are at most this far
        apart are interpolated, metres, >= 0 (default 0.5 mm). Larger holes stay NaN.
    max_deviation : float or None
        Points farther than this from the nominal radius are not part of the lateral surface
        (end faces, fixtures, stray returns) and are ignored, metres, > 0. Default 0.2 * radius
        outside and 0.5 * radius inside (a flat or a gouge can cut deep; nothing real stands
        that proud).
    detrend : bool
        Estimate the robust low-order background (:func:`robust_background`).
    """

    slice_pitch: float = 5e-5
    angle_bins: int | None = None
    z_range: tuple[float, float] | None = None
    statistic: str = "median"
    min_fill: float = 0.7
    max_gap: float = 5e-4
    max_deviation: float | None = None
    detrend: bool = True

    def __post_init__(self) -> None:
        _positive("slice_pitch", self.slice_pitch)
        bins = self.angle_bins
        if bins is not None and (int(bins) != bins or not 16 <= bins):
            raise ValueError(f"angle_bins must be an integer >= 16 or None, got {bins}")
        if self.statistic not in ("median", "mean"):
            raise ValueError(f"statistic must be 'median' or 'mean', got {self.statistic!r}")
        if not 0.0 < float(self.min_fill) <= 1.0:
            raise ValueError(f"min_fill must be in (0, 1], got {self.min_fill}")
        if not math.isfinite(float(self.max_gap)) or self.max_gap < 0.0:
            raise ValueError(f"max_gap must be a finite number >= 0 m, got {self.max_gap}")
        if self.max_deviation is not None:
            _positive("max_deviation", self.max_deviation)
        if self.z_range is not None:
            z_lo, z_hi = float(self.z_range[0]), float(self.z_range[1])
            if not (math.isfinite(z_lo) and math.isfinite(z_hi) and z_hi > z_lo):
                raise ValueError(f"z_range must be finite with z_max > z_min, got "
                                 f"{self.z_range}")

    def deviation_limits(self, radius: float) -> tuple[float, float]:
        """How far outside and inside the nominal radius a point is still lateral surface."""
        if self.max_deviation is None:
            # Material can be cut far deeper (a flat, a gouge) than it can stand proud.
            return 0.2 * radius, 0.5 * radius
        return float(self.max_deviation), float(self.max_deviation)


def build_deviation_map(
    points: np.ndarray | None,
    frame: PartFrame,
    radius: float,
    options: MapOptions | None = None,
    *,
    cylindrical: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    exclude: np.ndarray | None = None,
) -> DeviationMap:
    """Unwrap a scan of a cylinder into the deviation map ``D[slice, angle]``.

    Parameters
    ----------
    points : (N, 3) array_like, metres, measurement frame (None when ``cylindrical`` is given)
        Cleaned surface points; non-finite rows are dropped (and counted in the warnings).
    frame : PartFrame
        The part frame (origin at the lowest axial coordinate, canonical axis).
    radius : float
        Nominal radius, metres, > 0.
    options : MapOptions, optional
        Slice pitch, angular bins, z range, per-bin statistic, gap filling, what counts as
        lateral surface, detrending (default ``MapOptions()``).
    cylindrical : ((N,), (N,), (N,)) float arrays or None
        ``frame.to_cylindrical(points)`` already computed by the caller (z, angle in
        [0, 2*pi), rho; metres, radians), so a caller that needs them too converts once;
        ``points`` is then only checked for its shape, and may be None. float32 arrays are
        worked on in float32 (a nanometre of round-off, half the memory traffic).
    exclude : (N,) bool array or None
        Points left out altogether, and not counted in the warnings (the end faces: see
        :func:`end_faces.end_face_mask`); saves the caller copying the coordinates without them.

    Returns
    -------
    DeviationMap
        Falsy (no slices or nothing seen) when no point falls on the surface; the reason is in
        its ``warnings``.
    """
    radius = _positive("radius", radius)
    opts = options or MapOptions()
    pitch = opts.slice_pitch
    warnings: list[str] = []
    auto_bins = opts.angle_bins is None
    n_ang = auto_angle_bins(radius, pitch) if auto_bins else int(opts.angle_bins)
    empty_bins = MIN_ANGLE_BINS if auto_bins else n_ang
    z_range = opts.z_range
    surface = _lateral_surface(points, frame, radius, opts, cylindrical, exclude, warnings)
    if surface is None:
        warnings.append("no points: no deviation map")
        return _empty_map(empty_bins, pitch, radius, 0.0, warnings)
    z, ang, dev = surface
    if z.size == 0:
        warnings.append("no points on the lateral surface in the z range: no deviation map")
        return _empty_map(empty_bins, pitch, radius,
                          0.0 if z_range is None else float(z_range[0]), warnings)
    if z_range is None:
        # Tolerance of 1/1000 pitch: float32 input near 0.2 m is only good to ~1e-8 m, and the
        # origin is the lowest point, which must not open an extra slice below it.
        z_lo = pitch * math.floor(float(z.min()) / pitch + 1e-3)
        z_hi = float(z.max())
    else:
        z_lo, z_hi = float(z_range[0]), float(z_range[1])
    n_slices = max(1, math.ceil((z_hi - z_lo) / pitch - 1e-3))
    if n_slices * n_ang > MAX_CELLS:
        raise ValueError(
            f"slice_pitch {pitch} m over {z_hi - z_lo:.4g} m with {n_ang} angle_bins "
            f"needs {n_slices * n_ang} cells (> {MAX_CELLS}); increase slice_pitch or set "
            "angle_bins")
    bins, counts = _bin_points(z, ang, z_lo, pitch, n_slices, n_ang)
    del z, ang
    if auto_bins:
        bins, counts, n_ang = _density_limited_grid(bins, counts, n_slices, n_ang, radius,
                                                    opts.min_fill, warnings)
    n_cells = n_slices * n_ang
    if opts.statistic == "median":
        stat = _binned_median(bins, dev, n_cells, counts)
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            stat = np.bincount(bins, weights=dev, minlength=n_cells) / counts
    noise_sigma = _pooled_sigma(bins, dev, n_cells, counts)

    shape = (n_slices, n_ang)
    counts = counts.reshape(shape)
    observed = counts > 0
    arc = 2.0 * math.pi * radius / n_ang
    values, z_spacing, a_spacing = fill_gaps(stat.reshape(shape), observed, pitch, arc,
                                             opts.max_gap)
    deviation = values.astype(np.float32)
    finite_map = np.isfinite(deviation)
    coverage = float(finite_map.mean())
    n_finite = int(finite_map.sum())
    observed_fraction = float(observed.sum() / n_finite) if n_finite else 0.0

    z_edges = z_lo + pitch * np.arange(n_slices + 1, dtype=np.float64)
    z_centers = 0.5 * (z_edges[:-1] + z_edges[1:])
    eff_pitch = z_spacing * pitch
    eff_angle = a_spacing * (2.0 * math.pi / n_ang)
    warnings += _resolution_warnings(eff_pitch, eff_angle, pitch, arc, radius)

    if opts.detrend:
        background, ok = robust_background(deviation, z_centers, n_ang, noise_sigma)
        if not ok:
            warnings.append("too few bins for the background fit: residual = deviation")
    else:
        background = np.zeros(shape, np.float32)
    map_sigma = neighbour_sigma(deviation - background, observed)
    if not math.isfinite(noise_sigma):
        noise_sigma = map_sigma
        warnings.append("no bin holds two points: noise estimated from neighbouring bins")

    unseen = _unseen_sectors(finite_map, 2.0 * math.pi / n_ang)
    if coverage < 1.0:
        msg = f"{100 * (1 - coverage):.1f} % of the surface unseen (NaN in the map)"
        if unseen:
            msg += "; unseen sectors (deg): " + ", ".join(
                f"{math.degrees(a):.1f}-{math.degrees(b):.1f}" for a, b in unseen[:8])
        warnings.append(msg)
    return DeviationMap(
        deviation=deviation, counts=counts.astype(np.int32), observed=observed,
        z_edges=z_edges, angle_bins=n_ang, slice_pitch=pitch, radius=radius,
        noise_sigma=float(noise_sigma), coverage=coverage, warnings=warnings,
        background=background, map_sigma=map_sigma, observed_fraction=observed_fraction,
        effective_pitch=eff_pitch, effective_angle_step=eff_angle, unseen_sectors=unseen,
        n_points=int(dev.size))


def _lateral_surface(
    points: np.ndarray | None,
    frame: PartFrame,
    radius: float,
    opts: MapOptions,
    cylindrical: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    exclude: np.ndarray | None,
    warnings: list[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(z, angle, deviation from the radius)`` of the points on the lateral surface, inside
    ``opts.z_range`` and not excluded; None when there are no points at all. What was left
    out (non-finite, off the surface) is said in ``warnings``."""
    if points is None:
        if cylindrical is None:
            raise ValueError("points may be None only when cylindrical is given")
        n_points = int(np.shape(cylindrical[0])[0])
    else:
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        n_points = int(pts.shape[0])
    if n_points == 0:
        return None
    max_out, max_in = opts.deviation_limits(radius)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows, dropped below
        if cylindrical is None:
            z, ang, rho = frame.to_cylindrical(pts)
        else:
            z, ang, rho = (np.asarray(c) for c in cylindrical)
            if not z.shape == ang.shape == rho.shape == (n_points,):
                raise ValueError(f"cylindrical must hold three ({n_points},) arrays, got "
                                 f"{[np.shape(c) for c in cylindrical]}")
        # In the coordinates' own precision (float32 from a float32 scan: ~1e-9 m here).
        dev = rho - rho.dtype.type(radius) if rho.dtype.kind == "f" else rho - radius
    if exclude is not None:
        exclude = np.asarray(exclude, dtype=bool)
        if exclude.shape != (n_points,):
            raise ValueError(f"exclude must have shape ({n_points},), got {exclude.shape}")
    # Non-finite input rows come out as NaN z or rho; the comparisons below drop them.
    on_surface = dev <= max_out
    on_surface &= dev >= -max_in
    finite = np.isfinite(z)
    finite &= np.isfinite(dev)
    if exclude is not None:
        finite |= exclude  # excluded points are neither counted as bad nor as off-surface
        on_surface |= exclude
    n_bad = int(z.size - np.count_nonzero(finite))
    if n_bad:
        warnings.append(f"{n_bad} non-finite points ignored")
    n_off = int(np.count_nonzero(finite) - np.count_nonzero(on_surface & finite))
    keep = on_surface
    keep &= finite
    del finite
    if exclude is not None:
        keep &= ~exclude
    if opts.z_range is not None:
        keep &= z >= float(opts.z_range[0])
        keep &= z <= float(opts.z_range[1])
    if n_off:
        warnings.append(f"{n_off} points more than {max_out * 1e3:.3g} mm outside or "
                        f"{max_in * 1e3:.3g} mm inside the nominal radius ignored (not lateral "
                        "surface)")
    if not keep.all():
        z, ang, dev = z[keep], ang[keep], dev[keep]
    return z, ang, dev


def _bin_points(z: np.ndarray, ang: np.ndarray, z_lo: float, slice_pitch: float,
                n_slices: int, n_ang: int) -> tuple[np.ndarray, np.ndarray]:
    """Each point's bin ``slice * n_ang + sector`` (int32) and the points in each bin."""
    # int32 indices: MAX_CELLS keeps every bin number below 2**31, and halves the memory.
    si = ((z - z_lo) * (1.0 / slice_pitch)).astype(np.int32)
    np.minimum(si, n_slices - 1, out=si)
    ai = (ang * (n_ang / (2.0 * math.pi))).astype(np.int32)
    np.minimum(ai, n_ang - 1, out=ai)
    bins = si
    bins *= n_ang
    bins += ai
    del si, ai
    return bins, np.bincount(bins, minlength=n_slices * n_ang)


def _density_limited_grid(bins: np.ndarray, counts: np.ndarray, n_slices: int, n_ang: int,
                          radius: float, min_fill: float, warnings: list[str]
                          ) -> tuple[np.ndarray, np.ndarray, int]:
    """The automatic angular sampling coarsened to what the points fill
    (:func:`_density_limited_bins`): bins and counts renumbered, the new bin count."""
    chosen, fill = _density_limited_bins(counts.reshape(n_slices, n_ang), n_ang, min_fill)
    if chosen < n_ang:
        warnings.append(
            f"point density limits the angular sampling to {chosen} bins "
            f"({2e3 * math.pi * radius / chosen:.3g} mm of arc) instead of {n_ang}")
        # Runs of n_ang // chosen neighbouring fine bins merged (a power of two): the bin
        # index divided, the counts summed pairwise.
        bins //= n_ang // chosen
        while n_ang > chosen:
            counts = _merge_pairs(counts)
            n_ang //= 2
    if fill < min_fill:
        warnings.append(f"sparse scan: only {100 * fill:.0f} % of the {n_ang} angular bins "
                        "of a seen slice hold points; the rest are interpolated")
    return bins, counts, n_ang


def _resolution_warnings(eff_pitch: float, eff_angle: float, slice_pitch: float, arc: float,
                         radius: float) -> list[str]:
    """What the map's effective resolution is where the measured data is coarser than its
    bins (interpolated between)."""
    out = []
    if math.isfinite(eff_pitch) and eff_pitch > 1.5 * slice_pitch:
        out.append(
            f"measured slices are {eff_pitch * 1e3:.3g} mm apart (coarser than the "
            f"{slice_pitch * 1e3:.3g} mm slice pitch): slices between were interpolated along z; "
            f"effective axial resolution {eff_pitch * 1e3:.3g} mm")
    if math.isfinite(eff_angle) and eff_angle * radius > 1.5 * arc:
        out.append(
            f"measured bins are {eff_angle * radius * 1e3:.3g} mm of arc apart around a slice "
            f"(bins are {arc * 1e3:.3g} mm): effective angular resolution "
            f"{math.degrees(eff_angle):.3g} deg")
    return out


def neighbour_sigma(residual: np.ndarray, observed: np.ndarray) -> float:
    """Robust noise of measured bin values from differences of neighbouring measured bins."""
    if residual.size == 0:
        return math.nan
    for axis in (1, 0):
        a = np.moveaxis(residual, axis, 0)
        o = np.moveaxis(observed, axis, 0)
        if axis == 1:
            d = a - np.roll(a, 1, axis=0)
            both = o & np.roll(o, 1, axis=0)
        else:
            d = a[1:] - a[:-1]
            both = o[1:] & o[:-1]
        d = d[both]
        if d.size >= 10:
            return float(MAD_TO_SIGMA * np.median(np.abs(d)) / math.sqrt(2.0))
    return math.nan
