"""Tests of `damage-inspect simulate` and `damage-inspect convert` (cli_scan)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.cli.main import main
from damage_inspection.io.scan_bags import read_scan_lines

REPO = Path(__file__).resolve().parents[1]


def _cli(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=60)


def test_simulate_writes_bag_truth_and_summary(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "scan.mcap"
    rc = main(["simulate", "--out", str(out), "--seed", "5", "--points", "8000",
               "--passes", "2", "--tilt-deg", "20", "--azimuth-deg", "30",
               "--damage", "dent:z=20,angle=90,width=4.05,height=4,depth=0.8",
               "--damage", "gouge:z=10,angle=0,length=6,width=1,depth=0.2",
               "--noise-um", "5"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "2 damage(s)" in text and "#0 dent z 18.00-22.00 mm" in text
    assert "0.800 mm deep" in text and "axis tilted 20.0 deg" in text
    doc = json.loads((tmp_path / "scan.truth.json").read_text())
    got = read_scan_lines(out)
    assert f"{got.n_points:,} points" in text
    assert got.complete and got.truth is not None and got.scan_id == "scan"
    dent, gouge = doc["ranges"]
    assert (dent["z_start_mm"], dent["z_end_mm"], dent["max_depth_mm"]) == (18.0, 22.0, 0.8)
    half = math.degrees(2.025 / 12.51)
    assert dent["angle_start_deg"] == pytest.approx(90 - half, abs=1e-3)
    assert gouge["angle_end_deg"] < gouge["angle_start_deg"]  # around angle 0
    simrec = doc["simulation"]
    assert simrec["seed"] == 5 and simrec["scan"]["noise_sigma_um"] == 5.0
    assert simrec["damages"][1]["kind"] == "gouge"
    np.testing.assert_allclose(doc["part"]["axis_direction"][2], math.cos(math.radians(20)),
                               atol=1e-6)


def test_simulate_is_deterministic(tmp_path: Path) -> None:
    args = ["simulate", "--seed", "9", "--points", "3000", "--random-damages", "3"]
    assert main([*args, "--out", str(tmp_path / "a.mcap")]) == 0
    assert main([*args, "--out", str(tmp_path / "b.mcap")]) == 0
    a, b = read_scan_lines(tmp_path / "a.mcap"), read_scan_lines(tmp_path / "b.mcap")
    assert len(a.lines) == len(b.lines)
    np.testing.assert_array_equal(a.points(), b.points())
    ja = json.loads((tmp_path / "a.truth.json").read_text())
    jb = json.loads((tmp_path / "b.truth.json").read_text())
    assert ja["ranges"] == jb["ranges"] and len(ja["ranges"]) == 3


@pytest.mark.parametrize(("mode", "extra", "n_ranges"), [
    ("random", ["--points", "5000"], 1),
    ("random", ["--points", "2000", "--no-damage"], 0),
    ("ordered", ["--points-per-line", "200", "--line-spacing-mm", "0.5"], 2),
    ("ordered", ["--damage", "flat:z=5,angle=90,height=2,depth=0.5"], 1),
])
def test_simulate_thesis_modes(tmp_path: Path, mode: str, extra: list[str],
                               n_ranges: int) -> None:
    out = tmp_path / f"{mode}.mcap"
    assert main(["simulate", "--mode", mode, "--out", str(out), *extra]) == 0
    doc = json.loads((tmp_path / f"{mode}.truth.json").read_text())
    got = read_scan_lines(out)
    assert len(doc["ranges"]) == n_ranges and doc["simulation"]["mode"] == mode
    assert (doc["part"]["radius_mm"], doc["part"]["length_mm"]) == (5.0, 10.0)
    if mode == "random":
        assert got.n_points == int(extra[1])
    elif "--points-per-line" in extra:
        assert got.n_points == 21 * 200 + 2 * 10 * 200  # side rings + both end faces
    else:
        (flat,) = doc["ranges"]
        assert (flat["z_start_mm"], flat["z_end_mm"], flat["max_depth_mm"]) == (4.0, 6.0, 0.5)


@pytest.mark.parametrize(("args", "says"), [
    (["--radius-mm", "-5"], "--radius-mm must be > 0 mm, got -5"),
    (["--damage", "dent:z=40,angle=90,width=3,height=3,depth=0.3"], "beyond the part (0..35"),
    (["--damage", "dent:z=20,angle=90,width=3,height=3,depth=13"],
     "depth 13 mm must be < the radius 12.51 mm"),
])
def test_impossible_simulate_parameters_exit_2(tmp_path: Path, args: list[str],
                                               says: str) -> None:
    res = _cli("simulate", "--out", tmp_path / "x.mcap", *args, cwd=tmp_path)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("damage-inspect simulate: error:")
    assert says in lines[0]
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(("args", "says"), [
    (["--damage", "crack:z=1,angle=2"], "kind must be one of"),
    (["--damage", "dent:z=10"], "angle= is required"),
    (["--damage", "dent:z=10,angle=3,colour=red"], "expected key=value"),
    (["--damage", "flat:z=10,angle=3,width=2"], "flat takes no 'width'"),
    (["--damage", "flat:z=10,angle=3,height=2,depth=20"], "must be in (0, the radius"),
    (["--damage", "dent:z=1x,angle=3"], "is not a number"),
    (["--tilt-deg", "95"], "--tilt-deg must be in [0, 90)"),
    (["--noise-um", "-1"], "--noise-um"),
    (["--outliers", "0.9"], "--outliers must be in [0, 0.5]"),
    (["--points-per-line", "9000", "--points", "1000"], "points_per_line must be in [2, 7520]"),
    (["--mode", "ordered", "--noise-um", "5"], "--mode ordered takes no --noise-um"),
    (["--mode", "ordered", "--damage", "dent:z=5,angle=90,width=1,height=1,depth=0.1"],
     "cuts only flats"),
    (["--mode", "random", "--passes", "2"], "takes no --passes"),
    (["--seed", "-3"], "--seed must be >= 0"),
    (["--mode", "random", "--thesis-damage", "z=30"], "must lie on the part (0..10 mm)"),
    (["--mode", "random", "--thesis-damage", "angle_start=10,angle_end=5"],
     "0 < angle_end - angle_start < 360"),
])
def test_bad_simulate_options_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], says: str,
) -> None:
    assert main(["simulate", "--out", str(tmp_path / "x.mcap"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err


def test_convert_counts_junk_lines(tmp_path: Path) -> None:
    pts = np.random.default_rng(2).uniform(-10, 10, size=(500, 3))
    src = tmp_path / "export.txt"
    rows = [f"{x:.5f} {y:.5f} {z:.5f}" for x, y, z in pts]
    rows[100:100] = ["-- scan pass 2 --", "nan nan nan"]
    src.write_text("Scanner export v2\nunits: inch\n" + "\n".join(rows) + "\nEND\n")
    res = _cli("convert", src, "--out", tmp_path / "out.mcap", "--units", "in",
               "--scan-id", "part-7", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "500 points in 1 lines" in res.stdout
    assert "skipped 4 junk line(s)" in res.stdout and "dropped 1 non-finite" in res.stdout
    got = read_scan_lines(tmp_path / "out.mcap")
    assert got.scan_id == "part-7" and got.complete and got.n_points == 500
    np.testing.assert_allclose(got.points(), pts * 0.0254, atol=2e-7)


@pytest.mark.parametrize(("name", "content", "says"), [
    ("empty.xyz", b"", "empty.xyz"),
    ("garbage.pcd", b"\x00\x01garbage that is no PCD header\n" * 4, "bad PCD header"),
    ("missing.xyz", None, "no such file"),
])
def test_convert_bad_input_exit_2(tmp_path: Path, name: str, content: bytes | None,
                                  says: str) -> None:
    if content is not None:
        (tmp_path / name).write_bytes(content)
    res = _cli("convert", tmp_path / name, "--out", tmp_path / "o.mcap", cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert name in line and says in line
