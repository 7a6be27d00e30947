"""What the points of one laser line say about themselves: how noisy the line is
(:func:`line_noise`), whether it may hold two layers (:func:`may_have_layers`: a ghost
return beside the surface), and which of its points are ghosts or spikes
(:func:`ghost_mask`, :func:`window_verdicts`). The tests that :func:`lines.clean_line_mask`
(one line) and :func:`line_batches.clean_lines` (many at once) both make. Metres.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from damage_inspection.clean.arrays import dot_rows, median_of
from damage_inspection.core.robust import MAD_TO_SIGMA

#: Skip links of the per-line chains reach this many points ahead (two returns per camera
#: column interleave with a step of 2; 3 also bridges one stray point).
CHAIN_REACH = 3
#: A floating segment bounded by cliffs is judged as a ghost only up to this many points.
MAX_GHOST_RUN = 64
#: Points over which the local spacing of a line is a running median.
SPACING_WINDOW = 9


def line_noise(p: np.ndarray) -> float:
    """Robust per-point noise of an ordered line from its second differences, metres.

    The noise of a laser line is along the viewing ray, so ``p[i-1] - 2 p[i] + p[i+1]`` is
    about one-dimensional with variance 6 sigma^2 (curvature over two steps is far smaller).
    The smaller of that and the same over two-point steps is taken, so that two interleaved
    layers (see :func:`ghost_mask`) do not pass for noise; 0.6 is the ratio of the median of
    that minimum to the median of one of them for correlated normal noise.
    """
    if p.shape[0] < 5:
        return 0.0
    stride = int(np.clip(p.shape[0] // 200, 1, 8))  # a median needs no more than 200
    c = p[2:-2:stride]
    dd = p[1:-3:stride] - 2.0 * c + p[3:-1:stride]
    dd2 = p[:-4:stride] - 2.0 * c + p[4::stride]
    small = np.minimum(dot_rows(dd, dd), dot_rows(dd2, dd2))
    return math.sqrt(median_of(small)) / (0.6 * math.sqrt(6.0) / MAD_TO_SIGMA)


def may_have_layers(p: np.ndarray, step: np.ndarray, floor: float) -> bool:
    """Whether two steps of an ordered line longer than ``floor`` and of opposite direction
    lie within :data:`MAX_GHOST_RUN` + 1 points of each other (cheap gate of
    :func:`ghost_mask`). ``step`` (m-1,) is the length of each step, metres."""
    long_steps = np.flatnonzero(step > floor)
    if long_steps.size < 2:
        return False
    if long_steps.size > 256:
        return True
    d = p[long_steps + 1] - p[long_steps]
    close = np.abs(long_steps[:, None] - long_steps[None, :]) <= MAX_GHOST_RUN + 1
    return bool(np.any(close & (d @ d.T < 0.0)))


def chains(dist: np.ndarray, back: np.ndarray, cl: np.ndarray, seg_lo: np.ndarray,
            seg_hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """Chains of mutual nearest links along a line's points, and how each sits among the rest.

    ``dist[k-1, j]`` / ``back[k-1, j]`` are the lengths of the steps from point ``j`` to the
    ``k``-th point after / before it (inf across windows), ``cl`` each point's cliff level,
    ``seg_lo``/``seg_hi`` the first and last point of its window. Shared by the per-line and
    the batched ghost test. Returns ``lab, size, first, last, bad, short, has_before,
    has_after, before, after, bridged, contiguous`` (per point: ``lab``; per chain: the rest).
    """
    k_max, mq = dist.shape
    j = np.arange(mq)
    fk = np.argmin(dist, axis=0)
    fwd = j + fk + 1
    fd = dist[fk, j]
    bwd = j - np.argmin(back, axis=0) - 1
    fwd_c = np.minimum(fwd, mq - 1)
    link = (fd <= cl) & (fwd < mq) & (bwd[fwd_c] == j)
    # A chain is a path (one link out, one in, at most): its head is found by pointer
    # doubling along the links back, and numbers it.
    src = np.flatnonzero(link)
    root = np.arange(mq)
    root[fwd_c[src]] = src
    for _ in range(max(1, int(mq).bit_length())):
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    is_head = root == j
    lab = (np.cumsum(is_head) - 1)[root]
    n_lab = int(np.count_nonzero(is_head))
    size = np.bincount(lab, minlength=n_lab)
    first = np.flatnonzero(is_head)
    last = np.zeros(n_lab, dtype=np.int64)
    tails = np.flatnonzero(~link)
    last[lab[tails]] = tails
    has_before = first > seg_lo[first]
    has_after = last < seg_hi[last]
    before = lab[np.maximum(first - 1, 0)]
    after = lab[np.minimum(last + 1, mq - 1)]

    # Distance of each point to the nearest point of another chain within the reach.
    other = np.full(mq, np.inf)
    for k in range(1, k_max + 1):
        jj = np.minimum(j + k, mq - 1)
        other = np.minimum(other, np.where(lab[jj] != lab, dist[k - 1], np.inf))
        jj = np.maximum(j - k, 0)
        other = np.minimum(other, np.where(lab[jj] != lab, back[k - 1], np.inf))
    # Interleaved: most points have another chain's point within the reach; far: most of
    # those are beyond the cliff level from it.
    near_pt = np.isfinite(other)
    near = np.bincount(lab, weights=near_pt, minlength=n_lab)
    far = np.bincount(lab, weights=near_pt & (other > cl), minlength=n_lab)
    far = (near >= 0.5 * size) & (far >= 0.5 * near)
    contiguous = size == last - first + 1
    # Interleaved with a larger chain that runs on beyond it: that one is the surface.
    covered = (has_before & (last[before] > first) & (size[before] >= size)) | (
        has_after & (first[after] < last) & (size[after] >= size))
    bad = covered & ~contiguous & far
    bridged = has_before & has_after & (before == after) & (size[before] >= size) & far
    short = bridged & contiguous
    return (lab, size, first, last, bad, short, has_before, has_after, before, after, bridged,
            contiguous)


def ghost_runs(q: np.ndarray, a: np.ndarray, b: np.ndarray, cl: np.ndarray,
                seg_lo: np.ndarray, seg_hi: np.ndarray, run_size: np.ndarray) -> np.ndarray:
    """Which candidate runs ``q[a..b]`` (rows of one window) are ghost copies of the surface.

    ``cl`` is the cliff level per point, ``seg_lo``/``seg_hi`` each point's window bounds,
    ``run_size`` the points of each run. Shared by the per-line and the batched ghost test.
    """
    k_max = CHAIN_REACH
    pa, pb, pl, pr = q[a], q[b], q[a - 1], q[b + 1]
    j_in, j_out = pa - pl, pr - pb
    n_in = np.linalg.norm(j_in, axis=1)
    n_out = np.linalg.norm(j_out, axis=1)
    chord = pr - pl
    n_chord = np.linalg.norm(chord, axis=1)
    run = pb - pa
    n_run = np.linalg.norm(run, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        # Opposite: each cliff is the shift along the ray plus one step along the line,
        # so the two are 120 deg or more apart when the shift is at least two steps.
        ok = dot_rows(j_in, j_out) < -0.5 * n_in * n_out
        ok &= (n_in < 2.0 * n_out) & (n_out < 2.0 * n_in)  # similar
        ok &= (n_in > cl[a - 1]) & (n_out > cl[b])  # cliffs
        # The run fills the gap: a copy of the missing surface, about as long.
        step = 0.5 * (cl[a - 1] + cl[b + 1])
        ok &= np.abs(n_chord - n_run - step) <= step + 0.05 * n_run
        ok &= dot_rows(run, chord) > 0.95 * n_run * n_chord
        u = chord / n_chord[:, None]

        def along(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
            dq = q1 - q0
            return dot_rows(dq, u) > 0.7 * np.linalg.norm(dq, axis=1)

        # The surface on either side runs along the chord, and so do the run's ends.
        lo = np.maximum(a - 1 - k_max, seg_lo[a])
        hi = np.minimum(b + 1 + k_max, seg_hi[b])
        ok &= (lo < a - 1) & (hi > b + 1)
        ok &= along(q[lo], pl) & along(pr, q[hi])
        s = np.minimum(k_max, run_size - 1)
        ok &= along(pa, q[a + s]) & along(q[b - s], pb)
    return ok


def ghost_mask(p: np.ndarray, cliff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of an ordered line that lie off the line's surface: a second layer, or spikes.

    Parameters
    ----------
    p : (m, 3) float64, metres, in line order
    cliff : (m,) float64, metres
        A step from point ``i`` longer than ``cliff[i]`` is a cliff, not surface.

    Returns
    -------
    ghost, spike : (m,) bool each
        Second layers and floating runs; runs of one or two points the surface bridges.

    A laser-line scanner returns one point per camera column, so along a line the surface is
    one chain of points, each a short step from the next. Points are chained by
    mutual-nearest links reaching up to :data:`CHAIN_REACH` points ahead; these chains are
    not surface:

    - a chain interleaved with a larger one that runs on beyond it on one side at least:
      a second return beside the true one in the same columns (ghost, multipath); or a run
      of one or two points that the surrounding chain bridges (a spike). Dropped when most
      of its points are beyond the cliff level from every point of other chains nearby.
    - a contiguous run of at most :data:`MAX_GHOST_RUN` points (and half the line) between
      two cliffs of
      opposite direction and similar size, whose outer neighbours agree with each other:
      the chord between them continues the surface on either side and is as long as the
      run plus its two steps, and the run is parallel to it and runs along it at its ends.
      That is a copy of the missing piece of surface displaced along the viewing rays: a
      ghost that replaced the true returns. (A real feature with walls parallel to the rays
      looks the same to one line; the slicer's layer rule and other passes see real ones.)

    Only the points within reach of a cliff are examined (windows about the cliffs), so a
    clean line costs one pass.
    """
    m = p.shape[0]
    ghost = np.zeros(m, dtype=bool)
    spike = np.zeros(m, dtype=bool)
    if m < 4:
        return ghost, spike
    d = p[1:] - p[:-1]
    cliffs = np.flatnonzero(np.sqrt(dot_rows(d, d)) > cliff[:-1])
    # Every layer or run off the surface leaves it by a cliff and comes back by an opposite
    # one within the longest run; a dropout or the silhouette of a wide part does not.
    pair = dot_rows(d[cliffs[:-1]], d[cliffs[1:]]) < 0.0
    pair &= cliffs[1:] - cliffs[:-1] <= MAX_GHOST_RUN + 1
    if not pair.any():
        return ghost, spike
    steep = np.zeros(m - 1, dtype=bool)
    steep[cliffs[:-1][pair]] = True
    steep[cliffs[1:][pair]] = True
    # Windows: points within half the longest run (plus the reach) of a cliff step; a run
    # between two cliffs is then covered by their windows, which merge.
    w = MAX_GHOST_RUN // 2 + CHAIN_REACH + 1
    c = np.concatenate([[0], np.cumsum(steep)])
    i = np.arange(m)
    active = c[np.minimum(i + w, m - 1)] - c[np.maximum(i - w - 1, 0)] > 0
    sub = np.flatnonzero(active)
    q = p[sub]

    def steps(k: int) -> np.ndarray:
        d = q[k:] - q[:-k]
        return np.sqrt(dot_rows(d, d))

    bad, short = window_verdicts(q, steps, cliff[sub], np.diff(sub) > 1,
                                  np.full(sub.size, m // 2))
    ghost[sub] = bad
    spike[sub] = short
    return ghost, spike


def window_verdicts(rows: np.ndarray, steps: Callable[[int], np.ndarray], cliff: np.ndarray,
                     brk: np.ndarray, half_line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ghost and spike verdicts of the active points (windows about cliffs) of one or many
    lines, as :func:`ghost_mask` describes them.

    ``rows`` (q, 3) the points; ``steps(k)`` the lengths of their ``k``-point steps (each
    caller in its own layout); ``cliff`` (q,); ``brk`` (q - 1,) True where a window ends
    (a gap between active points, or a new line); ``half_line`` (q,) half the length of each
    point's line. Returns (q,) bool ghost and spike.
    """
    mq = rows.shape[0]
    seg = np.zeros(mq, dtype=np.int64)
    np.cumsum(brk, out=seg[1:])
    starts = np.flatnonzero(np.concatenate([[True], brk]))
    ends = np.concatenate([starts[1:] - 1, [mq - 1]])
    seg_lo, seg_hi = starts[seg], ends[seg]
    k_max = CHAIN_REACH
    dist = np.full((k_max, mq), np.inf)
    back = np.full((k_max, mq), np.inf)
    for k in range(1, k_max + 1):
        if mq <= k:
            break
        dk = steps(k)
        dk[seg[k:] != seg[:-k]] = np.inf  # no link between windows
        dist[k - 1, :mq - k] = dk
        back[k - 1, k:] = dk
    (lab, size, first, last, bad, short, has_before, has_after, before, after, bridged,
     contiguous) = chains(dist, back, cliff, seg_lo, seg_hi)
    # Contiguous runs between opposite cliffs whose outer neighbours agree.
    longest = np.minimum(MAX_GHOST_RUN, half_line[first])
    cand = np.flatnonzero(has_before & has_after & ~bridged & ~bad & (before != after)
                          & contiguous & (size <= longest) & (size >= 2))
    if cand.size:
        a, b = first[cand], last[cand]
        ok = ghost_runs(rows, a, b, cliff, seg_lo, seg_hi, size[cand])
        bad[cand[ok]] = True
    return bad[lab], short[lab]
