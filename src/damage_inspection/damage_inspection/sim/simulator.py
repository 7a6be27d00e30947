"""A ROS-free simulator of an AACMM laser-line scanner sweeping a damaged cylinder on a table.

Geometry (part-local frame = the true part frame of :mod:`frames`: ``x`` = angle 0, ``z`` =
axis, origin at the bottom of the part on its axis): a solid cylinder of ``radius`` and
``length`` standing on a table (the plane ``z = 0``), its lateral surface displaced radially by
the damage shapes of :mod:`damage_shapes`, its top end face flat. The whole setup is placed in
the measurement frame by a rigid pose whose axis is not aligned with any frame axis.

Scanner (Hexagon RS4, thesis Appendix C, :class:`ScannerSpec`): each laser line is a fan of rays
from the scanner position in the laser plane. A ray is intersected analytically with the nominal
cylinder (side, top face) and then corrected along the ray for the radial deviation (secant
iterations on ``rho(t) - R - d(z(t), angle(t)) = 0``); only the first hit counts, so only
surfaces facing the scanner are seen; rays missing the part hit the table (within a margin
around the part) or nothing; hits outside the stand-off window or at grazing incidence are lost.

Artefacts (:class:`ScanSpec`): several overlapping passes from different azimuths / elevations,
a hand-held path (smooth jitter of position and tilt, uneven line spacing), noise along the
viewing ray, dropouts (missing runs of points along a line), isolated outliers and outlier
clusters (ghost returns displaced along their rays), exact duplicated points, repeated lines
where the operator pauses, and a small rigid registration offset per pass plus a slow per-line
drift, as a real arm has.

The thesis's own two data sets are :func:`simulate_random_cylinder` (6.2.1 / 6.2.3) and
:func:`simulate_ordered_grid` (Appendix G). All three return a :class:`SimulatedScan`.

This module is the simulator's API and :func:`simulate_scan`; the records are in :mod:`specs`,
the rays in :mod:`raycast`, the thesis's modes in :mod:`thesis_modes`.
"""

from __future__ import annotations

import math

import numpy as np

from damage_inspection.sim.raycast import (
    add_outliers_and_duplicates,
    cast,
    density_for_target,
    dropouts,
    pass_geometry,
    random_pose,
    rotvec,
    smooth_noise,
    tilt_rotation,
)
from damage_inspection.sim.specs import (
    CAP,
    DUPLICATE,
    LABEL_NAMES,
    OUTLIER,
    SURFACE,
    TABLE,
    PartSpec,
    ScannerSpec,
    ScanSpec,
    SimulatedScan,
    make_rng,
    truth_report,
)
from damage_inspection.sim.thesis_modes import (
    ThesisRandomDent,
    simulate_ordered_grid,
    simulate_random_cylinder,
)

__all__ = [
    "CAP", "DUPLICATE", "LABEL_NAMES", "OUTLIER", "SURFACE", "TABLE", "PartSpec", "ScanSpec",
    "ScannerSpec", "SimulatedScan", "ThesisRandomDent", "simulate_ordered_grid",
    "simulate_random_cylinder", "simulate_scan", "tilt_rotation",
]  # fmt: skip

#: Rays computed per chunk (memory / speed balance).
_CHUNK_RAYS = 1 << 18


def simulate_scan(
    part: PartSpec, scanner: ScannerSpec | None = None, scan: ScanSpec | None = None,
    rng: np.random.Generator | int | None = None,
) -> SimulatedScan:
    """Simulate an AACMM laser-line scan of ``part``.

    Parameters
    ----------
    part : PartSpec
    scanner : ScannerSpec, optional (RS4 defaults)
    scan : ScanSpec, optional (4 passes, RS4 noise, artefacts on, random pose)
    rng : numpy Generator, int seed or None

    Returns
    -------
    SimulatedScan
        Lines in scan order (pass by pass), float32 metres in the measurement frame, with
        per-point labels and the ground truth. Same seed, same scan.
    """
    scanner = scanner or ScannerSpec()
    scan = scan or ScanSpec()
    scan.validate(scanner)
    rng = make_rng(rng)
    frame = random_pose(scan, rng)
    n_pass = int(scan.passes)
    offset = rng.uniform(0.0, 2.0 * math.pi)
    azimuths = (np.asarray(scan.azimuths, dtype=np.float64) if scan.azimuths is not None
                else offset + 2.0 * math.pi * np.arange(n_pass) / n_pass
                + rng.uniform(-0.15, 0.15, n_pass))
    elevations = (np.asarray(scan.elevations, dtype=np.float64) if scan.elevations is not None
                  else rng.uniform(math.radians(20.0), math.radians(45.0), n_pass))
    noise = scanner.accuracy_2sigma / 2.0 if scan.noise_sigma is None else scan.noise_sigma
    reg_sigma = (scanner.arm_volumetric_error / 2.0 if scan.registration_sigma is None
                 else scan.registration_sigma)

    n_rays, spacing = int(scan.points_per_line), float(scan.line_spacing)
    if scan.target_points is not None:
        n_rays, spacing = density_for_target(part, scanner, scan, azimuths, elevations,
                                              int(scan.target_points))
    half = scanner.fan_half_angle
    betas_full = np.linspace(-half, half, n_rays)
    # Only rays that can reach the part or the table margin are cast (the rest see nothing).
    reach = math.hypot(part.radius + scan.table_margin * scan.table, 0.5 * part.length) + 2e-3
    lim = math.asin(min(1.0, reach / (scanner.standoff - scanner.standoff_range)))
    ray_lo = int(np.searchsorted(betas_full, -lim, side="left"))
    ray_hi = int(np.searchsorted(betas_full, lim, side="right"))
    betas = betas_full[ray_lo:ray_hi]
    line_period_ns = int(round(1e9 * max(1.0 / scanner.max_line_rate,
                                         n_rays / scanner.point_rate)))

    rot = frame.rotation()  # rows e1, e2, axis: world = local @ rot + origin
    centre_w = frame.origin + 0.5 * part.length * frame.axis
    all_pts, all_lab, all_line, all_ray = [], [], [], []
    origins_w, stamps, line_pass, repeats = [], [], [], []
    line_base = 0
    t_ns = 0
    for k in range(n_pass):
        ps = pass_geometry(part, scanner, scan, float(azimuths[k]), float(elevations[k]),
                            spacing, rng)
        n_lines = ps.origins.shape[0]
        chunk = max(1, _CHUNK_RAYS // max(1, betas.size))
        pieces = []
        for c0 in range(0, n_lines, chunk):
            sl = slice(c0, min(n_lines, c0 + chunk))
            li, ri, pl, lab = cast(part, scanner, scan, ps.origins[sl], ps.view[sl],
                                    ps.across[sl], betas, noise, rng)
            pieces.append((li + c0, ri, pl, lab))
        li = np.concatenate([p[0] for p in pieces])
        ri = np.concatenate([p[1] for p in pieces])
        pl = np.concatenate([p[2] for p in pieces])
        lab = np.concatenate([p[3] for p in pieces])
        if scan.dropout_rate > 0:
            keep = dropouts(rng, n_lines, betas.size, scan.dropout_rate, scan.dropout_length,
                             li, ri)
            li, ri, pl, lab = li[keep], ri[keep], pl[keep], lab[keep]
        lab = np.where(ps.repeat[li], DUPLICATE, lab).astype(np.uint8)
        # To the measurement frame, with this pass's registration error and the slow drift.
        pw = pl @ rot + frame.origin
        ow = ps.origins @ rot + frame.origin
        if reg_sigma > 0:
            rvec = rng.standard_normal(3) * reg_sigma / max(part.length, part.radius)
            dr = rotvec(rvec)
            shift = rng.standard_normal(3) * reg_sigma
            pw = (pw - centre_w) @ dr.T + centre_w + shift
        if scan.line_drift > 0:
            pw = pw + smooth_noise(rng, n_lines, 3, scan.line_drift)[li]
        all_pts.append(pw)
        all_lab.append(lab)
        all_line.append(li + line_base)
        all_ray.append(ri)
        origins_w.append(ow)
        stamps.append(t_ns + line_period_ns * np.arange(n_lines, dtype=np.int64))
        line_pass.append(np.full(n_lines, k, dtype=np.int32))
        repeats.append(ps.repeat)
        line_base += n_lines
        t_ns += line_period_ns * n_lines + int(1.5e9)  # the operator repositions the arm
    pts = np.concatenate(all_pts)
    lab = np.concatenate(all_lab)
    line = np.concatenate(all_line)
    ray = np.concatenate(all_ray)
    origins_all = np.concatenate(origins_w)

    pts, lab, line, ray = add_outliers_and_duplicates(rng, scan, pts, lab, line, ray,
                                                       origins_all, betas.size)
    counts = np.bincount(line, minlength=line_base)
    bounds = np.cumsum(counts)[:-1]
    pts32 = pts.astype(np.float32)
    lines = np.split(pts32, bounds)
    labels = np.split(lab, bounds)
    n_surface = int(np.count_nonzero(lab == SURFACE))
    truth = truth_report(part, frame, scan.scan_id, "simulate_scan", n_surface, pts.shape[0])
    table_plane = (frame.axis.copy(), float(frame.axis @ frame.origin)) if scan.table else None
    info = {"points_per_line": float(n_rays), "line_spacing": spacing,
            "noise_sigma": float(noise), "registration_sigma": float(reg_sigma),
            "rays_cast_per_line": float(betas.size)}
    return SimulatedScan(
        lines=lines, line_stamps_ns=np.concatenate(stamps), labels=labels,
        line_pass=np.concatenate(line_pass), scanner_origins=origins_all, frame=frame,
        table_plane=table_plane, truth=truth, part=part, info=info,
    )
