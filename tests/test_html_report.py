"""The HTML inspection report, rendered in a real headless browser (Chromium) and checked on
its screenshot: the verdict banner, the deviation map, the ranges, nothing fetched."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.io.html_report import VERDICT_COLOURS

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "validation_part.mcap"  # dents of 0.50 and 0.80 mm


def _browser() -> str:
    for name in ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    if os.environ.get("CI"):
        pytest.fail("no Chromium: scripts/install-browser.sh installs chromium-headless-shell")
    pytest.skip("no Chromium on this machine: scripts/install-browser.sh (run by scripts/test.sh "
                "as root) installs it; under CI=true its absence fails this test instead")


def _detect(tmp_path: Path, *args: str) -> tuple[int, dict, str]:
    html_path = tmp_path / "report.html"
    res = subprocess.run([sys.executable, "-m", "damage_inspection.cli.main", "detect", str(BAG),
                          "--report", str(tmp_path / "r.json"), "--html", str(html_path),
                          *args], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert res.returncode in (0, 1), res.stderr
    return res.returncode, json.loads((tmp_path / "r.json").read_text()), html_path.read_text()


def _screenshot(tmp_path: Path, page: Path) -> np.ndarray:
    """The page as Chromium draws it, (H, W, 3) uint8."""
    from matplotlib.image import imread

    shot = tmp_path / "shot.png"
    res = subprocess.run(
        [_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
         f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
         "--window-size=1300,2400", page.as_uri()],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    return (imread(shot)[..., :3] * 255).round().astype(np.uint8)


def _pixels_of(image: np.ndarray, hex_colour: str, tol: int = 3) -> int:
    rgb = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(image.astype(int) - rgb).max(axis=-1) <= tol).sum())


@pytest.fixture(scope="module")
def failed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, dict, str]:
    tmp = tmp_path_factory.mktemp("fail")
    code, report, page = _detect(tmp, "--tolerance", "0.6")
    return tmp, code, report, page


def test_the_page_is_self_contained_and_lists_every_range(failed) -> None:
    _, code, report, page = failed
    assert code == 1 and report["verdict"]["part"] == "fail"
    # Nothing that a browser would fetch: no script, style sheet, font or remote image.
    assert not re.search(r"<(script|link|iframe)\b", page)
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", page)
    assert "url(" not in page
    assert page.count('src="data:image/png;base64,') == 1
    rows = re.findall(r"<tr( class=\"out\")?><td>(\d+)</td><td class=\"text\">(dent|bump)", page)
    assert sorted(int(r[1]) for r in rows) == sorted(r["id"] for r in report["ranges"])
    assert [int(r[1]) for r in rows if r[0]] == report["verdict"]["out_of_tolerance"]
    for rng in report["ranges"]:
        assert f"{rng['max_depth_mm']:.4f}" in page and f"{rng['volume_mm3']:.4f}" in page
    for warning in report["warnings"]:
        assert warning.replace("'", "&#x27;") in page
    assert report["tool"]["version"] in page and report["model"]["sha256"] in page


def test_chromium_draws_the_fail_banner_and_the_map(failed) -> None:
    tmp, _, _, _ = failed
    image = _screenshot(tmp, tmp / "report.html")
    assert image.shape[0] >= 2000 and image.shape[1] >= 1200
    # The banner: a wide block of the fail colour, none of the pass colour.
    assert _pixels_of(image, VERDICT_COLOURS["fail"]) > 30_000
    assert _pixels_of(image, VERDICT_COLOURS["pass"]) == 0
    # The map was decoded and drawn: saturated blue of the colour scale's dent end (RdBu_r)
    # where the 0.8 mm dent exceeds the +-0.9 mm scale's inner part, and the grey of the
    # near-zero surface over most of the map.
    r, g, b = (image[..., k].astype(int) for k in range(3))
    deep_blue = (b > 120) & (r < 60) & (g < 110)
    assert deep_blue.sum() > 100
    near_zero = (np.abs(r - g) < 8) & (np.abs(g - b) < 8) & (r > 225) & (r < 252)
    assert near_zero.sum() > 100_000


def test_a_passing_part_gets_the_pass_banner(tmp_path: Path) -> None:
    code, report, page = _detect(tmp_path, "--tolerance", "0.9")
    assert code == 0 and report["verdict"]["part"] == "pass" and ">OUT<" not in page
    image = _screenshot(tmp_path, tmp_path / "report.html")
    assert _pixels_of(image, VERDICT_COLOURS["pass"]) > 30_000
    assert _pixels_of(image, VERDICT_COLOURS["fail"]) == 0


def test_without_a_tolerance_the_page_says_so(tmp_path: Path) -> None:
    code, report, page = _detect(tmp_path)
    assert code == 1 and "verdict" not in report  # damage found
    assert "NO TOLERANCE GIVEN" in page and "<h2>Tolerance</h2>" not in page
