"""Region-level evidence for a damage range, with the noise and its correlation measured from
the scan itself, and the false-discovery rate controlled over the scan's ranges.

Why: the classifier and the region finder say *where* a damage could be; whether the points
there show one is a question of statistics that must hold for any scanner. A range is kept only
if the deviation inside it is unlikely under the scan's own noise, searched over every place
on the map a region of that size could have been found.

The test (a scan statistic, Kulldorff 1997, with an empirical null):

1. **The statistic.** For a range with the box ``B`` of ``h`` slices by ``w`` angle bins around
   it, ``T(B)`` is the mean of ``sign * residual`` over the top ``f`` of the measured bins of
   ``B``, for ``f`` in :data:`TOP_FRACTIONS` (25 % and 5 %: a wide damage fills a quarter of
   its box, a thin scratch across a wide box a few per cent), where ``sign`` is -1 for a dent
   and +1 for a bump. A box larger than a :data:`MIN_SEARCH_BOXES`-th of the map's measured
   bins is tested by its best sub-box of that size. The same statistic is taken on both sides
   of the test, so the selection of the top bins is accounted for.
2. **The null, from the map.** ``T`` is computed on :data:`NULL_BOXES` boxes of the same size
   at random places on the same map, less those that meet the range's own box (the range is
   compared with the rest of the map). The per-point noise, the point density and the
   correlation between neighbouring bins (the scanner's line profile, pass-registration
   offsets, form error left by the fit) all enter without being modelled. The null's body is
   Gaussian: its median, and the larger of ``1.4826 * MAD`` and its 95th percentile's spread,
   give ``z = (T - median) / scale``. Beyond its 95th percentile its tail is exponential, with
   the rate the spacing of its 80th and 95th percentiles gives (the tail of a maximum-type
   statistic, heavier than a Gaussian's; boxes over a damage, up to a twentieth of the null,
   do not move it). A second round draws the null away from the ranges the first round found
   significant or far beyond the noise, so that one damage does not raise the others' null.
3. **The search.** The region finder looked everywhere; the chance that noise makes some box of
   that size reach ``T`` is ``1 - (1 - p)^N`` (Sidak), with ``p`` the null's tail at ``T`` and
   ``N`` the number of disjoint boxes of that size the map's measured bins hold, times the
   number of fractions tried (Bonferroni). That is the range's p-value.
4. **The false-discovery rate.** The ranges of one scan are kept by Benjamini-Hochberg at
   level ``alpha`` (:data:`DEFAULT_ALPHA`): the expected share of kept ranges that are noise is
   at most ``alpha``. With one candidate on a clean scan this is a per-scan false-alarm rate
   of ``alpha``.
5. **Enough points, enough effect.** A range whose box holds fewer than ``min_points``
   points in ``min_bins`` measured bins standing out by :data:`SUPPORT_SIGMA` map sigmas is
   not claimed (there is not enough to test), nor one
   below :data:`Z_FLOOR`, nor, on a map whose passes were not registered, one standing out by
   less than :data:`UNREGISTERED_MIN_EFFECT`.

Error rates: under the null a range passes with probability at most ``alpha`` per scan,
whatever the noise level or density, to the extent that the null's tail is as modelled. What
the test cannot see: a damage sampled by no point; a damage covering a large share of the map
(it is then the map's structure); deviations of the points that are real but not damage
(outlier clusters that survived the cleaning), which pass as damage would.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from damage_inspection.core.report import BUMP, DamageRange
from damage_inspection.core.robust import MAD_TO_SIGMA
from damage_inspection.detect.slicing import DeviationMap

#: Expected share of false ranges among the kept ones (Benjamini-Hochberg level).
DEFAULT_ALPHA = 0.01
#: Shares of a box's measured bins, from the top, that its statistic averages (each tried,
#: the p-value corrected for the number tried): a wide damage fills a quarter of its box, a
#: thin scratch across a wide box a few per cent.
TOP_FRACTIONS = (0.25, 0.05)
#: Random boxes of each size that make the null.
NULL_BOXES = 300
#: Least effect on a map whose passes were not registered, metres: the arm's volumetric
#: error (RS4: 40 um), what one pass's offset can raise a whole area by.
UNREGISTERED_MIN_EFFECT = 40e-6
#: A range standing out by this many map sigmas, and by OBVIOUS_EFFECT metres (the arm's
#: volumetric error), is left out of the second round's null whatever its p-value.
OBVIOUS_SIGMA = 10.0
OBVIOUS_EFFECT = 40e-6
#: A larger box is read at a fixed random subset of this many of its bins (speed; the same
#: subset for the range and its null).
MAX_BOX_BINS = 512
#: Least points, and measured bins, of a range's box standing out by SUPPORT_SIGMA map
#: sigmas for it to be claimed at all.
MIN_POINTS = 5
MIN_BINS = 3
SUPPORT_SIGMA = 3.0
#: Least z a range needs whatever its p-value (heavy tails of real maps).
Z_FLOOR = 3.0
#: Least number of disjoint boxes of its size the map must hold for a box to be tested as a
#: whole; a larger range is tested by the best box of the largest testable size inside it.
MIN_SEARCH_BOXES = 64
#: Scale floor, metres: float32 round-off of a radius; a noise-free map's scale is zero.
SCALE_FLOOR = 1e-8
#: The null's scale is at least its upper tail at this quantile over the Gaussian's.
TAIL_QUANTILE = 0.95
TAIL_Z = 1.6449
#: Beyond the quantile TAIL_START of the null, its tail is modelled as exponential, with
#: the rate the spacing of the quantiles TAIL_FROM and TAIL_START gives (a Gaussian null:
#: 0.58 of its sigma, 0.3 the least taken).
TAIL_START = 0.95
TAIL_FROM = 0.8
TAIL_LEAST_EXCESS = 0.3
#: Least boxes a null needs.
MIN_NULL_BOXES = 50
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class RangeEvidence:
    """What the points say about one range.

    Attributes
    ----------
    z : float
        The range's statistic in units of the null's scale (NaN: not testable).
    p_value : float
        Chance that noise alone makes some box of this size on this map reach ``z``.
    n_points, n_bins : int
        Points and measured bins of the range's box that stand out by :data:`SUPPORT_SIGMA`
        map sigmas: what the claim rests on.
    null_scale : float
        Scale of the statistic under the null, metres.
    search_boxes : int
        Disjoint boxes of this size on the map (the search the p-value corrects for).
    effect : float
        The statistic above the null's median, metres: how far the range's top bins stand out
        of what a box of its size holds elsewhere on the map.
    kept : bool
        Passed the Benjamini-Hochberg step and the point count.
    reason : str
        Why not, when not kept.
    """

    z: float
    p_value: float
    n_points: int
    n_bins: int
    null_scale: float
    search_boxes: int
    effect: float = math.nan
    kept: bool = False
    reason: str = ""


def _columns(dmap: DeviationMap, rng: DamageRange) -> np.ndarray:
    """Angle-bin indices a range's angular interval covers (wrapping through 0)."""
    n = dmap.angle_bins
    step = dmap.angle_step
    width = (rng.angle_end - rng.angle_start) % _TWO_PI
    if width == 0.0 or rng.angle_end - rng.angle_start >= _TWO_PI - 1e-12:
        return np.arange(n)
    first = int(math.floor(rng.angle_start / step + 1e-9))
    count = max(1, int(math.ceil(width / step - 1e-9)))
    return (first + np.arange(count)) % n


def _top_means(signed: np.ndarray, observed: np.ndarray,
               r0: np.ndarray, c0: np.ndarray, h: int, w: int, fraction: float,
               cols: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The statistic of many ``h`` x ``w`` boxes at once: for the box at rows ``r0..r0+h``
    and columns ``c0..c0+w`` (wrapping in angle; with ``cols``, the columns ``cols[c0..]``),
    the mean of the top ``ceil(fraction * m)`` of its ``m`` measured values.

    A box of more than :data:`MAX_BOX_BINS` bins is read at a fixed random subset of them
    (the same for every box of that size, so the range and its null stay one procedure; random
    rather than a regular sub-grid, which could miss every measured row of a sparse scan).

    Returns ``(stat, share)``, one entry a box: the statistic (NaN where ``m = 0``) and the
    share of the bins read that are measured.
    """
    n_cols = signed.shape[1]
    dr, dc = np.divmod(np.arange(h * w), w)
    if h * w > MAX_BOX_BINS:
        pick = np.sort(np.random.default_rng(h * 100_003 + w).choice(h * w, MAX_BOX_BINS,
                                                                      replace=False))
        dr, dc = dr[pick], dc[pick]
    rr = r0[:, None] + dr[None, :]
    cc = c0[:, None] + dc[None, :]
    cc = cols[cc] if cols is not None else cc % n_cols
    n_read = dr.size
    obs = observed[rr, cc]
    vals = np.where(obs, signed[rr, cc], -np.inf)
    m = obs.sum(axis=1)
    k = np.minimum(np.maximum(1, np.ceil(fraction * m).astype(np.int64)), n_read)
    top = -np.sort(-vals, axis=1)
    sums = np.cumsum(np.where(np.isfinite(top), top, 0.0), axis=1, dtype=np.float64)
    stat = np.where(m > 0, sums[np.arange(r0.size), k - 1] / k, np.nan)
    return stat, m / n_read


def _need(h: int, w: int, measured_share: float) -> float:
    """Least share of measured bins a box of ``h`` x ``w`` must hold to be compared: a quarter
    of the map's share (sparse maps measure one slice in a few), and at least one bin."""
    return max(1.0 / (h * w), 0.25 * measured_share)


def _null(signed: np.ndarray, observed: np.ndarray, h: int, w: int,
          rng: np.random.Generator, fraction: float, boxes: int, need: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The statistic of up to ``boxes`` random ``h`` x ``w`` boxes, each with at least the
    share ``need`` of its bins measured, with each box's first row and column."""
    n_rows, n_cols = signed.shape
    h = min(h, n_rows)
    w = min(w, n_cols)
    r0 = rng.integers(0, n_rows - h + 1, size=2 * boxes)
    c0 = rng.integers(0, n_cols, size=2 * boxes)
    stat, share = _top_means(signed, observed, r0, c0, h, w, fraction)
    ok = np.flatnonzero((share >= need) & np.isfinite(stat))[:boxes]
    return stat[ok], r0[ok], c0[ok]


def _outside(r0: np.ndarray, c0: np.ndarray, h: int, w: int, rows: slice, cols: np.ndarray,
             n_cols: int) -> np.ndarray:
    """Which of the ``h`` x ``w`` boxes at ``(r0, c0)`` do not meet the range's box: the range
    is compared with the rest of the map, not with itself."""
    in_rows = (r0 < rows.stop) & (r0 + h > rows.start)
    mine = np.zeros(n_cols, bool)
    mine[cols] = True
    in_cols = mine[(c0[:, None] + np.arange(w)[None, :]) % n_cols].any(axis=1)
    return ~(in_rows & in_cols)


def _testable_size(h: int, w: int, measured: int, min_search: int) -> tuple[int, int]:
    """The box size a range of ``h`` x ``w`` bins is tested at: itself, or shrunk alike in
    both directions until the map holds ``min_search`` disjoint boxes of it; each side then
    rounded down to a step of a geometric series (ratio about 1.4), so that ranges of about
    one size share one null."""
    if h * w * min_search > measured:
        f = math.sqrt(max(measured, 1) / (min_search * h * w))
        h, w = max(1, int(h * f)), max(1, int(w * f))
    return _floor_step(h), _floor_step(w)


def _floor_step(n: int) -> int:
    """The largest of 1, 2, 3, 4, 5, 7, 10, 14, 20, ... (ratio sqrt 2) not above ``n``."""
    if n <= 4:
        return n
    k = math.floor(2.0 * math.log2(n / 5.0) + 1e-9)
    step = int(round(5.0 * 2.0 ** (k / 2.0)))
    return min(n, step)


def _best_sub_box(signed: np.ndarray, observed: np.ndarray, rows: slice, cols: np.ndarray,
                  bh: int, bw: int, fraction: float, need: float) -> float:
    """The largest statistic of a ``bh`` x ``bw`` box inside the range's box (steps of half a
    box); NaN when no box has the share ``need`` of its bins measured (a box as large as the
    range is taken with whatever it holds)."""
    h, w = rows.stop - rows.start, cols.size
    bh, bw = min(bh, h), min(bw, w)
    r0 = np.arange(rows.start, rows.stop - bh + 1, max(1, bh // 2))
    c0 = np.arange(0, w - bw + 1, max(1, bw // 2))
    r0, c0 = (a.ravel() for a in np.meshgrid(r0, c0, indexing="ij"))
    stat, share = _top_means(signed, observed, r0, c0, bh, bw, fraction, cols)
    ok = np.isfinite(stat) & ((share >= need) | (bh >= h and bw >= w))
    return float(np.max(stat[ok])) if ok.any() else math.nan


def _support(data: _MapData, sign: int, rows: slice, cols: np.ndarray) -> tuple[int, int]:
    """Points and measured bins of the range's box that stand out by :data:`SUPPORT_SIGMA`
    map sigmas (any amount on a noise-free map): what the claim rests on."""
    block = data.signed[sign][rows][:, cols]
    level = SUPPORT_SIGMA * data.map_sigma if data.map_sigma > 0 else SCALE_FLOOR
    with np.errstate(invalid="ignore"):
        out = data.observed[rows][:, cols] & (block >= level)
    return int(data.counts[rows][:, cols][out].sum()), int(out.sum())


@dataclass(frozen=True)
class _Null:
    """The null of one box size: location and scale of its body, and its exponential tail."""

    median: float
    scale: float
    tail_start: float
    tail_mean_excess: float

    def p_value(self, stat: float) -> float:
        """Chance that one box of noise reaches ``stat``: beyond the null's
        :data:`TAIL_START` quantile an exponential tail (the generalized Pareto tail of a
        maximum-type statistic, shape 0, its mean excess measured from the null's own tail
        boxes), heavier than a Gaussian's; inside it, the Gaussian of the body."""
        if stat > self.tail_start:
            tail = 1.0 - TAIL_START
            return tail * math.exp(-(stat - self.tail_start) / self.tail_mean_excess)
        # ndtr(-z) is the Gaussian's upper tail (what scipy.stats.norm.sf computes), without
        # importing scipy.stats (0.4 s, a third of detect's start-up)
        return float(ndtr(-(stat - self.median) / self.scale))


def _null_of(null: np.ndarray) -> _Null | None:
    """The null's body and tail from the statistics of its boxes; None when too few boxes
    could be drawn. The scale is the MAD, or the upper tail where that is heavier than a
    Gaussian's (offsets between passes, form error: a share of the map raised together)."""
    if null.size < MIN_NULL_BOXES:
        return None
    med = float(np.median(null))
    scale = max(MAD_TO_SIGMA * float(np.median(np.abs(null - med))),
                (float(np.quantile(null, TAIL_QUANTILE)) - med) / TAIL_Z, SCALE_FLOOR)
    # The exponential tail's rate from the spacing of two upper quantiles, not from the very
    # top: boxes over a damage (up to a twentieth of them) do not move it.
    lo, start = (float(q) for q in np.quantile(null, (TAIL_FROM, TAIL_START)))
    mean_excess = max((start - lo) / math.log((1.0 - TAIL_FROM) / (1.0 - TAIL_START)),
                      TAIL_LEAST_EXCESS * scale)
    return _Null(med, scale, start, mean_excess)


@dataclass(frozen=True)
class _Settings:
    """How :func:`range_evidence` tests (its keyword arguments)."""

    top_fractions: tuple[float, ...]
    null_boxes: int
    min_points: int
    min_bins: int
    min_search: int


@dataclass
class _MapData:
    """What every round reads of the map, computed once."""

    signed: dict[int, np.ndarray]  # sign (-1 dent, +1 bump) -> sign * residual
    observed: np.ndarray
    counts: np.ndarray
    measured: int
    share: float  # measured share of the map's bins
    map_sigma: float  # noise of a bin's value, metres (0 or NaN: unknown)


def range_evidence(
    dmap: DeviationMap, ranges: list[DamageRange], *, seed: int = 0,
    top_fractions: tuple[float, ...] = TOP_FRACTIONS, null_boxes: int = NULL_BOXES,
    min_points: int = MIN_POINTS, min_bins: int = MIN_BINS,
    min_search: int = MIN_SEARCH_BOXES, strong_p: float = DEFAULT_ALPHA,
) -> list[RangeEvidence]:
    """The evidence (z, p-value, support) of each range on ``dmap`` (module docstring).

    Two rounds: the second draws its null boxes away from the ranges the first found
    significant (p below ``strong_p``, at most the FDR level) or that stand out beyond what
    noise and the arm make (:data:`OBVIOUS_SIGMA` map sigmas and :data:`OBVIOUS_EFFECT`), so
    that one damage does not raise the null of the others: two large gouges, each a tenth of
    the map, would otherwise hide each other. The p-values are not yet corrected over the ranges:
    :func:`fdr_keep` does that.
    """
    settings = _Settings(top_fractions, null_boxes, min_points, min_bins, min_search)
    residual = dmap.residual
    observed = dmap.observed & np.isfinite(residual)
    measured = int(observed.sum())
    share = measured / max(residual.size, 1)
    map_sigma = float(dmap.map_sigma) if math.isfinite(dmap.map_sigma) else 0.0
    data = _MapData({-1: -residual, 1: residual}, observed, dmap.counts, measured, share,
                    map_sigma)
    boxes = [(slice(int(r.slice_start), int(r.slice_end) + 1), _columns(dmap, r))
             for r in ranges]
    first = _evidence_round(data, ranges, boxes, observed, seed, settings)
    obvious = max(OBVIOUS_SIGMA * map_sigma, OBVIOUS_EFFECT)
    strong = [i for i, ev in enumerate(first) if ev.p_value < strong_p or ev.effect >= obvious]
    if not strong:
        return first
    null_observed = observed.copy()
    for i in strong:
        rows, cols = boxes[i]
        null_observed[rows, cols] = False
    return _evidence_round(data, ranges, boxes, null_observed, seed, settings)


def _evidence_round(data: _MapData, ranges: list[DamageRange],
                    boxes: list[tuple[slice, np.ndarray]], null_observed: np.ndarray,
                    seed: int, settings: _Settings) -> list[RangeEvidence]:
    """One round of :func:`range_evidence`, the null drawn from ``null_observed``'s bins."""
    gen = np.random.default_rng(seed)
    nulls: dict[tuple[int, int, int, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    fractions = settings.top_fractions
    n_cols = null_observed.shape[1]
    out: list[RangeEvidence] = []
    for rng, (rows, cols) in zip(ranges, boxes, strict=True):
        sign = 1 if rng.kind == BUMP else -1
        signed = data.signed[sign]
        bh, bw = _testable_size(rows.stop - rows.start, cols.size, data.measured,
                                settings.min_search)
        search = max(1, data.measured // (bh * bw))
        need = _need(bh, bw, data.share)
        n_points, n_bins = _support(data, sign, rows, cols)
        best: RangeEvidence | None = None
        for fraction in fractions:
            stat = _best_sub_box(signed, data.observed, rows, cols, bh, bw, fraction, need)
            if not math.isfinite(stat):
                continue
            key = (bh, bw, sign, fraction)
            if key not in nulls:
                nulls[key] = _null(signed, null_observed, bh, bw, gen, fraction,
                                   settings.null_boxes, need)
            null, r0, c0 = nulls[key]
            model = _null_of(null[_outside(r0, c0, bh, bw, rows, cols, n_cols)])
            if model is None:
                continue
            # The search over the map (Sidak) and over the fractions (Bonferroni), without
            # cancellation.
            p_box = model.p_value(stat)
            p_value = float(-np.expm1(search * np.log1p(-min(p_box, 1.0 - 1e-16))))
            p_value = min(1.0, p_value * len(fractions))
            if best is None or p_value < best.p_value:
                best = RangeEvidence(float((stat - model.median) / model.scale), p_value,
                                     n_points, n_bins, model.scale, search,
                                     float(stat - model.median))
        if best is None:
            best = RangeEvidence(math.nan, 1.0, n_points, n_bins, math.nan, search,
                                 reason="too few measured bins under it, or elsewhere on the "
                                        "map, to compare")
        elif n_points < settings.min_points or n_bins < settings.min_bins:
            best = dataclasses.replace(
                best, reason=f"{n_points} points in {n_bins} bins stand out: too few to test")
        out.append(best)
    return out


def fdr_keep(evidence: list[RangeEvidence], alpha: float = DEFAULT_ALPHA,
             z_floor: float = Z_FLOOR, min_effect: float = 0.0) -> list[RangeEvidence]:
    """Benjamini-Hochberg at level ``alpha`` over the ranges of one scan.

    Ranges with too few points, below ``z_floor``, or standing out by less than
    ``min_effect`` metres (on a map whose passes were not registered, the arm's offsets
    between passes raise whole areas by that much: :data:`UNREGISTERED_MIN_EFFECT`) are not
    kept whatever their p-value.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not (math.isfinite(min_effect) and min_effect >= 0.0):
        raise ValueError(f"min_effect must be a finite number >= 0 m, got {min_effect}")
    m = len(evidence)
    order = sorted(range(m), key=lambda i: evidence[i].p_value)
    passed = 0
    for rank, i in enumerate(order, start=1):
        if evidence[i].p_value <= alpha * rank / m:
            passed = rank
    keep = set(order[:passed])
    out = []
    for i, ev in enumerate(evidence):
        reason = ev.reason
        if not reason and not (math.isfinite(ev.z) and ev.z >= z_floor):
            reason = f"z {ev.z:.1f} below {z_floor:g}"
        if not reason and not ev.effect >= min_effect:
            reason = (f"stands out by {ev.effect * 1e6:.0f} um, less than the "
                      f"{min_effect * 1e6:.0f} um the passes' offsets can make")
        if not reason and i not in keep:
            reason = f"p {ev.p_value:.2g} not significant at FDR {alpha:g}"
        out.append(dataclasses.replace(ev, kept=not reason, reason=reason))
    return out
