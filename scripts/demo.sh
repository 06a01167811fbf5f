#!/usr/bin/env bash
# The main job in one command: bring up the stack (Redis, API, a worker), generate a demo
# drive with stereo images inside the image, submit it over HTTP, follow the job and
# download its artefacts (map, trajectory, texture, video) into OUT (default ./demo-out),
# and print the address of the finished job in the web page.
# Needs Docker with Compose v2 and nothing else. The stack stays up afterwards
# (`docker compose down -v` removes it).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=$(realpath -m "${1:-demo-out}")
DURATION=${DEMO_DURATION:-300}
KEY=${SLAM_API_KEYS:-demo-key}
KEY=${KEY%%,*}
HOST=${SLAM_BIND:-127.0.0.1}
[ "$HOST" = 0.0.0.0 ] && HOST=127.0.0.1
PAGE="http://$HOST:${SLAM_PORT:-8000}/ui/"
mkdir -p "$OUT"

# Machines that cannot pull from a registry build stand-ins for the base images first.
if [ -z "${PYTHON_IMAGE:-}" ] && ! docker image inspect python:3.11-slim-bookworm >/dev/null 2>&1 \
    && ! timeout 60 docker pull -q python:3.11-slim-bookworm >/dev/null 2>&1; then
    echo "== no registry access: building local base images (scripts/docker_env.sh)"
    while IFS= read -r line; do export "${line?}"; done < <(bash scripts/docker_env.sh)
fi

echo "== starting the stack"
docker compose up -d --build --wait

echo "== generating a ${DURATION} s drive with stereo images and submitting it"
docker compose run --rm -T --no-deps --user "$(id -u):$(id -g)" \
    -e NUMBA_CACHE_DIR=/tmp/numba -e MPLCONFIGDIR=/tmp/mpl -e HOME=/tmp \
    -v "$OUT:/out" --entrypoint /bin/sh api -c "
    set -e
    slam synth /tmp/demo-drive --duration $DURATION --seed 3
    SUBMITTED=\$(slam submit /tmp/demo-drive --server http://api:8000 --key '$KEY' --wait --out /out)
    JOB=\$(printf '%s\\n' \"\$SUBMITTED\" | tail -n 1)
    echo '== trajectory error of SLAM against the ground truth'
    slam eval /out/trajectory.tum /tmp/demo-drive/ground_truth.tum
    echo '== ... and of dead reckoning'
    slam eval /out/dead_reckoning.tum /tmp/demo-drive/ground_truth.tum
    echo \"== the job in the web page (enter the API key there): ${PAGE}#/jobs/\$JOB\"
"
echo "== artefacts in $OUT:"
ls -1 "$OUT"
echo "== web page: $PAGE (upload, run, watch and inspect jobs in a browser)"
