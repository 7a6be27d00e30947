"""Benchmark: per-pass registration, passes told apart by line stamps or by the point order.

A synthetic scan in scan order: passes from evenly spread azimuths, each sweeping a 25 mm x
35 mm cylinder line by line (200 points across 140 degrees per line), every pass moved by its
own rigid error of about 20 um, noise 14 um. Per size, the median of ``--repeats`` runs of:

- ``stamps``: :func:`registration.passes_from_stamps` on the line stamps (pauses between the
  passes), spread to the points;
- ``order``: :func:`registration.passes_from_sequence` on the points alone (a point file);
- ``register``: :func:`registration.register_passes` with those passes (the same either way);
- ``settle``: :func:`registration.settle_pass_ends`, which ``order`` is followed by;

and how many points ``order`` put in another pass than the stamps did.

    PYTHONPATH=src/damage_inspection python benchmarks/bench_registration.py [--sizes 1e6 1e7]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from damage_inspection.clean.scan_assembly import passes_from_stamps
from damage_inspection.geometry.registration import (
    passes_from_sequence,
    register_passes,
    settle_pass_ends,
)

RADIUS = 0.0125
LENGTH = 0.035
PER_LINE = 200


def synthetic_passes(n: int, passes: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    """Cylindrical coordinates (float32) of about ``n`` points in scan order, the stamps of
    their lines and the line of each point."""
    rng = np.random.default_rng(seed)
    lines = max(2, n // (PER_LINE * passes))
    across = np.linspace(-1.2, 1.2, PER_LINE)
    z, ang, rho, stamps = [], [], [], []
    t = 0
    for k in range(passes):
        azimuth = 2.0 * math.pi * k / passes + rng.uniform(-0.15, 0.15)
        a, b, c, d = rng.normal(0.0, 2e-5, 4)
        zl = np.linspace(0.0, LENGTH, lines)[:: (-1) ** k]
        phi = np.mod(azimuth + across[None, :] + rng.normal(0.0, 2e-3, (lines, PER_LINE)),
                     2.0 * math.pi)
        zz = np.repeat(zl[:, None], PER_LINE, axis=1)
        zeta = (zz - 0.5 * LENGTH) / (0.5 * LENGTH)
        offset = (a + b * zeta) * np.cos(phi) + (c + d * zeta) * np.sin(phi)
        z.append(zz.ravel())
        ang.append(phi.ravel())
        rho.append((RADIUS + offset + rng.normal(0.0, 1.4e-5, phi.shape)).ravel())
        stamps.append(t + 10_000_000 * np.arange(lines))  # 100 lines/s
        t = int(stamps[-1][-1]) + 2_000_000_000  # the operator's pause between passes
    return {"z": np.concatenate(z).astype(np.float32),
            "angle": np.concatenate(ang).astype(np.float32),
            "rho": np.concatenate(rho).astype(np.float32),
            "stamps": np.concatenate(stamps).astype(np.int64)}


def bench(n: int, repeats: int) -> dict[str, float]:
    scan = synthetic_passes(n)
    z, ang, rho = scan["z"], scan["angle"], scan["rho"]
    times: dict[str, list[float]] = {"stamps": [], "order": [], "register": [], "settle": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        by_stamps = np.repeat(passes_from_stamps(scan["stamps"]), PER_LINE)
        t1 = time.perf_counter()
        by_order = passes_from_sequence(z, ang, rho, RADIUS, (0.0, LENGTH))
        t2 = time.perf_counter()
        moved = rho.copy()
        reg = register_passes(z, ang, moved, RADIUS, by_order, (0.0, LENGTH))
        t3 = time.perf_counter()
        settle_pass_ends(z, ang, moved, RADIUS, by_order, reg, (0.0, LENGTH))
        t4 = time.perf_counter()
        times["stamps"].append(t1 - t0)
        times["order"].append(t2 - t1)
        times["register"].append(t3 - t2)
        times["settle"].append(t4 - t3)
    out = {k: statistics.median(v) for k, v in times.items()}
    out["points"] = float(z.size)
    out["passes"] = float(by_order.max() + 1)
    out["misplaced"] = float(np.count_nonzero(by_order != by_stamps))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=float, nargs="+", default=[1e6, 1e7])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{'points':>10} {'passes':>6} {'stamps (s)':>10} {'order (s)':>9} "
          f"{'register (s)':>12} {'settle (s)':>10} {'order+settle / register':>23} "
          f"{'misplaced':>9}")
    for n in args.sizes:
        r = bench(int(n), args.repeats)
        print(f"{int(r['points']):>10} {int(r['passes']):>6} {r['stamps']:>10.4f} "
              f"{r['order']:>9.3f} {r['register']:>12.3f} {r['settle']:>10.3f} "
              f"{(r['order'] + r['settle']) / r['register']:>23.2f} {int(r['misplaced']):>9}")


if __name__ == "__main__":
    main()
