"""``damage-inspect simulate`` and ``damage-inspect convert``: scans to rosbag2 MCAP bags.

Human-facing units: millimetres, micrometres for noise, degrees. Impossible parameters raise
ValueError naming the option, which ``cli.main`` turns into one line and exit status 2.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

_MM = 1e-3
_UM = 1e-6

#: --damage keys: name -> (dataclass field, unit). Units: "mm", "deg", "int", "str", "mm-pair".
_DAMAGE_KEYS: dict[str, tuple[str, str]] = {
    "z": ("z_center", "mm"), "z_center": ("z_center", "mm"),
    "angle": ("angle_center", "deg"), "angle_center": ("angle_center", "deg"),
    "width": ("width", "mm"), "height": ("height", "mm"), "depth": ("depth", "mm"),
    "length": ("length", "mm"), "direction": ("direction", "deg"),
    "distance": ("distance", "mm"), "profile": ("profile", "str"),
    "count": ("count", "int"), "seed": ("seed", "int"),
    "pit_diameter": ("pit_diameter", "mm-pair"), "pit_depth": ("pit_depth", "mm-pair"),
}  # fmt: skip
_KIND_FIELDS: dict[str, set[str]] = {
    "dent": {"z_center", "angle_center", "width", "height", "depth"},
    "bump": {"z_center", "angle_center", "width", "height", "depth"},
    "gouge": {"z_center", "angle_center", "length", "width", "depth", "direction", "profile"},
    "scratch": {"z_center", "angle_center", "length", "width", "depth", "direction", "profile"},
    "flat": {"z_center", "angle_center", "height", "distance", "depth"},
    "pits": {"z_center", "angle_center", "width", "height", "count", "pit_diameter",
             "pit_depth", "seed"},
}  # fmt: skip
_KIND_ALIASES = {"groove": "gouge", "pit_cluster": "pits"}


def _parse_value(option: str, key: str, text: str, unit: str) -> Any:
    try:
        if unit == "mm":
            return float(text) * _MM
        if unit == "deg":
            return math.radians(float(text))
        if unit == "int":
            return int(text)
        if unit == "mm-pair":
            lo, _, hi = text.partition("/")
            return (float(lo) * _MM, float(hi or lo) * _MM)
    except ValueError:
        raise ValueError(f"{option}: {key}={text!r} is not a number") from None
    return text


def parse_damage(spec: str, radius: float, length: float) -> Any:
    """One ``--damage KIND:key=value,...`` (mm, degrees) as a validated damage shape.

    KIND is dent, gouge, flat, scratch, pits or bump; keys ``z`` and ``angle`` place its centre;
    sizes are ``width height depth length`` (mm), ``direction`` (deg, gouge/scratch: 0 around
    the part, 90 along the axis), ``profile`` U|V, flat ``depth`` or ``distance`` (plane from
    the axis, mm), pits ``count``, ``pit_diameter=LO/HI``, ``pit_depth=LO/HI``, ``seed``.
    ``radius`` and ``length`` (metres) are the part's; the shape must fit it.
    """
    from damage_inspection.sim.damage_shapes import make_damage

    option = f"--damage {spec}"
    kind, sep, rest = spec.partition(":")
    kind = _KIND_ALIASES.get(kind.strip().lower(), kind.strip().lower())
    if kind not in _KIND_FIELDS:
        raise ValueError(f"{option}: kind must be one of {', '.join(_KIND_FIELDS)}, "
                         f"got {kind!r}")
    params: dict[str, Any] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))) if sep else ():
        key, eq, text = item.partition("=")
        key = key.strip().lower()
        if not eq or key not in _DAMAGE_KEYS:
            raise ValueError(f"{option}: expected key=value with key one of "
                             f"{', '.join(sorted(_DAMAGE_KEYS))}, got {item!r}")
        name, unit = _DAMAGE_KEYS[key]
        if name not in _KIND_FIELDS[kind]:
            raise ValueError(f"{option}: {kind} takes no {key!r} (it takes "
                             f"{', '.join(sorted(_KIND_FIELDS[kind]))})")
        params[name] = _parse_value(option, key, text.strip(), unit)
    for name in ("z_center", "angle_center"):
        if name not in params:
            raise ValueError(f"{option}: {name.split('_')[0]}= is required")
    if kind == "flat" and "depth" in params:
        if "distance" in params:
            raise ValueError(f"{option}: give the flat's depth or its distance, not both")
        depth = params.pop("depth")
        if not 0.0 < depth < radius:
            raise ValueError(f"{option}: depth {depth / _MM:g} mm must be in (0, the radius "
                             f"{radius / _MM:g} mm)")
        params["distance"] = radius - depth
    shape = make_damage(kind, **params)
    try:
        shape.validate(radius, length)
    except ValueError as exc:
        text = str(exc)
        if "must be < the radius" in text:
            raise ValueError(f"{option}: depth {shape.max_depth(radius) / _MM:g} mm must be < "
                             f"the radius {radius / _MM:g} mm") from None
        if "outside the part" in text:
            z0, z1, _, _ = shape.support(radius)
            raise ValueError(f"{option}: the damage spans z {z0 / _MM:.4g}..{z1 / _MM:.4g} mm, "
                             f"beyond the part (0..{length / _MM:g} mm)") from None
        raise ValueError(f"{option}: {text}") from None
    return shape


def _pose(tilt_deg: float | None, azimuth_deg: float, position_mm: list[float] | None,
          default_position: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray] | None:
    """(rotation whose third column is the axis, bottom centre in metres), or None (random)."""
    if tilt_deg is None:
        if position_mm is not None:
            raise ValueError("--position-mm needs --tilt-deg (without it the pose is random)")
        return None
    if not 0.0 <= tilt_deg < 90.0:
        raise ValueError(f"--tilt-deg must be in [0, 90) degrees (the part stands on the "
                         f"table), got {tilt_deg}")
    t, a = math.radians(tilt_deg), math.radians(azimuth_deg)
    axis = np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])
    # Rotation taking +z to the axis (Rodrigues about z x axis).
    k = np.cross([0.0, 0.0, 1.0], axis)
    s, c = float(np.linalg.norm(k)), float(axis[2])
    rot = np.eye(3)
    if s > 1e-12:
        k = k / s
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = np.eye(3) + s * kx + (1 - c) * kx @ kx
    pos = np.asarray(position_mm if position_mm is not None else default_position,
                     dtype=np.float64) * _MM
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"--position-mm must be finite, got {position_mm}")
    return rot, pos


def _positive(option: str, value: float | None) -> None:
    if value is not None and (not math.isfinite(value) or value <= 0):
        raise ValueError(f"{option} must be > 0, got {value}")


def _fraction(option: str, value: float | None, hi: float) -> None:
    if value is not None and not 0.0 <= value <= hi:
        raise ValueError(f"{option} must be in [0, {hi:g}], got {value}")


def _fmt_range(r: Any) -> str:
    from damage_inspection.core.report import KIND_NAMES

    kind = KIND_NAMES.get(r.kind, str(r.kind))
    name = kind if r.shape in ("", kind) else f"{r.shape} ({kind})"
    return (f"#{r.id} {name} z {r.z_start / _MM:.2f}-{r.z_end / _MM:.2f} mm, angle "
            f"{math.degrees(r.angle_start):.1f}-{math.degrees(r.angle_end):.1f} deg, "
            f"{r.max_depth / _MM:.3f} mm deep")


def run_simulate(args: argparse.Namespace) -> int:
    """Handler of ``damage-inspect simulate``."""
    from damage_inspection.io import scan_bags
    from damage_inspection.sim import simulator as sim

    mode = args.mode
    thesis = mode != "laser"
    radius_mm = args.radius_mm if args.radius_mm is not None else (5.0 if thesis else 12.51)
    length_mm = args.length_mm if args.length_mm is not None else (10.0 if thesis else 35.0)
    if not math.isfinite(radius_mm) or radius_mm <= 0:
        raise ValueError(f"--radius-mm must be > 0 mm, got {radius_mm}")
    if not math.isfinite(length_mm) or length_mm <= 0:
        raise ValueError(f"--length-mm must be > 0 mm, got {length_mm}")
    radius, length = radius_mm * _MM, length_mm * _MM
    for option, value in (("--points", args.points), ("--points-per-line", args.points_per_line),
                          ("--line-spacing-mm", args.line_spacing_mm),
                          ("--passes", args.passes)):
        _positive(option, value)
    if args.noise_um is not None and not 0.0 <= args.noise_um <= 1e4:
        raise ValueError(f"--noise-um must be in [0, 10000] um, got {args.noise_um}")
    _fraction("--dropouts", args.dropouts, 100.0)
    _fraction("--outliers", args.outliers, 0.5)
    _fraction("--duplicates", args.duplicates, 0.5)
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.random_damages is not None and args.random_damages < 0:
        raise ValueError(f"--random-damages must be >= 0, got {args.random_damages}")
    damages = [parse_damage(spec, radius, length) for spec in args.damage or []]
    if args.random_damages:
        damages += scan_bags.random_damages(args.random_damages, radius, length,
                                            np.random.default_rng([args.seed, 1]))
    pose = _pose(args.tilt_deg, args.azimuth_deg, args.position_mm,
                 (0.0, 0.0, 0.0) if thesis else (500.0, 0.0, -50.0))
    options: dict[str, Any] = {}
    if mode == "laser":
        part = sim.PartSpec(radius, length, damages, top_cap=not args.no_top_cap)
        scanner = sim.ScannerSpec()
        overrides: dict[str, Any] = {}
        if args.passes is not None:
            overrides["passes"] = args.passes
        if args.points_per_line is not None:
            overrides["points_per_line"] = args.points_per_line
        if args.line_spacing_mm is not None:
            overrides["line_spacing"] = args.line_spacing_mm * _MM
        if args.points is not None or (args.points_per_line is None
                                       and args.line_spacing_mm is None):
            overrides["target_points"] = int(args.points or 200_000)
        if args.noise_um is not None:
            overrides["noise_sigma"] = args.noise_um * _UM
        for name, value in (("dropout_rate", args.dropouts), ("outlier_fraction", args.outliers),
                            ("duplicate_fraction", args.duplicates)):
            if value is not None:
                overrides[name] = value
        if args.no_table:
            overrides["table"] = False
        if pose is not None:
            overrides["pose_rotation"], overrides["pose_translation"] = pose
        spec = sim.ScanSpec.ideal(**overrides) if args.ideal else sim.ScanSpec(**overrides)
        scan = sim.simulate_scan(part, scanner, spec, rng=args.seed)
        record = scan_bags.simulation_record("laser", part, scanner, spec, args.seed, scan.info)
    else:
        refused = [o for o, v in (("--passes", args.passes), ("--dropouts", args.dropouts),
                                  ("--outliers", args.outliers), ("--duplicates", args.duplicates),
                                  ("--ideal", args.ideal or None),
                                  ("--no-table", args.no_table or None))
                   if v is not None]  # fmt: skip
        if refused:
            raise ValueError(f"--mode {mode} takes no {', '.join(refused)} (laser mode only)")
        if mode == "random":
            scan, options = _simulate_random(args, radius, length, damages, pose)
        else:
            scan, options = _simulate_ordered(args, radius, length, damages, pose)
        record = scan_bags.simulation_record(mode, scan.part, seed=args.seed, options=options)
    out = scan_bags.write_scan_bag(scan, args.out, scan_id=args.scan_id, simulation=record)
    truth = scan_bags.truth_json_path(out)
    lines = sum(1 for line in scan.lines if len(line))
    tilt = math.degrees(math.acos(min(1.0, abs(float(scan.frame.axis[2])))))
    dmg = "; ".join(_fmt_range(r) for r in scan.truth.ranges) or "none"
    print(f"Wrote {out} ({mode} mode, seed {args.seed}): {scan.n_points:,} points in {lines:,} "
          f"lines, part radius {radius_mm:g} mm x length {length_mm:g} mm, axis tilted "
          f"{tilt:.1f} deg from +z; {len(scan.truth.ranges)} damage(s): {dmg}. "
          f"Ground truth: {truth}.")
    return 0


def _simulate_random(args: argparse.Namespace, radius: float, length: float, damages: list,
                     pose: Any) -> tuple[Any, dict[str, Any]]:
    from damage_inspection.sim import simulator as sim

    if damages:
        raise ValueError("--mode random has its own damage (--thesis-damage, --no-damage); "
                         "--damage and --random-damages are for --mode laser/ordered")
    kw: dict[str, Any] = {"height": length, "radius": radius, "pose": pose, "rng": args.seed}
    options: dict[str, Any] = {}
    if args.points is not None:
        kw["n_points"] = int(args.points)
    if args.noise_um is not None:
        kw["noise_sigma"] = args.noise_um * _UM
    if args.line_spacing_mm is not None:
        kw["resolution"] = args.line_spacing_mm * _MM
    if args.no_damage:
        kw["damage_angles"] = None
    else:
        vals = {"angle_start": 0.0, "angle_end": 90.0, "z": 1.5, "level": 0.5}
        for item in filter(None, (args.thesis_damage or "").split(",")):
            key, _, text = item.partition("=")
            if key.strip() not in (*vals, "half_height"):
                raise ValueError(f"--thesis-damage: key must be angle_start, angle_end, z, "
                                 f"level or half_height, got {item!r}")
            try:
                vals[key.strip()] = float(text)
            except ValueError:
                raise ValueError(f"--thesis-damage: {item!r} is not a number") from None
        hh = vals.get("half_height", radius / 5.0 / _MM)
        if not (hh > 0 and 0.0 <= vals["z"] - hh and vals["z"] + hh <= length / _MM):
            raise ValueError(f"--thesis-damage: z {vals['z']:g} +/- half_height {hh:g} mm must "
                             f"lie on the part (0..{length / _MM:g} mm)")
        if not 0.0 < 2.0 * vals["level"] < radius / _MM:
            raise ValueError(f"--thesis-damage: level {vals['level']:g} mm must be > 0 and "
                             f"below half the radius ({radius / _MM:g} mm)")
        if not 0.0 < vals["angle_end"] - vals["angle_start"] < 360.0:
            raise ValueError(f"--thesis-damage: need 0 < angle_end - angle_start < 360 deg, got "
                             f"{vals['angle_start']:g}..{vals['angle_end']:g}")
        kw["damage_angles"] = (math.radians(vals["angle_start"]),
                               math.radians(vals["angle_end"]))
        kw["damage_z"] = vals["z"] * _MM
        kw["damage_level"] = vals["level"] * _MM
        if "half_height" in vals:
            kw["damage_half_height"] = vals["half_height"] * _MM
        options["thesis_damage"] = {f"{k}_{'deg' if k.startswith('angle') else 'mm'}": v
                                    for k, v in vals.items()}
    options.update({k: v for k, v in (("n_points", args.points), ("noise_um", args.noise_um),
                                      ("resolution_mm", args.line_spacing_mm)) if v is not None})
    return sim.simulate_random_cylinder(**kw), options


def _simulate_ordered(args: argparse.Namespace, radius: float, length: float, damages: list,
                      pose: Any) -> tuple[Any, dict[str, Any]]:
    from damage_inspection.sim import simulator as sim
    from damage_inspection.sim.damage_shapes import Flat

    for o, v in (("--noise-um", args.noise_um), ("--points", args.points)):
        if v is not None:
            raise ValueError(f"--mode ordered takes no {o} (the thesis grid is exact; use "
                             "--points-per-line and --line-spacing-mm for its density)")
    kw: dict[str, Any] = {"radius": radius, "height": length, "pose": pose,
                          "caps": not args.no_top_cap, "literal": args.literal}
    if args.points_per_line is not None:
        kw["points_per_ring"] = int(args.points_per_line)
    if args.line_spacing_mm is not None:
        kw["ring_pitch"] = args.line_spacing_mm * _MM
    if args.no_damage:
        kw["flats"] = []
    elif damages:
        flats = []
        for d in damages:
            if not isinstance(d, Flat) or abs(d.angle_center - math.pi / 2) > 1e-9:
                raise ValueError("--mode ordered cuts only flats at angle=90 (the thesis's "
                                 "y > y_cut cut), e.g. --damage flat:z=5.1,angle=90,height=1,"
                                 "distance=3.4")
            flats.append((d.distance, d.z_center - 0.5 * d.height, d.z_center + 0.5 * d.height))
        kw["flats"] = flats
    options = {k: (v * 1e3 if k == "ring_pitch" else v) for k, v in kw.items()
               if k in ("points_per_ring", "ring_pitch", "caps", "literal")}
    if "flats" in kw:
        options["flats_mm"] = [[round(v * 1e3, 6) for v in f] for f in kw["flats"]]
    return sim.simulate_ordered_grid(**kw), options


def add_simulate(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect simulate``."""
    p = sub.add_parser(
        "simulate", help="simulate an AACMM laser-line scan into a rosbag2 MCAP with its truth",
        description="Simulate a scan of a damaged cylinder and write SCAN.mcap (ScanStatus, one "
                    "PointCloud2 per laser line, /ground_truth/damage_report) and "
                    "SCAN.truth.json beside it. Units: mm, um (noise), degrees.")
    p.add_argument("--out", type=Path, required=True, help="bag to write (.mcap or a folder)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bag)")
    p.add_argument("--mode", choices=("laser", "random", "ordered"), default="laser",
                   help="laser: the scanner sweeping the part (default); random / ordered: the "
                        "thesis's uniform random cylinder (6.2.1) and ordered grid (App. G)")
    p.add_argument("--scan-id", help="scan id (default: the bag's name)")
    g = p.add_argument_group("part")
    g.add_argument("--radius-mm", type=float, help="radius (default 12.51; thesis modes 5)")
    g.add_argument("--length-mm", type=float, help="length (default 35; thesis modes 10)")
    g.add_argument("--tilt-deg", type=float, help="axis tilt from +z (default: a random pose)")
    g.add_argument("--azimuth-deg", type=float, default=0.0, help="direction of the tilt")
    g.add_argument("--position-mm", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="bottom centre of the part (with --tilt-deg)")
    g.add_argument("--no-top-cap", action="store_true", help="do not scan the top end face")
    g = p.add_argument_group("damage")
    g.add_argument("--damage", action="append", metavar="KIND:key=value,...",
                   help="add a damage (repeatable): KIND dent|gouge|flat|scratch|pits|bump, "
                        "keys z, angle (centre), width, height, depth, length, direction, "
                        "profile, distance, count, pit_diameter=LO/HI, pit_depth=LO/HI, seed; "
                        "e.g. dent:z=20,angle=90,width=4.05,height=4,depth=0.8")
    g.add_argument("--random-damages", type=int, metavar="N",
                   help="add N random damages drawn with the seed (one of each kind per 6)")
    g.add_argument("--no-damage", action="store_true",
                   help="thesis modes: no damage (they default to the thesis's damage)")
    g.add_argument("--thesis-damage", metavar="key=value,...",
                   help="random mode: angle_start, angle_end (deg), z, level, half_height (mm)")
    g = p.add_argument_group("scanner and scan")
    g.add_argument("--points", type=int, help="target total points (laser, default 200000) or "
                                              "exact count (random mode)")
    g.add_argument("--points-per-line", type=int, help="rays per laser line (ordered: per ring)")
    g.add_argument("--line-spacing-mm", type=float,
                   help="laser-plane spacing (random: ring grouping; ordered: ring pitch)")
    g.add_argument("--passes", type=int, help="overlapping passes (default 4)")
    g.add_argument("--noise-um", type=float, help="1-sigma noise along the ray (default 14)")
    g.add_argument("--dropouts", type=float, help="dropout runs per line (default 0.05)")
    g.add_argument("--outliers", type=float, help="outlier fraction (default 0.0002)")
    g.add_argument("--duplicates", type=float, help="duplicate fraction (default 0.001)")
    g.add_argument("--no-table", action="store_true", help="no table under the part")
    g.add_argument("--ideal", action="store_true",
                   help="no artefacts: noise, jitter, dropouts, outliers... off unless given")
    g.add_argument("--literal", action="store_true",
                   help="ordered mode: the printed Appendix G code exactly (its z-cut slip)")
    p.set_defaults(handler=run_simulate)


def run_convert(args: argparse.Namespace) -> int:
    """Handler of ``damage-inspect convert``."""
    from damage_inspection.io.scan_bags import convert_point_file

    if not args.input.exists():
        raise FileNotFoundError(f"{args.input}: no such file")
    summary = convert_point_file(args.input, args.out, units=args.units, scan_id=args.scan_id)
    extra = f", fields {' '.join(summary.extra_fields)} kept" if summary.extra_fields else ""
    print(f"Wrote {summary.path}: {summary.points:,} points in {summary.lines:,} lines from "
          f"{summary.source} ({summary.source_format}, {args.units}); skipped "
          f"{summary.skipped_lines} junk line(s), dropped {summary.nonfinite} non-finite "
          f"row(s){extra}.")
    for w in summary.warnings:
        print(f"warning: {w}")
    return 0


def add_convert(sub: argparse._SubParsersAction) -> None:
    """Register ``damage-inspect convert``."""
    p = sub.add_parser("convert", help="turn a point file into a replayable scan bag",
                       description="Read INPUT (.xyz .txt .csv .asc .pcd .ply .e57), cut it into "
                                   "laser lines and write a scan bag: STARTED, one PointCloud2 "
                                   "per line at 100 lines/s, COMPLETED.")
    p.add_argument("input", type=Path, help="point file")
    p.add_argument("--out", type=Path, required=True, help="bag to write (.mcap or a folder)")
    p.add_argument("--units", choices=("auto", "mm", "m", "um", "in"), default="auto",
                   help="unit of the file's coordinates (auto: mm or m, whichever makes the "
                        "points the size of a scanned part; PCD and PLY: m when both do)")
    p.add_argument("--scan-id", help="scan id (default: the bag's name)")
    p.set_defaults(handler=run_convert)
