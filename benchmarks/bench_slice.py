"""Benchmark: deviation map + slice features + threshold detector + range extraction.

Synthetic scans (a 25 mm x 35 mm cylinder in a random pose, noise 14 um, a dent, a bump and a
flat) of 1 M and 10 M points; median of 3 runs per stage, printed as a table.

    PYTHONPATH=src/damage_inspection python benchmarks/bench_slice.py [--sizes 1e6 1e7]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from damage_inspection.detect.ranges import extract_ranges
from damage_inspection.detect.slicing import build_deviation_map
from damage_inspection.detect.threshold_detector import threshold_detect
from damage_inspection.detect.wavelets import slice_features
from damage_inspection.geometry.frames import PartFrame

RADIUS = 0.0125
LENGTH = 0.035


def synthetic_scan(n: int, seed: int = 0) -> tuple[np.ndarray, PartFrame]:
    """(n, 3) float32 points on a damaged cylinder, and its part frame."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    frame = PartFrame(rng.uniform(-0.2, 0.2, 3), axis / np.linalg.norm(axis))
    z = rng.uniform(0.0, LENGTH, n)
    z[0] = 0.0
    a = rng.uniform(0.0, 2 * math.pi, n)
    d = np.zeros(n)
    for z0, a0, depth, half in ((0.010, 1.0, 3e-4, 2e-3), (0.020, 3.0, -2e-4, 1e-3)):
        s = RADIUS * (np.mod(a - a0 + math.pi, 2 * math.pi) - math.pi)
        u = 1.0 - ((z - z0) / half) ** 2 - (s / half) ** 2
        d -= depth * np.sqrt(np.clip(u, 0.0, None))
    t = np.mod(a - 5.0 + math.pi, 2 * math.pi) - math.pi
    flat = (np.abs(t) < 0.3) & (z > 0.026) & (z < 0.030)
    d = np.where(flat, RADIUS * math.cos(0.3) / np.cos(np.where(flat, t, 0.0)) - RADIUS, d)
    rho = RADIUS + d + rng.normal(0.0, 1.4e-5, n)
    return frame.from_cylindrical(z, a, rho).astype(np.float32), frame


def bench(n: int, repeats: int = 3) -> dict[str, float]:
    pts, frame = synthetic_scan(n)
    times: dict[str, list[float]] = {"map": [], "features": [], "threshold": [], "ranges": []}
    result = {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        dmap = build_deviation_map(pts, frame, RADIUS)
        t1 = time.perf_counter()
        slice_features(dmap)
        t2 = time.perf_counter()
        th = threshold_detect(dmap)
        t3 = time.perf_counter()
        ranges = extract_ranges(dmap, th.slice_probability, th.mask)
        t4 = time.perf_counter()
        for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            times[key].append(dt)
        result = {"shape": dmap.deviation.shape, "n_ranges": len(ranges)}
    out = {k: float(np.median(v)) for k, v in times.items()}
    out["total"] = sum(out.values())
    out.update(result)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", type=float, default=[1e6, 1e7])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{'points':>10} {'map (s)':>9} {'features':>9} {'threshold':>9} {'ranges':>8} "
          f"{'total':>8}  map shape      ranges")
    for n in args.sizes:
        r = bench(int(n), args.repeats)
        print(f"{int(n):>10} {r['map']:>9.3f} {r['features']:>9.3f} {r['threshold']:>9.3f} "
              f"{r['ranges']:>8.3f} {r['total']:>8.3f}  {str(r['shape']):<14} {r['n_ranges']}")


if __name__ == "__main__":
    main()
