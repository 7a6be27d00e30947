"""Per laser line cleaning of many lines at once (a bag read offline): :func:`clean_lines`
gives each line the mask and counts ``lines.clean_line_mask`` gives it, without numpy's
per-call cost per line. Metres.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage

from damage_inspection.clean.arrays import (
    as_points,
    dot_cols,
    dot_rows,
    finite_rows,
    select_rows,
)
from damage_inspection.clean.line_features import (
    CHAIN_REACH,
    MAX_GHOST_RUN,
    SPACING_WINDOW,
    may_have_layers,
    window_verdicts,
)
from damage_inspection.clean.lines import LineCleanStats, LineOptions
from damage_inspection.core.robust import MAD_TO_SIGMA

# clean_lines does to each line what clean_line_mask does, with array operations over a batch
# of lines. Per-line quantities (spacing, noise, thresholds) are (L,) arrays, per-point ones
# hold the batch's points in line order, line ``l`` at ``off[l]:off[l + 1]``, mostly as (3, M)
# coordinate columns. The masks are exactly the per-line ones because every step is the same
# arithmetic: element-wise operations give the same bits wherever an element sits in an array,
# dot products are summed in one order (dot_rows / dot_cols), medians are selections, and
# the three BLAS products of the spike test (mean, scatter matrix, projection) are still made
# line by line, on the same (m, 3) arrays as clean_line_mask makes them.

#: Points per batch of :func:`clean_lines`: enough to amortise numpy's per-call cost, few
#: enough for a batch's temporaries to stay in cache (of 2^15, 2^16 and 2^17, 2^16 was the
#: fastest on the lines of a simulated 10 M-point scan, 1.2 k points each).
LINE_BATCH_POINTS = 1 << 16


@dataclass
class LineBatchStats:
    """Per-line counts of :func:`clean_lines`, one entry per line (see
    :class:`lines.LineCleanStats`).

    Attributes
    ----------
    input_count, non_finite, spikes, fragments, ghosts, kept : (L,) int64
    spacing, noise : (L,) float64, metres (NaN where the line was too short to tell)
    """

    input_count: np.ndarray
    non_finite: np.ndarray
    spikes: np.ndarray
    fragments: np.ndarray
    ghosts: np.ndarray
    kept: np.ndarray
    spacing: np.ndarray
    noise: np.ndarray

    @classmethod
    def empty(cls, lengths: np.ndarray) -> LineBatchStats:
        """Stats of lines of ``lengths`` points that nothing has been dropped from yet."""
        n = lengths.size
        return cls(np.asarray(lengths, dtype=np.int64).copy(),
                   *[np.zeros(n, dtype=np.int64) for _ in range(5)],
                   np.full(n, math.nan), np.full(n, math.nan))

    def __len__(self) -> int:
        return int(self.input_count.size)

    def line(self, i: int) -> LineCleanStats:
        """Line ``i`` as :func:`lines.clean_line_mask` counts it."""
        return LineCleanStats(
            input_count=int(self.input_count[i]), non_finite=int(self.non_finite[i]),
            spikes=int(self.spikes[i]), fragments=int(self.fragments[i]),
            kept=int(self.kept[i]), spacing=float(self.spacing[i]),
            noise=float(self.noise[i]), ghosts=int(self.ghosts[i]))

    def total(self) -> LineCleanStats:
        """The lines summed in order, as ``LineCleanStats.__add__`` sums them (spacing and
        noise are the last line's)."""
        last = len(self) - 1
        return LineCleanStats(
            input_count=int(self.input_count.sum()), non_finite=int(self.non_finite.sum()),
            spikes=int(self.spikes.sum()), fragments=int(self.fragments.sum()),
            kept=int(self.kept.sum()),
            spacing=float(self.spacing[last]) if last >= 0 else math.nan,
            noise=float(self.noise[last]) if last >= 0 else math.nan,
            ghosts=int(self.ghosts.sum()))

    def take(self, lines: slice) -> LineBatchStats:
        """The entries of ``lines`` only."""
        return LineBatchStats(*[getattr(self, f.name)[lines] for f in fields(self)])

    @classmethod
    def concatenate(cls, parts: list[LineBatchStats]) -> LineBatchStats:
        if not parts:
            return cls.empty(np.zeros(0, dtype=np.int64))
        return cls(*[np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)])


def _offsets(lengths: np.ndarray) -> np.ndarray:
    """(L + 1,) int64: where each of L consecutive runs of ``lengths`` starts, then the total."""
    out = np.zeros(lengths.size + 1, dtype=np.int64)
    np.cumsum(lengths, out=out[1:])
    return out


def _run_counts(flags: np.ndarray, off: np.ndarray) -> np.ndarray:
    """(L,) True flags in each run ``off[l]:off[l + 1]``; ``flags`` may stop short of
    ``off[-1]`` (the missing ones are False)."""
    c = np.zeros(int(off[-1]) + 1, dtype=np.int32 if off[-1] < 2**31 else np.int64)
    np.cumsum(flags, out=c[1:flags.size + 1])
    c[flags.size + 1:] = c[flags.size]
    return (c[off[1:]] - c[off[:-1]]).astype(np.int64)


def _run_medians(values: np.ndarray, off: np.ndarray, empty: float = math.nan) -> np.ndarray:
    """(L,) upper median (:func:`median_of`) of each run of ``values``, ``empty`` for an empty
    run. Partitions ``values`` in place."""
    bounds = off.tolist()
    out = [empty] * (len(bounds) - 1)
    for i in range(len(out)):
        a, b = bounds[i], bounds[i + 1]
        if b > a:
            x = values[a:b]
            k = (b - a) // 2
            x.partition(k)
            out[i] = x[k]
    return np.array(out, dtype=np.float64)


def _medians_where(values: np.ndarray, flags: np.ndarray, off: np.ndarray,
                   empty: float = math.nan) -> np.ndarray:
    """(L,) :func:`_run_medians` of the flagged values of each run."""
    return _run_medians(values[flags[:values.size]], _offsets(_run_counts(flags, off)), empty)


def _median5(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, e: np.ndarray
             ) -> np.ndarray:
    """Element-wise median of five arrays: :func:`running_median`'s min/max network."""
    lo = np.maximum(np.minimum(a, b), np.minimum(c, d))
    hi = np.minimum(np.maximum(a, b), np.maximum(c, d))
    return np.maximum(np.minimum(lo, hi), np.minimum(np.maximum(lo, hi), e))


def _run_running_median(v: np.ndarray, off: np.ndarray, size: int) -> np.ndarray:
    """:func:`running_median` of each run ``v[off[l]:off[l + 1]]`` ("nearest" edges), for
    all runs at once: the median over shifted views of the whole array, then again for the
    ``size // 2`` values at either end of each run, their windows clipped to the run. Each
    value is a median of the same values as per run, so the same value."""
    n = v.size
    h = size // 2
    out = np.empty(n)
    if n > 2 * h:
        if size == 5:
            out[2:-2] = _median5(v[:-4], v[1:-3], v[2:-2], v[3:-1], v[4:])
        else:
            out[h:-h] = ndimage.median_filter(v, size=size, mode="nearest")[h:-h]
    lengths = np.diff(off)
    full = lengths > 0
    r = np.arange(h)
    fix = np.unique(np.concatenate([(off[:-1][full][:, None] + r).ravel(),
                                    (off[1:][full][:, None] - 1 - r).ravel()]))
    fix = fix[fix < n]
    run = np.searchsorted(off, fix, side="right") - 1
    win = np.clip(fix[:, None] + np.arange(-h, h + 1), off[run][:, None],
                  (off[run + 1] - 1)[:, None])
    if size == 5:
        out[fix] = _median5(*(v[win[:, k]] for k in range(5)))
    else:
        out[fix] = np.partition(v[win], h, axis=1)[:, h]
    return out


def _sq_steps(x: np.ndarray, k: int) -> np.ndarray:
    """Squared lengths of the ``k``-point steps of (3, M) columns, as :func:`dot_rows`."""
    d = x[:, k:] - x[:, :-k]
    np.multiply(d, d, out=d)
    s = d[0] + d[2]
    s += d[1]
    return s


def _step_lengths(x: np.ndarray, k: int) -> np.ndarray:
    """Lengths of the ``k``-point steps of (3, M) columns (``sqrt`` of :func:`_sq_steps`)."""
    s = _sq_steps(x, k)
    return np.sqrt(s, out=s)


def _line_noise_batch(x: np.ndarray, off: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """:func:`line_features.line_noise` of the given lines of (3, M) columns ``x``."""
    m = np.diff(off)[lines]
    noise = np.zeros(lines.size)
    big = m >= 5
    if not big.any():
        return noise
    mb = m[big]
    stride = np.clip(mb // 200, 1, 8)
    count = (mb - 4 + stride - 1) // stride  # len(range(2, m - 2, stride))
    coff = _offsets(count)
    k = np.arange(int(coff[-1])) - np.repeat(coff[:-1], count)
    ci = np.repeat(off[lines[big]] + 2, count) + np.repeat(stride, count) * k
    c = x[:, ci]
    dd = x[:, ci - 1] - 2.0 * c + x[:, ci + 1]
    dd2 = x[:, ci - 2] - 2.0 * c + x[:, ci + 2]
    small = np.minimum(dot_cols(dd, dd), dot_cols(dd2, dd2))
    noise[big] = np.sqrt(_run_medians(small, coff)) / (0.6 * math.sqrt(6.0) / MAD_TO_SIGMA)
    return noise


def _may_have_layers_batch(p: np.ndarray, x: np.ndarray, step1: np.ndarray, off: np.ndarray,
                           inside1: np.ndarray, jump: np.ndarray) -> np.ndarray:
    """:func:`line_features.may_have_layers` of every line (its floor ``jump``; inf: False),
    (L,) bool.

    ``p`` (M, 3) and ``x`` (3, M) are the points, ``step1`` (M - 1,) the lengths of their
    steps and ``inside1`` which steps stay in their line. The per-line test takes the signs of
    the steps' dot products from a BLAS product, which may round otherwise than
    :func:`dot_cols`: a line with a product too close to zero for its sign to be sure is
    decided by :func:`line_features.may_have_layers` itself.
    """
    n_lines = off.size - 1
    out = np.zeros(n_lines, dtype=bool)
    long = np.flatnonzero((step1 > np.repeat(jump, np.diff(off))[:-1]) & inside1)
    owner = np.searchsorted(off, long, side="right") - 1
    count = np.bincount(owner, minlength=n_lines)
    out[count > 256] = True
    test = (count >= 2) & (count <= 256)
    keep = test[owner]
    long, owner = long[keep], owner[keep]
    dirs = x[:, long + 1] - x[:, long]
    # Every pair of long steps of one line at most MAX_GHOST_RUN + 1 apart: step t with the
    # steps after it up to reach[t] (the key keeps lines apart).
    key = long + owner * (int(off[-1]) + MAX_GHOST_RUN + 2)
    reach = np.searchsorted(key, key + MAX_GHOST_RUN + 1, side="right")
    n_after = reach - np.arange(long.size) - 1
    ta = np.repeat(np.arange(long.size), n_after)
    tb = ta + 1 + (np.arange(ta.size) - np.repeat(_offsets(n_after)[:-1], n_after))
    da, db = dirs[:, ta], dirs[:, tb]
    dot = dot_cols(da, db)
    out[owner[ta[dot < 0.0]]] = True
    unsure = np.zeros(n_lines, dtype=bool)
    unsure[owner[ta[np.abs(dot) <= 1e-12 * dot_cols(np.abs(da), np.abs(db))]]] = True
    for i in np.flatnonzero(unsure).tolist():
        a, b = int(off[i]), int(off[i + 1])
        out[i] = may_have_layers(p[a:b], step1[a:b - 1], float(jump[i]))
    return out


def _ghost_masks(p: np.ndarray, x: np.ndarray, off: np.ndarray, cliff: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`line_features.ghost_mask` of every line (``p`` (M, 3), ``x`` (3, M) the same
    points, line ``l`` at ``off[l]:off[l + 1]``) in one pass: windows and chains end at a
    line's ends."""
    n = p.shape[0]
    ghost = np.zeros(n, dtype=bool)
    spike = np.zeros(n, dtype=bool)
    lengths = np.diff(off)
    if n < 4:
        return ghost, spike
    line = np.repeat(np.arange(lengths.size), lengths)
    d = x[:, 1:] - x[:, :-1]
    inside = (line[1:] == line[:-1]) & (lengths[line[1:]] >= 4)
    cliffs = np.flatnonzero((np.sqrt(dot_cols(d, d)) > cliff[:-1]) & inside)
    pair = line[cliffs[1:]] == line[cliffs[:-1]]
    pair &= dot_cols(d[:, cliffs[:-1]], d[:, cliffs[1:]]) < 0.0
    pair &= cliffs[1:] - cliffs[:-1] <= MAX_GHOST_RUN + 1
    if not pair.any():
        return ghost, spike
    steep = np.zeros(n - 1, dtype=bool)
    steep[cliffs[:-1][pair]] = True
    steep[cliffs[1:][pair]] = True
    w = MAX_GHOST_RUN // 2 + CHAIN_REACH + 1
    c = np.zeros(n, dtype=np.int64)
    np.cumsum(steep, out=c[1:])
    s0 = off[:-1][line]
    i = np.arange(n) - s0
    m_pt = lengths[line]
    active = (c[s0 + np.minimum(i + w, m_pt - 1)] - c[s0 + np.maximum(i - w - 1, 0)] > 0)
    active &= m_pt >= 4
    sub = np.flatnonzero(active)
    q = x[:, sub]
    sub_line = line[sub]
    # Windows end at a gap between active points and at a line's end; the candidate tests
    # are made on (k, 3) rows as in ghost_mask.
    ghost[sub], spike[sub] = window_verdicts(
        p[sub], lambda k: _step_lengths(q, k), cliff[sub],
        (np.diff(sub) > 1) | (sub_line[1:] != sub_line[:-1]), lengths[sub_line] // 2)
    return ghost, spike


def _within(off: np.ndarray, k: int, size: int) -> np.ndarray:
    """(size,) bool: True at ``i`` where points ``i`` and ``i + k`` are in the same run of
    ``off`` (the steps of ``k`` points that stay in their line)."""
    inside = np.ones(size, dtype=bool)
    starts, ends = off[:-1], off[1:]
    for j in range(1, k + 1):
        pos = ends - j
        inside[pos[(pos >= starts) & (pos < size)]] = False
    return inside


def _clean_line_batch(pts: np.ndarray, lengths: np.ndarray, spike_sigma: float,
                      spike_spacing: float, spike_window: int, gap_factor: float,
                      min_fragment: int, ghost_spacing: float
                      ) -> tuple[np.ndarray, LineBatchStats]:
    """:func:`clean_lines` of one batch: ``pts`` (N, 3) holds lines of ``lengths`` points.

    The blocks and names follow :func:`lines.clean_line_mask`'s.
    """
    stats = LineBatchStats.empty(lengths)
    n = pts.shape[0]
    in_off = _offsets(lengths)
    if n == 0:
        return np.zeros(0, dtype=bool), stats
    finite = finite_rows(pts)
    m = _run_counts(finite, in_off)
    stats.non_finite[:] = lengths - m
    idx = None if m.sum() == n else np.flatnonzero(finite)
    p = (pts if idx is None else pts[idx]).astype(np.float64, copy=False)
    off = _offsets(m)

    # -- second layers, on lines of at least max(spike_window, 4) points
    in_g = m >= max(spike_window, 4)
    if in_g.any():
        x = np.ascontiguousarray(p.T)
        step1 = _step_lengths(x, 1)
        steps = _step_lengths(x, 2)
        np.minimum(step1[:-1], steps, out=steps)
        spacing = _medians_where(steps, _within(off, 2, steps.size) & (steps > 0.0), off,
                                 empty=0.0)
        floor = ghost_spacing * spacing
        inside1 = _within(off, 1, step1.size)
        over = _run_counts((step1 > np.repeat(floor, m)[:-1]) & inside1, off)
        gate = np.flatnonzero(in_g & (spacing > 0.0) & (over >= 2))
        jump = np.full(m.size, math.inf)
        jump[gate] = np.maximum(spike_sigma * _line_noise_batch(x, off, gate), floor[gate])
        may = _may_have_layers_batch(p, x, step1, off, inside1, jump)
        if may.any():
            gm = np.flatnonzero(may)
            mm = m[gm]
            moff = _offsets(mm)
            at = np.arange(int(moff[-1])) + np.repeat(off[gm] - moff[:-1], mm)
            # Local spacing: the running median of [steps[0], steps..., steps[-1]] (m values;
            # a line has m - 2 steps) with "nearest" edges, as in clean_line_mask.
            start = np.repeat(off[gm], mm)
            e = steps[np.clip(at - 1, start, start + np.repeat(mm - 3, mm))]
            local = _run_running_median(e, moff, SPACING_WINDOW)
            cliff = np.maximum(ghost_spacing * local, np.repeat(jump[gm], mm))
            ghost, spike = _ghost_masks(p[at], x[:, at], moff, cliff)
            off_pts = ghost | spike
            if off_pts.any():
                stats.ghosts[gm] = _run_counts(ghost, moff)
                stats.spikes[gm] = _run_counts(spike, moff)
                kept = np.ones(p.shape[0], dtype=bool)
                kept[at[off_pts]] = False
                p = select_rows(p, kept)
                idx = np.flatnonzero(kept) if idx is None else idx[kept]
                m = m - _run_counts(~kept, off)
                off = _offsets(m)
        del x, steps, step1

    keep_f = np.ones(p.shape[0], dtype=bool)
    sl = np.flatnonzero(m >= spike_window)
    if sl.size:
        # -- spikes: the BLAS products line by line (as clean_line_mask), the rest at once
        centred = np.zeros_like(p)
        across = np.zeros((2, p.shape[0]))
        cov = np.empty((sl.size, 3, 3))
        bounds = off.tolist()
        ones = np.ones(int(m[sl].max()))
        for i, ln in enumerate(sl.tolist()):
            a, b = bounds[ln], bounds[ln + 1]
            pl = p[a:b]
            c = centred[a:b]
            np.subtract(pl, (ones[:b - a] @ pl) / (b - a), out=c)
            cov[i] = c.T @ c
        _, vecs = np.linalg.eigh(cov)
        for i, ln in enumerate(sl.tolist()):
            a, b = bounds[ln], bounds[ln + 1]
            across[:, a:b] = vecs[i][:, :2].T @ centred[a:b].T
        short_line = np.repeat(m < spike_window, m)
        delta = centred[1:] - centred[:-1]
        np.multiply(delta, delta, out=delta)
        steps = delta[:, 0] + delta[:, 2]  # dot_rows, in place
        steps += delta[:, 1]
        np.sqrt(steps, out=steps)
        del delta
        inside1 = _within(off, 1, steps.size)
        spacing = _medians_where(steps, inside1 & (steps > 0.0), off, empty=0.0)
        dev1 = across[1] - _run_running_median(across[1], off, spike_window)
        noise = MAD_TO_SIGMA * _run_medians(np.abs(dev1), off)
        dev0 = across[0] - np.repeat(_run_medians(across[0].copy(), off), m)
        filt = MAD_TO_SIGMA * _run_medians(np.abs(dev0), off) > 1.5 * noise
        if filt.any():
            f_pt = np.repeat(filt, m)
            rm0 = _run_running_median(across[0], off, spike_window)
            dev0[f_pt] = across[0][f_pt] - rm0[f_pt]
            del rm0, f_pt
        resid = np.hypot(dev0, dev1)
        del dev0, dev1, across
        noise = MAD_TO_SIGMA * _run_medians(resid.copy(), off)
        threshold = np.maximum(spike_sigma * noise, spike_spacing * spacing)
        spikes = resid > np.repeat(threshold, m)
        spikes &= np.repeat(threshold > 0.0, m)
        spikes[short_line] = False
        del resid
        stats.spikes[sl] += _run_counts(spikes, off)[sl]
        stats.spacing[sl], stats.noise[sl] = spacing[sl], noise[sl]

        # -- fragments, on lines with a spacing (a line without one keeps its spikes)
        fr = (m >= spike_window) & (spacing > 0.0)
        if fr.any():
            fr_pt = np.repeat(fr, m)
            keep_f[spikes & fr_pt] = False
            fr_pt &= keep_f
            k_pts = np.flatnonzero(fr_pt)
            nk = _run_counts(fr_pt, off)
            del fr_pt
            k_off = _offsets(nk)
            # Steps between consecutive kept points: where no spike was dropped between two,
            # the step is the one already measured (the same subtraction), else it is measured.
            cur, nxt = k_pts[:-1], k_pts[1:]
            ks = steps[cur]
            bridged = np.flatnonzero(nxt != cur + 1)
            dq = centred[nxt[bridged]] - centred[cur[bridged]]
            ks[bridged] = np.sqrt(dot_rows(dq, dq))
            ns = np.maximum(nk - 1, 0)
            limit = np.where(ns >= 9, gap_factor * spacing, math.inf)
            cand = np.flatnonzero((ks > np.repeat(limit, nk)[:-1])
                                  & _within(k_off, 1, ks.size))
            if cand.size:
                c_line = np.searchsorted(k_off, cand, side="right") - 1
                c_local = cand - k_off[c_line]
                win = k_off[c_line][:, None] + np.clip(c_local[:, None] + np.arange(-4, 5), 0,
                                                       (ns[c_line] - 1)[:, None])
                local_med = np.partition(ks[win], 4, axis=1)[:, 4]
                is_gap = ks[cand] > gap_factor * np.maximum(local_med, spacing[c_line])
                has_gap = np.bincount(c_line[is_gap], minlength=m.size) > 0
                if has_gap.any():
                    # Runs between gaps, numbered over the batch: a run starts at a line's
                    # first kept point and after each gap.
                    new_run = np.zeros(k_pts.size, dtype=bool)
                    new_run[k_off[:-1][nk > 0]] = True
                    new_run[cand[is_gap] + 1] = True
                    run = np.cumsum(new_run) - 1
                    short = np.bincount(run)[run] < min_fragment
                    short &= np.repeat(has_gap, nk)
                    keep_f[k_pts[short]] = False
                    stats.fragments[:] = _run_counts(short, k_off)
    if idx is None:
        keep = keep_f
    else:
        keep = np.zeros(n, dtype=bool)
        keep[idx[keep_f]] = True
    stats.kept[:] = _run_counts(keep, in_off)
    return keep, stats


def clean_lines(
    points: np.ndarray,
    line_starts: np.ndarray,
    options: LineOptions | None = None,
    *,
    batch_points: int = LINE_BATCH_POINTS,
) -> tuple[np.ndarray, LineBatchStats]:
    """:func:`lines.clean_line_mask` of many laser lines at once: the same masks and counts (for
    lines of a C-contiguous array, as the lines of a bag are: the per-line BLAS products
    depend on the memory layout).

    Parameters
    ----------
    points : (N, 3) float32 or float64, metres
        The lines one after another, each in line order.
    line_starts : (L,) int
        Index of each line's first point: non-decreasing, the first 0; line ``l`` is
        ``points[line_starts[l]:line_starts[l + 1]]``, the last one runs to N (empty lines
        are allowed).
    options : LineOptions, optional
        As for :func:`clean_line`.
    batch_points : int >= 1
        Lines are cleaned in batches of about this many points (a longer line alone).

    Returns
    -------
    keep : (N,) bool
    stats : LineBatchStats, one entry per line
    """
    pts = as_points(points)
    options = options or LineOptions()
    options.validate()
    if batch_points < 1:
        raise ValueError(f"batch_points must be >= 1, got {batch_points}")
    n = pts.shape[0]
    starts = np.asarray(line_starts, dtype=np.int64).reshape(-1)
    if (starts.size == 0 and n) or (starts.size and (
            starts[0] != 0 or starts[-1] > n or np.any(np.diff(starts) < 0))):
        raise ValueError("line_starts must be non-decreasing indices into points, the first 0")
    bounds = np.append(starts, n)
    batch_options = dataclasses.asdict(options) | {"spike_window": int(options.spike_window),
                                                   "min_fragment": int(options.min_fragment)}
    keep = np.zeros(n, dtype=bool)
    parts = []
    first = 0
    while first < starts.size:
        # Whole lines, up to batch_points points (one line at least).
        last = int(np.searchsorted(bounds, bounds[first] + batch_points, side="right")) - 1
        last = min(max(last, first + 1), starts.size)
        a, b = int(bounds[first]), int(bounds[last])
        keep[a:b], part = _clean_line_batch(pts[a:b], np.diff(bounds[first:last + 1]),
                                            **batch_options)
        parts.append(part)
        first = last
    return keep, LineBatchStats.concatenate(parts)
