"""The classifier's training domain, read from a model card, and the warning outside it."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.detect.classifier import DEFAULT_MODEL
from damage_inspection.detect.domain import (
    TrainingDomain,
    domain_from_card,
    domain_warnings,
    training_domain,
)
from tests.synthetic_maps import map_from_residual

MEASURED = {"scans": 70, "noise_sigma_m": [1e-6, 3.5e-5], "radius_m": [5e-3, 6e-2],
            "density_per_m2": [6e6, 1.5e8]}


def _map(noise: float, radius: float, points_per_bin: float):
    m = map_from_residual(np.random.default_rng(0).normal(0, noise, (200, 360)), noise)
    m.radius = radius
    m.noise_sigma = noise
    m.n_points = int(points_per_bin * m.deviation.size)
    return m


def test_the_measured_domain_of_a_card_is_read_first() -> None:
    card = {"measured_domain": MEASURED,
            "data": {"spec": {"noise_sigma": [5e-6, 5e-5], "radius": [5e-3, 6e-2],
                              "length": [1e-2, 1e-1], "target_points": [1e5, 3e5]}}}
    assert domain_from_card(card) == TrainingDomain((1e-6, 3.5e-5), (5e-3, 6e-2), (6e6, 1.5e8))
    # Without it, the generator's ranges: the union of the specs, an ensemble's members' too.
    del card["measured_domain"]
    ensemble = {"members": [{"card": card}, {"card": {"data": {"low_noise_spec": {
        "noise_sigma": [5e-7, 5e-6], "radius": [5e-3, 6e-2], "length": [1e-2, 1e-1],
        "target_points": [1e5, 3e5]}}}}]}
    domain = domain_from_card(ensemble)
    assert domain.noise_sigma == (5e-7, 5e-5) and domain.radius == (5e-3, 6e-2)
    lo, hi = domain.density
    assert lo == pytest.approx(1e5 / (2 * math.pi * 6e-2 * 1e-1))
    assert hi == pytest.approx(3e5 / (2 * math.pi * 5e-3 * 1e-2))
    assert domain_from_card({"name": "x"}) is None
    assert domain_from_card({"measured_domain": {"scans": 3}}) is None


def test_a_scan_outside_the_domain_is_said_so_figure_by_figure() -> None:
    domain = domain_from_card({"measured_domain": MEASURED})
    # R 12.5 mm, 200 slices of 0.05 mm: 7.85e-4 m^2 of surface; half a point a bin (36,000
    # points) is 4.6e7 points / m^2.
    inside = _map(1e-5, 0.0125, 0.5)
    assert domain_warnings(inside, domain) == []
    (noisy,) = domain_warnings(_map(5e-5, 0.0125, 0.5), domain)
    assert "noise 50 um per point (trained on 1-35)" in noisy
    assert "radius" not in noisy and "density" not in noisy
    (both,) = domain_warnings(_map(1e-5, 0.1, 200.0), domain)
    assert "radius 100 mm (trained on 5-60)" in both and "point density" in both
    (unknown,) = domain_warnings(inside, None)
    assert "records no training domain" in unknown


def test_the_shipped_card_records_its_measured_domain() -> None:
    domain = training_domain(DEFAULT_MODEL)
    card = json.loads(DEFAULT_MODEL.with_suffix(".json").read_text())
    assert card["measured_domain"]["scans"] >= 50
    lo, hi = domain.noise_sigma
    assert 0 < lo < 5e-6 < 2e-5 < hi < 1e-4


def test_detect_warns_on_a_model_without_a_card(tmp_path: Path) -> None:
    from damage_inspection.cli.detect_file import detect_input
    from damage_inspection.pipeline import DetectParams

    bag = Path(__file__).resolve().parent.parent / "bags" / "validation_part.mcap"
    shipped = detect_input(bag, DetectParams(detector="lstm")).report
    assert not any("training domain" in w for w in shipped.warnings)
    bare = shutil.copy(DEFAULT_MODEL, tmp_path / "bare.pt")  # the weights, no card beside
    report = detect_input(bag, DetectParams(detector="lstm", model_path=str(bare))).report
    assert any("records no training domain" in w for w in report.warnings)
    assert len(report.ranges) == len(shipped.ranges)
