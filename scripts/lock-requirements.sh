#!/usr/bin/env bash
# Regenerates requirements.lock from requirements.in: installs requirements.in into a scratch
# venv and writes every installed distribution with its exact version. (`pip freeze` is not used
# because it prints some ROS wheels under their import names, e.g. action_msgs for
# ros-action-msgs, which pip then cannot resolve.)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
python3.11 -m venv "$scratch/venv"
"$scratch/venv/bin/python" -m pip install -q -r "$root/requirements.in" 2>&1 \
  | { grep -v "is ignored: it is neither a file nor a directory" || true; } >&2
"$scratch/venv/bin/python" - "$root/requirements.lock" <<'PY'
import sys
from importlib.metadata import distributions

skip = {"pip", "damage-inspection"}
pins = {}
for dist in distributions():
    name = dist.metadata["Name"]
    # The ROS wheels also carry their packages' own egg-info folders; only what pip
    # installed (a dist-info with an INSTALLER file) is a requirement.
    if name.lower() in skip or dist.read_text("INSTALLER") is None:
        continue
    # The local torch build is tagged +cpu; pin the public version the machine's disk serves.
    pins[name.lower()] = f"{name}=={dist.version.split('+')[0]}"
with open(sys.argv[1], "w") as out:
    out.write("# Generated from requirements.in by scripts/lock-requirements.sh: the whole tree.\n")
    out.writelines(line + "\n" for _, line in sorted(pins.items()))
PY
echo "wrote $root/requirements.lock"
