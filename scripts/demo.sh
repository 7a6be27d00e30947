#!/usr/bin/env bash
# The README's main-job command: sets up (idempotent), then runs the node suite on the bundled
# demo scan and prints the damage it found. Extra arguments go to `damage-inspect run`
# (e.g. scripts/demo.sh bags/several_damages.mcap --rate 5).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup.sh"
venv="${DAMAGE_INSPECTION_VENV:-$root/.venv}"
cd "$root"
# --isolated: the demo claims a free domain on this host, so it cannot meet other ROS software
# (without it, `damage-inspect run` uses the caller's ROS_DOMAIN_ID and discovery settings).
exec "$venv/bin/damage-inspect" run --isolated "$@"
