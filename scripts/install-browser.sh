#!/usr/bin/env bash
# Installs the headless Chromium that tests/test_html_report.py draws the HTML inspection report
# with (the product itself never needs a browser). Debian's package, pinned; when the archive
# has moved on past the pin (a security update replaces the old build), the current build.
# Idempotent; does nothing where a Chromium is already on PATH.
set -euo pipefail
pin="150.0.7871.100-1~deb12u1"
say() { echo "[browser] $*" >&2; }
for name in chromium-headless-shell chromium chromium-browser google-chrome; do
  if command -v "$name" >/dev/null 2>&1; then
    exit 0
  fi
done
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  say "no Chromium and no apt-get as root: the HTML report's browser test will be skipped" \
      "(under CI=true it fails); install chromium-headless-shell to run it"
  exit 0
fi
say "installing chromium-headless-shell (apt-get, about 90 MB)"
export DEBIAN_FRONTEND=noninteractive
if ! apt-get update -qq; then
  say "apt-get update failed: the HTML report's browser test cannot run (under CI=true it fails)"
  exit 0
fi
if ! apt-get install -y -qq --no-install-recommends "chromium-headless-shell=$pin" >/dev/null 2>&1; then
  say "version $pin is no longer in the archive; installing its current build"
  apt-get install -y -qq --no-install-recommends chromium-headless-shell >/dev/null \
    || say "could not install chromium-headless-shell: the HTML report's browser test cannot run"
fi
