"""Speed of the laser-line scan simulator: points, seconds, points/s (median of 3 runs).

Run from the repository root::

    PYTHONPATH=src/damage_inspection python benchmarks/bench_simulator.py [--targets 2e5 1e6 5e6]
"""

from __future__ import annotations

import argparse
import statistics
import time

from damage_inspection.sim import damage_shapes as ds
from damage_inspection.sim import simulator as sim


def _part() -> sim.PartSpec:
    """The thesis's real part (7.1): diameter 25.02 mm, height 35 mm, with several damages."""
    return sim.PartSpec(12.51e-3, 35e-3, [
        ds.Dent(17e-3, 1.0, width=4.05e-3, height=4e-3, depth=0.8e-3),
        ds.Gouge(8e-3, 3.0, length=8e-3, width=1e-3, depth=2e-4, direction=0.5),
        ds.Flat(30e-3, 5.0, height=2e-3, distance=12.0e-3),
        ds.Bump(25e-3, 2.0, width=2e-3, height=2e-3, depth=2e-4),
        ds.PitCluster(5e-3, 0.1, seed=3),
        ds.Scratch(12e-3, 6.0, direction=1.0),
    ])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=float, nargs="+", default=[2e5, 1e6, 5e6])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    part = _part()
    sim.simulate_scan(part, scan=sim.ScanSpec(target_points=10_000), rng=0)  # warm-up
    print(f"{'target':>10} {'points':>10} {'lines':>7} {'seconds':>8} {'points/s':>11}")
    for target in args.targets:
        times, scan = [], None
        for k in range(args.repeats):
            t0 = time.perf_counter()
            scan = sim.simulate_scan(part, scan=sim.ScanSpec(target_points=int(target)), rng=k)
            times.append(time.perf_counter() - t0)
        assert scan is not None
        sec = statistics.median(times)
        print(f"{int(target):>10} {scan.n_points:>10} {len(scan.lines):>7} {sec:>8.2f} "
              f"{scan.n_points / sec:>11.0f}")


if __name__ == "__main__":
    main()
