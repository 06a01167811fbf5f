#!/usr/bin/env bash
# Regenerate the pinned dependency files from pyproject.toml in a throw-away venv:
# requirements.lock (runtime: core + service, what the image installs) and
# requirements-dev.lock (test and lint tools on top).
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/pip" install -q --upgrade pip
"$tmp/venv/bin/pip" install -q '.[service]'
{ echo "# runtime pins; regenerate with scripts/lock.sh"; "$tmp/venv/bin/pip" freeze --exclude slam-service; } > requirements.lock
"$tmp/venv/bin/pip" install -q '.[service,dev]'
{ echo "# test and lint pins on top of requirements.lock; regenerate with scripts/lock.sh"
  "$tmp/venv/bin/pip" freeze --exclude slam-service | grep -vxF -f requirements.lock; } > requirements-dev.lock
wc -l requirements.lock requirements-dev.lock
