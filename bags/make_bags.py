"""Generate the bundled scan bags (rosbag2 MCAP, zstd) and their ground truth, deterministically.

Run from the repository root (about 2 s)::

    .venv/bin/python bags/make_bags.py            # all bags
    .venv/bin/python bags/make_bags.py --only validation_part

Each bag is ``bags/NAME.mcap`` (``/aacmm/scan_status`` STARTED, one PointCloud2 per laser line
on ``/aacmm/scan_lines``, COMPLETED, ``/ground_truth/damage_report``) with ``bags/NAME.truth.json``
beside it (REPORT.json layout, mm and degrees, plus every simulation parameter). Densities are
chosen for about 200 k points, so a bag stays near 2 MB. The same seed gives the same
messages (not quite the same bytes: rclpy's CDR leaves its alignment padding uninitialised).

The bags (see ``BAGS`` below for every parameter):

- ``validation_part``: the demo bag. The thesis's validation part (7.1): diameter 25.02 mm,
  height 35 mm, a side dent 4.05 mm wide and 0.80 mm deep at z 18.55-20.95 mm, angle ~90 deg,
  and a smaller dent ~0.5 mm deep near the bottom at z 1.8-4.7 mm, angle ~250 deg, as in the
  thesis's deviation map of that part. Four passes, RS4 noise and all artefacts.
- ``undamaged_part``: no damage, radius 9.5 mm, length 28 mm, axis tilted 25 deg: for false
  alarms.
- ``several_damages``: one of each kind (dent, gouge, flat, scratch, pits, bump) on a 24 mm x
  40 mm cylinder; the gouge runs around the part through angle 0 (its range wraps).
- ``thesis_ordered_grid``: the thesis's ordered point cloud (Appendix G ``pointcloudcylinder``):
  radius 5 mm, height 10 mm, 1000 points per ring every 0.1 mm plus both end faces, flats
  (chord cuts) at y > 3.4 mm for 4.6 < z < 5.6 mm and y > 4.8 mm for 9 < z < 9.78 mm.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from damage_inspection.io import scan_bags
from damage_inspection.sim import damage_shapes as ds
from damage_inspection.sim import simulator as sim

HERE = Path(__file__).resolve().parent
_MM = 1e-3
_DEG = math.pi / 180.0


def _tilted_pose(tilt_deg: float, azimuth_deg: float, position_mm: tuple[float, float, float],
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation taking +z to an axis tilted ``tilt_deg`` towards ``azimuth_deg``, and origin."""
    t, a = tilt_deg * _DEG, azimuth_deg * _DEG
    axis = np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])
    k = np.cross([0.0, 0.0, 1.0], axis)
    s = float(np.linalg.norm(k))
    k /= s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(3) + s * kx + (1 - axis[2]) * kx @ kx
    return rot, np.asarray(position_mm) * _MM


def validation_part() -> tuple[sim.SimulatedScan, dict]:
    """Thesis 7.1: D 25.02 x 35 mm, dent 4.05 mm wide, 0.80 deep; a 0.5 mm dent near the bottom."""
    seed = 7101
    part = sim.PartSpec(12.51 * _MM, 35.0 * _MM, [
        ds.Dent(19.75 * _MM, 90.0 * _DEG, width=4.05 * _MM, height=2.4 * _MM, depth=0.80 * _MM),
        ds.Dent(3.25 * _MM, 250.0 * _DEG, width=2.4 * _MM, height=2.9 * _MM, depth=0.50 * _MM),
    ])
    scanner, spec = sim.ScannerSpec(), sim.ScanSpec(target_points=200_000)
    scan = sim.simulate_scan(part, scanner, spec, rng=seed)
    return scan, scan_bags.simulation_record("laser", part, scanner, spec, seed, scan.info)


def undamaged_part() -> tuple[sim.SimulatedScan, dict]:
    """No damage: radius 9.5 mm, length 28 mm, axis tilted 25 deg, 3 passes."""
    seed = 2
    part = sim.PartSpec(9.5 * _MM, 28.0 * _MM, [])
    rot, origin = _tilted_pose(25.0, 140.0, (430.0, -120.0, -80.0))
    scanner = sim.ScannerSpec()
    spec = sim.ScanSpec(passes=3, target_points=180_000, pose_rotation=rot,
                        pose_translation=origin)
    scan = sim.simulate_scan(part, scanner, spec, rng=seed)
    return scan, scan_bags.simulation_record("laser", part, scanner, spec, seed, scan.info)


def several_damages() -> tuple[sim.SimulatedScan, dict]:
    """One damage of each kind on a 24 x 40 mm cylinder; the gouge wraps through angle 0."""
    seed = 66
    r = 12.0 * _MM
    part = sim.PartSpec(r, 40.0 * _MM, [
        ds.Dent(8.0 * _MM, 45.0 * _DEG, width=3.0 * _MM, height=3.0 * _MM, depth=0.40 * _MM),
        # Around the part (direction 0) centred on angle 0: angles ~340..20 deg.
        ds.Gouge(30.0 * _MM, 0.0, length=8.0 * _MM, width=1.0 * _MM, depth=0.25 * _MM,
                 direction=0.0),
        ds.Flat(20.0 * _MM, 200.0 * _DEG, height=3.0 * _MM, distance=r - 0.40 * _MM),
        ds.Scratch(22.0 * _MM, 120.0 * _DEG, length=10.0 * _MM, width=0.4 * _MM,
                   depth=0.06 * _MM, direction=60.0 * _DEG),
        ds.PitCluster(34.0 * _MM, 280.0 * _DEG, width=3.5 * _MM, height=3.5 * _MM, count=10,
                      pit_diameter=(0.4 * _MM, 0.8 * _MM), pit_depth=(0.05 * _MM, 0.15 * _MM),
                      seed=5),
        ds.Bump(14.0 * _MM, 150.0 * _DEG, width=2.5 * _MM, height=2.5 * _MM, depth=0.30 * _MM),
    ])
    scanner, spec = sim.ScannerSpec(), sim.ScanSpec(target_points=240_000)
    scan = sim.simulate_scan(part, scanner, spec, rng=seed)
    return scan, scan_bags.simulation_record("laser", part, scanner, spec, seed, scan.info)


def thesis_ordered_grid() -> tuple[sim.SimulatedScan, dict]:
    """Appendix G: radius 5, height 10 mm, flats y > 3.4 (4.6 < z < 5.6) and y > 4.8 (9-9.78)."""
    flats = [(3.4 * _MM, 4.6 * _MM, 5.6 * _MM), (4.8 * _MM, 9.0 * _MM, 9.78 * _MM)]
    scan = sim.simulate_ordered_grid(radius=5.0 * _MM, height=10.0 * _MM, points_per_ring=1000,
                                     ring_pitch=0.1 * _MM, flats=flats, caps=True)
    options = {"points_per_ring": 1000, "ring_pitch_mm": 0.1, "caps": True, "literal": False,
               "flats_mm": [[round(v * 1e3, 6) for v in f] for f in flats]}
    return scan, scan_bags.simulation_record("ordered", scan.part, seed=None, options=options)


BAGS: dict[str, Callable[[], tuple[sim.SimulatedScan, dict]]] = {
    "validation_part": validation_part,
    "undamaged_part": undamaged_part,
    "several_damages": several_damages,
    "thesis_ordered_grid": thesis_ordered_grid,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=sorted(BAGS), action="append",
                        help="make only this bag (repeatable)")
    parser.add_argument("--out", type=Path, default=HERE, help="folder (default: bags/)")
    args = parser.parse_args(argv)
    for name in args.only or list(BAGS):
        t0 = time.perf_counter()
        scan, record = BAGS[name]()
        path = scan_bags.write_scan_bag(scan, args.out / f"{name}.mcap", scan_id=name,
                                        simulation=record)
        print(f"{path.name}: {scan.n_points:,} points, {len(scan.lines):,} lines, "
              f"{len(scan.truth.ranges)} damage(s), {path.stat().st_size / 1e6:.2f} MB, "
              f"{time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
