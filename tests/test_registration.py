"""Per-pass registration: passes told apart by their pauses, each moved onto the cylinder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.clean.cleaning import CleanParams, clean_scan
from damage_inspection.clean.scan_assembly import ScanAssembler, passes_from_stamps
from damage_inspection.geometry.registration import (
    LARGE_OFFSET,
    MIN_PASS_POINTS,
    PASS_FIELD,
    SEQUENCE_WINDOW_MIN,
    UNTOLD_PASSES,
    passes_from_sequence,
    register_passes,
    register_scan,
    settle_pass_ends,
)
from damage_inspection.io.pointcloud import cloud_field, xyz_to_cloud

RADIUS, LENGTH = 0.012, 0.04


def test_pauses_between_lines_start_new_passes() -> None:
    period = 10_000_000  # 100 lines/s
    stamps = np.concatenate([np.arange(50) * period, 50 * period + 1_500_000_000
                             + np.arange(30) * period])
    stamps = np.concatenate([stamps, stamps[-1] + 2_000_000_000 + np.arange(20) * period])
    passes = passes_from_stamps(stamps)
    assert passes.tolist() == [0] * 50 + [1] * 30 + [2] * 20


def test_an_uneven_hand_held_rate_is_not_a_pause() -> None:
    rng = np.random.default_rng(0)
    steps = rng.uniform(5e6, 15e6, 500).astype(np.int64)  # 5-15 ms between lines
    assert passes_from_stamps(np.cumsum(steps)).max() == 0


@pytest.mark.parametrize("stamps", [[], [5], [0, 10], [7, 7, 7, 7]])
def test_stamps_that_say_nothing_give_one_pass(stamps: list[int]) -> None:
    out = passes_from_stamps(np.array(stamps, dtype=np.int64))
    assert out.shape == (len(stamps),) and not out.any()


def test_a_clock_that_jumps_back_starts_a_new_pass() -> None:
    stamps = np.array([0, 10, 20, 30, 5, 15, 25], dtype=np.int64) * 1_000_000
    assert passes_from_stamps(stamps).tolist() == [0, 0, 0, 0, 1, 1, 1]


def _passes(offsets: list[tuple[float, float, float, float]], noise: float = 5e-6,
            n: int = 20_000, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Cylindrical coordinates of passes, each seeing 160 degrees, moved rigidly.

    ``offsets``: per pass ``(a, b, c, d)`` of ``delta = (a + b zeta) cos + (c + d zeta) sin``.
    """
    rng = np.random.default_rng(seed)
    zs, angs, rhos, ids = [], [], [], []
    for k, (a, b, c, d) in enumerate(offsets):
        centre = 2.0 * math.pi * k / len(offsets)
        ang = np.mod(centre + rng.uniform(-1.4, 1.4, n), 2.0 * math.pi)
        z = rng.uniform(0.0, LENGTH, n)
        zeta = (z - 0.5 * LENGTH) / (0.5 * LENGTH)
        delta = (a + b * zeta) * np.cos(ang) + (c + d * zeta) * np.sin(ang)
        zs.append(z)
        angs.append(ang)
        rhos.append(RADIUS + delta + rng.normal(0.0, noise, n))
        ids.append(np.full(n, k))
    return (np.concatenate(zs), np.concatenate(angs), np.concatenate(rhos),
            np.concatenate(ids))


OFFSETS = [(2e-5, -1e-5, 1.5e-5, 5e-6), (-3e-5, 8e-6, 1e-5, -1e-5), (1e-5, 0.0, -2.5e-5, 1e-5)]


def test_each_pass_is_moved_back_onto_the_cylinder() -> None:
    z, ang, rho, ids = _passes(OFFSETS)
    before = float(np.std(rho - RADIUS))
    reg = register_passes(z, ang, rho, RADIUS, ids, (0.0, LENGTH))
    assert reg.registered == 3 and reg.warnings == []
    np.testing.assert_allclose(reg.coefficients, np.array(OFFSETS), atol=1e-6)
    after = float(np.std(rho - RADIUS))
    assert before > 3 * after and after == pytest.approx(5e-6, rel=0.05)
    assert reg.points.tolist() == [20_000] * 3


def test_a_dent_does_not_pull_its_pass_and_keeps_its_depth() -> None:
    z, ang, rho, ids = _passes(OFFSETS)
    # A 0.2 mm deep dent over a fifth of pass 0's arc and a quarter of the length.
    in_dent = (ids == 0) & (np.abs(ang - 0.3) < 0.3) & (np.abs(z - 0.02) < 0.005)
    rho[in_dent] -= 2e-4
    reg = register_passes(z, ang, rho, RADIUS, ids, (0.0, LENGTH))
    np.testing.assert_allclose(reg.coefficients, np.array(OFFSETS), atol=2e-6)
    assert np.median(RADIUS - rho[in_dent]) == pytest.approx(2e-4, abs=3e-6)


def test_one_pass_or_unknown_passes_are_left_alone() -> None:
    z, ang, rho, ids = _passes(OFFSETS[:1])
    kept = rho.copy()
    assert register_passes(z, ang, rho, RADIUS, ids).registered == 0
    np.testing.assert_array_equal(rho, kept)
    z, ang, rho, ids = _passes(OFFSETS)
    kept = rho.copy()
    reg = register_passes(z, ang, rho, RADIUS, np.full(ids.size, -1))
    assert reg.registered == 0
    np.testing.assert_array_equal(rho, kept)


def test_a_pass_too_small_to_fit_is_left_alone_and_said() -> None:
    z, ang, rho, ids = _passes(OFFSETS)
    small = np.flatnonzero(ids == 2)[MIN_PASS_POINTS // 2:]
    keep = np.ones(ids.size, bool)
    keep[small] = False
    z, ang, rho, ids = z[keep], ang[keep], rho[keep], ids[keep]
    untouched = rho[ids == 2].copy()
    reg = register_passes(z, ang, rho, RADIUS, ids, (0.0, LENGTH))
    assert reg.registered == 2 and np.isnan(reg.coefficients[2]).all()
    np.testing.assert_array_equal(rho[ids == 2], untouched)
    assert any("passes not registered" in w and "2 (" in w for w in reg.warnings)


def test_a_pass_far_off_is_moved_back_and_said() -> None:
    far = [(3e-4, 0.0, 0.0, 0.0)] + OFFSETS[1:]
    z, ang, rho, ids = _passes(far)
    reg = register_passes(z, ang, rho, RADIUS, ids, (0.0, LENGTH))
    assert reg.max_offset[0] > LARGE_OFFSET
    assert any("far off the cylinder" in w and "0 by 0.3" in w for w in reg.warnings)
    assert float(np.std(rho - RADIUS)) < 6e-6


def _line(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.arange(n) * 1e-4
    return np.stack([x, np.zeros(n), 0.165 + rng.normal(0, 5e-6, n)], axis=1).astype(np.float32)


def test_the_assembler_gives_every_surviving_point_its_pass() -> None:
    period = 10_000_000
    stamps = [i * period for i in range(6)] + [2_000_000_000 + i * period for i in range(6)]
    lines = [_line(100 + i, i) for i in range(12)]
    lines[3][40] = np.nan  # dropped, and its pass entry with it
    one, batch = ScanAssembler(), ScanAssembler()
    for asm in (one, batch):
        asm.start("s")
    for pts, t in zip(lines, stamps, strict=True):
        one.add_line(pts, stamp_ns=t)
    sizes = np.array([p.shape[0] for p in lines])
    batch.add_lines(np.concatenate(lines), np.cumsum(sizes) - sizes, None,
                    np.array(stamps, dtype=np.int64))
    for asm in (one, batch):
        asm.end("s", "COMPLETED", 12, int(sizes.sum()))
    a, b = one.finish(), batch.finish()
    np.testing.assert_array_equal(a.point_pass, b.point_pass)
    expected = np.repeat([0] * 6 + [1] * 6, sizes)
    expected = np.delete(expected, sizes[:3].sum() + 40)
    np.testing.assert_array_equal(a.point_pass, expected)
    assert a.point_pass.shape[0] == a.points.shape[0]


def test_a_line_without_a_stamp_leaves_the_passes_unknown() -> None:
    asm = ScanAssembler()
    asm.start("s")
    asm.add_line(_line(100, 0), stamp_ns=0)
    asm.add_line(_line(100, 1))
    asm.end("s", "COMPLETED", 2, 200)
    assert asm.finish().point_pass is None


def test_a_stamp_count_that_is_not_the_line_count_is_refused() -> None:
    asm = ScanAssembler()
    asm.start("s")
    with pytest.raises(ValueError, match="one stamp per line"):
        asm.add_lines(np.zeros((10, 3), np.float32), np.array([0, 5]), None, np.array([1]))


def test_cleaning_keeps_each_points_pass_with_it() -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(0.0, 0.01, (5000, 3))
    pts[::50] = np.nan
    ids = np.arange(5000) % 7
    tagged = pts.copy()
    tagged[:, 0] = np.where(np.isfinite(pts[:, 0]), ids, np.nan)  # the id in x, to check
    res = clean_scan(tagged, CleanParams(find_table=False, outliers=False), point_pass=ids)
    np.testing.assert_array_equal(res.point_pass, res.points[:, 0].astype(int))
    with pytest.raises(ValueError, match="one value per point"):
        clean_scan(pts, point_pass=ids[:10])


def test_decimation_merges_passes_and_says_so() -> None:
    rng = np.random.default_rng(4)
    pts = rng.normal(0.0, 0.002, (4000, 3))
    res = clean_scan(pts, CleanParams(find_table=False, outliers=False, decimate_voxel=1e-3),
                     point_pass=np.arange(4000) % 2)
    assert res.point_pass is None
    assert any("decimation merges" in w for w in res.warnings)


def test_the_pass_field_travels_in_the_cleaned_cloud() -> None:
    pytest.importorskip("sensor_msgs.msg")
    pts = np.random.default_rng(5).normal(size=(300, 3)).astype(np.float32)
    ids = (np.arange(300) // 100).astype(np.uint16)
    msg = xyz_to_cloud(pts, "aacmm_base", 0, {PASS_FIELD: ids})
    got = cloud_field(msg, PASS_FIELD)
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, ids)
    assert cloud_field(xyz_to_cloud(pts, "aacmm_base", 0), PASS_FIELD) is None


def test_a_bag_s_passes_come_from_its_line_stamps_and_are_registered() -> None:
    from pathlib import Path

    from damage_inspection.cli.detect_file import detect_input
    from damage_inspection.io.scan_bags import feed_bag_to_assembler
    from damage_inspection.pipeline import DetectParams

    bag = Path(__file__).resolve().parent.parent / "bags" / "validation_part.mcap"
    scan, _ = feed_bag_to_assembler(bag)
    assert scan.point_pass is not None and scan.point_pass.shape == (scan.points.shape[0],)
    n_pass = int(scan.point_pass.max()) + 1
    assert n_pass >= 2
    result = detect_input(bag, DetectParams(detector="threshold"))
    assert result.slices.registration.registered == n_pass
    off = detect_input(bag, DetectParams(detector="threshold", register_passes=False))
    assert off.slices.registration is None


def _swept_passes(azimuths_deg: list[float], lines: int = 120, per_line: int = 200,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``z, angle`` of laser lines in scan order, pass after pass, and each point's pass.

    Each pass sweeps the part's length from its own azimuth; each line crosses the 140 degrees
    facing the scanner, in order along the line, with a few points lost (dropouts)."""
    rng = np.random.default_rng(seed)
    zs, angs, ids = [], [], []
    for k, az in enumerate(azimuths_deg):
        for z in np.linspace(0.0, LENGTH, lines)[::(-1) ** k]:  # up, down, up...
            ang = math.radians(az) + np.linspace(-1.2, 1.2, per_line)
            kept = rng.random(per_line) > 0.05
            zs.append(np.full(kept.sum(), z) + rng.normal(0.0, 2e-5, kept.sum()))
            angs.append(np.mod(ang[kept], 2.0 * math.pi))
            ids.append(np.full(kept.sum(), k))
    return np.concatenate(zs), np.concatenate(angs), np.concatenate(ids)


def test_passes_without_stamps_are_told_apart_by_the_point_order() -> None:
    z, ang, ids = _swept_passes([10.0, 100.0, 200.0, 290.0])
    found = passes_from_sequence(z, ang, np.full(z.size, RADIUS), RADIUS)
    assert found.max() == 3
    # Each pass ends within one laser line (200 points) of where it really ends.
    true_ends = np.flatnonzero(np.diff(ids)) + 1
    ends = np.flatnonzero(np.diff(found)) + 1
    assert np.all(np.abs(ends - true_ends) < 200), (ends, true_ends)
    assert np.mean(found == ids) > 0.99


def test_a_simulated_scan_s_passes_end_within_a_few_points_of_its_stamps_pauses() -> None:
    from damage_inspection.sim.simulator import SURFACE, PartSpec, ScanSpec, simulate_scan

    # Six passes (60 degrees apart), whose sweeps run over the end faces: there the turn's
    # peak drifts, and the split between the passes' arcs puts the ends back.
    part = PartSpec(radius=0.02, length=0.05)
    sim = simulate_scan(part, scan=ScanSpec(passes=6, target_points=150_000), rng=3)
    surface = sim.point_labels() == SURFACE
    z, ang, rho = sim.frame.to_cylindrical(sim.points()[surface].astype(np.float64))
    true_pass = np.repeat(sim.line_pass, [len(line) for line in sim.lines])[surface]
    found = passes_from_sequence(z, ang, rho, part.radius, (0.0, part.length))
    true_ends = np.flatnonzero(np.diff(true_pass)) + 1
    ends = np.flatnonzero(np.diff(found)) + 1
    assert ends.size == true_ends.size == 5
    assert np.all(np.abs(ends - true_ends) <= 10), (ends, true_ends)


def _two_offset_passes(offsets: list[tuple[float, float, float, float]], lines: int = 100,
                       per_line: int = 200) -> tuple[np.ndarray, ...]:
    """Two passes 60 degrees apart (their arcs overlap over 80 degrees) in scan order, each
    moved by its rigid offset; ``z, angle, rho`` and each point's pass."""
    rng = np.random.default_rng(5)
    zs, angs, rhos, ids = [], [], [], []
    for k, (a, b, c, d) in enumerate(offsets):
        for z in np.linspace(0.0, LENGTH, lines)[::(-1) ** k]:
            ang = np.mod(math.radians(60.0 * k) + np.linspace(-1.2, 1.2, per_line), 2 * math.pi)
            zeta = (z - 0.5 * LENGTH) / (0.5 * LENGTH)
            delta = (a + b * zeta) * np.cos(ang) + (c + d * zeta) * np.sin(ang)
            zs.append(np.full(per_line, z))
            angs.append(ang)
            rhos.append(RADIUS + delta + rng.normal(0.0, 3e-6, per_line))
            ids.append(np.full(per_line, k))
    return tuple(np.concatenate(v) for v in (zs, angs, rhos, ids))


def test_a_line_put_in_the_wrong_pass_is_given_back_to_its_own() -> None:
    z, ang, rho, ids = _two_offset_passes([(3e-5, 0.0, 0.0, 0.0), (0.0, 0.0, -3e-5, 0.0)])
    true_end = int(np.flatnonzero(np.diff(ids))[0]) + 1
    # The first line of the second pass sits where both passes see the part: put it in the
    # first, as the angles alone might.
    found = ids.copy()
    found[true_end:true_end + 200] = 0
    reg = register_passes(z, ang, rho, RADIUS, found, (0.0, LENGTH))
    assert reg.registered == 2
    line = slice(true_end, true_end + 200)
    assert np.max(np.abs(rho[line] - RADIUS)) > 2e-5  # corrected by the other pass: off
    moved = settle_pass_ends(z, ang, rho, RADIUS, found, reg, (0.0, LENGTH))
    assert moved == 200
    np.testing.assert_array_equal(found, ids)
    assert np.max(np.abs(rho[line] - RADIUS)) < 2e-5  # its own correction: on the cylinder


def test_an_end_between_passes_corrected_alike_is_left_where_it_is() -> None:
    z, ang, rho, ids = _two_offset_passes([(2e-5, 0.0, 0.0, 0.0)] * 2)
    found = ids.copy()
    found[int(np.flatnonzero(np.diff(ids))[0]) + 1:][:200] = 0
    reg = register_passes(z, ang, rho, RADIUS, found, (0.0, LENGTH))
    assert settle_pass_ends(z, ang, rho, RADIUS, found, reg, (0.0, LENGTH)) == 0
    # Passes not in scan order are not settled.
    shuffle = np.random.default_rng(2).permutation(ids.size)
    assert settle_pass_ends(z[shuffle], ang[shuffle], rho[shuffle], RADIUS, ids[shuffle], reg,
                            (0.0, LENGTH)) == 0


def test_a_scan_s_passes_come_from_its_stamps_else_from_its_point_order() -> None:
    offsets = [(3e-5, 0.0, 0.0, 0.0), (0.0, 0.0, -3e-5, 0.0)]
    z, ang, rho, ids = _two_offset_passes(offsets)
    by_stamps = register_scan(z, ang, rho.copy(), RADIUS, ids, (0.0, LENGTH))
    assert by_stamps.passes_from == "stamps" and by_stamps.registered == 2
    for one_pass in (None, np.zeros_like(ids)):  # no stamps; stamps without pauses
        moved = rho.copy()
        by_order = register_scan(z, ang, moved, RADIUS, one_pass, (0.0, LENGTH))
        assert by_order.passes_from == "scan order" and by_order.registered == 2
        np.testing.assert_allclose(by_order.coefficients, np.array(offsets), atol=1e-6)
        assert np.max(np.abs(moved - RADIUS)) < 2e-5
    # Shuffled points without stamps say nothing of their passes: left alone.
    shuffle = np.random.default_rng(4).permutation(ids.size)
    kept = rho[shuffle].copy()
    untold = register_scan(z[shuffle], ang[shuffle], kept, RADIUS, None, (0.0, LENGTH))
    assert untold.registered == 0 and not untold.offsets_removed
    assert untold.warnings == [UNTOLD_PASSES]
    np.testing.assert_array_equal(kept, rho[shuffle])


def test_a_pass_that_sweeps_around_the_part_stays_one_and_loses_its_offset() -> None:
    # A hand-held pass need not keep one azimuth: this one turns all the way round the part
    # as it climbs it (7 degrees per window), then a second pass comes down from one side.
    rng = np.random.default_rng(0)
    zs, angs, rhos, ids = [], [], [], []
    for k, (a, c) in enumerate([(3e-5, -2e-5), (-2e-5, 1e-5)]):
        for j in range(400):
            azimuth = 2.0 * math.pi * j / 400 if k == 0 else 1.0
            ang = np.mod(azimuth + np.linspace(-1.2, 1.2, 200), 2.0 * math.pi)
            zs.append(np.full(200, LENGTH * (j if k == 0 else 400 - j) / 400))
            angs.append(ang)
            rhos.append(RADIUS + a * np.cos(ang) + c * np.sin(ang) + rng.normal(0, 3e-6, 200))
            ids.append(np.full(200, k))
    z, ang, rho, ids = (np.concatenate(v) for v in (zs, angs, rhos, ids))
    np.testing.assert_array_equal(
        passes_from_sequence(z, ang, rho, RADIUS, (0.0, LENGTH)), ids)
    reg = register_scan(z, ang, rho, RADIUS, None, (0.0, LENGTH))
    assert reg.passes_from == "scan order" and reg.registered == 2
    assert np.max(np.abs(rho - RADIUS)) < 5 * 3e-6  # the noise alone is left


def test_passes_from_nearly_one_azimuth_stay_one() -> None:
    z, ang, _ = _swept_passes([40.0, 55.0])
    assert not passes_from_sequence(z, ang, np.full(z.size, RADIUS), RADIUS).any()


def test_points_out_of_scan_order_give_one_pass() -> None:
    from damage_inspection.clean.outliers import decimate

    z, ang, _ = _swept_passes([10.0, 100.0, 200.0, 290.0])
    shuffle = np.random.default_rng(1).permutation(z.size)
    on_radius = np.full(z.size, RADIUS)
    assert not passes_from_sequence(z[shuffle], ang[shuffle], on_radius, RADIUS).any()
    # Decimated points come ordered by voxel, not by scan.
    xyz = np.stack([RADIUS * np.cos(ang), RADIUS * np.sin(ang), z], axis=1)
    kept, _ = decimate(xyz, 2e-4)
    assert 0 < kept.shape[0] < z.size
    assert not passes_from_sequence(kept[:, 2], np.arctan2(kept[:, 1], kept[:, 0]),
                                    np.hypot(kept[:, 0], kept[:, 1]), RADIUS).any()


def test_points_sorted_in_space_give_one_pass() -> None:
    from damage_inspection.sim.simulator import SURFACE, PartSpec, ScanSpec, simulate_scan

    # An export ordered by voxel: neighbours in the file are near (it passes the order test),
    # and the side the points face jumps from cell to cell, but no run of points crosses the
    # part as a laser line does.
    part = PartSpec(radius=0.011, length=0.04)
    sim = simulate_scan(part, scan=ScanSpec(target_points=100_000), rng=6)
    xyz = sim.points()[sim.point_labels() == SURFACE].astype(np.float64)
    z, ang, rho = sim.frame.to_cylindrical(xyz)
    assert passes_from_sequence(z, ang, rho, part.radius, (0.0, part.length)).max() >= 3
    for voxel in (1e-3, 5e-3):
        cells = np.lexsort(tuple(np.floor(xyz[:, k] / voxel) for k in (2, 1, 0)))
        found = passes_from_sequence(z[cells], ang[cells], rho[cells], part.radius,
                                     (0.0, part.length))
        assert not found.any(), voxel


def test_rings_all_round_the_part_give_one_pass() -> None:
    # The thesis's ordered grid: each ring of points goes all the way round, so no window of
    # points faces one way.
    ang = np.tile(np.linspace(0.0, 2.0 * math.pi, 360, endpoint=False), 100)
    z = np.repeat(np.linspace(0.0, LENGTH, 100), 360)
    assert not passes_from_sequence(z, ang, np.full(z.size, RADIUS), RADIUS).any()


@pytest.mark.parametrize("n", [0, 1, 2 * SEQUENCE_WINDOW_MIN - 1])
def test_too_few_points_for_two_windows_give_one_pass(n: int) -> None:
    z, ang, _ = _swept_passes([10.0, 190.0], lines=3, per_line=200)
    assert z.size > n
    # The two passes meet at point 570: a window each side would do, but there is none.
    out = passes_from_sequence(z[:n], ang[:n], np.full(n, RADIUS), RADIUS)
    assert out.shape == (n,) and not out.any()
    # With enough points the same two passes are found.
    z, ang, _ = _swept_passes([10.0, 190.0], lines=6, per_line=200)
    assert passes_from_sequence(z, ang, np.full(z.size, RADIUS), RADIUS).max() == 1


def test_registration_takes_the_arm_s_error_out_of_the_map() -> None:
    from damage_inspection.learn.training import detect_simulated
    from damage_inspection.pipeline import DetectParams
    from damage_inspection.sim.damage_shapes import make_damage
    from damage_inspection.sim.simulator import PartSpec, ScanSpec, simulate_scan

    part = PartSpec(radius=0.015, length=0.03, damages=[
        make_damage("dent", z_center=0.015, angle_center=1.0, width=4e-3, height=4e-3,
                    depth=6e-5)])
    sim = simulate_scan(part, scan=ScanSpec(target_points=400_000, noise_sigma=5e-6,
                                            registration_sigma=3e-5), rng=7)
    maps = {}
    for on in (False, True):
        res = detect_simulated(sim, DetectParams(detector="threshold", register_passes=on))
        maps[on] = res.slices.dmap
    assert res.slices.registration.registered == 4
    assert res.slices.registration.passes_from == "stamps"
    assert maps[True].passes_registered and not maps[False].passes_registered
    # Without stamps (a point file in scan order) the passes come from the point order, and
    # the map is registered as well as with them.
    unstamped = detect_simulated(sim, DetectParams(detector="threshold"), stamps=False)
    assert unstamped.slices.registration.passes_from == "scan order"
    assert unstamped.slices.registration.registered >= 4
    assert unstamped.slices.dmap.passes_registered
    # The same map but for a few bins of the lines at the passes' ends (a pass's end is
    # found to within a line, not at it).
    differ = np.abs(unstamped.slices.dmap.deviation - maps[True].deviation) > 3e-6
    assert np.mean(differ) < 1e-3
    # Away from the dent the map is intact surface: its spread is the arm's error plus noise
    # without registration, close to the noise with it.
    away = np.abs(maps[True].z_centers - 0.015)[:, None] > 4e-3
    spread = {on: float(np.nanstd(np.where(away, m.deviation, np.nan)))
              for on, m in maps.items()}
    assert spread[True] < 0.6 * spread[False], spread
    # The dent keeps its depth (within the report's tolerance, 15 um + 10 %).
    near = np.abs(maps[True].z_centers - 0.015) < 5e-4
    assert -float(np.nanmin(maps[True].deviation[near])) == pytest.approx(6e-5, abs=21e-6)


@pytest.mark.parametrize(("share", "depth"), [(0.3, 3e-5), (0.3, 1e-4), (0.5, 3e-5), (0.5, 1e-4)])
def test_a_flat_along_the_whole_part_is_not_taken_for_a_pass_offset(share: float,
                                                                     depth: float) -> None:
    # A flat (a D-shaft's, or wear) along the whole length over a third or half of pass 0's
    # arc: a shift of the pass would explain much of it. The consensus start and the noise
    # scale keep it out of the fit, so it keeps its depth.
    z, ang, rho, ids = _passes(OFFSETS)
    on_flat = (ids == 0) & (np.angle(np.exp(1j * ang)) > 1.4 - 2.8 * share)
    rho[on_flat] -= depth
    reg = register_passes(z, ang, rho, RADIUS, ids, (0.0, LENGTH))
    np.testing.assert_allclose(reg.coefficients, np.array(OFFSETS), atol=3e-6)
    assert np.median(RADIUS - rho[on_flat]) == pytest.approx(depth, rel=0.12)


def test_form_error_the_rigid_model_cannot_describe_still_gives_a_fit() -> None:
    # An oval part (40 um of cos 2 phi): most of each pass lies off any rigid correction at
    # the noise level; the scale then follows the residuals and the fit still converges.
    z, ang, rho, ids = _passes(OFFSETS)
    rho += 4e-5 * np.cos(2.0 * ang)
    reg = register_passes(z, ang, rho, RADIUS, ids, (0.0, LENGTH))
    assert reg.registered == 3 and np.all(np.isfinite(reg.coefficients))
    assert np.all(reg.max_offset < 1.5e-4)


def test_a_stamp_stream_that_breaks_at_every_line_names_a_few_passes() -> None:
    z, ang, rho, ids = _passes(OFFSETS)
    ids = np.arange(ids.size) % 1000  # a thousand passes of 60 points each
    reg = register_passes(z, ang, rho, RADIUS, np.sort(ids), (0.0, LENGTH))
    assert reg.registered == 0
    (warning,) = reg.warnings
    assert warning.startswith("1000 of 1000 passes not registered") and "995 more" in warning
    assert len(warning) < 200


def test_offsets_count_as_removed_when_most_points_are_in_registered_passes() -> None:
    z, ang, rho, ids = _passes(OFFSETS[:1])
    # One pass: stamps without pauses cannot tell it from several merged.
    assert not register_passes(z, ang, rho, RADIUS, ids).offsets_removed
    z, ang, rho, ids = _passes(OFFSETS)
    assert register_passes(z, ang, rho, RADIUS, ids, (0.0, LENGTH)).offsets_removed
    small = np.flatnonzero(ids == 2)[MIN_PASS_POINTS // 2:]
    keep = np.ones(ids.size, bool)
    keep[small] = False
    # Pass 2 (a twentieth of the points) left alone: still registered as a whole.
    reg = register_passes(z[keep], ang[keep], rho[keep], RADIUS, ids[keep], (0.0, LENGTH))
    assert reg.registered == 2 and reg.offsets_removed
    # Most points in passes left alone: the offsets are still in the map.
    from damage_inspection.geometry.registration import PassRegistration

    coef = np.full((3, 4), np.nan)
    coef[0] = 0.0
    reg = PassRegistration(coef, np.zeros(3), np.array([1000, 30_000, 30_000]))
    assert not reg.offsets_removed


def test_points_out_of_pass_order_get_the_same_correction() -> None:
    z, ang, rho, ids = _passes(OFFSETS)
    shuffle = np.random.default_rng(9).permutation(ids.size)
    in_order, shuffled = rho.copy(), rho[shuffle].copy()
    register_passes(z, ang, in_order, RADIUS, ids, (0.0, LENGTH))
    register_passes(z[shuffle], ang[shuffle], shuffled, RADIUS, ids[shuffle], (0.0, LENGTH))
    np.testing.assert_allclose(shuffled, in_order[shuffle], atol=2e-7)
