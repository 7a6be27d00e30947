"""A point file's points cut into plausible laser lines (a point file has no line structure).

:func:`cut_into_lines` decides whether the points are in scan order and, if so, ends a line at
each jump that does not come back; ``detect`` on a point file cleans such lines one by one as
the cleaner node cleans a bag's lines, and ``damage-inspect convert`` writes them as lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Laser-line length of the RS4 scanner (docs/CONTRACT.md, Scan stream): the longest line we make.
MAX_LINE_POINTS = 7520
#: Longest run of points off the surface (ghost returns, spikes) kept inside its line when a
#: point file is cut into lines: the per-line cleaning must see it among its neighbours.
RETURN_WINDOW = 8


@dataclass(frozen=True)
class LineCuts:
    """Where a point file's points were cut into laser lines (:func:`cut_into_lines`).

    Attributes
    ----------
    starts : (L,) int64
        Index of each line's first point (the first at 0); empty for no points.
    scan_order : bool
        The points run along laser lines in file order, so that each piece is a real line
        (per-line cleaning applies). False: the pieces are file-order chunks of a cloud with no
        line structure (shuffled, sorted or voxelised exports).
    """

    starts: np.ndarray
    scan_order: bool


def cut_into_lines(
    points: np.ndarray,
    max_points: int = MAX_LINE_POINTS,
    jump_factor: float = 8.0,
    order_ratio: float = 0.1,
    return_window: int = RETURN_WINDOW,
) -> LineCuts:
    """Cut a point file's points into plausible laser lines, keeping file order.

    A point file has no line structure. The rule:

    1. Consecutive spacing ``d[i] = |p[i+1] - p[i]|``. The points are taken to be in scan order
       when ``median(d) < order_ratio * median(|p[i] - p[i + N//2]|)`` (neighbours in the file
       are much closer than points half a file apart; a shuffled file has both about equal).
    2. In scan order a line ends where ``d[i] > jump_factor * median(d)`` (the jump from the end
       of one laser line to the start of the next, or across a gap) and the points do not come
       back: a jump off the surface and back within ``return_window`` points (a ghost return
       along the ray, a run of them, a spike) stays inside its line, so that the per-line
       cleaning sees it among its neighbours. "Back" is within ``jump_factor`` median steps,
       plus two steps a point skipped, of the last point before the jump, and ahead of it
       along the line (the next line of a sweep comes from behind).
    3. Otherwise (or in addition, for long pieces) the points are cut in file order into
       pieces of at most ``max_points`` points, of equal size within each piece.

    Parameters
    ----------
    points : (N, 3) array_like
        Points in any unit.
    max_points : int
        Longest line, >= 1 (7,520: the RS4 scanner's points per line).
    jump_factor : float
        > 1; spacing jump, in median spacings, that ends a line.
    order_ratio : float
        In (0, 1]; see rule 1.
    return_window : int
        >= 0; longest run off the surface, in points, kept inside its line (rule 2).

    Returns
    -------
    LineCuts
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    if not jump_factor > 1.0:
        raise ValueError(f"jump_factor must be > 1, got {jump_factor}")
    if not 0.0 < order_ratio <= 1.0:
        raise ValueError(f"order_ratio must be in (0, 1], got {order_ratio}")
    if return_window < 0:
        raise ValueError(f"return_window must be >= 0, got {return_window}")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    n = pts.shape[0]
    if n == 0:
        return LineCuts(np.zeros(0, dtype=np.int64), False)
    cuts = [0, n]
    scan_order = False
    if n >= 4:
        d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        far = np.linalg.norm(pts[: n - n // 2] - pts[n // 2 :], axis=1)
        step = float(np.median(d))
        if step < order_ratio * float(np.median(far)):
            scan_order = True
            step = max(step, np.finfo(float).tiny)
            jumps = np.flatnonzero(d > jump_factor * step) + 1
            jumps = jumps[~_comes_back(pts, jumps, step * jump_factor, step, return_window)]
            cuts = [0, *jumps.tolist(), n]
    bounds: list[int] = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        pieces = -(-(b - a) // max_points)
        bounds.extend(np.linspace(a, b, pieces + 1).round().astype(int)[:-1].tolist())
    return LineCuts(np.asarray(bounds, dtype=np.int64), scan_order)


def _comes_back(pts: np.ndarray, jumps: np.ndarray, reach: float, step: float,
                window: int) -> np.ndarray:
    """For each jump into point ``j``, whether the line comes back: some point ``j + k``
    (``1 <= k <= window``) within ``reach + 2 * step * k`` of point ``j - 1`` and not behind
    it along the line's direction there. A new laser line of a sweep approaches the end of the
    last one from behind (the lines are parallel); a line that went off the surface and back
    goes on ahead. The jump back to the surface that ends such a run is no line end either."""
    back = np.zeros(jumps.size, dtype=bool)
    if jumps.size == 0 or window == 0:
        return back
    n = pts.shape[0]
    offsets = np.arange(1, window + 1)
    rows = np.minimum(jumps[:, None] + offsets[None, :], n - 1)
    last = pts[jumps - 1].astype(np.float64)
    direction = last - pts[np.maximum(jumps - 4, 0)].astype(np.float64)
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), np.finfo(float).tiny)
    delta = pts[rows].astype(np.float64) - last[:, None, :]
    gap = np.linalg.norm(delta, axis=2)
    ahead = np.einsum("ckd,cd->ck", delta, direction)
    near = (gap <= reach + 2.0 * step * offsets[None, :]) & (ahead >= 0.0)
    near &= (jumps[:, None] + offsets[None, :]) < n
    back = near.any(axis=1)
    returned_at = np.where(back, jumps + 1 + np.argmax(near, axis=1), -1)
    # A jump at or before the return of an earlier run off the surface is that run's way back.
    reach_so_far = np.maximum.accumulate(np.concatenate([[-1], returned_at[:-1]]))
    return back | (jumps <= reach_so_far)


def group_into_lines(
    points: np.ndarray,
    max_points: int = MAX_LINE_POINTS,
    jump_factor: float = 8.0,
    order_ratio: float = 0.1,
) -> list[np.ndarray]:
    """:func:`cut_into_lines` as views into ``points``, covering every point once, in order;
    empty list for no points."""
    pts = np.asarray(points)
    starts = cut_into_lines(pts, max_points, jump_factor, order_ratio).starts
    bounds = np.append(starts, pts.shape[0]).tolist()
    return [pts[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
