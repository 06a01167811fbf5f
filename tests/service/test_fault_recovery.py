"""Fault injection, recovery with the shipped defaults: real processes killed by SIGKILL.

Its own Redis, API and workers with no recovery setting overridden (lock TTL, sweep
interval, visibility timeout, upload lock TTL all default), so the times measured here
are the ones a deployment gets:

- a whole worker killed mid-job: another worker carries the job on within 60 s (not the
  600 s visibility timeout), to artefacts byte-identical to an uninterrupted run;
- a step's message lost from the broker: sent again within seconds, same artefacts;
- the API killed while a part streams: the upload's lock dies with it within its TTL;
- Redis down: calls fail within 2 s with 503 and ``Retry-After``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import threading
import time
import zipfile
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
from svc_harness import (
    CHUNK_SCANS,
    JOB_PARAMS,
    KEYS,
    ApiServer,
    RedisServer,
    Worker,
    process_env,
    wait_until,
)

from service.client import SlamClient
from service.settings import Settings
from service.storage import sha256_file

pytestmark = pytest.mark.slow
DEFAULTS = Settings()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("defaults")
    server = RedisServer(root / "redis")
    server.start()
    env = process_env(
        server.url,
        root / "storage",
        ",".join(KEYS.values()),
        SLAM_CHUNK_SCANS=str(CHUNK_SCANS),
        SLAM_QUEUE_NAME="defaults",
        PYTHONUNBUFFERED="1",
    )
    api = ApiServer(env, root / "uvicorn.log")
    api.start()
    workers: list[Worker] = []
    try:
        yield {"root": root, "env": env, "redis": server, "api": api, "workers": workers}
    finally:
        for worker in workers:
            worker.stop()
        api.stop()
        server.stop()


def _worker(stack: dict[str, Any], name: str) -> Worker:
    worker = Worker(name, stack["env"], stack["root"]).start()
    stack["workers"].append(worker)
    return worker


@pytest.fixture(scope="module")
def reference(drive: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    out = tmp_path_factory.mktemp("reference-defaults")
    run_slam(drive, out, RunParams(**JOB_PARAMS), progress=False)
    files = {p.name: sha256_file(p) for p in out.iterdir() if p.is_file()}
    files.pop("summary.json")
    files.update({f"frames/{p.name}": sha256_file(p) for p in (out / "frames").glob("*.png")})
    return files


def _artefacts(out: Path) -> dict[str, str]:
    """SHA-256 of a downloaded job's files and frames (summary.json holds timings)."""
    got = {p.name: sha256_file(p) for p in out.iterdir() if p.is_file()}
    got.pop("summary.json")
    with zipfile.ZipFile(out / "frames.zip") as zf:
        got.update({f"frames/{n}": hashlib.sha256(zf.read(n)).hexdigest() for n in zf.namelist()})
    got.pop("frames.zip")
    return got


def _job(client: SlamClient, job_id: str) -> dict[str, Any]:
    return client.job(job_id)


def test_killed_worker_job_resumes_within_60_s_with_defaults(
    stack: dict[str, Any], drive: Path, reference: dict[str, str], tmp_path: Path
) -> None:
    api: ApiServer = stack["api"]
    first = _worker(stack, "first")
    with SlamClient(api.url, KEYS["alice"]) as client:
        dataset = client.upload(drive, name="drive")
        job_id = str(client.create_job(str(dataset["id"]), JOB_PARAMS)["id"])
        wait_until(lambda: _job(client, job_id)["chunks_done"] >= 2, 180, "two chunks")
        time.sleep(random.Random(3).uniform(0.0, 0.5))
        before = _job(client, job_id)["chunks_done"]
        first.kill()  # main process and pool child at once: nothing requeues its task
        killed = time.monotonic()
        _worker(stack, "second")
        wait_until(lambda: _job(client, job_id)["chunks_done"] > before, 90, "progress")
        resumed_s = time.monotonic() - killed
        print(f"defaults: job resumed {resumed_s:.1f} s after SIGKILL of its whole worker")
        assert resumed_s < 60
        job = client.wait(job_id, poll_s=0.5, timeout_s=300)
        assert job["state"] == "succeeded", job["error"]
        client.download(job_id, tmp_path)
    assert _artefacts(tmp_path) == reference
    r = redis.Redis.from_url(stack["redis"].url, decode_responses=True)
    log = [json.loads(x) for x in r.lrange(f"slam:job:{job_id}:chunks", 0, -1)]
    r.close()
    steps = Counter(entry["step"] for entry in log)
    assert all(n == 1 for n in steps.values()), steps


def test_a_step_lost_from_the_broker_runs_within_60_s_with_defaults(
    stack: dict[str, Any], drive: Path, reference: dict[str, str], tmp_path: Path
) -> None:
    """A step's message popped and never recorded as taken (a broker restart between a
    worker's BRPOP and its record, which kombu's Redis transport allows): no redelivery
    or visibility timeout brings it back; the sweeper finds the sent step missing from the
    broker and sends it again within two sweep intervals (not the 900 s stall period)."""
    for worker in stack["workers"]:
        worker.stop()
    stack["workers"].clear()
    api: ApiServer = stack["api"]
    queue = stack["env"]["SLAM_QUEUE_NAME"]
    r = redis.Redis.from_url(stack["redis"].url, decode_responses=True)
    with SlamClient(api.url, KEYS["alice"]) as client:
        dataset = client.upload(drive, name="lost")
        job_id = str(client.create_job(str(dataset["id"]), JOB_PARAMS)["id"])
        assert r.llen(queue) == 1
        assert r.delete(queue) == 1  # step 0's message is gone, no worker ever saw it
        lost = time.monotonic()
        _worker(stack, "third")
        job = client.wait(job_id, poll_s=0.5, timeout_s=180)
        ran_s = time.monotonic() - lost
        print(f"defaults: a job whose step message was lost succeeded {ran_s:.1f} s later")
        assert job["state"] == "succeeded", job["error"]
        assert ran_s < 60
        client.download(job_id, tmp_path)
    r.close()
    assert _artefacts(tmp_path) == reference


def test_upload_lock_dies_with_a_killed_api(stack: dict[str, Any]) -> None:
    api: ApiServer = stack["api"]
    auth = {"Authorization": f"Bearer {KEYS['alice']}"}
    size = 4 << 20
    created = httpx.post(
        f"{api.url}/v1/datasets/uploads", json={"name": "slow", "size": size}, headers=auth
    ).json()
    parts = f"{api.url}/v1/datasets/uploads/{created['id']}/parts"
    streaming = threading.Event()

    def slow_body() -> Iterator[bytes]:
        yield b"\0" * 65536
        streaming.set()
        time.sleep(60)  # the API dies meanwhile
        yield b"\0"

    def send() -> None:
        with contextlib.suppress(httpx.HTTPError):
            httpx.put(parts, params={"offset": 0}, content=slow_body(), headers=auth, timeout=90)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    assert streaming.wait(30)
    time.sleep(1.0)
    assert api.proc is not None
    os.killpg(api.proc.pid, 9)
    api.proc.wait(10)
    killed = time.monotonic()
    api.start()
    offset = httpx.get(f"{api.url}/v1/datasets/uploads/{created['id']}", headers=auth).json()[
        "offset"
    ]

    def accepted() -> bool:
        response = httpx.put(
            parts, params={"offset": offset}, content=b"\0" * 1024, headers=auth, timeout=10
        )
        assert response.status_code in (200, 409), response.text
        return response.status_code == 200

    wait_until(accepted, DEFAULTS.upload_lock_ttl_s + 15, "the upload lock to expire", 0.5)
    freed_s = time.monotonic() - killed
    print(f"defaults: upload lock of a killed API freed after {freed_s:.1f} s")
    assert freed_s <= DEFAULTS.upload_lock_ttl_s + 5


def test_redis_down_answers_503_within_2_s(stack: dict[str, Any]) -> None:
    api: ApiServer = stack["api"]
    server: RedisServer = stack["redis"]
    auth = {"Authorization": f"Bearer {KEYS['alice']}"}
    assert server.proc is not None
    os.killpg(server.proc.pid, 9)
    server.proc.wait(10)
    server.proc = None
    try:
        for method, path in (
            ("GET", "/v1/jobs"),
            ("GET", "/v1/datasets"),
            ("POST", "/v1/datasets/uploads"),
        ):
            started = time.monotonic()
            body = {"size": 10} if method == "POST" else None
            response = httpx.request(
                method, f"{api.url}{path}", json=body, headers=auth, timeout=30
            )
            took = time.monotonic() - started
            print(
                f"defaults: {method} {path} with Redis down: {response.status_code} in {took:.2f} s"
            )
            assert response.status_code == 503, response.text
            assert response.headers.get("Retry-After")
            assert took < 2.0
    finally:
        server.start()
    wait_until(
        lambda: httpx.get(f"{api.url}/v1/jobs", headers=auth).status_code == 200, 20, "recovery"
    )
