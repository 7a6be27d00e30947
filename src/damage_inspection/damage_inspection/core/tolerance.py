"""Acceptance limits of a part and the verdict they give a report (ROS-free).

A :class:`Tolerance` holds the part's default limits and, optionally, zones (a z interval and an
angular interval of the part frame) with limits of their own: a bearing seat tighter than the
rest of a shaft, say. A range is judged by the strictest limit among the zones it overlaps, or
by the default where it overlaps none: damage that reaches into a tight zone must meet that
zone's limit. Limits are per kind (material missing: ``dent``; in excess: ``bump``) with a
minimum area below which a range is within tolerance whatever its depth.

Units are SI here (metres, square metres, radians); the YAML file of
:func:`load_tolerance_yaml` is in millimetres and degrees, like REPORT.json.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from damage_inspection.core.report import DENT, DamageRange, DamageReportData

__all__ = [
    "EXIT_FAIL",
    "EXIT_NOT_INSPECTED",
    "EXIT_PASS",
    "Tolerance",
    "ToleranceZone",
    "detection_exit_status",
    "load_tolerance_yaml",
    "verdict",
    "verdict_exit_status",
]

#: Exit status of ``detect``: the part passes (no damage, or all within tolerance), fails
#: (damage found, or out of tolerance with a tolerance), or could not be inspected (no part,
#: or an incomplete scan with nothing found in what came). 2 is a usage or input error.
EXIT_PASS, EXIT_FAIL, EXIT_NOT_INSPECTED = 0, 1, 3

_MM = 1e3
_TWO_PI = 2.0 * math.pi


def _check_limit(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise ValueError(f"tolerance {name} must be a finite number >= 0, got {value}")


@dataclass(frozen=True)
class ToleranceZone:
    """A region of the part with limits of its own (None: the part's default limit).

    ``z_start``/``z_end`` in metres along the axis from the part's z = 0 end;
    ``angle_start``/``angle_end`` in radians counter-clockwise from the part's x axis, the
    interval running from start to end (it may wrap through 0); the whole circumference by
    default.
    """

    name: str
    z_start: float
    z_end: float
    angle_start: float = 0.0
    angle_end: float = _TWO_PI
    dent: float | None = None
    bump: float | None = None
    min_area: float | None = None

    def validate(self) -> None:
        """Raise ValueError naming what is impossible about the zone."""
        if not (math.isfinite(self.z_start) and math.isfinite(self.z_end)
                and self.z_start < self.z_end):  # fmt: skip
            raise ValueError(f"tolerance zone {self.name!r}: z interval must be two finite "
                             f"numbers, start < end, got {self.z_start}, {self.z_end}")
        for value in (self.angle_start, self.angle_end):
            if not (math.isfinite(value) and 0.0 <= value <= _TWO_PI):
                raise ValueError(f"tolerance zone {self.name!r}: angles must lie in 0-360 deg")
        for name in ("dent", "bump", "min_area"):
            _check_limit(f"zone {self.name!r} {name}", getattr(self, name))

    def overlaps(self, rng: DamageRange) -> bool:
        """Whether a range's z and angular extents meet the zone's."""
        if rng.z_end < self.z_start or rng.z_start > self.z_end:
            return False
        return any(a0 <= b1 and b0 <= a1
                   for a0, a1 in _angle_spans(rng.angle_start, rng.angle_end)
                   for b0, b1 in _angle_spans(self.angle_start, self.angle_end))  # fmt: skip


def _angle_spans(start: float, end: float) -> list[tuple[float, float]]:
    """An angular interval from ``start`` to ``end`` (radians, counter-clockwise) as one or two
    spans inside [0, 2 pi]; a whole turn or more is the whole circle."""
    if end - start >= _TWO_PI:
        return [(0.0, _TWO_PI)]
    start, end = start % _TWO_PI, end % _TWO_PI
    if end == 0.0 and start > 0.0:
        end = _TWO_PI
    if end >= start:
        return [(start, end)]
    return [(start, _TWO_PI), (0.0, end)]


@dataclass(frozen=True)
class Tolerance:
    """Acceptance limits of a part, metres and square metres.

    A range is out of tolerance when its deepest point exceeds the limit of its kind and its
    area is at least the minimum area, both taken from the strictest zone it overlaps (the
    default limits where it overlaps none).
    """

    dent: float
    bump: float
    min_area: float = 0.0
    zones: tuple[ToleranceZone, ...] = field(default_factory=tuple)

    def validate(self) -> None:
        """Raise ValueError naming an impossible limit or zone."""
        for name in ("dent", "bump", "min_area"):
            _check_limit(name, getattr(self, name))
        names = [zone.name for zone in self.zones]
        if len(set(names)) != len(names):
            raise ValueError(f"tolerance zones must have distinct names, got {names}")
        for zone in self.zones:
            zone.validate()

    def limits_for(self, rng: DamageRange) -> tuple[str, float, float]:
        """(zone name or ``"default"``, depth limit, minimum area) that judge ``rng``."""
        kind = "dent" if rng.kind == DENT else "bump"
        candidates = [(zone.name,
                       getattr(self, kind) if getattr(zone, kind) is None else getattr(zone, kind),
                       self.min_area if zone.min_area is None else zone.min_area)
                      for zone in self.zones if zone.overlaps(rng)]  # fmt: skip
        if not candidates:
            return "default", getattr(self, kind), self.min_area
        # Strictest first: the smallest depth limit, then the smallest minimum area.
        return min(candidates, key=lambda c: (c[1], c[2]))


def _r(value: float, digits: int = 6) -> float:
    return round(float(value), digits)


def verdict(report: DamageReportData, tolerance: Tolerance) -> dict[str, Any]:
    """The part's verdict against ``tolerance``, for REPORT.json's ``verdict`` key.

    ``part`` is ``"pass"``, ``"fail"`` (a range out of tolerance) or ``"not inspected"`` (no
    part found, or the scan incomplete: what is missing may hold damage); ``out_of_tolerance``
    lists the ids of the ranges beyond their limits; ``ranges`` gives each range's zone, limit
    and verdict; ``zones`` the zones as given (mm, degrees).
    """
    tolerance.validate()
    judged = []
    for rng in report.ranges:
        zone, limit, min_area = tolerance.limits_for(rng)
        inside = not (rng.max_depth > limit and rng.area >= min_area)
        judged.append({"id": rng.id, "zone": zone, "limit_mm": _r(limit * _MM),
                       "min_area_mm2": _r(min_area * _MM * _MM), "in_tolerance": inside})
    out = [j["id"] for j in judged if not j["in_tolerance"]]
    inspected = report.part.radius > 0 and report.slice_count > 0
    part = "fail" if out else ("pass" if inspected and report.complete else "not inspected")
    return {
        "part": part,
        "out_of_tolerance": out,
        "tolerance_mm": {"dent": _r(tolerance.dent * _MM), "bump": _r(tolerance.bump * _MM)},
        "min_area_mm2": _r(tolerance.min_area * _MM * _MM),
        "ranges": judged,
        "zones": [_zone_to_json(zone) for zone in tolerance.zones],
    }


def _zone_to_json(zone: ToleranceZone) -> dict[str, Any]:
    out: dict[str, Any] = {
        "name": zone.name,
        "z_mm": [_r(zone.z_start * _MM), _r(zone.z_end * _MM)],
        "angle_deg": [_r(math.degrees(zone.angle_start), 4), _r(math.degrees(zone.angle_end), 4)],
    }
    for name in ("dent", "bump"):
        if getattr(zone, name) is not None:
            out[f"{name}_mm"] = _r(getattr(zone, name) * _MM)
    if zone.min_area is not None:
        out["min_area_mm2"] = _r(zone.min_area * _MM * _MM)
    return out


def verdict_exit_status(part_verdict: str) -> int:
    """The exit status of a part verdict (:data:`EXIT_PASS` ...)."""
    return {"pass": EXIT_PASS, "fail": EXIT_FAIL}.get(part_verdict, EXIT_NOT_INSPECTED)


def detection_exit_status(report: DamageReportData) -> int:
    """The exit status of a report without a tolerance: damage found (:data:`EXIT_FAIL`),
    none on a complete scan of a found part (:data:`EXIT_PASS`), else not inspected."""
    if report.ranges:
        return EXIT_FAIL
    inspected = report.part.radius > 0 and report.slice_count > 0 and report.complete
    return EXIT_PASS if inspected else EXIT_NOT_INSPECTED


_TOP_KEYS = {"dent_mm", "bump_mm", "tolerance_mm", "min_area_mm2", "zones"}
_ZONE_KEYS = {"name", "z_mm", "angle_deg", "dent_mm", "bump_mm", "tolerance_mm", "min_area_mm2"}


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where} must be a number, got {value!r}")
    return float(value)


def _pair(where: str, value: Any) -> tuple[float, float]:
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise ValueError(f"{where} must be a list of two numbers, got {value!r}")
    return _number(where, value[0]), _number(where, value[1])


def _limits(where: str, entry: dict[str, Any]) -> dict[str, float | None]:
    both = entry.get("tolerance_mm")
    dent, bump = entry.get("dent_mm", both), entry.get("bump_mm", both)
    area = entry.get("min_area_mm2")
    return {
        "dent": None if dent is None else _number(f"{where} dent_mm", dent) / _MM,
        "bump": None if bump is None else _number(f"{where} bump_mm", bump) / _MM,
        "min_area": None if area is None else _number(f"{where} min_area_mm2", area) / _MM**2,
    }


def tolerance_from_mapping(data: Any, where: str = "tolerance") -> Tolerance:
    """A :class:`Tolerance` from the parsed YAML (see :func:`load_tolerance_yaml`)."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping of limits, got {type(data).__name__}")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(_TOP_KEYS)})")
    top = _limits(where, data)
    if top["dent"] is None or top["bump"] is None:
        raise ValueError(f"{where}: give tolerance_mm, or both dent_mm and bump_mm")
    zones = []
    raw_zones = data.get("zones") or []
    if not isinstance(raw_zones, list):
        raise ValueError(f"{where}: zones must be a list")
    for k, entry in enumerate(raw_zones):
        label = f"{where} zone {k}"
        if not isinstance(entry, dict):
            raise ValueError(f"{label}: expected a mapping, got {entry!r}")
        unknown = set(entry) - _ZONE_KEYS
        if unknown:
            raise ValueError(f"{label}: unknown keys {sorted(unknown)} "
                             f"(known: {sorted(_ZONE_KEYS)})")  # fmt: skip
        if "z_mm" not in entry:
            raise ValueError(f"{label}: z_mm [start, end] is required")
        z0, z1 = _pair(f"{label} z_mm", entry["z_mm"])
        a0, a1 = _pair(f"{label} angle_deg", entry.get("angle_deg", [0.0, 360.0]))
        limits = _limits(label, entry)
        zones.append(ToleranceZone(name=str(entry.get("name", f"zone {k}")), z_start=z0 / _MM,
                                   z_end=z1 / _MM, angle_start=math.radians(a0),
                                   angle_end=math.radians(a1), **limits))  # fmt: skip
    tol = Tolerance(dent=float(top["dent"]), bump=float(top["bump"]),
                    min_area=float(top["min_area"] or 0.0), zones=tuple(zones))  # fmt: skip
    try:
        tol.validate()
    except ValueError as exc:
        raise ValueError(f"{where}: {exc} (SI units: metres, square metres)") from None
    return tol


def load_tolerance_yaml(path: str | Path) -> Tolerance:
    """Read a tolerance file (millimetres, square millimetres, degrees)::

        tolerance_mm: 0.1          # or dent_mm and bump_mm, each kind its own limit
        min_area_mm2: 0.0          # smaller ranges pass whatever their depth
        zones:                     # optional; a range is judged by the strictest zone it meets
          - name: bearing seat
            z_mm: [2.0, 8.0]       # along the axis from the part's z = 0 end
            angle_deg: [0, 360]    # counter-clockwise from the part's x axis; may wrap
            dent_mm: 0.02          # limits a zone leaves out are the part's
            bump_mm: 0.01

    Raises ValueError naming the file and the problem.
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the tolerance file ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not YAML ({str(exc).splitlines()[0]})") from None
    return tolerance_from_mapping(data, where=str(path))
