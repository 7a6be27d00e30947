"""Rescan requests: where a second sweep would make the report surer, and how to make it.

Two kinds of region ask for one (:func:`rescan_requests`):

- ``unseen``: surface the scan did not see (bins of the deviation map left NaN: no point and no
  measured neighbour within the map's gap limit), of at least :data:`MIN_UNSEEN_AREA`; a damage
  there cannot have been found.
- ``low_confidence``: a reported range whose confidence is below :data:`LOW_CONFIDENCE` (the
  classifier unsure, or the evidence test's cap on a range the points barely show), padded by
  :data:`PAD` around it.

Each request names its region in the part frame (z interval, angle interval wrapping through 0
as a range's does) and the sweep that covers it: the scanner looking along
``-view_direction`` (``view_direction`` is the outward normal of the surface at the region's
middle angle, in the measurement frame) while moving along ``sweep_direction`` (the part's
axis, measurement frame), the laser line across the axis, from ``z_start`` to ``z_end``. A
region all the way round (the band by the table a part stands on) has no one side to look
from: its sweep runs around the axis (``sweep`` says which), and it has no view direction. A
second scan made so, of the same part in the same measurement frame, is merged with the first
by ``damage-inspect detect FIRST SECOND`` (its points join the first scan's as further passes).
Metres and radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from damage_inspection.core.report import DamageRange, PartEstimate
from damage_inspection.detect.ranges import circular_interval, true_runs
from damage_inspection.detect.slicing import DeviationMap
from damage_inspection.detect.threshold_detector import label_wrapped
from damage_inspection.geometry.frames import PartFrame

#: Unseen surface smaller than this (m^2: 1 mm^2) is not worth a sweep of its own.
MIN_UNSEEN_AREA = 1e-6
#: A range below this confidence asks for a closer look.
LOW_CONFIDENCE = 0.7
#: A slice with at least this share of its bins unseen is part of a band unseen all round.
BAND_SHARE = 0.9
#: Margin around a low-confidence range's box, metres (z) and metres of arc.
PAD = 5e-4
#: Requests at most (the largest first): a report names where to look, not every hole.
MAX_REQUESTS = 16

UNSEEN = "unseen"
LOW_CONFIDENCE_RANGE = "low_confidence"


@dataclass
class RescanRequest:
    """One region to scan again, and the sweep that covers it.

    Attributes
    ----------
    reason : str
        ``"unseen"`` or ``"low_confidence"``.
    z_start, z_end : float
        Axial interval, metres from the part-frame origin.
    angle_start, angle_end : float
        Angular interval, radians (wrapping through 0 when ``angle_end < angle_start``; 0 to
        2 pi all the way round).
    area : float
        Unseen area (``unseen``) or the padded box's area on the nominal surface, m^2.
    range_id : int
        The range a ``low_confidence`` request is about; -1 for ``unseen``.
    sweep : str
        ``"along the axis"`` or ``"around the axis"`` (a region all the way round).
    view_direction : (3,) float or None
        Outward surface normal at the region's middle angle, measurement frame: the scanner
        looks along its opposite; None all the way round.
    sweep_direction : (3,) float or None
        The part's axis, measurement frame: the sweep runs along it from ``z_start`` to
        ``z_end``; None all the way round.
    """

    reason: str
    z_start: float
    z_end: float
    angle_start: float
    angle_end: float
    area: float
    range_id: int
    sweep: str
    view_direction: np.ndarray | None
    sweep_direction: np.ndarray | None

    def to_json(self) -> dict:
        """REPORT.json's entry: mm, degrees, unit vectors."""
        return {
            "reason": self.reason, "range_id": int(self.range_id),
            "z_start_mm": round(self.z_start * 1e3, 4), "z_end_mm": round(self.z_end * 1e3, 4),
            "angle_start_deg": round(math.degrees(self.angle_start), 3),
            "angle_end_deg": round(math.degrees(self.angle_end), 3),
            "area_mm2": round(self.area * 1e6, 4), "sweep": self.sweep,
            "view_direction": _unit_json(self.view_direction),
            "sweep_direction": _unit_json(self.sweep_direction),
        }


    @classmethod
    def from_json(cls, data: dict) -> RescanRequest:
        """Inverse of :meth:`to_json` (to the precision it writes)."""
        def unit(v: list[float] | None) -> np.ndarray | None:
            return None if v is None else np.asarray(v, dtype=np.float64)

        return cls(data["reason"], data["z_start_mm"] * 1e-3, data["z_end_mm"] * 1e-3,
                   math.radians(data["angle_start_deg"]), math.radians(data["angle_end_deg"]),
                   data["area_mm2"] * 1e-6, int(data["range_id"]), data["sweep"],
                   unit(data["view_direction"]), unit(data["sweep_direction"]))


def _unit_json(v: np.ndarray | None) -> list[float] | None:
    return None if v is None else [round(float(x), 6) for x in v]


def rescan_requests(dmap: DeviationMap, ranges: list[DamageRange], part: PartEstimate
                    ) -> list[RescanRequest]:
    """The regions of one scan worth scanning again (module docstring), the largest first:
    unseen surface, then the ranges the report is least sure of."""
    if not dmap or part.radius <= 0:
        return []
    frame = PartFrame(np.asarray(part.axis_origin, float), np.asarray(part.axis_direction, float))
    out = _unseen(dmap, frame)
    out.sort(key=lambda r: -r.area)
    for rng in ranges:
        if rng.confidence < LOW_CONFIDENCE:
            out.append(_around(rng, dmap, frame))
    return out[:MAX_REQUESTS]


def _view(frame: PartFrame, angle: float) -> np.ndarray:
    e1, e2 = frame.basis
    return math.cos(angle) * e1 + math.sin(angle) * e2


def _request(reason: str, z0: float, z1: float, a0: float, a1: float, area: float,
             range_id: int, frame: PartFrame) -> RescanRequest:
    if a1 - a0 >= 2.0 * math.pi - 1e-12:
        return RescanRequest(reason, z0, z1, a0, a1, area, range_id, "around the axis", None,
                             None)
    mid = (a0 + 0.5 * ((a1 - a0) % (2.0 * math.pi))) % (2.0 * math.pi)
    return RescanRequest(reason, z0, z1, a0, a1, area, range_id, "along the axis",
                         _view(frame, mid), frame.axis.copy())


def _unseen(dmap: DeviationMap, frame: PartFrame) -> list[RescanRequest]:
    """Bands unseen all the way round (by the table, past a sweep's end), then the connected
    unseen regions of the rest (8-connected, wrapping through angle 0): a sector a sweep
    missed asks for a sweep along the axis from its side, not around the whole part."""
    hole = ~np.isfinite(dmap.deviation)
    if not hole.any():
        return []
    n_ang = hole.shape[1]
    band = hole.mean(axis=1) >= BAND_SHARE
    out = []
    for a, b in true_runs(band):
        area = float(np.count_nonzero(hole[a:b + 1])) * dmap.bin_area
        if area >= MIN_UNSEEN_AREA:
            out.append(_request(UNSEEN, float(dmap.z_edges[a]), float(dmap.z_edges[b + 1]),
                                0.0, 2.0 * math.pi, area, -1, frame))
    hole[band] = False
    labels, n_regions = label_wrapped(hole)
    step = 2.0 * math.pi / n_ang
    # Sizes first, boxes only for the regions large enough: a sparse map has many tiny holes.
    sizes = np.bincount(labels.ravel(), minlength=n_regions + 1)
    boxes = ndimage.find_objects(labels)
    for lab in np.flatnonzero(sizes * dmap.bin_area >= MIN_UNSEEN_AREA):
        if lab == 0:
            continue
        rows = boxes[lab - 1][0]
        cols = (labels[rows] == lab).any(axis=0)
        if cols.all():
            a0, a1 = 0.0, 2.0 * math.pi
        else:
            c0, c1 = circular_interval(cols)
            a0, a1 = c0 * step, ((c1 + 1) % n_ang) * step or 2.0 * math.pi
        out.append(_request(UNSEEN, float(dmap.z_edges[rows.start]),
                            float(dmap.z_edges[rows.stop]), a0, a1,
                            float(sizes[lab]) * dmap.bin_area, -1, frame))
    return out


def _around(rng: DamageRange, dmap: DeviationMap, frame: PartFrame) -> RescanRequest:
    """A low-confidence range's box, padded by :data:`PAD`."""
    z0 = max(float(dmap.z_edges[0]), rng.z_start - PAD)
    z1 = min(float(dmap.z_edges[-1]), rng.z_end + PAD)
    pad = PAD / dmap.radius
    full = rng.angle_end - rng.angle_start >= 2.0 * math.pi - 1e-9
    span = (rng.angle_end - rng.angle_start) % (2.0 * math.pi) + 2.0 * pad
    if full or span >= 2.0 * math.pi:
        a0, a1, span = 0.0, 2.0 * math.pi, 2.0 * math.pi
    else:
        a0 = (rng.angle_start - pad) % (2.0 * math.pi)
        a1 = (rng.angle_end + pad) % (2.0 * math.pi)
    return _request(LOW_CONFIDENCE_RANGE, z0, z1, a0, a1, (z1 - z0) * span * dmap.radius,
                    int(rng.id), frame)
