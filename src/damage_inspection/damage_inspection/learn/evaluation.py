"""The evaluation suite: LSTM and threshold detector side by side on unseen simulated scans.

Every scan goes through the real pipeline once (clean, fit, slice: :func:`pipeline.detect_points`
with the threshold detector); its slices are then classified twice, by the threshold detector
(the pipeline's own result) and by the LSTM (:func:`classifier.classify_slices` then
:func:`pipeline.map_ranges`, as ``classify_stage``/``ranges_stage`` do for detector "lstm"),
and both are scored against the exact truth with :mod:`metrics`.

Seeds: the random suite uses ``EVAL_SEED_BASE + 100_000 * seed + i``; training uses
``TRAIN_SEED_BASE + 100_000 * seed + i`` (:mod:`cli_model`), so the two never meet for
``seed < 80``. The thesis experiments use their own fixed seeds (``7101...``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from damage_inspection.core.metrics import (
    ScanMetrics,
    match_ranges,
    reliability,
    scan_metrics,
    summarise,
)
from damage_inspection.core.report import DamageRange
from damage_inspection.learn.training import (
    DataSpec,
    detect_simulated,
    random_scan_case,
    seen_truth,
    slice_labels,
)
from damage_inspection.sim import damage_shapes as ds

TRAIN_SEED_BASE = 1_000_000
EVAL_SEED_BASE = 9_000_000
#: Noise bins of the breakdown, metres (upper edges inclusive of the last).
NOISE_BINS = (5e-6, 10e-6, 20e-6, 35e-6, 50e-6)
#: Damage depth bins of the breakdown, metres.
DEPTH_BINS = (0.0, 50e-6, 200e-6, 1e-3, 1.0)
DETECTORS = ("lstm", "threshold")
#: Damages no deeper than this many noise sigmas are "faint": their slices get a score apart.
FAINT_SIGMA = 4.0
#: A damage's *visible* z extent: where its true deviation is deeper than this many map
#: sigmas (a diagnostic of the boundary errors: see :func:`visible_z_intervals`).
VISIBLE_SIGMA = 3.0

#: Levels (map sigmas) of the evidence oracle (:func:`evidence_z_intervals`) the report shows.
EVIDENCE_SIGMAS = (1.0, 3.0)

#: The thesis's figures (docs/CONTRACT.md, Evaluation metrics; thesis Tables 6.1-6.5, 6.2.5, 8.1).
THESIS = {
    "slice_accuracy": "73-98 % (one network 60-75 %)",
    "boundary_error": "0.05-0.7 mm, up to 2.2 mm; whole regions missed",
    "noise": "no detection at 0.05 mm noise",
}


@dataclass
class CaseResult:
    """One scan scored for both detectors."""

    name: str
    noise_sigma: float
    metrics: dict[str, ScanMetrics]
    detected: dict[str, list[DamageRange]]
    truth: list[DamageRange]
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    #: Per true damage, its visible z interval (:func:`visible_z_intervals`), or None.
    visible: list[tuple[float, float] | None] = field(default_factory=list)
    #: The simulated arm's per-pass registration error (1 sigma per axis), metres.
    registration_sigma: float = 0.0
    #: Slice scores of marking exactly the visible extents (:func:`visible_slices`).
    visible_oracle: ScanMetrics | None = None
    #: Per level of :data:`EVIDENCE_SIGMAS`, the evidence extents (:func:`evidence_z_intervals`)
    #: of the true damages and the slice scores of marking them.
    evidence: dict[float, list[tuple[float, float] | None]] = field(default_factory=dict)
    evidence_oracle: dict[float, ScanMetrics] = field(default_factory=dict)


def visible_z_intervals(sim: Any, seen: Any, sigma: float, pitch: float = 5e-5,
                        k_sigma: float = VISIBLE_SIGMA) -> list[tuple[float, float] | None]:
    """The z interval of each seen damage where its true deviation exceeds ``k_sigma * sigma``.

    The truth a boundary is scored against is the damage's exact support, where its deviation
    is not zero; a dent's or a V-groove's rim tapers to zero there, so the last stretch of it
    lies inside the map's noise and no detector can place that boundary from the data. This
    is the part of the support that stands out of the noise: with it beside the exact truth,
    an evaluation says which boundary errors are the detector's and which the data's.

    Parameters
    ----------
    sim : simulator.SimulatedScan
    seen : training.SeenTruth
        What the scan saw of each damage (its ``ranges`` and their ``index`` into
        ``sim.part.damages``).
    sigma : float
        The map's noise (``DeviationMap.map_sigma``), metres.
    pitch : float
        z step of the sampling, metres (the slice pitch).
    k_sigma : float

    Returns
    -------
    list, one per ``seen.ranges``: ``(z_start, z_end)`` metres, or None where no sample of the
    damage is deeper than ``k_sigma * sigma``.
    """
    radius = float(sim.part.radius)
    level = k_sigma * max(float(sigma), 0.0)
    out: list[tuple[float, float] | None] = []
    for idx, true in zip(seen.index, seen.ranges, strict=True):
        shape = sim.part.damages[idx]
        n_z = max(2, int(math.ceil((true.z_end - true.z_start) / (0.5 * pitch))) + 1)
        z = np.linspace(true.z_start, true.z_end, n_z)
        width = math.fmod(true.angle_end - true.angle_start + 4.0 * math.pi, 2.0 * math.pi)
        width = width or 2.0 * math.pi
        # Around the axis: 20 um of arc, at most 2000 samples (a scratch is ~0.1 mm wide).
        n_a = int(min(2000, max(8, math.ceil(width * radius / 20e-6))))
        a = true.angle_start + np.linspace(0.0, width, n_a)
        dev = np.concatenate([  # in blocks of z: a long scratch has thousands of rows
            np.abs(shape.deviation(z[i:i + 256, None], a[None, :], radius)).max(axis=1)
            for i in range(0, n_z, 256)])
        above = np.flatnonzero(dev > level)
        out.append((float(z[above[0]]), float(z[above[-1]])) if above.size else None)
    return out


def evidence_depths(sim: Any, seen: Any, dmap: Any) -> list[np.ndarray]:
    """Per seen damage, the (n_slices,) deepest mean *true* deviation (metres, magnitude) of
    the map-grid bins its scan's surface points fall in: what each slice's points show of it
    (see :func:`evidence_z_intervals`).

    Parameters
    ----------
    sim : simulator.SimulatedScan
    seen : training.SeenTruth
    dmap : slicing.DeviationMap
        Gives the grid (``z_edges``, ``angle_bins``).
    """
    from damage_inspection.sim.simulator import SURFACE

    z_edges = np.asarray(dmap.z_edges, dtype=np.float64)
    n, n_ang = z_edges.size - 1, int(dmap.angle_bins)
    if n < 1 or n_ang < 1 or not seen.ranges:
        return [np.zeros(max(n, 0)) for _ in seen.ranges]
    pts = sim.points()[sim.point_labels() == SURFACE]
    z, ang, _ = sim.frame.to_cylindrical(pts.astype(np.float64))
    row = np.searchsorted(z_edges, z, side="right") - 1
    inside = (row >= 0) & (row < n)
    row, z, ang = row[inside], z[inside], ang[inside]
    col = (np.floor(np.mod(ang, 2.0 * math.pi) / (2.0 * math.pi) * n_ang).astype(np.int64)
           % n_ang)
    cell = row * n_ang + col
    count = np.maximum(np.bincount(cell, minlength=n * n_ang), 1)
    radius = float(sim.part.radius)
    out = []
    for idx in seen.index:
        dev = sim.part.damages[idx].deviation(z, ang, radius)
        mean = np.bincount(cell, weights=dev, minlength=n * n_ang) / count
        out.append(np.abs(mean).reshape(n, n_ang).max(axis=1))
    return out


def evidence_z_intervals(sim: Any, seen: Any, dmap: Any, k_sigma: float,
                         depths: list[np.ndarray] | None = None
                         ) -> list[tuple[float, float] | None]:
    """Per seen damage, the slices from the first to the last where the scan's points show it.

    The visible extent (:func:`visible_z_intervals`) asks where the damage stands out of the
    noise, not whether any point landed there: a narrow groove crossed by sparse lines, or a
    stretch in a deep gouge's shadow, is visible by that rule but unmeasured. Here a slice
    shows a damage when some bin of the map's grid holds surface points whose mean *true*
    deviation from that damage is deeper than ``k_sigma`` map sigmas (what the bin's value
    would say without noise); the extent runs from the first such slice's lower face to the
    last one's upper face, gaps between included. Marking these extents is an oracle that
    knows the truth but claims only what the scan's points support: its slice F1 and boundary
    errors against the exact support say how far the data reaches, at ``k_sigma = 1`` (a level
    at which one bin in six is noise) generously.

    Parameters
    ----------
    sim : simulator.SimulatedScan
    seen : training.SeenTruth
    dmap : slicing.DeviationMap
        Gives the grid (``z_edges``, ``angle_bins``) and ``map_sigma``.
    k_sigma : float
    depths : list of (n_slices,) arrays, optional
        :func:`evidence_depths` of the same scan, when several levels are asked for.

    Returns
    -------
    list, one per ``seen.ranges``: ``(z_start, z_end)`` metres, or None where no bin shows it.
    """
    z_edges = np.asarray(dmap.z_edges, dtype=np.float64)
    if depths is None:
        depths = evidence_depths(sim, seen, dmap)
    level = k_sigma * max(float(dmap.map_sigma), 0.0)
    out: list[tuple[float, float] | None] = []
    for deepest in depths:
        rows = np.flatnonzero(deepest > level)
        out.append((float(z_edges[rows[0]]), float(z_edges[rows[-1] + 1])) if rows.size
                   else None)
    return out


def evidence_z_errors(cases: Sequence[CaseResult], k_sigma: float) -> np.ndarray:
    """|start - true start| and |end - true end| of the evidence extents at ``k_sigma``,
    metres (damages without evidence left out)."""
    errs: list[float] = []
    for c in cases:
        for t, e in zip(c.truth, c.evidence.get(k_sigma, []), strict=False):
            if e is not None:
                errs += [abs(e[0] - t.z_start), abs(e[1] - t.z_end)]
    return np.asarray(errs, dtype=np.float64)


def visible_slices(z_edges: np.ndarray, visible: Sequence[tuple[float, float] | None]
                   ) -> np.ndarray:
    """(n_slices,) bool: the slices a visible z interval (:func:`visible_z_intervals`) overlaps.

    Marking these and nothing else is what a detector that sees exactly where each damage
    stands :data:`VISIBLE_SIGMA` map sigmas out of the map would do: its slice F1 against the
    exact support says how much of that support the data shows at all.
    """
    z_edges = np.asarray(z_edges, dtype=np.float64)
    out = np.zeros(max(z_edges.size - 1, 0), bool)
    for v in visible:
        if v is not None:
            out |= (z_edges[:-1] < v[1]) & (z_edges[1:] > v[0])
    return out


#: How the suite's scans reach the pipeline: as a bag (line stamps), as a point file in scan
#: order (no stamps: passes told from the point order), or without per-pass registration.
SCAN_INPUTS = ("stamped", "unstamped", "unregistered")


def score_simulation(sim: Any, name: str, noise_sigma: float, model_path: str = "",
                     seed: int = 0, scan_input: str = "stamped") -> CaseResult:
    """Run the pipeline once on a simulated scan and score both detectors against its truth.

    The scan goes through the pipeline as a bag does (:func:`training.detect_simulated`: per-line
    cleaning, then the whole-scan stages), or as ``scan_input`` (:data:`SCAN_INPUTS`) says. The
    truth scored against is what the scan saw of
    each damage (:func:`training.seen_truth`); damages it holds no points of are counted apart
    (``ScanMetrics.n_unseen``), neither missed nor false alarms when something overlaps them.
    """
    from damage_inspection.detect.classifier import classify_slices
    from damage_inspection.pipeline import DetectParams, map_ranges

    if scan_input not in SCAN_INPUTS:
        raise ValueError(f"scan_input must be one of {SCAN_INPUTS}, got {scan_input!r}")
    params = DetectParams(detector="threshold", seed=seed,
                          register_passes=scan_input != "unregistered")
    t0 = time.perf_counter()
    res = detect_simulated(sim, params, stamps=scan_input != "unstamped")
    t_pipe = time.perf_counter() - t0
    seen = seen_truth(sim)
    truth = list(seen.ranges)
    unseen = [t for t, s in zip(sim.truth.ranges, seen.seen, strict=True) if not s]
    if res.slices is None or not res.slices.dmap:
        empty = scan_metrics(np.zeros(0, bool), np.zeros(0, bool), [], truth, unseen)
        return CaseResult(name, noise_sigma, {d: empty for d in DETECTORS},
                          {d: [] for d in DETECTORS}, truth, {"pipeline": t_pipe},
                          list(res.report.warnings))
    dmap = res.slices.dmap
    visible = visible_z_intervals(sim, seen, dmap.map_sigma)
    labels = slice_labels(dmap.z_edges, truth).astype(bool)
    oracle = scan_metrics(visible_slices(dmap.z_edges, visible), labels, [], truth, unseen)
    depths = evidence_depths(sim, seen, dmap)
    evidence = {k: evidence_z_intervals(sim, seen, dmap, k, depths) for k in EVIDENCE_SIGMAS}
    evidence_oracle = {k: scan_metrics(visible_slices(dmap.z_edges, e), labels, [], truth,
                                       unseen) for k, e in evidence.items()}
    # Slices where only damages no deeper than FAINT_SIGMA noise sigmas lie: scored apart.
    strong = slice_labels(dmap.z_edges, [t for t in truth
                                         if t.max_depth > FAINT_SIGMA * noise_sigma])
    faint = labels & ~strong.astype(bool)
    t1 = time.perf_counter()
    prob = classify_slices(dmap, res.slices.features, model_path)
    lstm_ranges = map_ranges(dmap, prob, params)
    t_lstm = time.perf_counter() - t1
    thr_prob = res.classification.probability
    out = {
        "lstm": scan_metrics(prob >= params.probability_threshold, labels, lstm_ranges, truth,
                             unseen, faint),
        "threshold": scan_metrics(thr_prob >= params.probability_threshold, labels,
                                  res.report.ranges, truth, unseen, faint),
    }
    return CaseResult(name, noise_sigma, out,
                      {"lstm": lstm_ranges, "threshold": list(res.report.ranges)}, truth,
                      {"pipeline": t_pipe, "lstm": t_lstm}, list(res.report.warnings), visible,
                      float(sim.info.get("registration_sigma", 0.0)), oracle, evidence,
                      evidence_oracle)


def random_suite(n_scans: int, seed: int = 0, model_path: str = "",
                 progress: Callable[[str], None] | None = None,
                 scan_input: str = "stamped") -> list[CaseResult]:
    """Random scans from the training distribution, unseen seeds; every 5th one undamaged.

    ``scan_input`` (:data:`SCAN_INPUTS`): "unstamped" scores them as a point file in scan
    order is detected, "unregistered" with the passes left where the arm put them."""
    from damage_inspection.sim.simulator import simulate_scan

    if n_scans < 1:
        raise ValueError(f"n_scans must be >= 1, got {n_scans}")
    out = []
    for i in range(n_scans):
        s = EVAL_SEED_BASE + 100_000 * seed + i
        spec = DataSpec(p_undamaged=1.0) if i % 5 == 0 else DataSpec(p_undamaged=0.0)
        case = random_scan_case(s, spec)
        sim = simulate_scan(case["part"], scan=case["scan"], rng=s)
        out.append(score_simulation(sim, f"random-{s}", case["info"]["noise_sigma"],
                                    model_path, seed=s, scan_input=scan_input))
        if progress is not None:
            progress(f"evaluate {i + 1}/{n_scans} scans")
    return out


def thesis_suite(model_path: str = "", progress: Callable[[str], None] | None = None,
                 scan_input: str = "stamped") -> list[CaseResult]:
    """The thesis's experiments: ordered grid, random cylinder (noise 0 / 10 / 50 um) and the
    validation part (7.1) at RS4 noise and at 50 um."""
    from damage_inspection.sim import simulator as sim

    cases: list[CaseResult] = []
    grid = sim.simulate_ordered_grid()
    reg = {"scan_input": scan_input}
    cases.append(score_simulation(grid, "ordered grid (App. G)", 0.0, model_path, **reg))
    for noise in (0.0, 10e-6, 50e-6):
        rc = sim.simulate_random_cylinder(noise_sigma=noise, rng=6203)
        cases.append(score_simulation(rc, f"random cylinder, noise {noise * 1e6:.0f} um",
                                      noise, model_path, **reg))
    mm, deg = 1e-3, math.pi / 180
    part = sim.PartSpec(12.51 * mm, 35.0 * mm, [
        ds.Dent(19.75 * mm, 90.0 * deg, width=4.05 * mm, height=2.4 * mm, depth=0.80 * mm),
        ds.Dent(3.25 * mm, 250.0 * deg, width=2.4 * mm, height=2.9 * mm, depth=0.50 * mm),
    ])
    for noise in (14e-6, 50e-6):
        for k in range(3):
            scan = sim.simulate_scan(part, scan=sim.ScanSpec(target_points=200_000,
                                                             noise_sigma=noise), rng=7101 + k)
            cases.append(score_simulation(
                scan, f"validation part (7.1), noise {noise * 1e6:.0f} um", noise, model_path,
                **reg))
    if progress is not None:
        progress(f"thesis experiments: {len(cases)} scans")
    return cases


# -- tables --------------------------------------------------------------------------------


def _fmt(v: Any, pct: bool = False) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return f"{100 * v:.1f} %" if pct else f"{v:.3g}"
    return str(v)


_ROWS = (
    ("slice_accuracy", "slice accuracy", True, ""),
    ("slice_f1", "slice F1", True, ">= 97 %"),
    ("slice_f1_marked", "slice F1, slices of damages <= 4 sigma left out", True, ">= 97 %"),
    ("range_recall", "range recall", True, ""),
    ("range_precision", "range precision", True, ""),
    ("z_err_median_mm", "z boundary error median, mm", False, "<= 0.1"),
    ("z_err_p95_mm", "z boundary error 95th pct, mm", False, "<= 0.25"),
    ("angle_err_median_deg", "angle error median, deg", False, "<= 3"),
    ("angle_err_p95_deg", "angle error 95th pct, deg", False, ""),
    ("depth_err_median_um", "depth error median, um", False, "<= 15 + 10 %"),
    ("depth_err_p95_um", "depth error 95th pct, um", False, ""),
    ("false_ranges", "ranges on no damage (false)", False, ""),
    ("undamaged_with_alarm", "undamaged scans with an alarm", False, "0"),
)


def summary_table(cases: Sequence[CaseResult]) -> str:
    """Markdown table of the overall metrics, LSTM and threshold side by side."""
    s = {d: summarise([c.metrics[d] for c in cases]) for d in DETECTORS}
    n_und = s["lstm"]["undamaged_scans"]
    lines = [f"{len(cases)} scans ({n_und} undamaged), {s['lstm']['true_damages']} damages "
             f"seen by the scans ({s['lstm']['unseen_damages']} more lay where the scanner took "
             "no point: left out; the truth of a seen damage is cut back to what was scanned "
             "of it, `training.seen_truth`)",
             "", "| metric | LSTM | threshold | target |", "| --- | --- | --- | --- |"]
    for key, label, pct, target in _ROWS:
        lines.append(f"| {label} | {_fmt(s['lstm'][key], pct)} | "
                     f"{_fmt(s['threshold'][key], pct)} | {target} |")
    rel = {d: _depth_rel_ok(cases, d) for d in DETECTORS}
    lines.append(f"| depth within 15 um + 10 % | {_fmt(rel['lstm'], True)} | "
                 f"{_fmt(rel['threshold'], True)} | 100 % |")
    paired = {d: _depth_rel_ok(cases, d, common=True) for d in DETECTORS}
    lines.append("| depth within 15 um + 10 %, on the damages both detectors found: diagnostic "
                 f"| {_fmt(paired['lstm'], True)} | {_fmt(paired['threshold'], True)} | |")
    z_paired = {d: _paired_z_errors(cases, d) for d in DETECTORS}
    cells = [_fmt(float(np.median(z_paired[d])) * 1e3) if z_paired[d].size else "-"
             for d in DETECTORS]
    lines.append("| z boundary error median, mm, on the damages both detectors found: "
                 f"diagnostic | {cells[0]} | {cells[1]} | |")
    deep = {d: _recall_where(cases, d, lambda depth, noise, _reg: depth > 4 * noise)
            for d in DETECTORS}
    lines.append(f"| recall, damage deeper than 4 noise sigma | {_fmt(deep['lstm'], True)} | "
                 f"{_fmt(deep['threshold'], True)} | 100 % |")
    # The arm's pass-to-pass registration error is a second, systematic error source that the
    # scanner's noise sigma leaves out: at 5-10 um noise it dominates the map.
    deep_all = {d: _recall_where(cases, d, lambda depth, noise, reg: depth > 4 * math.hypot(
        noise, reg)) for d in DETECTORS}
    lines.append("| recall, damage deeper than 4 x the combined scanner-noise and "
                 f"arm-registration sigma: diagnostic | {_fmt(deep_all['lstm'], True)} | "
                 f"{_fmt(deep_all['threshold'], True)} | |")
    oracles = [c.visible_oracle for c in cases if c.visible_oracle is not None]
    if oracles:
        f1 = _fmt(summarise(oracles)["slice_f1"], True)
        lines.append("| slice F1 of marking exactly the visible extents (true deviation > "
                     f"{VISIBLE_SIGMA:g} map sigma; the same for both): diagnostic | {f1} | "
                     f"{f1} | |")
    for k in EVIDENCE_SIGMAS:
        sub = [c.evidence_oracle[k] for c in cases if k in c.evidence_oracle]
        if not sub:
            continue
        f1 = _fmt(summarise(sub)["slice_f1"], True)
        err = evidence_z_errors(cases, k)
        p95 = _fmt(float(np.percentile(err, 95)) * 1e3) if err.size else "-"
        lines.append(f"| slice F1 / z boundary error 95th pct (mm) of marking each damage from "
                     f"the first to the last slice where the scan's points show it (a bin's "
                     f"true mean deviation > {k:g} map sigma; the same for both): diagnostic | "
                     f"{f1} / {p95} | {f1} / {p95} | |")
    vis = {d: visible_z_errors(cases, d) for d in DETECTORS}
    for q, name in ((50, "median"), (95, "95th pct")):
        cells = [_fmt(float(np.percentile(vis[d], q)) * 1e3) if vis[d].size else "-"
                 for d in DETECTORS]
        lines.append(f"| z boundary error {name} against the visible extent (true deviation > "
                     f"{VISIBLE_SIGMA:g} map sigma), mm: diagnostic | {cells[0]} | {cells[1]} | |")
    return "\n".join(lines)


def visible_z_errors(cases: Sequence[CaseResult], det: str) -> np.ndarray:
    """|z_start - visible start| and |z_end - visible end| of the matched ranges, metres.

    The same one-to-one matches as the boundary errors, scored against
    :func:`visible_z_intervals` instead of the exact support (damages with no visible extent
    left out).
    """
    from damage_inspection.core.metrics import match_ranges

    errs: list[float] = []
    for c in cases:
        if not c.visible:
            continue
        matches, _ = match_ranges(c.detected[det], c.truth)
        for i, j in matches:
            v = c.visible[j]
            if v is not None:
                errs += [abs(c.detected[det][i].z_start - v[0]),
                         abs(c.detected[det][i].z_end - v[1])]
    return np.asarray(errs, dtype=np.float64)


def _matched_by_all(c: CaseResult) -> dict[str, dict[int, int]]:
    """Per detector, ``{true index: detected index}`` of its one-to-one matches."""
    from damage_inspection.core.metrics import match_ranges

    return {d: {j: i for i, j in match_ranges(c.detected[d], c.truth)[0]} for d in DETECTORS}


def _paired_z_errors(cases: Sequence[CaseResult], det: str) -> np.ndarray:
    """z boundary errors (metres) of ``det`` on the true damages every detector matched."""
    errs: list[float] = []
    for c in cases:
        matched = _matched_by_all(c)
        for j, i in matched[det].items():
            if all(j in matched[d] for d in DETECTORS):
                r, t = c.detected[det][i], c.truth[j]
                errs += [abs(r.z_start - t.z_start), abs(r.z_end - t.z_end)]
    return np.asarray(errs, dtype=np.float64)


def _depth_rel_ok(cases: Sequence[CaseResult], det: str, common: bool = False) -> float:
    """Fraction of the matched ranges whose depth is within 15 um + 10 % of the truth.

    ``common``: only the true damages that every detector matched (a paired comparison:
    a detector that finds more shallow damages is otherwise scored on harder ones).
    """
    ok = n = 0
    for c in cases:
        matched = _matched_by_all(c)
        for j, i in matched[det].items():
            if common and not all(j in matched[d] for d in DETECTORS):
                continue
            err = abs(c.detected[det][i].max_depth - c.truth[j].max_depth)
            ok += err <= 15e-6 + 0.1 * c.truth[j].max_depth
            n += 1
    return ok / n if n else math.nan


def _recall_where(cases: Sequence[CaseResult], det: str,
                  keep: Callable[[float, float, float], bool]) -> float:
    """Recall over the true damages for which ``keep(depth, noise_sigma, registration_sigma)``
    holds (metres)."""
    found = n = 0
    for c in cases:
        m = c.metrics[det]
        for depth, f in zip(m.true_depths, m.found, strict=True):
            if keep(depth, c.noise_sigma, c.registration_sigma):
                n += 1
                found += f
    return found / n if n else math.nan


def breakdown_tables(cases: Sequence[CaseResult]) -> str:
    """Markdown tables by noise level and by damage depth."""
    lines = ["| noise, um | scans | slice F1 LSTM / thr | recall LSTM / thr | "
             "z err median mm LSTM / thr | z err p95 mm LSTM / thr | alarms on undamaged "
             "LSTM / thr |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for lo, hi in zip(NOISE_BINS[:-1], NOISE_BINS[1:], strict=True):
        sub = [c for c in cases if lo <= c.noise_sigma < hi or (hi == NOISE_BINS[-1]
                                                                 and c.noise_sigma == hi)]
        if not sub:
            continue
        s = {d: summarise([c.metrics[d] for c in sub]) for d in DETECTORS}

        def pair(key: str, pct: bool = False, s: dict = s) -> str:
            return f"{_fmt(s['lstm'][key], pct)} / {_fmt(s['threshold'][key], pct)}"

        lines.append(f"| {lo * 1e6:.0f}-{hi * 1e6:.0f} | {len(sub)} | {pair('slice_f1', True)} | "
                     f"{pair('range_recall', True)} | {pair('z_err_median_mm')} | "
                     f"{pair('z_err_p95_mm')} | {pair('undamaged_with_alarm')} |")
    lines += ["", "| true depth | damages | recall LSTM | recall threshold |",
              "| --- | --- | --- | --- |"]
    for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:], strict=True):
        n = sum(1 for c in cases for d in c.metrics["lstm"].true_depths if lo <= d < hi)
        if not n:
            continue
        r = {d: _recall_where(cases, d, lambda depth, _n, _r, lo=lo, hi=hi: lo <= depth < hi)
             for d in DETECTORS}
        label = f"{lo * 1e3:g}-{hi * 1e3:g} mm" if hi < 1 else f">= {lo * 1e3:g} mm"
        lines.append(f"| {label} | {n} | {_fmt(r['lstm'], True)} | "
                     f"{_fmt(r['threshold'], True)} |")
    for k_lo, k_hi in ((0, 2), (2, 4), (4, 10), (10, math.inf)):
        n = sum(1 for c in cases for d in c.metrics["lstm"].true_depths
                if k_lo * c.noise_sigma <= d < k_hi * c.noise_sigma)
        if not n:
            continue
        r = {d: _recall_where(cases, d, lambda depth, noise, _r, a=k_lo, b=k_hi:
                              a * noise <= depth < b * noise) for d in DETECTORS}
        lines.append(f"| {k_lo}-{k_hi} noise sigma | {n} | {_fmt(r['lstm'], True)} | "
                     f"{_fmt(r['threshold'], True)} |")
    return "\n".join(lines)


def calibration(cases: Sequence[CaseResult], det: str) -> tuple[list[Any], float]:
    """Reliability of ``det``'s reported ranges over the suite (:func:`metrics.reliability`):
    a range is real when it overlaps a true damage of its scan."""
    conf, real = [], []
    for c in cases:
        _matches, covering = match_ranges(c.detected[det], c.truth)
        for i, r in enumerate(c.detected[det]):
            conf.append(r.confidence)
            real.append(i in covering)
    return reliability(conf, real)


def calibration_table(cases: Sequence[CaseResult]) -> str:
    """Markdown reliability table of each detector's range confidence, with its ECE."""
    lines = ["| detector | confidence | ranges | mean confidence | share real |",
             "| --- | --- | --- | --- | --- |"]
    eces = []
    for det in DETECTORS:
        bins, ece = calibration(cases, det)
        eces.append(f"{det} {ece:.3f}" if math.isfinite(ece) else f"{det} -")
        for b in bins:
            lines.append(f"| {det} | {b.lo:g}-{b.hi:g} | {b.count} | {b.mean_confidence:.3f} | "
                         f"{b.share_real:.3f} |")
    return "\n".join(lines + ["", "Expected calibration error: " + ", ".join(eces) + "."])


def thesis_table(cases: Sequence[CaseResult]) -> str:
    """Markdown table of the thesis experiments with the thesis's figures beside ours."""
    lines = ["| experiment | detector | slice accuracy | found / true | z boundary errors, mm "
             "| thesis |", "| --- | --- | --- | --- | --- | --- |"]
    groups: dict[str, list[CaseResult]] = {}
    for c in cases:
        groups.setdefault(c.name, []).append(c)
    for name, sub in groups.items():
        thesis = THESIS["noise"] if "50 um" in name else (
            THESIS["slice_accuracy"] + "; " + THESIS["boundary_error"])
        for d in DETECTORS:
            s = summarise([c.metrics[d] for c in sub])
            z = [e for c in sub for e in c.metrics[d].z_errors]
            zs = (f"{np.median(z) * 1e3:.3f} (max {np.max(z) * 1e3:.3f})" if z else "-")
            found = sum(sum(c.metrics[d].found) for c in sub)
            lines.append(f"| {name} ({len(sub)} scan{'s' if len(sub) > 1 else ''}) | {d} | "
                         f"{_fmt(s['slice_accuracy'], True)} | {found} / {s['true_damages']} "
                         f"| {zs} | {thesis if d == 'lstm' else ''} |")
    return "\n".join(lines)


def evaluate(n_scans: int = 60, seed: int = 0, model_path: str = "", thesis: bool = True,
             progress: Callable[[str], None] | None = None,
             scan_input: str = "stamped") -> tuple[str, dict[str, Any]]:
    """Run the suite; returns the markdown report and the raw summaries.

    ``scan_input`` (:data:`SCAN_INPUTS`): how every scan reaches the pipeline."""
    t0 = time.perf_counter()
    cases = random_suite(n_scans, seed, model_path, progress, scan_input)
    t_suite = time.perf_counter() - t0
    lstm_s = [c.seconds.get("lstm", math.nan) for c in cases]
    parts = [
        "## Random suite (unseen seeds)", "", summary_table(cases), "",
        "### By noise level and damage depth", "", breakdown_tables(cases), "",
        "### Calibration of the range confidence", "",
        "A range reported at confidence p should be real (overlap a true damage) with "
        "frequency p.", "", calibration_table(cases), "",
        f"LSTM classify + ranges per scan: median {1e3 * np.nanmedian(lstm_s):.1f} ms; "
        f"suite {t_suite:.0f} s.",
    ]
    th: list[CaseResult] = []
    if thesis:
        th = thesis_suite(model_path, progress, scan_input)
        parts += ["", "## The thesis's experiments", "", thesis_table(th)]
    raw = {d: summarise([c.metrics[d] for c in cases]) for d in DETECTORS}
    return "\n".join(parts) + "\n", {"random": raw, "cases": cases, "thesis_cases": th}
