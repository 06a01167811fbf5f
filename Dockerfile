# One image for the API and the workers (different commands, see docker-compose.yml).
# The base image is a build argument so machines without registry access can pass a local
# stand-in (scripts/docker_env.sh); the default is the official image.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv
WORKDIR /src
# Dependencies first, from the lock file, so code changes reuse this layer.
COPY requirements.lock ./
RUN /opt/venv/bin/pip install -r requirements.lock
COPY pyproject.toml README.md ./
COPY slam_core ./slam_core
COPY service ./service
COPY worker ./worker
COPY slam_cli ./slam_cli
RUN /opt/venv/bin/pip install --no-deps . \
    && find /opt/venv -name '__pycache__' -prune -exec rm -rf {} +

FROM ${PYTHON_IMAGE}
COPY --from=build /opt/venv /opt/venv
RUN (getent group slam || groupadd --system --gid 10001 slam) \
    && useradd --system --uid 10001 --gid slam --create-home --home-dir /home/slam slam \
    && mkdir -p /data /home/slam/.cache/numba && chown -R slam:slam /data /home/slam
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/home/slam/.cache/numba \
    MPLCONFIGDIR=/home/slam/.cache/matplotlib \
    SLAM_STORAGE_ROOT=/data \
    SLAM_REDIS_URL=redis://redis:6379/0
USER slam
WORKDIR /home/slam
# Compile the numba kernels into NUMBA_CACHE_DIR at build time, so that a fresh container's
# first job does not spend ~20 s of CPU on it: a short drive with stereo and a good gyro
# runs every stage a job runs (filter, back end, texture, frames, video).
RUN slam synth /tmp/warm --duration 20 --seed 1 --gyro-bias-deg-h 10 --quiet \
    && slam run /tmp/warm --out /tmp/warm-out > /dev/null \
    && rm -rf /tmp/warm /tmp/warm-out
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8000 && printf 'GET /healthz HTTP/1.0\\r\\n\\r\\n' >&3 && read -r -t 4 status <&3 && [[ $status == *' 200 '* ]]"]
CMD ["/opt/venv/bin/uvicorn", "--factory", "service.main:create_app", "--host", "0.0.0.0", "--port", "8000"]
