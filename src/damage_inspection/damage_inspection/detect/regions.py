"""Regions of one sign on a deviation map, and the pieces of one damage joined into one region.

:func:`sign_regions` finds the connected regions of out-of-tolerance bins (8-connected, wrapping
through angle 0, one sign: dents and bumps apart) grown by hysteresis; on a sparse scan
:func:`add_chains` links the small pieces a damage leaves between laser lines and
:func:`attach_fringe` gives a region the piece at its tip. A long scratch or gouge whose bins dip
into the noise comes out as several pieces along its line: :func:`merge_fragments` joins pieces
less than :data:`MERGE_GAP` apart, :func:`join_lines` elongated pieces aligned along one line
less than :data:`LINE_GAP` apart, when the slices between them are damaged. ``ranges`` turns the
regions into damage ranges.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_array
from scipy.sparse.csgraph import connected_components

from damage_inspection.detect.slicing import DeviationMap
from damage_inspection.detect.threshold_detector import (
    hysteresis_regions,
    label_wrapped,
    renumber_kept,
)

_TWO_PI = 2.0 * math.pi


#: Damaged slices this close to a region's slices are its boundary, not a damage of their own.
EDGE_SLICES = 3
#: Same-sign regions this close (metres on the surface) with damaged slices between them are
#: one damage (see :func:`merge_fragments`).
MERGE_GAP = 1e-3
#: ... when the shallower of the two is at least this fraction of the deeper one's depth: the
#: noise beside a deep damage holds pieces of a few map sigmas that would otherwise stretch its
#: range over them (a 0.6 mm gouge 22 degrees wider than it is on a foreign scan), while the
#: pieces of one scratch whose depth varies along it stay one (at 0.25, the seed 0 suite's
#: z boundary p95 went from 1.48 to 1.81 mm).
MERGE_DEPTH_RATIO = 0.1
#: Elongated same-sign pieces along one line at most this far apart (metres) with damaged
#: slices between them are one scratch (see :func:`join_lines`) ...
LINE_GAP = 3e-3
#: ... when the line between them is within this many degrees of both their axes ...
LINE_ANGLE = 20.0
#: ... and both are at least this elongated (ratio of principal standard deviations).
LINE_ASPECT = 2.0
#: A small piece joins a region beside it (:func:`attach_fringe`) only when at most this share
#: of the bins between them was measured: the gap is the sampling's, not intact surface.
FRINGE_MEASURED_SHARE = 0.5
#: Pieces of a sparse scan's damage this close (metres) form one chain (:func:`add_chains`).
CHAIN_GAP = 0.5e-3


def within_gap(mask: np.ndarray, gap: float, dmap: DeviationMap) -> np.ndarray:
    """``mask`` grown by half of ``gap`` (metres on the surface) along z and along the arc,
    wrapping in angle: two parts of it within ``gap`` of each other touch."""
    n_ang = mask.shape[1]
    half_r = max(1, math.ceil(0.5 * gap / dmap.slice_pitch))
    half_c = min(max(1, math.ceil(0.5 * gap / (dmap.radius * dmap.angle_step))), n_ang // 2)
    pad = np.concatenate([mask[:, n_ang - half_c:], mask, mask[:, :half_c]], axis=1)
    return ndimage.maximum_filter(pad, size=(2 * half_r + 1, 2 * half_c + 1), mode="constant",
                                  cval=False)[:, half_c:half_c + n_ang]


def sign_regions(residual: np.ndarray, high: float | np.ndarray, low: float | np.ndarray,
                 dmap: DeviationMap, min_bins: int, chain_gap: float,
                 damaged: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hysteresis regions with ``min_bins`` measured core bins, then the chains of smaller
    pieces (:func:`add_chains`; none when ``chain_gap`` is 0).

    One hysteresis pass with a single core bin as the least: its pieces with ``min_bins``
    measured core bins are exactly the regions of ``hysteresis_regions(..., min_bins)`` (the
    least only filters whole pieces after growth and bridging), numbered the same way, and
    the rest are what chains are made of. Returns ``(labels, signs, pieces)``, ``pieces``
    the labels of every piece with a core bin.
    """
    pieces, piece_signs = hysteresis_regions(residual, high, low, 1, observed=dmap.observed)
    n = piece_signs.size
    with np.errstate(invalid="ignore"):
        core = np.abs(residual) > high
    core &= dmap.observed
    n_core = np.bincount(pieces[core], minlength=n + 1)
    keep = n_core >= max(1, min_bins)
    keep[0] = False
    labels = renumber_kept(pieces, keep)
    signs = piece_signs[keep[1:]]
    if chain_gap <= 0 or keep[1:].all():
        return labels, signs, pieces
    small = np.where(keep[pieces], 0, pieces)
    return (*add_chains(labels, signs, small, piece_signs, core, dmap, min_bins, chain_gap,
                        damaged), pieces)


def add_chains(labels: np.ndarray, signs: np.ndarray, small: np.ndarray,
               small_signs: np.ndarray, core: np.ndarray, dmap: DeviationMap, min_bins: int,
               gap: float, damaged: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Add the regions of a sparse scan whose core bins lie apart: chains of small pieces.

    On a sparse scan (laser lines further apart than the bins) a scratch is measured only
    where a line crosses it: one or two measured core bins per crossing, the bins between
    interpolated, and no piece reaches ``min_bins`` measured core bins on its own. The
    pieces with fewer (``small``: labels, 0 elsewhere; ``small_signs`` by label; ``core``
    the measured core bins) that lie within ``gap`` of each other and of no accepted region
    of their sign form a chain; a chain with ``min_bins`` measured core bins in all is a
    region (the evidence the hysteresis asks of one piece). Each new chain then takes in the
    other small pieces within :data:`LINE_GAP` of it (a scratch's further crossings), unless
    they are as near another new chain. Small pieces too few for a chain but within ``gap``
    of one accepted region join it (:func:`attach_fringe`, with ``damaged``: slice flags).

    Returns ``labels`` with the chains added (ids after the existing ones) and their signs.
    """
    labels = labels.copy()
    new_signs = [signs]
    total = signs.size
    for sign in (-1, 1):
        ids = np.flatnonzero(small_signs == sign) + 1
        if ids.size == 0:
            continue
        mine = np.isin(small, ids)
        if not mine.any():
            continue
        accepted = np.isin(labels, np.flatnonzero(signs == sign) + 1)
        groups, n = label_wrapped(within_gap(mine, gap, dmap))
        chain = np.where(mine, groups, 0)
        keep = np.bincount(chain[core & mine], minlength=n + 1) >= min_bins
        keep[0] = False
        keep[np.unique(groups[accepted])] = False  # beside an accepted region: its fringe
        if damaged is not None and accepted.any():
            labels = attach_fringe(labels, chain, groups, ~keep, accepted, damaged, dmap, gap)
        k = int(keep.sum())
        if k == 0:
            continue
        chains = renumber_kept(chain, keep, total)
        labels = np.where(chains > 0, chains, labels)
        new_signs.append(np.full(k, sign, np.int8))
        # Further crossings: free pieces within LINE_GAP of exactly one new chain join it.
        free = mine & (chains == 0) & (labels == 0)  # not given to an accepted region
        if free.any():
            reach, m = label_wrapped(within_gap((chains > 0) | free, LINE_GAP, dmap))
            owner = np.zeros(m + 1, np.int32)
            owners = np.zeros(m + 1, np.int64)
            for lab in range(total + 1, total + k + 1):
                at = np.unique(reach[labels == lab])
                owner[at] = lab
                owners[at] += 1
            owner[owners != 1] = 0
            owner[0] = 0
            join = free & (owner[reach] > 0)
            labels = np.where(join, owner[reach], labels).astype(np.int32)
        total += k
    return labels, np.concatenate(new_signs)


def attach_fringe(labels: np.ndarray, chain: np.ndarray, groups: np.ndarray,
                  dropped: np.ndarray, accepted: np.ndarray, damaged: np.ndarray,
                  dmap: DeviationMap, gap: float) -> np.ndarray:
    """Give the small pieces within ``gap`` of one accepted region to that region.

    ``chain`` labels the small pieces of one sign by their group (``groups``: the pieces
    grown by half of ``gap``, :func:`within_gap`); ``accepted`` marks the bins of the accepted
    regions of that sign. A group within ``gap`` of exactly one accepted region, in at least
    one damaged slice (``damaged``, by row), becomes part of it: on a sparse scan the laser
    line that crossed a damage's tapering tip measured a core bin or two there, apart from
    the region by the unmeasured rows before the next line, and the damage reaches that line.
    Groups that form chains of their own (not ``dropped``, by group id) are left to
    :func:`add_chains`. A group is given only across bins that were not measured (at most
    :data:`FRINGE_MEASURED_SHARE` of the bins between it and the region): on a dense scan the
    measured surface between says the damage stops short of it. Returns the relabelled
    ``labels``.
    """
    observed = dmap.observed
    half_r = max(1, math.ceil(0.5 * gap / dmap.slice_pitch))
    # Only the rows within half a gap of the accepted regions can hold a group that reaches them.
    rows = np.flatnonzero(accepted.any(axis=1))
    r0, r1 = max(0, int(rows[0]) - half_r), min(len(labels), int(rows[-1]) + 1 + half_r)
    cand = np.unique(groups[r0:r1][within_gap(accepted[r0:r1], gap, dmap)])
    cand = cand[(cand > 0) & dropped[cand]]
    if cand.size == 0:
        return labels
    boxes = ndimage.find_objects(chain)
    out = labels.copy()
    for g in cand.tolist():
        box = boxes[g - 1]
        # The group reaches half a gap beyond its pieces, the owner's bins another half.
        lo, hi = max(0, box[0].start - 2 * half_r), min(len(labels), box[0].stop + 2 * half_r)
        piece = chain[lo:hi] == g
        if not damaged[lo:hi][piece.any(axis=1)].any():
            continue
        owners = np.unique(labels[lo:hi][within_gap(groups[lo:hi] == g, gap, dmap)
                                          & accepted[lo:hi]])
        if owners.size != 1:
            continue
        # Only across unmeasured bins: where the bins between the piece and the region were
        # measured, the surface there showed no damage, and the piece is noise beside it.
        owner = labels[lo:hi] == owners[0]
        bridge = within_gap(piece, gap, dmap) & within_gap(owner, gap, dmap) & ~piece & ~owner
        if np.count_nonzero(bridge & observed[lo:hi]) > FRINGE_MEASURED_SHARE * max(
                1, np.count_nonzero(bridge)):
            continue
        out[lo:hi][piece] = owners[0]
    return out


def split_by_sign(mask: np.ndarray, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label a given damage mask into dent (r < 0) and bump (r > 0) regions."""
    labels = np.zeros(mask.shape, np.int32)
    signs = []
    total = 0
    with np.errstate(invalid="ignore"):
        for sign in (-1, 1):
            lab, n = label_wrapped(mask & (sign * residual > 0))
            if n:
                labels = np.where(lab > 0, lab + total, labels)
                signs.append(np.full(n, sign, np.int8))
                total += n
    return labels, (np.concatenate(signs) if signs else np.zeros(0, np.int8))


def merge_fragments(labels: np.ndarray, signs: np.ndarray, hit: np.ndarray, damaged: np.ndarray,
                    dmap: DeviationMap, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Join the reported same-sign regions that are pieces of one damage.

    Two regions are joined when they come within ``gap`` metres of each other on the surface
    (along z and along the arc, each), the slices between them, if any, are damaged (at most
    :data:`EDGE_SLICES` are not): the classifier saw one damage running through the gap, and
    the shallower is at least :data:`MERGE_DEPTH_RATIO` of the deeper one's depth.
    This is what a scratch or gouge needs when stretches of it sink into the noise, its walls
    are occluded or a sparse scan leaves interpolated bins between its pieces; two damages of
    one sign with intact surface between them stay apart unless they are within ``gap``.

    Returns the relabelled ``labels`` (a joined region takes the id of its deepest piece) and
    the updated ``hit`` flags.
    """
    residual = dmap.residual
    half_r = max(1, math.ceil(0.5 * gap / dmap.slice_pitch))
    half_c = max(1, math.ceil(0.5 * gap / (dmap.radius * dmap.angle_step)))
    labels = labels.copy()
    hit = hit.copy()
    n_ang = labels.shape[1]
    half_c = min(half_c, n_ang // 2)
    for sign in (-1, 1):
        ids = np.flatnonzero(hit[1:] & (signs == sign)) + 1
        if ids.size < 2:
            continue
        mine = np.isin(labels, ids)
        # Each piece grown by half the gap: pieces within the gap touch (wrapping in angle).
        pad = np.concatenate([mine[:, n_ang - half_c:], mine, mine[:, :half_c]], axis=1)
        near = ndimage.maximum_filter(pad, size=(2 * half_r + 1, 2 * half_c + 1),
                                      mode="constant", cval=False)[:, half_c:half_c + n_ang]
        groups, n = label_wrapped(near)
        depth = piece_depths(residual, labels, ids, sign)
        for k in range(1, n + 1):
            members = np.unique(labels[(groups == k) & mine])
            if members.size < 2:
                continue
            spans = sorted((int(rows[0]), int(rows[-1]), int(m)) for m in members
                           for rows in [np.flatnonzero((labels == m).any(axis=1))])
            # Deepest first: each piece joins the deepest piece within the gap that it is
            # alike with (in depth, and with damaged slices between), or starts one of its own.
            rows = np.flatnonzero((groups == k).any(axis=1))
            band = slice(int(rows[0]), int(rows[-1]) + 1)
            order = sorted(spans, key=lambda s: -depth[s[2]])
            roots: list[list] = []  # [root id, first row, last row, depth, bins within gap]
            for first, last, m in order:
                own = labels[band] == m
                for root in roots:
                    lo, hi = sorted(((root[1], root[2]), (first, last)))
                    if (depth[m] >= MERGE_DEPTH_RATIO * root[3] and (root[4] & own).any()
                            and np.count_nonzero(~damaged[lo[1] + 1:hi[0]]) <= EDGE_SLICES):
                        labels[band][own] = root[0]
                        hit[m] = False
                        root[1], root[2] = min(root[1], first), max(root[2], last)
                        root[4] |= within_gap(own, 2.0 * gap, dmap)  # the union's reach
                        break
                else:
                    roots.append([m, first, last, depth[m], within_gap(own, 2.0 * gap, dmap)])
    return labels, hit


def piece_depths(residual: np.ndarray, labels: np.ndarray, ids: np.ndarray, sign: int
                 ) -> dict[int, float]:
    """Deepest residual (metres, along ``sign``) of each labelled piece in ``ids``."""
    depths = ndimage.maximum(np.where(np.isfinite(residual), sign * residual, 0.0), labels, ids)
    return dict(zip(ids.tolist(), np.atleast_1d(depths).tolist(), strict=True))


def piece_axes(labels: np.ndarray, ids: np.ndarray, dmap: DeviationMap
               ) -> dict[int, tuple[np.ndarray, np.ndarray, float, float, int, int]]:
    """Shape of each piece on the unrolled surface (metres: z, arc).

    Returns ``{id: (centre, unit principal axis, half-length along it, aspect, first row,
    last row)}``; the aspect is the ratio of the principal standard deviations.
    """
    arc = dmap.radius * dmap.angle_step
    n_ang = labels.shape[1]
    out = {}
    boxes = ndimage.find_objects(labels)
    for m in ids:
        box = boxes[m - 1] if m - 1 < len(boxes) else None
        if box is None:
            continue
        r, c = np.nonzero(labels[box[0]] == m)
        if r.size < 2:
            continue
        r = r + box[0].start
        # Columns unwrapped about the piece's circular mean: a piece over angle 0 stays whole.
        theta = c * (_TWO_PI / n_ang)
        mid = math.atan2(float(np.sin(theta).mean()), float(np.cos(theta).mean())) % _TWO_PI
        mid_c = mid / (_TWO_PI / n_ang)
        cu = mid_c + (c - mid_c + 0.5 * n_ang) % n_ang - 0.5 * n_ang
        pts = np.stack([(r + 0.5) * dmap.slice_pitch, (cu + 0.5) * arc], axis=1)
        centre = pts.mean(axis=0)
        var, vec = np.linalg.eigh(np.cov((pts - centre).T))
        axis = vec[:, 1]
        along = (pts - centre) @ axis
        aspect = math.sqrt(max(float(var[1]), 0.0) / max(float(var[0]), 1e-24))
        out[int(m)] = (centre, axis, 0.5 * float(along.max() - along.min()), aspect,
                       int(r.min()), int(r.max()))
    return out


def join_lines(labels: np.ndarray, signs: np.ndarray, hit: np.ndarray, damaged: np.ndarray,
               dmap: DeviationMap) -> tuple[np.ndarray, np.ndarray]:
    """Join elongated same-sign pieces that lie along one line: the pieces of one scratch.

    Two pieces join when both are elongated (principal aspect >= :data:`LINE_ASPECT`), the
    line between their centres runs within :data:`LINE_ANGLE` degrees of both their axes, the
    gap between their ends along it is at most :data:`LINE_GAP`, the slices between them
    are damaged (at most :data:`EDGE_SLICES` are not) and their depths are alike (as in
    :func:`merge_fragments`). A scratch crossing a sparse scan, or
    sinking into the noise over a stretch, leaves such pieces further apart than
    :data:`MERGE_GAP`; two separate damages are rarely both elongated and aligned with each
    other. Returns the relabelled ``labels`` and updated ``hit``.
    """
    residual = dmap.residual
    labels = labels.copy()
    hit = hit.copy()
    circ = dmap.radius * _TWO_PI
    cos_max = math.cos(math.radians(LINE_ANGLE))
    for sign in (-1, 1):
        ids = np.flatnonzero(hit[1:] & (signs == sign)) + 1
        if ids.size < 2:
            continue
        geo = piece_axes(labels, ids, dmap)
        keys = sorted((k for k in geo if geo[k][3] >= LINE_ASPECT), key=lambda k: geo[k][4])
        depth = piece_depths(residual, labels, ids, sign)
        joined: list[tuple[int, int]] = []
        for i, a in enumerate(keys):
            ca, xa, la, _, a0, a1 = geo[a]
            for j in range(i + 1, len(keys)):
                b = keys[j]
                if min(depth[a], depth[b]) < MERGE_DEPTH_RATIO * max(depth[a], depth[b]):
                    continue
                cb, xb, lb, _, b0, b1 = geo[b]
                d = cb - ca
                d[1] = (d[1] + 0.5 * circ) % circ - 0.5 * circ
                dist = float(np.hypot(d[0], d[1]))
                if dist <= 0.0 or dist - la - lb > LINE_GAP:
                    continue
                if abs(d @ xa) < cos_max * dist or abs(d @ xb) < cos_max * dist:
                    continue
                (_, end), (start, _) = sorted(((a0, a1), (b0, b1)))
                if np.count_nonzero(~damaged[end + 1:start]) > EDGE_SLICES:
                    continue
                joined.append((i, j))
        if not joined:
            continue
        for k, top in _join_representatives(keys, joined).items():
            labels[labels == k] = top
            hit[k] = False
    return labels, hit


def _join_representatives(keys: list[int], joined: list[tuple[int, int]]) -> dict[int, int]:
    """Each key joined to an earlier one, mapped to the first key (in ``keys`` order) of its
    connected group; ``joined`` holds index pairs into ``keys``."""
    i, j = np.array(joined).T
    graph = coo_array((np.ones(i.size), (i, j)), shape=(len(keys), len(keys)))
    _, group = connected_components(graph, directed=False)
    first: dict[int, int] = {}
    out: dict[int, int] = {}
    for k, g in zip(keys, group.tolist(), strict=True):
        if g in first:
            out[k] = first[g]
        else:
            first[g] = k
    return out
