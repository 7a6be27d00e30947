"""The one place the stages are chained (ROS-free).

Each stage is a function the matching node calls on its own message, and :func:`detect_points`
chains them in one process for ``damage-inspect detect``, the tests and the benchmarks, so the
nodes and the offline path cannot drift apart.

    clean_stage (its stride -> fit_stage) -> seat_stage + slice_stage -> classify_stage
        -> ranges_stage -> build_report
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from damage_inspection.clean.cleaning import (
    NO_TABLE,
    CleanParams,
    CleanResult,
    clean_scan,
    clipped_band,
)
from damage_inspection.clean.table import PlaneFit
from damage_inspection.core.parameters import check, param
from damage_inspection.core.report import DamageRange, DamageReportData, PartEstimate
from damage_inspection.detect.domain import domain_warnings, training_domain
from damage_inspection.detect.ranges import RangeOptions, extract_ranges
from damage_inspection.detect.reference import subtract_reference
from damage_inspection.detect.rescan import rescan_requests
from damage_inspection.detect.significance import (
    DEFAULT_ALPHA,
    UNREGISTERED_MIN_EFFECT,
    fdr_keep,
    range_evidence,
)
from damage_inspection.detect.slicing import DeviationMap, MapOptions, build_deviation_map
from damage_inspection.detect.threshold_detector import threshold_detect
from damage_inspection.detect.wavelets import slice_features
from damage_inspection.geometry.end_faces import end_face_mask, seated_fit, table_below
from damage_inspection.geometry.fitting import (
    CylinderEstimate,
    CylinderFit,
    FailedFit,
    estimate_cylinder,
    finish_cylinder,
    fit_sample,
)
from damage_inspection.geometry.frames import PartFrame
from damage_inspection.geometry.registration import PassRegistration, register_scan

DETECTORS = ("auto", "lstm", "threshold")


@dataclass(frozen=True)
class DetectParams:
    """Parameters of the whole pipeline (SI units). Nodes expose them as ROS parameters.

    Each field's description, unit and range are declared once, with the field
    (:func:`core.parameters.param`); :meth:`validate` checks them and the nodes declare their
    parameters from them. ``clean`` is the whole-scan cleaning (:class:`CleanParams`).
    ``register_passes`` moves each pass onto the fitted cylinder before the map is built
    (:func:`registration.register_scan`) where the points' passes are known (line stamps) or
    can be told from the point order. A kept range's confidence is at most one minus its
    evidence p-value (:func:`map_ranges`).
    """

    clean: CleanParams = field(default_factory=CleanParams)
    clean_lines: bool = param(True, "per-line cleaning (spikes, fragments, ghost returns) as "
                              "lines arrive", node=False)
    slice_pitch: float = param(5e-5, "slice thickness along the axis, m (thesis 6.2.6: "
                               "0.05 mm)", 1e-6, 1e-2)
    angle_bins: int = param(0, "samples around a slice: 0 picks them from the arc length, "
                            "else 360-100000 (1-359 are refused at start-up)", 360, 100_000,
                            also=(0,))
    register_passes: bool = param(True, "move each pass (told apart by the pauses between "
                                  "lines, else by the point order) onto the fitted cylinder "
                                  "before slicing: the arm places every pass with its own "
                                  "error")
    detector: str = param("auto", "slice classifier: auto (LSTM if a model loads), lstm, or "
                          "threshold (classical tolerance map)", choices=DETECTORS)
    model_path: str = param("", "LSTM weights file; empty: the model shipped in the package")
    probability_threshold: float = param(0.5, "a slice is damaged at this probability or more",
                                         0.01, 0.99)
    k_sigma: float = param(4.0, "tolerance in units of the map noise (threshold detector; "
                           "range regions in damaged slices)", 0.5, 50.0)
    evidence_gate: bool = param(True, "report a range only where the points show it above the "
                                "scan's own noise")
    evidence_alpha: float = param(DEFAULT_ALPHA, "false-discovery rate of that test over a "
                                  "scan's ranges", 1e-6, 0.5)
    seed: int = param(0, "seed of the sample-consensus stages", 0, 2**31 - 1)

    def validate(self) -> None:
        """Raise ValueError naming the first parameter out of its range (the table above)."""
        self.clean.validate()
        check(self)

    def with_(self, **changes: Any) -> DetectParams:
        """A copy with some fields changed."""
        return replace(self, **changes)


@dataclass
class SliceStage:
    """What the slicer hands on: the deviation map and the per-slice features."""

    dmap: DeviationMap
    features: np.ndarray
    warnings: list[str] = field(default_factory=list)
    end_face_points: dict[str, int] = field(default_factory=dict)
    registration: PassRegistration | None = None


@dataclass
class Classification:
    """Per-slice damage probability and which detector gave it."""

    probability: np.ndarray
    detector: str
    warnings: list[str] = field(default_factory=list)


@dataclass
class DetectResult:
    """Everything :func:`detect_points` made, for the CLI, the plots and the evaluation."""

    report: DamageReportData
    clean: CleanResult | None = None
    fit: CylinderFit | FailedFit | None = None
    slices: SliceStage | None = None
    classification: Classification | None = None


# -- the stages ---------------------------------------------------------------------------


def clean_stage(points: np.ndarray, params: DetectParams, overwrite_input: bool = False,
                on_sample: Callable[[np.ndarray], None] | None = None,
                point_pass: np.ndarray | None = None) -> CleanResult:
    """Whole-scan cleaning: non-finite, table, outliers, duplicates, optional decimation.

    ``overwrite_input``: the caller gives ``points`` away (see :func:`cleaning.clean_scan`).
    ``on_sample``: called with the scan's stride for :func:`fit_stage` (a copy, at most
    :data:`fitting.FIT_SAMPLE_POINTS`) as soon as the table is clipped, before the outlier and
    duplicate steps: the node suite fits it while the cleaner goes on.
    ``point_pass``: the pass of each point, kept alongside (``result.point_pass``).
    """
    hook = None if on_sample is None else (lambda pts: on_sample(fit_sample(pts).copy()))
    return clean_scan(points, params.clean, rng=params.seed, overwrite_input=overwrite_input,
                      on_table_clipped=hook, point_pass=point_pass)


def fit_stage(sample: np.ndarray, params: DetectParams) -> CylinderEstimate | FailedFit:
    """The nominal cylinder's axis, radius and noise, found without a region of interest.

    Found on ``sample``, a stride of the scan (:func:`fitting.fit_sample`) taken once its table
    is clipped, before the outlier and duplicate steps of the cleaning (:func:`clean_stage`'s
    ``on_sample``): the fit is robust to what those remove, so the node suite fits while the
    cleaner goes on. (A table left in is not always harmless: on a noise-free scan its points
    set the noise scale.) Completed over every cleaned point by :func:`seat_stage`. Falsy (a
    FailedFit) when there is no cylinder.
    """
    return estimate_cylinder(sample, rng=params.seed + 1)


Cylindrical = tuple[np.ndarray, np.ndarray, np.ndarray]


def seat_stage(
    estimate: CylinderEstimate, points: np.ndarray, params: DetectParams,
    table: PlaneFit | None = None,
) -> tuple[CylinderFit | FailedFit, Cylindrical | None]:
    """The fit completed over every cleaned point, its origin seated on the table, and every
    point's part-frame cylindrical coordinates ``(z, angle, rho)`` for the slicer.

    :func:`fitting.finish_cylinder`: the inliers, the part's extent, the checks that it is a
    cylinder at all (falsy, with no coordinates, when not). The coordinates are computed
    once, in the cloud's precision (float32 for a scan: nm of round-off, half the time and
    memory), about the estimate's axis point, then shifted along the axis to the final origin
    (which changes neither angle nor rho). With the table plane the cleaner found, the origin
    is seated on it (the band the cleaner clipped about the table also took the part's lowest
    fraction of a millimetre).
    """
    frame = PartFrame(estimate.centre, estimate.axis)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows: the map drops them
        z, ang, rho = frame.to_cylindrical(points, dtype=None)
    fit = finish_cylinder(estimate, points, return_mask=False, cylindrical=(z, ang, rho))
    if not fit:
        return fit, None
    if table is None and params.clean.find_table:
        # The cleaner's search found none; with the axis known, look under the part.
        table = table_below(points, z, ang, rho, fit,
                            float((fit.origin - estimate.centre) @ estimate.axis))
        if table is not None:
            band = clipped_band(params.clean, table)
            with np.errstate(invalid="ignore"):
                z[table.height(points) < band] = np.nan  # its points, and all beyond it
            fit = replace(fit, warnings=[*fit.warnings, TABLE_FROM_AXIS.format(
                n=table.inlier_count, tilt=math.degrees(math.acos(min(1.0, abs(float(
                    table.normal @ fit.axis))))), band=band * 1e3)])
            fit = seated_fit(fit, table, band)
    elif table is not None:
        fit = seated_fit(fit, table, table_band(params, table))
    z -= z.dtype.type((fit.origin - estimate.centre) @ estimate.axis)
    return fit, (z, ang, rho)


#: Version of the REPORT.json layout (docs/report.schema.json); raised when a key changes.
REPORT_SCHEMA_VERSION = 1
#: The units of REPORT.json's keys (their names say them too).
REPORT_UNITS = {"length": "mm", "depth": "mm", "area": "mm2", "volume": "mm3", "angle": "deg",
                "time": "s"}


def report_provenance(params: DetectParams | None, detector: str,
                      model_path: str = "") -> dict[str, Any]:
    """What a REPORT.json says of how it was made: the layout's version, the tool's version,
    the model file and its SHA-256 (when the LSTM labelled the slices), the time it was
    written (UTC), the units, and the pipeline parameters used when known (SI, as
    ``DetectParams`` holds them)."""
    from damage_inspection import __version__

    out: dict[str, Any] = {
        "schema_version": REPORT_SCHEMA_VERSION,
        "tool": {"name": "damage_inspection", "version": __version__},
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "units": dict(REPORT_UNITS),
    }
    if detector == "lstm":
        from damage_inspection.detect.slice_inputs import DEFAULT_MODEL

        path = Path(model_path or (params.model_path if params else "") or DEFAULT_MODEL)
        try:
            out["model"] = {"path": path.name,
                            "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
        except OSError:
            pass
    if params is not None:
        out["parameters_si"] = json.loads(json.dumps(asdict(params), default=str))
    return out


#: The warning of a table found under the part once its axis was known (it replaces the
#: cleaner's :data:`cleaning.NO_TABLE`; :func:`without_no_table`).
TABLE_FROM_AXIS = ("table plane found under the part from its axis ({n} points, {tilt:.1f} deg "
                   "from normal to it): its points and the band of {band:.2f} mm about it left "
                   "out of the slices")


def without_no_table(warnings: list[str]) -> list[str]:
    """``warnings`` without the cleaner's "no table" when a table was found from the axis."""
    if any(w.startswith(TABLE_FROM_AXIS.split("(")[0]) for w in warnings):
        return [w for w in warnings if w != NO_TABLE]
    return warnings


def table_band(params: DetectParams, table: PlaneFit) -> float:
    """Half-width of the band the cleaner clipped about the table, metres."""
    return clipped_band(params.clean, table)


def part_estimate(fit: CylinderFit | FailedFit | None) -> PartEstimate:
    """The report's PartGeometry from a fit (an empty one when the fit failed)."""
    if not fit:
        return PartEstimate(shape="", radius=0.0, length=0.0)
    return fit.to_part_estimate()


def slice_stage(points: np.ndarray, part: PartEstimate, params: DetectParams,
                cylindrical: Cylindrical | None = None,
                point_pass: np.ndarray | None = None) -> SliceStage:
    """Deviation map at ``slice_pitch`` and the classifier features of every slice.

    ``cylindrical``: the points' ``(z, angle, rho)`` in ``part``'s frame when the caller has
    them (:func:`seat_stage`); they may be overwritten. ``point_pass``: the pass of each
    point; with ``params.register_passes`` each pass is first moved onto the cylinder
    (:func:`registration.register_scan`: the arm places every pass with its own error; where
    ``point_pass`` is None or names one pass only, the passes are looked for in the point
    order).
    """
    frame = PartFrame(np.asarray(part.axis_origin), np.asarray(part.axis_direction))
    if cylindrical is None:
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows: map drops them
            cylindrical = frame.to_cylindrical(points, dtype=None)
    z, ang, rho = cylindrical
    del cylindrical
    mask, faces, (z_lo, z_hi) = end_face_mask(z, rho, part.radius, part.rms_residual)
    # Slices start at the part-frame origin; an end face's slab is left out at either end.
    z_lo = max(0.0, z_lo)
    z_hi = min(part.length, z_hi) if z_hi > z_lo else part.length
    registration = None
    if params.register_passes:
        if not rho.flags.writeable:
            rho = rho.copy()
        registration = register_scan(z, ang, rho, part.radius, point_pass, (z_lo, z_hi))
    dmap = build_deviation_map(
        None, frame, part.radius,
        MapOptions(slice_pitch=params.slice_pitch, angle_bins=params.angle_bins or None,
                   z_range=(0.0, z_hi)),
        cylindrical=(z, ang, rho),
        exclude=mask if faces["top_face"] or faces["bottom_face"] else None,
    )
    del z, ang, rho, mask
    dmap.passes_registered = registration is not None and registration.offsets_removed
    features = slice_features(dmap) if dmap else np.zeros((dmap.n_slices, 0), np.float32)
    warnings = list(registration.warnings if registration is not None else []) + dmap.warnings
    return SliceStage(dmap=dmap, features=features, warnings=warnings, end_face_points=faces,
                      registration=registration)


def classify_stage(stage: SliceStage, params: DetectParams) -> Classification:
    """Per-slice damage probability: the LSTM when asked for ("lstm", "auto"), else threshold.

    With "auto", a model file that does not load (not ours, damaged) falls back to the
    threshold detector and says so in the warnings; with "lstm" it is an error. A scan outside
    the LSTM's training domain (its model card's) is said so in the warnings
    (:func:`domain.domain_warnings`).
    """
    warnings: list[str] = []
    if params.detector in ("auto", "lstm"):
        from damage_inspection.detect.lstm_numpy import classify_slices
        from damage_inspection.detect.slice_inputs import DEFAULT_MODEL, ModelError

        try:
            probability = classify_slices(stage.dmap, stage.features, params.model_path)
            domain = training_domain(params.model_path or DEFAULT_MODEL)
            return Classification(np.asarray(probability, np.float32), "lstm",
                                  warnings=domain_warnings(stage.dmap, domain)
                                  if stage.dmap else [])
        except ModelError as exc:
            if params.detector == "lstm":
                raise
            warnings.append(f"LSTM model not usable ({exc}): slices labelled by the classical "
                            "deviation-threshold detector")
    result = threshold_detect(stage.dmap, k_sigma=params.k_sigma)
    return Classification(
        np.asarray(result.slice_probability, np.float32), "threshold", warnings=warnings,
    )


def preload_classifier(params: DetectParams, prefer_torch: bool = False) -> str | None:
    """Load the LSTM now rather than on the first scan: its numpy weights, or torch and the
    ``.pt`` (~1.8 s) where the model has no matching numpy companion or ``prefer_torch`` (a
    long-running node: warm, torch classifies a scan ~0.1 s faster than numpy).

    Returns None when ready (or not needed), else the reason it cannot be used.
    """
    if params.detector not in ("auto", "lstm"):
        return None
    from damage_inspection.detect.lstm_numpy import numpy_model_for
    from damage_inspection.detect.slice_inputs import ModelError

    try:
        if prefer_torch or numpy_model_for(params.model_path) is None:
            from damage_inspection.detect.classifier import cached_model

            cached_model(params.model_path)
    except ModelError as exc:
        return str(exc)
    return None


def ranges_stage(
    stage: SliceStage, labels: Classification, params: DetectParams,
    warnings: list[str] | None = None,
) -> list[DamageRange]:
    """Damaged slices and the deviation map inside them -> damage ranges.

    The regions are always found again from the map (not taken from the classifier), so the
    node path, where only the probabilities travel, gives the same ranges as ``detect``.
    What could not be turned into a range is said in ``warnings``.
    """
    return map_ranges(stage.dmap, labels.probability, params, warnings)


def map_ranges(dmap: DeviationMap, probability: np.ndarray, params: DetectParams,
               warnings: list[str] | None = None) -> list[DamageRange]:
    """The ranges of a map's damaged slices that the points show (``params.evidence_gate``).

    Each candidate range (:func:`ranges.extract_ranges`) is tested against the scan's own
    noise (:func:`significance.range_evidence`), the false-discovery rate held at
    ``params.evidence_alpha`` over the scan (:func:`significance.fdr_keep`); those that fail
    are left out and counted in ``warnings``. A kept range's confidence is at most one minus
    its p-value: the classifier's mean probability cannot vouch for more than the points do.
    """
    notes = warnings if warnings is not None else []
    found = extract_ranges(dmap, probability, threshold=params.probability_threshold,
                           options=RangeOptions(k_sigma=params.k_sigma), warnings=notes)
    if not params.evidence_gate or not found:
        return found
    min_effect = 0.0 if dmap.passes_registered else UNREGISTERED_MIN_EFFECT
    evidence = fdr_keep(range_evidence(dmap, found, seed=params.seed),
                        alpha=params.evidence_alpha, min_effect=min_effect)
    kept = []
    for rng, ev in zip(found, evidence, strict=True):
        if ev.kept:
            kept.append(replace(rng, id=len(kept),
                                confidence=float(min(rng.confidence, 1.0 - ev.p_value))))
    dropped = [(r, ev) for r, ev in zip(found, evidence, strict=True) if not ev.kept]
    if dropped:
        shown = "; ".join(
            f"z {r.z_start * 1e3:.2f}-{r.z_end * 1e3:.2f} mm at "
            f"{math.degrees(r.angle_start):.0f} deg: {ev.reason}" for r, ev in dropped[:3])
        more = f" (and {len(dropped) - 3} more)" if len(dropped) > 3 else ""
        notes.append(f"{len(dropped)} of {len(found)} candidate ranges not reported: the points "
                     f"do not show them above this scan's own noise at FDR "
                     f"{params.evidence_alpha:g} ({shown}{more})")
    return kept


def build_report(
    scan_id: str,
    part: PartEstimate,
    params: DetectParams,
    stage: SliceStage | None = None,
    labels: Classification | None = None,
    ranges: list[DamageRange] | None = None,
    complete: bool = True,
    warnings: list[str] | None = None,
    source: str = "",
    timing_s: dict[str, float] | None = None,
) -> DamageReportData:
    """The DamageReport record; a report without slices says why in its warnings. Where a
    map was made, its extras hold the map's resolution and the rescan requests
    (``detect.rescan``)."""
    report = DamageReportData(
        scan_id=scan_id,
        part=part,
        # The map's own pitch: in the node suite the slicer's, whatever the publisher's says.
        slice_pitch=stage.dmap.slice_pitch if stage is not None else params.slice_pitch,
        slice_count=stage.dmap.n_slices if stage is not None else 0,
        ranges=list(ranges or []),
        complete=complete,
        warnings=_unique(warnings or []),
        source=source,
        detector=labels.detector if labels is not None else "",
        slice_damage_probability=(
            [float(p) for p in labels.probability] if labels is not None else []),
        timing_s=dict(timing_s or {}),
        # What the map can resolve, beside the damage it found (JSON only: the message
        # carries the map's own figures on /inspection/slices).
        extra={"resolution": stage.dmap.resolution()} if stage is not None and stage.dmap
        else {},
    )
    if stage is not None and stage.dmap:
        report.extra["rescan_requests"] = [
            r.to_json() for r in rescan_requests(stage.dmap, report.ranges, part)]
    return report


def _unique(items: list[str]) -> list[str]:
    return list(dict.fromkeys(items))


# -- the whole pipeline in one process ------------------------------------------------------


def detect_points(
    points: np.ndarray,
    params: DetectParams | None = None,
    scan_id: str = "scan",
    source: str = "",
    complete: bool = True,
    warnings: list[str] | None = None,
    timing_s: dict[str, float] | None = None,
    consume: bool = False,
    point_pass: np.ndarray | None = None,
    reference: DeviationMap | None = None,
) -> DetectResult:
    """Run clean -> fit -> slice -> classify -> ranges on one scan's points.

    Parameters
    ----------
    points : (N, 3) array, metres, measurement frame
    params : DetectParams, optional
    scan_id, source : str
        Copied into the report.
    complete : bool
        False when the scan is known to be incomplete (the report says so).
    warnings : list of str
        Warnings from earlier steps (reading, line accounting) to carry into the report.
    timing_s : dict
        Earlier steps' timings (e.g. ``read``) to carry into the report.
    consume : bool
        The caller hands ``points`` over (its only reference: ``detect_file`` does) and wants
        the report, not the clouds: cleaning may overwrite the points instead of copying them
        (:func:`cleaning.clean_scan`), and the cleaned cloud is dropped once sliced
        (``result.clean.points`` is then empty), so that neither is held while the classifier
        loads.
    point_pass : (N,) integer array, optional
        The pass of each point (:class:`scan_assembly.AssembledScan`), for the per-pass
        registration (``params.register_passes``).
    reference : DeviationMap, optional
        The map of a good part of the same design: its designed features are subtracted from
        this scan's map before classification (:func:`reference.subtract_reference`).

    Returns
    -------
    DetectResult
        Never raises for a scan that merely holds no cylinder: the report then has no slices
        and says why.
    """
    params = params or DetectParams()
    params.validate()
    notes = list(warnings or [])
    timing = dict(timing_s or {})
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timing[name] = now - clock
        clock = now

    # The axis is found on a stride of the scan once its table is clipped, as the fitter node
    # does while the cleaner goes on.
    samples: list[np.ndarray] = []
    cleaned = clean_stage(np.asarray(points), params, overwrite_input=consume,
                          on_sample=samples.append, point_pass=point_pass)
    # The raw cloud is not needed past cleaning: if the caller handed over its only reference
    # (``detect_file`` does), a 10 M-point scan frees 120 MB here.
    del points
    notes += cleaned.warnings
    lap("clean")
    fit: CylinderEstimate | CylinderFit | FailedFit | None = None
    cylindrical = None
    if cleaned.points.shape[0]:
        fit = fit_stage(samples.pop() if samples else fit_sample(cleaned.points), params)
        if fit:
            fit, cylindrical = seat_stage(fit, cleaned.points, params, cleaned.table)
    lap("fit")
    if not fit:
        part = part_estimate(fit)
        reason = getattr(fit, "reason", "no points left after cleaning")
        notes.append(f"no cylinder found: {reason}")
        timing["total"] = sum(timing.values())
        report = build_report(scan_id, part, params, complete=complete, warnings=notes,
                              source=source, timing_s=timing)
        return DetectResult(report=report, clean=cleaned, fit=fit)
    notes += fit.warnings
    notes[:] = without_no_table(notes)
    part = part_estimate(fit)
    stage = slice_stage(cleaned.points, part, params, cylindrical, cleaned.point_pass)
    del cylindrical
    if reference is not None and stage.dmap:
        dmap, said = subtract_reference(stage.dmap, reference)
        if dmap is not stage.dmap:
            stage = dataclasses.replace(stage, dmap=dmap, features=slice_features(dmap))
        notes += said
    if consume:
        cleaned.points = cleaned.points[:0].copy()
    notes += stage.warnings
    lap("slice")
    labels = classify_stage(stage, params)
    notes += labels.warnings
    lap("classify")
    ranges = ranges_stage(stage, labels, params, notes)
    lap("ranges")
    timing["total"] = sum(timing.values())
    report = build_report(scan_id, part, params, stage, labels, ranges, complete, notes,
                          source, timing)
    return DetectResult(report=report, clean=cleaned, fit=fit, slices=stage,
                        classification=labels)
