"""Shared fixtures: every test run gets its own ROS domain with localhost-only discovery."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from damage_inspection.ros.env import ensure_ament_prefix, isolate_this_process

REPO = Path(__file__).resolve().parents[1]

# Before any test imports rclpy: a domain no other run on this machine holds (a lock file
# held for the life of this pytest process), discovery on localhost only.
DOMAIN_ID = isolate_this_process()
ensure_ament_prefix()


@pytest.fixture(scope="session")
def ros_domain() -> int:
    """The ROS domain id of this test run."""
    return DOMAIN_ID


@pytest.fixture
def child_env() -> dict[str, str]:
    """Environment for node processes started by a test (same isolated domain)."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def start_process(
    child_env: dict[str, str], tmp_path: Path
) -> Iterator[Callable[..., subprocess.Popen]]:
    """Start processes that are ended (SIGINT, then SIGKILL) when the test finishes.

    Output goes to ``tmp_path/<name>.log``; on failure the logs are printed.
    """
    started: list[tuple[subprocess.Popen, Path]] = []

    def start(args: list[str], name: str, **kwargs) -> subprocess.Popen:
        log = tmp_path / f"{name}.log"
        handle = open(log, "w")  # noqa: SIM115 - closed with the process below
        proc = subprocess.Popen(
            [str(a) for a in args],
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=kwargs.pop("env", child_env),
            cwd=kwargs.pop("cwd", tmp_path),
            **kwargs,
        )
        started.append((proc, log))
        return proc

    yield start
    for proc, _log in started:
        if proc.poll() is None:
            proc.send_signal(2)
    deadline = time.monotonic() + 10
    for proc, log in started:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        sys.stdout.write(f"--- {log.name} ---\n{log.read_text()[-3000:]}\n")


def wait_for(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``predicate`` until true, or fail the test naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
