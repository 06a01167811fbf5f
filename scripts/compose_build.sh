#!/usr/bin/env bash
# Build the images docker-compose.yml builds, then delete the ones the build replaced: the
# legacy builder keeps each superseded image (1.45 GB) untagged, and repeated builds filled
# a disk until pip could not install (session 15's CI). Used by scripts/demo.sh and the
# compose tests; arguments go to `docker compose` before `build` (e.g. -p PROJECT).
set -euo pipefail
cd "$(dirname "$0")/.."
built_images="${SLAM_IMAGE:-slam-service:latest} ${PROMETHEUS_IMAGE:-slam-service-prometheus:latest}"
image_id() { docker image inspect --format '{{.Id}}' "$1" 2>/dev/null || true; }
declare -A before
for tag in $built_images; do before[$tag]=$(image_id "$tag"); done
docker compose "$@" build
for tag in $built_images; do
    old=${before[$tag]}
    if [ -n "$old" ] && [ "$old" != "$(image_id "$tag")" ]; then
        docker image rm "$old" >/dev/null 2>&1 || true
    fi
done
