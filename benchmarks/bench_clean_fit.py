"""Benchmark: whole-scan cleaning and cylinder fitting, with Open3D's peers side by side.

Run from the repository root::

    PYTHONPATH=src/damage_inspection python benchmarks/bench_clean_fit.py [--repeats 3]
        [--sizes 1000000 5000000] [--no-open3d]

Prints the median of ``--repeats`` runs of each step on synthetic scans (a 25 mm cylinder,
220 degrees visible, with a 0.8 mm dent, on a table, with outliers and an overlapping pass, in
a random pose, float32 as a scanner sends it), and on the first size the Open3D 0.20 steps
that do the same jobs: statistical outlier removal, voxel down-sampling and plane RANSAC.

Then the per-line cleaning of a simulated laser scan of ``--line-points`` points (0: skip):
``clean_line_mask`` line by line (the cleaner node, as lines arrive) against ``clean_lines``
on all the lines at once (offline ``detect`` on a bag), which must give the same mask.
"""

from __future__ import annotations

import argparse
import ctypes
import math
import statistics
import time

import numpy as np

from damage_inspection.clean.cleaning import clean_scan
from damage_inspection.clean.line_batches import clean_lines
from damage_inspection.clean.lines import clean_line_mask
from damage_inspection.clean.outliers import decimate, remove_duplicates, remove_outliers
from damage_inspection.clean.table import find_table_plane
from damage_inspection.geometry.fitting import fit_cylinder


def make_scan(n: int, seed: int = 0) -> np.ndarray:
    """About ``n`` points: 70 % part (8 % of it scanned twice, 20 um apart), 30 % table, 1 %
    outliers above the table, 0.2 % below it; float32, metres."""
    rng = np.random.default_rng(seed)
    radius, length, noise = 12.5e-3, 35e-3, 14e-6
    n_part, n_table = int(0.65 * n), int(0.3 * n)
    theta = rng.uniform(0.0, math.radians(220.0), n_part)
    z = rng.uniform(0.0, length, n_part)
    du = (theta - math.radians(110.0)) * radius
    q = (du**2 + (z - length / 2) ** 2) / (4e-3) ** 2
    rho = radius - np.where(q < 1.0, 0.8e-3 * (1.0 - q), 0.0) + rng.normal(0.0, noise, n_part)
    part = np.stack([rho * np.cos(theta), rho * np.sin(theta), z], axis=1)
    overlap = part[theta < 0.3] + [20e-6, 0.0, 0.0]
    xy = rng.uniform(-40e-3, 40e-3, (int(1.3 * n_table), 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > radius][:n_table]
    table = np.column_stack([xy, rng.normal(0.0, noise, len(xy))])
    outliers = rng.uniform([-40e-3, -40e-3, 1e-3], [40e-3, 40e-3, 70e-3], (n // 100, 3))
    below = rng.uniform([-40e-3, -40e-3, -20e-3], [40e-3, 40e-3, -2e-3], (n // 500, 3))
    pts = np.concatenate([part, overlap, table, outliers, below])
    qm, r = np.linalg.qr(rng.normal(size=(3, 3)))
    qm *= np.sign(np.diag(r))
    pts = pts @ qm.T + rng.uniform(-0.3, 0.3, 3)
    return pts[rng.permutation(len(pts))].astype(np.float32)


def median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def load_open3d():
    try:
        import open3d as o3d
    except (ImportError, OSError):
        # The wheel links libusb, which this machine lacks; libusb_package ships one.
        import libusb_package

        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
        import open3d as o3d
    return o3d


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 5_000_000])
    parser.add_argument("--no-open3d", action="store_true")
    parser.add_argument("--line-points", type=int, default=1_000_000)
    args = parser.parse_args()

    rows: list[tuple[str, int, float, str]] = []
    first = None
    for n in args.sizes:
        pts = make_scan(n)
        if first is None:
            first = pts
        t_clean, res = median_time(lambda p=pts: clean_scan(p, rng=0), args.repeats)
        t_fit, fit = median_time(lambda r=res: fit_cylinder(r.points, 0), args.repeats)
        rows.append(("clean_scan (all steps)", len(pts), t_clean,
                     " ".join(f"{k}={v:.3f}" for k, v in res.timing_s.items())))
        detail = (f"radius error {(fit.radius - 12.5e-3) * 1e6:+.2f} um, "
                  f"inliers {fit.inlier_count / fit.point_count:.3f}") if fit else fit.reason
        rows.append(("fit_cylinder", len(res.points), t_fit, detail))
        rows.append(("clean + fit", len(pts), t_clean + t_fit, ""))

    pts = first
    ours = {}
    ours["plane"], plane = median_time(lambda: find_table_plane(pts, 0), args.repeats)
    above = pts[plane.height(pts) > 3e-4] if plane is not None else pts
    ours["outliers"], _ = median_time(lambda: remove_outliers(above, rng=0), args.repeats)
    ours["voxel"], (dec, _) = median_time(lambda: decimate(above, 0.2e-3), args.repeats)
    ours["dups"], _ = median_time(lambda: remove_duplicates(above), args.repeats)

    print(f"\nclean + fit, median of {args.repeats} (seconds)")
    print(f"{'step':<26}{'points':>11}{'time s':>10}  detail")
    for name, count, sec, detail in rows:
        print(f"{name:<26}{count:>11,}{sec:>10.3f}  {detail}")

    print(f"\nside by side on the same {len(pts):,} points, median of {args.repeats} (seconds)")
    print(f"{'job':<30}{'ours':>9}{'open3d':>9}{'open3d/ours':>13}  notes")
    peers = {}
    if not args.no_open3d:
        o3d = load_open3d()
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        cloud_above = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(above.astype(np.float64)))
        peers["plane"], _ = median_time(
            lambda: cloud.segment_plane(distance_threshold=2e-4, ransac_n=3,
                                        num_iterations=1000), args.repeats)
        peers["outliers"], _ = median_time(
            lambda: cloud_above.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0),
            args.repeats)
        peers["voxel"], _ = median_time(lambda: cloud_above.voxel_down_sample(0.2e-3),
                                        args.repeats)
        peers["dups"], _ = median_time(lambda: cloud_above.remove_duplicated_points(),
                                       args.repeats)
    jobs = [
        ("plane", "table plane (segment_plane)", "ours: 5 candidates + table tests"),
        ("outliers", "outliers (statistical SOR)", "ours: voxel occupancy + clusters"),
        ("voxel", "voxel down-sample 0.2 mm", f"{len(dec):,} points out"),
        ("dups", "duplicates", "ours: 2 um cells; open3d: exact"),
    ]
    for key, label, note in jobs:
        peer = peers.get(key)
        peer_s = f"{peer:>9.3f}" if peer is not None else f"{'-':>9}"
        ratio = f"{peer / ours[key]:>12.1f}x" if peer is not None else f"{'-':>13}"
        print(f"{label:<30}{ours[key]:>9.3f}{peer_s}{ratio}  {note}")


    if args.line_points:
        bench_lines(args.line_points, args.repeats)


def bench_lines(n: int, repeats: int) -> None:
    """Per-line cleaning, line by line and batched, on a simulated scan of about ``n``."""
    from damage_inspection.sim.damage_shapes import make_damage
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    part = PartSpec(radius=0.0125, length=0.035, damages=[
        make_damage("dent", z_center=0.0197, angle_center=1.57, width=4e-3, height=2.4e-3,
                    depth=8e-4)])
    lines = [line for line in simulate_scan(part, scan=ScanSpec(target_points=n), rng=1).lines
             if len(line)]
    points = np.concatenate(lines)
    starts = np.cumsum([0] + [len(line) for line in lines[:-1]])

    def per_line() -> np.ndarray:
        return np.concatenate([clean_line_mask(line)[0] for line in lines])

    t_line, keep_line = median_time(per_line, repeats)
    t_batch, (keep_batch, _) = median_time(lambda: clean_lines(points, starts), repeats)
    same = np.array_equal(keep_line, keep_batch)
    print(f"\nper-line cleaning of {len(points):,} points in {len(lines):,} lines, median of "
          f"{repeats} (seconds)")
    print(f"{'clean_line_mask, per line':<30}{t_line:>9.3f}")
    print(f"{'clean_lines, all at once':<30}{t_batch:>9.3f}  {t_line / t_batch:.2f}x, "
          f"same mask: {same}, {np.count_nonzero(~keep_batch):,} dropped")


if __name__ == "__main__":
    main()
