"""Tests for evaluation: the visible extent of a damage, its boundary errors, the report."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from damage_inspection.core.metrics import scan_metrics
from damage_inspection.learn import evaluation
from damage_inspection.sim.damage_shapes import make_damage
from damage_inspection.sim.simulator import PartSpec

RADIUS = 10e-3


def _sim_and_seen(*shapes):
    part = PartSpec(RADIUS, 40e-3, list(shapes))
    ranges = [s.truth(RADIUS, damage_id=i) for i, s in enumerate(shapes)]
    return (SimpleNamespace(part=part),
            SimpleNamespace(index=list(range(len(shapes))), ranges=ranges))


def test_visible_extent_of_a_dent_is_where_its_rim_leaves_the_noise():
    depth, half = 2e-4, 2e-3
    dent = make_damage("dent", z_center=20e-3, angle_center=1.0, width=3e-3, height=2 * half,
                       depth=depth)
    sim, seen = _sim_and_seen(dent)
    sigma = 10e-6
    (vis,) = evaluation.visible_z_intervals(sim, seen, sigma)
    # The deepest point of a slice at dz from the centre is the cap at q = |dz| / half, with
    # a = width / 2 and rs = (a^2 + depth^2) / (2 depth): solve cap(q) = 3 sigma for q.
    a = 1.5e-3
    rs = (a * a + depth * depth) / (2 * depth)
    level = 3 * sigma
    q = math.sqrt(rs * rs - (level + rs - depth) ** 2) / a
    assert vis[0] == pytest.approx(20e-3 - q * half, abs=3e-5)
    assert vis[1] == pytest.approx(20e-3 + q * half, abs=3e-5)
    # Inside the exact support, which runs from rim to rim.
    assert 18e-3 < vis[0] < vis[1] < 22e-3
    # A damage shallower than the level has no visible extent; a flat's faces stand.
    (none,) = evaluation.visible_z_intervals(sim, seen, depth / 2.5)
    assert none is None
    flat = make_damage("flat", z_center=10e-3, angle_center=3.0, height=4e-3,
                       distance=RADIUS - 1e-4)
    sim, seen = _sim_and_seen(flat)
    (vis_flat,) = evaluation.visible_z_intervals(sim, seen, sigma)
    assert vis_flat[0] == pytest.approx(seen.ranges[0].z_start, abs=3e-5)
    assert vis_flat[1] == pytest.approx(seen.ranges[0].z_end, abs=3e-5)


def _scanned(shapes, z, angle):
    """A simulated scan of ``shapes`` whose surface points lie at ``(z, angle)`` (true depth)."""
    from damage_inspection.geometry.frames import PartFrame
    from damage_inspection.sim.damage_shapes import combined_deviation
    from damage_inspection.sim.simulator import SURFACE

    sim, seen = _sim_and_seen(*shapes)
    frame = PartFrame(np.array([0.1, -0.2, 0.05]), np.array([0.0, 0.6, 0.8]))
    rho = RADIUS + combined_deviation(shapes, z, angle, RADIUS)
    pts = frame.from_cylindrical(z, angle, rho)
    sim.frame = frame
    sim.points = lambda: pts
    sim.point_labels = lambda: np.full(len(pts), SURFACE, np.uint8)
    return sim, seen


def _grid(sigma):
    return SimpleNamespace(z_edges=np.arange(801) * 5e-5, angle_bins=360, map_sigma=sigma)


def test_evidence_extent_is_the_visible_extent_where_points_cover_the_damage():
    dent = make_damage("dent", z_center=20e-3, angle_center=1.0, width=3e-3, height=4e-3,
                       depth=2e-4)
    rng = np.random.default_rng(0)
    z, angle = rng.uniform(0, 40e-3, 2_000_000), rng.uniform(0, 2 * math.pi, 2_000_000)
    sim, seen = _scanned([dent], z, angle)
    sigma = 10e-6
    (vis,) = evaluation.visible_z_intervals(sim, seen, sigma)
    (ev,) = evaluation.evidence_z_intervals(sim, seen, _grid(sigma), 3.0)
    # Bins hold the mean over their area, a little less than the deepest point: within a slice
    # or two of the visible extent, inside the exact support.
    assert abs(ev[0] - vis[0]) <= 1e-4 and abs(ev[1] - vis[1]) <= 1e-4
    assert seen.ranges[0].z_start <= ev[0] < ev[1] <= seen.ranges[0].z_end
    # Deeper than the damage: no evidence.
    assert evaluation.evidence_z_intervals(sim, seen, _grid(sigma), 25.0) == [None]


def test_evidence_extent_stops_where_no_point_lies_on_the_damage():
    # The lower half of a dent is in shadow, and a narrow groove lies between the rays (every
    # point 0.5 degrees of angle or more off its centre line, 87 um at this radius, beyond
    # its 40 um half width): both stand out of the noise (visible), but the scan shows only
    # the dent's upper half and nothing of the groove.
    dent = make_damage("dent", z_center=20e-3, angle_center=1.0, width=3e-3, height=4e-3,
                       depth=2e-4)
    groove = make_damage("scratch", z_center=10e-3, angle_center=4.0, length=6e-3,
                         width=8e-5, depth=1e-4, direction=math.pi / 2)
    rng = np.random.default_rng(1)
    z, angle = rng.uniform(0, 40e-3, 1_500_000), rng.uniform(0, 2 * math.pi, 1_500_000)
    shadow = (z < 20e-3) & (np.abs(angle - 1.0) < 0.2)
    between = np.abs(angle - 4.0) < math.radians(0.5)
    keep = ~shadow & ~between
    sim, seen = _scanned([dent, groove], z[keep], angle[keep])
    sigma = 10e-6
    vis = evaluation.visible_z_intervals(sim, seen, sigma)
    ev = evaluation.evidence_z_intervals(sim, seen, _grid(sigma), 3.0)
    assert vis[0][0] < 19e-3 and vis[1] is not None
    assert ev[0][0] >= 20e-3 - 5e-5 and ev[0][1] == pytest.approx(vis[0][1], abs=1e-4)
    assert ev[1] is None


def test_visible_errors_score_the_matched_ranges_against_the_visible_extent():
    dent = make_damage("dent", z_center=20e-3, angle_center=1.0, width=3e-3, height=4e-3,
                       depth=2e-4)
    truth = [dent.truth(RADIUS)]
    found = dataclasses.replace(truth[0], z_start=18.5e-3, z_end=21.2e-3)
    elsewhere = dataclasses.replace(truth[0], z_start=30e-3, z_end=31e-3)
    metrics = scan_metrics(np.zeros(4, bool), np.zeros(4, bool), [found, elsewhere], truth)
    case = evaluation.CaseResult("c", 1e-5, {d: metrics for d in evaluation.DETECTORS},
                                 {d: [found, elsewhere] for d in evaluation.DETECTORS}, truth,
                                 visible=[(18.4e-3, 21.6e-3)])
    errs = evaluation.visible_z_errors([case], "lstm")
    np.testing.assert_allclose(np.sort(errs), [0.1e-3, 0.4e-3], atol=1e-9)
    # A damage with no visible extent, or a case scored before the diagnostic, adds nothing.
    assert evaluation.visible_z_errors([dataclasses.replace(case, visible=[None])],
                                       "lstm").size == 0
    assert evaluation.visible_z_errors([dataclasses.replace(case, visible=[])],
                                       "lstm").size == 0


def test_evaluate_prints_both_detectors_and_the_diagnostic():
    text, raw = evaluation.evaluate(2, seed=0, thesis=False)
    assert "| slice F1 |" in text and "against the visible extent" in text
    assert "marking exactly the visible extents" in text
    assert "where the scan's points show it" in text
    assert set(raw["random"]) == set(evaluation.DETECTORS)
    (undamaged, damaged) = raw["cases"]
    assert not undamaged.truth and undamaged.visible == []
    assert len(damaged.visible) == len(damaged.truth) > 0
    for v, t in zip(damaged.visible, damaged.truth, strict=True):
        assert v is None or t.z_start <= v[0] <= v[1] <= t.z_end
    assert set(damaged.evidence) == set(evaluation.EVIDENCE_SIGMAS)
    for k, extents in damaged.evidence.items():
        assert len(extents) == len(damaged.truth)
        assert damaged.evidence_oracle[k].confusion["tp"] >= 0
        for e, t in zip(extents, damaged.truth, strict=True):
            # Slice faces: within a slice of the exact support.
            assert e is None or t.z_start - 5e-5 <= e[0] < e[1] <= t.z_end + 5e-5


def test_recall_beside_the_arm_error_counts_what_stands_out_of_both_errors():
    shallow = make_damage("dent", z_center=10e-3, angle_center=1.0, width=3e-3, height=3e-3,
                          depth=50e-6)
    deep = make_damage("dent", z_center=25e-3, angle_center=1.0, width=3e-3, height=3e-3,
                       depth=300e-6)
    truth = [shallow.truth(RADIUS, damage_id=0), deep.truth(RADIUS, damage_id=1)]
    # Only the deep one found: 50 um is 10 noise sigmas but under 4 x hypot(5, 20) = 82 um.
    metrics = scan_metrics(np.zeros(4, bool), np.zeros(4, bool), [truth[1]], truth)
    case = evaluation.CaseResult("c", 5e-6, {d: metrics for d in evaluation.DETECTORS},
                                 {d: [truth[1]] for d in evaluation.DETECTORS}, truth,
                                 registration_sigma=20e-6)
    text = evaluation.summary_table([case])
    noise_row = next(r for r in text.splitlines() if "deeper than 4 noise sigma" in r)
    both_row = next(r for r in text.splitlines() if "arm-registration sigma" in r)
    assert "| 50.0 % | 50.0 % | 100 % |" in noise_row
    assert "| 100.0 % | 100.0 % |" in both_row


def test_visible_slices_mark_what_the_visible_intervals_overlap():
    edges = np.arange(11) * 1e-3
    marked = evaluation.visible_slices(edges, [(2.5e-3, 4e-3), None, (8.9e-3, 9.1e-3)])
    assert np.flatnonzero(marked).tolist() == [2, 3, 8, 9]
    assert not evaluation.visible_slices(edges, []).any()


def test_paired_depth_scores_only_the_damages_both_detectors_found():
    dents = [make_damage("dent", z_center=z, angle_center=1.0, width=3e-3, height=3e-3,
                         depth=3e-4) for z in (10e-3, 25e-3)]
    truth = [d.truth(RADIUS, damage_id=i) for i, d in enumerate(dents)]
    shallow = dataclasses.replace(truth[1], max_depth=1e-4)  # 200 um off: outside tolerance
    found = {"lstm": [truth[0], shallow], "threshold": [truth[0]]}
    metrics = {d: scan_metrics(np.zeros(4, bool), np.zeros(4, bool), r, truth)
               for d, r in found.items()}
    case = evaluation.CaseResult("c", 1e-5, metrics, found, truth)
    assert evaluation._depth_rel_ok([case], "lstm") == 0.5
    assert evaluation._depth_rel_ok([case], "lstm", common=True) == 1.0
    assert evaluation._depth_rel_ok([case], "threshold", common=True) == 1.0
    text = evaluation.summary_table([case])
    assert "on the damages both detectors found: diagnostic | 100.0 % | 100.0 %" in text
    # The paired z errors: the exact boundaries of the one damage both found.
    assert evaluation._paired_z_errors([case], "lstm").tolist() == [0.0, 0.0]
    assert "z boundary error median, mm, on the damages both detectors found" in text


@pytest.mark.parametrize(("scan_input", "register", "stamps"), [
    ("stamped", True, True), ("unstamped", True, False), ("unregistered", False, True)])
def test_the_suite_can_be_scored_as_point_files_or_unregistered(monkeypatch, scan_input,
                                                                 register, stamps):
    seen = []
    real = evaluation.detect_simulated

    def spy(sim, params, stamps=True):
        seen.append((params.register_passes, stamps))
        return real(sim, params, stamps)

    monkeypatch.setattr(evaluation, "detect_simulated", spy)
    evaluation.random_suite(1, seed=0, scan_input=scan_input)
    assert seen == [(register, stamps)]


def test_an_unknown_scan_input_is_refused():
    with pytest.raises(ValueError, match="scan_input must be one of"):
        evaluation.random_suite(1, seed=0, scan_input="bagged")
