"""The scanner's rays against the part: pass geometry, casting, damage, dropouts, outliers.

Each laser line is a fan of rays from the scanner position in the laser plane. A ray is
intersected analytically with the nominal cylinder (side, top face) and then corrected along the
ray for the radial deviation (secant iterations on ``rho(t) - R - d(z(t), angle(t)) = 0``); only
the first hit counts, so only surfaces facing the scanner are seen; rays missing the part hit
the table (within a margin around the part) or nothing; hits outside the stand-off window or at
grazing incidence are lost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from damage_inspection.geometry.frames import PartFrame, canonical_axis
from damage_inspection.sim.specs import (
    CAP,
    DUPLICATE,
    OUTLIER,
    SURFACE,
    TABLE,
    PartSpec,
    ScannerSpec,
    ScanSpec,
)

#: A ray's corrected hit must satisfy |rho - R - d| below this, else it is lost (no return).
_HIT_TOL = 1e-8
_SECANT_STEPS = 6
#: Samples along each damaged ray checking that its hit is the first one.
_FIRST_HIT_SAMPLES = 12


# -- pose and passes -------------------------------------------------------------------------


def tilt_rotation(tilt: float, azimuth: float) -> np.ndarray:
    """(3, 3) rotation tilting +z by ``tilt`` radians towards ``azimuth`` (from +x, radians):
    a ``ScanSpec.pose_rotation`` whose part axis leans that way (Rodrigues' formula)."""
    k = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(tilt) * kx + (1 - math.cos(tilt)) * kx @ kx


def random_pose(scan: ScanSpec, rng: np.random.Generator) -> PartFrame:
    if (scan.pose_rotation is None) != (scan.pose_translation is None):
        raise ValueError("pose_rotation and pose_translation must be given together or neither")
    if scan.pose_rotation is not None:
        rot = np.asarray(scan.pose_rotation, dtype=np.float64)
        if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or \
                np.linalg.det(rot) < 0:
            raise ValueError("pose_rotation must be a (3, 3) proper rotation matrix")
        axis = rot[:, 2]
        if axis[2] <= 1e-9:
            raise ValueError(
                f"pose_rotation must keep the part upright (axis . +z > 0, the table below the "
                f"part), got axis {axis}"
            )
        origin = np.asarray(scan.pose_translation, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(origin)):
            raise ValueError(f"pose_translation must be finite, got {origin}")
        return PartFrame(origin, axis)
    tilt = rng.uniform(math.radians(5.0), math.radians(40.0))
    azim = rng.uniform(0.0, 2.0 * math.pi)
    axis = np.array([math.sin(tilt) * math.cos(azim), math.sin(tilt) * math.sin(azim),
                     math.cos(tilt)])
    origin = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25),
                       rng.uniform(-0.15, 0.05)])
    return PartFrame(origin, canonical_axis(axis))


@dataclass
class Pass:
    origins: np.ndarray  # (n, 3) part-local
    view: np.ndarray  # (n, 3) central ray direction
    across: np.ndarray  # (n, 3) in-plane across direction
    repeat: np.ndarray  # (n,) bool: line repeats an earlier pose (operator pause)


def pass_geometry(part: PartSpec, scanner: ScannerSpec, scan: ScanSpec, azimuth: float,
                   elevation: float, spacing: float, rng: np.random.Generator | None,
                   ) -> Pass:
    """Scanner poses of every line of one pass, part-local frame."""
    ca, sa = math.cos(azimuth), math.sin(azimuth)
    ce, se = math.cos(elevation), math.sin(elevation)
    towards = np.array([ce * ca, ce * sa, se])  # from the part to the scanner
    view = -towards
    across = np.array([-sa, ca, 0.0])
    sweep = np.cross(view, across)
    sweep /= np.linalg.norm(sweep)
    if scan.line_angle:
        # The line turned about the view direction: it then crosses the axis at an angle.
        cg, sg = math.cos(scan.line_angle), math.sin(scan.line_angle)
        across, sweep = cg * across + sg * sweep, cg * sweep - sg * across
    if sweep[2] < 0:
        sweep = -sweep
    centre = np.array([0.0, 0.0, 0.5 * part.length])
    reach = part.radius + (scan.table_margin if scan.table else 0.0)
    mxy = math.hypot(sweep[0], sweep[1])
    lo = min(0.0, part.length * sweep[2]) - reach * mxy - centre @ sweep - 5e-4
    hi = max(0.0, part.length * sweep[2]) + part.radius * mxy - centre @ sweep + 5e-4
    n = max(2, int(math.ceil((hi - lo) / spacing)) + 1)
    jitter = rng is not None
    if jitter and rng is not None:
        steps = spacing * np.clip(1.0 + scan.spacing_jitter * rng.standard_normal(n - 1),
                                  0.05, None)
        s = lo + np.concatenate([[0.0], np.cumsum(steps)])
        s = s[s <= hi + spacing]
        if rng.random() < 0.5:
            s = s[::-1]  # the operator sweeps up or down
    else:
        s = np.linspace(lo, hi, n)
    n = s.size
    targets = centre + s[:, None] * sweep
    views = np.repeat(view[None], n, axis=0)
    acrosses = np.repeat(across[None], n, axis=0)
    origins = targets - scanner.standoff * views
    repeat = np.zeros(n, dtype=bool)
    if jitter and rng is not None:
        origins += smooth_noise(rng, n, 3, scan.path_jitter)
        tilt = smooth_noise(rng, n, 2, scan.tilt_jitter)
        views = views + tilt[:, :1] * acrosses + tilt[:, 1:] * sweep
        views /= np.linalg.norm(views, axis=1, keepdims=True)
        acrosses = acrosses - np.sum(acrosses * views, axis=1, keepdims=True) * views
        acrosses /= np.linalg.norm(acrosses, axis=1, keepdims=True)
        if rng.random() < scan.pause_probability and n > 2:
            k = int(rng.integers(0, n))
            reps = int(rng.integers(3, 21))
            idx = np.concatenate([np.arange(k + 1), np.full(reps, k), np.arange(k + 1, n)])
            repeat = np.zeros(idx.size, dtype=bool)
            repeat[k + 1:k + 1 + reps] = True
            origins, views, acrosses = origins[idx], views[idx], acrosses[idx]
    return Pass(origins, views, acrosses, repeat)


def smooth_noise(rng: np.random.Generator, n: int, dims: int, sigma: float) -> np.ndarray:
    """(n, dims) slowly varying noise of standard deviation ``sigma`` (hand-held wobble).

    White noise convolved with a Gaussian of 25 lines, scaled back to ``sigma``.
    """
    if sigma <= 0.0:
        return np.zeros((n, dims))
    width = 25.0
    half = int(3 * width)
    g = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    g /= np.sqrt(np.sum(g * g))
    white = rng.standard_normal((n + 2 * half, dims))
    return sigma * np.stack([np.convolve(white[:, k], g, mode="valid") for k in range(dims)],
                            axis=1)


# -- ray casting -----------------------------------------------------------------------------


def cast(part: PartSpec, scanner: ScannerSpec, scan: ScanSpec, origins: np.ndarray,
          views: np.ndarray, acrosses: np.ndarray, betas: np.ndarray, noise_sigma: float,
          rng: np.random.Generator | None,
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast ``len(origins) x len(betas)`` rays; return hits of the first surface.

    Returns
    -------
    line : (M,) int64 index into ``origins``
    ray : (M,) int64 index into ``betas``
    points : (M, 3) float64 part-local
    label : (M,) uint8
    """
    rad, length = part.radius, part.length
    nr = betas.size
    cb, sb = np.cos(betas), np.sin(betas)
    d = views[:, None, :] * cb[None, :, None] + acrosses[:, None, :] * sb[None, :, None]
    d = d.reshape(-1, 3)
    o = np.repeat(origins, nr, axis=0)
    # Side of the infinite cylinder: entry root of |o_xy + t d_xy| = rad.
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - rad * rad
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
    z_side = o[:, 2] + t_side * d[:, 2]
    side = (disc > 0) & (a > 1e-12) & (t_side > 0) & (z_side >= 0.0) & (z_side <= length)
    t = np.where(side, t_side, np.inf)
    label = np.full(t.shape, 255, dtype=np.uint8)
    label[side] = SURFACE
    down = d[:, 2] < -1e-12
    with np.errstate(invalid="ignore", divide="ignore"):
        if part.top_cap:
            t_cap = (length - o[:, 2]) / d[:, 2]
            pc = o[:, :2] + t_cap[:, None] * d[:, :2]
            cap = ~side & down & (o[:, 2] > length) & (np.einsum("ij,ij->i", pc, pc) <= rad * rad)
            t = np.where(cap, t_cap, t)
            label[cap] = CAP
        if scan.table:
            t_tab = -o[:, 2] / d[:, 2]
            pt = o[:, :2] + t_tab[:, None] * d[:, :2]
            r2 = np.einsum("ij,ij->i", pt, pt)
            tab = (label == 255) & down & (o[:, 2] > 0) & (r2 > rad * rad) & \
                (r2 <= (rad + scan.table_margin) ** 2)
            t = np.where(tab, t_tab, t)
            label[tab] = TABLE
    hit = label != 255
    # The scanner sees the far side of the table only where no part blocks it: first hit is
    # guaranteed by construction (the part lies above the table, rays descend).
    idx = np.flatnonzero(hit)
    t, d, o, label = t[idx], d[idx], o[idx], label[idx]
    p = o + t[:, None] * d
    # Incidence: normal radial on the side, +z on the cap and table.
    normal = np.zeros_like(p)
    is_side = label == SURFACE
    normal[is_side, :2] = p[is_side, :2] / rad
    normal[~is_side, 2] = 1.0
    cos_inc = -np.einsum("ij,ij->i", normal, d)
    keep = cos_inc >= math.cos(scanner.max_incidence)
    if part.damages and np.any(is_side & keep):
        sel = np.flatnonzero(is_side & keep)
        t_new, ok = _correct_for_damage(part, o[sel], d[sel], t[sel])
        t[sel] = t_new
        keep[sel] &= ok
        p = o + t[:, None] * d
    depth = np.einsum("ij,ij->i", (p - o), views[idx // nr])
    keep &= np.abs(depth - scanner.standoff) <= scanner.standoff_range
    if noise_sigma > 0.0 and rng is not None:
        t = t + rng.standard_normal(t.shape) * noise_sigma
        p = o + t[:, None] * d
    return idx[keep] // nr, idx[keep] % nr, p[keep], label[keep]


def _correct_for_damage(part: PartSpec, o: np.ndarray, d: np.ndarray, t0: np.ndarray,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Move nominal side hits along their rays onto ``rho = R + dev(z, angle)``.

    Only rays whose nominal hit is near a damage are iterated (secant method). A root is kept
    only if it converged and no sample of the ray before it lies inside the material (else the
    root found is not the first hit: the ray is dropped, as shadowed). Returns the new ray
    parameters and whether each is kept.
    """
    rad = part.radius
    t = t0.copy()
    ok = np.ones(t.shape, dtype=bool)
    p = o + t[:, None] * d
    z = p[:, 2]
    ang = np.arctan2(p[:, 1], p[:, 0])
    # Parallax: a ray may meet a damage up to |d| * tan(80 deg) beyond its nominal footprint.
    near = np.zeros(t.shape, dtype=bool)
    for shape in part.damages:
        z0, z1, a0, a1 = shape.support(rad)
        pad = shape.max_depth(rad) * 6.0 + 1e-5
        da = np.mod(ang - a0 + pad / rad, 2 * np.pi)
        width = np.mod(a1 - a0, 2 * np.pi) + 2 * pad / rad
        near |= (z >= z0 - pad) & (z <= z1 + pad) & (da <= width)
    sel = np.flatnonzero(near)
    if sel.size == 0:
        return t, ok
    oo, dd = o[sel], d[sel]

    def residual(tt: np.ndarray) -> np.ndarray:
        pp = oo + tt[:, None] * dd
        rho = np.hypot(pp[:, 0], pp[:, 1])
        return rho - rad - part.deviation(pp[:, 2], np.arctan2(pp[:, 1], pp[:, 0]))

    ta = t[sel]
    fa = residual(ta)
    # First step with the nominal slope d rho / dt, then secant steps.
    pp = oo + ta[:, None] * dd
    slope = (pp[:, 0] * dd[:, 0] + pp[:, 1] * dd[:, 1]) / rad
    slope = np.where(np.abs(slope) < 1e-3, -1e-3, slope)
    tb = ta - fa / slope
    fb = residual(tb)
    for _ in range(_SECANT_STEPS):
        denom = fb - fa
        small = np.abs(denom) < 1e-15
        tc = np.where(small, tb, tb - fb * (tb - ta) / np.where(small, 1.0, denom))
        ta, fa = tb, fb
        tb = tc
        fb = residual(tb)
    pp = oo + tb[:, None] * dd
    good = (np.abs(fb) < _HIT_TOL) & (pp[:, 2] >= 0.0) & (pp[:, 2] <= part.length) & (tb > 0)
    # First-hit check from where the ray enters the damage shell (bumps stand proud of R).
    outward = part.max_extent()[0]
    t_lo = t[sel]
    if outward > 0:
        a = dd[:, 0] ** 2 + dd[:, 1] ** 2
        b = oo[:, 0] * dd[:, 0] + oo[:, 1] * dd[:, 1]
        c = oo[:, 0] ** 2 + oo[:, 1] ** 2 - (rad + outward) ** 2
        with np.errstate(invalid="ignore"):
            t_shell = (-b - np.sqrt(np.maximum(b * b - a * c, 0.0))) / a
        t_lo = np.minimum(t_lo, t_shell)
    for frac in np.arange(1, _FIRST_HIT_SAMPLES + 1) / (_FIRST_HIT_SAMPLES + 1):
        tt = t_lo + frac * (tb - t_lo)
        zz = oo[:, 2] + tt * dd[:, 2]
        good &= ~((residual(tt) < -_HIT_TOL) & (zz >= 0.0) & (zz <= part.length))
    t[sel] = np.where(good, tb, t[sel])
    ok[sel] = good
    return t, ok


# -- artefacts on the assembled scan ---------------------------------------------------------


def dropouts(rng: np.random.Generator, n_lines: int, n_rays: int, rate: float,
              mean_len: float, line: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Keep-mask of points after removing random runs of rays along random lines."""
    n_runs = rng.poisson(rate * n_lines)
    if n_runs == 0:
        return np.ones(line.size, dtype=bool)
    # Runs start where the line actually has points (a run in empty sky removes nothing).
    pick = rng.integers(0, line.size, size=n_runs) if line.size else np.zeros(0, dtype=np.int64)
    run_line = line[pick]
    start = ray[pick]
    end = start + np.ceil(rng.exponential(mean_len, size=n_runs)).astype(np.int64)
    diff = np.zeros((n_lines, n_rays + 1), dtype=np.int32)
    np.add.at(diff, (run_line, start), 1)
    np.add.at(diff, (run_line, np.minimum(end, n_rays)), -1)
    dropped = np.cumsum(diff, axis=1)[:, :n_rays] > 0
    return ~dropped[line, ray]


def rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    theta = float(np.linalg.norm(v))
    if theta < 1e-15:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def add_outliers_and_duplicates(
    rng: np.random.Generator, scan: ScanSpec, pts: np.ndarray, lab: np.ndarray,
    line: np.ndarray, ray: np.ndarray, origins: np.ndarray, n_rays: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Insert ghost returns (isolated and clustered) and exact duplicates in scan order."""
    n = pts.shape[0]
    if n == 0:
        return pts, lab, line, ray
    extra_idx, extra_pts, extra_lab = [], [], []
    if scan.outlier_fraction > 0:
        k = rng.binomial(n, scan.outlier_fraction)
        src = rng.integers(0, n, size=k)
        # Ghost returns lie on the ray, mostly in front of the surface (multipath, dust).
        shift = rng.uniform(3e-4, 6e-3, size=k) * np.where(rng.random(k) < 0.8, -1.0, 1.0)
        extra_idx.append(src)
        extra_pts.append(_along_ray(pts[src], origins[line[src]], shift))
        extra_lab.append(np.full(k, OUTLIER, dtype=np.uint8))
    n_clusters = rng.poisson(scan.outlier_clusters) if scan.outlier_clusters > 0 else 0
    for _ in range(n_clusters):  # a few clusters, each vectorised
        seed = int(rng.integers(0, n))
        span_l, span_r = int(rng.integers(3, 16)), int(rng.integers(5, 41))
        members = np.flatnonzero((line >= line[seed]) & (line < line[seed] + span_l)
                                 & (ray >= ray[seed]) & (ray < ray[seed] + span_r))
        shift = -rng.uniform(5e-4, 5e-3) + rng.normal(0.0, 3e-5, members.size)
        extra_idx.append(members)
        extra_pts.append(_along_ray(pts[members], origins[line[members]], shift))
        extra_lab.append(np.full(members.size, OUTLIER, dtype=np.uint8))
    if scan.duplicate_fraction > 0:
        k = rng.binomial(n, scan.duplicate_fraction)
        src = rng.integers(0, n, size=k)
        extra_idx.append(src)
        extra_pts.append(pts[src])
        extra_lab.append(np.full(k, DUPLICATE, dtype=np.uint8))
    if not extra_idx:
        return pts, lab, line, ray
    src = np.concatenate(extra_idx)
    order = np.argsort(src, kind="stable")
    src = src[order]
    new_pts = np.concatenate(extra_pts)[order]
    new_lab = np.concatenate(extra_lab)[order]
    # Insert each extra right after the point it came from: same line, same ray position.
    pos = src + 1
    return (np.insert(pts, pos, new_pts, axis=0), np.insert(lab, pos, new_lab),
            np.insert(line, pos, line[src]), np.insert(ray, pos, ray[src]))


def _along_ray(p: np.ndarray, o: np.ndarray, shift: np.ndarray) -> np.ndarray:
    u = p - o
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return p + u * np.asarray(shift)[:, None]


def density_for_target(part: PartSpec, scanner: ScannerSpec, scan: ScanSpec,
                        azimuths: np.ndarray, elevations: np.ndarray, target: int,
                        ) -> tuple[int, float]:
    """Rays per line and line spacing giving about ``target`` points, spacing ~isotropic."""
    r0, s0 = 600, 5e-4
    betas = np.linspace(-scanner.fan_half_angle, scanner.fan_half_angle, r0)
    n0 = 0
    for az, el in zip(azimuths, elevations, strict=True):
        ps = pass_geometry(part, scanner, scan, float(az), float(el), s0, None)
        n0 += cast(part, scanner, scan, ps.origins, ps.view, ps.across, betas, 0.0,
                    None)[0].size
    if n0 == 0:
        raise ValueError("target_points: the passes see nothing of the part; check elevations")
    width = scanner.line_width
    # n = n0 (r / r0) (s0 / s); equal spacing along and across the line: s = width / r.
    r = math.sqrt(target * r0 * width / (n0 * s0))
    r = int(np.clip(round(r), 16, scanner.max_points_per_line))
    s = n0 * r * s0 / (r0 * target)
    s = max(s, scanner.min_point_spacing)
    return r, s
