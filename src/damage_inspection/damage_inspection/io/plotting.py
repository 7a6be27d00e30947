"""The picture of a report: the unwrapped deviation map with the ranges, and P(damaged) per slice.

Angle across, z up, a diverging colour scale in micrometres centred on zero (blue where material
is missing), unseen bins grey, each detected range outlined and labelled with its kind, depth
and z interval; the per-slice damage probability beside it on the same z axis.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import BinaryIO

import numpy as np

from damage_inspection.core.report import KIND_NAMES, DamageReportData
from damage_inspection.detect.slicing import DeviationMap

#: The map is pooled to at most this many pixels a side (sign-preserving max |D| per block, so
#: a narrow scratch survives the reduction).
_MAX_PIXELS = 1400


def _pool_max_abs(values: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Reduce ``values`` by integer blocks keeping, per block, the entry of largest |value|."""
    fr = max(1, math.ceil(values.shape[0] / rows))
    fc = max(1, math.ceil(values.shape[1] / cols))
    if fr == 1 and fc == 1:
        return values
    pr = (-values.shape[0]) % fr
    pc = (-values.shape[1]) % fc
    padded = np.pad(values, ((0, pr), (0, pc)), constant_values=np.nan)
    blocks = padded.reshape(padded.shape[0] // fr, fr, padded.shape[1] // fc, fc)
    blocks = blocks.transpose(0, 2, 1, 3).reshape(blocks.shape[0], blocks.shape[2], -1)
    magnitude = np.where(np.isfinite(blocks), np.abs(blocks), -1.0)
    pick = np.argmax(magnitude, axis=-1)
    pooled = np.take_along_axis(blocks, pick[..., None], axis=-1)[..., 0]
    return pooled


def _angle_spans(start_deg: float, end_deg: float) -> list[tuple[float, float]]:
    """A range's angular interval as one or two non-wrapping spans in [0, 360]."""
    if end_deg >= start_deg:
        return [(start_deg, end_deg)]
    return [(start_deg, 360.0), (0.0, end_deg)]


def colour_limit_um(dmap: DeviationMap, report: DamageReportData,
                    tolerance_um: tuple[float, float] | None = None) -> float:  # fmt: skip
    """The half-range of the diverging colour scale, micrometres.

    With tolerance limits: 1.5 times the largest, so that the bands at the limits sit inside
    the scale and what exceeds them saturates. Without: the deepest reported range, or the
    99.5th percentile of |deviation| on a clean map. Never under 5 map sigmas, so the noise
    and the form error of a part whose damage is 30 um stay visible rather than saturated.
    """
    noise_um = dmap.map_sigma * 1e6 if math.isfinite(dmap.map_sigma) else 0.0
    if tolerance_um is not None:
        limit = 1.5 * max(tolerance_um)
    else:
        deviation_um = np.asarray(dmap.deviation, dtype=np.float64) * 1e6
        finite = deviation_um[np.isfinite(deviation_um)]
        depth_um = max((r.max_depth * 1e6 for r in report.ranges), default=0.0)
        limit = depth_um if depth_um > 0 else (
            float(np.percentile(np.abs(finite), 99.5)) if finite.size else 1.0)
    return max(limit, 5.0 * noise_um, 1.0)


def plot_report(
    dmap: DeviationMap,
    report: DamageReportData,
    path: str | Path | BinaryIO,
    title: str | None = None,
    tolerance_um: tuple[float, float] | None = None,
) -> Path | BinaryIO:
    """Write the deviation-map picture of a report as PNG; returns where it went.

    Parameters
    ----------
    dmap : DeviationMap
        The map the report was made from (metres; NaN unseen).
    report : DamageReportData
        Its ranges (SI) and per-slice probabilities are drawn.
    path : path-like or binary file
        Output file (``.png``; parent folders are created) or an open binary stream.
    tolerance_um : (float, float), optional
        The part's (dent, bump) depth limits, micrometres, drawn on the colour bar at -dent and
        +bump; they also set the colour scale (:func:`colour_limit_um`).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    if isinstance(path, str | Path):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
    deviation_um = np.asarray(dmap.deviation, dtype=np.float64) * 1e6
    z0_mm = float(dmap.z_edges[0]) * 1e3 if dmap.n_slices else 0.0
    z1_mm = float(dmap.z_edges[-1]) * 1e3 if dmap.n_slices else 1.0
    limit = colour_limit_um(dmap, report, tolerance_um)

    fig = plt.figure(figsize=(12.5, 6.8), dpi=100)
    grid = fig.add_gridspec(1, 3, width_ratios=[6.0, 0.9, 0.16], wspace=0.06)
    ax = fig.add_subplot(grid[0, 0])
    ax_p = fig.add_subplot(grid[0, 1], sharey=ax)
    ax_c = fig.add_subplot(grid[0, 2])
    cmap = plt.get_cmap("RdBu_r").copy()
    cmap.set_bad("0.8")
    if dmap.n_slices:
        pooled = _pool_max_abs(deviation_um, _MAX_PIXELS, _MAX_PIXELS)
        image = ax.imshow(
            np.ma.masked_invalid(pooled), origin="lower", aspect="auto", cmap=cmap,
            vmin=-limit, vmax=limit, extent=(0.0, 360.0, z0_mm, z1_mm), interpolation="nearest",
        )
        bar = fig.colorbar(image, cax=ax_c, extend="both",
                           label="radial deviation (µm); blue = material missing")
        if tolerance_um is not None:
            dent_um, bump_um = tolerance_um
            for level in (-dent_um, bump_um):
                bar.ax.axhline(level, color="black", linewidth=2.0)
    for rng in report.ranges:
        z_lo, z_hi = rng.z_start * 1e3, rng.z_end * 1e3
        spans = _angle_spans(math.degrees(rng.angle_start), math.degrees(rng.angle_end))
        for a_lo, a_hi in spans:
            ax.add_patch(Rectangle((a_lo, z_lo), a_hi - a_lo, z_hi - z_lo, fill=False,
                                   edgecolor="black", linewidth=1.3))
        label_x = min(spans[0][1] + 2.0, 300.0)
        kind = KIND_NAMES.get(rng.kind, str(rng.kind))
        ax.text(label_x, 0.5 * (z_lo + z_hi),
                f"#{rng.id} {kind}, {rng.max_depth * 1e6:.0f} µm\nz {z_lo:.2f}–{z_hi:.2f} mm",
                fontsize=8, va="center",
                bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none", "pad": 1.0})
    ax.set_xlim(0.0, 360.0)
    ax.set_ylim(z0_mm, z1_mm)
    ax.set_xticks(np.arange(0, 361, 45))
    ax.set_xlabel("angle about the fitted axis (deg)")
    ax.set_ylabel("z along the axis (mm)")
    step_deg = 360.0 / dmap.angle_bins if dmap.angle_bins else float("nan")
    ax.set_title(title or (
        f"{report.scan_id}: deviation from the fitted cylinder, R = "
        f"{report.part.radius * 1e3:.3f} mm ({dmap.slice_pitch * 1e3:.2f} mm slices, "
        f"{step_deg:.2f}° bins)"), fontsize=10)

    prob = np.asarray(report.slice_damage_probability, dtype=np.float64)
    if prob.size:
        edges = np.linspace(z0_mm, z1_mm, prob.size + 1)
        ax_p.stairs(prob, edges, orientation="horizontal", color="black", linewidth=1.2)
        ax_p.axvline(0.5, color="0.6", linestyle=":", linewidth=1.0)
    ax_p.set_xlim(-0.05, 1.05)
    ax_p.set_xlabel(f"P(damaged)\n{report.detector or ''}")
    ax_p.set_title("per slice", fontsize=10)
    plt.setp(ax_p.get_yticklabels(), visible=False)
    if report.warnings:
        lines = textwrap.wrap("warnings: " + "; ".join(report.warnings), 190)
        if len(lines) > 5:
            lines = [*lines[:4], f"... and more: see the report's {len(report.warnings)} warnings"]
        fig.text(0.01, -0.01, "\n".join(lines), fontsize=7, color="darkred", va="top")
    fig.savefig(path, bbox_inches="tight", format="png")
    plt.close(fig)
    return path
