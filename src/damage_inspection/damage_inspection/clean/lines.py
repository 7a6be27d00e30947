"""Per laser line cleaning, as each line arrives.

The points of one laser line are ordered along the line, so non-finite points, isolated
spikes, tiny fragments left between dropouts and ghost returns are found in one vectorised
pass along the line (:func:`clean_line_mask`, :func:`clean_line`; the tests themselves are in
``line_features``). ``line_batches.clean_lines`` does the same to many lines at once (a bag
read offline), with the same masks and counts. Metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from damage_inspection.clean.arrays import (
    as_points,
    check_positive,
    dot_rows,
    finite_rows,
    median_of,
    running_median,
)
from damage_inspection.clean.line_features import (
    SPACING_WINDOW,
    ghost_mask,
    line_noise,
    may_have_layers,
)
from damage_inspection.core.robust import MAD_TO_SIGMA


@dataclass
class LineCleanStats:
    """Counts of one :func:`clean_line` call (or a sum of them: ``a + b``).

    ``spacing`` and ``noise`` are the line's median point spacing and robust noise estimate in
    metres (NaN when the line was too short to tell); in a sum they are those of the last line.
    ``ghosts`` counts points dropped as a second layer off the line's surface (see
    :func:`clean_line`).
    """

    input_count: int = 0
    non_finite: int = 0
    spikes: int = 0
    fragments: int = 0
    kept: int = 0
    spacing: float = math.nan
    noise: float = math.nan
    ghosts: int = 0

    @property
    def dropped(self) -> int:
        return self.non_finite + self.spikes + self.fragments + self.ghosts

    def __add__(self, other: LineCleanStats) -> LineCleanStats:
        return LineCleanStats(
            self.input_count + other.input_count,
            self.non_finite + other.non_finite,
            self.spikes + other.spikes,
            self.fragments + other.fragments,
            self.kept + other.kept,
            other.spacing,
            other.noise,
            self.ghosts + other.ghosts,
        )

    def as_counts(self) -> dict[str, int]:
        return {"non_finite": self.non_finite, "spike": self.spikes, "fragment": self.fragments,
                "ghost": self.ghosts}


@dataclass(frozen=True)
class LineOptions:
    """Settings of per-line cleaning (:func:`clean_line`, ``line_batches.clean_lines``).

    Attributes
    ----------
    spike_sigma, spike_spacing : float > 0
        A spike stands farther than ``max(spike_sigma * noise, spike_spacing * spacing)`` from
        the running median across the line; a ghost's cliff is a step beyond
        ``max(spike_sigma * noise, ghost_spacing * spacing)``.
    spike_window : odd int >= 3
        Points of the running median; up to ``spike_window // 2`` consecutive spikes are found.
    gap_factor : float > 0
        A gap is a step longer than this many local median spacings.
    min_fragment : int >= 1
        Runs of fewer points between gaps are fragments.
    ghost_spacing : float > 0
        See ``spike_sigma``.
    """

    spike_sigma: float = 6.0
    spike_spacing: float = 3.0
    spike_window: int = 5
    gap_factor: float = 5.0
    min_fragment: int = 5
    ghost_spacing: float = 2.0

    def validate(self) -> None:
        """Raise ValueError naming the first option out of its range."""
        check_positive("spike_sigma", self.spike_sigma)
        check_positive("spike_spacing", self.spike_spacing)
        check_positive("gap_factor", self.gap_factor)
        check_positive("ghost_spacing", self.ghost_spacing)
        w, f = self.spike_window, self.min_fragment
        if not (isinstance(w, (int, np.integer)) and w >= 3 and w % 2 == 1):
            raise ValueError(f"spike_window must be an odd integer >= 3, got {w}")
        if not (isinstance(f, (int, np.integer)) and f >= 1):
            raise ValueError(f"min_fragment must be an integer >= 1, got {f}")


def clean_line_mask(
    points: np.ndarray, options: LineOptions | None = None
) -> tuple[np.ndarray, LineCleanStats]:
    """Which points of one ordered laser line to keep; see :func:`clean_line`.

    Returns
    -------
    keep : (N,) bool
    stats : LineCleanStats
    """
    pts = as_points(points)
    options = options or LineOptions()
    options.validate()
    spike_sigma, spike_spacing = options.spike_sigma, options.spike_spacing
    spike_window, gap_factor = options.spike_window, options.gap_factor
    min_fragment, ghost_spacing = options.min_fragment, options.ghost_spacing

    n = pts.shape[0]
    finite = finite_rows(pts) if n else np.zeros(0, dtype=bool)
    n_finite = int(np.count_nonzero(finite))
    stats = LineCleanStats(input_count=n, non_finite=n - n_finite)
    idx = None if n_finite == n else np.flatnonzero(finite)
    p = (pts if idx is None else pts[idx]).astype(np.float64, copy=False)
    m = p.shape[0]
    if m >= max(spike_window, 4):
        # Second layers first: two returns in the same columns defeat a running median.
        # Spacing per column: where two layers interleave, a column's next point is two
        # steps on, so the shorter of the one- and two-point steps is taken.
        delta = p[1:] - p[:-1]
        step1 = np.sqrt(dot_rows(delta, delta))
        delta = p[2:] - p[:-2]
        steps = np.minimum(step1[:-1], np.sqrt(dot_rows(delta, delta)))
        positive = steps[steps > 0.0]
        spacing = median_of(positive) if positive.size else 0.0
        # Every cliff is longer than ``jump``, and a layer or run off the surface needs two
        # of them: a line without such a pair (most lines) needs no more.
        floor = ghost_spacing * spacing
        if spacing > 0.0 and np.count_nonzero(step1 > floor) >= 2:
            jump = max(spike_sigma * line_noise(p), floor)
        else:
            jump = math.inf
        if math.isfinite(jump) and may_have_layers(p, step1, jump):
            # Local spacing: it grows where the line runs steeply away from the scanner.
            local = ndimage.median_filter(np.concatenate([steps[:1], steps, steps[-1:]]),
                                          size=SPACING_WINDOW, mode="nearest")
            ghost, spike = ghost_mask(p, np.maximum(ghost_spacing * local, jump))
            off = ghost | spike
            if off.any():
                stats.ghosts = int(np.count_nonzero(ghost))
                stats.spikes = int(np.count_nonzero(spike))
                sub = np.flatnonzero(~off)
                idx = sub if idx is None else idx[sub]
                p = p[sub]
                m = p.shape[0]
    keep_f = np.ones(m, dtype=bool)

    if m >= spike_window:
        centred = p - (np.ones(m) @ p) / m  # gemv: numpy's axis-0 mean of (m, 3) is slow
        delta = centred[1:] - centred[:-1]
        steps = np.sqrt(dot_rows(delta, delta))
        positive = steps[steps > 0.0]
        spacing = median_of(positive) if positive.size else 0.0
        # Coordinates across the line (in the laser plane, and out of it). Along a line each of
        # them is locally monotonic or smooth, so a running median reproduces a surface point
        # and ignores up to window//2 consecutive spikes.
        _, vecs = np.linalg.eigh(centred.T @ centred)
        across = vecs[:, :2].T @ centred.T  # (2, m): the two smallest-variance directions
        # In the laser plane (the middle direction on a curved line): running median.
        dev1 = across[1] - running_median(across[1], spike_window)
        noise = MAD_TO_SIGMA * median_of(np.abs(dev1))
        # Out of it: a laser line is planar, so the coordinate is plain noise about a constant
        # and needs no filter; when it is not (a straight line, where the plane is undefined,
        # or a non-planar line) it is filtered like the other.
        dev0 = across[0] - median_of(across[0])
        if MAD_TO_SIGMA * median_of(np.abs(dev0)) > 1.5 * noise:
            dev0 = across[0] - running_median(across[0], spike_window)
        resid = np.hypot(dev0, dev1)
        noise = MAD_TO_SIGMA * median_of(resid)
        threshold = max(spike_sigma * noise, spike_spacing * spacing)
        spikes = resid > threshold if threshold > 0.0 else np.zeros(m, dtype=bool)
        n_spikes = int(np.count_nonzero(spikes))
        stats.spikes += n_spikes
        stats.spacing, stats.noise = spacing, noise

        if spacing > 0.0:
            # Fragments: runs between gaps, steps longer than gap_factor times the local
            # median spacing (only steps longer than gap_factor * spacing can be gaps, so the
            # local medians are taken at those alone).
            if n_spikes:
                keep_f &= ~spikes
                kept_idx = np.flatnonzero(keep_f)
                q = centred[kept_idx]
                delta = q[1:] - q[:-1]
                steps = np.sqrt(dot_rows(delta, delta))
            else:
                kept_idx = None
            cand = np.flatnonzero(steps > gap_factor * spacing)
            if cand.size and steps.size >= 9:
                window = np.clip(cand[:, None] + np.arange(-4, 5), 0, steps.size - 1)
                local = np.partition(steps[window], 4, axis=1)[:, 4]
                gaps = np.zeros(steps.size, dtype=bool)
                gaps[cand[steps[cand] > gap_factor * np.maximum(local, spacing)]] = True
                if gaps.any():
                    run_id = np.concatenate(([0], np.cumsum(gaps)))
                    short = np.bincount(run_id)[run_id] < min_fragment
                    keep_f[short if kept_idx is None else kept_idx[short]] = False
                    stats.fragments = int(np.count_nonzero(short))

    if idx is None:
        keep = keep_f
    else:
        keep = np.zeros(n, dtype=bool)
        keep[idx[keep_f]] = True
    stats.kept = int(np.count_nonzero(keep))
    return keep, stats


def clean_line(
    points: np.ndarray, options: LineOptions | None = None
) -> tuple[np.ndarray, LineCleanStats]:
    """Clean one laser line whose points are ordered along the line.

    Drops, in this order and counted by reason:

    - non-finite points (dropouts some scanners export as NaN);
    - ghosts: a second layer of points off the line's surface (see :func:`ghost_mask`):
      chains of points interleaved with, or bridged by, the surface chain through the same
      columns, and runs displaced from the surface between two opposite cliffs whose outer
      neighbours agree. A step is a cliff beyond ``max(spike_sigma * noise,
      ghost_spacing * spacing)`` (``noise`` from the line's second differences);
    - spikes: points farther from the running median (``spike_window`` points) of the
      coordinates across the line than ``max(spike_sigma * noise, spike_spacing * spacing)``,
      where ``noise`` is the line's robust (MAD) deviation from that median and ``spacing`` its
      median point spacing. Up to ``spike_window // 2`` consecutive spikes are found;
    - fragments: runs of fewer than ``min_fragment`` points between gaps (steps longer than
      ``gap_factor`` times the local median spacing), only when the line has a gap at all.

    Parameters
    ----------
    points : (N, 3) float32 or float64, metres, in line order
    options : LineOptions, optional
        The thresholds above (defaults: ``LineOptions()``).

    Returns
    -------
    kept : (M, 3) array of the input dtype, in line order
    stats : LineCleanStats
    """
    pts = as_points(points)
    keep, stats = clean_line_mask(pts, options)
    return pts[keep], stats
