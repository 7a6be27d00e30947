"""Soak: scans back to back with no pause through the launched suite, over real DDS.

Every scan must get exactly one report, complete and with its damage, and no node's memory may
grow from scan to scan once warm. Short in CI (8 scans); ``DAMAGE_INSPECTION_SOAK_SCANS=30``
(or more) runs the long soak.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from damage_inspection.io.scan_bags import write_scan_sequence_bag
from damage_inspection.sim.damage_shapes import make_damage
from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan
from tests.test_suite_dds import deepest_over, receive_reports, start_suite

SOAK_SCANS = int(os.environ.get("DAMAGE_INSPECTION_SOAK_SCANS", "8"))
NODES = ("cleaner", "feature_fitter", "slicer_cwt", "lstm_classifier", "damage_publisher")


def _rss_mb(pid: int | None) -> float:
    if pid is None:
        return float("nan")
    try:
        with open(f"/proc/{pid}/status") as status:
            kb = next(int(ln.split()[1]) for ln in status if ln.startswith("VmRSS"))
    except (OSError, StopIteration):
        return float("nan")
    return kb / 1024.0


def test_scans_back_to_back_each_get_one_report_and_memory_stays_flat(child_env,
                                                                       tmp_path: Path) -> None:
    part = PartSpec(radius=0.0125, length=0.02, damages=[make_damage(
        "dent", z_center=0.01, angle_center=1.57, width=3e-3, height=2e-3, depth=4e-4)])
    scans = [(f"soak-{k:02d}", simulate_scan(part, scan=ScanSpec(target_points=40_000),
                                             rng=100 + k)) for k in range(SOAK_SCANS)]
    bag = write_scan_sequence_bag(scans, tmp_path / "soak.mcap", gap_ns=0)
    truth = scans[0][1].truth
    launcher, _ = start_suite(child_env, {"scan_replayer": {"bag_path": str(bag),
                                                            "rate": 2.0}}, tmp_path)
    rss: list[dict[str, float]] = []

    def all_in(reports: list[Any]) -> bool:
        ours = {r.scan_id for r in reports if r.scan_id.startswith("soak-")}
        while len(rss) < len(ours):  # one memory sample as each report comes
            rss.append({n: _rss_mb(launcher.pid(n)) for n in NODES})
        return len(ours) == SOAK_SCANS

    try:
        reports = receive_reports(all_in, 60 + 10 * SOAK_SCANS)
        time.sleep(2.0)  # a second report of any scan would come by now
        late = receive_reports(lambda rs: len({r.scan_id for r in rs}) >= SOAK_SCANS, 30)
    finally:
        launcher.stop()
    log = (tmp_path / "suite.log").read_text()
    ours = [r for r in reports if r.scan_id.startswith("soak-")]
    assert sorted(r.scan_id for r in ours) == [s for s, _ in scans], log[-4000:]
    for r in ours:
        assert r.complete, (r.scan_id, list(r.warnings))
        hit = deepest_over(r, truth.ranges[0])
        assert abs(hit.max_depth - truth.ranges[0].max_depth) < 0.1 * truth.ranges[0].max_depth
    # Exactly one report a scan (the late listener gets the last ten the topic keeps).
    kept = [r.scan_id for r in late if r.scan_id.startswith("soak-")]
    assert len(kept) == len(set(kept)), kept
    # Memory: after a warm-up of a third of the scans, no node grows by more than 25 MB in
    # all; over a long soak (20 samples or more) its least-squares slope stays under 0.5 MB a
    # scan. A Python process's RSS moves a few MB from scan to scan as the allocator reuses
    # arenas, so a short run can only bound the growth.
    warm = max(3, SOAK_SCANS // 3)
    for node in NODES:
        series = np.array([sample[node] for sample in rss[warm:]])
        assert np.isfinite(series).all(), (node, series)
        slope = np.polyfit(np.arange(series.size), series, 1)[0] if series.size > 2 else 0.0
        print(f"{node}: RSS {series[0]:.0f} -> {series[-1]:.0f} MB (max {series.max():.0f}), "
              f"slope {slope:+.2f} MB/scan over {series.size} scans")
        assert series.max() - series[0] < 25.0, (node, series.round(1))
        if series.size >= 20:
            assert slope < 0.5, (node, round(slope, 3), series.round(1))
