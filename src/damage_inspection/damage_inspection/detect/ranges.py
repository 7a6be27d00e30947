"""Damaged slices + deviation map -> damage ranges (z interval, angle interval, kind, size).

The classifier (or the threshold detector) says which slices are damaged; the deviation map says
where around the axis and how deep. A range is one connected region of out-of-tolerance bins
(8-connected, wrapping through angle 0, one sign: dents and bumps are separate ranges) that
meets at least one damaged slice, grown by hysteresis to where its deviation leaves the noise
(:func:`threshold_detector.hysteresis_regions`). Two damages at the same z but different angles
are two ranges; damaged slices with no region under them still give a range (the classifier's z
interval, the angles of the strongest deviation there) and a warning.

Two steps make a region's extent the damage's extent: the pieces of one damage are joined
into one region (:mod:`regions`: fragments along a scratch, aligned pieces along a line, a
sparse scan's chains and fringes), and the z boundaries are refined to where the damage meets
the surrounding surface (:mod:`boundaries`). Around the axis the region's faces stand: an angle
bin (1 degree, 0.1-1 mm of arc) is already coarse next to a rim, and extrapolating over such
bins added more error than it removed on the evaluation scans.

Depths are those of the residual map (deviation minus its robust low-order background), which
is the deviation from the nominal with what the nominal fit left behind (radius, axis, ovality
errors) taken out. ``max_depth`` is the largest 3-bin mean, or on a wide region the largest mean
over a window of measured bins when the two differ by no more than noise
(:func:`_averaged_depth`): not a single point.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from damage_inspection.core import report
from damage_inspection.core.metrics import angle_overlap
from damage_inspection.detect.boundaries import refine_z, widen
from damage_inspection.detect.regions import (
    CHAIN_GAP,
    EDGE_SLICES,
    MERGE_GAP,
    join_lines,
    merge_fragments,
    sign_regions,
    split_by_sign,
)
from damage_inspection.detect.slicing import DeviationMap
from damage_inspection.detect.threshold_detector import (
    MIN_CORE_BINS,
    MIN_TOLERANCE,
    auto_tolerance,
    grow_level,
    label_wrapped,
)

_TWO_PI = 2.0 * math.pi
#: Least core level inside the damaged slices, metres (see ``extract_ranges``). 60 um before
#: the passes were registered to the cylinder (``registration``); their offsets then made
#: regions of 30-60 um on intact surface (a 30 um floor gave 50 false ranges on 120 scans, now
#: none more than at 60 um).
INSIDE_MIN_TOLERANCE = 30e-6
#: ... and inside those of a map whose passes were not registered
#: (``DeviationMap.passes_registered`` false: no line stamps, or registration off).
UNREGISTERED_INSIDE_MIN_TOLERANCE = 60e-6
#: A damaged run with no region under it is reported only if its largest deviation is at least
#: this many map sigmas (the largest of a few hundred noise bins is about 3.5 sigma).
FALLBACK_MIN_SIGMA = 5.0
#: A fallback range grows from the columns where the damaged slices' measured bins stand out
#: most: each bin adds what it stands above this many map sigmas (:func:`_fallback_seed`)...
FALLBACK_SEED_SIGMA = 3.0
#: ...capped at this many, so that one wild bin weighs no more than one bin of a damage.
FALLBACK_SEED_CAP = 4.0
#: Damaged slices running on beyond a region's end are a damage of their own only where at
#: least this many measured bins stand :data:`FALLBACK_SEED_SIGMA` out at the fallback's angle
#: (one wild bin is an outlier as often as not).
FALLBACK_MIN_BINS = 2
#: Rows (metres along z) kept on either side of the damaged slices (see ``extract_ranges``):
#: more than a join (LINE_GAP) and a refined boundary (OUTER_BINS) reach ...
BAND_MARGIN = 5e-3
#: ... and rows at a cut edge of that band that no piece of a region may reach.
BAND_GUARD = 12
#: A map is sampled sparsely where its measured bins lie more than this many bins apart (median,
#: along z or around the axis): only there do small pieces form chains or a region's fringe.
SPARSE_SPACING = 1.5
#: Largest radius (metres) of the window a wide region's depth is averaged over, and at most
#: this fraction of the region's width (see :func:`_averaged_depth`) ...
DEPTH_WINDOW = 0.5e-3
DEPTH_WINDOW_FRACTION = 0.25
#: ... over at least this many measured bins ...
DEPTH_MIN_BINS = 3
#: ... when the largest 3-bin mean is at most this many map sigmas deeper.
DEPTH_NOISE_SIGMA = 4.0
#: Bins above that level a region needs before its width is judged (:func:`_one_bin_across`).
NARROW_MIN_BINS = 3
#: Depth (map sigmas) a region needs before its width is judged.
NARROW_MIN_SIGMA = 10.0
#: Fraction of a region's depth above which its width is judged (a V-groove's floor is
#: narrower than its mouth at any level; a quarter of the way down it is 3/4 of its width).
NARROW_LEVEL = 0.25


def true_runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) index pairs of the runs of True."""
    d = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist(),
                    strict=True))


def circular_interval(occupied: np.ndarray) -> tuple[int, int]:
    """Smallest circular interval ``[start, end]`` (inclusive columns) covering ``occupied``.

    The complement of the largest circular run of unoccupied columns; ``(0, n-1)`` when every
    column is occupied.
    """
    n = occupied.size
    if occupied.all():
        return 0, n - 1
    shift = int(np.argmax(occupied))  # an occupied column: no free run crosses index 0 now
    free = ~np.roll(occupied, -shift)
    d = np.diff(np.concatenate([[0], free.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    k = int(np.argmax(stops - starts))
    return (int(stops[k]) + shift) % n, (int(starts[k]) - 1 + shift) % n


@dataclass(frozen=True)
class RangeOptions:
    """How :func:`extract_ranges` finds, joins and bounds the regions of a damage.

    Attributes
    ----------
    tolerance : float or None
        Core level, metres, > 0; ``None``: :func:`threshold_detector.auto_tolerance`.
    k_sigma, min_area, grow_sigma, min_tolerance
        As :func:`threshold_detector.threshold_detect`.
    inside_min_tolerance : float, "auto" or None
        Inside the damaged slices the core level drops to ``k_sigma`` map sigmas, but not below
        this (metres): the classifier has already said a damage is there, so a region there
        only has to stand out of the map's own noise, not the arm-error floor
        (``min_tolerance``) that keeps pass-registration steps out of the rest of the part.
        "auto": :data:`INSIDE_MIN_TOLERANCE` on a map whose passes were registered
        (``dmap.passes_registered``), else :data:`UNREGISTERED_INSIDE_MIN_TOLERANCE`. None: one
        level everywhere. Ignored when ``tolerance`` is given.
    merge_gap : float
        Same-sign regions closer than this on the surface (metres, >= 0) whose gap lies in
        damaged slices are one range (:func:`merge_fragments`); elongated pieces along one
        line are joined over up to :data:`LINE_GAP` (:func:`join_lines`). 0: neither.
    refine_boundaries : bool
        Move each region's z boundaries to where its rim profile meets the surrounding level
        (:func:`refine_z`); False: the region's bin faces.
    chain_gap : float
        On a sparse scan, pieces with too few measured core bins on their own that lie within
        this (metres, >= 0) of each other are one region when together they have enough
        (:func:`add_chains`); 0: off. Not used with ``damage_mask``, nor on a map whose
        measured bins lie at most :data:`SPARSE_SPACING` bins apart.
    attach_fringe : bool
        Small pieces within ``chain_gap`` of one region, in damaged slices (a laser line's
        crossing of a damage's tapering tip), join that region (:func:`attach_fringe`);
        False: they are dropped as its fringe.
    """

    tolerance: float | None = None
    k_sigma: float = 4.0
    min_area: float | None = None
    grow_sigma: float = 2.5
    min_tolerance: float = MIN_TOLERANCE
    inside_min_tolerance: float | str | None = "auto"
    merge_gap: float = MERGE_GAP
    refine_boundaries: bool = True
    chain_gap: float = CHAIN_GAP
    attach_fringe: bool = True

    def __post_init__(self) -> None:
        tol, area = self.tolerance, self.min_area
        if tol is not None and (not math.isfinite(float(tol)) or tol <= 0):
            raise ValueError(f"tolerance must be a finite number > 0 m or None, got {tol}")
        if area is not None and (not math.isfinite(float(area)) or area < 0):
            raise ValueError(f"min_area must be a finite number >= 0 m^2 or None, got {area}")
        if not math.isfinite(float(self.merge_gap)) or self.merge_gap < 0:
            raise ValueError(f"merge_gap must be a finite number >= 0 m, got {self.merge_gap}")
        if not math.isfinite(float(self.chain_gap)) or self.chain_gap < 0:
            raise ValueError(f"chain_gap must be a finite number >= 0 m, got {self.chain_gap}")
        inside = self.inside_min_tolerance
        if isinstance(inside, str) and inside != "auto":
            raise ValueError(f"inside_min_tolerance must be a number, 'auto' or None, got "
                             f"{inside!r}")


@dataclass(frozen=True)
class _Band:
    """Where a band of rows lies in the caller's map: its first row, and whether its first /
    last row is a cut through that map."""

    row0: int
    cut: tuple[bool, bool]


def extract_ranges(
    dmap: DeviationMap,
    slice_probability: np.ndarray,
    damage_mask: np.ndarray | None = None,
    threshold: float = 0.5,
    options: RangeOptions | None = None,
    *,
    warnings: list[str] | None = None,
) -> list[report.DamageRange]:
    """Turn per-slice damage probabilities and a deviation map into damage ranges.

    Parameters
    ----------
    dmap : DeviationMap
    slice_probability : (n_slices,) array_like
        Damage probability of each slice, in [0, 1].
    damage_mask : (n_slices, n_angles) bool or None
        Damage bins from another detector (e.g. :attr:`ThresholdResult.mask`); split by the sign
        of the residual into dent and bump regions. ``None``: found here by hysteresis on the
        residual (core above the tolerance, grown to ``grow_sigma`` map sigmas).
    threshold : float
        A slice is damaged when its probability is >= threshold, in [0, 1].
    options : RangeOptions, optional
        How regions are found and joined (default ``RangeOptions()``).
    warnings : list of str or None
        Appended to with what could not be resolved (damaged slices with no region under them).

    Returns
    -------
    list of report.DamageRange
        Sorted by z_start then angle_start, ids 0..n-1. ``angle_end < angle_start`` when a range
        wraps through 0; a range all around the axis has ``angle_start = 0`` and
        ``angle_end = 2*pi``. Empty when no slice is damaged. ``slice_start``/``slice_end``
        are the slices the z interval overlaps.
    """
    prob = np.asarray(slice_probability, dtype=np.float64).reshape(-1)
    if prob.size != dmap.n_slices:
        raise ValueError(f"slice_probability must have n_slices = {dmap.n_slices} entries, "
                         f"got {prob.size}")
    if not 0.0 <= float(threshold) <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    if damage_mask is not None and np.shape(damage_mask) != dmap.deviation.shape:
        raise ValueError(f"damage_mask must have shape {dmap.deviation.shape}, got "
                         f"{np.shape(damage_mask)}")
    opts = options or RangeOptions()
    if opts.inside_min_tolerance == "auto":
        # Where the pass offsets are still in the map they make regions of 30-60 um.
        opts = dataclasses.replace(opts, inside_min_tolerance=(
            INSIDE_MIN_TOLERANCE if dmap.passes_registered
            else UNREGISTERED_INSIDE_MIN_TOLERANCE))
    warn = warnings if warnings is not None else []
    damaged = np.nan_to_num(prob, nan=0.0) >= threshold
    if dmap.n_slices == 0 or not damaged.any():
        return []
    if not _sampled_sparsely(dmap):
        # Chains and fringes stand for the laser lines a sparse scan did not take; on a dense
        # one the surface between small pieces was measured, and they are noise.
        opts = dataclasses.replace(opts, chain_gap=0.0)
    # Only regions that meet a damaged slice are reported: the work is done on the band of
    # rows around the damaged ones. If anything found there comes near a cut edge of the band
    # (it may reach beyond it), the whole map is worked on instead, so the result is the same.
    rows = np.flatnonzero(damaged)
    margin = math.ceil(BAND_MARGIN / dmap.slice_pitch)
    lo, hi = max(0, int(rows[0]) - margin), min(dmap.n_slices, int(rows[-1]) + 1 + margin)
    if hi - lo < dmap.n_slices:
        band = _rows_of(dmap, lo, hi)
        mask = None if damage_mask is None else np.asarray(damage_mask, bool)[lo:hi]
        found = _extract(band, prob[lo:hi], damaged[lo:hi], mask, opts, warn,
                         _Band(lo, (lo > 0, hi < dmap.n_slices)))
        if found is not None:
            return found
    return _extract(dmap, prob, damaged, damage_mask, opts, warn, _Band(0, (False, False)))


def _sampled_sparsely(dmap: DeviationMap) -> bool:
    """Whether the measured bins lie apart (along z or around the axis) by more than
    :data:`SPARSE_SPACING` bins, or the map does not say (no effective spacing)."""
    pitch, step = dmap.effective_pitch, dmap.effective_angle_step
    if not (math.isfinite(pitch) and math.isfinite(step)):
        return True
    return pitch > SPARSE_SPACING * dmap.slice_pitch or step > SPARSE_SPACING * dmap.angle_step


def _rows(level: float | np.ndarray, rows: slice) -> float | np.ndarray:
    """``level[rows]`` for a per-bin level, the level itself for a scalar."""
    return level[rows] if np.ndim(level) == 2 else level


def _crosses(residual: np.ndarray, high: float | np.ndarray, low: float | np.ndarray,
             pieces: np.ndarray) -> bool:
    """Whether a region may run through these rows at a cut edge of the band.

    A hysteresis region grows only through core bins, areas at least 3 x 3 bins above the
    grow level, and a fringe of a few bins beyond them; rows holding none of these (nor a
    piece found in the band) cannot carry a region from beyond the cut into the band.
    """
    if pieces.any():
        return True
    with np.errstate(invalid="ignore"):
        for sign in (-1, 1):
            r = sign * residual
            if np.any(r > high):
                return True
            block = ndimage.minimum_filter(r > low, size=3, mode=("nearest", "wrap"))
            if block[1:-1].any():
                return True
    return False


def _rows_of(dmap: DeviationMap, lo: int, hi: int) -> DeviationMap:
    """The map's slices ``lo..hi-1`` (views; the scalar noise figures of the whole map)."""
    return dataclasses.replace(
        dmap, deviation=dmap.deviation[lo:hi], counts=dmap.counts[lo:hi],
        observed=dmap.observed[lo:hi], background=dmap.background[lo:hi],
        z_edges=dmap.z_edges[lo:hi + 1], warnings=[])


def _extract(dmap: DeviationMap, prob: np.ndarray, damaged: np.ndarray,
             damage_mask: np.ndarray | None, opts: RangeOptions, warn: list[str],
             band: _Band) -> list[report.DamageRange] | None:
    """:func:`extract_ranges` on ``dmap`` (slices ``band.row0..`` of the caller's map), with
    ``opts.inside_min_tolerance`` resolved; None when a piece of a region comes within
    :data:`BAND_GUARD` rows of a cut through the caller's map."""
    residual = dmap.residual
    tol, high, low = _levels(dmap, damaged, opts)
    if damage_mask is None:
        min_bins = MIN_CORE_BINS if opts.min_area is None else max(1, math.ceil(
            opts.min_area / dmap.bin_area - 1e-9))
        labels, signs, pieces = sign_regions(residual, high, low, dmap, min_bins,
                                             float(opts.chain_gap),
                                             damaged if opts.attach_fringe else None)
    else:
        labels, signs = split_by_sign(np.asarray(damage_mask, bool), residual)
        pieces = labels
    for at_cut, rows in ((band.cut[0], slice(0, BAND_GUARD)),
                         (band.cut[1], slice(-BAND_GUARD, None))):
        if at_cut and _crosses(residual[rows], _rows(high, rows), _rows(low, rows),
                               pieces[rows]):
            return None

    n_reg = signs.size
    hit = np.zeros(n_reg + 1, bool)
    if n_reg:
        hit_rows = labels[damaged]
        hit[np.unique(hit_rows[hit_rows > 0])] = True
    hit[0] = False
    if opts.merge_gap > 0 and np.count_nonzero(hit) > 1:
        labels, hit = merge_fragments(labels, signs, hit, damaged, dmap, float(opts.merge_gap))
    if opts.merge_gap > 0 and np.count_nonzero(hit) > 1:
        labels, hit = join_lines(labels, signs, hit, damaged, dmap)
    out: list[report.DamageRange] = []
    covered = np.zeros(dmap.n_slices, bool)
    peak = _peak_map(residual, dmap.observed)
    sigma = dmap.map_sigma if math.isfinite(dmap.map_sigma) and dmap.map_sigma > 0 else tol
    boxes = ndimage.find_objects(labels, max_label=n_reg) if n_reg else []
    norm = residual / np.float32(sigma) if opts.refine_boundaries and hit.any() else None
    narrow: dict[int, str] = {}  # id(range) -> the direction it is one bin wide in
    for lab in np.flatnonzero(hit):
        box = boxes[lab - 1]
        rng = _region_range(dmap, residual, peak, labels, int(lab), box, int(signs[lab - 1]),
                            prob)
        across = _one_bin_across(residual, labels, int(lab), box, int(signs[lab - 1]),
                                 rng.max_depth, sigma)
        if across:
            narrow[id(rng)] = across
        if norm is not None:
            refine_z(rng, dmap, norm, labels, int(lab), box[0], int(signs[lab - 1]))
        covered[rng.slice_start:rng.slice_end + 1] = True
        out.append(rng)
    significant = FALLBACK_MIN_SIGMA * sigma
    edge_slices = quiet_slices = 0
    for a, b in true_runs(damaged & ~covered):
        # Only the parts of a damaged run that no region explains. Its first and last
        # EDGE_SLICES beside a region are the classifier's boundary a few slices off the
        # region's: the map's boundary stands. Beyond them may lie a damage of its own (a
        # groove running on from where a gouge ends), if it is not at the region's angles
        # and the passes were registered.
        lo_edge, hi_edge = _edge_rows(covered, a, b, EDGE_SLICES)
        beside = bool(lo_edge or hi_edge)
        # Without registration the arm's pass offsets leave seams along z, lines a run beside
        # a region would take for a groove of its own (6 and 2 more false ranges on two
        # 60-scan suites).
        if beside and (lo_edge + hi_edge > b - a or not dmap.passes_registered):
            edge_slices += b - a + 1
            continue
        rng, support = _fallback_range(dmap, residual, a + lo_edge, b - hi_edge, prob,
                                       low[a + lo_edge:b - hi_edge + 1],
                                       peak[:, a + lo_edge:b - hi_edge + 1])
        if beside and (support < FALLBACK_MIN_BINS or any(
                _angles_meet(rng, r) for r in out
                if r.slice_start - EDGE_SLICES <= b and r.slice_end + EDGE_SLICES >= a)):
            # The region's own damage where the classifier reaches further, or one wild bin.
            edge_slices += b - a + 1
            continue
        edge_slices += lo_edge + hi_edge
        a, b = a + lo_edge, b - hi_edge
        if rng.max_depth < significant:
            # Nothing beyond the noise there: reporting it would be reporting noise as damage.
            quiet_slices += b - a + 1
            continue
        warn.append(
            f"slices {a + band.row0}-{b + band.row0} (z {dmap.z_edges[a] * 1e3:.3f}-"
            f"{dmap.z_edges[b + 1] * 1e3:.3f} mm) "
            "are labelled damaged but no out-of-tolerance region lies there; reported with the "
            "classifier's z interval and the angles where the deviation stands out most along "
            "them")
        out.append(rng)
    if edge_slices:
        warn.append(f"{edge_slices} slices labelled damaged just beyond reported ranges show no "
                    "out-of-tolerance deviation; the ranges keep the deviation map's boundaries")
    if quiet_slices:
        warn.append(f"{quiet_slices} slices labelled damaged show no deviation above "
                    f"{FALLBACK_MIN_SIGMA:g} sigma ({significant * 1e6:.0f} um): no range "
                    "reported for them")
    out.sort(key=lambda r: (r.z_start, r.angle_start))
    for i, r in enumerate(out):
        r.id = i
        r.slice_start += band.row0
        r.slice_end += band.row0
        if r.footprint is not None:
            r.footprint = r.footprint + np.array([band.row0, 0])
        if id(r) in narrow:
            size = (dmap.radius * dmap.angle_step if narrow[id(r)] == "angle"
                     else dmap.slice_pitch)
            where = "around the axis" if narrow[id(r)] == "angle" else "along z"
            warn.append(f"range {i} (z {r.z_start * 1e3:.3f}-{r.z_end * 1e3:.3f} mm) is one map "
                        f"bin ({size * 1e3:.2f} mm) wide {where}: a narrower groove or pit reads "
                        f"shallower than it is, so its depth {r.max_depth * 1e6:.0f} um is "
                        "likely a lower bound")
    return out


def _levels(dmap: DeviationMap, damaged: np.ndarray, opts: RangeOptions
            ) -> tuple[float, float | np.ndarray, float | np.ndarray]:
    """The core level outside the damaged slices, and the core and grow levels per bin: inside
    the damaged slices they drop to what the map's own noise allows
    (``opts.inside_min_tolerance``), when no tolerance is given."""
    k_sigma, grow = opts.k_sigma, opts.grow_sigma
    tol = (auto_tolerance(dmap, k_sigma, opts.min_tolerance) if opts.tolerance is None
           else float(opts.tolerance))
    low = grow_level(dmap, tol, grow)
    high: float | np.ndarray = tol
    if opts.tolerance is None and opts.inside_min_tolerance is not None:
        tol_in = min(tol, auto_tolerance(dmap, k_sigma, float(opts.inside_min_tolerance),
                                         sigma=dmap.map_sigma))
        if tol_in < tol:
            rows = damaged[:, None]
            high = np.where(rows, np.float32(tol_in), np.float32(tol))
            low = np.where(rows, grow_level(dmap, tol_in, grow), low)
    return tol, high, low


def _one_bin_across(residual: np.ndarray, labels: np.ndarray, lab: int,
                    box: tuple[slice, slice], sign: int, depth: float, sigma: float) -> str:
    """"angle" or "z" when the region is one bin wide in that direction where it is deeper
    than :data:`NARROW_LEVEL` of its depth (the median over its rows, or columns), else "".

    A groove narrower than a bin is averaged with the surface beside it in every bin it
    crosses; the map cannot say how deep its floor is. Only judged on regions deeper than
    :data:`NARROW_MIN_SIGMA` map sigmas (``sigma``), where that level stands out of the
    noise: in a shallower one, single bins above it are noise, not a groove.
    """
    if not depth > NARROW_MIN_SIGMA * sigma:
        return ""
    rows = box[0]
    with np.errstate(invalid="ignore"):
        core = (labels[rows] == lab) & (sign * residual[rows] > NARROW_LEVEL * depth)
    if np.count_nonzero(core) < NARROW_MIN_BINS:
        return ""
    per_row = core.sum(axis=1)
    per_col = core.sum(axis=0)
    if float(np.median(per_row[per_row > 0])) <= 1.0:
        return "angle"
    if float(np.median(per_col[per_col > 0])) <= 1.0:
        return "z"
    return ""


def _peak_map(residual: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(2, n_slices, n_angles) residual averaged over 3 bins along z and along the angle.

    The deepest point of a range is read from these (the larger of the two at each bin): a
    3-bin mean cuts the noise of the maximum by sqrt(3) while a narrow scratch keeps its depth
    along its own direction. Only measured bins (``observed``) count in the means: an
    interpolated bin beside a pit crossed by one line repeats the pit's shallower neighbours,
    and with it the pit read 20-50 % shallow. NaN where none of the three is measured.
    """
    finite = np.isfinite(residual) & np.asarray(observed, bool)
    v = np.where(finite, residual, 0.0).astype(np.float64)
    w = finite.astype(np.float64)
    out = np.empty((2,) + residual.shape)
    for k, (axis, mode) in enumerate(((0, "nearest"), (1, "wrap"))):
        num = ndimage.uniform_filter1d(v, 3, axis=axis, mode=mode)
        den = ndimage.uniform_filter1d(w, 3, axis=axis, mode=mode)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[k] = np.where(den > 0, num / den, np.nan)
    return out


def _averaged_depth(dmap: DeviationMap, residual: np.ndarray, rows: slice, sub: np.ndarray,
                    sign: int, peak_depth: float) -> float:
    """Depth of a wide region from a mean over a window of measured bins, where that is sound.

    The largest 3-bin mean (``peak_depth``) over a region of hundreds of bins is its deepest
    noise as much as its deepest point: on the evaluation scans it read dents, bumps and flats
    ~2 map sigmas too deep. Here the residual is averaged over the measured bins within
    :data:`DEPTH_WINDOW` (at most :data:`DEPTH_WINDOW_FRACTION` of the region's median width
    along z and around the axis, so a narrow scratch is not averaged with its surroundings)
    and the largest such mean in the region, over at least :data:`DEPTH_MIN_BINS` measured
    bins, is the depth, provided the 3-bin peak lies within :data:`DEPTH_NOISE_SIGMA` map
    sigmas of it: then the difference is noise. A larger difference is a real peak the window
    is too wide for (a deep pit, a steep-walled gouge) and ``peak_depth`` stands, as it does
    for a region too narrow for any window.
    """
    sigma = dmap.map_sigma
    if not (math.isfinite(sigma) and sigma > 0 and math.isfinite(peak_depth)):
        return peak_depth
    arc = dmap.radius * dmap.angle_step
    width_arc = float(np.median(sub.sum(axis=1)[sub.any(axis=1)])) * arc
    width_z = float(np.median(sub.sum(axis=0)[sub.any(axis=0)])) * dmap.slice_pitch
    reach = min(DEPTH_WINDOW, DEPTH_WINDOW_FRACTION * min(width_arc, width_z))
    hz, hc = int(reach / dmap.slice_pitch), int(reach / arc)
    if hz == 0 and hc == 0:
        return peak_depth
    lo, hi = max(0, rows.start - hz), min(dmap.n_slices, rows.stop + hz)
    block = residual[lo:hi]
    measured = dmap.observed[lo:hi] & np.isfinite(block)
    v = np.where(measured, sign * block, 0.0).astype(np.float64)
    size = (2 * hz + 1, 2 * min(hc, dmap.angle_bins // 2) + 1)
    num = ndimage.uniform_filter(v, size, mode=("nearest", "wrap"))
    den = ndimage.uniform_filter(measured.astype(np.float64), size, mode=("nearest", "wrap"))
    n = den * (size[0] * size[1])
    inside = np.zeros(block.shape, bool)
    inside[rows.start - lo:rows.stop - lo] = sub
    inside &= n >= DEPTH_MIN_BINS - 1e-6
    if not inside.any():
        return peak_depth
    mean = float((num[inside] / den[inside]).max())
    return mean if peak_depth - mean <= DEPTH_NOISE_SIGMA * sigma else peak_depth


def _region_range(dmap: DeviationMap, residual: np.ndarray, peak: np.ndarray,
                  labels: np.ndarray, lab: int, box: tuple[slice, slice], sign: int,
                  prob: np.ndarray) -> report.DamageRange:
    """One DamageRange from one labelled region."""
    rows = box[0]
    sub = labels[rows] == lab  # full width: a wrapped region spans the seam
    vals = np.abs(residual[rows][sub]).astype(np.float64)
    at = sign * peak[:, rows][:, sub]
    # A region of interpolated bins alone (none measured) has no peak: its largest bin stands.
    deepest = float(np.nanmax(at)) if np.isfinite(at).any() else float(
        np.nanmax(sign * residual[rows][sub]))
    deepest = _averaged_depth(dmap, residual, rows, sub, sign, deepest)
    r0, r1 = rows.start, rows.stop - 1
    cols_occ = sub.any(axis=0)
    c0, c1 = circular_interval(cols_occ)
    step = dmap.angle_step
    if cols_occ.all():
        a_start, a_end = 0.0, _TWO_PI
    else:
        a_start, a_end = c0 * step, ((c1 + 1) * step) % _TWO_PI
    kind = report.DENT if sign < 0 else report.BUMP
    return report.DamageRange(
        kind=kind, z_start=float(dmap.z_edges[r0]), z_end=float(dmap.z_edges[r1 + 1]),
        angle_start=float(a_start),
        angle_end=float(a_end), max_depth=max(deepest, 0.0), mean_depth=float(vals.mean()),
        area=float(vals.size * dmap.bin_area), volume=float(vals.sum() * dmap.bin_area),
        slice_start=int(r0), slice_end=int(r1), confidence=float(np.mean(prob[r0:r1 + 1])),
        footprint=np.argwhere(sub) + np.array([rows.start, 0]))


def _angles_meet(r1: report.DamageRange, r2: report.DamageRange,
                 margin: float = math.radians(10.0)) -> bool:
    """Whether the angle intervals of two ranges overlap once each is widened by ``margin``
    (a range with equal ends is taken all the way round)."""
    widened = []
    for r in (r1, r2):
        width = (r.angle_end - r.angle_start) % _TWO_PI or _TWO_PI
        if width + 2 * margin >= _TWO_PI:
            return True
        widened.append((r.angle_start - margin, r.angle_end + margin))
    return angle_overlap(widened[0], widened[1]) > 0


def _edge_rows(covered: np.ndarray, a: int, b: int, reach: int) -> tuple[int, int]:
    """Of the uncovered slices ``a..b``, how many at the start and how many at the end lie
    within ``reach`` slices of a covered slice beyond that end (together at most all)."""
    n = b - a + 1
    lo = max(0, a - reach)
    before = np.flatnonzero(covered[lo:a])
    after = np.flatnonzero(covered[b + 1:b + 1 + reach])
    # A covered slice c before the run reaches slices a..c + reach; one after it, d - reach..b.
    first = min(int(before[-1]) + lo + reach - a + 1, n) if before.size else 0
    last = reach - int(after[0]) if after.size else 0
    return first, min(last, n - first)


def _fallback_range(dmap: DeviationMap, residual: np.ndarray, a: int, b: int, prob: np.ndarray,
                    low: np.ndarray, peak: np.ndarray) -> tuple[report.DamageRange, int]:
    """A range for damaged slices ``a..b`` that no region explains, and how many measured
    bins support it (:func:`_fallback_seed`).

    ``peak`` is :func:`_peak_map` over those slices: the depth is read from it, as for regions
    (where none of the region's bins is measured, from its largest bin).
    """
    block = residual[a:b + 1]
    finite = np.isfinite(block)
    if not finite.any():
        return report.DamageRange(
            kind=report.DENT, z_start=float(dmap.z_edges[a]), z_end=float(dmap.z_edges[b + 1]),
            angle_start=0.0, angle_end=_TWO_PI, slice_start=a, slice_end=b,
            confidence=float(np.mean(prob[a:b + 1]))), 0
    i, j, sign, support = _fallback_seed(dmap, block, a, b)
    with np.errstate(invalid="ignore"):
        grown, _ = label_wrapped(sign * block > low)
    lab = grown[i, j]
    region = grown == lab if lab > 0 else np.zeros_like(finite)
    region[i, j] = True
    vals = np.abs(block[region]).astype(np.float64)
    at = sign * peak[:, region]
    deepest = float(np.nanmax(at)) if np.isfinite(at).any() else math.nan
    c0, c1 = circular_interval(region.any(axis=0))
    step = dmap.angle_step
    full = bool(region.any(axis=0).all())
    return report.DamageRange(
        kind=report.DENT if sign < 0 else report.BUMP, z_start=float(dmap.z_edges[a]),
        z_end=float(dmap.z_edges[b + 1]), angle_start=0.0 if full else c0 * step,
        angle_end=_TWO_PI if full else ((c1 + 1) * step) % _TWO_PI,
        max_depth=max(deepest, 0.0) if math.isfinite(deepest) else float(vals.max()),
        mean_depth=float(vals.mean()),
        area=float(vals.size * dmap.bin_area), volume=float(vals.sum() * dmap.bin_area),
        slice_start=a, slice_end=b, confidence=float(np.mean(prob[a:b + 1])),
        footprint=np.argwhere(region) + np.array([a, 0])), support


def _fallback_seed(dmap: DeviationMap, block: np.ndarray, a: int, b: int
                   ) -> tuple[int, int, int, int]:
    """The bin ``(i, j)`` a fallback range of slices ``a..b`` (``block`` their residual) grows
    from, its sign, and how many measured bins of its columns stand out with it.

    The largest single deviation of the rows is an outlier as often as damage: a damage too
    sparse for a region (a groove crossed by a few lines, one measured bin each) still stands
    out at the same angle row after row. Each measured bin adds what it stands above
    :data:`FALLBACK_SEED_SIGMA` map sigmas, capped at :data:`FALLBACK_SEED_CAP` (noise adds
    about nothing, one wild bin no more than a damage's bin), summed per sign over a column and
    its neighbours along the rows, among the columns that hold a deviation of
    :data:`FALLBACK_MIN_SIGMA` (the least a fallback range is reported for); the seed is the
    largest deviation of that sign within the columns of most evidence. Without any such
    column it is the largest deviation of the rows.
    """
    finite = np.isfinite(block)
    mag = np.where(finite, np.abs(block), 0.0)
    i, j = np.unravel_index(int(np.argmax(mag)), mag.shape)
    support = 0
    sigma = dmap.map_sigma
    if math.isfinite(sigma) and sigma > 0:
        measured = finite & np.asarray(dmap.observed[a:b + 1], bool)
        with np.errstate(invalid="ignore"):
            norm = np.where(measured, block / np.float32(sigma), 0.0)
        best, pick = 0.0, None
        for sign in (1, -1):
            gain = np.clip(sign * norm - FALLBACK_SEED_SIGMA, 0.0, FALLBACK_SEED_CAP).sum(axis=0)
            gain = gain + np.roll(gain, 1) + np.roll(gain, -1)
            # Only columns holding a deviation a fallback range may be reported for (else an
            # arm's offset summed over the rows could outweigh the one deep bin of a pit).
            tall = (np.where(finite, sign * block, 0.0) >= FALLBACK_MIN_SIGMA * sigma).any(axis=0)
            gain = np.where(widen(tall), gain, 0.0)
            c = int(np.argmax(gain))
            if gain[c] > best:
                best, pick = float(gain[c]), (sign, c)
        if pick is not None:
            sign, c = pick
            cols = np.zeros(block.shape[1], bool)
            cols[c] = True
            cols = widen(cols)
            cand = np.where(finite & cols[None, :], sign * block, -np.inf)
            i, j = np.unravel_index(int(np.argmax(cand)), cand.shape)
            support = int(np.count_nonzero(sign * norm[:, cols] > FALLBACK_SEED_SIGMA))
    return int(i), int(j), -1 if block[i, j] < 0 else 1, support

