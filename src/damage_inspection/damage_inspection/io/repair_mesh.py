"""Repair geometry for CAM: the material a range's repair must add or remove, as a closed mesh.

For a dent the solid lies between the measured surface and the nominal cylinder (material to
deposit); for a bump between the nominal and the measured surface (material to machine away).
It is built on the deviation-map bins the report's ``area`` and ``volume`` were summed over
(``DamageRange.footprint``), each bin a column of the part frame's ``(z, angle)`` grid whose
depth is that bin's |residual|: its face on the nominal cylinder, its face at the measured
depth, and walls wherever a neighbour's depth differs (split at every depth met at a corner, so
every edge is shared by faces on both sides). Vertices are in the part frame, metres: ``z``
along the axis from the part's z = 0 end, ``x`` toward angle 0. The mesh's volume (divergence
theorem) equals the report's ``volume`` up to the bins' curvature, ``depth / (2 R)``, and the
chord of one angle bin: a few per cent at most for millimetre damage on a 10 mm radius.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from damage_inspection.core.report import DENT, DamageRange
from damage_inspection.detect.slicing import DeviationMap

__all__ = ["RangeRepair", "RepairMesh", "range_repairs", "repair_mesh", "write_ply_mesh",
           "write_stl"]


@dataclass
class RepairMesh:
    """A closed triangle mesh, part frame, metres; triangles wound outward."""

    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int64

    @property
    def volume(self) -> float:
        """Enclosed volume, cubic metres (divergence theorem over the outward triangles)."""
        v = self.vertices[self.triangles]
        return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)

    def boundary_edges(self) -> int:
        """Directed edges without their reverse: 0 for a closed, consistently wound mesh."""
        t = self.triangles
        edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        forward = {tuple(e) for e in edges.tolist()}
        return sum((b, a) not in forward for a, b in forward)


@dataclass
class RangeRepair:
    """The repair geometry of one damage range: its id and kind (``DENT``/``BUMP``) and mesh."""

    range_id: int
    kind: int
    mesh: RepairMesh


def range_repairs(ranges: list[DamageRange], dmap: DeviationMap) -> list[RangeRepair]:
    """:func:`repair_mesh` of each range that has one, in the ranges' order."""
    out = []
    for rng in ranges:
        mesh = repair_mesh(rng, dmap)
        if mesh is not None:
            out.append(RangeRepair(int(rng.id), int(rng.kind), mesh))
    return out


def repair_mesh(rng: DamageRange, dmap: DeviationMap) -> RepairMesh | None:
    """The closed mesh of the material a repair of ``rng`` adds (dent) or removes (bump).

    None when the range has no footprint (a range read back from a report or a message) or
    every bin of it is at depth 0.
    """
    if rng.footprint is None or len(rng.footprint) == 0:
        return None
    rows, cols = np.asarray(rng.footprint, dtype=np.int64).T
    depth = np.abs(np.asarray(dmap.residual, dtype=np.float64)[rows, cols])
    depth = np.where(np.isfinite(depth), depth, 0.0)
    keep = depth > 0
    if not keep.any():
        return None
    rows, cols, depth = rows[keep], cols[keep], depth[keep]
    n_ang = dmap.angle_bins
    sign = -1.0 if rng.kind == DENT else 1.0  # the measured surface's side of the nominal
    radius = float(dmap.radius)
    z_edges = np.asarray(dmap.z_edges, dtype=np.float64)
    cell = {(int(i), int(j)): float(h) for i, j, h in zip(rows, cols, depth, strict=True)}

    def height(i: int, j: int) -> float:
        return cell.get((i, j % n_ang), 0.0)

    vertex_index: dict[tuple[int, int, float], int] = {}
    vertices: list[tuple[float, float, float]] = []

    def vertex(ci: int, cj: int, level: float) -> int:
        """Corner (ci, cj) of the grid at ``level`` beyond the nominal, toward the measured
        surface."""
        key = (ci, cj % n_ang, level)
        if key not in vertex_index:
            theta = 2.0 * math.pi * (cj % n_ang) / n_ang
            r = radius + sign * level
            vertex_index[key] = len(vertices)
            vertices.append((r * math.cos(theta), r * math.sin(theta), float(z_edges[ci])))
        return vertex_index[key]

    def corner_levels(ci: int, cj: int) -> list[float]:
        """Every depth the columns around a grid corner reach (0 included), ascending."""
        return sorted({0.0, height(ci - 1, cj - 1), height(ci - 1, cj), height(ci, cj - 1),
                       height(ci, cj)})

    triangles: list[list[int]] = []

    def triangle(loop: list[int], outward: np.ndarray) -> None:
        """One triangle, wound so that its normal points along ``outward``."""
        p0, p1, p2 = (np.array(vertices[k]) for k in loop)
        if float(np.cross(p1 - p0, p2 - p0) @ outward) < 0:
            loop = loop[::-1]
        triangles.append(loop)

    def radial(j: float) -> np.ndarray:
        theta = 2.0 * math.pi * j / n_ang
        return np.array([math.cos(theta), math.sin(theta), 0.0])

    def wall(a: tuple[int, int], b: tuple[int, int], lo: float, hi: float,
             outward: np.ndarray) -> None:  # fmt: skip
        """The wall on grid edge a-b between depths lo < hi, its two vertical sides split at
        every depth their corners meet (so it shares each edge with the walls and faces
        beside it), triangulated as a ladder between the two sides."""
        levels_a = [x for x in corner_levels(*a) if lo <= x <= hi]
        levels_b = [x for x in corner_levels(*b) if lo <= x <= hi]
        side_a = [vertex(*a, x) for x in levels_a]
        side_b = [vertex(*b, x) for x in levels_b]
        i = k = 0
        while i < len(side_a) - 1 or k < len(side_b) - 1:
            if k == len(side_b) - 1 or (i < len(side_a) - 1
                                        and levels_a[i + 1] <= levels_b[k + 1]):
                triangle([side_a[i], side_b[k], side_a[i + 1]], outward)
                i += 1
            else:
                triangle([side_a[i], side_b[k], side_b[k + 1]], outward)
                k += 1

    z_out = np.array([0.0, 0.0, 1.0])
    n_rows = len(z_edges) - 1
    for (i, j), h in cell.items():
        mid = radial(j + 0.5)
        # The column's face on the nominal and its face at the measured depth.
        corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
        for level, outward in ((0.0, -sign * mid), (h, sign * mid)):
            quad = [vertex(ci, cj, level) for ci, cj in corners]
            triangle(quad[:3], outward)
            triangle([quad[0], quad[2], quad[3]], outward)
        # Walls toward each neighbour whose column is shallower (the deeper one owns the wall,
        # so each is made once).
        for (ni, nj), edge, outward in (
            ((i - 1, j), ((i, j), (i, j + 1)), -z_out),
            ((i + 1, j), ((i + 1, j), (i + 1, j + 1)), z_out),
            ((i, j - 1), ((i, j), (i + 1, j)), -np.cross(z_out, radial(j))),
            ((i, j + 1), ((i, j + 1), (i + 1, j + 1)), np.cross(z_out, radial(j + 1))),
        ):
            other = height(ni, nj) if 0 <= ni < n_rows else 0.0
            if other < h:
                wall(edge[0], edge[1], other, h, outward)
    return RepairMesh(np.array(vertices, dtype=np.float64),
                      np.array(triangles, dtype=np.int64).reshape(-1, 3))


def write_ply_mesh(mesh: RepairMesh, path: str | Path) -> Path:
    """Write the mesh as binary PLY (``plyfile``): vertex x y z (float64, metres), faces."""
    import plyfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    verts = np.empty(len(mesh.vertices), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    verts["x"], verts["y"], verts["z"] = mesh.vertices.T
    faces = np.empty(len(mesh.triangles), dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = mesh.triangles
    plyfile.PlyData([plyfile.PlyElement.describe(verts, "vertex"),
                     plyfile.PlyElement.describe(faces, "face")],
                    comments=["damage_inspection repair mesh, part frame, metres"]).write(
        str(path))
    return path


def write_stl(mesh: RepairMesh, path: str | Path, scale: float = 1e3) -> Path:
    """Write the mesh as binary STL, in millimetres by default (``scale`` per metre), as CAM
    software reads STL."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tri = mesh.vertices[mesh.triangles] * scale
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    record = np.zeros(len(tri), dtype=[("normal", "<f4", (3,)), ("v", "<f4", (3, 3)),
                                       ("attr", "<u2")])  # fmt: skip
    record["normal"], record["v"] = normal, tri
    header = b"damage_inspection repair mesh, part frame, mm".ljust(80, b" ")
    path.write_bytes(header + np.uint32(len(tri)).tobytes() + record.tobytes())
    return path
