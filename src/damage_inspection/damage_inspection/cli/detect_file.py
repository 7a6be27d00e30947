"""``damage-inspect detect INPUT --report REPORT.json``: the whole pipeline in one process.

INPUT is a rosbag2 MCAP (its ``/aacmm/scan_lines``, assembled and counted exactly as the
cleaner node does) or a point file (``.xyz .txt .csv .asc .pcd .ply .e57``; ``--units`` gives its
unit; in scan order it is cut into laser lines and cleaned line by line like a bag). Same
library code as the nodes: ``scan_assembly`` then ``pipeline.detect_points``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from damage_inspection.clean.scan_assembly import ScanAssembler
from damage_inspection.core.report import (
    format_report,
    read_report_json,
    report_to_json,
    write_ranges_csv,
    write_report_json,
)
from damage_inspection.core.tolerance import (
    Tolerance,
    detection_exit_status,
    load_tolerance_yaml,
    verdict,
    verdict_exit_status,
)
from damage_inspection.detect.slicing import DeviationMap
from damage_inspection.io.pointfiles import SUFFIXES, cut_into_lines, read_point_file
from damage_inspection.pipeline import (
    DetectParams,
    DetectResult,
    detect_points,
    report_provenance,
)

POINT_FILE_SUFFIXES = set(SUFFIXES)


def _hand_over(holder: Any) -> Any:
    """``holder.points``, with the holder's reference dropped, so that the pipeline, which
    gets the only reference (``consume=True``), can clean it in place and free it."""
    points, holder.points = holder.points, None
    return points


#: Line period and pause between scans of the stamps :func:`pass_stamps` makes, ns.
_LINE_PERIOD_NS, _SCAN_PAUSE_NS = 10_000_000, 60_000_000_000


def pass_stamps(scan_of: np.ndarray | None, line_starts: np.ndarray) -> np.ndarray | None:
    """Stamps for the lines of a point file that says which scan each point is from (E57):
    a line period apart within a scan and a long pause between scans, so that the passes are
    told apart as a bag's are, by the pauses in the stamps. None for one scan or no scans."""
    if scan_of is None or np.unique(scan_of).size < 2 or not len(line_starts):
        return None
    line_scan = np.asarray(scan_of)[np.asarray(line_starts, dtype=np.int64)]
    new_scan = np.concatenate([[False], line_scan[1:] != line_scan[:-1]])
    return (np.arange(line_scan.size, dtype=np.int64) * _LINE_PERIOD_NS
            + np.cumsum(new_scan) * _SCAN_PAUSE_NS)


@dataclass
class ScanInput:
    """One input read and line-cleaned: its points (metres, measurement frame), each point's
    pass (or None), and its account."""

    points: np.ndarray
    point_pass: np.ndarray | None
    scan_id: str
    complete: bool
    warnings: list[str]


def read_input(path: str | Path, params: DetectParams | None = None, units: str = "auto"
               ) -> ScanInput:
    """A bag or a point file (``units``: see :func:`pointfiles.read_point_file`), its lines
    cleaned one by one as the cleaner node cleans them."""
    path = Path(path)
    params = params or DetectParams()
    if path.suffix.lower() in POINT_FILE_SUFFIXES:
        data = read_point_file(path, units=units)
        warnings = list(data.warnings)  # skipped junk lines and non-finite points among them
        scan_of = data.fields.get("scan")  # E57: each point's scan (a scanner position)
        data.fields = {}  # per-point extras (intensity...): not used by detection
        cuts = cut_into_lines(data.points)
        if cuts.scan_order and params.clean_lines:
            # In scan order the file's points are laser lines: cleaned one by one as a bag's
            # lines are, so that a point file scores as the bag of the same points.
            assembler = ScanAssembler(clean_lines=True)
            assembler.start(path.stem)
            assembler.add_lines(_hand_over(data), cuts.starts,
                                stamps_ns=pass_stamps(scan_of, cuts.starts))
            scan = assembler.finish()
            warnings += [w for w in scan.warnings if not w.startswith("no end marker")]
            data = scan
        elif data.points.shape[0] and params.clean_lines:
            warnings.append(f"the points of {path.name} are not in scan order: no laser lines "
                            "to clean one by one (ghost returns and spikes are left to the "
                            "whole-scan outlier removal)")
        # The passes of an E57 file's scans (from the stamps pass_stamps gave its lines).
        return ScanInput(_hand_over(data), getattr(data, "point_pass", None), path.stem, True,
                         warnings)
    if path.is_dir() or path.suffix.lower() == ".mcap":
        from damage_inspection.io.scan_bags import feed_bag_to_assembler

        scan, info = feed_bag_to_assembler(path, ScanAssembler(clean_lines=params.clean_lines))
        # The bag's own account first (a cut file, other scans in it, unreadable markers),
        # then the scan's: a report never hides why its scan is what it is.
        warnings = list(info.warnings) + [w for w in scan.warnings if w not in info.warnings]
        return ScanInput(_hand_over(scan), scan.point_pass, scan.scan_id, scan.complete,
                         warnings)
    raise ValueError(f"{path}: unknown input type {path.suffix!r} (a .mcap bag or one of "
                     f"{', '.join(sorted(POINT_FILE_SUFFIXES))})")


def merge_inputs(inputs: list[ScanInput], names: list[str]) -> ScanInput:
    """Several scans of one part in one measurement frame (a first scan and the rescans its
    report asked for) as one: the points one after another, each input's passes kept apart
    (an input without passes is one pass), the warnings each prefixed with its input's name,
    complete when every input is."""
    if len(inputs) == 1:
        return inputs[0]
    passes, next_pass = [], 0
    for inp in inputs:
        if inp.point_pass is None:
            own = np.zeros(inp.points.shape[0], np.int64)
        else:
            own = np.asarray(inp.point_pass, np.int64)
        passes.append(own + next_pass)
        next_pass += int(own.max()) + 1 if own.size else 1
    points = np.concatenate([inp.points for inp in inputs])
    for inp in inputs:
        inp.points = None  # the merged copy is the only one kept
    warnings = [f"{name}: {w}" for inp, name in zip(inputs, names, strict=True)
                for w in inp.warnings]
    warnings.append(f"{len(inputs)} scans merged ({', '.join(names)}): "
                    f"{next_pass} passes, registered to one cylinder")
    return ScanInput(points, np.concatenate(passes).astype(np.uint16), inputs[0].scan_id,
                     all(inp.complete for inp in inputs), warnings)


def detect_input(
    path: str | Path | list[str | Path], params: DetectParams | None = None,
    units: str = "auto", reference: DeviationMap | None = None,
) -> DetectResult:
    """Read a bag or a point file, or several scans of one part in one measurement frame
    (:func:`merge_inputs`), and run the pipeline on it (``reference``: the deviation map of
    a good part of the same design, see ``pipeline.detect_points``)."""
    paths = [Path(p) for p in path] if isinstance(path, list) else [Path(path)]
    params = params or DetectParams()
    t0 = time.perf_counter()
    data = merge_inputs([read_input(p, params, units) for p in paths],
                        [p.name for p in paths])
    timing = {"read": time.perf_counter() - t0}
    return detect_points(_hand_over(data), params, scan_id=data.scan_id,
                         source=" + ".join(str(p) for p in paths), complete=data.complete,
                         warnings=data.warnings, timing_s=timing, consume=True,
                         point_pass=data.point_pass, reference=reference)


def reference_map(path: str | Path | None, params: DetectParams, units: str = "auto"
                  ) -> tuple[DeviationMap | None, list[str]]:
    """The deviation map of ``detect --reference``'s good part (None without one) and what
    the report should say of it.

    Raises
    ------
    ValueError
        The reference holds no cylinder (it cannot be the part's design).
    """
    if path is None:
        return None, []
    found = detect_input(path, params, units=units)
    if found.slices is None or not found.slices.dmap:
        why = "; ".join(w for w in found.report.warnings if w.startswith("no cylinder")) or \
            "no deviation map"
        raise ValueError(f"{path}: not usable as a reference ({why})")
    # What the good part shows as ranges is its design: said, for the reader to check.
    notes = [f"reference {Path(path).name}: {len(found.report.ranges)} designed feature(s) "
             "(the ranges it shows on its own)"]
    return found.slices.dmap, notes


def params_from_args(args: Any) -> DetectParams:
    """The pipeline parameters the ``detect`` options give (validated)."""
    params = DetectParams(
        slice_pitch=args.slice_pitch_mm * 1e-3,
        angle_bins=args.angle_bins,
        register_passes=args.register_passes,
        # A model named on the command line is meant to be used: a bad file is an error.
        detector="lstm" if args.model and args.detector == "auto" else args.detector,
        model_path=args.model or "",
        evidence_gate=args.evidence_gate,
        seed=args.seed,
    )
    if args.evidence_alpha is not None:
        params = params.with_(evidence_alpha=args.evidence_alpha)
    params.validate()
    return params


def detect_command(args: Any) -> int:
    """Entry of the CLI's ``detect`` subcommand.

    ``--report -`` writes the JSON to standard output and the human-readable table to standard
    error, so that the JSON can be piped; ``--csv FILE`` writes the ranges as a table.
    """
    params = params_from_args(args)
    inputs = list(args.input) if isinstance(args.input, list) else [args.input]
    reference, reference_notes = reference_map(getattr(args, "reference", None), params,
                                               args.units)
    result = detect_input(inputs, params, units=args.units, reference=reference)
    result.report.warnings[:0] = reference_notes
    if reference is not None:
        result.report.extra["reference"] = str(args.reference)
    report = result.report
    report.extra.update(report_provenance(params, report.detector))
    status = detection_exit_status(report)
    tolerance = tolerance_from_args(args)
    if tolerance is not None:
        report.extra["verdict"] = verdict(report, tolerance)
        status = verdict_exit_status(report.extra["verdict"]["part"])
    meshes_dir = getattr(args, "repair_meshes", None)
    if meshes_dir:
        report.extra["repair_meshes"] = write_repair_meshes(
            report, result.slices.dmap if result.slices is not None else None, meshes_dir)
    to_stdout = str(args.report) == "-"
    human = sys.stderr if to_stdout else sys.stdout
    if getattr(args, "quiet", False):
        human = open(os.devnull, "w")  # noqa: SIM115 - closed below
    if to_stdout:
        json.dump(report_to_json(report), sys.stdout, indent=2)
        sys.stdout.write("\n")
        sys.stdout.flush()
    else:
        write_report_json(report, args.report)
    truth = None
    truth_file = Path(inputs[0]).with_name(Path(inputs[0]).name.removesuffix(".mcap")
                                           + ".truth.json")
    if len(inputs) == 1 and truth_file.is_file():
        truth = read_report_json(truth_file)
    print(format_report(report, truth), file=human)
    print(f"report: {'standard output' if to_stdout else args.report}", file=human)
    if getattr(args, "csv", None):
        print(f"ranges: {write_ranges_csv(report, args.csv)}", file=human)
    if args.plot:
        if result.slices is not None:
            from damage_inspection.io.plotting import plot_report

            print(f"picture: {plot_report(result.slices.dmap, report, args.plot)}", file=human)
        else:
            print("picture: none (no deviation map: see the warnings)", file=human)
    if getattr(args, "html", None):
        from damage_inspection.io.html_report import write_html_report

        dmap = result.slices.dmap if result.slices is not None else None
        print(f"inspection report: {write_html_report(report, args.html, dmap)}", file=human)
    if tolerance is not None:
        v = report.extra["verdict"]
        print(f"verdict: {v['part']}" + (f" (ranges {', '.join(map(str, v['out_of_tolerance']))}"
                                         " out of tolerance)" if v["out_of_tolerance"] else ""),
              file=human)
    if getattr(args, "verbose", False):
        resolution = report.extra.get("resolution")
        if resolution:
            print("resolution: " + ", ".join(f"{k} {v}" for k, v in resolution.items()),
                  file=human)
        print("parameters: " + ", ".join(f"{k} {v}" for k, v in
                                         report.extra.get("parameters_si", {}).items()
                                         if not isinstance(v, dict)), file=human)
    if human not in (sys.stdout, sys.stderr):
        human.close()
    return status


def write_repair_meshes(report: Any, dmap: Any, folder: str | os.PathLike[str]
                        ) -> list[dict[str, Any]]:
    """Each range's repair mesh (``io/repair_mesh.py``) as ``SCAN_rangeN.ply`` and ``.stl`` in
    ``folder``; what was written, for REPORT.json's ``repair_meshes``."""
    from damage_inspection.core.report import KIND_NAMES
    from damage_inspection.io.repair_mesh import range_repairs, write_ply_mesh, write_stl

    out: list[dict[str, Any]] = []
    if dmap is None:
        return out
    folder = Path(folder)
    by_id = {rng.id: rng for rng in report.ranges}
    for repair in range_repairs(report.ranges, dmap):
        rng, mesh = by_id[repair.range_id], repair.mesh
        # Not with_suffix: a scan id may hold a dot ("part.v2").
        stem = f"{report.scan_id or 'scan'}_range{rng.id}"
        ply = write_ply_mesh(mesh, folder / f"{stem}.ply")
        stl = write_stl(mesh, folder / f"{stem}.stl")
        out.append({"id": rng.id, "kind": KIND_NAMES.get(rng.kind, "dent"), "ply": ply.name,
                    "stl": stl.name, "volume_mm3": round(mesh.volume * 1e9, 5),
                    "report_volume_mm3": round(rng.volume * 1e9, 5),
                    "triangles": int(len(mesh.triangles)),
                    "closed": mesh.boundary_edges() == 0})
    return out


def tolerance_from_args(args: Any) -> Tolerance | None:
    """``--tolerance`` (a limit in mm for both kinds, or a YAML file of limits and zones),
    ``--tolerance-dent`` / ``--tolerance-bump`` (mm, overriding the part's default limits) and
    ``--min-area-mm2``; None when no limit was given."""
    given = getattr(args, "tolerance", None)
    dent = getattr(args, "tolerance_dent", None)
    bump = getattr(args, "tolerance_bump", None)
    area = getattr(args, "min_area_mm2", None)
    if given is None and dent is None and bump is None:
        return None
    both: float | None = None
    if given is not None:
        try:
            both = float(given)
        except ValueError:
            base = load_tolerance_yaml(given)
            tol = dataclasses.replace(
                base, dent=base.dent if dent is None else dent * 1e-3,
                bump=base.bump if bump is None else bump * 1e-3,
                min_area=base.min_area if not area else area * 1e-6,
            )  # fmt: skip
            tol.validate()
            return tol
    if (dent is None or bump is None) and both is None:
        raise ValueError("give --tolerance, or both --tolerance-dent and --tolerance-bump")
    tol = Tolerance(dent=(both if dent is None else dent) * 1e-3,
                    bump=(both if bump is None else bump) * 1e-3,
                    min_area=(area or 0.0) * 1e-6)  # fmt: skip
    tol.validate()
    return tol
