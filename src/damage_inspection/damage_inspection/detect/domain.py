"""Whether a scan lies inside the domain the slice classifier was trained on (ROS-free).

The model card beside a weights file (``slice_lstm.json`` for ``slice_lstm.pt``) records the
domain of its training scans as the pipeline measured their maps (``measured_domain``, written
by ``damage-inspect domain``: :func:`training.measured_domain`). A scan is compared with it on
what the classifier's inputs depend on and the map measures: the per-point noise, the radius
(the arc of a map bin) and the point density on the surface. A card without it is read for the
generator's ranges (``data.spec``, ``data.low_noise_spec``, an ensemble's members'), which are
not measured the same way (the map's pooled noise reads below the generator's sigma). Outside,
the slice labels are an extrapolation: the report says so, naming each figure and the range it
was trained on. Nothing else changes: every range still has to pass the evidence test
(:mod:`significance`), which does not depend on the model. (On simulated scans from settings
training never used, letting the threshold detector veto the LSTM's ranges lost one true range
in nine and adding its ranges added none: ``benchmarks/bench_trust.py``'s held-out set.)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from damage_inspection.detect.slicing import DeviationMap

__all__ = ["TrainingDomain", "domain_warnings", "training_domain"]


@dataclass(frozen=True)
class TrainingDomain:
    """Ranges (lo, hi) of the training scans, SI units.

    Attributes
    ----------
    noise_sigma : per-point noise, metres
    radius : part radius, metres
    density : points per square metre of lateral surface, from the point counts, radii and
        lengths drawn (the extremes: most points on the smallest part, fewest on the largest)
    """

    noise_sigma: tuple[float, float]
    radius: tuple[float, float]
    density: tuple[float, float]


def _union(ranges: list[tuple[float, float]]) -> tuple[float, float]:
    return min(r[0] for r in ranges), max(r[1] for r in ranges)


def _specs(card: dict) -> list[dict]:
    """Every training-data spec in a card (an ensemble's members' included)."""
    out = []
    for key in ("spec", "low_noise_spec"):
        spec = card.get("data", {}).get(key)
        if isinstance(spec, dict):
            out.append(spec)
    for member in card.get("members", []):
        if isinstance(member, dict) and isinstance(member.get("card"), dict):
            out += _specs(member["card"])
    return out


def domain_from_card(card: dict) -> TrainingDomain | None:
    """The training domain a model card records; None when it records none."""
    measured = card.get("measured_domain")
    if isinstance(measured, dict):
        try:
            return TrainingDomain(
                noise_sigma=tuple(map(float, measured["noise_sigma_m"])),
                radius=tuple(map(float, measured["radius_m"])),
                density=tuple(map(float, measured["density_per_m2"])))
        except (KeyError, TypeError, ValueError):
            return None
    try:
        specs = _specs(card)
        if not specs:
            return None
        noise = _union([tuple(map(float, s["noise_sigma"])) for s in specs])
        radius = _union([tuple(map(float, s["radius"])) for s in specs])
        length = _union([tuple(map(float, s["length"])) for s in specs])
        points = _union([tuple(map(float, s["target_points"])) for s in specs])
    except (KeyError, TypeError, ValueError):
        return None
    density = (points[0] / (2 * math.pi * radius[1] * length[1]),
               points[1] / (2 * math.pi * radius[0] * length[0]))
    return TrainingDomain(noise_sigma=noise, radius=radius, density=density)


@lru_cache(maxsize=8)
def _domain_of(card_path: str, mtime_ns: int) -> TrainingDomain | None:
    try:
        card = json.loads(Path(card_path).read_text())
    except (OSError, ValueError):
        return None
    return domain_from_card(card) if isinstance(card, dict) else None


def training_domain(model_path: str | Path) -> TrainingDomain | None:
    """The training domain recorded in the card beside ``model_path`` (``.json`` for ``.pt``);
    None when there is no readable card or it records no domain."""
    card = Path(model_path).with_suffix(".json")
    try:
        mtime = card.stat().st_mtime_ns
    except OSError:
        return None
    return _domain_of(str(card.resolve()), mtime)


def domain_warnings(dmap: DeviationMap, domain: TrainingDomain | None) -> list[str]:
    """What of ``dmap``'s scan lies outside ``domain``, one warning naming every figure."""
    if domain is None:
        return ["the LSTM's model card records no training domain: whether this scan lies "
                "inside it was not checked"]
    outside = []
    figures = [
        ("noise", dmap.noise_sigma, domain.noise_sigma, 1e6, "um per point"),
        ("radius", dmap.radius, domain.radius, 1e3, "mm"),
        ("point density", dmap.surface_density, domain.density, 1e-6, "points/mm2"),
    ]
    for name, value, (lo, hi), scale, unit in figures:
        if math.isfinite(value) and not lo <= value <= hi:
            outside.append(f"{name} {value * scale:.3g} {unit} (trained on "
                           f"{lo * scale:.3g}-{hi * scale:.3g})")
    if not outside:
        return []
    return ["scan outside the LSTM's training domain: " + ", ".join(outside) + "; its slice "
            "labels are an extrapolation here (every range still passes the evidence test)"]
