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

# Machines like the ones in ../shared/DOCKER.md (no engine running, no Compose v2, no
# container registry) get all three from scripts/docker_env.sh, as root; elsewhere say what
# is missing. Variables the user set (PYTHON_IMAGE, REDIS_IMAGE) win over its stand-ins.
missing=""
if ! engine=$(docker info 2>&1 >/dev/null); then
    missing="the Docker engine is not answering (docker info: ${engine##*$'\n'})"
elif ! docker compose version >/dev/null 2>&1; then
    missing="Docker Compose v2 is not installed (docker compose version)"
elif [ -z "${PYTHON_IMAGE:-}" ] && ! docker image inspect python:3.11-slim-bookworm >/dev/null 2>&1 \
    && ! timeout 60 docker pull -q python:3.11-slim-bookworm >/dev/null 2>&1; then
    missing="no container registry answers (docker pull python:3.11-slim-bookworm)"
fi
if [ -n "$missing" ]; then
    if [ "$(id -u)" != 0 ]; then
        echo "demo.sh: error: $missing; start or install Docker with Compose v2, or run this as root to let scripts/docker_env.sh set it up" >&2
        exit 1
    fi
    echo "== $missing: setting up Docker and local base images (scripts/docker_env.sh)"
    images=$(bash scripts/docker_env.sh)
    while IFS='=' read -r name value; do
        [ -n "${!name:-}" ] || export "$name=$value"
    done <<<"$images"
fi

mkdir -p "$OUT"
echo "== starting the stack"
bash scripts/compose_build.sh  # removes the images it replaces (1.45 GB each)
docker compose up -d --wait
echo "== the stack is up after ${SECONDS} s"

# Inside the image: the generator's stage lines (its JSON report stays in the drive's
# synth.json), then the job's progress, then the errors against the ground truth.
echo "== generating a ${DURATION} s drive with stereo images"
docker compose run --rm -T --no-deps --user "$(id -u):$(id -g)" \
    -e NUMBA_CACHE_DIR=/tmp/numba -e MPLCONFIGDIR=/tmp/mpl -e HOME=/tmp \
    -v "$OUT:/out" --entrypoint /bin/sh api -c "
    set -e
    # The image's numba cache belongs to its own user; a copy keeps the kernels compiled.
    cp -r /home/slam/.cache/numba /tmp/numba 2>/dev/null || true
    t0=\$(date +%s)
    { slam synth /tmp/demo-drive --duration $DURATION --seed 3 || touch /tmp/synth-failed; } \\
        | grep --line-buffered '^synth:' || true
    [ ! -e /tmp/synth-failed ]
    echo \"== generated in \$((\$(date +%s) - t0)) s; submitting it and following the job\"
    t0=\$(date +%s)
    SUBMITTED=\$(slam submit /tmp/demo-drive --server http://api:8000 --key '$KEY' --wait --out /out)
    JOB=\$(printf '%s\\n' \"\$SUBMITTED\" | tail -n 1)
    echo \"== uploaded, run and downloaded in \$((\$(date +%s) - t0)) s\"
    echo '== trajectory error of SLAM against the ground truth'
    slam eval /out/trajectory.tum /tmp/demo-drive/ground_truth.tum
    echo '== ... and of dead reckoning'
    slam eval /out/dead_reckoning.tum /tmp/demo-drive/ground_truth.tum
    echo \"== the job in the web page (enter the API key there): ${PAGE}#/jobs/\$JOB\"
"
echo "== artefacts in $OUT:"
ls -1 "$OUT"
echo "== web page: $PAGE (upload, run, watch and inspect jobs in a browser); ${SECONDS} s in all"
