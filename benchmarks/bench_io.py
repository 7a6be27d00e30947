"""Point-file, PointCloud2 and bag I/O speed, against numpy's and Open3D's readers.

Run from the repository root::

    .venv/bin/python benchmarks/bench_io.py [--big]

``--big`` adds the 10 M-line text file (about 330 MB in a temporary folder); ``--bag-only`` runs
only the bag cases. Prints a table of median seconds and writes
``benchmarks/results/bench_io.json`` (``bench_io_bag.json`` with ``--bag-only``). Open3D needs
libusb, loaded from the ``libusb-package`` wheel when the system has none.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from damage_inspection.io.bagio import BagWriter, bag_summary, read_bag
from damage_inspection.io.pointcloud import cloud_to_xyz, xyz_to_cloud
from damage_inspection.io.pointfiles import read_point_file, write_point_file


def _open3d():
    try:
        import open3d
    except ImportError:
        try:
            import libusb_package

            ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
            import open3d
        except Exception:  # noqa: BLE001 - the benchmark runs without Open3D too
            return None
    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


def median_time(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def import_seconds(statement: str, repeat: int) -> float:
    """Median seconds a fresh interpreter takes to run ``statement`` (an import), less the
    interpreter's own start-up."""
    code = f"import time; t = time.perf_counter(); {statement}; print(time.perf_counter() - t)"
    return statistics.median(
        float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True).stdout)  # fmt: skip
        for _ in range(repeat)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--big", action="store_true", help="also the 10 M-line text file")
    parser.add_argument("--bag-only", action="store_true", help="only the bag cases")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    o3d = _open3d()
    rng = np.random.default_rng(0)
    rows: list[tuple[str, str, float, str]] = []

    def row(case: str, impl: str, seconds: float, note: str = "") -> None:
        rows.append((case, impl, seconds, note))
        print(f"{case:<34} {impl:<26} {seconds:9.4f} s  {note}", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        tmpdir = Path(tmp)
        if not args.bag_only:
            # Once a process: the readers' libraries against Open3D's.
            here = Path(__file__).resolve().parent
            row("import, once a process", "pandas plyfile lzf",
                import_seconds("import pandas, plyfile, lzf", args.repeat))  # fmt: skip
            row("import, once a process", "open3d", import_seconds(
                f"import sys; sys.path.insert(0, {str(here)!r}); import bench_io; "
                "bench_io._open3d()", args.repeat))  # fmt: skip
            sizes = [1_000_000] + ([10_000_000] if args.big else [])
            for n in sizes:
                pts = rng.normal(size=(n, 3)) * 0.02
                path = write_point_file(tmpdir / f"scan{n}.xyz", pts)
                label = f"xyz text {n / 1e6:g} M lines"
                rep = args.repeat if n <= 1_000_000 else 1
                got = read_point_file(path)
                row(label, "read_point_file", median_time(lambda p=path: read_point_file(p), rep),
                    f"{len(got)} pts")  # fmt: skip
                row(label, "np.loadtxt", median_time(lambda p=path: np.loadtxt(p), rep))
                if o3d is not None:
                    cnt = len(o3d.io.read_point_cloud(str(path), format="xyz").points)
                    row(label, "open3d read_point_cloud",
                        median_time(lambda p=path: o3d.io.read_point_cloud(str(p), format="xyz"),
                                    rep), f"{cnt} pts")  # fmt: skip
                if n == 1_000_000:
                    junk = tmpdir / "junk.xyz"
                    junk.write_bytes(b"header line\n# units mm\n1000000\n" + path.read_bytes()
                                     + b"END\n")  # fmt: skip
                    got = read_point_file(junk)
                    row("xyz 1 M lines + header/junk", "read_point_file",
                        median_time(lambda j=junk: read_point_file(j), rep),
                        f"{len(got)} pts, {got.skipped_lines} skipped")  # fmt: skip

            pts = rng.normal(size=(1_000_000, 3)) * 0.02
            for suffix, enc in [(".pcd", "ascii"), (".pcd", "binary"),
                                (".pcd", "binary_compressed"), (".ply", "ascii"),
                                (".ply", "binary")]:  # fmt: skip
                path = write_point_file(tmpdir / f"c_{enc}{suffix}", pts, encoding=enc)
                label = f"{suffix[1:]} {enc} 1 M"
                row(label, "read_point_file", median_time(lambda p=path: read_point_file(p), 3))
                if o3d is not None:
                    cnt = len(o3d.io.read_point_cloud(str(path)).points)
                    row(label, "open3d (our file)",
                        median_time(lambda p=path: o3d.io.read_point_cloud(str(p)), 3),
                        f"{cnt} pts read by open3d")  # fmt: skip
            if o3d is not None:
                cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts * 1e3))
                path = tmpdir / "o3d_compressed.pcd"
                o3d.io.write_point_cloud(str(path), cloud, compressed=True)
                got = read_point_file(path)
                err = float(np.abs(got.points - pts).max())
                row("pcd binary_compressed 1 M (open3d)", "read_point_file (LZF)",
                    median_time(lambda: read_point_file(path), 3), f"max err {err:.1e} m")
                row("pcd binary_compressed 1 M (open3d)", "open3d",
                    median_time(lambda: o3d.io.read_point_cloud(str(path)), 3))
                bad = tmpdir / "truncated.pcd"
                bad.write_bytes(path.read_bytes()[:-1000])
                cnt = len(o3d.io.read_point_cloud(str(bad)).points)
                row("truncated compressed pcd", "open3d", 0.0, f"returns {cnt} pts, no exception")

            for n in (7520, 1_000_000):
                p32 = (rng.normal(size=(n, 3)) * 0.02).astype(np.float32)
                rep = 200 if n == 7520 else 10
                row(f"xyz_to_cloud {n}", "pointcloud", median_time(
                    lambda p=p32: xyz_to_cloud(p, "aacmm_base", 0), rep))  # fmt: skip
                msg = xyz_to_cloud(p32, "aacmm_base", 0)
                row(f"cloud_to_xyz {n}", "pointcloud (zero copy)",
                    median_time(lambda m=msg: cloud_to_xyz(m), rep))  # fmt: skip

        lines = [xyz_to_cloud((rng.normal(size=(7520, 3)) * 0.02).astype(np.float32),
                              "aacmm_base", k) for k in range(133)]  # fmt: skip
        bag = tmpdir / "scan.mcap"

        def write_bag() -> None:
            with BagWriter(bag) as w:
                for k, m in enumerate(lines):
                    w.write("/aacmm/scan_lines", m, 1_000 + k)

        row("bag write 133 x 7520 pts", "BagWriter (zstd)", median_time(write_bag, 3),
            f"{bag.stat().st_size / 1e6:.1f} MB" if bag.exists() else "")  # fmt: skip
        write_bag()

        def ours() -> int:
            return sum(len(cloud_to_xyz(m)[0]) for _, m, _ in read_bag(bag))

        mb = bag.stat().st_size / 1e6

        def rate(seconds: float) -> str:
            return f"{mb / seconds:.0f} MB/s of bag"

        t = median_time(ours, 5)
        row("bag read + cloud_to_xyz 1 M pts", "read_bag", t, f"{ours()} pts, {rate(t)}")
        t = median_time(lambda: list(read_bag(bag, raw=True)), 5)
        row("bag read raw 1 M pts", "read_bag(raw=True)", t, rate(t))
        # The same with each chunk decompressed when it is reached (no read-ahead threads).
        from damage_inspection.io.bagio import reader as bag_reader

        ahead = bag_reader.PREFETCH_CHUNKS
        bag_reader.PREFETCH_CHUNKS = 0
        try:
            t = median_time(lambda: list(read_bag(bag, raw=True)), 5)
        finally:
            bag_reader.PREFETCH_CHUNKS = ahead
        row("bag read raw 1 M pts", "read_bag(raw=True), no read-ahead", t, rate(t))
        row("bag summary 1 M pts", "bag_summary", median_time(lambda: bag_summary(bag), 5))
        try:
            from mcap_ros2.reader import read_ros2_messages

            row("bag read 1 M pts", "mcap_ros2 (schema decode)",
                median_time(lambda: list(read_ros2_messages(str(bag))), 3))  # fmt: skip
        except ImportError:
            pass

    out = Path(__file__).resolve().parent / "results"
    out.mkdir(exist_ok=True)
    name = "bench_io_bag.json" if args.bag_only else "bench_io.json"
    (out / name).write_text(json.dumps(
        [{"case": c, "impl": i, "median_s": s, "note": n} for c, i, s, n in rows], indent=1))


if __name__ == "__main__":
    main()
