"""Fixtures of the service tests: a real Redis, the API under uvicorn, Celery workers.

Everything lives under one temporary folder per session: the Redis append-only file, the
storage root, the logs and a TMPDIR for the server processes (so a test can check that
nothing was written outside the storage root).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from svc_harness import (
    CHUNK_SCANS,
    KEYS,
    ApiServer,
    RedisServer,
    Worker,
)

from service.client import SlamClient

DRIVE_SECONDS = 30.0
DRIVE_SEED = 11


@pytest.fixture(scope="session")
def service_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("service")


@pytest.fixture(scope="session")
def redis_server(service_root: Path) -> Iterator[RedisServer]:
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed (apt-get install redis-server)")
    server = RedisServer(service_root / "redis")
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def storage_root(service_root: Path) -> Path:
    root = service_root / "storage"
    root.mkdir()
    return root


@pytest.fixture(scope="session")
def service_env(
    redis_server: RedisServer, storage_root: Path, service_root: Path
) -> dict[str, str]:
    tmp = service_root / "process-tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLAM_")}
    env.update(
        {
            "SLAM_REDIS_URL": redis_server.url,
            "SLAM_STORAGE_ROOT": str(storage_root),
            "SLAM_API_KEYS": ",".join(KEYS.values()),
            "SLAM_CHUNK_SCANS": str(CHUNK_SCANS),
            "SLAM_MAX_UPLOAD_BYTES": str(150 << 20),
            "SLAM_MAX_PART_BYTES": str(1 << 20),
            "SLAM_MAX_UNPACKED_BYTES": str(100 << 20),
            "SLAM_MAX_UNPACKED_FILES": "2000",
            "SLAM_VISIBILITY_TIMEOUT_S": "12",
            "SLAM_RESTORE_INTERVAL_S": "1",
            "SLAM_RESTORE_THROTTLE": "1",
            "SLAM_LOCK_TTL_S": "6",
            "SLAM_SWEEP_INTERVAL_S": "1",
            "SLAM_STALL_AFTER_S": "15",
            "SLAM_WEBHOOK_ALLOWED_HOSTS": "127.0.0.1",
            "SLAM_WEBHOOK_BACKOFF_S": "0.5",
            "SLAM_TEXTURE_PART_PAIRS": "3",
            "TMPDIR": str(tmp),
            "PYTHONUNBUFFERED": "1",
        }
    )
    return env


@pytest.fixture(scope="session")
def api_server(service_env: dict[str, str], service_root: Path) -> Iterator[ApiServer]:
    server = ApiServer(service_env, service_root / "uvicorn.log")
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def api_url(api_server: ApiServer) -> str:
    return api_server.url


@pytest.fixture
def start_worker(
    service_env: dict[str, str], service_root: Path
) -> Iterator[Callable[[str], Worker]]:
    """Start named workers; all are stopped when the test ends."""
    started: list[Worker] = []

    def start(name: str) -> Worker:
        worker = Worker(name, service_env, service_root).start()
        started.append(worker)
        return worker

    yield start
    for worker in started:
        worker.stop()


@pytest.fixture(scope="module")
def shared_worker(service_env: dict[str, str], service_root: Path) -> Iterator[Worker]:
    """One worker for a module's tests that just need jobs to run; stopped at the module's
    end, so a later module that starts its own workers (or none) meets no stray one."""
    worker = Worker("shared", service_env, service_root).start()
    yield worker
    worker.stop()


@pytest.fixture(scope="session")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from slam_core.synth import generate_drive

    out = tmp_path_factory.mktemp("drive") / "drive"
    generate_drive(out, DRIVE_SECONDS, DRIVE_SEED)
    return out


@pytest.fixture
def alice(api_url: str) -> Iterator[SlamClient]:
    with SlamClient(api_url, KEYS["alice"], part_bytes=256 << 10) as client:
        yield client


@pytest.fixture
def bob(api_url: str) -> Iterator[SlamClient]:
    with SlamClient(api_url, KEYS["bob"]) as client:
        yield client


@pytest.fixture(scope="session")
def drive_dataset(api_url: str, drive: Path) -> dict[str, object]:
    """The generated drive, uploaded once for alice."""
    with SlamClient(api_url, KEYS["alice"], part_bytes=256 << 10) as client:
        return client.upload(drive, name="drive")
