"""ROS environment for the suite's own processes: domain isolation and the ament prefix.

Tests, the CLI's ``run`` and the benchmarks each take a ROS domain of their own (a free one,
held by a lock file for as long as the process lives) and keep DDS discovery on localhost, so
that parallel runs on one machine never see each other. Nothing here imports rclpy.
"""

from __future__ import annotations

import fcntl
import os
import sys
import tempfile
from pathlib import Path
from typing import IO

#: Domains 0-101 map to UDP ports below the Linux ephemeral range for Fast DDS; 0 is the
#: default everyone else uses, so isolated runs take 1..101.
_DOMAIN_RANGE = range(1, 102)
_held_locks: list[IO[str]] = []


def ensure_ament_prefix() -> None:
    """Make the venv prefix visible to ament_index when the wheels' venv is in use.

    With the pip route the interface packages live in ``sys.prefix/share``; a stock ROS install
    has ``AMENT_PREFIX_PATH`` set by its ``setup.bash`` already, and is left alone.
    """
    prefix = sys.prefix
    marker = Path(prefix, "share", "ament_index", "resource_index", "packages")
    if not marker.is_dir():
        return
    current = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if prefix not in current:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([*current, prefix])


def claim_free_domain(lock_dir: str | Path | None = None) -> int:
    """Claim a ROS domain id no other process on this machine holds, and hold it.

    The claim is an exclusive ``flock`` on ``<lock_dir>/damage_inspection_domain_<id>.lock``,
    released when this process exits. Child processes inherit the domain through the
    environment (see :func:`isolated_environment`), not the lock.

    Raises
    ------
    RuntimeError
        When all domains 1..101 are held.
    """
    lock_dir = Path(lock_dir or tempfile.gettempdir())
    start = os.getpid() % len(_DOMAIN_RANGE)
    ids = list(_DOMAIN_RANGE)
    for domain in ids[start:] + ids[:start]:
        handle = open(lock_dir / f"damage_inspection_domain_{domain}.lock", "w")  # noqa: SIM115
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        handle.write(str(os.getpid()))
        handle.flush()
        _held_locks.append(handle)
        return domain
    raise RuntimeError("no free ROS domain id in 1..101: every lock file is held")


def isolated_environment(
    domain_id: int | None = None, base: dict[str, str] | None = None
) -> dict[str, str]:
    """An environment for child processes: own domain, localhost-only discovery.

    Parameters
    ----------
    domain_id : int, optional
        The domain to use; a free one is claimed when None.
    base : dict, optional
        The environment to start from (default: ``os.environ``).
    """
    env = dict(os.environ if base is None else base)
    if domain_id is None:
        domain_id = claim_free_domain()
    if not 0 <= domain_id <= 232:
        raise ValueError(f"domain_id must be in [0, 232], got {domain_id}")
    env["ROS_DOMAIN_ID"] = str(domain_id)
    # Jazzy's way to keep discovery on this host; ROS_LOCALHOST_ONLY is its deprecated form.
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def isolate_this_process(domain_id: int | None = None) -> int:
    """Apply :func:`isolated_environment` to ``os.environ`` (before ``rclpy.init``)."""
    env = isolated_environment(domain_id)
    os.environ.update(env)
    return int(env["ROS_DOMAIN_ID"])
