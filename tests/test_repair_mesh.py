"""Tests of damage_inspection.io.repair_mesh: closed meshes of the repair material whose volume
is the report's, written as PLY and STL."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.core.report import BUMP, DENT, DamageRange
from damage_inspection.io.repair_mesh import repair_mesh, write_ply_mesh, write_stl
from tests.synthetic_maps import map_from_residual

ROOT = Path(__file__).resolve().parents[1]


def _range(kind: int, footprint: list[tuple[int, int]], residual: np.ndarray,
           bin_area: float) -> DamageRange:  # fmt: skip
    fp = np.array(footprint)
    volume = float(np.abs(residual[fp[:, 0], fp[:, 1]]).sum() * bin_area)
    return DamageRange(kind=kind, volume=volume, footprint=fp)


def test_one_bin_is_the_exact_prism() -> None:
    residual = np.zeros((10, 360))
    residual[4, 7] = -2e-4
    dmap = map_from_residual(residual, 1e-5)
    mesh = repair_mesh(_range(DENT, [(4, 7)], residual, dmap.bin_area), dmap)
    assert mesh is not None and mesh.boundary_edges() == 0 and len(mesh.triangles) == 12
    r2, r1, d_theta = dmap.radius, dmap.radius - 2e-4, 2 * math.pi / 360
    exact = 0.5 * (r2**2 - r1**2) * math.sin(d_theta) * dmap.slice_pitch  # flat faces
    assert mesh.volume == pytest.approx(exact, rel=1e-9)
    # In the part frame: the bin's corners at z 0.2-0.25 mm, angles 7-8 deg, radii r1..r2.
    radii = np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1])
    assert radii.min() == pytest.approx(r1) and radii.max() == pytest.approx(r2)
    assert mesh.vertices[:, 2].min() == pytest.approx(4 * 5e-5)
    assert np.degrees(np.arctan2(mesh.vertices[:, 1], mesh.vertices[:, 0])).max() == \
        pytest.approx(8.0)


@pytest.mark.parametrize("kind", [DENT, BUMP])
def test_a_ragged_footprint_across_angle_zero_is_closed_and_holds_the_reports_volume(
    kind: int,
) -> None:
    rng = np.random.default_rng(3)
    residual = np.zeros((40, 720))
    sign = -1 if kind == DENT else 1
    footprint = []
    for i in range(5, 30):
        for j in list(range(700, 720)) + list(range(0, 15)):  # wraps through angle 0
            if rng.random() < 0.8:  # holes, islands and saddle corners
                residual[i, j] = sign * rng.choice([1e-4, 2e-4, 2e-4, 5e-4])
                footprint.append((i, j))
    dmap = map_from_residual(residual, 1e-5)
    rng_ = _range(kind, footprint, residual, dmap.bin_area)
    mesh = repair_mesh(rng_, dmap)
    assert mesh.boundary_edges() == 0
    # Curvature: depth / (2 R) = 0.5 mm / 25 mm at most, 2 %; the reports' volume is the bins'
    # depths times their area on the nominal.
    assert mesh.volume == pytest.approx(rng_.volume, rel=0.02)
    assert (mesh.volume > rng_.volume) == (kind == BUMP)  # a bump's bins widen outward
    edges = np.sort(np.concatenate([mesh.triangles[:, [0, 1]], mesh.triangles[:, [1, 2]],
                                    mesh.triangles[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts % 2 == 0)  # every undirected edge has faces on both sides


def test_no_footprint_or_no_depth_gives_no_mesh() -> None:
    residual = np.zeros((10, 360))
    dmap = map_from_residual(residual, 1e-5)
    assert repair_mesh(DamageRange(), dmap) is None
    assert repair_mesh(DamageRange(footprint=np.array([[2, 3]])), dmap) is None


def test_ply_and_stl_files_read_back(tmp_path: Path) -> None:
    import plyfile

    residual = np.zeros((10, 360))
    residual[3:6, 10:14] = -1e-4
    dmap = map_from_residual(residual, 1e-5)
    fp = [(i, j) for i in range(3, 6) for j in range(10, 14)]
    mesh = repair_mesh(_range(DENT, fp, residual, dmap.bin_area), dmap)
    ply = plyfile.PlyData.read(str(write_ply_mesh(mesh, tmp_path / "m.ply")))
    xyz = np.column_stack([ply["vertex"][k] for k in "xyz"])
    np.testing.assert_array_equal(xyz, mesh.vertices)
    np.testing.assert_array_equal(np.vstack(ply["face"]["vertex_indices"]), mesh.triangles)
    stl = write_stl(mesh, tmp_path / "m.stl").read_bytes()
    n = int(np.frombuffer(stl[80:84], "<u4")[0])
    assert n == len(mesh.triangles) and len(stl) == 84 + 50 * n
    rec = np.frombuffer(stl[84:], dtype=[("normal", "<f4", (3,)), ("v", "<f4", (3, 3)),
                                         ("attr", "<u2")])  # fmt: skip
    np.testing.assert_allclose(rec["v"], mesh.vertices[mesh.triangles] * 1e3, rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rec["normal"], axis=1), 1.0, rtol=1e-5)


def test_detect_writes_a_closed_mesh_for_every_range_with_the_reports_volume(
    tmp_path: Path,
) -> None:
    import jsonschema

    out = tmp_path / "r.json"
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect",
                          str(ROOT / "bags" / "several_damages.mcap"), "--report", str(out),
                          "--repair-meshes", str(tmp_path / "meshes")],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert res.returncode == 1, res.stderr  # damage found
    report = json.loads(out.read_text())
    jsonschema.validate(report, json.loads((ROOT / "docs" / "report.schema.json").read_text()))
    meshes = {m["id"]: m for m in report["repair_meshes"]}
    assert sorted(meshes) == [r["id"] for r in report["ranges"]]
    for rng in report["ranges"]:
        m = meshes[rng["id"]]
        assert m["closed"] and m["kind"] == rng["kind"]
        assert m["report_volume_mm3"] == pytest.approx(rng["volume_mm3"], abs=1e-5)
        assert m["volume_mm3"] == pytest.approx(rng["volume_mm3"], rel=0.05)
        assert (tmp_path / "meshes" / m["ply"]).is_file()
        assert (tmp_path / "meshes" / m["stl"]).is_file()


def test_a_scan_id_with_a_dot_keeps_its_name_in_the_mesh_files(tmp_path: Path) -> None:
    from damage_inspection.cli.detect_file import write_repair_meshes
    from damage_inspection.core.report import DamageReportData

    residual = np.zeros((10, 360))
    residual[3:6, 10:14] = -1e-4
    dmap = map_from_residual(residual, 1e-5)
    fp = [(i, j) for i in range(3, 6) for j in range(10, 14)]
    rng = _range(DENT, fp, residual, dmap.bin_area)
    rng.id = 4
    report = DamageReportData(scan_id="part.v2", ranges=[rng])
    (written,) = write_repair_meshes(report, dmap, tmp_path)
    assert (written["ply"], written["stl"]) == ("part.v2_range4.ply", "part.v2_range4.stl")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part.v2_range4.ply",
                                                          "part.v2_range4.stl"]
