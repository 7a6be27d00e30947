"""Geometry of the visualisation markers and of the part's transform (ROS-free): range outlines
on the nominal surface, the part frame as a translation and a quaternion."""

from __future__ import annotations

import numpy as np

from damage_inspection.core.metrics import angle_span
from damage_inspection.core.report import DamageRange, PartEstimate
from damage_inspection.geometry.frames import PartFrame


def part_frame(part: PartEstimate) -> PartFrame:
    """The part frame of an estimate."""
    return PartFrame(np.asarray(part.axis_origin), np.asarray(part.axis_direction))


def part_transform(part: PartEstimate) -> tuple[np.ndarray, np.ndarray]:
    """The part frame as a transform from the measurement frame (REP 103, a tf2 transform):
    ``(translation (3,), quaternion (x, y, z, w))`` such that a point ``q`` in part
    coordinates is ``R q + translation`` in the measurement frame, ``R`` being the quaternion's
    rotation; the part's +z is its axis and its +x angle 0 (:mod:`frames`)."""
    from scipy.spatial.transform import Rotation

    frame = part_frame(part)
    quaternion = Rotation.from_matrix(frame.rotation().T).as_quat()  # x, y, z, w
    return np.asarray(frame.origin, np.float64), quaternion


def range_outline(part: PartEstimate, rng: DamageRange, samples: int = 24,
                  lift: float = 2e-4) -> np.ndarray:
    """Closed outline of a range on the nominal surface, lifted slightly off it.

    Parameters
    ----------
    part : PartEstimate (SI)
    rng : DamageRange (SI; ``angle_end < angle_start`` wraps through 0)
    samples : int >= 2
        Points along each angular edge.
    lift : float
        Radial offset so the outline is not hidden inside the surface, metres.

    Returns
    -------
    (2 * samples + 1, 3) float64, measurement frame, metres; first point repeated last.
    """
    if samples < 2:
        raise ValueError(f"samples must be >= 2, got {samples}")
    span = angle_span(rng.angle_start, rng.angle_end)
    angles = rng.angle_start + np.linspace(0.0, span, samples)
    rho = np.full(samples, part.radius + lift)
    frame = part_frame(part)
    lower = frame.from_cylindrical(np.full(samples, rng.z_start), angles, rho)
    upper = frame.from_cylindrical(np.full(samples, rng.z_end), angles[::-1], rho)
    return np.vstack([lower, upper, lower[:1]])


def range_label_point(part: PartEstimate, rng: DamageRange, lift: float = 2e-3) -> np.ndarray:
    """Where a range's text label goes: off the surface at the range's centre, (3,) metres."""
    mid_angle = rng.angle_start + 0.5 * angle_span(rng.angle_start, rng.angle_end)
    frame = part_frame(part)
    return frame.from_cylindrical(
        np.array([0.5 * (rng.z_start + rng.z_end)]), np.array([mid_angle]),
        np.array([part.radius + lift]))[0]
