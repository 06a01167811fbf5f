#!/usr/bin/env bash
# The project's test command: sets up everything on a fresh machine, then lint, types, tests.
# Idempotent: a second run reuses the virtual environment and installed servers.
set -euo pipefail
cd "$(dirname "$0")/.."

# A full disk fails deep inside pip or docker with an obscure OSError; say so up front.
free_gb=$(df -Pk . | awk 'NR==2 {print int($4 / 1048576)}')
if [ "$free_gb" -lt 10 ]; then
    echo "== warning: only ${free_gb} GB free here; the venv, the images and the tests need about 10 GB" >&2
fi

# System packages the tests start themselves (a real Redis server, a headless Chromium
# that loads /docs).
for tool in redis-server:redis-server chromium:chromium; do
    command=${tool%%:*} package=${tool##*:}
    if ! command -v "$command" >/dev/null; then
        if [ "$(id -u)" = 0 ]; then
            echo "== installing $package"
            (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$package") >/dev/null
        else
            echo "$command is missing: sudo apt-get install -y $package" >&2
            exit 1
        fi
    fi
done
bash scripts/setup.sh

# The compose tests need a Docker engine; in CI they are required, so set it up here.
if [ "${CI:-}" = "true" ] || [ "${SLAM_COMPOSE_TESTS:-}" = "1" ]; then
    echo "== docker engine, compose and local base images"
    while IFS= read -r line; do export "${line?}"; done < <(bash scripts/docker_env.sh)
fi

echo "== ruff"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
echo "== mypy"
.venv/bin/mypy
echo "== import-linter (the layers in pyproject.toml)"
.venv/bin/lint-imports
echo "== pytest"
.venv/bin/pytest "$@"
