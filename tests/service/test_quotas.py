"""Per-key quotas and the ingest limit answer 429, against a real API with small limits."""

from __future__ import annotations

import gzip
import io
import tarfile
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from svc_harness import ApiServer, RedisServer

KEY = "key-quota-0123456789"
AUTH = {"Authorization": f"Bearer {KEY}"}


@pytest.fixture(scope="module")
def small_api(
    redis_server: RedisServer, service_env: dict[str, str], service_root: Path
) -> Iterator[str]:
    env = dict(service_env)
    env.update(
        SLAM_API_KEYS=KEY,
        SLAM_QUOTA_OPEN_UPLOADS="2",
        SLAM_QUOTA_STORED_BYTES=str(10 << 20),
        SLAM_MAX_CONCURRENT_INGESTS="1",
    )
    server = ApiServer(env, service_root / "uvicorn-quota.log")
    server.start()
    yield server.url
    server.stop()


def _create(url: str, size: int) -> httpx.Response:
    return httpx.post(f"{url}/v1/datasets/uploads", json={"size": size}, headers=AUTH)


def test_open_uploads_and_bytes_are_capped_per_key(small_api: str) -> None:
    first, second = _create(small_api, 100), _create(small_api, 100)
    assert first.status_code == second.status_code == 201
    third = _create(small_api, 100)
    assert third.status_code == 429 and "unfinished uploads" in third.json()["detail"]
    httpx.delete(f"{small_api}/v1/datasets/uploads/{first.json()['id']}", headers=AUTH)
    too_big = _create(small_api, 11 << 20)
    assert too_big.status_code == 429 and "bytes" in too_big.json()["detail"]
    assert _create(small_api, 100).status_code == 201  # room again after the delete


def _zeros_bomb(size: int) -> bytes:
    buf = io.BytesIO()
    with (
        gzip.GzipFile(fileobj=buf, mode="wb", compresslevel=1) as gz,
        tarfile.open(fileobj=gz, mode="w|") as tf,
    ):
        info = tarfile.TarInfo("d/zeros")
        info.size = size
        tf.addfile(info, io.BytesIO(b"\0" * size))
    return buf.getvalue()


def test_ingests_beyond_the_limit_get_429_with_retry_after(small_api: str) -> None:
    blob = _zeros_bomb(90 << 20)  # under the 100 MiB cap: about a second of unpacking each
    answers: list[httpx.Response] = []

    def post() -> None:
        answers.append(
            httpx.post(
                f"{small_api}/v1/datasets",
                content=blob,
                headers={**AUTH, "Content-Type": "application/octet-stream"},
                timeout=300,
            )
        )

    threads = [threading.Thread(target=post) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    statuses = sorted(r.status_code for r in answers)
    assert 429 in statuses and 422 in statuses, statuses
    busy = next(r for r in answers if r.status_code == 429)
    assert busy.headers.get("Retry-After") and "retry" in busy.json()["detail"]
