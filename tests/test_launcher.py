"""The rclpy-only launcher: a node that keeps dying is restarted a few times, then counted as
down for good, and ``damage-inspect launch`` ends with an error instead of running on without
it (every later scan would get no report)."""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import yaml

from damage_inspection.ros.launcher import Launcher, NodeSpec, main


def _crashing_package(tmp_path: Path) -> dict[str, str]:
    """A package ``crashpkg`` whose node ``crasher`` exits with status 3 at once."""
    nodes = tmp_path / "crashpkg" / "nodes"
    nodes.mkdir(parents=True)
    (tmp_path / "crashpkg" / "__init__.py").write_text("")
    (nodes / "__init__.py").write_text("")
    (nodes / "crasher.py").write_text("import sys\nsys.exit(3)\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), env.get("PYTHONPATH", "")])
    return env


def test_a_node_that_keeps_dying_is_given_up_after_its_restarts(tmp_path: Path) -> None:
    env = _crashing_package(tmp_path)
    params = tmp_path / "params.yaml"
    params.write_text("{}\n")
    out = io.StringIO()
    launcher = Launcher([NodeSpec("crasher", "crasher", package="crashpkg")], params, env=env,
                        out=out, max_restarts=2, restart_delay_s=0.05)
    launcher.start()
    try:
        deadline = time.monotonic() + 60
        while not launcher.lost() and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        launcher.stop()
    assert launcher.lost() == ["crasher"]
    assert launcher.restarts() == {"crasher": 2}
    assert "gave up after 2 restarts" in out.getvalue()


def test_launch_ends_with_an_error_when_the_suite_is_not_whole(tmp_path: Path, capsys,
                                                                monkeypatch) -> None:
    env = _crashing_package(tmp_path)
    monkeypatch.setenv("PYTHONPATH", env["PYTHONPATH"])
    table = tmp_path / "nodes.yaml"
    table.write_text(yaml.safe_dump({"nodes": [
        {"name": "crasher", "package": "crashpkg", "executable": "crasher", "respawn": False}]}))
    params = tmp_path / "params.yaml"
    params.write_text("{}\n")
    t0 = time.monotonic()
    assert main(["--nodes", str(table), "--params", str(params)]) == 1
    assert time.monotonic() - t0 < 60
    assert "crasher down for good; the suite is not whole" in capsys.readouterr().err
