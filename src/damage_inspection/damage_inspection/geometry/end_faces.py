"""The part's end faces: where the cylinder sits on the table, and the flat ends it shows.

Two corrections between fitting and slicing (ROS-free):

- :func:`seat_on_table`: the table band the cleaner clips also removes the bottom fraction of a
  millimetre of the part, so the lowest surface point left lies above the part's real bottom.
  When the part stands on the found table (axis within a few degrees of its normal, the plane
  just below the lowest point), the part-frame origin is moved down the axis onto the plane.
- :func:`table_below`: a table the cleaner's search missed (a narrow ring of it around a large
  part holds a few percent of the points, fewer than its flank strips) is looked for once the
  axis is known: points off the lateral surface at the part's bottom, in a plane normal to the
  axis.
- :func:`end_face_mask`: a scanner sees the top face (and the bottom, when the part is not on a
  table); its points are not lateral surface, and in the end slices they would read as a deep
  dent all round. Face points are found as the points lying in a plane normal to the axis at
  the top or bottom of the part, inside the rim.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from damage_inspection.clean.table import PlaneFit
from damage_inspection.geometry.fitting import CylinderFit
from damage_inspection.geometry.frames import PartFrame

#: The part stands on the table when its axis is within this angle of the table normal.
_SEAT_MAX_TILT_RAD = math.radians(5.0)


def seat_on_table(
    origin: np.ndarray,
    axis: np.ndarray,
    length: float,
    table_normal: np.ndarray,
    table_offset: float,
    max_gap: float,
) -> tuple[np.ndarray, float, bool]:
    """Move the origin onto the table plane when the part stands on it.

    Parameters
    ----------
    origin, axis : (3,) metres / unit
        Part frame from the fit (origin at the lowest surface point left).
    length : float
        Axial extent of the surface points, metres.
    table_normal, table_offset
        The plane ``normal . p = offset``.
    max_gap : float
        Largest distance between the lowest surface point and the plane that still counts as
        standing on it (the clipped band plus noise), metres.

    Returns
    -------
    origin : (3,) float64
    length : float
    seated : bool
        Whether the origin was moved.
    """
    origin = np.asarray(origin, np.float64)
    axis = np.asarray(axis, np.float64)
    normal = np.asarray(table_normal, np.float64)
    cos_tilt = float(abs(normal @ axis))
    if cos_tilt < math.cos(_SEAT_MAX_TILT_RAD):
        return origin, length, False
    # Signed distance along the axis from the origin down to the plane.
    t = (table_offset - float(normal @ origin)) / float(normal @ axis)
    if not -max_gap <= t <= 0.0:
        return origin, length, False
    return origin + t * axis, length - t, True


def end_face_mask(
    z: np.ndarray,
    rho: np.ndarray,
    radius: float,
    noise: float,
    min_points: int = 50,
) -> tuple[np.ndarray, dict[str, int], tuple[float, float]]:
    """Points that belong to a flat end face (top or bottom) of the part.

    A face is a plane normal to the axis: its points inside the rim (``rho`` well below the
    radius) share one axial coordinate. The face's z is the median z of such points near each
    end; the face points are those within ``4 * noise + 20 um`` of it (widened to the face's
    measured thickness, the 99.5 % quantile of the interior points' distance in a band five
    times that, plus 2 noise: passes registered apart along the axis thicken a face) and more
    than ``4 * noise`` inside the rim, so lateral points at the very edge stay.

    Parameters
    ----------
    z, rho : (N,) float
        Cylindrical coordinates of the points in the part frame, metres.
    radius, noise : float
        Nominal radius and per-point noise (metres).
    min_points : int
        Fewer interior points than this near an end means no face there.

    Returns
    -------
    mask : (N,) bool, True for face points
    counts : {"top_face": n, "bottom_face": n}
    slab : (float, float)
        The axial interval between the faces' slabs, metres: the lateral surface that can be
        sliced without face points at its rim (the whole z range when no face was found).
    """
    z = np.asarray(z)
    rho = np.asarray(rho)
    mask = np.zeros(z.shape, bool)
    counts = {"top_face": 0, "bottom_face": 0}
    if z.size == 0:
        return mask, counts, (0.0, 0.0)
    noise = noise if math.isfinite(noise) and noise > 0 else 2e-5
    tolerance = 4.0 * noise + 2e-5
    z_lo, z_hi = float(np.min(z)), float(np.max(z))
    slab = [z_lo, z_hi]
    reach = max(1e-3, 0.05 * (z_hi - z_lo))
    # Interior points (well inside the rim) near either end: everything below works on their
    # indices, a small share of the scan, instead of on full-length masks.
    inside = rho < radius - max(4.0 * noise, 5e-5)
    inside &= (z > z_hi - reach) | (z < z_lo + reach)
    idx = np.flatnonzero(inside)
    del inside
    z_in = z[idx]
    for name, near in (("top_face", z_in > z_hi - reach), ("bottom_face", z_in < z_lo + reach)):
        zc = z_in[near]
        if zc.size < min_points:
            continue
        face_z = float(np.median(zc))
        dist = np.abs(zc - face_z)
        # A face is flat: most interior candidates lie in a thin slab about its z.
        if np.count_nonzero(dist <= tolerance) < 0.5 * zc.size:
            continue
        # Passes registered a few tens of um apart along the axis (or a slightly tilted axis)
        # make the face thicker than the noise: the slab is widened to the face's measured
        # thickness, from the interior points in a band several times the first one.
        wide = dist[dist <= max(5.0 * tolerance, 3e-4)]
        thickness = float(np.quantile(wide, 0.995))
        half = max(tolerance, thickness + 2.0 * noise)
        on_face = idx[near][dist <= half]
        mask[on_face] = True
        counts[name] = int(on_face.size)
        # Rim points of the face within the noise of the radius cannot be told from lateral
        # surface: the slab the face occupies is left out of the slices.
        if name == "top_face":
            slab[1] = min(slab[1], face_z - half)
        else:
            slab[0] = max(slab[0], face_z + half)
    return mask, counts, (slab[0], slab[1])


def drop_end_faces(
    points: np.ndarray, frame: PartFrame, radius: float, noise: float,
    cylindrical: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, dict[str, int], tuple[float, float]]:
    """``points`` without their end-face points; counts by face; the sliceable z interval.

    ``cylindrical``: ``frame.to_cylindrical(points)`` when the caller has it already.
    """
    z, _, rho = frame.to_cylindrical(points) if cylindrical is None else cylindrical
    mask, counts, slab = end_face_mask(z, rho, radius, noise)
    return (points[~mask] if mask.any() else points), counts, slab


def seated_fit(fit: CylinderFit, table: PlaneFit, band: float) -> CylinderFit:
    """A copy of a cylinder fit with its origin seated on the table (see seat_on_table).

    ``band`` is the half-width the cleaner clipped about the table, metres.
    """
    origin, length, seated = seat_on_table(
        fit.origin, fit.axis, fit.length, table.normal, table.offset,
        max_gap=band + 4.0 * max(fit.noise, table.rms) + 5e-5,
    )
    if not seated:
        return fit
    return replace(fit, origin=origin, length=length)


#: :func:`table_below`: points this far (metres) of the bottom along the axis are candidates ...
TABLE_SEARCH_HALF = 1e-3
#: ... when at least this many lie off the lateral surface there ...
TABLE_MIN_POINTS = 100
#: ... around at least this arc of the axis, in a plane within this angle of normal to it.
TABLE_MIN_ARC_RAD = math.radians(60.0)
TABLE_MAX_TILT_RAD = math.radians(5.0)


def table_below(points: np.ndarray, z: np.ndarray, ang: np.ndarray, rho: np.ndarray,
                fit: CylinderFit, z_bottom: float) -> PlaneFit | None:
    """The table under the part, found from its axis; None when there is none.

    Candidates are the points within :data:`TABLE_SEARCH_HALF` of the part's bottom
    (``z_bottom``, in the same axial coordinate as ``z``) and more than ``max(6 noise, 0.3
    mm)`` outside the cylinder. A plane is fitted to them (least squares, then again on those
    within 3 RMS of it); it is the table when at least :data:`TABLE_MIN_POINTS` points lie in it
    around :data:`TABLE_MIN_ARC_RAD` of the axis, its normal within :data:`TABLE_MAX_TILT_RAD`
    of the axis, its RMS no more than three times the fit's noise plus 20 um.

    Parameters
    ----------
    points : (N, 3) metres, measurement frame
    z, ang, rho : (N,) the points' cylindrical coordinates about the fitted axis
    fit : CylinderFit
    z_bottom : float, metres

    Returns
    -------
    PlaneFit with its normal pointing to the part, or None.
    """
    gap = max(6.0 * fit.noise, 3e-4)
    with np.errstate(invalid="ignore"):
        near = (np.abs(z - z_bottom) < TABLE_SEARCH_HALF) & (rho > fit.radius + gap)
    rows = np.flatnonzero(near)
    if rows.size < TABLE_MIN_POINTS:
        return None
    p = np.asarray(points[rows], np.float64)
    keep = np.ones(rows.size, bool)
    for _ in range(2):
        centre = p[keep].mean(axis=0)
        normal = np.linalg.svd(p[keep] - centre, full_matrices=False)[2][-1]
        dist = (p - centre) @ normal
        rms = float(np.sqrt(np.mean(dist[keep] ** 2)))
        keep = np.abs(dist) <= 3.0 * max(rms, 1e-9)
    if np.count_nonzero(keep) < TABLE_MIN_POINTS:
        return None
    axis = np.asarray(fit.axis, np.float64)
    if abs(float(normal @ axis)) < math.cos(TABLE_MAX_TILT_RAD):
        return None
    if rms > 3.0 * fit.noise + 2e-5:
        return None
    arc = np.sort(np.asarray(ang[rows][keep], np.float64) % (2 * math.pi))
    if arc.size < 2 or 2 * math.pi - float(np.max(np.diff(np.append(arc, arc[0] + 2 * math.pi)))
                                           ) < TABLE_MIN_ARC_RAD:
        return None
    if normal @ axis < 0:  # towards the part, which lies up the axis from its bottom
        normal = -normal
    return PlaneFit(normal=normal, offset=float(normal @ centre),
                    inlier_count=int(np.count_nonzero(keep)), rms=rms)
