"""A launcher that needs only rclpy's own dependencies (PyYAML) and the standard library.

The pip route has no ``launch``/``launch_ros``. This starts each node of the node table
(``launch_scripts/nodes.yaml``) as its own process with the YAML parameter file, prefixes and
forwards their output, restarts a node that dies (``respawn``), and stops them all cleanly:
SIGINT, then SIGTERM, then SIGKILL, each after a grace period.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import yaml

LAUNCH_DIR = Path(__file__).resolve().parents[4] / "launch_scripts"


@dataclass
class NodeSpec:
    """One row of the node table."""

    name: str
    executable: str
    package: str = "damage_inspection"
    respawn: bool = True
    extra_args: list[str] = field(default_factory=list)


def _launch_dir() -> Path:
    """``launch_scripts/`` of this checkout, or ``share/damage_inspection/launch`` installed."""
    if (LAUNCH_DIR / "nodes.yaml").is_file():
        return LAUNCH_DIR
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("damage_inspection")) / "launch"


def default_node_table() -> Path:
    """The node table ``nodes.yaml``."""
    return _launch_dir() / "nodes.yaml"


def default_params_file() -> Path:
    """The parameter file ``params.yaml``."""
    return _launch_dir() / "params.yaml"


def load_node_table(path: str | Path) -> list[NodeSpec]:
    """Read the node table; raises ValueError naming the file on a malformed table."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
        specs = [
            NodeSpec(
                name=str(row["name"]),
                executable=str(row["executable"]),
                package=str(row.get("package", "damage_inspection")),
                respawn=bool(row.get("respawn", True)),
                extra_args=[str(a) for a in row.get("args", [])],
            )
            for row in data["nodes"]
        ]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a node table ({exc})") from exc
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: node names must be unique, got {names}")
    return specs


def _format_value(value: Any) -> str:
    """A parameter value as ``--ros-args -p name:=value`` expects it (YAML syntax)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def normalise_namespace(namespace: str) -> str:
    """``namespace`` as an absolute ROS namespace (``arm1`` -> ``/arm1``; empty -> ``/``).

    Raises ValueError naming what is wrong with it (rclpy's own check).
    """
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    ns = "/" + namespace.strip().strip("/")
    try:
        validate_namespace(ns)
    except InvalidNamespaceException as exc:
        raise ValueError(f"namespace {namespace!r}: {str(exc).splitlines()[0]}") from None
    return ns


class _Managed:
    """A node process and its bookkeeping."""

    def __init__(self, spec: NodeSpec) -> None:
        self.spec = spec
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self.exit_codes: list[int] = []
        self.reader: threading.Thread | None = None
        self.lost = False  # down for good (given up, or no respawn)


class Launcher:
    """Start, watch, restart and stop the nodes of a node table.

    Parameters
    ----------
    specs : list of NodeSpec
    params_file : path
        ROS 2 parameter YAML passed to every node (``--params-file``).
    overrides : dict, optional
        ``{node_name: {parameter: value}}`` applied after the file (``-p``).
    env : dict, optional
        Environment of the node processes (default: this one).
    namespace : str
        Namespace every node starts in (``arm1`` or ``/arm1``; empty: the root), so that two
        suites share a domain: their topics (relative names) and node names are apart.
    out : text stream
        Where prefixed node output goes.
    on_line : callable, optional
        Called with ``(node_name, line)`` for every output line (the CLI watches logs).
    max_restarts : int
        Restarts allowed per node before the launcher gives up on it.
    """

    def __init__(
        self,
        specs: list[NodeSpec],
        params_file: str | Path,
        overrides: dict[str, dict[str, Any]] | None = None,
        env: dict[str, str] | None = None,
        out: TextIO = sys.stdout,
        on_line: Callable[[str, str], None] | None = None,
        max_restarts: int = 5,
        restart_delay_s: float = 0.5,
        namespace: str = "",
    ) -> None:
        self._namespace = normalise_namespace(namespace)
        if max_restarts < 0:
            raise ValueError(f"max_restarts must be >= 0, got {max_restarts}")
        self._nodes = {s.name: _Managed(s) for s in specs}
        self._params_file = Path(params_file)
        self._overrides = overrides or {}
        self._env = dict(os.environ if env is None else env)
        self._env["PYTHONUNBUFFERED"] = "1"
        # Seven node processes share the cores: one BLAS thread each avoids oversubscription.
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            self._env.setdefault(var, "1")
        self._out = out
        self._on_line = on_line
        self._max_restarts = max_restarts
        self._restart_delay_s = restart_delay_s
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._watcher: threading.Thread | None = None
        self._width = max((len(n) for n in self._nodes), default=8)

    # -- public ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start every node and the watcher that restarts dead ones."""
        for managed in self._nodes.values():
            self._spawn(managed)
        self._watcher = threading.Thread(target=self._watch, name="launcher-watch", daemon=True)
        self._watcher.start()

    def pid(self, name: str) -> int | None:
        """PID of a node's current process (None when not running)."""
        proc = self._nodes[name].proc
        return proc.pid if proc is not None and proc.poll() is None else None

    def restarts(self) -> dict[str, int]:
        """How often each node was restarted."""
        return {name: m.restarts for name, m in self._nodes.items()}

    def lost(self) -> list[str]:
        """Nodes that are down for good: given up after their restarts, or exited without
        respawn (while the launcher was not stopping them). The suite is then not whole."""
        return [n for n, m in self._nodes.items() if m.lost]

    def running(self) -> dict[str, bool]:
        """Whether each node's process is alive."""
        return {n: m.proc is not None and m.proc.poll() is None for n, m in self._nodes.items()}

    def stop(self, grace_s: float = 5.0) -> dict[str, int | None]:
        """Stop all nodes: SIGINT, then SIGTERM, then SIGKILL; returns their exit codes."""
        self._stopping.set()
        procs = [m.proc for m in self._nodes.values() if m.proc is not None]
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            alive = [p for p in procs if p.poll() is None]
            if not alive:
                break
            for proc in alive:
                try:
                    proc.send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace_s
            for proc in alive:
                try:
                    proc.wait(timeout=max(0.05, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for managed in self._nodes.values():
            if managed.reader is not None:
                managed.reader.join(timeout=2.0)
        if self._watcher is not None:
            self._watcher.join(timeout=2.0)
        return {n: (m.proc.returncode if m.proc else None) for n, m in self._nodes.items()}

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- internals ------------------------------------------------------------------------
    def command(self, spec: NodeSpec) -> list[str]:
        """The command line of one node."""
        module = f"{spec.package}.nodes.{spec.executable}"
        cmd = [sys.executable, "-m", module, *spec.extra_args, "--ros-args",
               "-r", f"__node:={spec.name}", "--params-file", str(self._params_file)]
        if self._namespace != "/":
            cmd += ["-r", f"__ns:={self._namespace}"]
        for key, value in self._overrides.get(spec.name, {}).items():
            cmd += ["-p", f"{key}:={_format_value(value)}"]
        return cmd

    def _emit(self, name: str, line: str) -> None:
        with self._lock:
            self._out.write(f"[{name:<{self._width}}] {line}\n")
            self._out.flush()
        if self._on_line is not None:
            self._on_line(name, line)

    def _spawn(self, managed: _Managed) -> None:
        proc = subprocess.Popen(
            self.command(managed.spec),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=self._env,
            # Own session: a terminal's Ctrl-C reaches the launcher, which stops nodes in order.
            start_new_session=True,
        )
        managed.proc = proc
        managed.reader = threading.Thread(
            target=self._forward, args=(managed.spec.name, proc), daemon=True
        )
        managed.reader.start()
        self._emit("launcher", f"started {managed.spec.name} (pid {proc.pid})")

    def _forward(self, name: str, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None  # noqa: S101 - set by Popen(stdout=PIPE)
        for raw in iter(proc.stdout.readline, b""):
            self._emit(name, raw.decode("utf-8", "replace").rstrip())
        proc.stdout.close()

    def _watch(self) -> None:
        while not self._stopping.wait(0.1):
            for managed in self._nodes.values():
                proc = managed.proc
                if proc is None or proc.poll() is None:
                    continue
                code = proc.returncode
                managed.exit_codes.append(code)
                managed.proc = None
                name = managed.spec.name
                if not managed.spec.respawn:
                    managed.lost = True
                    self._emit("launcher", f"{name} exited with status {code} (no respawn)")
                elif managed.restarts >= self._max_restarts:
                    managed.lost = True
                    self._emit("launcher", f"{name} exited with status {code}; "
                               f"gave up after {managed.restarts} restarts")
                else:
                    managed.restarts += 1
                    self._emit("launcher", f"{name} exited with status {code}; restarting "
                               f"({managed.restarts}/{self._max_restarts})")
                    if self._stopping.wait(self._restart_delay_s):
                        return
                    self._spawn(managed)


def main(argv: list[str] | None = None) -> int:
    """``damage-inspect launch``: run the suite until Ctrl-C."""
    import argparse

    parser = argparse.ArgumentParser(prog="damage-inspect launch")
    parser.add_argument("--nodes", type=Path, default=default_node_table())
    parser.add_argument("--params", type=Path, default=default_params_file())
    parser.add_argument("--namespace", default="", help="namespace of every node (e.g. arm1)")
    args = parser.parse_args(argv)
    launcher = Launcher(load_node_table(args.nodes), args.params, namespace=args.namespace)
    launcher.start()
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    while not stop.wait(0.5):
        lost = launcher.lost()
        if lost:
            # A suite with a node down for good gives no report on any later scan: say so and
            # end, rather than run on silently.
            print(f"damage-inspect launch: error: {', '.join(lost)} down for good; the suite "
                  "is not whole, stopping", file=sys.stderr, flush=True)
            launcher.stop()
            return 1
    launcher.stop()
    return 0
