"""The two packages build unchanged with colcon, as in a stock ROS 2 Jazzy workspace."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def test_colcon_builds_both_packages_from_the_repository_root(tmp_path: Path) -> None:
    colcon = Path(sys.prefix, "bin", "colcon")
    if not colcon.exists():
        pytest.fail(f"colcon is not installed in {sys.prefix}: run scripts/setup.sh")
    # A copy of the workspace as a user would clone it (no venv, no build folders).
    ws = tmp_path / "ws"
    shutil.copytree(
        REPO, ws, ignore=shutil.ignore_patterns(".venv", "build", "install", "log", ".git",
                                                "__pycache__", "*.egg-info", "out")
    )
    env = dict(os.environ)
    # With the pip route the ROS prefix is the venv; a stock install sets this in setup.bash.
    env["AMENT_PREFIX_PATH"] = sys.prefix
    env["CMAKE_PREFIX_PATH"] = sys.prefix
    env["PATH"] = f"{Path(sys.prefix, 'bin')}{os.pathsep}{env['PATH']}"
    result = subprocess.run(
        [str(colcon), "build", "--event-handlers", "console_cohesion+",
         "--cmake-args", f"-DPython3_EXECUTABLE={sys.executable}"],
        cwd=ws, env=env, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    assert "Summary: 2 packages finished" in result.stdout
    install = ws / "install"
    site = install / "damage_inspection_msgs" / "lib" / "python3.11" / "site-packages"
    assert (site / "damage_inspection_msgs" / "msg" / "_damage_report.py").is_file()
    scripts = install / "damage_inspection" / "lib" / "damage_inspection"
    for name in ("scan_replayer", "cleaner", "feature_fitter", "slicer_cwt",
                 "lstm_classifier", "damage_publisher", "inspector", "damage-inspect"):
        assert (scripts / name).is_file(), f"ros2 run would not find {name}"
    launch = install / "damage_inspection" / "share" / "damage_inspection" / "launch"
    for name in ("nodes.yaml", "params.yaml", "damage_inspection.launch.py",
                 "damage_inspection.rviz"):
        assert (launch / name).is_file(), f"ros2 launch would not find {name}"
    marker = install / "damage_inspection" / "share" / "ament_index" / "resource_index"
    assert (marker / "packages" / "damage_inspection").is_file()
    # The colcon-built message package imports from its install tree.
    check = subprocess.run(
        [sys.executable, "-c", "import damage_inspection_msgs.msg as m; "
         "print(m.DamageReport.__module__)"],
        env={**env, "PYTHONPATH": str(site)}, capture_output=True, text=True, cwd=tmp_path,
    )
    assert check.returncode == 0, check.stderr
    assert str(site) in subprocess.run(
        [sys.executable, "-c", "import damage_inspection_msgs; "
         "print(damage_inspection_msgs.__file__)"],
        env={**env, "PYTHONPATH": str(site)}, capture_output=True, text=True, cwd=tmp_path,
    ).stdout
