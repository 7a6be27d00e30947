"""Designed features out of the map: a reference ("golden") scan of a good part subtracted.

A part's grooves, flats and keyways are departures from the nominal cylinder by design; without
help they read as damage. Given the deviation map of a good part of the same design
(:func:`subtract_reference`), the scan's map is compared with the reference's residual
(deviation minus its low-order background) after aligning the two: the part may stand rotated
on the table (any angle) and seated a little differently along its axis (up to
:data:`MAX_Z_SHIFT`). The alignment is the (z, angle) shift of largest normalised
cross-correlation between the two residual maps, over the angle by FFT for each z shift. The
aligned reference residual is subtracted from the scan's deviation, so only departures from the
design remain for the detectors; the report says the shift and the correlation. Where the
design changes fast (a step's edge) two scans place it a line spacing apart: a departure
smaller than the reference's own change over that spacing is not claimed there
(:func:`_edge_slack`, a soft threshold), so a sparse scan's ragged edge is not damage.

It is not subtracted, with a warning saying why, when the reference shows no feature above its
own noise (nothing to take out), when the two maps are sampled differently along the axis, or
when the best correlation is below :data:`MIN_CORRELATION` (another design, or a reference
scanned too sparsely to align by). Where the reference saw nothing, the scan is left as it is.
Metres and radians.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from damage_inspection.detect.slicing import DeviationMap, neighbour_sigma

#: Largest axial offset between the reference and the scan searched, metres.
MAX_Z_SHIFT = 1e-3
#: Below this normalised cross-correlation the reference is taken not to match the scan.
MIN_CORRELATION = 0.5
#: The reference holds a designed feature when its residual reaches this many map sigmas.
FEATURE_SIGMA = 6.0


@dataclass(frozen=True)
class Alignment:
    """Where the reference lies on the scan's map: ``rows`` slices and ``cols`` angle bins
    (the reference's bin ``(i, j)`` lands on the scan's ``(i + rows, j + cols)``), ``rows``
    refined to a fraction of a slice (``fraction`` in [-0.5, 0.5], from the correlation's peak:
    the two parts are seated a little apart, and a designed step's edge must meet its edge),
    and how well they match (normalised cross-correlation in [-1, 1])."""

    rows: int
    cols: int
    correlation: float
    fraction: float = 0.0


def resample_angles(values: np.ndarray, bins: int) -> np.ndarray:
    """``values`` (rows, n) resampled to ``bins`` angle bins, nearest bin by its centre."""
    n = values.shape[1]
    if n == bins:
        return values
    centres = (np.arange(bins) + 0.5) * (n / bins)
    return values[:, np.minimum(centres.astype(np.int64), n - 1)]


def align(scan: np.ndarray, reference: np.ndarray, max_rows: int) -> Alignment:
    """The shift of ``reference`` onto ``scan`` (both (rows, bins) residuals, NaN unseen, the
    same bins) of largest normalised cross-correlation: every z shift up to ``max_rows``, the
    angle shift by FFT (circular)."""
    a = np.nan_to_num(scan.astype(np.float64), nan=0.0)
    b = np.nan_to_num(reference.astype(np.float64), nan=0.0)
    best = Alignment(0, 0, -1.0)
    n_a, n_b = a.shape[0], b.shape[0]
    peaks: dict[int, np.ndarray] = {}
    for rows in range(-max_rows - 1, max_rows + 2):
        lo, hi = max(0, rows), min(n_a, n_b + rows)  # scan rows the shifted reference covers
        if hi - lo < 1:
            continue
        x, y = a[lo:hi], b[lo - rows:hi - rows]
        norm = math.sqrt(float((x * x).sum()) * float((y * y).sum()))
        if norm <= 0.0:
            continue
        # sum_i sum_j x[i, j + k] y[i, j] for every k: circular correlation along the angle.
        peaks[rows] = np.fft.irfft(np.fft.rfft(x, axis=1) * np.conj(np.fft.rfft(y, axis=1)),
                                   n=x.shape[1], axis=1).sum(axis=0) / norm
        k = int(np.argmax(peaks[rows]))
        if abs(rows) <= max_rows and peaks[rows][k] > best.correlation:
            best = Alignment(rows, k, float(peaks[rows][k]))
    # The peak between slices: a parabola through the correlation at rows - 1, rows, rows + 1.
    if best.rows - 1 in peaks and best.rows + 1 in peaks:
        lo_c = float(peaks[best.rows - 1][best.cols])
        hi_c = float(peaks[best.rows + 1][best.cols])
        curve = lo_c - 2.0 * best.correlation + hi_c
        if curve < 0.0:
            fraction = float(np.clip(0.5 * (lo_c - hi_c) / curve, -0.5, 0.5))
            best = dataclasses.replace(best, fraction=fraction)
    return best


def _shifted_rows(values: np.ndarray, shift: float, n_rows: int) -> np.ndarray:
    """``values`` (rows, bins) moved by ``shift`` rows (fractional: linear between rows) onto
    ``n_rows`` rows; NaN where nothing lands."""
    target = np.arange(n_rows, dtype=np.float64) - shift  # source row of each target row
    i0 = np.floor(target).astype(np.int64)
    t = (target - i0)[:, None]
    out = np.full((n_rows, values.shape[1]), np.nan)
    inside = (i0 >= 0) & (i0 + 1 < values.shape[0])
    a, b = values[i0[inside]], values[i0[inside] + 1]
    out[inside] = a * (1.0 - t[inside]) + b * t[inside]
    exact = (i0 >= 0) & (i0 < values.shape[0]) & (t[:, 0] == 0.0)
    out[exact] = values[i0[exact]]
    return out


def _edge_slack(shifted: np.ndarray, dmap: DeviationMap, reference: DeviationMap
                ) -> np.ndarray:
    """How far the aligned reference may be off in each bin of the scan's map, metres: half
    its change over the coarser effective sampling of the two maps, along z and around the
    axis. Zero on the design's flat stretches; at a step's edge about half the step, because
    neither scan places an edge finer than its own line spacing."""
    def reach(effective: float, other: float, step: float) -> int:
        finite = [v for v in (effective, other) if math.isfinite(v)]
        return max(1, math.ceil(max(finite, default=step) / step - 1e-9))

    kz = reach(dmap.effective_pitch, reference.effective_pitch, dmap.slice_pitch)
    ka = reach(dmap.effective_angle_step, reference.effective_angle_step, dmap.angle_step)
    ref = np.nan_to_num(shifted, nan=0.0)
    pad = np.pad(ref, ((kz, kz), (0, 0)), mode="edge")
    along_z = 0.5 * np.abs(pad[2 * kz:] - pad[:-2 * kz])
    around = 0.5 * np.abs(np.roll(ref, -ka, axis=1) - np.roll(ref, ka, axis=1))
    return np.maximum(along_z, around)


def subtract_reference(dmap: DeviationMap, reference: DeviationMap
                       ) -> tuple[DeviationMap, list[str]]:
    """``dmap`` with the aligned residual of ``reference`` (a good part of the same design)
    subtracted from its deviation, and what was done, for the report's warnings (module
    docstring). The map is returned unchanged, with the reason, when nothing is subtracted."""
    if not dmap or not reference:
        return dmap, ["reference: no deviation map to subtract"]
    if not math.isclose(dmap.slice_pitch, reference.slice_pitch, rel_tol=1e-6):
        return dmap, [f"reference not subtracted: its slice pitch "
                      f"{reference.slice_pitch * 1e3:.3g} mm is not the scan's "
                      f"{dmap.slice_pitch * 1e3:.3g} mm"]
    ref = resample_angles(reference.residual, dmap.angle_bins)
    sigma = reference.map_sigma if math.isfinite(reference.map_sigma) else reference.noise_sigma
    peak = float(np.nanmax(np.abs(ref))) if np.isfinite(ref).any() else 0.0
    if not (math.isfinite(sigma) and sigma > 0) or peak < FEATURE_SIGMA * sigma:
        return dmap, ["reference holds no designed feature above its noise "
                      f"({FEATURE_SIGMA:g} sigma): nothing subtracted"]
    found = align(dmap.residual, ref, max(0, round(MAX_Z_SHIFT / dmap.slice_pitch)))
    if found.correlation < MIN_CORRELATION:
        return dmap, [f"reference not subtracted: it does not match this part (best "
                      f"correlation {found.correlation:.2f} < {MIN_CORRELATION:g})"]
    shifted = _shifted_rows(np.roll(ref.astype(np.float64), found.cols, axis=1),
                            found.rows + found.fraction, dmap.n_slices)
    slack = _edge_slack(shifted, dmap, reference)
    departure = dmap.residual - np.nan_to_num(shifted, nan=0.0)
    # Within the slack of a designed edge a departure is not claimed (soft threshold).
    departure = np.sign(departure) * np.maximum(np.abs(departure) - slack, 0.0)
    deviation = dmap.background + departure
    out = dataclasses.replace(dmap, deviation=deviation.astype(np.float32),
                              warnings=list(dmap.warnings))
    out.map_sigma = neighbour_sigma(out.residual, out.observed)
    degrees = math.degrees(found.cols * dmap.angle_step)
    said = (f"reference subtracted (designed features out of the map): aligned by "
            f"{degrees:.1f} deg and "
            f"{(found.rows + found.fraction) * dmap.slice_pitch * 1e3:+.3f} mm, "
            f"correlation {found.correlation:.2f}")
    edges = float(np.mean(slack > 3.0 * sigma))
    if edges > 0.001:
        said += (f"; on {100 * edges:.1f} % of the map (the design's edges, where two scans' "
                 "sampling of a step differs) a departure smaller than the edge's own "
                 "uncertainty is not claimed")
    unseen = float(np.mean(~np.isfinite(shifted) & np.isfinite(dmap.deviation)))
    if unseen > 0.01:
        said += f"; {100 * unseen:.0f} % of the scan's map has no reference under it"
    return out, [said]
