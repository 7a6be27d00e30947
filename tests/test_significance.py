"""Tests for significance: the evidence test that every reported range must pass."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import ndimage

from damage_inspection.core import report
from damage_inspection.detect import significance as sg
from damage_inspection.detect.ranges import RangeOptions, extract_ranges
from damage_inspection.pipeline import DetectParams, map_ranges
from tests.synthetic_maps import map_from_residual

SHAPE = (400, 720)  # 20 mm x 360 deg at 0.05 mm and 0.5 deg, R 12.5 mm


def _noise(sigma: float, seed: int, corr_bins: float = 0.0) -> np.ndarray:
    """Gaussian noise of std ``sigma``, smoothed over ``corr_bins`` bins (then rescaled)."""
    field = np.random.default_rng(seed).normal(0.0, 1.0, SHAPE)
    if corr_bins:
        field = ndimage.gaussian_filter(field, corr_bins, mode=("nearest", "wrap"))
        field /= field.std()
    return (sigma * field).astype(np.float32)


def _dent(depth: float, z0: int = 200, a0: int = 300, half_z: int = 20, half_a: int = 12
          ) -> np.ndarray:
    """An elliptic dent of ``depth`` metres (negative deviation) on the map's grid."""
    zz, aa = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    u = 1.0 - ((zz - z0) / half_z) ** 2 - ((aa - a0) / half_a) ** 2
    return (-depth * np.sqrt(np.clip(u, 0.0, None))).astype(np.float32)


def _everything_damaged(dmap) -> list[report.DamageRange]:
    """Every region the range stage finds when the classifier calls every slice damaged."""
    return extract_ranges(dmap, np.ones(dmap.n_slices))


def _kept(dmap, ranges, **kw):
    return [ev for ev in sg.fdr_keep(sg.range_evidence(dmap, ranges), **kw) if ev.kept]


@pytest.mark.parametrize("seed", range(6))
def test_white_noise_gives_no_range_although_regions_are_found(seed):
    dmap = map_from_residual(_noise(20e-6, seed), 20e-6)
    ranges = _everything_damaged(dmap)
    assert _kept(dmap, ranges) == []


@pytest.mark.parametrize("seed", range(4))
def test_correlated_noise_gives_no_range(seed):
    """Noise correlated over a few bins (a scanner's line profile) makes regions of the size
    of damage; the null from the map itself knows their size."""
    dmap = map_from_residual(_noise(20e-6, 100 + seed, corr_bins=3.0), 20e-6)
    ranges = _everything_damaged(dmap)
    assert len(ranges) >= 1  # the region finder alone would report these
    assert _kept(dmap, ranges) == []


@pytest.mark.parametrize("sigma", [5e-6, 50e-6])
def test_same_answer_at_any_noise_level(sigma):
    """A dent 8 noise sigmas deep is kept at 5 um and at 50 um; one 1 sigma deep is not."""
    for depth_sigmas, expected in ((8.0, 1), (1.0, 0)):
        res = _noise(sigma, 7) + _dent(depth_sigmas * sigma)
        dmap = map_from_residual(res, sigma)
        ranges = _everything_damaged(dmap)
        kept = _kept(dmap, ranges)
        assert len(kept) == expected, (sigma, depth_sigmas, kept)


def test_a_real_dent_is_beyond_doubt():
    dmap = map_from_residual(_noise(20e-6, 3) + _dent(150e-6), 20e-6)
    ranges = _everything_damaged(dmap)
    evidence = sg.fdr_keep(sg.range_evidence(dmap, ranges))
    best = max(evidence, key=lambda ev: ev.z)
    assert best.kept and best.p_value < 1e-12 and best.z > 20
    assert 80e-6 < best.effect < 200e-6


def test_a_large_offset_is_kept_on_a_registered_map_only():
    """An area sunk by 25 um (where a pass the arm put off is alone): statistically clear, but
    on a map whose passes were not registered it is what the arm's offsets make."""
    res = _noise(5e-6, 11)
    res[150:210, 100:160] -= 25e-6
    dmap = map_from_residual(res, 5e-6)
    ranges = [report.DamageRange(kind=report.DENT, z_start=150 * 5e-5, z_end=210 * 5e-5,
                                 angle_start=math.radians(50.0), angle_end=math.radians(80.0),
                                 slice_start=150, slice_end=209)]
    assert _kept(dmap, ranges)
    assert not _kept(dmap, ranges, min_effect=sg.UNREGISTERED_MIN_EFFECT)


def test_noise_free_map_keeps_a_flat():
    """The thesis's exact ordered grid: no noise at all, so the null's scale is zero; a flat
    is still beyond doubt (the scale floor), and nothing else is found."""
    res = np.zeros(SHAPE, np.float32)
    res[150:170, 200:260] = -100e-6
    dmap = map_from_residual(res, 0.0)
    ranges = extract_ranges(dmap, np.ones(dmap.n_slices), options=RangeOptions(tolerance=20e-6))
    kept = _kept(dmap, ranges)
    assert len(kept) == 1 and math.isfinite(kept[0].z)


def test_a_range_over_a_few_points_is_not_claimed():
    """A deep bin or two is no evidence of a damage: too few points to test."""
    res = _noise(10e-6, 5)
    res[200, 300:302] = -400e-6
    dmap = map_from_residual(res, 10e-6)
    rng = report.DamageRange(kind=report.DENT, z_start=200 * 5e-5, z_end=201 * 5e-5,
                             angle_start=math.radians(150.0), angle_end=math.radians(151.0),
                             slice_start=200, slice_end=200)
    (ev,) = sg.fdr_keep(sg.range_evidence(dmap, [rng]))
    assert not ev.kept and "too few" in ev.reason


def test_empty_cells_are_no_evidence():
    """A range over bins that hold no points is not claimed, whatever the classifier says."""
    res = _noise(10e-6, 6)
    res[180:220, 280:320] = np.nan
    dmap = map_from_residual(res, 10e-6)
    rng = report.DamageRange(kind=report.DENT, z_start=180 * 5e-5, z_end=220 * 5e-5,
                             angle_start=math.radians(140.0), angle_end=math.radians(160.0),
                             slice_start=180, slice_end=219)
    (ev,) = sg.fdr_keep(sg.range_evidence(dmap, [rng]))
    assert not ev.kept


def test_benjamini_hochberg_step_up():
    def ev(p):
        return sg.RangeEvidence(z=10.0, p_value=p, n_points=100, n_bins=50, null_scale=1e-6,
                                search_boxes=10, effect=1e-4)

    ps = [0.2, 0.008, 0.041, 0.001, 0.039]
    kept = [e.kept for e in sg.fdr_keep([ev(p) for p in ps], alpha=0.05)]
    # thresholds 0.01, 0.02, 0.03, 0.04, 0.05 for the sorted 0.001, 0.008, 0.039, 0.041, 0.2
    assert kept == [False, True, False, True, False]
    with pytest.raises(ValueError, match="alpha"):
        sg.fdr_keep([], alpha=0.0)
    with pytest.raises(ValueError, match="min_effect"):
        sg.fdr_keep([], min_effect=-1.0)


def test_pipeline_counts_what_it_leaves_out_and_caps_confidence():
    res = _noise(20e-6, 9, corr_bins=3.0) + _dent(200e-6)
    dmap = map_from_residual(res, 20e-6)
    dmap.passes_registered = True
    params = DetectParams()
    warnings: list[str] = []
    gated = map_ranges(dmap, np.ones(dmap.n_slices), params, warnings)
    everything = map_ranges(dmap, np.ones(dmap.n_slices), params.with_(evidence_gate=False))
    assert len(gated) == 1 and len(everything) > 1
    assert [r.id for r in gated] == [0]
    assert gated[0].kind == report.DENT and 0.9 < gated[0].confidence <= 1.0
    note = [w for w in warnings if "candidate ranges not reported" in w]
    assert note and note[0].startswith(f"{len(everything) - 1} of {len(everything)}")


def test_detect_params_check_the_evidence_level():
    with pytest.raises(ValueError, match="evidence_alpha"):
        DetectParams(evidence_alpha=0.0).validate()
    with pytest.raises(ValueError, match="evidence_alpha"):
        DetectParams(evidence_alpha=0.7).validate()
    DetectParams(evidence_alpha=0.05).validate()


def test_same_seed_same_evidence():
    dmap = map_from_residual(_noise(20e-6, 4) + _dent(60e-6), 20e-6)
    ranges = _everything_damaged(dmap)
    a = sg.range_evidence(dmap, ranges, seed=3)
    b = sg.range_evidence(dmap, ranges, seed=3)
    assert [dataclasses.astuple(x) for x in a] == [dataclasses.astuple(x) for x in b]


def test_a_large_damage_does_not_hide_itself_or_another():
    """Two deep gouges, each over a tenth of the map: neither raises the other's null, nor
    its own (the null leaves out the boxes that meet the range tested)."""
    res = _noise(20e-6, 12, corr_bins=1.5)
    res[40:200, 100:260] -= 800e-6
    res[240:380, 450:600] -= 600e-6
    dmap = map_from_residual(res, 20e-6)
    ranges = _everything_damaged(dmap)
    kept = _kept(dmap, ranges)
    assert len(kept) >= 2 and all(ev.effect > 300e-6 for ev in kept)


def test_a_sparse_scan_keeps_a_deep_narrow_gouge():
    """One slice in eight measured (lines 0.4 mm apart): a 900 um gouge crossed by a few lines
    is claimed on the points that show it."""
    res = _noise(30e-6, 13)
    res[np.arange(SHAPE[0]) % 8 != 0] = np.nan
    res[100:140, 300:306] -= 900e-6
    dmap = map_from_residual(res, 30e-6)
    rng = report.DamageRange(kind=report.DENT, z_start=100 * 5e-5, z_end=140 * 5e-5,
                             angle_start=math.radians(150.0), angle_end=math.radians(153.0),
                             slice_start=100, slice_end=139)
    (ev,) = sg.fdr_keep(sg.range_evidence(dmap, [rng]))
    assert ev.kept and ev.n_points >= sg.MIN_POINTS, ev
