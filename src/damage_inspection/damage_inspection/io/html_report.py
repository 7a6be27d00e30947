"""A self-contained HTML inspection report: one file a person can file, open offline, print.

The page holds the verdict, the part (a side view drawn as inline SVG with every range at its
place, and the fitted nominal), the unwrapped deviation map (the PNG of
:func:`damage_inspection.io.plotting.plot_report`, embedded as a data URI) on a diverging colour
scale set from the tolerance and the scan's noise with the tolerance limits marked, each range
with its size, depth, volume, confidence and verdict, the warnings, the map's resolution and how
the report was made (tool, model, parameters). Nothing is fetched: no script, font or style
sheet leaves the file.
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path
from typing import Any

from damage_inspection.core.report import KIND_NAMES, DamageReportData, range_to_json
from damage_inspection.detect.slicing import DeviationMap

__all__ = ["VERDICT_COLOURS", "render_html_report", "write_html_report"]

#: Background of the verdict banner per part verdict (``None``: no tolerance was given).
VERDICT_COLOURS = {"pass": "#2e7d32", "fail": "#c62828", "not inspected": "#ef6c00",
                   None: "#546e7a"}  # fmt: skip

_STYLE = """
body { font-family: sans-serif; margin: 24px; color: #212121; max-width: 1300px; }
h1 { font-size: 22px; margin: 0 0 8px 0; }
h2 { font-size: 17px; margin: 22px 0 6px 0; border-bottom: 1px solid #ccc; }
.banner { color: white; padding: 14px 18px; font-size: 20px; font-weight: bold; }
.banner span { font-weight: normal; font-size: 15px; margin-left: 16px; }
table { border-collapse: collapse; font-size: 13px; }
th, td { border: 1px solid #bbb; padding: 3px 7px; text-align: right; }
th { background: #eceff1; }
td.text, th.text { text-align: left; }
tr.out td { background: #ffebee; }
ul.warnings li { color: #b71c1c; font-size: 13px; }
img.map { max-width: 100%; border: 1px solid #ccc; }
.small { font-size: 12px; color: #555; }
"""


def _e(value: Any) -> str:
    return html.escape(str(value))


def _part_svg(report: DamageReportData, width_px: int = 900) -> str:
    """The part seen from the side: z to the right, the ranges as bands at their z spans
    (blue: material missing, red: in excess), labelled with their ids and angles."""
    part = report.part
    length_mm = max(part.length * 1e3, report.slice_count * report.slice_pitch * 1e3, 1e-3)
    radius_mm = max(part.radius * 1e3, 1e-3)
    scale = min((width_px - 80) / length_mm, 160.0 / (2.0 * radius_mm))
    w, h = length_mm * scale, 2.0 * radius_mm * scale
    x0, y0 = 40.0, 30.0
    shapes = [
        f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{w:.1f}" height="{h:.1f}" fill="#cfd8dc" '
        'stroke="#37474f" stroke-width="1.5"/>',
        f'<ellipse cx="{x0:.1f}" cy="{y0 + h / 2:.1f}" rx="{max(h / 8, 2):.1f}" '
        f'ry="{h / 2:.1f}" fill="#b0bec5" stroke="#37474f"/>',
        f'<text x="{x0:.1f}" y="{y0 + h + 18:.1f}" font-size="12">z = 0</text>',
        f'<text x="{x0 + w:.1f}" y="{y0 + h + 18:.1f}" font-size="12" text-anchor="end">'
        f"z = {length_mm:.2f} mm</text>",
        f'<text x="{x0 + w / 2:.1f}" y="{y0 - 10:.1f}" font-size="12" text-anchor="middle">'
        f"cylinder R {radius_mm:.4f} mm, length {length_mm:.2f} mm</text>",
    ]
    for rng in report.ranges:
        colour = "#1565c0" if KIND_NAMES.get(rng.kind) == "dent" else "#c62828"
        left = x0 + rng.z_start * 1e3 * scale
        band = max((rng.z_end - rng.z_start) * 1e3 * scale, 2.0)
        shapes.append(f'<rect x="{left:.1f}" y="{y0:.1f}" width="{band:.1f}" height="{h:.1f}" '
                      f'fill="{colour}" fill-opacity="0.55"/>')  # fmt: skip
        shapes.append(
            f'<text x="{left + band / 2:.1f}" y="{y0 + h + 34:.1f}" font-size="11" '
            f'text-anchor="middle" fill="{colour}">#{rng.id} '
            f"{math.degrees(rng.angle_start):.0f}-{math.degrees(rng.angle_end):.0f}°</text>"
        )
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width_px}" '
            f'height="{h + 80:.0f}" role="img" aria-label="the part">{"".join(shapes)}</svg>')


def _map_png(dmap: DeviationMap, report: DamageReportData,
             tolerance_um: tuple[float, float] | None) -> str:  # fmt: skip
    from damage_inspection.io.plotting import plot_report

    buffer = io.BytesIO()
    plot_report(dmap, report, buffer, tolerance_um=tolerance_um)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _table(header: list[str], rows: list[list[Any]], row_classes: list[str] | None = None,
           text_columns: tuple[int, ...] = ()) -> str:  # fmt: skip
    def cell(tag: str, k: int, value: Any) -> str:
        cls = ' class="text"' if k in text_columns else ""
        return f"<{tag}{cls}>{_e(value)}</{tag}>"

    head = ("<tr>" + "".join(cell("th", k, h) for k, h in enumerate(header)) + "</tr>"
            if any(header) else "")  # fmt: skip
    body = []
    for i, row in enumerate(rows):
        cls = f' class="{row_classes[i]}"' if row_classes and row_classes[i] else ""
        body.append(f"<tr{cls}>" + "".join(cell("td", k, v) for k, v in enumerate(row))
                    + "</tr>")  # fmt: skip
    return f"<table>{head}{''.join(body)}</table>"


def render_html_report(report: DamageReportData, dmap: DeviationMap | None = None) -> str:
    """The HTML page of a report (its ``extra`` carries the verdict, resolution, provenance).

    Parameters
    ----------
    report : DamageReportData
        The report, SI; ``extra["verdict"]`` (from ``core.tolerance.verdict``) sets the banner,
        the range verdicts and the colour scale.
    dmap : DeviationMap, optional
        The map the report was made from; without it the page says there is no map.
    """
    extra = report.extra
    judged = extra.get("verdict")
    part_verdict = judged["part"] if judged else None
    banner_text = ({"pass": "PASS", "fail": "FAIL", "not inspected": "NOT INSPECTED"}
                   [part_verdict] if judged else "NO TOLERANCE GIVEN")  # fmt: skip
    summary = (f"{len(report.ranges)} range(s) of damage; "
               + ("scan complete" if report.complete else "scan INCOMPLETE"))  # fmt: skip
    if judged and judged["out_of_tolerance"]:
        summary += f"; out of tolerance: #{', #'.join(map(str, judged['out_of_tolerance']))}"
    tolerance_um = None
    if judged:
        tolerance_um = (judged["tolerance_mm"]["dent"] * 1e3, judged["tolerance_mm"]["bump"] * 1e3)
    by_id = {j["id"]: j for j in (judged or {}).get("ranges", [])}

    header = ["#", "kind", "z from (mm)", "z to (mm)", "angle from (°)", "angle to (°)",
              "length (mm)", "max depth (mm)", "mean depth (mm)", "area (mm²)", "volume (mm³)",
              "confidence"]  # fmt: skip
    if judged:
        header += ["zone", "limit (mm)", "verdict"]
    rows, classes = [], []
    for rng in report.ranges:
        r = range_to_json(rng)
        row = [r["id"], r["kind"], f"{r['z_start_mm']:.3f}", f"{r['z_end_mm']:.3f}",
               f"{r['angle_start_deg']:.1f}", f"{r['angle_end_deg']:.1f}",
               f"{r['z_end_mm'] - r['z_start_mm']:.3f}", f"{r['max_depth_mm']:.4f}",
               f"{r['mean_depth_mm']:.4f}", f"{r['area_mm2']:.3f}", f"{r['volume_mm3']:.4f}",
               f"{r['confidence']:.2f}"]  # fmt: skip
        cls = ""
        if judged:
            j = by_id.get(rng.id, {})
            inside = j.get("in_tolerance", True)
            row += [j.get("zone", ""), j.get("limit_mm", ""), "in" if inside else "OUT"]
            cls = "" if inside else "out"
        rows.append(row)
        classes.append(cls)
    ranges_html = (_table(header, rows, classes, text_columns=(1, 12)) if rows
                   else "<p>No damage found.</p>")  # fmt: skip

    part = report.part
    part_rows = [
        ["shape", part.shape or "none"], ["radius (mm)", f"{part.radius * 1e3:.4f}"],
        ["length (mm)", f"{part.length * 1e3:.3f}"],
        ["axis origin (mm, scan frame)", ", ".join(f"{v * 1e3:.3f}" for v in part.axis_origin)],
        ["axis direction", ", ".join(f"{v:.5f}" for v in part.axis_direction)],
        ["rms residual (µm)", f"{part.rms_residual * 1e6:.1f}"],
        ["form error (µm)", f"{part.form_error * 1e6:.1f}"],
        ["points (inliers / all)", f"{part.inlier_count} / {part.point_count}"],
        ["slices", f"{report.slice_count} × {report.slice_pitch * 1e3:.3f} mm"],
    ]  # fmt: skip
    if dmap is not None and dmap.n_slices:
        from damage_inspection.io.plotting import colour_limit_um

        limit = colour_limit_um(dmap, report, tolerance_um)
        scale_note = (f"Colour scale ±{limit:.0f} µm (from the tolerance and the scan's noise, "
                      f"map σ {dmap.map_sigma * 1e6:.1f} µm)"
                      + ("; black lines on the colour bar mark the tolerance limits"
                         if tolerance_um else "") + ".")  # fmt: skip
        map_html = (f'<img class="map" alt="unwrapped deviation map" '
                    f'src="data:image/png;base64,{_map_png(dmap, report, tolerance_um)}">'
                    f'<p class="small">{_e(scale_note)}</p>')  # fmt: skip
    else:
        map_html = "<p>No deviation map (see the warnings).</p>"
    warnings_html = ("<ul class=\"warnings\">" + "".join(f"<li>{_e(w)}</li>"
                                                        for w in report.warnings) + "</ul>"
                     if report.warnings else "<p>None.</p>")  # fmt: skip
    resolution = extra.get("resolution") or {}
    resolution_html = (_table(["quantity", "value"], [[k, v] for k, v in resolution.items()],
                              text_columns=(0,)) if resolution else "<p>Not known.</p>")
    tool = extra.get("tool", {})
    model = extra.get("model", {})
    made = [["tool", f"{tool.get('name', 'damage_inspection')} {tool.get('version', '')}"],
            ["report layout", extra.get("schema_version", "")],
            ["written (UTC)", extra.get("created_utc", "")],
            ["detector", report.detector or "-"],
            ["model", f"{model.get('path', '-')} sha256 {model.get('sha256', '-')}"
             if model else "-"],
            ["source", report.source or "-"]]  # fmt: skip
    params = extra.get("parameters_si", {})
    params_html = _table(["parameter (SI)", "value"], [[k, v] for k, v in params.items()],
                         text_columns=(0, 1)) if params else ""  # fmt: skip
    zones = (judged or {}).get("zones", [])
    tolerance_html = ""
    if judged:
        tolerance_html = (f"<p>Part limits: dent {judged['tolerance_mm']['dent']} mm, bump "
                          f"{judged['tolerance_mm']['bump']} mm, ranges under "
                          f"{judged.get('min_area_mm2', 0)} mm² pass.</p>")  # fmt: skip
        if zones:
            tolerance_html += _table(
                ["zone", "z (mm)", "angle (°)", "dent (mm)", "bump (mm)", "min area (mm²)"],
                [[z["name"], f"{z['z_mm'][0]}-{z['z_mm'][1]}",
                  f"{z['angle_deg'][0]}-{z['angle_deg'][1]}", z.get("dent_mm", "part's"),
                  z.get("bump_mm", "part's"), z.get("min_area_mm2", "part's")]
                 for z in zones], text_columns=(0,))  # fmt: skip
    title = f"Inspection report: {report.scan_id or 'scan'}"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>
<style>{_STYLE}</style></head>
<body>
<h1>{_e(title)}</h1>
<div class="banner" id="verdict" style="background:{VERDICT_COLOURS[part_verdict]}">{banner_text}
<span>{_e(summary)}</span></div>
<h2>Part</h2>
{_part_svg(report)}
{_table(["quantity", "value"], part_rows, text_columns=(0,))}
<h2>Deviation map</h2>
{map_html}
<h2>Damage</h2>
{ranges_html}
{"<h2>Tolerance</h2>" + tolerance_html if judged else ""}
<h2>Warnings</h2>
{warnings_html}
<h2>Resolution</h2>
{resolution_html}
<h2>How this report was made</h2>
{_table(["", ""], made, text_columns=(0, 1))}
<details><summary class="small">parameters</summary>{params_html}</details>
</body></html>
"""


def write_html_report(report: DamageReportData, path: str | Path,
                      dmap: DeviationMap | None = None) -> Path:  # fmt: skip
    """Write :func:`render_html_report` to ``path`` (UTF-8; parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_html_report(report, dmap), encoding="utf-8")
    return path
