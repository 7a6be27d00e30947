"""End-to-end speed of the suite (issue targets), printed as a table.

1. Replay: the scan_replayer node plays a bag of full 7,520-point lines at 10x the RS4's real
   rate (7.5 M points/s) and as fast as possible; a subscriber in this process counts lines.
2. Latency: the seven nodes run; a scan of 1 M (and 10 M with --big) points is replayed at 10x;
   latency = DamageReport arrival - last line arrival, both seen by this process.
3. Offline detect: ``damage-inspect detect`` on 1 M / 10 M points in a subprocess, wall time
   (and CPU time, steadier on a shared machine) and peak resident memory beside the raw
   cloud's size (float32 x y z); beside it, in the same run, Open3D's
   ``remove_statistical_outlier(8, 1.0)`` alone on the same points (the call only) with the
   ratio of detect's whole process to it, and detect with the threshold detector (what the
   LSTM path costs over it, imports included).

Run: ``.venv/bin/python benchmarks/bench_pipeline.py [--big] [--repeats 3]``. Medians; this
machine is shared, so compare ratios within one run.

Options for working on one part: ``--only detect`` (repeatable: replay, latency, detect) runs
only those benchmarks; ``--sizes 10000 10000000`` replaces the scan sizes (the 10 k scan gives
detect's fixed overhead: imports, model); ``--bag-dir DIR`` keeps the simulated bags there and
reuses them on the next run (a 10 M bag takes a minute to simulate); ``--src DIR`` (repeatable)
runs detect with the package imported from ``DIR`` instead of the installed one (e.g. a copy
of an older ``src/damage_inspection``; ``--src installed`` is the installed one), alternating
between them in each repeat so that old and new are compared in the same run; the latency
benchmark runs the nodes from each (the older code must speak the same messages).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from damage_inspection.ros.env import ensure_ament_prefix, isolate_this_process

REPO = Path(__file__).resolve().parents[1]
RS4_POINTS_PER_S = 752_000


def make_bag(path: Path, target_points: int, seed: int = 0) -> int:
    """Simulate a damaged cylinder scan of about ``target_points`` into ``path``."""
    from damage_inspection.io.scan_bags import write_scan_bag
    from damage_inspection.sim.damage_shapes import make_damage
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    part = PartSpec(radius=0.0125, length=0.035, damages=[
        make_damage("dent", z_center=0.0197, angle_center=1.57, width=4e-3, height=2.4e-3,
                    depth=8e-4)])
    scan = simulate_scan(part, scan=ScanSpec(target_points=target_points), rng=seed)
    write_scan_bag(scan, path)
    return scan.n_points


def make_full_rate_bag(path: Path, lines: int = 1000) -> int:
    """The RS4 at its limit: ``lines`` lines of 7,520 points, 100 lines/s (752 k points/s)."""
    from damage_inspection.io.bagio import BagWriter
    from damage_inspection.io.pointcloud import xyz_to_cloud

    x = np.linspace(-0.0575, 0.0575, 7520, dtype=np.float32)
    with BagWriter(path) as writer:
        for i in range(lines):
            pts = np.column_stack([x, np.full_like(x, i * 1e-4), np.full_like(x, 0.165)])
            stamp = 1_700_000_000_000_000_000 + i * 10_000_000
            writer.write("/aacmm/scan_lines", xyz_to_cloud(pts, "aacmm_base", stamp), stamp)
    return lines * 7520


def bench_replay(bag: Path, rate: float, env: dict[str, str]) -> dict[str, float]:
    """Lines/points per second received from the replayer node, and lines lost."""
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2

    from damage_inspection.io.bagio import bag_summary
    from damage_inspection.ros.qos import SCAN_LINES, TOPIC_SCAN_LINES

    expected = bag_summary(bag).topics[TOPIC_SCAN_LINES].count
    rclpy.init()
    node = Node("bench_replay_listener")
    arrivals: list[float] = []
    points = [0]

    def on_line(msg: PointCloud2) -> None:
        arrivals.append(time.perf_counter())
        points[0] += msg.width * msg.height

    node.create_subscription(PointCloud2, TOPIC_SCAN_LINES, on_line, SCAN_LINES)
    proc = subprocess.Popen(
        [sys.executable, "-m", "damage_inspection.nodes.scan_replayer", "--ros-args",
         "-p", f"bag_path:={bag}", "-p", f"rate:={rate}", "-p", "start_delay_s:=1.0"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while len(arrivals) < expected and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            if arrivals and time.perf_counter() - arrivals[-1] > 10:
                break  # the stream stopped short: the rest is lost
    finally:
        proc.send_signal(2)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        node.destroy_node()
        rclpy.try_shutdown()
    span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else float("nan")
    return {"lines": len(arrivals), "expected": expected, "lost": expected - len(arrivals),
            "points_per_s": points[0] / span if span > 0 else float("nan"),
            "lines_per_s": (len(arrivals) - 1) / span if span > 0 else float("nan")}


def bench_latency(bag: Path, env: dict[str, str], rate: float) -> dict[str, float]:
    """Last line -> DamageReport, with the seven nodes running."""
    import rclpy
    from damage_inspection_msgs.msg import DamageReport
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2

    from damage_inspection.ros.launcher import (
        Launcher,
        default_node_table,
        default_params_file,
        load_node_table,
    )
    from damage_inspection.ros.qos import (
        DAMAGE_REPORT,
        SCAN_LINES,
        TOPIC_DAMAGE_REPORT,
        TOPIC_SCAN_LINES,
    )

    launcher = Launcher(load_node_table(default_node_table()), default_params_file(),
                        overrides={"scan_replayer": {"bag_path": str(bag), "rate": rate,
                                                     "wait_for_subscribers": 2}},
                        env=env, out=open(os.devnull, "w"))  # noqa: SIM115
    rclpy.init()
    node = Node("bench_latency_listener")
    last_line = [0.0]
    report_at: list[float] = []
    stages: list[dict[str, float]] = []

    def on_report(msg: DamageReport) -> None:
        report_at.append(time.perf_counter())
        stages.append(dict(zip(msg.stage_names, msg.stage_seconds, strict=False)))

    node.create_subscription(PointCloud2, TOPIC_SCAN_LINES,
                             lambda _m: last_line.__setitem__(0, time.perf_counter()),
                             SCAN_LINES)
    node.create_subscription(DamageReport, TOPIC_DAMAGE_REPORT, on_report, DAMAGE_REPORT)
    launcher.start()
    try:
        deadline = time.monotonic() + 300
        while not report_at and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.02)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        launcher.stop()
    if not report_at:
        return {"latency_s": float("nan")}
    return {"latency_s": report_at[0] - last_line[0], **{f"stage_{k}": v
                                                         for k, v in stages[0].items()}}


_SOR = ("import sys, time; import numpy as np; sys.path.insert(0, sys.argv[2]); "
        "import bench_io; from damage_inspection.io.scan_bags import read_scan_lines; "
        "pts = np.concatenate(read_scan_lines(sys.argv[1]).lines).astype(np.float64); "
        "pts = pts[np.isfinite(pts).all(axis=1)]; o3d = bench_io._open3d(); "
        "cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)); "
        "t = time.perf_counter(); "
        "cloud.remove_statistical_outlier(nb_neighbors=8, std_ratio=1.0); "
        "print(time.perf_counter() - t)")


def bench_open3d_sor(bag: Path) -> float:
    """Open3D's ``remove_statistical_outlier(8, 1.0)`` alone on the bag's points (the call
    only: no import, no reading), seconds; NaN without Open3D."""
    result = subprocess.run([sys.executable, "-c", _SOR, str(bag), str(REPO / "benchmarks")],
                            capture_output=True, text=True)  # fmt: skip
    try:
        return float(result.stdout.split()[-1])
    except (IndexError, ValueError):
        return float("nan")


def bench_detect(bag: Path, work: Path, src: str = "installed",
                 detector: str = "auto") -> dict[str, float]:  # fmt: skip
    """``damage-inspect detect`` in a subprocess: wall time and the child's peak RSS.

    The peak RSS is the child's own ``VmHWM`` (/proc/self/status), the high-water mark of its
    address space since exec: ``wait4``/``getrusage`` also count the pages a forked child
    shares with this (large) benchmark process, and reported the same 1.6 GB for every size.
    """
    out = work / "r.json"
    code = ("import sys, time; from damage_inspection.cli.main import main; "
            "t = time.perf_counter(); c = time.process_time(); "
            "rc = main(['detect', sys.argv[1], '--report', sys.argv[2], '--detector', "
            "sys.argv[3]]); "
            "print('WALL', time.perf_counter() - t); print('CPU', time.process_time() - c); "
            "print('HWM', [ln.split()[1] for ln in open('/proc/self/status') "
            "if ln.startswith('VmHWM')][0]); sys.exit(rc)")
    env = _src_env(dict(os.environ), src)
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", code, str(bag), str(out), detector],
                            capture_output=True, text=True, env=env)
    if result.returncode not in (0, 1):  # 1: damage found
        raise RuntimeError(f"detect failed ({src}):\n{result.stderr[-2000:]}")
    total = time.perf_counter() - start
    values = dict(line.split() for line in result.stdout.splitlines()
                  if line.startswith(("WALL", "CPU", "HWM")))
    return {"detect_s": float(values.get("WALL", "nan")), "process_s": total,
            "cpu_s": float(values.get("CPU", "nan")),
            "peak_rss": float(values.get("HWM", "nan")) * 1024}  # VmHWM is in kB


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--big", action="store_true", help="also 10 M points")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", action="append", choices=BENCHES,
                        help="run only this benchmark (repeatable; default all)")
    parser.add_argument("--sizes", type=int, nargs="+",
                        help="scan sizes, points (default 1 M, plus 10 M with --big)")
    parser.add_argument("--bag-dir", type=Path,
                        help="keep the simulated bags here and reuse them")
    parser.add_argument("--src", action="append",
                        help="detect with the package from this directory ('installed': the "
                             "installed one); repeatable, compared in the same run")
    args = parser.parse_args()
    isolate_this_process()
    ensure_ament_prefix()
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        run_all(Path(tmp), args, env)


BENCHES = ("replay", "latency", "detect")


def scan_bag(size: int, work: Path, bag_dir: Path | None) -> Path:
    """The simulated scan of ``size`` points (seed 1), made once per ``bag_dir``."""
    folder = bag_dir or work
    folder.mkdir(parents=True, exist_ok=True)
    bag = folder / f"scan_{size}.mcap"
    if not bag.is_file():
        make_bag(bag, size, seed=1)
    return bag


_PROBE = ("import time, numpy as np; a = np.random.default_rng(0).random(2_000_000); ts = []\n"
          "for _ in range(15):\n"
          "    t = time.perf_counter(); np.sort(a); ts.append(time.perf_counter() - t)\n"
          "print(sorted(ts)[len(ts) // 2])")


def host_probe() -> tuple[float, float]:
    """Median time of a fixed sort alone and with a second copy running at once, seconds.

    This host is shared: its speed, and whether the second core is there at all, changes over
    the day (up to 2.5x on the suite's latency). The ratio tells how many cores the run had.
    """
    def run(n: int) -> float:
        procs = [subprocess.Popen([sys.executable, "-c", _PROBE], stdout=subprocess.PIPE,
                                  text=True) for _ in range(n)]
        return max(float(p.communicate()[0]) for p in procs)

    return run(1), run(2)


def run_all(work: Path, args: argparse.Namespace, env: dict[str, str]) -> None:
    """The benchmarks, with the bags simulated into ``work`` (deleted afterwards) or
    ``--bag-dir``."""
    alone, paired = host_probe()
    print(f"host: sort of 2 M doubles {alone * 1e3:.1f} ms alone, {paired * 1e3:.1f} ms with a "
          f"second copy at once: {2 * alone / paired:.2f} cores of 2")
    sizes = args.sizes or [1_000_000] + ([10_000_000] if args.big else [])
    only = set(args.only or BENCHES)
    bags = {size: scan_bag(size, work, args.bag_dir) for size in sizes}
    if "replay" in only:
        bench_replay_table(work, args, env)
    if "latency" in only:
        bench_latency_table(bags, args, env)
    if "detect" in only:
        bench_detect_table(bags, work, args)


def bench_replay_table(work: Path, args: argparse.Namespace, env: dict[str, str]) -> None:
    print("== replay (scan_replayer node -> subscriber in another process)")
    replay_bag = work / "replay.mcap"
    n = make_full_rate_bag(replay_bag)
    print(f"bag: {n} points in 1000 lines of 7,520 points at 100 lines/s (the RS4's limit)")
    print(f"{'rate':>6} {'target Mpts/s':>13} {'got Mpts/s':>10} {'lines/s':>8} {'lost':>5}")
    for rate in (10.0, 0.0):
        runs = [bench_replay(replay_bag, rate, env) for _ in range(args.repeats)]
        med = statistics.median(r["points_per_s"] for r in runs)
        lps = statistics.median(r["lines_per_s"] for r in runs)
        lost = max(r["lost"] for r in runs)
        target = RS4_POINTS_PER_S * rate / 1e6 if rate else float("nan")
        print(f"{rate or 'max':>6} {target:>13.2f} {med / 1e6:>10.2f} {lps:>8.0f} {lost:>5}")


def bench_latency_table(bags: dict[int, Path], args: argparse.Namespace,
                        env: dict[str, str]) -> None:
    print("\n== last line -> DamageReport (six nodes, replay at 10x)")
    print(f"{'points':>10} {'latency s':>10} {'min':>6} {'max':>6}  stages (s, median; 'hops': "
          "latency minus the stages, i.e. delivery, waiting and publishing)")
    srcs = args.src or ["installed"]
    for size in bags:
        by_src: dict[str, list[dict[str, float]]] = {src: [] for src in srcs}
        for _ in range(args.repeats):
            for src in srcs:  # alternate, so load changes hit every source alike
                by_src[src].append(bench_latency(bags[size], _src_env(env, src), 10.0))
        for src, runs in by_src.items():
            lats = [r["latency_s"] for r in runs]
            for r in runs:
                r["stage_hops"] = r["latency_s"] - sum(v for k, v in r.items()
                                                       if k.startswith("stage_"))
            keys = [k for k in runs[0] if k.startswith("stage_")]
            stages = "  ".join(
                f"{k[6:]} {statistics.median(r.get(k, np.nan) for r in runs):.3f}" for k in keys)
            print(f"{size:>10} {statistics.median(lats):>10.3f} {min(lats):>6.3f} "
                  f"{max(lats):>6.3f}  {stages}" + (f"  [{src}]" if len(srcs) > 1 else ""))


def _src_env(env: dict[str, str], src: str) -> dict[str, str]:
    """The environment whose Python imports the package from ``src`` ('installed': as is).

    A path entry comes before the editable install's finder (appended to ``sys.meta_path``).
    """
    if src == "installed":
        return env
    return env | {"PYTHONPATH": os.pathsep.join(filter(None, [src, env.get("PYTHONPATH")]))}


def bench_detect_table(bags: dict[int, Path], work: Path, args: argparse.Namespace) -> None:
    srcs = args.src or ["installed"]
    print("\n== damage-inspect detect (one process) beside Open3D's outlier step and the "
          "threshold detector")
    print(f"{'points':>10} {'detect s':>9} {'process s':>9} {'cpu s':>6} {'peak RSS MB':>11} "
          f"{'raw cloud MB':>12} {'RSS/raw':>7} {'o3d SOR s':>9} {'process/SOR':>11} "
          f"{'threshold s':>11} {'LSTM - thr s':>12}  src")
    for size, bag in bags.items():
        runs: dict[str, list[dict[str, float]]] = {src: [] for src in srcs}
        thr: dict[str, list[dict[str, float]]] = {src: [] for src in srcs}
        sor = []
        for _ in range(args.repeats):
            sor.append(bench_open3d_sor(bag))
            for src in srcs:  # alternate, so load changes hit every source alike
                runs[src].append(bench_detect(bag, work, src))
                thr[src].append(bench_detect(bag, work, src, detector="threshold"))
        raw = size * 12
        sor_s = statistics.median(sor)
        for src in srcs:
            med = {k: statistics.median(r[k] for r in runs[src]) for k in runs[src][0]}
            thr_s = statistics.median(r["process_s"] for r in thr[src])
            print(f"{size:>10} {med['detect_s']:>9.2f} {med['process_s']:>9.2f} "
                  f"{med['cpu_s']:>6.2f} {med['peak_rss'] / 1e6:>11.0f} {raw / 1e6:>12.0f} "
                  f"{med['peak_rss'] / raw:>7.1f} {sor_s:>9.2f} {med['process_s'] / sor_s:>11.2f} "
                  f"{thr_s:>11.2f} {med['process_s'] - thr_s:>12.2f}  {src}")


if __name__ == "__main__":
    main()
