"""Detection metrics of docs/CONTRACT.md, Evaluation metrics (slices, ranges, boundaries,
depths, false alarms).

All inputs are SI (metres, radians); the summaries report millimetres and degrees, as the
evaluation table does. A detected range *matches* a true damage when their z intervals and
their angle intervals both overlap (angle intervals may wrap through 0: ``end < start``).
Recall counts the true damages that some detection overlaps, precision the detections that
overlap some true damage (so one range over two touching damages finds both, and a damage
split in two is no false alarm); boundary, angle and depth errors come from one-to-one
matches, greedy by overlap, so a merged or split range shows up there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from damage_inspection.core.report import DamageRange

_TWO_PI = 2.0 * math.pi


def slice_confusion(pred: np.ndarray, truth: np.ndarray) -> dict[str, int]:
    """Counts ``tp, fp, fn, tn`` of boolean per-slice predictions against labels."""
    pred = np.asarray(pred, dtype=bool)
    truth = np.asarray(truth, dtype=bool)
    if pred.shape != truth.shape:
        raise ValueError(f"pred and truth must have the same shape, got {pred.shape} and "
                         f"{truth.shape}")
    return {"tp": int(np.sum(pred & truth)), "fp": int(np.sum(pred & ~truth)),
            "fn": int(np.sum(~pred & truth)), "tn": int(np.sum(~pred & ~truth))}


def accuracy_f1(c: dict[str, int]) -> tuple[float, float]:
    """Accuracy and F1 (damaged = positive) of confusion counts; NaN where undefined."""
    n = c["tp"] + c["fp"] + c["fn"] + c["tn"]
    acc = (c["tp"] + c["tn"]) / n if n else math.nan
    den = 2 * c["tp"] + c["fp"] + c["fn"]
    return acc, (2 * c["tp"] / den if den else math.nan)


def _arcs(start: float, end: float) -> list[tuple[float, float]]:
    """A possibly wrapping angle interval as one or two non-wrapping arcs in [0, 2 pi]."""
    s, e = start % _TWO_PI, end % _TWO_PI
    if math.isclose(s, e, abs_tol=1e-12) and end != start:
        return [(0.0, _TWO_PI)]  # all the way round
    if e >= s:
        return [(s, e)]
    return [(s, _TWO_PI), (0.0, e)]


def angle_span(start: float, end: float) -> float:
    """Width in radians, in [0, 2 pi], of an angle interval (wrapping; equal ends modulo 2 pi
    but not equal numbers, e.g. ``(0, 2 pi)``, are all the way round)."""
    return sum(e - s for s, e in _arcs(start, end))


def angle_overlap(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Overlap in radians of two angle intervals ``(start, end)`` (either may wrap)."""
    return sum(max(0.0, min(e1, e2) - max(s1, s2))
               for s1, e1 in _arcs(*a) for s2, e2 in _arcs(*b))


def angle_error(a: float, b: float) -> float:
    """Smallest absolute difference of two angles, radians in [0, pi]."""
    d = (a - b) % _TWO_PI
    return min(d, _TWO_PI - d)


def ranges_overlap(det: DamageRange, true: DamageRange) -> float:
    """Overlap area score of two ranges, metres x radians (0 when they do not overlap)."""
    dz = min(det.z_end, true.z_end) - max(det.z_start, true.z_start)
    if dz < 0:
        return 0.0
    return dz * angle_overlap((det.angle_start, det.angle_end),
                              (true.angle_start, true.angle_end))


def match_ranges(detected: Sequence[DamageRange], truth: Sequence[DamageRange]
                 ) -> tuple[list[tuple[int, int]], set[int]]:
    """One-to-one matches ``(i_detected, j_true)``, greedy by overlap, and ``covering``.

    Returns
    -------
    matches : list of (int, int)
    covering : set of int
        Detections that overlap some true damage (matched or not): not false alarms.
    """
    pairs = []
    covering: set[int] = set()
    for i, d in enumerate(detected):
        for j, t in enumerate(truth):
            if _overlaps(d, t):
                covering.add(i)
                pairs.append((ranges_overlap(d, t), i, j))
    pairs.sort(reverse=True)
    used_d: set[int] = set()
    used_t: set[int] = set()
    matches = []
    for _, i, j in pairs:
        if i not in used_d and j not in used_t:
            used_d.add(i)
            used_t.add(j)
            matches.append((i, j))
    return sorted(matches, key=lambda m: m[1]), covering


#: Confidence bins of :func:`reliability` (the last holds confidence 1).
RELIABILITY_EDGES = (0.0, 0.5, 0.8, 0.9, 0.95, 0.99, 1.0)


@dataclass
class ReliabilityBin:
    """One bin of a reliability diagram: ranges reported with confidence in ``[lo, hi)``."""

    lo: float
    hi: float
    count: int
    mean_confidence: float
    share_real: float


def reliability(confidence: Sequence[float], real: Sequence[bool],
                edges: Sequence[float] = RELIABILITY_EDGES
                ) -> tuple[list[ReliabilityBin], float]:
    """Reliability diagram and expected calibration error of reported ranges.

    A range reported at confidence ``p`` should be real (overlap a true damage) with frequency
    ``p``. The ranges are binned by confidence; each bin gives its mean confidence and the
    share of its ranges that are real, and

        ECE = sum_b (n_b / N) * |share_real_b - mean_confidence_b|.

    Returns ``(bins, ece)``; empty bins are left out; ``ece`` is NaN with no range.
    """
    conf = np.asarray(confidence, dtype=np.float64).reshape(-1)
    ok = np.asarray(real, dtype=bool).reshape(-1)
    if conf.shape != ok.shape:
        raise ValueError(f"confidence and real must have the same length, got {conf.size} "
                         f"and {ok.size}")
    e = np.asarray(edges, dtype=np.float64)
    if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0):
        raise ValueError("edges must be at least two increasing values")
    index = np.clip(np.searchsorted(e, conf, side="right") - 1, 0, e.size - 2)
    bins, ece = [], 0.0
    for b in range(e.size - 1):
        sel = index == b
        n = int(np.count_nonzero(sel))
        if n == 0:
            continue
        mean_c, share = float(conf[sel].mean()), float(ok[sel].mean())
        bins.append(ReliabilityBin(float(e[b]), float(e[b + 1]), n, mean_c, share))
        ece += n / conf.size * abs(share - mean_c)
    return bins, (ece if conf.size else math.nan)


def _overlaps(d: DamageRange, t: DamageRange) -> bool:
    if min(d.z_end, t.z_end) < max(d.z_start, t.z_start):
        return False
    return angle_overlap((d.angle_start, d.angle_end), (t.angle_start, t.angle_end)) > 0 or \
        _touch_angles(d, t)


def _touch_angles(d: DamageRange, t: DamageRange) -> bool:
    # A degenerate (zero-width) interval lying inside the other still overlaps.
    for a, b in ((d, t), (t, d)):
        if a.angle_start == a.angle_end:
            if angle_overlap((b.angle_start, b.angle_end), (a.angle_start, a.angle_start)) > 0:
                return True
            arcs = _arcs(b.angle_start, b.angle_end)
            x = a.angle_start % _TWO_PI
            if any(s <= x <= e for s, e in arcs):
                return True
    return False


@dataclass
class ScanMetrics:
    """Metrics of one scan (SI inside; see :func:`summarise` for mm/deg)."""

    confusion: dict[str, int]
    n_true: int
    n_detected: int
    n_matched: int
    n_false: int  # detections overlapping no true damage
    z_errors: list[float] = field(default_factory=list)  # metres, z_start and z_end
    angle_errors: list[float] = field(default_factory=list)  # radians, start and end
    depth_errors: list[float] = field(default_factory=list)  # metres
    true_depths: list[float] = field(default_factory=list)  # metres, of every true damage
    found: list[bool] = field(default_factory=list)  # per true damage
    n_unseen: int = 0  # true damages the scan did not see (not in recall, not false alarms)
    #: Slice counts with the slices of the faint damages (see ``scan_metrics``) left out.
    confusion_marked: dict[str, int] = field(default_factory=dict)


def scan_metrics(pred_slices: np.ndarray, true_slices: np.ndarray,
                 detected: Sequence[DamageRange], truth: Sequence[DamageRange],
                 unseen: Sequence[DamageRange] = (),
                 ignore_slices: np.ndarray | None = None) -> ScanMetrics:
    """All section-4 metrics of one scan.

    Parameters
    ----------
    pred_slices, true_slices : (n_slices,) bool
        Damaged slices predicted and true.
    detected, truth : sequences of DamageRange
        Reported and true ranges (part frame, SI).
    unseen : sequence of DamageRange
        True damages the scan holds no points of: neither missed nor, when a detection
        overlaps one, a false alarm.
    ignore_slices : (n_slices,) bool or None
        Slices left out of ``confusion_marked`` (e.g. those only a damage fainter than the
        noise lies on): a second slice score beside the full one.
    """
    matches, covering = match_ranges(detected, truth)
    covering |= {i for i, d in enumerate(detected) if any(_overlaps(d, t) for t in unseen)}
    m = ScanMetrics(slice_confusion(pred_slices, true_slices), len(truth), len(detected),
                    len(matches), len(detected) - len(covering), n_unseen=len(unseen))
    if ignore_slices is not None:
        keep = ~np.asarray(ignore_slices, dtype=bool)
        m.confusion_marked = slice_confusion(np.asarray(pred_slices, bool)[keep],
                                             np.asarray(true_slices, bool)[keep])
    # Recall counts every true damage some detection overlaps (docs/CONTRACT.md, Evaluation
    # metrics); the boundary and depth errors come from the one-to-one best matches.
    matched_t = {j for j, t in enumerate(truth) if any(_overlaps(d, t) for d in detected)}
    for i, j in matches:
        d, t = detected[i], truth[j]
        m.z_errors += [abs(d.z_start - t.z_start), abs(d.z_end - t.z_end)]
        full_d = _is_full_turn(d)
        full_t = _is_full_turn(t)
        if not (full_d or full_t):
            m.angle_errors += [angle_error(d.angle_start, t.angle_start),
                               angle_error(d.angle_end, t.angle_end)]
        m.depth_errors.append(abs(d.max_depth - t.max_depth))
    m.true_depths = [t.max_depth for t in truth]
    m.found = [j in matched_t for j in range(len(truth))]
    return m


def _is_full_turn(r: DamageRange) -> bool:
    return angle_overlap((r.angle_start, r.angle_end), (0.0, _TWO_PI - 1e-9)) > _TWO_PI - 1e-3


def _pct(values: Sequence[float], q: float, scale: float) -> float:
    return float(np.percentile(np.asarray(values) * scale, q)) if len(values) else math.nan


def summarise(scans: Sequence[ScanMetrics], undamaged: Sequence[bool] | None = None
              ) -> dict[str, float]:
    """Suite summary: slice accuracy/F1, range recall/precision, errors (mm, deg, um).

    ``undamaged[k]`` says scan k has no true damage (false alarms there are counted apart);
    by default a scan with neither a seen nor an unseen true damage: a part whose only damage
    the scanner did not see is still a damaged part, not a place for a false alarm.
    """
    c = {"tp": 0, "fp": 0, "fn": 0, "tn": 0}
    for s in scans:
        for k in c:
            c[k] += s.confusion[k]
    acc, f1 = accuracy_f1(c)
    cm = {"tp": 0, "fp": 0, "fn": 0, "tn": 0}
    for s in scans:
        for k in cm:
            cm[k] += (s.confusion_marked or s.confusion)[k]
    _acc_marked, f1_marked = accuracy_f1(cm)
    n_true = sum(s.n_true for s in scans)
    n_det = sum(s.n_detected for s in scans)
    n_match = sum(sum(s.found) for s in scans)
    n_false = sum(s.n_false for s in scans)
    z = [e for s in scans for e in s.z_errors]
    a = [e for s in scans for e in s.angle_errors]
    dep = [e for s in scans for e in s.depth_errors]
    if undamaged is None:
        undamaged = [s.n_true == 0 and s.n_unseen == 0 for s in scans]
    clean = [s for s, u in zip(scans, undamaged, strict=True) if u]
    return {
        "scans": len(scans),
        "slice_accuracy": acc,
        "slice_f1": f1,
        "slice_f1_marked": f1_marked,
        "true_damages": n_true,
        "unseen_damages": sum(s.n_unseen for s in scans),
        "range_recall": n_match / n_true if n_true else math.nan,
        "range_precision": (n_det - n_false) / n_det if n_det else math.nan,
        "z_err_median_mm": _pct(z, 50, 1e3),
        "z_err_p95_mm": _pct(z, 95, 1e3),
        "angle_err_median_deg": _pct(a, 50, 180 / math.pi),
        "angle_err_p95_deg": _pct(a, 95, 180 / math.pi),
        "depth_err_median_um": _pct(dep, 50, 1e6),
        "depth_err_p95_um": _pct(dep, 95, 1e6),
        "false_ranges": n_false,
        "undamaged_scans": len(clean),
        "undamaged_with_alarm": sum(1 for s in clean if s.n_detected > 0),
    }
