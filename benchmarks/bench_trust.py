"""Benchmark: how far the damage list can be trusted, on scans the detector was not made on.

Three sets, each detector beside the others in the same run, on the same deviation maps:

- ``dev``: scans from another scanner model (``--dev DIR``: its ``NAME.mcap`` bags, each with
  ``NAME.truth.json`` giving ``axis_direction``, ``axis_origin_mm`` and ``damages`` with
  ``kind``, ``z_start_mm``, ``z_end_mm``, ``angle_start_deg``, ``angle_end_deg``); without it
  the set is skipped and the output says so;
- ``bags``: the bundled bags with their truth (``bags/*.truth.json``);
- ``held-out``: simulated scans from generator settings training never used (noise 60-75 um
  where training stops at 60, 0.9-1.2 M points where it stops at 0.9 M, passes without
  pauses, 25 um of registration error per axis), a third of them undamaged, with training's
  damages (down to 20 um deep, scratches from 0.08 mm wide);
- ``other-scanner``: simulated scans as another scanner model takes them (``OTHER_SCANNER``: a
  shorter stand-off, a narrower fan and sparser lines than the simulator's own scanner, which
  is the only one training used; 0.4-1.3 M points, 4-6 passes without pauses, laser lines at
  0-90 degrees to the axis, noise 5-50 um, part and table tilted 0-35 degrees), of parts with
  damages such a scan resolves (dents, gouges, bumps, scratches at least 0.3 mm wide, 0.1-0.8
  mm deep), a third undamaged.

Detectors: ``lstm`` (the shipped pipeline: LSTM slices, ranges kept only where the points show
them, :mod:`damage_inspection.detect.significance`), ``lstm-ungated`` (the same slices, every
candidate range reported) and ``threshold`` (the classical deviation-map detector, gated as
the pipeline gates it); with ``--model PATH`` also ``candidate`` (that model's slices, gated),
to compare a retrained model with the shipped one on the same maps.

Figures per set and detector (the dev set's scorer's definitions): slice precision, recall and
F1 of the slices the reported ranges cover; ranges reported and matched; false ranges on clean
scans; z boundary and angle error p95 of the matched ranges.

    .venv/bin/python benchmarks/bench_trust.py [--dev DIR] [--held-out 9] [--other-scanner 15]
        [--seed 0] [--model PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from damage_inspection.cli.detect_file import detect_input
from damage_inspection.core.metrics import angle_error, angle_overlap
from damage_inspection.core.report import report_from_json
from damage_inspection.learn.training import (
    DataSpec,
    detect_simulated,
    random_damage,
    random_scan_case,
    seen_truth,
)
from damage_inspection.pipeline import (
    Classification,
    DetectParams,
    classify_stage,
    map_ranges,
)
from damage_inspection.sim.simulator import (
    PartSpec,
    ScannerSpec,
    ScanSpec,
    simulate_scan,
    tilt_rotation,
)

ROOT = Path(__file__).resolve().parents[1]
DETECTORS = ["lstm", "lstm-ungated", "threshold"]
#: Generator settings training never used (training: noise 0.5-60 um, 0.1-0.9 M points).
HELD_OUT = DataSpec(noise_sigma=(60e-6, 75e-6), target_points=(900_000, 1_200_000),
                    radius=(4e-3, 50e-3), length=(10e-3, 40e-3), p_undamaged=0.34)
#: A scanner model training never used (it used only ``ScannerSpec()``, the RS4): a shorter
#: stand-off and a narrower fan, fewer points per line and lines up to three times as fast.
OTHER_SCANNER = ScannerSpec(point_rate=600_000.0, max_points_per_line=3000,
                            max_line_rate=300.0, line_width=0.06, standoff=0.11,
                            standoff_range=0.03, accuracy_2sigma=40e-6,
                            min_point_spacing=20e-6)
#: The candidate model of ``--model`` (None: not run).
CANDIDATE: dict[str, str] = {}


@dataclasses.dataclass
class Truth:
    """One true damage in the detection's part frame: mm and degrees."""

    kind: str
    z0: float
    z1: float
    a0: float
    a1: float


def _deg_error(a: float, b: float) -> float:
    return math.degrees(angle_error(math.radians(a), math.radians(b)))


def score(truth: list[Truth], ranges: list[dict], pitch_mm: float, n_slices: int) -> dict:
    """Slice confusion and range matching (greedy on overlap area), as the dev set's scorer."""
    lo = np.arange(n_slices) * pitch_mm
    hi = lo + pitch_mm
    t_lab = np.zeros(n_slices, bool)
    p_lab = np.zeros(n_slices, bool)
    for t in truth:
        t_lab |= (hi > t.z0) & (lo < t.z1)
    for r in ranges:
        p_lab |= (hi > r["z_start_mm"]) & (lo < r["z_end_mm"])
    pairs = []
    for i, t in enumerate(truth):
        for j, r in enumerate(ranges):
            dz = min(t.z1, r["z_end_mm"]) - max(t.z0, r["z_start_mm"])
            da = angle_overlap((math.radians(t.a0), math.radians(t.a1)),
                               (math.radians(r["angle_start_deg"]),
                                math.radians(r["angle_end_deg"])))
            if dz > 0 and da > 0:
                pairs.append((dz * da, i, j))
    used_t: set[int] = set()
    used_r: set[int] = set()
    z_err: list[float] = []
    a_err: list[float] = []
    for _, i, j in sorted(pairs, reverse=True):
        if i in used_t or j in used_r:
            continue
        used_t.add(i)
        used_r.add(j)
        t, r = truth[i], ranges[j]
        z_err += [abs(r["z_start_mm"] - t.z0), abs(r["z_end_mm"] - t.z1)]
        a_err += [_deg_error(r["angle_start_deg"], t.a0), _deg_error(r["angle_end_deg"], t.a1)]
    return dict(tp=int((t_lab & p_lab).sum()), fp=int((~t_lab & p_lab).sum()),
                fn=int((t_lab & ~p_lab).sum()), n_true=len(truth), n_det=len(ranges),
                matched=len(used_t), clean_false=len(ranges) if not truth else 0,
                z_err=z_err, a_err=a_err)


def _ranges_json(ranges) -> list[dict]:
    return [dict(z_start_mm=r.z_start * 1e3, z_end_mm=r.z_end * 1e3,
                 angle_start_deg=math.degrees(r.angle_start),
                 angle_end_deg=math.degrees(r.angle_end)) for r in ranges]


def _all_detectors(result, params: DetectParams) -> dict[str, list[dict]]:
    """The ranges of every detector on one pipeline result's deviation map."""
    if result.slices is None:
        return {d: [] for d in DETECTORS}
    dmap = result.slices.dmap
    lstm: Classification = result.classification
    thr = classify_stage(result.slices, params.with_(detector="threshold"))
    out = {
        "lstm": _ranges_json(map_ranges(dmap, lstm.probability, params)),
        "lstm-ungated": _ranges_json(map_ranges(dmap, lstm.probability,
                                                params.with_(evidence_gate=False))),
        "threshold": _ranges_json(map_ranges(dmap, thr.probability, params)),
    }
    if CANDIDATE:
        cand = classify_stage(result.slices, params.with_(detector="lstm",
                                                          model_path=CANDIDATE["path"]))
        out["candidate"] = _ranges_json(map_ranges(dmap, cand.probability, params))
    return out


def _foreign_truth(path: Path, part_origin_mm: np.ndarray) -> list[Truth]:
    truth = json.loads(path.read_text())
    axis = np.asarray(truth["axis_direction"], float)
    offset = float(np.dot(part_origin_mm - np.asarray(truth["axis_origin_mm"]), axis))
    return [Truth(d["kind"], d["z_start_mm"] - offset, d["z_end_mm"] - offset,
                  d["angle_start_deg"], d["angle_end_deg"]) for d in truth["damages"]]


def _bag_truth(path: Path, part_origin_mm: np.ndarray) -> list[Truth]:
    truth = report_from_json(json.loads(path.read_text()))
    axis = np.asarray(truth.part.axis_direction, float)
    offset = float(np.dot(part_origin_mm - np.asarray(truth.part.axis_origin) * 1e3, axis))
    return [Truth("bump" if r.kind else "dent", r.z_start * 1e3 - offset,
                  r.z_end * 1e3 - offset, math.degrees(r.angle_start),
                  math.degrees(r.angle_end)) for r in truth.ranges]


def _file_set(paths: list[Path], truth_of, params: DetectParams) -> list[dict]:
    rows = []
    for path in paths:
        result = detect_input(path, params)
        origin = np.asarray(result.report.part.axis_origin) * 1e3
        truth_file = path.with_name(path.name.removesuffix(".mcap") + ".truth.json")
        truth = truth_of(truth_file, origin)
        n = result.report.slice_count
        ranges = _all_detectors(result, params)
        rows.append({d: score(truth, ranges[d], params.slice_pitch * 1e3, n) for d in DETECTORS})
        print(f"  {path.name}: {len(truth)} true, "
              + ", ".join(f"{d} {len(ranges[d])}" for d in DETECTORS), flush=True)
    return rows


def _held_out_set(n: int, seed: int, params: DetectParams) -> list[dict]:
    rows = []
    for i in range(n):
        case = random_scan_case(9_900_000 + 1000 * seed + i, HELD_OUT)
        scan = dataclasses.replace(case["scan"], pause_probability=0.0,
                                   registration_sigma=25e-6, scan_id=f"held-out-{i}")
        sim = simulate_scan(case["part"], scan=scan, rng=seed * 1000 + i)
        result = detect_simulated(sim, params)
        seen = seen_truth(sim)
        truth = [Truth("bump" if r.kind else "dent", r.z_start * 1e3, r.z_end * 1e3,
                       math.degrees(r.angle_start), math.degrees(r.angle_end))
                 for r in seen.ranges]
        ranges = _all_detectors(result, params)
        n_sl = result.report.slice_count
        rows.append({d: score(truth, ranges[d], params.slice_pitch * 1e3, n_sl)
                     for d in DETECTORS})
        info = case["info"]
        print(f"  held-out {i}: R {info['radius'] * 1e3:.1f} mm, noise "
              f"{info['noise_sigma'] * 1e6:.0f} um, {sim.n_points:,} points, {len(truth)} "
              "true, " + ", ".join(f"{d} {len(ranges[d])}" for d in DETECTORS), flush=True)
    return rows


def _other_scanner_case(i: int, seed: int) -> tuple:
    """One scan as another scanner model takes it (``OTHER_SCANNER``; 0.4-1.3 M points, 4-6
    passes without pauses, lines at 0-90 degrees to the axis, the part and its table tilted
    0-35 degrees), of a part with damages it can resolve (dents, gouges, bumps, scratches at
    least 0.3 mm wide; 0.1-0.8 mm deep), a third undamaged."""
    rng = np.random.default_rng(7_700_000 + 1000 * seed + i)
    radius = float(np.exp(rng.uniform(math.log(6e-3), math.log(38e-3))))
    length = float(rng.uniform(12e-3, 30e-3))
    damages = []
    for _ in range(0 if i % 3 == 0 else int(rng.integers(1, 4))):
        for _attempt in range(20):
            kind = str(rng.choice(["dent", "gouge", "bump", "scratch"]))
            try:
                shape = random_damage(kind, radius, length, float(rng.uniform(0.1e-3, 0.8e-3)),
                                      rng)
                if kind == "scratch":
                    width = max(shape.width, 0.3e-3)
                    shape = dataclasses.replace(shape, width=width,
                                                depth=min(max(shape.depth, 0.1e-3), width))
                shape.validate(radius, length)
            except (ValueError, TypeError):
                continue
            damages.append(shape)
            break
    spec = ScanSpec(passes=int(rng.integers(4, 7)),
                    target_points=int(rng.integers(400_000, 1_300_000)),
                    noise_sigma=float(np.exp(rng.uniform(math.log(5e-6), math.log(50e-6)))),
                    pause_probability=0.0, registration_sigma=float(rng.uniform(2e-6, 10e-6)),
                    pose_rotation=tilt_rotation(math.radians(rng.uniform(0, 35)),
                                                math.radians(rng.uniform(0, 360))),
                    pose_translation=np.array([0.4, 0.0, 0.0]) + rng.uniform(-0.1, 0.1, 3),
                    scan_id=f"other-scanner-{i}")
    spec = dataclasses.replace(spec, line_angle=float(rng.uniform(0.0, math.pi / 2)))
    return PartSpec(radius, length, damages), spec


def _other_scanner_set(n: int, seed: int, params: DetectParams) -> list[dict]:
    rows = []
    for i in range(n):
        part, spec = _other_scanner_case(i, seed)
        sim = simulate_scan(part, OTHER_SCANNER, spec, rng=seed * 1000 + i)
        result = detect_simulated(sim, params)
        truth = [Truth("bump" if r.kind else "dent", r.z_start * 1e3, r.z_end * 1e3,
                       math.degrees(r.angle_start), math.degrees(r.angle_end))
                 for r in seen_truth(sim).ranges]
        ranges = _all_detectors(result, params)
        rows.append({d: score(truth, ranges[d], params.slice_pitch * 1e3,
                              result.report.slice_count) for d in DETECTORS})
        print(f"  other scanner {i}: R {part.radius * 1e3:.1f} mm, noise "
              f"{spec.noise_sigma * 1e6:.0f} um, {sim.n_points:,} points, {len(truth)} true, "
              + ", ".join(f"{d} {len(ranges[d])}" for d in DETECTORS), flush=True)
    return rows


def _summary(rows: list[dict], det: str) -> dict[str, float]:
    tp = sum(r[det]["tp"] for r in rows)
    fp = sum(r[det]["fp"] for r in rows)
    fn = sum(r[det]["fn"] for r in rows)
    z = [e for r in rows for e in r[det]["z_err"]]
    a = [e for r in rows for e in r[det]["a_err"]]
    n_det = sum(r[det]["n_det"] for r in rows)
    n_true = sum(r[det]["n_true"] for r in rows)
    matched = sum(r[det]["matched"] for r in rows)
    return dict(
        precision=tp / max(1, tp + fp), recall=tp / max(1, tp + fn),
        f1=2 * tp / max(1, 2 * tp + fp + fn), ranges=n_det, true=n_true, matched=matched,
        clean_false=sum(r[det]["clean_false"] for r in rows),
        clean_scans=sum(1 for r in rows if r[det]["n_true"] == 0),
        z_p95=float(np.percentile(z, 95)) if z else math.nan,
        a_p95=float(np.percentile(a, 95)) if a else math.nan)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dev", type=Path, default=None,
                    help="folder of another scanner's bags with their NAME.truth.json")
    ap.add_argument("--held-out", type=int, default=9, help="simulated held-out scans")
    ap.add_argument("--other-scanner", type=int, default=15,
                    help="simulated scans as another scanner takes them, resolvable damages")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated scans")
    ap.add_argument("--no-bags", action="store_true", help="skip the bundled bags")
    ap.add_argument("--model", type=Path, default=None,
                    help="a candidate LSTM run beside the shipped one ('candidate')")
    args = ap.parse_args(argv)
    if args.model is not None:
        CANDIDATE["path"] = str(args.model)
        DETECTORS.append("candidate")
    params = DetectParams()
    sets: dict[str, list[dict]] = {}
    t0 = time.perf_counter()
    if args.dev is not None and args.dev.is_dir():
        print(f"dev set ({args.dev}):", flush=True)
        sets["dev"] = _file_set(sorted(args.dev.glob("*.mcap")), _foreign_truth, params)
    else:
        print("dev set skipped: no --dev folder of another scanner's scans given"
              + (f" ({args.dev} is not a folder)" if args.dev is not None else ""))
    if not args.no_bags:
        print("bundled bags:", flush=True)
        sets["bags"] = _file_set(sorted((ROOT / "bags").glob("*.mcap")), _bag_truth, params)
    if args.held_out:
        print("held-out simulated scans:", flush=True)
        sets["held-out"] = _held_out_set(args.held_out, args.seed, params)
    if args.other_scanner:
        print("other-scanner simulated scans:", flush=True)
        sets["other-scanner"] = _other_scanner_set(args.other_scanner, args.seed, params)
    print(f"\n({time.perf_counter() - t0:.0f} s)\n")
    head = ("| set | detector | slice precision | recall | F1 | ranges / true / matched "
            "| false ranges on clean scans | z p95 mm | angle p95 deg |")
    print(head)
    print("|" + " --- |" * 9)
    for name, rows in sets.items():
        for det in DETECTORS:
            s = _summary(rows, det)
            print(f"| {name} | {det} | {s['precision']:.3f} | {s['recall']:.3f} | "
                  f"{s['f1']:.3f} | {s['ranges']} / {s['true']} / {s['matched']} | "
                  f"{s['clean_false']} on {s['clean_scans']} | {s['z_p95']:.3f} | "
                  f"{s['a_p95']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
