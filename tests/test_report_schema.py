"""Every REPORT.json the tool writes, and every bundled truth file, validates against
docs/report.schema.json; a report says how it was made (layout and tool version, model hash,
time, units, parameters)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCHEMA = json.loads((ROOT / "docs" / "report.schema.json").read_text())


def _validate(document: dict) -> None:
    import jsonschema

    jsonschema.validate(document, SCHEMA, format_checker=jsonschema.FormatChecker())


def test_the_schema_is_a_valid_schema() -> None:
    import jsonschema

    jsonschema.Draft202012Validator.check_schema(SCHEMA)


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "bags").glob("*.truth.json")))
def test_every_truth_file_validates(name) -> None:
    _validate(json.loads((ROOT / "bags" / name).read_text()))


def test_a_report_from_detect_validates_and_says_how_it_was_made(tmp_path) -> None:
    import hashlib

    from damage_inspection import __version__
    from damage_inspection.detect.classifier import DEFAULT_MODEL

    out = tmp_path / "r.json"
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect",
                          str(ROOT / "bags" / "validation_part.mcap"), "--report", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stderr  # damage found: exit 1 without a tolerance too
    report = json.loads(out.read_text())
    _validate(report)
    assert report["schema_version"] == 1 and report["tool"]["version"] == __version__
    assert report["model"]["sha256"] == hashlib.sha256(DEFAULT_MODEL.read_bytes()).hexdigest()
    assert report["units"]["length"] == "mm" and report["parameters_si"]["slice_pitch"] == 5e-5
    assert report["resolution"]["slice_pitch_mm"] == report["slice_pitch_mm"]
    assert report["resolution"]["axial_mm"] >= report["slice_pitch_mm"]
    # A report without a part (a file with no cylinder) validates too.
    flat = tmp_path / "flat.xyz"
    flat.write_text("".join(f"{x} {y} 0\n" for x in range(30) for y in range(30)))
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect",
                          str(flat), "--report", str(tmp_path / "f.json")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 3, res.stderr  # no part: not inspected
    _validate(json.loads((tmp_path / "f.json").read_text()))


def test_a_report_that_breaks_the_layout_does_not_validate() -> None:
    import jsonschema

    bad = json.loads((ROOT / "bags" / "validation_part.truth.json").read_text())
    bad["ranges"][0]["kind"] = "crack"
    with pytest.raises(jsonschema.ValidationError):
        _validate(bad)


def test_the_cli_says_its_version() -> None:
    from damage_inspection import __version__

    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "--version"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == f"damage-inspect {__version__}"


def test_a_tolerance_turns_a_report_into_a_verdict_and_an_exit_status(tmp_path) -> None:
    bag = str(ROOT / "bags" / "validation_part.mcap")  # dents of 0.50 and 0.80 mm
    runs = {}
    for args in (["--tolerance", "0.9"], ["--tolerance", "0.6"],
                 ["--tolerance-dent", "0.4", "--tolerance-bump", "1", "--min-area-mm2", "6"]):
        out = tmp_path / f"{len(runs)}.json"
        res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect", bag,
                              "--report", str(out), *args],
                             capture_output=True, text=True, timeout=300)
        report = json.loads(out.read_text())
        _validate(report)
        runs[" ".join(args)] = (res.returncode, report["verdict"])
    assert runs["--tolerance 0.9"][0] == 0 and runs["--tolerance 0.9"][1]["part"] == "pass"
    code, v = runs["--tolerance 0.6"]
    assert code == 1 and v["part"] == "fail" and v["out_of_tolerance"] == [1]  # the 0.8 mm one
    # 0.4 mm for dents, but only over 6 mm2: the 0.5 mm dent (5.4 mm2) stays within.
    code, v = runs["--tolerance-dent 0.4 --tolerance-bump 1 --min-area-mm2 6"]
    assert code == 1 and v["out_of_tolerance"] == [1] and v["tolerance_mm"]["dent"] == 0.4


def test_a_tolerance_file_judges_each_range_by_its_zone(tmp_path) -> None:
    # The 0.5 mm dent lies at z 1.8-4.7 mm, 245-255 deg; the 0.8 mm one at z 18.6-21 mm.
    bag = str(ROOT / "bags" / "validation_part.mcap")
    zones = tmp_path / "tolerance.yaml"
    zones.write_text("tolerance_mm: 0.9\nzones:\n"
                     "  - {name: seat, z_mm: [0, 6], angle_deg: [200, 300], dent_mm: 0.3}\n"
                     "  - {name: far side, z_mm: [0, 6], angle_deg: [0, 90], dent_mm: 0.01}\n")
    out = tmp_path / "r.json"
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect", bag,
                          "--report", str(out), "--tolerance", str(zones)],
                         capture_output=True, text=True, timeout=300)
    report = json.loads(out.read_text())
    _validate(report)
    v = report["verdict"]
    assert res.returncode == 1 and v["part"] == "fail", res.stderr
    judged = {j["zone"]: j for j in v["ranges"]}
    (seat_id,) = [r["id"] for r in report["ranges"] if r["z_start_mm"] < 6]
    assert v["out_of_tolerance"] == [seat_id]
    assert judged["seat"]["limit_mm"] == 0.3 and not judged["seat"]["in_tolerance"]
    assert judged["default"]["limit_mm"] == 0.9 and judged["default"]["in_tolerance"]
    assert [z["name"] for z in v["zones"]] == ["seat", "far side"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("tolerance_mm: 0.9\nzones:\n  - {name: seat, z: [0, 6]}\n")
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect", bag,
                          "--report", str(out), "--tolerance", str(bad)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "bad.yaml zone 0: unknown keys ['z']" in res.stderr


def test_no_part_is_not_inspected_rather_than_passed() -> None:
    from damage_inspection.core.report import DamageReportData, PartEstimate
    from damage_inspection.core.tolerance import (
        EXIT_NOT_INSPECTED,
        Tolerance,
        verdict,
        verdict_exit_status,
    )

    empty = DamageReportData(scan_id="s", part=PartEstimate(radius=0.0))
    v = verdict(empty, Tolerance(dent=1e-4, bump=1e-4))
    assert v["part"] == "not inspected" and verdict_exit_status(v["part"]) == EXIT_NOT_INSPECTED
    with pytest.raises(ValueError, match="dent"):
        verdict(empty, Tolerance(dent=-1.0, bump=0.0))


def test_the_report_to_standard_output_and_the_ranges_as_csv(tmp_path) -> None:
    import csv

    csv_path = tmp_path / "ranges.csv"
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect",
                          str(ROOT / "bags" / "validation_part.mcap"), "--report", "-",
                          "--csv", str(csv_path), "--tolerance", "0.6"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stderr  # the 0.8 mm dent is out of tolerance
    report = json.loads(res.stdout)  # nothing but the JSON on standard output
    _validate(report)
    assert "report: standard output" in res.stderr and "verdict: fail" in res.stderr
    rows = list(csv.DictReader(csv_path.open()))
    assert [r["id"] for r in rows] == [str(r["id"]) for r in report["ranges"]]
    assert [r["in_tolerance"] for r in rows] == ["true", "false"]
    assert float(rows[1]["max_depth_mm"]) == report["ranges"][1]["max_depth_mm"]


def test_detect_talks_as_asked_and_its_help_shows_the_defaults(tmp_path) -> None:
    cli = [sys.executable, "-m", "damage_inspection.cli.main"]
    bag = str(ROOT / "bags" / "undamaged_part.mcap")
    quiet = subprocess.run([*cli, "detect", bag, "--report", str(tmp_path / "q.json"),
                            "--quiet"], capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == ""
    assert json.loads((tmp_path / "q.json").read_text())["scan_id"] == "undamaged_part"
    verbose = subprocess.run([*cli, "detect", bag, "--report", str(tmp_path / "v.json"),
                              "--verbose"], capture_output=True, text=True, timeout=300)
    assert verbose.returncode == 0
    assert "resolution: slice_pitch_mm 0.05" in verbose.stdout
    assert "parameters: " in verbose.stdout and "evidence_alpha 0.01" in verbose.stdout
    both = subprocess.run([*cli, "detect", bag, "--report", "-", "--quiet", "--verbose"],
                          capture_output=True, text=True, timeout=60)
    assert both.returncode == 2 and "not allowed with" in both.stderr
    helped = subprocess.run([*cli, "detect", "--help"], capture_output=True, text=True,
                            timeout=60)
    text = " ".join(helped.stdout.split())
    assert "slice thickness, mm (default: 0.05)" in text and "(default: auto)" in text
    assert "(default: None)" not in text
