# The SLAM service: Redis (broker and job records, append-only file on a volume), the HTTP
# API and a scalable pool of workers sharing one storage volume.
#   docker compose up --wait                   # all healthy, API on ${SLAM_PORT:-8000}
#   docker compose up --wait --scale worker=3  # more workers
#   docker compose --profile monitoring up -d  # plus Flower on ${FLOWER_PORT:-5555} and
#                                              # Prometheus on ${PROMETHEUS_PORT:-9090}
# Settings come from the environment or a .env file beside this one (see .env.example).

x-slam-env: &slam-env
  SLAM_REDIS_URL: redis://redis:6379/0
  SLAM_STORAGE_ROOT: /data
  SLAM_API_KEYS: ${SLAM_API_KEYS:-demo-key}
  SLAM_CHUNK_SCANS: ${SLAM_CHUNK_SCANS:-2000}
  # How soon work of a killed worker is taken up again: the sweeper re-sends the step of
  # a job whose lock expired with its holder (LOCK_TTL + SWEEP_INTERVAL, ~20 s); the broker
  # redelivers an unacked chunk after the visibility timeout; a job idle for STALL_AFTER
  # is re-sent.
  SLAM_VISIBILITY_TIMEOUT_S: ${SLAM_VISIBILITY_TIMEOUT_S:-600}
  SLAM_STALL_AFTER_S: ${SLAM_STALL_AFTER_S:-900}
  SLAM_SWEEP_INTERVAL_S: ${SLAM_SWEEP_INTERVAL_S:-5}
  SLAM_LOCK_TTL_S: ${SLAM_LOCK_TTL_S:-15}
  # Hosts a job's webhook_url may name (comma separated); empty: webhooks refused.
  SLAM_WEBHOOK_ALLOWED_HOSTS: ${SLAM_WEBHOOK_ALLOWED_HOSTS:-}

services:
  redis:
    image: ${REDIS_IMAGE:-redis:7}
    # Protected mode would refuse the other containers (no password on a private network).
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--dir", "/data",
              "--protected-mode", "no"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    build:
      context: .
      args:
        PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim-bookworm}
    image: ${SLAM_IMAGE:-slam-service:latest}
    command: ["/opt/venv/bin/uvicorn", "--factory", "service.main:create_app",
              "--host", "0.0.0.0", "--port", "8000"]
    environment: *slam-env
    ports:
      - "${SLAM_BIND:-127.0.0.1}:${SLAM_PORT:-8000}:8000"
    volumes:
      - storage:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      # bash's /dev/tcp, not a Python interpreter started every 5 s: the same /readyz probe
      # (Redis and storage reachable) for a few milliseconds of CPU.
      test: ["CMD", "bash", "-c",
             "exec 3<>/dev/tcp/127.0.0.1/8000 && printf 'GET /readyz HTTP/1.0\\r\\nHost: localhost\\r\\n\\r\\n' >&3 && read -r -t 4 status <&3 && [[ $$status == *' 200 '* ]]"]
      interval: 5s
      timeout: 5s
      retries: 30
      start_period: 10s
    restart: unless-stopped

  worker:
    image: ${SLAM_IMAGE:-slam-service:latest}
    # No gossip or mingle: nothing here uses them, and after each broker reconnect mingle
    # waited 1 s for neighbours and gossip's restart failed with an AttributeError (Celery
    # 5.7); the heartbeat stays for Flower.
    command: ["/opt/venv/bin/celery", "-A", "worker.app", "worker", "--loglevel=INFO",
              "--concurrency=${SLAM_WORKER_CONCURRENCY:-1}", "-Q", "slam", "-n", "worker@%h",
              "--without-gossip", "--without-mingle"]
    environment:
      <<: *slam-env
      # The worker's main process touches this file every 5 s while it is connected to
      # Redis, and removes it when it stops (worker/liveness.py).
      SLAM_LIVENESS_FILE: /tmp/slam-worker.alive
      SLAM_LIVENESS_INTERVAL_S: "5"
    volumes:
      - storage:/data
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_started
    # Healthy while the liveness file is under 30 s old: a shell test, no Python started
    # (`celery inspect ping` cost 5.5 s of CPU per check). Unhealthy about 35 s after the
    # main process hangs (the file goes stale), about 10 s after it loses Redis (removed).
    healthcheck:
      test: ["CMD-SHELL", "f=$$SLAM_LIVENESS_FILE; [ -f \"$$f\" ] && [ $$(($$(date +%s) - $$(stat -c %Y \"$$f\"))) -lt 30 ]"]
      interval: 3s
      timeout: 3s
      retries: 3
      start_period: 60s
    stop_grace_period: 30s
    restart: unless-stopped

  flower:
    image: ${SLAM_IMAGE:-slam-service:latest}
    profiles: ["monitoring"]
    command: ["/opt/venv/bin/celery", "-A", "worker.app", "flower", "--port=5555"]
    environment: *slam-env
    ports:
      - "${SLAM_BIND:-127.0.0.1}:${FLOWER_PORT:-5555}:5555"
    depends_on:
      redis:
        condition: service_healthy

  prometheus:
    build:
      context: docker
      dockerfile: prometheus.Dockerfile
      args:
        BASE_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim-bookworm}
    image: ${PROMETHEUS_IMAGE:-slam-service-prometheus:latest}
    profiles: ["monitoring"]
    ports:
      - "${SLAM_BIND:-127.0.0.1}:${PROMETHEUS_PORT:-9090}:9090"
    volumes:
      - prometheus-data:/prometheus
    depends_on:
      api:
        condition: service_healthy

volumes:
  redis-data:
  storage:
  prometheus-data:
