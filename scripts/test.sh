#!/usr/bin/env bash
# The README's test command: sets up (idempotent), lints, and runs the whole test suite.
# Extra arguments go to pytest (e.g. scripts/test.sh -k bag -x).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup.sh"
"$root/scripts/install-browser.sh"
venv="${DAMAGE_INSPECTION_VENV:-$root/.venv}"
cd "$root"
echo "[test] ruff check" >&2
"$venv/bin/ruff" check .
echo "[test] pytest" >&2
exec "$venv/bin/python" -m pytest "$@"
